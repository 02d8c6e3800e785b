"""PGD: exact on the toy bundle, never above V, inside the ball, r = 0 free, restarts batched."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from service.bundle.loader import Bundle
from service.core.latent import LatentModel
from service.core.pgd import PessimisticValue, PGDConfig


@pytest.fixture(scope="module")
def toy_model(toy_bundle: Path) -> LatentModel:
    return LatentModel(Bundle.load(toy_bundle))


def test_toy_pgd_is_exact_inside_the_trust_region(toy_model: LatentModel) -> None:
    pgd = PessimisticValue(toy_model.value_and_grad, 2, slice(0, 2), PGDConfig())
    rng = np.random.default_rng(1)
    for _ in range(50):
        c = (rng.normal(size=2) * 1.5).astype(np.float32)
        n = float(np.linalg.norm(c))
        r = float(rng.uniform(0.0, 0.95 * n))
        res = pgd(c, r)
        assert res.value == pytest.approx(n - 1, abs=1e-6)
        assert res.pessimistic == pytest.approx(max(n - r, 0.0) - 1.0, abs=2e-6)
        assert res.pessimistic <= res.value


def test_toy_pgd_reaches_the_obstacle_centre_when_the_ball_covers_it(
    toy_model: LatentModel,
) -> None:
    cfg = PGDConfig()
    pgd = PessimisticValue(toy_model.value_and_grad, 2, slice(0, 2), cfg)
    c = np.array([0.3, -0.2], dtype=np.float32)
    r = 0.5
    res = pgd(c, r)
    # the minimum is -1 at the origin; fixed-size steps land within one step of it
    assert -1.0 <= res.pessimistic <= -1.0 + cfg.step_scale * r / cfg.steps


class CountingMLP:
    """A random tanh MLP with its analytic input gradient, recording every batch it sees."""

    def __init__(self, dim: int, seed: int = 0, hidden: int = 32) -> None:
        rng = np.random.default_rng(seed)
        self.W1 = rng.normal(size=(dim, hidden)).astype(np.float32) / np.sqrt(dim)
        self.b1 = rng.normal(size=hidden).astype(np.float32)
        self.w2 = rng.normal(size=hidden).astype(np.float32)
        self.calls: list[np.ndarray] = []

    def __call__(self, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        self.calls.append(x.copy())
        z = np.tanh(x @ self.W1 + self.b1)
        v = z @ self.w2
        g = ((1 - z**2) * self.w2) @ self.W1.T
        return v.astype(np.float32), g.astype(np.float32)


@pytest.mark.parametrize("seed", range(5))
def test_pgd_never_exceeds_v_and_stays_in_the_ball(seed: int) -> None:
    dim, P = 12, slice(4, 12)
    f = CountingMLP(dim, seed)
    cfg = PGDConfig(steps=15, restarts=5, seed=seed)
    pgd = PessimisticValue(f, dim, P, cfg)
    rng = np.random.default_rng(100 + seed)
    for _ in range(10):
        c = rng.normal(size=dim).astype(np.float32)
        r = float(rng.uniform(0.05, 2.0))
        f.calls.clear()
        res = pgd(c, r)
        v_center = float(f(c[None])[0][0])
        assert res.value == pytest.approx(v_center, abs=1e-6)
        assert res.pessimistic <= res.value
        assert float(f(res.worst[None])[0][0]) == pytest.approx(res.pessimistic, abs=1e-5)
        calls = f.calls[:-2]
        assert len(calls) == cfg.steps + 1  # one batched call per iterate
        for X in calls:
            assert X.shape == (cfg.restarts, dim)  # restarts batched in one call
            np.testing.assert_array_equal(X[:, :4], np.repeat(c[None, :4], cfg.restarts, 0))
            assert np.linalg.norm(X[:, P] - c[P], axis=1).max() <= r * (1 + 1e-5)
        assert res.iterations == cfg.steps


def test_pgd_finds_lower_values_than_the_centre() -> None:
    f = CountingMLP(6, seed=3)
    pgd = PessimisticValue(f, 6, slice(0, 6), PGDConfig())
    c = np.zeros(6, dtype=np.float32)
    res = pgd(c, 1.0)
    g = f(c[None])[1][0]
    # at least as good as one exact step along -grad to the sphere (first order)
    first_order = float(f((c - g / np.linalg.norm(g))[None])[0][0])
    assert res.pessimistic <= first_order + 1e-6
    assert res.pessimistic < res.value - 0.1


def test_zero_radius_costs_one_call() -> None:
    f = CountingMLP(6)
    pgd = PessimisticValue(f, 6, slice(0, 6), PGDConfig())
    res = pgd(np.ones(6, dtype=np.float32), 0.0)
    assert len(f.calls) == 1 and f.calls[0].shape == (1, 6)
    assert res.pessimistic == res.value and res.iterations == 0


def test_same_inputs_same_answer() -> None:
    f = CountingMLP(8, seed=4)
    a = PessimisticValue(f, 8, slice(0, 8), PGDConfig(seed=7))
    b = PessimisticValue(f, 8, slice(0, 8), PGDConfig(seed=7))
    c = np.linspace(-1, 1, 8).astype(np.float32)
    assert a(c, 0.7).pessimistic == b(c, 0.7).pessimistic


def test_warm_start_uses_the_previous_offset() -> None:
    f = CountingMLP(8, seed=5)
    pgd = PessimisticValue(f, 8, slice(0, 8), PGDConfig(warm_start=True, steps=4))
    c = np.zeros(8, dtype=np.float32)
    offset = np.ones(8, dtype=np.float32)
    f.calls.clear()
    pgd(c, 0.5, warm_offset=offset)
    start = f.calls[0][1]
    np.testing.assert_allclose(start, offset / np.linalg.norm(offset) * 0.5, rtol=1e-6)


def test_config_rejects_nonsense() -> None:
    with pytest.raises(ValueError):
        PGDConfig(steps=-1)
    with pytest.raises(ValueError):
        PGDConfig(restarts=0)
    with pytest.raises(ValueError):
        PGDConfig(step_scale=0.0)
