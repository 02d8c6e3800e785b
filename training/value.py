"""Safety value and safety policy by RL in the world model's imagination (discrete actions).

V(z) = (1 - gamma) l(z) + gamma min(l(z), max_a V(z'_a)), with z'_a the prior-mean successor of z
under action a: the same kind of feature the service evaluates V on. Training points are posterior
features from the data and the prior features met along short imagined rollouts from them (so V
is fitted where the service queries it: feat' is always a prior feature). A gamma = 0 warm-up
fits V to the margin l; gamma then anneals towards gamma_end with log(1 - gamma) linear.

A small discrete action set backs up the max (LatentSafe's authors found DDQN on three actions
more reliable than DDPG for Dubins). The continuous policy MLP is trained one of two ways:
`actor = "distill"` regresses it onto argmax_a V(z'_a) (Dubins exports a greedy graph instead);
`actor = "ddpg"` is actor-critic in imagination for many-dimensional actions (Franka): the actor
maximises V(z'(pi(z))) through the frozen, differentiable dynamics, and its action joins the
discrete candidates in the backup's max, so the critic improves wherever the actor finds better
than the fixed set.
"""

from __future__ import annotations

import copy
import json
import math
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np
import torch
from torch import Tensor, nn
from tqdm import tqdm

from training.export import MLP

StepFn = Callable[[Tensor, Tensor, Tensor], tuple[Tensor, Tensor]]
"""(h, s, a) -> (h', prior mean of s'): the frozen world model's imagination step."""


@dataclass(frozen=True)
class ValueTrainConfig:
    steps: int = 6000
    batch: int = 256
    horizon: int = 8
    hidden: int = 256
    layers: int = 3
    lr: float = 3e-4
    warmup_steps: int = 500
    gamma_start: float = 0.5
    gamma_end: float = 0.9999
    tau: float = 0.01
    epsilon: float = 0.5
    """Probability of a random action along imagined rollouts (coverage beyond the greedy path)."""
    margin_clip: float | None = 1.0
    """Backups use clamp(l, -c, c): the hinge-trained margin is unbounded on the safe side (about
    2 to 3 far from the obstacle), and a bounded l lets failures propagate in fewer backups."""
    actor: str = "distill"
    """"distill" (regress onto the best discrete action) or "ddpg" (maximise V via the model)."""
    pinned: tuple[float | None, ...] = ()
    """Per action dimension, a value the policy always outputs (None: learned; empty: all
    learned). An actor that maximises V through the model exploits every dimension the data never
    varied, where the model's prediction is extrapolation: Franka pins the rotation (the data never
    rotates) and keeps the gripper closed (opening drops the carried globe)."""
    band_fraction: float = 0.0
    """Where fewer than this fraction of the bank lies before or at a failure, start that share
    of the imagined rollouts there (`train_value`'s weights): the few failures of a recording
    are where the backups must reach."""
    seed: int = 0
    log_every: int = 50
    ckpt_every: int = 1000


class ActionPins(nn.Module):
    """a -> a with the pinned dimensions replaced by their values (exported with the policy)."""

    def __init__(self, pinned: tuple[float | None, ...], action_size: int) -> None:
        super().__init__()
        if pinned and len(pinned) != action_size:
            raise ValueError(f"pinned has {len(pinned)} entries for {action_size}-D actions")
        mask = [p is not None for p in pinned] or [False] * action_size
        self.register_buffer("mask", torch.tensor(mask))
        self.register_buffer("value", torch.tensor([p or 0.0 for p in pinned] or mask,
                                                   dtype=torch.float32))

    def forward(self, a: Tensor) -> Tensor:
        return torch.where(self.mask, self.value, a)


def gamma_at(step: int, cfg: ValueTrainConfig) -> float:
    if step < cfg.warmup_steps:
        return 0.0
    frac = min(1.0, (step - cfg.warmup_steps) / max(1, cfg.steps - cfg.warmup_steps) * 1.5)
    lo, hi = math.log(1 - cfg.gamma_start), math.log(1 - cfg.gamma_end)
    return 1.0 - math.exp(lo + frac * (hi - lo))


class ValueLearner:
    def __init__(
        self,
        feat_size: int,
        deter: int,
        actions: np.ndarray,
        step_fn: StepFn,
        margin_fn: Callable[[Tensor], Tensor],
        action_low: float,
        action_high: float,
        cfg: ValueTrainConfig,
        ood_fn: Callable[[Tensor, Tensor, Tensor], Tensor] | None = None,
        ood_threshold: float = math.inf,
        ood_penalty: float = 1.0,
    ) -> None:
        """`ood_fn(h, s, a)` (UNISafe): where its score exceeds `ood_threshold`, the margin of
        that transition is -ood_penalty, so the value learns to avoid what the data never
        showed."""
        if cfg.actor not in ("distill", "ddpg"):
            raise ValueError(f"actor must be 'distill' or 'ddpg', got {cfg.actor!r}")
        torch.manual_seed(cfg.seed)
        self.cfg = cfg
        self.deter = deter
        self.actions = torch.as_tensor(actions, dtype=torch.float32).reshape(len(actions), -1)
        self.step_fn = step_fn
        self.margin_fn = margin_fn
        self.ood_fn = ood_fn
        self.ood_threshold = ood_threshold
        self.ood_penalty = ood_penalty
        hid = [cfg.hidden] * cfg.layers
        self.value = MLP(feat_size, hid, 1, activation="silu", layer_norm=True)
        self.target = copy.deepcopy(self.value).requires_grad_(False)
        self.policy = MLP(feat_size, hid[:2], self.actions.shape[1], activation="silu",
                          layer_norm=True, final_activation="tanh")
        self.scale = (action_high - action_low) / 2
        self.offset = (action_high + action_low) / 2
        self.pins = ActionPins(cfg.pinned, self.actions.shape[1])
        self.opt = torch.optim.Adam(
            [*self.value.parameters(), *self.policy.parameters()], lr=cfg.lr
        )
        self.step = 0

    def act(self, z: Tensor) -> Tensor:
        return self.pins(self.policy(z) * self.scale + self.offset)

    def successor(self, z: Tensor, a: Tensor) -> Tensor:
        h2, s2 = self.step_fn(z[:, : self.deter], z[:, self.deter :], a)
        return torch.cat([h2, s2], dim=-1)

    def successors(self, z: Tensor) -> Tensor:
        """[N, F] -> [N, nA, F]: prior-mean features after each discrete action."""
        n, na = z.shape[0], self.actions.shape[0]
        h, s = z[:, : self.deter], z[:, self.deter :]
        hr = h.repeat_interleave(na, 0)
        sr = s.repeat_interleave(na, 0)
        ar = self.actions.repeat(n, 1)
        h2, s2 = self.step_fn(hr, sr, ar)
        return torch.cat([h2, s2], dim=-1).reshape(n, na, -1)

    def v(self, net: nn.Module, z: Tensor) -> Tensor:
        return net(z).squeeze(-1)

    @torch.no_grad()
    def imagine(self, starts: Tensor, rng: np.random.Generator) -> Tensor:
        """Starts plus the prior features met along eps-greedy imagined rollouts."""
        feats = [starts]
        z = starts
        for _ in range(self.cfg.horizon):
            nxt = self.successors(z)
            greedy = self.v(self.target, nxt.flatten(0, 1)).reshape(nxt.shape[:2]).argmax(1)
            rand = torch.from_numpy(rng.integers(0, nxt.shape[1], len(z)))
            pick = torch.where(torch.from_numpy(rng.random(len(z)) < self.cfg.epsilon), rand,
                               greedy)
            z = nxt[torch.arange(len(z)), pick]
            feats.append(z)
        return torch.cat(feats)

    def update(self, z: Tensor) -> dict[str, float]:
        cfg = self.cfg
        gamma = gamma_at(self.step, cfg)
        with torch.no_grad():
            lz = self.margin_fn(z)
            if cfg.margin_clip is not None:
                lz = lz.clamp(-cfg.margin_clip, cfg.margin_clip)
            nxt = self.successors(z)
            vn = self.v(self.target, nxt.flatten(0, 1)).reshape(nxt.shape[:2])
            cands = self.actions.unsqueeze(0).expand(len(z), -1, -1)
            if cfg.actor == "ddpg":
                a_pi = self.act(z)
                vn = torch.cat([vn, self.v(self.target, self.successor(z, a_pi))[:, None]], 1)
                cands = torch.cat([cands, a_pi[:, None]], 1)
            la = self.transition_margin(z, lz, cands)
            ya = (1 - gamma) * la + gamma * torch.minimum(la, vn)
            y, arg = ya.max(1)
            a_star = cands[torch.arange(len(z)), arg]
        v = self.v(self.value, z)
        v_loss = ((v - y) ** 2).mean()
        a = self.act(z)
        if cfg.actor == "ddpg":  # through the frozen target critic and model: only the actor moves
            p_loss = -self.v(self.target, self.successor(z, a)).mean()
        else:
            p_loss = ((a - a_star) ** 2).sum(-1).mean() / self.scale**2
        loss = v_loss + 0.1 * p_loss
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        with torch.no_grad():
            for p, tp in zip(self.value.parameters(), self.target.parameters(), strict=True):
                tp.lerp_(p, cfg.tau)
        self.step += 1
        return {"v_loss": float(v_loss.detach()), "p_loss": float(p_loss.detach()), "gamma": gamma,
                "v_mean": float(v.detach().mean()), "unsafe_frac": float((y < 0).float().mean())}

    def transition_margin(self, z: Tensor, lz: Tensor, cands: Tensor) -> Tensor:
        """l per (state, candidate action) [N, K]: l(z), or -penalty where the ensemble says the
        transition is out of distribution."""
        la = lz[:, None].expand(-1, cands.shape[1])
        if self.ood_fn is None:
            return la
        n, k = cands.shape[:2]
        h, s = z[:, : self.deter], z[:, self.deter :]
        score = self.ood_fn(h.repeat_interleave(k, 0), s.repeat_interleave(k, 0),
                            cands.reshape(n * k, -1)).reshape(n, k)
        return torch.where(score > self.ood_threshold, torch.full_like(la, -self.ood_penalty),
                           la)

    def state_dict(self) -> dict:
        return {"value": self.value.state_dict(), "target": self.target.state_dict(),
                "policy": self.policy.state_dict(), "opt": self.opt.state_dict(),
                "step": self.step, "cfg": asdict(self.cfg)}

    def load_state_dict(self, d: dict) -> None:
        self.value.load_state_dict(d["value"])
        self.target.load_state_dict(d["target"])
        self.policy.load_state_dict(d["policy"])
        self.opt.load_state_dict(d["opt"])
        self.step = d["step"]


def train_value(
    learner: ValueLearner, bank: Tensor, out_dir: Path, progress: bool = True,
    name: str = "value", weights: Tensor | None = None,
) -> ValueLearner:
    """Train (or resume) on a bank of posterior features; checkpoints and a log in out_dir
    (`name`.pt, `name`.jsonl: UNISafe's value trains beside the main one)."""
    cfg = learner.cfg
    out_dir.mkdir(parents=True, exist_ok=True)
    ckpt = out_dir / f"{name}.pt"
    if ckpt.is_file():
        learner.load_state_dict(torch.load(ckpt, weights_only=False))
    rng = np.random.default_rng([cfg.seed, learner.step])
    p_start = None
    if weights is not None:
        p_start = weights.double().numpy()
        p_start = p_start / p_start.sum()
    log = (out_dir / f"{name}.jsonl").open("a")
    bar = tqdm(total=cfg.steps, initial=learner.step, desc=name, disable=not progress)
    t0 = time.time()
    while learner.step < cfg.steps:
        pick = (rng.integers(0, len(bank), cfg.batch // 4) if p_start is None
                else rng.choice(len(bank), cfg.batch // 4, p=p_start))
        starts = bank[torch.from_numpy(pick)]
        z = learner.imagine(starts, rng)
        z = z[torch.from_numpy(rng.permutation(len(z))[: cfg.batch])]
        logs = learner.update(z)
        bar.update(1)
        if not math.isfinite(logs["v_loss"]):
            raise FloatingPointError(f"value loss is {logs['v_loss']} at step {learner.step}")
        if learner.step % cfg.log_every == 0 or learner.step == cfg.steps:
            logs.update(step=learner.step, seconds=round(time.time() - t0, 1))
            log.write(json.dumps(logs) + "\n")
            log.flush()
            bar.set_postfix(v=f"{logs['v_loss']:.4f}", g=f"{logs['gamma']:.4f}")
        if learner.step % cfg.ckpt_every == 0 or learner.step == cfg.steps:
            tmp = ckpt.with_suffix(".tmp")
            torch.save(learner.state_dict(), tmp)
            tmp.replace(ckpt)
    bar.close()
    log.close()
    learner.value.eval()
    learner.policy.eval()
    return learner
