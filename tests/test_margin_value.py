"""The graded margin refit and the actor-critic value learner, on small analytic settings."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch
from torch import nn

from training.margin import (
    MarginFitConfig,
    fit_linear_margin,
    fit_margin,
    graded_target,
    margin_stage,
)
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


def _label_graded(episodes: int, seed: int) -> tuple[torch.Tensor, ...]:
    """Episodes whose first feature walks towards a failure at 1.0 (a few fail), the other
    eight features noise: the steps-to-failure margin a recording without distances gives."""
    rng = np.random.default_rng(seed)
    feats, targets, groups = [], [], []
    for k in range(episodes):
        stop = rng.uniform(0.3, 1.3)
        x = np.minimum(np.linspace(0.0, stop, 30), 1.2)
        fail = x > 1.0
        d = np.where(fail, -10.0, 1e3)
        if fail.any():
            first = int(np.argmax(fail))
            d[:first] = first - np.arange(first)
        f = np.c_[x, rng.normal(size=(30, 8))].astype(np.float32)
        feats.append(f)
        targets.append(graded_target(d, 10.0))
        groups.append(np.full(30, k))
    return (torch.from_numpy(np.concatenate(feats)), torch.from_numpy(np.concatenate(targets)),
            torch.from_numpy(np.concatenate(groups)))


def test_the_linear_margin_ranks_held_out_frames_before_failures() -> None:
    """Cross-validated ridge on label-graded targets: on episodes it never saw, the frames in
    the band before a failure score below the others, and the head holds the solution in the
    features' own units (no standardisation left outside it)."""
    from service.bundle.quality import auroc

    x, y, g = _label_graded(60, seed=1)
    head = nn.Linear(x.shape[1], 1)
    stats = fit_linear_margin(head, x, y, g, MarginFitConfig(band_fraction=0.2))
    assert stats["ridge"] in MarginFitConfig().ridge and stats["cv_auroc"] > 0.8, stats
    xt, yt, _ = _label_graded(40, seed=2)
    with torch.no_grad():
        pred = head(xt).squeeze(-1)
    band = yt < 1.0
    assert auroc(-pred[~band].numpy(), -pred[band].numpy()) > 0.8
    w = head.weight.detach()[0]
    assert abs(float(w[0])) > 5 * float(w[1:].abs().max())


def test_the_margin_stage_refits_when_the_head_kind_changes(tmp_path: Path) -> None:
    x, y, g = _label_graded(20, seed=3)
    linear = MarginFitConfig(head="linear")
    stats, fitted = margin_stage(tmp_path, nn.Linear(9, 1), 10.0, lambda: (x, y, g), linear,
                                 progress=False)
    assert fitted and stats["head"] == "linear"
    _, again = margin_stage(tmp_path, nn.Linear(9, 1), 10.0, lambda: (x, y, g), linear,
                            progress=False)
    assert not again  # resumed from margin.pt
    mlp_cfg = MarginFitConfig(head="mlp", steps=5, batch=32)
    mlp = nn.Sequential(nn.Linear(9, 8), nn.SiLU(), nn.Linear(8, 1))
    _, refit = margin_stage(tmp_path, mlp, 10.0, lambda: (x, y, g), mlp_cfg, progress=False)
    assert refit  # a linear checkpoint is not loaded into an MLP head
    with pytest.raises(TypeError, match="linear"):
        margin_stage(tmp_path, mlp, 10.0, lambda: (x, y, g), linear, progress=False)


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
