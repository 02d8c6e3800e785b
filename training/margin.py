"""Refit the margin head l(feat) to a graded, distance-shaped target on frozen world-model features.

Why: the hinge-trained margin (relu(0.75 - l) on safe steps, relu(0.75 + l) on failed ones) is
flat wherever a step is clearly safe, so the safety value built on it is flat (about +1) except in
a thin band at the boundary of the unsafe set. Two things break on a flat V: PGD, which follows
dV/dfeat, finds nothing lower inside the ball, and delta means "a few pixels from the boundary"
rather than a clearance. A privileged analogue of the hinge (training time only, like the
world model's privileged head), l* = clip(d / scale, -1, 1) with d the signed distance to the
failure set, keeps the hinge's sign (l* < 0 exactly on failed steps) and grades l, hence V, over
the band where avoidance is decided; `scale` saturates it beyond. docs/results/dubins.md has the
measurement that led here (a privileged HJ filter with a position ball of the calibrated size
gains nothing at delta = 0 and most of the paper's effect at a graded delta).

The head is fitted on detached posterior and prior features (the value backups evaluate l on
imagined, prior features), so the refit leaves the latent and the calibrated error untouched.
"""

from __future__ import annotations

import json
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn
from tqdm import tqdm

from service.bundle.quality import auroc


@dataclass(frozen=True)
class MarginFitConfig:
    steps: int = 3000
    batch: int = 1024
    lr: float = 1e-3
    seed: int = 0
    log_every: int = 250
    band_fraction: float = 0.0
    """Where fewer than this fraction of the frames lie before or at a failure (target below 1),
    draw them this often: an episode ends at its first failure, so a recording has few."""
    head: str = "mlp"
    """"mlp": the world model's head refit by Adam (a privileged distance labels every frame).
    "linear": a ridge regression on the features, its penalty chosen by cross-validation over
    whole episodes. A margin graded from failure labels alone learns its band from a few failing
    episodes, which an MLP memorises: on PushCube's held-out episodes the MLP head ranked the
    frames before failures at AUROC 0.61, the cross-validated linear one at 0.80
    (docs/results/fit.md)."""
    ridge: tuple[float, ...] = (1.0, 10.0, 100.0, 1e3, 1e4, 1e5)
    """Ridge penalties tried (on standardised features, per sample weight summing to N)."""
    folds: int = 5


def band_weights(targets: Tensor, fraction: float) -> Tensor | None:
    """Sampling weights that give the frames before and at failures (graded margin below 1)
    `fraction` of the draws when they are rarer than that; None when no reweighting is due."""
    band = targets < 1.0
    n_band = int(band.sum())
    if fraction <= 0 or n_band == 0 or n_band >= fraction * len(targets):
        return None
    w = torch.where(band, fraction / n_band, (1 - fraction) / (len(targets) - n_band))
    return w.double()


def graded_target(signed_distance: np.ndarray, scale: float) -> np.ndarray:
    """l* = clip(d / scale, -1, 1): negative exactly inside the failure set."""
    if scale <= 0:
        raise ValueError(f"margin scale must be positive, got {scale}")
    return np.clip(np.asarray(signed_distance, dtype=np.float64) / scale, -1.0, 1.0).astype(
        np.float32
    )


def episode_samples(h: Tensor, post: Tensor, prior: Tensor,
                    y: Tensor) -> tuple[list[Tensor], list[Tensor]]:
    """One filtered episode's margin samples: posterior features at every step and prior
    features from step 1 (the kind the service evaluates V and l on), each with its target."""
    return ([torch.cat([h, post], -1), torch.cat([h[1:], prior[1:]], -1)], [y, y[1:]])


def fit_margin(
    head: nn.Module,
    feats: Tensor,
    targets: Tensor,
    cfg: MarginFitConfig,
    log_path: Path | None = None,
    progress: bool = True,
) -> dict[str, float]:
    """Least squares of head(feat) onto targets; returns the final fit statistics."""
    if feats.shape[0] != targets.shape[0] or feats.shape[0] == 0:
        raise ValueError(f"{feats.shape[0]} features for {targets.shape[0]} targets")
    gen = torch.Generator().manual_seed(cfg.seed)
    weights = band_weights(targets, cfg.band_fraction)
    for p in head.parameters():
        p.requires_grad_(True)
    head.train()
    opt = torch.optim.Adam(head.parameters(), lr=cfg.lr)
    sched = torch.optim.lr_scheduler.CosineAnnealingLR(opt, T_max=max(cfg.steps, 1))
    log = log_path.open("a") if log_path is not None else None
    t0 = time.time()
    for step in tqdm(range(1, cfg.steps + 1), desc="margin", disable=not progress):
        n = min(cfg.batch, feats.shape[0])
        idx = (torch.randint(0, feats.shape[0], (n,), generator=gen) if weights is None
               else torch.multinomial(weights, n, replacement=True, generator=gen))
        loss = ((head(feats[idx]).squeeze(-1) - targets[idx]) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        sched.step()
        if log is not None and (step % cfg.log_every == 0 or step == cfg.steps):
            row = {"step": step, "mse": float(loss.detach()), "s": time.time() - t0}
            log.write(json.dumps(row) + "\n")
            log.flush()
    head.eval()
    with torch.no_grad():
        pred = torch.cat([head(feats[k : k + 4096]).squeeze(-1)
                          for k in range(0, feats.shape[0], 4096)])
    if log is not None:
        log.close()
    err = (pred - targets).abs()
    sign_ok = ((pred < 0) == (targets < 0)).float().mean()
    return {"mae": float(err.mean()), "rmse": float(err.pow(2).mean().sqrt()),
            "sign_accuracy": float(sign_ok), "samples": int(feats.shape[0])}


MARGIN_HEADS = ("mlp", "linear")


def _ridge(x: Tensor, y: Tensor, w: Tensor, lam: float) -> Tensor:
    """Weighted ridge on [x, 1] (the intercept unpenalised): coefficients [F + 1]."""
    xa = torch.cat([x, torch.ones(len(x), 1, dtype=x.dtype)], 1)
    a = xa.T @ (xa * w[:, None])
    a += lam * torch.diag(torch.cat([torch.ones(x.shape[1], dtype=x.dtype),
                                     torch.zeros(1, dtype=x.dtype)]))
    return torch.linalg.solve(a, xa.T @ (w * y))


def _fold_auroc(pred: Tensor, targets: Tensor) -> float:
    """How well pred ranks the frames before and at failures (target < 1) below the rest."""
    band = targets < 1.0
    if not band.any() or band.all():
        return float("nan")
    return auroc(-pred[~band].numpy(), -pred[band].numpy())


def fit_linear_margin(head: nn.Linear, feats: Tensor, targets: Tensor, groups: Tensor,
                      cfg: MarginFitConfig) -> dict[str, float]:
    """Closed-form weighted ridge of targets on standardised features, the penalty chosen by
    the mean held-out AUROC over `cfg.folds` folds of whole episodes (`groups`); written into
    `head` in the features' own units."""
    if feats.shape[0] != targets.shape[0] or feats.shape[0] != groups.shape[0]:
        raise ValueError(f"{feats.shape[0]} features, {targets.shape[0]} targets, "
                         f"{groups.shape[0]} groups")
    x = feats.double()
    mu, sd = x.mean(0), x.std(0).clamp_min(1e-6)
    x = (x - mu) / sd
    y = targets.double()

    def weights(t: Tensor) -> Tensor:
        w = band_weights(t.float(), cfg.band_fraction)
        return torch.ones(len(t), dtype=torch.float64) if w is None else w * len(t)

    episodes = torch.unique(groups)
    order = episodes[torch.randperm(len(episodes), generator=torch.Generator().manual_seed(
        cfg.seed))]
    folds = [order[k :: cfg.folds] for k in range(min(cfg.folds, len(order)))]
    scores: dict[float, float] = {}
    for lam in cfg.ridge:
        per_fold = []
        for held in folds:
            test = torch.isin(groups, held)
            if test.all():
                continue
            beta = _ridge(x[~test], y[~test], weights(y[~test]), lam)
            pred = torch.cat([x[test], torch.ones(int(test.sum()), 1, dtype=x.dtype)], 1) @ beta
            per_fold.append(_fold_auroc(pred, y[test]))
        finite = [v for v in per_fold if np.isfinite(v)]
        scores[lam] = float(np.mean(finite)) if finite else float("nan")
    ranked = [lam for lam in cfg.ridge if np.isfinite(scores[lam])]
    best = max(ranked, key=lambda lam: scores[lam]) if ranked else cfg.ridge[len(cfg.ridge) // 2]
    beta = _ridge(x, y, weights(y), best)
    with torch.no_grad():
        head.weight.copy_((beta[:-1] / sd).float()[None])
        head.bias.copy_((beta[-1] - (beta[:-1] / sd * mu).sum()).float()[None])
        pred = head(feats).squeeze(-1)
    err = (pred - targets).abs()
    return {"mae": float(err.mean()), "rmse": float(err.pow(2).mean().sqrt()),
            "sign_accuracy": float(((pred < 0) == (targets < 0)).float().mean()),
            "samples": int(feats.shape[0]), "ridge": best, "cv_auroc": scores[best],
            "cv_auroc_by_ridge": {str(k): v for k, v in scores.items()}}


def margin_stage(
    work: Path,
    head: nn.Module,
    scale: float,
    samples: Callable[[], tuple[Tensor, Tensor, Tensor]],
    cfg: MarginFitConfig,
    progress: bool = True,
) -> tuple[dict[str, float], bool]:
    """The resumable refit stage shared by the bundles: load work/margin.pt when it was fitted
    at this scale with this kind of head, else fit `head` on `samples()` (features, targets,
    episode of each), save it, and discard a safety value trained on the old margin
    (work/value.pt). Returns (stats, fitted_now)."""
    if cfg.head not in MARGIN_HEADS:
        raise ValueError(f"margin head must be one of {MARGIN_HEADS}, got {cfg.head!r}")
    if (cfg.head == "linear") != isinstance(head, nn.Linear):
        raise TypeError(f"a {cfg.head!r} margin fit was given a {type(head).__name__} head")
    ckpt = work / "margin.pt"
    if ckpt.is_file():
        state = torch.load(ckpt, weights_only=False)
        if state["scale"] == scale and state.get("head_kind", "mlp") == cfg.head:
            head.load_state_dict(state["head"])
            for prm in head.parameters():
                prm.requires_grad_(False)
            return state["stats"], False
    feats, targets, groups = samples()
    for name in ("value.pt", "value_unisafe.pt"):
        (work / name).unlink(missing_ok=True)  # a value of another margin is not this one's
    torch.manual_seed(cfg.seed)
    if cfg.head == "linear":
        assert isinstance(head, nn.Linear)
        stats = fit_linear_margin(head, feats, targets, groups, cfg)
    else:
        stats = fit_margin(head, feats, targets, cfg, work / "margin.jsonl", progress=progress)
    for prm in head.parameters():
        prm.requires_grad_(False)
    stats["scale"] = scale
    stats["head"] = cfg.head
    torch.save({"head": head.state_dict(), "scale": scale, "stats": stats,
                "head_kind": cfg.head}, ckpt)
    return stats, True
