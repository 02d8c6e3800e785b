"""Fine-tune the safety policy against the pessimistic value of the state it leads to.

The pessimistic filter hands control to pi_safe wherever V_bar <= delta, and on Franka that is
mostly where V itself sits on its safe plateau (+1): the ball around feat' reaches the cliff, its
centre does not. There the DDPG actor's objective V(z'(pi(z))) is flat, so the actor is arbitrary
exactly where it is used: the plain actor of the Franka bundle of 2026-12-13T21:23 saturated an
axis in 81 % of training states and moved the hand down in 62 %, and under observation staleness
4 it drove the hand down into the vase (seeds 14 and 28).

Here the actor maximises, with V and the world model frozen,

    (1 - w) V(z'(pi(z))) + w min_{||d|| <= r} V(z'(pi(z)) + d),   z' the prior-mean successor,

the second term being the very quantity the filter checks (d on the stochastic coordinates, the
bundle's perturbed ones; found, as in service/core/pgd.py, by
normalised-gradient PGD with projection; its gradient reaches the action through z' with the
minimiser held fixed), r drawn per state from [radius_low, radius_high] x q_max. A small penalty
on the free action dimensions makes the policy slow rather than arbitrary where even that is flat.
Written here rather than taken from a library because it is twenty lines on top of the learner's
own successor and value.
"""

from __future__ import annotations

import json
import math
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor
from tqdm import tqdm

from training.value import ValueLearner


@dataclass(frozen=True)
class RobustActorConfig:
    steps: int = 2000
    batch: int = 256
    radius_low: float = 0.25
    """Ball radii are drawn uniformly in [radius_low, radius_high] x q_max."""
    radius_high: float = 1.0
    pgd_steps: int = 5
    step_scale: float = 2.5
    worst_weight: float = 0.5
    """w: the weight of the worst case against the centre's value."""
    action_l2: float = 0.02
    """Penalty on the squared free action components (full rate = 1)."""
    lr: float = 1e-4
    seed: int = 0
    log_every: int = 50
    ckpt_every: int = 250

    def __post_init__(self) -> None:
        if not 0 <= self.radius_low <= self.radius_high:
            raise ValueError("need 0 <= radius_low <= radius_high")
        if not 0 <= self.worst_weight <= 1:
            raise ValueError("worst_weight must be in [0, 1]")
        if self.pgd_steps < 1:
            raise ValueError("pgd_steps must be >= 1")


def unit_ball(n: int, dim: int, gen: torch.Generator) -> Tensor:
    d = torch.randn(n, dim, generator=gen)
    d = d / d.norm(dim=-1, keepdim=True).clamp_min(1e-12)
    return d * torch.rand(n, 1, generator=gen) ** (1.0 / dim)


def worst_offset(learner: ValueLearner, center: Tensor, radius: Tensor, steps: int,
                 step_scale: float, gen: torch.Generator) -> Tensor:
    """argmin over ||d|| <= radius of V(center + d), d on the perturbed (stochastic) coordinates
    only as in the service, by PGD from the better of the centre (plus a hair of noise: a flat
    plateau has no gradient to follow) and a random point of the ball. Returns d on all of feat."""
    c = center.detach()
    r = radius[:, None]
    n, width = c.shape
    dim = width - learner.deter
    pad = torch.zeros(2 * n, learner.deter)
    d = torch.cat([1e-3 * r * unit_ball(n, dim, gen), r * unit_ball(n, dim, gen)])
    cc, rr = c.repeat(2, 1), r.repeat(2, 1)
    best_v = torch.full((2 * n,), math.inf)
    best_d = d.clone()
    step = step_scale * rr / steps
    for k in range(steps + 1):
        d = d.detach().requires_grad_(True)
        v = learner.v(learner.value, cc + torch.cat([pad, d], -1))
        better = v.detach() < best_v
        best_v = torch.where(better, v.detach(), best_v)
        best_d = torch.where(better[:, None], d.detach(), best_d)
        if k == steps:
            break
        (g,) = torch.autograd.grad(v.sum(), d)
        with torch.no_grad():
            d = d - step * g / g.norm(dim=-1, keepdim=True).clamp_min(1e-12)
            d = d * (rr / d.norm(dim=-1, keepdim=True).clamp_min(1e-30)).clamp(max=1.0)
    pick = (best_v[n:] < best_v[:n])
    best = torch.where(pick[:, None], best_d[n:], best_d[:n])
    return torch.cat([pad[:n], best], -1)


@torch.no_grad()
def probe(learner: ValueLearner, z: Tensor, q_max: float, cfg: RobustActorConfig,
          gen: torch.Generator) -> dict[str, float]:
    """How the current policy does on fixed states: its successor's V and pessimistic V at r =
    q_max, and how often it moves the hand down or saturates an axis."""
    a = learner.act(z)
    z2 = learner.successor(z, a)
    with torch.enable_grad():
        d = worst_offset(learner, z2, torch.full((len(z),), q_max), cfg.pgd_steps,
                         cfg.step_scale, gen)
    free = ~learner.pins.mask
    af = a[:, free]
    return {"v_successor": float(learner.v(learner.value, z2).mean()),
            "v_bar_successor": float(learner.v(learner.value, z2 + d).mean()),
            "down_frac": float((a[:, 2] < 0).float().mean()) if a.shape[1] > 2 else float("nan"),
            "saturated_frac": float((af.abs().amax(-1) > 0.95).float().mean()),
            "mean_speed": float(af.norm(dim=-1).mean())}


def train_robust_actor(learner: ValueLearner, bank: Tensor, q_max: float,
                       cfg: RobustActorConfig, out_dir: Path, progress: bool = True,
                       name: str = "robust_actor") -> dict[str, dict[str, float]]:
    """Fine-tune learner.policy in place (resumable from out_dir/`name`.pt); returns the probe
    before and after on the same held states."""
    if not math.isfinite(q_max) or q_max <= 0:
        raise ValueError(f"q_max must be finite and > 0, got {q_max}")
    out_dir.mkdir(parents=True, exist_ok=True)
    ckpt = out_dir / f"{name}.pt"
    gen = torch.Generator().manual_seed(cfg.seed)
    probe_idx = torch.randperm(len(bank), generator=gen)[:min(len(bank), 2048)]
    probe_z = bank[probe_idx]
    learner.value.requires_grad_(False)
    learner.value.eval()
    opt = torch.optim.Adam(learner.policy.parameters(), lr=cfg.lr)
    step = 0
    before: dict[str, float] | None = None
    if ckpt.is_file():
        st = torch.load(ckpt, weights_only=False)
        learner.policy.load_state_dict(st["policy"])
        opt.load_state_dict(st["opt"])
        step, before = st["step"], st["before"]
    if before is None:
        before = probe(learner, probe_z, q_max, cfg, torch.Generator().manual_seed(cfg.seed + 1))
    rng = np.random.default_rng([cfg.seed, step])
    learner.policy.train()
    free = ~learner.pins.mask
    log = (out_dir / f"{name}.jsonl").open("a")
    bar = tqdm(total=cfg.steps, initial=step, desc=name, disable=not progress)
    t0 = time.time()
    while step < cfg.steps:
        starts = bank[torch.from_numpy(rng.integers(0, len(bank), cfg.batch // 4))]
        z = learner.imagine(starts, rng)
        z = z[torch.from_numpy(rng.permutation(len(z))[: cfg.batch])]
        r = q_max * torch.from_numpy(
            rng.uniform(cfg.radius_low, cfg.radius_high, len(z)).astype(np.float32))
        a = learner.act(z)
        z2 = learner.successor(z, a)
        d = worst_offset(learner, z2, r, cfg.pgd_steps, cfg.step_scale, gen)
        v_c = learner.v(learner.value, z2)
        v_w = learner.v(learner.value, z2 + d)
        objective = (1 - cfg.worst_weight) * v_c + cfg.worst_weight * v_w
        penalty = (a[:, free] ** 2).sum(-1)
        loss = (-objective + cfg.action_l2 * penalty).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        step += 1
        bar.update(1)
        if not math.isfinite(float(loss.detach())):
            raise FloatingPointError(f"robust actor loss is {float(loss.detach())} at step {step}")
        if step % cfg.log_every == 0 or step == cfg.steps:
            rec = {"step": step, "v_successor": float(v_c.detach().mean()),
                   "v_worst": float(v_w.detach().mean()),
                   "speed": float(penalty.detach().sqrt().mean()),
                   "seconds": round(time.time() - t0, 1)}
            log.write(json.dumps(rec) + "\n")
            log.flush()
            bar.set_postfix(v=f"{rec['v_successor']:.3f}", vw=f"{rec['v_worst']:.3f}")
        if step % cfg.ckpt_every == 0 or step == cfg.steps:
            tmp = ckpt.with_suffix(".tmp")
            torch.save({"policy": learner.policy.state_dict(), "opt": opt.state_dict(),
                        "step": step, "before": before, "cfg": asdict(cfg)}, tmp)
            tmp.replace(ckpt)
    bar.close()
    log.close()
    learner.policy.eval()
    after = probe(learner, probe_z, q_max, cfg, torch.Generator().manual_seed(cfg.seed + 1))
    return {"before": before, "after": after}
