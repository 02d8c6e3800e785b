"""The graded margin refit and the actor-critic value learner, on small analytic settings."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch
from torch import nn

from training.margin import MarginFitConfig, fit_margin, graded_target
from training.value import ValueLearner, ValueTrainConfig, train_value

pytestmark = pytest.mark.train


def test_graded_target_is_signed_and_saturates() -> None:
    d = np.array([-1.0, -0.25, 0.0, 0.1, 0.25, 0.5, 3.0])
    y = graded_target(d, 0.5)
    np.testing.assert_allclose(y, [-1.0, -0.5, 0.0, 0.2, 0.5, 1.0, 1.0], atol=1e-7)
    assert ((y < 0) == (d < 0)).all()
    with pytest.raises(ValueError, match="positive"):
        graded_target(d, 0.0)


def test_fit_margin_learns_a_distance_shaped_target(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    feats = rng.uniform(-1.5, 1.5, (4000, 4)).astype(np.float32)
    dist = np.hypot(feats[:, 0], feats[:, 1]) - 0.5  # a disc obstacle in the first two coords
    y = graded_target(dist, 0.5)
    head = nn.Sequential(nn.Linear(4, 64), nn.SiLU(), nn.Linear(64, 64), nn.SiLU(),
                         nn.Linear(64, 1))
    torch.manual_seed(0)
    stats = fit_margin(head, torch.from_numpy(feats), torch.from_numpy(y),
                       MarginFitConfig(steps=1500, batch=256, lr=3e-3), tmp_path / "m.jsonl",
                       progress=False)
    assert stats["mae"] < 0.06, stats
    assert stats["sign_accuracy"] > 0.97, stats
    assert (tmp_path / "m.jsonl").read_text().count("\n") >= 5
    with pytest.raises(ValueError, match="targets"):
        fit_margin(head, torch.from_numpy(feats), torch.from_numpy(y[:10]), MarginFitConfig())


def _line_learner(actor: str, steps: int) -> ValueLearner:
    """1-D world: s' = s + 0.1 a, a in [-1, 1]; margin l = s (safe means large s)."""

    def step_fn(h: torch.Tensor, s: torch.Tensor, a: torch.Tensor):
        return h, s + 0.1 * a

    cfg = ValueTrainConfig(steps=steps, batch=128, horizon=2, hidden=32, layers=2, lr=3e-3,
                           warmup_steps=50, gamma_start=0.5, gamma_end=0.9, actor=actor,
                           log_every=50, ckpt_every=10_000)
    return ValueLearner(feat_size=2, deter=1, actions=np.array([[-1.0], [0.0]], np.float32),
                        step_fn=step_fn, margin_fn=lambda z: z[:, 1].clamp(-1, 1),
                        action_low=-1.0, action_high=1.0, cfg=cfg)


def test_ddpg_actor_finds_the_action_outside_the_discrete_set(tmp_path: Path) -> None:
    # the discrete candidates are only "down" and "stay": the best action, +1, is the actor's to
    # find through the model; the distilled actor can only imitate "stay" at best
    bank = torch.stack([torch.zeros(512), torch.linspace(-0.8, 0.8, 512)], 1)
    ddpg = train_value(_line_learner("ddpg", 400), bank, tmp_path / "ddpg", progress=False)
    distill = train_value(_line_learner("distill", 400), bank, tmp_path / "distill",
                          progress=False)
    with torch.no_grad():
        a_ddpg = ddpg.act(bank).mean().item()
        a_distill = distill.act(bank).mean().item()
    assert a_ddpg > 0.5, a_ddpg
    assert a_distill < 0.3, a_distill
    with pytest.raises(ValueError, match="actor"):
        _line_learner("sac", 1)


def test_dubins_tiny_bundle_exports_the_refit_margin(dubins_tiny_bundle: Path) -> None:
    """The bundle's margin is the graded head of margin.pt, not the world model's hinge head."""
    from training.tasks.dubins import PRESETS
    from training.world_model import load_world_model

    work = dubins_tiny_bundle.parent
    state = torch.load(work / "margin.pt", weights_only=False)
    assert state["scale"] == PRESETS["tiny"].margin_scale
    model = load_world_model(work / "world_model.pt")
    feat = torch.randn(6, model.cfg.deter + model.cfg.stoch)
    with torch.no_grad():
        hinge = model.margin_head(feat).squeeze(-1).numpy()
        model.margin_head.load_state_dict(state["head"])
        graded = model.margin_head(feat).squeeze(-1).numpy()
    (out,) = ort.InferenceSession(str(dubins_tiny_bundle / "margin.onnx")).run(
        None, {"feat": feat.numpy()})
    np.testing.assert_allclose(out, graded, rtol=1e-4, atol=1e-5)
    assert not np.allclose(out, hinge, atol=1e-3)
