"""The safety policy's fine-tune against the pessimistic successor value, on an analytic cliff."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest
import torch
from torch import Tensor, nn

from training.robust_actor import RobustActorConfig, train_robust_actor, worst_offset
from training.value import ValueLearner, ValueTrainConfig

pytestmark = pytest.mark.train


class Cliff(nn.Module):
    """V = tanh(3 (||z|| - 1)): an obstacle disc with a nearly flat safe plateau around it, as a
    learned value's (gradient 0.01 at ||z|| = 2)."""

    def forward(self, z: Tensor) -> Tensor:
        return torch.tanh(3 * (z.norm(dim=-1, keepdim=True) - 1))


def learner() -> ValueLearner:
    def step_fn(h: Tensor, s: Tensor, a: Tensor) -> tuple[Tensor, Tensor]:
        return h, s + 0.3 * a  # no deterministic part: all of feat is perturbed

    cfg = ValueTrainConfig(hidden=32, layers=2, actor="ddpg", seed=0)
    ln = ValueLearner(feat_size=2, deter=0, actions=np.eye(2, dtype=np.float32),
                      step_fn=step_fn, margin_fn=lambda z: Cliff()(z).squeeze(-1),
                      action_low=-1.0, action_high=1.0, cfg=cfg)
    ln.value, ln.target = Cliff(), Cliff()
    return ln


def ring(n: int, radius: float) -> Tensor:
    th = torch.linspace(0, 2 * math.pi, n + 1)[:-1]
    return radius * torch.stack([th.cos(), th.sin()], 1)


def outward(ln: ValueLearner, z: Tensor) -> float:
    with torch.no_grad():
        a = ln.act(z)
    return float((a * z / z.norm(dim=-1, keepdim=True)).sum(-1).mean())


def test_worst_offset_reaches_the_cliff_from_the_plateau() -> None:
    # at ||c|| = 2 the centre's gradient is zero; the ball of radius 1.5 reaches the disc
    ln = learner()
    c = ring(16, 2.0)
    d = worst_offset(ln, c, torch.full((16,), 1.5), steps=5, step_scale=2.5,
                     gen=torch.Generator().manual_seed(0))
    assert torch.all(d.norm(dim=-1) <= 1.5 + 1e-5)
    v = ln.v(ln.value, c + d)
    assert float(v.max()) < 0.0  # every solve got inside the cliff (V at the centre is +1)


def test_fine_tune_moves_the_hand_away_where_the_centre_is_flat(tmp_path: Path) -> None:
    bank = ring(256, 2.0)
    cfg = RobustActorConfig(steps=150, batch=64, pgd_steps=3, radius_low=0.8, radius_high=1.0,
                            lr=3e-3, log_every=50, ckpt_every=50)
    robust = learner()
    stats = train_robust_actor(robust, bank, 1.0, cfg, tmp_path / "robust", progress=False)
    plain = learner()  # the centre's value alone: flat here, so nothing to learn but slowness
    train_robust_actor(plain, bank, 1.0, RobustActorConfig(**{**cfg.__dict__, "worst_weight": 0.0}),
                       tmp_path / "plain", progress=False)
    assert outward(robust, bank) > 0.5  # from about 0 at initialisation
    assert outward(robust, bank) > outward(plain, bank) + 0.5
    assert stats["after"]["v_bar_successor"] > stats["before"]["v_bar_successor"] + 0.3
    assert (tmp_path / "robust" / "robust_actor.pt").is_file()


def test_worst_offset_moves_only_the_stochastic_coordinates() -> None:
    ln = learner()
    ln.deter = 1  # now feat = (h, s): the ball is along s only
    c = torch.tensor([[0.0, 2.0], [2.0, 0.0]])
    d = worst_offset(ln, c, torch.full((2,), 1.5), steps=5, step_scale=2.5,
                     gen=torch.Generator().manual_seed(0))
    assert torch.all(d[:, 0] == 0)
    assert float(d[0, 1]) < -1.0  # straight down towards the disc along s
    assert float(ln.v(ln.value, c + d)[0]) < 0.0
    assert float(ln.v(ln.value, c + d)[1]) > 0.5  # from (2, 0), moving s alone cannot reach it


def test_fine_tune_resumes_from_its_checkpoint(tmp_path: Path) -> None:
    bank = ring(64, 2.0)
    cfg = RobustActorConfig(steps=20, batch=32, pgd_steps=2, log_every=10, ckpt_every=10)
    a = learner()
    train_robust_actor(a, bank, 1.0, cfg, tmp_path, progress=False)
    b = learner()
    stats = train_robust_actor(b, bank, 1.0, cfg, tmp_path, progress=False)  # nothing left to do
    for pa, pb in zip(a.policy.parameters(), b.policy.parameters(), strict=True):
        torch.testing.assert_close(pa, pb)
    assert stats["before"]["mean_speed"] > 0


def test_config_and_q_max_are_checked(tmp_path: Path) -> None:
    with pytest.raises(ValueError, match="worst_weight"):
        RobustActorConfig(worst_weight=1.5)
    with pytest.raises(ValueError, match="radius_low"):
        RobustActorConfig(radius_low=2.0, radius_high=1.0)
    with pytest.raises(ValueError, match="q_max"):
        train_robust_actor(learner(), ring(8, 2.0), math.inf, RobustActorConfig(steps=1),
                           tmp_path, progress=False)
