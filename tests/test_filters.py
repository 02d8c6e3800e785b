"""The per-step algorithm on the toy bundle, where every number is known in closed form."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from service.bundle.loader import Bundle
from service.core.filters import SafetyFilter
from service.core.latent import LatentModel
from service.core.settings import FilterSettings


@pytest.fixture(scope="module")
def toy_filter(toy_bundle: Path) -> SafetyFilter:
    b = Bundle.load(toy_bundle)
    return SafetyFilter(LatentModel(b), FilterSettings.from_defaults(b.manifest.filter))


def obs(x: float, y: float) -> dict[str, np.ndarray]:
    return {"state": np.array([x, y], dtype=np.float32)}


A = np.array([1.0, 0.0], dtype=np.float32)


def test_first_step_has_no_error_and_full_radius(toy_filter: SafetyFilter) -> None:
    d, state = toy_filter.step(None, obs(-2.0, 0.0), A, "pessimistic", anchor=True)
    assert d.prediction_error is None and d.err is None
    assert d.radius == pytest.approx(0.5)  # q_max: ACI starts at +inf, capped
    assert d.quantile == np.inf
    # s' = (-1.9, 0): V = 0.9, V_bar = 0.9 - 0.5
    assert d.value == pytest.approx(0.9, abs=1e-6)
    assert d.pessimistic_value == pytest.approx(0.4, abs=1e-5)
    assert not d.intervened
    np.testing.assert_array_equal(d.action, A)
    assert state.aci.steps == 0


def test_start_radius_override_applies_only_while_the_quantile_is_infinite(
    toy_bundle: Path,
) -> None:
    b = Bundle.load(toy_bundle)
    f = SafetyFilter(LatentModel(b), FilterSettings.from_defaults(b.manifest.filter,
                                                                  start_radius=0.2))
    d, state = f.step(None, obs(-2.0, 0.0), A, "pessimistic", anchor=True)
    assert d.radius == pytest.approx(0.2) and d.quantile == np.inf
    assert d.pessimistic_value == pytest.approx(0.9 - 0.2, abs=1e-5)
    x = -2.0
    while d.quantile == np.inf:  # the model is exact: scores are 0, then the quantile is 0
        x += 0.1
        d, state = f.step(state, obs(x, 0.0), A, "pessimistic", anchor=False)
        assert d.radius == pytest.approx(0.2 if d.quantile == np.inf else 0.0, abs=1e-6)
    assert state.aci.steps >= 1
    with pytest.raises(ValueError, match="start_radius"):
        FilterSettings.from_defaults(b.manifest.filter, start_radius=-1.0)


def test_prediction_error_is_the_unmodelled_displacement(toy_filter: SafetyFilter) -> None:
    _, st = toy_filter.step(None, obs(-2.0, 0.0), A, "pessimistic", anchor=True)
    # the model predicts (-1.9, 0); the world put the robot at (-1.9, 0.03)
    d, st2 = toy_filter.step(st, obs(-1.9, 0.03), A, "pessimistic", anchor=False)
    assert d.prediction_error == pytest.approx(0.03, abs=1e-6)
    assert d.err == 0  # q_1 = +inf
    assert st2.aci.steps == 1 and st.aci.steps == 0  # the input state is not mutated
    # one score: k = ceil(2 * (1 - alpha_2)) with alpha_2 = 0.2 + 0.05 * 0.2 = 0.21 -> k = 2 > 1
    assert d.quantile == np.inf and d.radius == pytest.approx(0.5)
    assert d.alpha == pytest.approx(0.21)


def test_executed_action_overrides_the_returned_one(toy_filter: SafetyFilter) -> None:
    _, st = toy_filter.step(None, obs(-2.0, 0.0), A, "none", anchor=True)
    # the robot really applied (0, 1): the world is at (-2, 0.1), which the model then predicts
    d, _ = toy_filter.step(
        st, obs(-2.0, 0.1), A, "none", anchor=False, executed=np.array([0.0, 1.0], np.float32)
    )
    assert d.prediction_error == pytest.approx(0.0, abs=1e-6)
    d2, _ = toy_filter.step(st, obs(-2.0, 0.1), A, "none", anchor=False)
    assert d2.prediction_error == pytest.approx(np.hypot(0.1, 0.1), abs=1e-6)


def test_modes_decide_on_their_own_value(toy_filter: SafetyFilter) -> None:
    # s' = (-1.2, 0) + ... : from (-1.3, 0) with a = (1, 0), s' = (-1.2, 0): V = 0.2, V_bar = -0.3
    o = obs(-1.3, 0.0)
    d_none, _ = toy_filter.step(None, o, A, "none", anchor=True)
    d_ls, _ = toy_filter.step(None, o, A, "latentsafe", anchor=True)
    d_pess, _ = toy_filter.step(None, o, A, "pessimistic", anchor=True)
    assert not d_none.intervened and d_none.pessimistic_value is None
    assert not d_ls.intervened and d_ls.value == pytest.approx(0.2, abs=1e-6)
    assert d_pess.intervened and d_pess.pessimistic_value == pytest.approx(-0.3, abs=1e-5)
    # the safety action is pi_safe(feat_t) at the current posterior: straight away from the disc
    np.testing.assert_allclose(d_pess.action, [-1.0, 0.0], atol=1e-6)
    # closer still, latentsafe intervenes too
    d_ls2, _ = toy_filter.step(None, obs(-1.05, 0.0), A, "latentsafe", anchor=True)
    assert d_ls2.intervened and d_ls2.value <= 0.0


def test_radius_shrinks_when_the_model_is_right(toy_filter: SafetyFilter) -> None:
    _, st = toy_filter.step(None, obs(-3.0, 0.0), A, "pessimistic", anchor=True)
    x = -3.0
    radii = []
    for _ in range(20):
        x += 0.1
        d, st = toy_filter.step(st, obs(x, 0.0), A, "pessimistic", anchor=False)
        radii.append(d.radius)
    assert radii[0] == pytest.approx(0.5)
    assert radii[-1] < 1e-5  # all scores ~0 once the quantile is finite
    assert d.pessimistic_value == pytest.approx(d.value - d.radius, abs=1e-5)


def test_unknown_mode_is_refused(toy_filter: SafetyFilter) -> None:
    with pytest.raises(ValueError):
        toy_filter.step(None, obs(-2, 0), A, "nosuch", anchor=True)


def test_warm_start_comes_from_the_bundle_unless_overridden(toy_bundle: Path) -> None:
    """The manifest's pgd_warm_start is the default; an explicit setting wins either way."""
    d = Bundle.load(toy_bundle).manifest.filter
    assert d.pgd_warm_start is False
    on = d.model_copy(update={"pgd_warm_start": True})
    assert FilterSettings.from_defaults(on).pgd.warm_start is True
    assert FilterSettings.from_defaults(on, warm_start=False).pgd.warm_start is False
    assert FilterSettings.from_defaults(d).pgd.warm_start is False
    assert FilterSettings.from_defaults(d, warm_start=True).pgd.warm_start is True


def test_service_cli_warm_start_is_tri_state(toy_bundle: Path) -> None:
    """No flag leaves the bundle's default in charge; --warm-start / --no-warm-start override."""
    from service.__main__ import parse_args

    base = ["--bundle", str(toy_bundle)]
    assert parse_args(base).filter.warm_start is None
    assert parse_args([*base, "--warm-start"]).filter.warm_start is True
    assert parse_args([*base, "--no-warm-start"]).filter.warm_start is False
