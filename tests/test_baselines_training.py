"""Training side of the baselines: the ensemble's JRD, the composite critic, ACoFi's scores, the
OOD-penalised backups, and the tiny Dubins bundle that ships them."""

from __future__ import annotations

import itertools
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import onnxruntime as ort
import pytest
import torch
from torch import Tensor, nn

from tests.conftest import ROOT
from training.baselines import (
    CompositeCritic,
    DynamicsEnsemble,
    EnsembleConfig,
    OODScore,
    acofi_scores,
    jrd_floor,
    renyi2_jrd,
    scores,
    split_holdout,
    train_ensemble,
)
from training.value import ValueLearner, ValueTrainConfig

pytestmark = pytest.mark.train


def test_jrd_is_zero_for_agreeing_members_and_grows_with_disagreement() -> None:
    mean = torch.zeros(1, 5, 3)
    logvar = torch.zeros(1, 5, 3)
    assert renyi2_jrd(mean, logvar).item() == pytest.approx(0.0, abs=1e-5)
    out = []
    for gap in (0.1, 0.5, 1.0, 3.0):
        m = mean.clone()
        m[0, :, 0] = torch.linspace(-gap, gap, 5)
        out.append(renyi2_jrd(m, logvar).item())
    assert all(b > a > 0 for a, b in itertools.pairwise(out)), out
    # the order of the members does not matter
    m = torch.randn(2, 5, 4)
    lv = torch.randn(2, 5, 4) * 0.3
    perm = torch.tensor([3, 0, 4, 1, 2])
    torch.testing.assert_close(renyi2_jrd(m, lv), renyi2_jrd(m[:, perm], lv[:, perm]))


def test_jrd_two_members_closed_form() -> None:
    # E = 2, D = 1, unit variances, means +-d: H2(mix) = -log(1/2 N(0; 0, 2) + 1/2 N(2d; 0, 2))
    d = 0.7
    mean = torch.tensor([[[-d], [d]]])
    logvar = torch.zeros(1, 2, 1)
    n = lambda x: np.exp(-x * x / 4) / np.sqrt(4 * np.pi)  # noqa: E731
    h_mix = -np.log(0.5 * n(0.0) + 0.5 * n(2 * d))
    h_each = 0.5 * np.log(4 * np.pi)
    assert renyi2_jrd(mean, logvar).item() == pytest.approx(h_mix - h_each, rel=1e-5)


def test_trained_ensemble_scores_unseen_inputs_higher(tmp_path: Path) -> None:
    torch.manual_seed(0)
    n = 3000
    h = torch.rand(n, 4) * 2 - 1  # the data live in [-1, 1]^4
    s = torch.rand(n, 2) * 2 - 1
    a = torch.rand(n, 1) * 2 - 1
    h_next = torch.tanh(h + 0.3 * s.sum(-1, keepdim=True) * a)
    ens = DynamicsEnsemble(4, 2, 1, EnsembleConfig(members=5, hidden=32, steps=400, batch=256))
    stats = train_ensemble(ens, h, s, a, h_next, tmp_path, progress=False)
    assert len(stats["nll_per_member"]) == 5
    score = OODScore(ens)
    inside = scores(score, h[:500], s[:500], a[:500])
    far = scores(score, h[:500] * 4 + 3, s[:500] * 4, a[:500] * 4)
    # unseen inputs: most score above the in-distribution 95 % quantile (the kind of threshold
    # UNISafe calibrates)
    assert np.mean(far > np.quantile(inside, 0.95)) > 0.8, (np.median(inside), np.median(far))
    assert np.median(far) > 2 * np.median(inside)
    with pytest.raises(ValueError, match="transitions"):
        train_ensemble(ens, h, s, a[:10], h_next, tmp_path, progress=False)


def test_jrd_floor_keeps_a_many_dimensional_score_off_its_ceiling(tmp_path: Path) -> None:
    """A deterministic 48-D target: the members' own variances shrink, and summed over the
    dimensions their small disagreements saturate the JRD near log E; the floor (D x the
    in-distribution disagreement) brings it back into range, still higher on unseen inputs."""
    torch.manual_seed(1)
    n, d = 3000, 48
    h = torch.rand(n, d) * 2 - 1
    s = torch.rand(n, 2) * 2 - 1
    a = torch.rand(n, 1) * 2 - 1
    w = torch.randn(d + 3, d) / 4
    h_next = torch.tanh(torch.cat([h, s, a], -1) @ w)
    ens = DynamicsEnsemble(d, 2, 1, EnsembleConfig(members=5, hidden=64, steps=500, batch=256,
                                                    min_logvar=-12.0))
    train_ensemble(ens, h, s, a, h_next, tmp_path, progress=False)
    ceiling = np.log(5)
    raw = scores(OODScore(ens), h[:500], s[:500], a[:500])
    floor = jrd_floor(ens, h, s, a, factor=1.0)
    assert floor.shape == (d,) and bool((floor > 0).all())
    score = OODScore(ens, floor)
    inside = scores(score, h[:500], s[:500], a[:500])
    far = scores(score, h[:500] * 3 + 2, s[:500] * 3, a[:500] * 3)
    assert np.median(raw) > 0.4 * ceiling, np.median(raw)
    assert np.median(inside) < 0.5 * np.median(raw), (np.median(inside), np.median(raw))
    assert np.mean(far > np.quantile(inside, 0.95)) > 0.8, (np.median(inside), np.median(far))


def test_holdout_split_of_the_training_episodes() -> None:
    held, fit = split_holdout(25, 10)
    assert held == [9, 19] and len(fit) == 23 and not set(held) & set(fit)
    assert split_holdout(3, 10) == ([2], [0, 1])  # tiny presets: the last one
    assert split_holdout(1, 10) == ([0], [0])
    with pytest.raises(ValueError, match="holdout_every"):
        split_holdout(5, 1)


class _Step(nn.Module):
    def forward(self, h: Tensor, s: Tensor, a: Tensor) -> tuple[Tensor, Tensor]:
        return h, s + 0.1 * a


class _Norm(nn.Module):
    def forward(self, feat: Tensor) -> Tensor:
        return (feat.norm(dim=-1) - 1.0).unsqueeze(-1)


def test_composite_critic_and_acofi_scores() -> None:
    g = 0.9
    critic = CompositeCritic(_Step(), _Norm(), _Norm(), deter=0, gamma=g)
    feat = torch.tensor([[-2.0, 0.0], [0.0, 1.5]])
    a = torch.tensor([[1.0, 0.0], [0.0, -1.0]])
    lz = feat.norm(dim=-1) - 1
    want = (1 - g) * lz + g * torch.minimum(lz, (feat + 0.1 * a).norm(dim=-1) - 1)
    torch.testing.assert_close(critic(feat, a), want)
    # a trajectory that follows the model exactly scores 0; one pushed towards the obstacle > 0
    a0 = torch.tensor([[1.0, 0.0]] * 3)
    exact = torch.tensor([[-2.0, 0.0], [-1.9, 0.0], [-1.8, 0.0], [-1.7, 0.0]])
    np.testing.assert_allclose(acofi_scores(critic, _Norm(), _Norm(), exact, a0, g), 0, atol=1e-6)
    pushed = exact.clone()
    pushed[2, 0] += 0.05
    sc = acofi_scores(critic, _Norm(), _Norm(), pushed, a0, g)
    assert sc[1] == pytest.approx(g * 0.05, abs=1e-5) and sc[0] == pytest.approx(0, abs=1e-6)


def test_ood_margin_replaces_l_for_unseen_transitions() -> None:
    def step_fn(h: Tensor, s: Tensor, a: Tensor):
        return h, s + 0.1 * a

    def ood(h: Tensor, s: Tensor, a: Tensor) -> Tensor:
        return a[:, 0].abs()  # only small actions were in the data

    cfg = ValueTrainConfig(steps=1, hidden=8, layers=1)
    learner = ValueLearner(feat_size=2, deter=1, actions=np.array([[-1.0], [0.0], [0.2]]),
                           step_fn=step_fn, margin_fn=lambda z: z[:, 1], action_low=-1.0,
                           action_high=1.0, cfg=cfg, ood_fn=ood, ood_threshold=0.5,
                           ood_penalty=2.0)
    z = torch.tensor([[0.0, 0.7], [0.0, -0.3]])
    cands = learner.actions.unsqueeze(0).expand(2, -1, -1)
    la = learner.transition_margin(z, z[:, 1], cands)
    torch.testing.assert_close(la, torch.tensor([[-2.0, 0.7, 0.7], [-2.0, -0.3, -0.3]]))


def test_tiny_dubins_bundle_ships_the_baselines(dubins_tiny_bundle: Path, tmp_path: Path) -> None:
    from service.bundle.loader import Bundle

    m = Bundle.load(dubins_tiny_bundle).manifest
    assert {"critic", "ood", "unisafe_value"} <= set(m.networks)
    assert m.filter.acofi_q_max is not None and m.filter.acofi_q_max >= 0
    assert m.filter.ood_threshold is not None and np.isfinite(m.filter.ood_threshold)
    # the exported critic is the composite of the exported dynamics, margin and value
    rng = np.random.default_rng(0)
    F = m.latent.feat_size
    D = m.latent.deter_size
    feat = rng.normal(size=(4, F)).astype(np.float32)
    act = rng.uniform(-1.25, 1.25, (4, 1)).astype(np.float32)
    run = lambda role, feeds: ort.InferenceSession(  # noqa: E731
        str(dubins_tiny_bundle / f"{role}.onnx")).run(None, feeds)
    (q,) = run("critic", {"feat": feat, "action": act})
    h2, prior = run("dynamics", {"h": feat[:, :D], "s": feat[:, D:], "action": act})
    v, _ = run("value", {"feat": np.concatenate([h2, prior], 1)})
    (lz,) = run("margin", {"feat": feat})
    g = m.filter.gamma
    np.testing.assert_allclose(q, (1 - g) * lz + g * np.minimum(lz, v), rtol=1e-4, atol=1e-5)
    for mode in ("acofi", "unisafe"):
        out = tmp_path / f"{mode}.json"
        r = subprocess.run(
            [sys.executable, "-m", "clients.drive", "--env", "dubins", "--bundle",
             str(dubins_tiny_bundle), "--filter", mode, "--episodes", "1", "--max-steps", "6",
             "--slip-factor", "1.5", "--json", str(out), "--quiet"],
            capture_output=True, text=True, timeout=300, cwd=ROOT)
        assert r.returncode == 0, r.stderr[-2000:]
        assert json.loads(out.read_text())["filter"] == mode
