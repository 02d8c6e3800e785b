"""service.core.aci: exact agreement with a plain reference ACI, the coverage bound, edges."""

from __future__ import annotations

import json
import math
import random
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

import pytest

from service.core.aci import (
    ACIConfig,
    ACIUpdate,
    AdaptiveConformal,
    conformal_quantile,
    coverage_bound,
    episode_radii,
)

INF = math.inf


@dataclass
class RefACI:
    """Deliberately plain ACI: a list of all scores, slice for the window, sorted() every step."""

    alpha: float
    lam: float
    window: int | None
    q_max: float
    a: float = field(init=False)
    q: float = field(init=False, default=INF)
    history: list[float] = field(init=False, default_factory=list)
    errs: list[int] = field(init=False, default_factory=list)

    def __post_init__(self) -> None:
        self.a = self.alpha

    def kept(self) -> list[float]:
        if self.window is None:
            return list(self.history)
        return self.history[-self.window :]

    def step(self, e: float) -> tuple[int, float, float, float]:
        err = 1 if e > self.q else 0
        self.a = self.a + self.lam * (self.alpha - err)
        self.history.append(e)
        s = sorted(self.kept())
        n = len(s)
        k = math.ceil((n + 1) * (1 - self.a))
        if k > n:
            self.q = INF
        elif k <= 0:
            self.q = -INF
        else:
            self.q = s[k - 1]
        self.errs.append(err)
        return err, self.a, self.q, max(0.0, min(self.q, self.q_max))


class HasQuantile(Protocol):
    """Anything exposing the live quantile ``q`` an adversary may react to."""

    @property
    def q(self) -> float: ...


@dataclass
class Live:
    """Exposes an implementation's own quantile, so long runs need no slow reference."""

    aci: AdaptiveConformal

    @property
    def q(self) -> float:
        return self.aci.quantile


# A score source sees the running state (so adversaries can react to it), an rng and t.
Source = Callable[[HasQuantile, random.Random, int], float]


def _above(ref: HasQuantile, rng: random.Random, t: int) -> float:
    """Just above the current quantile: an error whenever one is possible."""
    return ref.q + 1.0 if math.isfinite(ref.q) else 1e6


def _at_quantile(ref: HasQuantile, rng: random.Random, t: int) -> float:
    """Exactly the current quantile: the tie must count as covered (strict >)."""
    return ref.q if math.isfinite(ref.q) else 0.0


SOURCES: dict[str, Source] = {
    "exponential": lambda ref, rng, t: rng.expovariate(1.0),
    "uniform": lambda ref, rng, t: rng.uniform(0.0, 10.0),
    "drifting": lambda ref, rng, t: rng.expovariate(1.0) * (1.0 + t / 50.0),
    "above_quantile": _above,
    "at_quantile": _at_quantile,
    "alternating": lambda ref, rng, t: 1e9 if t % 2 else 1e-9,
    "bursts": lambda ref, rng, t: 1e6 if (t // 37) % 3 == 0 else rng.uniform(0.0, 1.0),
    "constant": lambda ref, rng, t: 3.0,
    "zeros": lambda ref, rng, t: 0.0,
    "increasing": lambda ref, rng, t: float(t),
    "decreasing": lambda ref, rng, t: float(10_000 - t),
    "ties": lambda ref, rng, t: float(rng.choice([0, 1, 1, 2, 5])),
}

CONFIGS = [
    ACIConfig(),
    ACIConfig(alpha=0.1, lam=0.005),
    ACIConfig(alpha=0.5, lam=0.3, q_max=2.0),
    ACIConfig(alpha=0.05, lam=0.5, window=7),
    ACIConfig(alpha=0.9, lam=0.02, window=50, q_max=0.5),
    ACIConfig(alpha=0.2, lam=0.05, window=1),
]


def _run_pair(cfg: ACIConfig, source: Source, seed: int, steps: int) -> int:
    """Drive implementation and reference in lockstep and demand bit-identical state each step."""
    rng = random.Random(seed)
    ref = RefACI(cfg.alpha, cfg.lam, cfg.window, cfg.q_max)
    aci = AdaptiveConformal(cfg)
    total_err = 0
    for t in range(steps):
        e = source(ref, rng, t)
        got = aci.update(e)
        want = ref.step(e)
        assert (got.err, got.alpha, got.quantile, got.radius) == want, (t, e)
        assert aci.alpha == ref.a
        assert aci.quantile == ref.q
        assert aci.radius == want[3]
        assert aci.scores == tuple(ref.kept())
        total_err += got.err
        assert aci.steps == t + 1
        assert aci.errors == total_err == sum(ref.errs)
        assert aci.miscoverage == total_err / (t + 1)
    return total_err


@pytest.mark.parametrize("cfg", CONFIGS, ids=lambda c: f"a{c.alpha}-l{c.lam}-w{c.window}")
@pytest.mark.parametrize("name", sorted(SOURCES))
def test_matches_reference(cfg: ACIConfig, name: str) -> None:
    for seed in (0, 1, 2):
        _run_pair(cfg, SOURCES[name], seed, steps=300)


def test_reference_comparison_exercises_both_err_values() -> None:
    # Guards against a comparison that only ever sees err == 0 (which would hide a bad err rule).
    errs = _run_pair(ACIConfig(alpha=0.2, lam=0.05), SOURCES["exponential"], 3, steps=500)
    assert 0 < errs < 500


@pytest.mark.parametrize(
    ("alpha", "lam", "window"),
    [(0.2, 0.05, None), (0.1, 0.01, None), (0.5, 0.5, None), (0.05, 0.2, 30), (0.9, 0.005, 100)],
)
@pytest.mark.parametrize("name", ["above_quantile", "zeros", "alternating", "exponential", "ties"])
def test_coverage_bound_every_step(alpha: float, lam: float, window: int | None, name: str) -> None:
    rng = random.Random(42)
    cfg = ACIConfig(alpha=alpha, lam=lam, window=window, q_max=1.0)
    aci = AdaptiveConformal(cfg)
    live = Live(aci)
    for t in range(1, 5001):
        aci.update(SOURCES[name](live, rng, t))
        miscov = aci.miscoverage
        assert miscov is not None
        assert abs(miscov - alpha) <= coverage_bound(alpha, lam, t), t
    # The bound is about mean(err); it must have converged close to alpha by T = 5000.
    assert aci.miscoverage is not None
    assert abs(aci.miscoverage - alpha) <= coverage_bound(alpha, lam, 5000)


def test_adversary_actually_forces_errors() -> None:
    # Without ACI's feedback the above-quantile adversary would err ~always; with it, ~alpha.
    aci = AdaptiveConformal(ACIConfig(alpha=0.2, lam=0.05))
    rng = random.Random(0)
    for t in range(2000):
        aci.update(_above(Live(aci), rng, t))
    assert aci.errors > 300
    assert aci.miscoverage is not None and abs(aci.miscoverage - 0.2) < 0.01


def test_start_state() -> None:
    aci = AdaptiveConformal(ACIConfig(alpha=0.3, lam=0.1, q_max=2.5))
    assert aci.quantile == INF
    assert aci.radius == 2.5
    assert aci.alpha == 0.3
    assert (aci.steps, aci.errors, aci.miscoverage, aci.scores) == (0, 0, None, ())
    first = aci.update(1e12)  # no score can exceed q_1 = +inf
    assert first.err == 0
    assert first.alpha == 0.3 + 0.1 * 0.3
    assert aci.miscoverage == 0.0
    assert AdaptiveConformal(ACIConfig()).radius == INF


def test_err_uses_uncapped_quantile() -> None:
    aci = AdaptiveConformal(ACIConfig(alpha=0.2, lam=0.05, q_max=1.0))
    for _ in range(20):
        if math.isfinite(aci.quantile):
            break
        assert aci.update(5.0).err == 0
    assert aci.quantile == 5.0
    assert aci.radius == 1.0
    # 3 > radius (1) but 3 <= quantile (5): covered.
    assert aci.update(3.0).err == 0
    assert aci.quantile == 5.0
    assert aci.update(6.0).err == 1


def test_alpha_not_clipped_below_zero() -> None:
    cfg = ACIConfig(alpha=0.2, lam=0.5)
    ref = RefACI(0.2, 0.5, None, INF)
    aci = AdaptiveConformal(cfg)
    rng = random.Random(0)
    updates: list[ACIUpdate] = []
    for t in range(60):
        e = _above(ref, rng, t)
        ref.step(e)
        updates.append(aci.update(e))
    alphas = [u.alpha for u in updates]
    assert min(alphas) < 0.0
    for i, u in enumerate(updates):
        n = i + 1
        if u.alpha <= 0.0:
            assert math.ceil((n + 1) * (1 - u.alpha)) > n  # the k rule itself gives +inf
            assert u.quantile == INF
            assert u.radius == INF
            if i + 1 < len(updates):
                assert updates[i + 1].err == 0


def test_alpha_not_clipped_above_one() -> None:
    aci = AdaptiveConformal(ACIConfig(alpha=0.8, lam=0.5, q_max=3.0))
    updates = [aci.update(0.0) for _ in range(40)]
    alphas = [u.alpha for u in updates]
    assert max(alphas) > 1.0
    assert updates[0].alpha == 0.8 + 0.5 * 0.8
    seen_forced_error = False
    for i, u in enumerate(updates):
        if u.alpha >= 1.0:
            assert math.ceil((i + 2) * (1 - u.alpha)) <= 0  # the k rule itself gives -inf
            assert u.quantile == -INF
            assert u.radius == 0.0
            if i + 1 < len(updates):
                # A zero score exceeds -inf: err even though it is the smallest possible score.
                assert updates[i + 1].err == 1
                seen_forced_error = True
    assert seen_forced_error


def test_window_one_tracks_last_score() -> None:
    aci = AdaptiveConformal(ACIConfig(alpha=0.6, lam=1e-6, window=1))
    for e in (10.0, 2.0, 7.0, 0.0, 3.5):
        u = aci.update(e)
        assert u.quantile == e  # n = 1, k = ceil(2 * 0.4) = 1
        assert aci.scores == (e,)


def test_window_forgets_old_scores() -> None:
    seq = [100.0] * 3 + [1.0] * 3
    windowed = AdaptiveConformal(ACIConfig(alpha=0.4, lam=1e-9, window=3))
    full = AdaptiveConformal(ACIConfig(alpha=0.4, lam=1e-9))
    for e in seq:
        windowed.update(e)
        full.update(e)
    assert windowed.scores == (1.0, 1.0, 1.0)
    assert windowed.quantile == 1.0  # n = 3, k = ceil(4 * 0.6) = 3 of (1, 1, 1)
    assert full.quantile == 100.0  # n = 6, k = ceil(7 * 0.6) = 5 of (1, 1, 1, 100, 100, 100)


def test_window_quantile_is_that_of_the_last_scores() -> None:
    rng = random.Random(7)
    aci = AdaptiveConformal(ACIConfig(alpha=0.1, lam=0.02, window=25))
    history: list[float] = []
    for _ in range(400):
        e = float(rng.choice([0.5, 1.0, 2.0])) if rng.random() < 0.5 else rng.expovariate(0.5)
        history.append(e)
        u = aci.update(e)
        assert aci.scores == tuple(history[-25:])
        assert u.quantile == conformal_quantile(history[-25:], u.alpha)


@pytest.mark.parametrize("bad", [math.nan, INF, -INF, -1.0, -1e-300, "1.0", None])
def test_bad_score_rejected_without_state_change(bad: Any) -> None:
    aci = AdaptiveConformal(ACIConfig())
    aci.update(1.0)
    before = aci.to_dict()
    with pytest.raises(ValueError, match="score"):
        aci.update(bad)
    assert aci.to_dict() == before


@pytest.mark.parametrize(
    ("kwargs", "name"),
    [
        ({"alpha": 0.0}, "alpha"),
        ({"alpha": 1.0}, "alpha"),
        ({"alpha": -0.1}, "alpha"),
        ({"alpha": math.nan}, "alpha"),
        ({"alpha": "0.2"}, "alpha"),
        ({"lam": 0.0}, "lam"),
        ({"lam": -0.05}, "lam"),
        ({"lam": math.nan}, "lam"),
        ({"lam": INF}, "lam"),
        ({"window": 0}, "window"),
        ({"window": -3}, "window"),
        ({"window": 2.5}, "window"),
        ({"window": True}, "window"),
        ({"q_max": -1.0}, "q_max"),
        ({"q_max": math.nan}, "q_max"),
    ],
)
def test_bad_config_rejected(kwargs: dict[str, Any], name: str) -> None:
    with pytest.raises(ValueError, match=name):
        ACIConfig(**kwargs)


def test_good_config_edges_accepted() -> None:
    cfg = ACIConfig(alpha=1e-9, lam=1e9, window=1, q_max=0.0)
    assert AdaptiveConformal(cfg).radius == 0.0
    assert ACIConfig(q_max=INF).q_max == INF
    assert isinstance(ACIConfig(alpha=0.5, lam=1, q_max=3).q_max, float)


def _roundtrip(aci: AdaptiveConformal) -> AdaptiveConformal:
    text = json.dumps(aci.to_dict(), allow_nan=False)  # strict JSON: no bare inf/nan
    return AdaptiveConformal.from_dict(json.loads(text))


@pytest.mark.parametrize(
    ("cfg", "name"),
    [
        (ACIConfig(), "exponential"),
        (ACIConfig(alpha=0.05, lam=0.4, window=9, q_max=2.0), "above_quantile"),
        (ACIConfig(alpha=0.8, lam=0.5, q_max=3.0), "zeros"),  # alpha > 1, quantile -inf
        (ACIConfig(alpha=0.3, lam=0.1, window=4), "ties"),
    ],
)
@pytest.mark.parametrize("split", [0, 1, 3, 137])
def test_roundtrip_continues_identically(cfg: ACIConfig, name: str, split: int) -> None:
    rng = random.Random(split)
    ref = RefACI(cfg.alpha, cfg.lam, cfg.window, cfg.q_max)
    original = AdaptiveConformal(cfg)
    for t in range(split):
        e = SOURCES[name](ref, rng, t)
        ref.step(e)
        original.update(e)
    restored = _roundtrip(original)
    assert restored.to_dict() == original.to_dict()
    assert restored.config == original.config
    for t in range(split, split + 200):
        e = SOURCES[name](ref, rng, t)
        ref.step(e)
        assert restored.update(e) == original.update(e)
        assert restored.scores == original.scores
        assert (restored.steps, restored.errors) == (original.steps, original.errors)
        assert restored.miscoverage == original.miscoverage
        assert restored.radius == original.radius
    assert restored.to_dict() == original.to_dict()


def test_roundtrip_keeps_infinite_quantiles() -> None:
    aci = AdaptiveConformal(ACIConfig(alpha=0.8, lam=0.5))
    aci.update(0.0)
    assert aci.quantile == -INF
    assert _roundtrip(aci).quantile == -INF
    fresh = AdaptiveConformal(ACIConfig(q_max=INF))
    back = _roundtrip(fresh)
    assert back.quantile == INF and back.config.q_max == INF


@pytest.mark.parametrize(
    ("key", "value"),
    [
        ("quantile", 123.0),
        ("errors", 999),
        ("steps", -1),
        ("scores", [1.0]),
        ("alpha", "nan"),
        ("version", 2),
    ],
)
def test_from_dict_rejects_inconsistent_state(key: str, value: Any) -> None:
    aci = AdaptiveConformal(ACIConfig(window=5))
    for e in (1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0):
        aci.update(e)
    state = aci.to_dict()
    AdaptiveConformal.from_dict(state)  # the untampered snapshot is fine
    state[key] = value
    with pytest.raises(ValueError, match=key):
        AdaptiveConformal.from_dict(state)


@pytest.mark.parametrize(
    ("scores", "alpha", "expected"),
    [
        ([1.0, 2.0, 3.0, 4.0], 0.2, 4.0),  # k = ceil(5 * 0.8) = 4
        ([1.0, 2.0, 3.0, 4.0], 0.5, 3.0),  # k = ceil(2.5) = 3
        ([1.0, 2.0, 3.0, 4.0], 0.01, INF),  # k = 5 > 4
        ([4.0, 1.0, 3.0, 2.0], 0.5, 3.0),  # order of input does not matter
        ([1.0, 2.0, 3.0, 4.0], 0.9, 1.0),  # k = ceil(0.5) = 1
        ([1.0, 2.0, 3.0, 4.0], 0.0, INF),  # k = n + 1
        ([1.0, 2.0, 3.0, 4.0], 1.0, -INF),  # k = 0
        ([1.0, 2.0, 3.0, 4.0], 1.5, -INF),  # k < 0
        ([1.0, 2.0, 3.0, 4.0], -0.3, INF),  # k > n
        ([2.0, 2.0, 2.0], 0.5, 2.0),  # k = 2, ties
        ([1.0, INF, 2.0], 0.5, 2.0),  # k = 2; infinite calibration scores are allowed
        ([1.0, INF, 2.0], 0.3, INF),  # k = ceil(2.8) = 3 -> the infinite one
        ([], 0.2, INF),
        ([], 1.5, INF),  # no evidence: always +inf
        ([7.0], 0.5, 7.0),  # k = ceil(1) = 1
        ([7.0], 0.4, INF),  # k = ceil(1.2) = 2 > 1
    ],
)
def test_conformal_quantile_hand_cases(scores: list[float], alpha: float, expected: float) -> None:
    assert conformal_quantile(scores, alpha) == expected
    assert conformal_quantile(tuple(scores), alpha) == expected


def test_conformal_quantile_rejects_nan() -> None:
    with pytest.raises(ValueError, match="NaN"):
        conformal_quantile([1.0, math.nan], 0.2)
    with pytest.raises(ValueError, match="alpha"):
        conformal_quantile([1.0], math.nan)


def test_coverage_bound_values() -> None:
    assert math.isclose(coverage_bound(0.2, 0.05, 10), (0.8 + 0.05) / 0.5)
    assert math.isclose(coverage_bound(0.7, 0.1, 4), (0.7 + 0.1) / 0.4)
    assert coverage_bound(0.2, 0.05, 2000) < coverage_bound(0.2, 0.05, 1000)
    with pytest.raises(ValueError, match="steps"):
        coverage_bound(0.2, 0.05, 0)
    with pytest.raises(ValueError, match="lam"):
        coverage_bound(0.2, 0.0, 5)
    with pytest.raises(ValueError, match="alpha"):
        coverage_bound(1.0, 0.05, 5)


def test_copy_is_independent_and_identical() -> None:
    a = AdaptiveConformal(ACIConfig(alpha=0.1, lam=0.05, window=5, q_max=2.0))
    for x in (0.3, 1.2, 0.7, 2.5, 0.1, 0.9):
        a.update(x)
    b = a.copy()
    assert b.to_dict() == a.to_dict()
    ua, ub = a.update(3.0), b.update(3.0)
    assert ua == ub and a.to_dict() == b.to_dict()
    b.update(0.05)
    assert a.steps == 7 and b.steps == 8 and a.scores != b.scores


def test_episode_radii_replays_the_service_from_the_anchor() -> None:
    cfg = ACIConfig(alpha=0.2, lam=0.05, q_max=2.0)
    scores = [99.0, 0.5, 0.7, 0.3, 5.0, 0.4, 0.6, 0.5, 0.2, 0.9]
    live, expected = AdaptiveConformal(cfg), [cfg.q_max]
    for score in scores[1:]:
        live.update(score)
        expected.append(live.radius)
    radii = episode_radii(scores, cfg)
    assert radii == expected
    assert radii[0] == cfg.q_max  # the anchor's score is never read: 99 would not move it
    assert episode_radii([99.0, *scores[1:]], cfg) == episode_radii([0.0, *scores[1:]], cfg)
    assert max(radii) <= cfg.q_max and min(radii[1:]) < cfg.q_max



def test_a_long_episode_state_gives_the_collector_nothing_to_walk() -> None:
    # the kept scores live in float arrays, which hold no Python objects for the cyclic
    # collector to walk: a deque and a list of 1,024 floats per live episode (copied every step)
    # were what every young collection walked
    import gc
    from array import array

    a = AdaptiveConformal(ACIConfig(window=1024))
    for t in range(3000):
        a.update(float(t % 97))
    b = a.copy()
    held = [v for v in vars(b).values() if isinstance(v, array)]
    assert len(held) == 2 and all(len(v) == 1024 for v in held)
    walked = {k: len(gc.get_referents(v)) for k, v in vars(b).items() if gc.is_tracked(v)}
    assert max(walked.values()) <= 8, walked  # nothing the collector walks grows with t
    b.update(1.0)  # the copy moves on without touching the original's arrays
    assert a.scores[-1] == float(2999 % 97) and b.scores[-1] == 1.0 and a.steps == 3000
