"""Quality gates of a world model and its safety value, computed in torch exactly as the service
computes them (means as summaries, h = 0 at an anchor), so the numbers transfer to the bundle.

- prediction errors e_t along recorded trajectories (the scores ACI and calibration see);
- AUROC of e_t between nominal transitions and shifted ones (the method stands on it);
- the response of e_t to a one-step displacement of the observation;
- a binary safe/unsafe score of V against a privileged ground truth.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
from torch import Tensor

from training.rssm import RSSM


@torch.no_grad()
def anchor_feats(model: RSSM, image: Tensor, proprio: Tensor) -> Tensor:
    """feat at an anchor (t = 0 or a gap): h = 0, s = posterior mean of the observation."""
    embed = model.encoder(image, proprio)
    h = embed.new_zeros(len(embed), model.cfg.deter)
    s, _ = model.posterior(h, embed)
    return torch.cat([h, s], dim=-1)


@torch.no_grad()
def history_feats(
    model: RSSM, frames: list[tuple[Tensor, Tensor]], actions: list[Tensor]
) -> Tensor:
    """feat after filtering a short history (oldest first), as the service holds it mid-episode.

    An anchor feature (h = 0) is what the service sees only at t = 0; V is queried on features
    with a history, so that is what a score of V should encode.
    """
    h = frames[0][0].new_zeros(len(frames[0][0]), model.cfg.deter)
    s = None
    for k, (image, proprio) in enumerate(frames):
        embed = model.encoder(image, proprio)
        if k > 0:
            h, _, _ = model.step(h, s, actions[k - 1])
        s, _ = model.posterior(h, embed)
    return torch.cat([h, s], dim=-1)


@torch.no_grad()
def filter_means(
    model: RSSM, image: Tensor, proprio: Tensor, action: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """Run the service's step 1 along one trajectory [T, ...].

    Returns h [T, D], posterior means [T, S] and prior means [T, S] (row 0's prior is the
    posterior: no error at the anchor).
    """
    embed = model.encoder(image, proprio)
    T = len(embed)
    h = embed.new_zeros(1, model.cfg.deter)
    s, _ = model.posterior(h, embed[:1])
    hs, posts, priors = [h[0]], [s[0]], [s[0]]
    for t in range(1, T):
        h, pm, _ = model.step(h, s, action[t - 1 : t])
        s, _ = model.posterior(h, embed[t : t + 1])
        hs.append(h[0])
        posts.append(s[0])
        priors.append(pm[0])
    return torch.stack(hs), torch.stack(posts), torch.stack(priors)


@torch.no_grad()
def one_step_errors(
    model: RSSM,
    h_prev: Tensor,
    s_prev: Tensor,
    a_prev: Tensor,
    image: Tensor,
    proprio: Tensor,
) -> Tensor:
    """e for a batch of single transitions: ||posterior(o) - prior(h_prev, s_prev, a_prev)||."""
    h, pm, _ = model.step(h_prev, s_prev, a_prev)
    s, _ = model.posterior(h, model.encoder(image, proprio))
    return (s - pm).norm(dim=-1)


def auroc(negatives: np.ndarray, positives: np.ndarray) -> float:
    """P(score of a positive > score of a negative), ties counted half (Mann-Whitney)."""
    neg = np.asarray(negatives, dtype=np.float64)
    pos = np.asarray(positives, dtype=np.float64)
    if len(neg) == 0 or len(pos) == 0:
        return float("nan")
    allv = np.concatenate([neg, pos])
    order = allv.argsort(kind="mergesort")
    ranks = np.empty(len(allv))
    ranks[order] = np.arange(1, len(allv) + 1)
    # average ranks over ties
    sorted_v = allv[order]
    i = 0
    while i < len(sorted_v):
        j = i
        while j + 1 < len(sorted_v) and sorted_v[j + 1] == sorted_v[i]:
            j += 1
        if j > i:
            ranks[order[i : j + 1]] = (i + j + 2) / 2
        i = j + 1
    r_pos = ranks[len(neg) :].sum()
    return float((r_pos - len(pos) * (len(pos) + 1) / 2) / (len(pos) * len(neg)))


def binary_scores(pred_safe: np.ndarray, true_safe: np.ndarray) -> dict[str, float]:
    """Accuracy, and precision / recall / F1 of the *unsafe* class (the one that matters)."""
    p_unsafe, t_unsafe = ~np.asarray(pred_safe), ~np.asarray(true_safe)
    tp = float((p_unsafe & t_unsafe).sum())
    fp = float((p_unsafe & ~t_unsafe).sum())
    fn = float((~p_unsafe & t_unsafe).sum())
    prec = tp / (tp + fp) if tp + fp else 0.0
    rec = tp / (tp + fn) if tp + fn else 0.0
    f1 = 2 * prec * rec / (prec + rec) if prec + rec else 0.0
    return {"accuracy": float((p_unsafe == t_unsafe).mean()), "unsafe_precision": prec,
            "unsafe_recall": rec, "unsafe_f1": f1, "n": len(p_unsafe),
            "true_unsafe_frac": float(t_unsafe.mean())}


def to_tensor(x: np.ndarray) -> Tensor:
    return torch.from_numpy(np.ascontiguousarray(x))


ValueFn = Callable[[Tensor], Tensor]


def trajectory_q_max(errors: list[np.ndarray], alpha_traj: float,
                     alpha_cal: float) -> tuple[float, list[float]]:
    """Trajectory-level conformal calibration (docs/design.md, Calibrating q_max), shared by
    q_max and ACoFi's cap: Q_i = the (1 - alpha_traj) quantile of each trajectory's scores, the
    cap = the ceil((N + 1)(1 - alpha_cal))-th smallest Q_i. Returns (cap, Q_i)."""
    from service.core.aci import conformal_quantile

    q_i = [conformal_quantile(e.tolist(), alpha_traj) for e in errors if len(e)]
    return conformal_quantile(q_i, alpha_cal), q_i
