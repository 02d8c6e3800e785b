"""The paper's baselines, training side: ACoFi's critic and UNISafe's ensemble and OOD score.

- ACoFi needs a critic Q(z, a). Ours is the one the safety value's backup already defines,
  Q(z, a) = (1 - gamma) l(z) + gamma min(l(z), V(z'(a))), with z'(a) the world model's
  prior-mean successor: exported as one graph (dynamics step, margin head, value MLP), so the
  critic ACoFi checks is exactly the one V was fitted to, not a second learned approximation.
- UNISafe needs epistemic uncertainty of the dynamics: an ensemble of one-step predictors of the
  next deterministic state h' from (h, s, a), each a diagonal Gaussian trained with the Gaussian
  negative log-likelihood beside the (frozen) world model, and the Jensen-Renyi divergence (order
  2) of the ensemble as the OOD score, computed in the exported graph:
  JRD = H2(mixture) - mean_i H2(N_i), with H2 the Renyi-2 entropy, closed form for Gaussian
  mixtures. Its threshold is a conformal quantile of the score on held-out in-distribution
  transitions; above it, UNISafe's margin is an OOD penalty (training/value.py's ood_fn).
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn
from tqdm import tqdm

from training.export import MLP

StepFn = Callable[[Tensor, Tensor, Tensor], tuple[Tensor, Tensor]]
LOG_2PI = math.log(2 * math.pi)


class CompositeCritic(nn.Module):
    """(feat, action) -> Q(z, a) = (1 - gamma) l(z) + gamma min(l(z), V(z'(a)))."""

    def __init__(self, step: nn.Module, margin: nn.Module, value: nn.Module, deter: int,
                 gamma: float) -> None:
        super().__init__()
        self.step, self.margin, self.value = step, margin, value
        self.deter, self.gamma = deter, gamma

    def forward(self, feat: Tensor, action: Tensor) -> Tensor:
        h, s = feat[:, : self.deter], feat[:, self.deter :]
        h2, s2 = self.step(h, s, action)
        v = self.value(torch.cat([h2, s2], dim=-1)).squeeze(-1)
        lz = self.margin(feat).squeeze(-1)
        return (1 - self.gamma) * lz + self.gamma * torch.minimum(lz, v)


@dataclass(frozen=True)
class EnsembleConfig:
    members: int = 5
    hidden: int = 256
    layers: int = 2
    steps: int = 3000
    batch: int = 512
    lr: float = 1e-3
    min_logvar: float = -8.0
    max_logvar: float = 2.0
    seed: int = 0
    log_every: int = 250


class DynamicsEnsemble(nn.Module):
    """E independent MLPs (h, s, a) -> mean and log-variance of h' (diagonal Gaussians)."""

    def __init__(self, deter: int, stoch: int, action: int, cfg: EnsembleConfig) -> None:
        super().__init__()
        self.cfg = cfg
        self.deter = deter
        self.members = nn.ModuleList(
            MLP(deter + stoch + action, [cfg.hidden] * cfg.layers, 2 * deter,
                activation="silu", layer_norm=True)
            for _ in range(cfg.members)
        )

    def member(self, e: int, x: Tensor) -> tuple[Tensor, Tensor]:
        """Member e on x = [h, s, a]: mean and log-variance (soft-clamped to the range)."""
        out = self.members[e](x)
        mean, raw = out[..., : self.deter], out[..., self.deter :]
        lo, hi = self.cfg.min_logvar, self.cfg.max_logvar
        logvar = hi - nn.functional.softplus(hi - raw)
        return mean, lo + nn.functional.softplus(logvar - lo)

    def forward(self, h: Tensor, s: Tensor, a: Tensor) -> tuple[Tensor, Tensor]:
        """mean, logvar: [B, E, D] each."""
        x = torch.cat([h, s, a], dim=-1)
        outs = [self.member(e, x) for e in range(len(self.members))]
        return torch.stack([o[0] for o in outs], 1), torch.stack([o[1] for o in outs], 1)


def renyi2_jrd(mean: Tensor, logvar: Tensor) -> Tensor:
    """Jensen-Renyi divergence (order 2) of an equal-weight mixture of diagonal Gaussians.

    mean, logvar [B, E, D] -> [B]. H2(sum_i w_i N_i) = -log sum_ij w_i w_j N(mu_i; mu_j, S_i+S_j)
    and H2(N_i) = D/2 log(4 pi) + 1/2 sum log var_i.
    """
    B, E, D = mean.shape
    var = logvar.exp()
    vs = var.unsqueeze(2) + var.unsqueeze(1)  # [B, E, E, D]
    diff = mean.unsqueeze(2) - mean.unsqueeze(1)
    log_n = -0.5 * (D * LOG_2PI + vs.log().sum(-1) + (diff * diff / vs).sum(-1))  # [B, E, E]
    h_mix = -(torch.logsumexp(log_n.reshape(B, E * E), dim=-1) - 2 * math.log(E))
    h_each = 0.5 * D * math.log(4 * math.pi) + 0.5 * logvar.sum(-1)  # [B, E]
    return h_mix - h_each.mean(-1)


class OODScore(nn.Module):
    """(h, s, a) -> the ensemble's JRD: the exported `ood` role.

    `floor` [D] is added to every member's variance before the divergence: a bandwidth. The
    target h' is a deterministic function of the inputs, so the members' fitted variances shrink
    towards the minimum and, summed over 128 dimensions, any disagreement separates the members
    completely: measured on the Dubins ensemble, the JRD sat at 1.50 (median) to 1.59 (the
    threshold) of its ceiling log E = 1.61 in distribution, so the threshold split noise and
    UNISafe's value, penalised wherever a transition crossed it, collapsed to "unsafe" on 99 %
    of imagined states. With floor = D x the in-distribution disagreement per dimension
    (`jrd_floor`) the in-distribution median is about 0.25 and out-of-range actions score high.
    """

    def __init__(self, ensemble: DynamicsEnsemble, floor: Tensor | None = None) -> None:
        super().__init__()
        self.ensemble = ensemble
        self.register_buffer("floor", torch.zeros(ensemble.deter) if floor is None
                             else floor.detach().clone().float())

    def forward(self, h: Tensor, s: Tensor, action: Tensor) -> Tensor:
        mean, logvar = self.ensemble(h, s, action)
        return renyi2_jrd(mean, torch.log(logvar.exp() + self.floor))


@torch.no_grad()
def jrd_floor(ens: DynamicsEnsemble, h: Tensor, s: Tensor, a: Tensor, factor: float,
              n: int = 4096, seed: int = 0) -> Tensor:
    """factor x D x the members' variance of means per dimension, averaged over (a sample of)
    in-distribution transitions: the JRD's bandwidth (OODScore)."""
    gen = torch.Generator().manual_seed(seed)
    idx = torch.randperm(len(h), generator=gen)[:n]
    mean, _ = ens(h[idx], s[idx], a[idx])
    return factor * ens.deter * mean.var(1).mean(0)


def gaussian_nll(mean: Tensor, logvar: Tensor, target: Tensor) -> Tensor:
    """Diagonal Gaussian NLL, summed over dimensions, averaged over the batch."""
    return 0.5 * (logvar + (target - mean) ** 2 / logvar.exp() + LOG_2PI).sum(-1).mean()


def train_ensemble(ens: DynamicsEnsemble, h: Tensor, s: Tensor, a: Tensor, h_next: Tensor,
                   out_dir: Path, progress: bool = True) -> dict[str, float]:
    """Each member sees its own bootstrap resample of the transitions (diversity)."""
    cfg = ens.cfg
    n = len(h)
    if n == 0 or not (len(s) == len(a) == len(h_next) == n):
        raise ValueError("ensemble training needs equally many (h, s, a, h') transitions")
    gen = torch.Generator().manual_seed(cfg.seed)
    boot = torch.randint(0, n, (cfg.members, n), generator=gen)
    opt = torch.optim.Adam(ens.parameters(), lr=cfg.lr)
    log = (out_dir / "ensemble.jsonl").open("a")
    t0 = time.time()
    nll = torch.zeros(cfg.members)
    for step in tqdm(range(1, cfg.steps + 1), desc="ensemble", disable=not progress):
        cols = torch.randint(0, n, (min(cfg.batch, n),), generator=gen)
        idx = boot[:, cols]  # [E, batch]: member e trains on its own resample
        nll = torch.stack([
            gaussian_nll(*ens.member(e, torch.cat([h[idx[e]], s[idx[e]], a[idx[e]]], -1)),
                         h_next[idx[e]])
            for e in range(cfg.members)])
        loss = nll.sum()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if step % cfg.log_every == 0 or step == cfg.steps:
            log.write(json.dumps({"step": step, "nll": nll.detach().tolist(),
                                  "s": round(time.time() - t0, 1)}) + "\n")
            log.flush()
    log.close()
    ens.eval()
    for p in ens.parameters():
        p.requires_grad_(False)
    return {"nll_per_member": [float(x) for x in nll.detach()], "transitions": n}


@torch.no_grad()
def scores(score: nn.Module, h: Tensor, s: Tensor, a: Tensor, chunk: int = 2048) -> np.ndarray:
    return torch.cat([score(h[k : k + chunk], s[k : k + chunk], a[k : k + chunk])
                      for k in range(0, len(h), chunk)]).numpy()


@torch.no_grad()
def acofi_scores(critic: nn.Module, value: nn.Module, margin: nn.Module, feats: Tensor,
                 actions: Tensor, gamma: float) -> np.ndarray:
    """ACoFi's scores along one trajectory, as the service computes them: feats [T, F] are the
    posterior features, actions [T - 1, A] the executed actions; returns [T - 1]."""
    q = critic(feats[:-1], actions)
    lz = margin(feats[:-1]).reshape(-1)
    realised = (1 - gamma) * lz + gamma * torch.minimum(lz, value(feats[1:]).reshape(-1))
    return (q - realised).clamp(min=0.0).numpy()


@dataclass(frozen=True)
class BaselineConfig:
    ensemble: EnsembleConfig = EnsembleConfig()
    ood_alpha: float = 0.05
    """The OOD threshold is the (1 - ood_alpha) conformal quantile of in-distribution scores."""
    ood_penalty: float = 1.0
    holdout_every: int = 10
    """Every k-th training episode is held out of the ensemble's training: the OOD threshold is a
    quantile over those, i.e. over held-out data of the distribution the world model and the
    ensemble were trained on. (The calibration split is the nominal policy's, a narrower
    distribution: with the threshold taken there, 18 % (Franka) and 28 % (Dubins) of the
    training transitions scored out of distribution and UNISafe's value drifted to unsafe.)"""
    jrd_floor: float = 1.0
    """The JRD's variance floor as a multiple of D x the in-distribution disagreement (OODScore);
    0 keeps the members' own variances."""


def fit_ensemble_stage(work: Path, model_dims: tuple[int, int, int],
                       transitions: tuple[Tensor, ...], cfg: EnsembleConfig,
                       progress: bool) -> DynamicsEnsemble:
    """Train (or load, from work/ensemble.pt) the dynamics ensemble on (h, s, a, h') tuples."""
    deter, stoch, action = model_dims
    ens = DynamicsEnsemble(deter, stoch, action, cfg)
    ckpt = work / "ensemble.pt"
    if ckpt.is_file():
        ens.load_state_dict(torch.load(ckpt, weights_only=False)["ensemble"])
        ens.eval()
        for p in ens.parameters():
            p.requires_grad_(False)
        return ens
    torch.manual_seed(cfg.seed)
    stats = train_ensemble(ens, *transitions, work, progress=progress)
    torch.save({"ensemble": ens.state_dict(), "stats": stats}, ckpt)
    return ens


def split_holdout(n: int, every: int) -> tuple[list[int], list[int]]:
    """(held-out, fitted) episode indices: every `every`-th episode is held out; at least one
    of each (a single episode, as in tiny presets, serves as both)."""
    if n < 1 or every < 2:
        raise ValueError(f"need >= 1 episode and holdout_every >= 2 (got {n}, {every})")
    held = [i for i in range(n) if i % every == every - 1] or [n - 1]
    fit = [i for i in range(n) if i not in held] or held
    return held, fit


Episodes = list[tuple[Tensor, Tensor, Tensor]]
"""Per episode: h [T, D], posterior means [T, S], executed actions [T - 1, A]."""


@dataclass
class BaselineParts:
    """What the baselines stage hands the bundle export."""

    critic: CompositeCritic
    ood: OODScore
    unisafe: Any
    """UNISafe's ValueLearner (its value ships as `unisafe_value`)."""
    acofi_q_max: float
    ood_threshold: float
    ood_penalty: float
    record: dict[str, Any]

    def filter_defaults(self) -> dict[str, float]:
        return {"acofi_q_max": self.acofi_q_max, "ood_threshold": self.ood_threshold,
                "ood_penalty": self.ood_penalty}


def baselines_stage(
    work: Path, cfg: BaselineConfig, *, dims: tuple[int, int, int], train: Episodes,
    calib: Episodes, step: nn.Module, margin: nn.Module, value: nn.Module, gamma: float,
    alpha_traj: float, alpha_cal: float, make_unisafe: Callable[..., Any], value_steps: int,
    seed: int, progress: bool, log: Callable[[str], None],
) -> BaselineParts:
    """Resumable: the ensemble (work/ensemble.pt, fitted on all but the held-out training
    episodes), the JRD threshold on the held-out ones, UNISafe's value (work/value_unisafe.pt,
    trained on work/bank.pt with the OOD margin), and ACoFi's q cap from its scores along the
    calibration episodes (trajectory-level conformal, as q_max)."""
    from service.core.aci import conformal_quantile
    from training.quality import trajectory_q_max
    from training.value import train_value

    def cat(eps: Episodes, nxt: bool) -> tuple[Tensor, ...]:
        parts = [(h[:-1], s[:-1], a, h[1:]) if nxt else (h[:-1], s[:-1], a) for h, s, a in eps]
        return tuple(torch.cat(x) for x in zip(*parts, strict=True))

    held, fit = split_holdout(len(train), cfg.holdout_every)
    trans = cat([train[i] for i in fit], nxt=True)
    ens = fit_ensemble_stage(work, dims, trans, replace(cfg.ensemble, seed=seed), progress)
    ood = OODScore(ens, jrd_floor(ens, *trans[:3], cfg.jrd_floor, seed=seed))
    ood_held = scores(ood, *cat([train[i] for i in held], nxt=False))
    ood_threshold = conformal_quantile(ood_held.tolist(), cfg.ood_alpha)
    ood_train = scores(ood, *trans[:3])
    ood_cal = scores(ood, *cat(calib, nxt=False))
    frac = {"ensemble_training": float((ood_train > ood_threshold).mean()),
            "calibration_split": float((ood_cal > ood_threshold).mean())}
    log(f"unisafe: JRD threshold {ood_threshold:.4f} (1 - {cfg.ood_alpha} quantile of "
        f"{len(ood_held)} transitions of {len(held)} held-out training episodes; median "
        f"{float(np.median(ood_held)):.4f}; ceiling log E = "
        f"{math.log(cfg.ensemble.members):.4f}); fraction above: {frac}")
    uni = make_unisafe(ood_fn=ood, ood_threshold=ood_threshold, ood_penalty=cfg.ood_penalty)
    ckpt = work / "value_unisafe.pt"
    if ckpt.is_file():
        uni.load_state_dict(torch.load(ckpt, weights_only=False))
    if uni.step < value_steps:
        uni = train_value(uni, torch.load(work / "bank.pt"), work, progress=progress,
                          name="value_unisafe")
    uni.value.eval()
    uni.policy.eval()
    critic = CompositeCritic(step, margin, value, dims[0], gamma)
    acofi = [acofi_scores(critic, value, margin, torch.cat([h, s], -1), a, gamma)
             for h, s, a in calib]
    acofi_q_max, q_i = trajectory_q_max(acofi, alpha_traj, alpha_cal)
    log(f"acofi: q cap {acofi_q_max:.4f} from {len(q_i)} trajectories")
    record = {"acofi_q_max": acofi_q_max, "acofi_trajectory_quantiles": q_i,
              "ood_threshold": ood_threshold, "ood_alpha": cfg.ood_alpha,
              "jrd_floor_factor": cfg.jrd_floor,
              "ood_frac_above": frac, "ood_holdout_episodes": len(held),
              "ood_calibration_transitions": len(ood_held),
              "ensemble_members": cfg.ensemble.members}
    return BaselineParts(critic, ood, uni, acofi_q_max, ood_threshold, cfg.ood_penalty, record)
