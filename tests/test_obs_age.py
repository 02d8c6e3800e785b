"""A declared observation age (`obs_age`): the belief is the posterior at the observed step rolled
forward through the actions executed since, checked against a hand-rolled composition of the
bundle's networks; batches of rows with different ages equal the rows stepped alone; the state
an episode keeps stays bounded; and the wire refuses ages past the maximum."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest
from fastapi.testclient import TestClient

from benchmarks.step_latency import random_action, random_observation
from service.bundle.loader import Bundle
from service.core.filters import SafetyFilter
from service.core.latent import LatentModel
from service.core.settings import FilterSettings
from service.core.state import FilterState, NonFiniteOutputError, StepInput
from service.wire.schema import MAX_OBS_AGE
from tests.conftest import ROOT, TOY, step_body

DUBINS = ROOT / "exported_models" / "dubins"


def _filter(bundle: Path, **kw: object) -> SafetyFilter:
    b = Bundle.load(bundle)
    return SafetyFilter(LatentModel(b), FilterSettings.from_defaults(b.manifest.filter, **kw))


def _one(x: np.ndarray) -> np.ndarray:
    return np.asarray(x, dtype=np.float32)[None]


class HandRolled:
    """The observe and predict steps written out call by call on one episode, from the design:
    the posterior at the newest observed step, the prior there from the posterior before it,
    then the prior rolled to step t, then one step under the nominal action."""

    def __init__(self, m: LatentModel, obs0: dict[str, np.ndarray]) -> None:
        self.m = m
        h = m.initial(1)
        self.post = (h, m.posterior(h, m.embed({k: v[None] for k, v in obs0.items()})))
        self.k = 0
        self.actions: list[np.ndarray] = []
        """a_0, a_1, ...: what was executed at each step."""

    def step(self, t: int, obs: dict[str, np.ndarray], age: int,
             nominal: np.ndarray) -> tuple[float | None, np.ndarray]:
        m, err = self.m, None
        j = t - age
        if j > self.k:
            h, s = self.post
            for a in self.actions[self.k:j]:
                h, s = m.dynamics(h, s, _one(a))
            prior = s
            s = m.posterior(h, m.embed({k: v[None] for k, v in obs.items()}))
            c = m.compared
            err = float(np.linalg.norm(m.feat(h, s)[0, c] - m.feat(h, prior)[0, c]))
            self.post, self.k = (h, s), j
        h, s = self.post
        for a in self.actions[self.k:t]:
            h, s = m.dynamics(h, s, _one(a))
        h2, s2 = m.dynamics(h, s, _one(nominal))
        return err, m.feat(h2, s2)[0]


def _world(bundle: Bundle, steps: int, rng: np.random.Generator
           ) -> tuple[list[dict[str, np.ndarray]], list[np.ndarray]]:
    return ([random_observation(bundle.manifest, rng) for _ in range(steps)],
            [random_action(bundle.manifest, rng) for _ in range(steps)])


AGES = [0, 1, 2, 3, 3, 3, 3, 5, 6, 1, 0, 0, 4, 4, 4, 9, 2, 2, 2]
"""A camera whose latency ramps up (the first steps clamped to t), jumps, drops to none, and
stalls for a while (age 9 at t = 15: older than what was assimilated, no news)."""


@pytest.mark.parametrize("bundle", [TOY, DUBINS], ids=["toy", "dubins"])
def test_rolled_forward_belief_is_the_hand_rolled_composition(bundle: Path) -> None:
    f = _filter(bundle)
    m = f.model
    rng = np.random.default_rng(3)
    observations, actions = _world(m.bundle, len(AGES), rng)
    nominals = [random_action(m.bundle.manifest, rng) for _ in AGES]
    ref = HandRolled(m, observations[0])
    state: FilterState | None = None
    news = 0
    for t, age in enumerate(AGES):
        o = observations[t - age]
        executed = actions[t - 1] if t > 0 else None
        r = f.step_batch([StepInput(state, o, nominals[t], "pessimistic", anchor=t == 0,
                                    executed=executed, age=age)])[0]
        assert not isinstance(r, NonFiniteOutputError)
        d, state = r
        if t == 0:
            want_err, want_feat = None, ref.step(0, o, 0, nominals[0])[1]
        else:
            ref.actions.append(actions[t - 1])
            want_err, want_feat = ref.step(t, o, age, nominals[t])
        assert state.imagined is not None
        np.testing.assert_allclose(state.imagined, want_feat, atol=1e-5, err_msg=f"t={t}")
        assert (d.prediction_error is None) == (want_err is None), t
        if want_err is not None:
            assert d.prediction_error == pytest.approx(want_err, abs=1e-5)
            news += 1
        v = float(m.value(want_feat[None])[0])
        assert d.value == pytest.approx(v, abs=1e-5)
        assert state.pending is None or len(state.pending) <= max(AGES)
    assert 0 < news < len(AGES) - 1  # some steps brought news, some (the stall) none
    assert state.aci.steps == news  # ACI saw one score per observed step, none per stale repeat


def test_toy_belief_in_closed_form() -> None:
    """On the toy model (s' = s + 0.1 a, posterior = the state) an observation 3 steps old plus
    0.1 times the three actions since is the belief; the error is the prior's miss at the
    observed step."""
    f = _filter(TOY)
    a = [np.array(x, dtype=np.float32) for x in ([1, 0], [0, 1], [1, 1], [-1, 0], [0.5, -1])]
    world = [np.array([-3.0, 0.5], dtype=np.float32)]
    for k, ak in enumerate(a):
        slip = np.array([0.02 * k, 0.0], dtype=np.float32)  # the world moves a bit more
        world.append(world[-1] + 0.1 * ak + slip)
    nominal = np.array([0.0, -1.0], dtype=np.float32)
    _, st = f.step(None, {"state": world[0]}, a[0], "latentsafe", anchor=True)
    ages = [0, 1, 2, 3, 3, 3]
    for t in range(1, 6):
        j = t - ages[t]
        d, st = f.step_batch([StepInput(st, {"state": world[j]}, a[t] if t < 5 else nominal,
                                        "latentsafe", anchor=False, executed=a[t - 1],
                                        age=ages[t])])[0]  # type: ignore[misc]
        belief = world[j] + 0.1 * np.sum(a[j:t], axis=0)
        feat = belief + 0.1 * (a[t] if t < 5 else nominal)
        assert st.imagined is not None
        np.testing.assert_allclose(st.imagined, feat, atol=1e-6)
        assert d.value == pytest.approx(float(np.linalg.norm(feat)) - 1.0, abs=1e-6)
        if j == 0:
            assert d.prediction_error is None
        else:  # the prior at j came from the posterior at j - 1 (assimilated the step before)
            miss = world[j] - (world[j - 1] + 0.1 * a[j - 1])
            assert d.prediction_error == pytest.approx(float(np.linalg.norm(miss)), abs=1e-6)


def _agree(d1: object, d2: object) -> None:
    assert d2.intervened == d1.intervened  # type: ignore[attr-defined]
    np.testing.assert_allclose(d2.action, d1.action, atol=1e-5)  # type: ignore[attr-defined]
    for key in ("value", "radius", "threshold", "alpha", "pessimistic_value",
                "prediction_error", "acofi_score", "ood_score"):
        x1, x2 = getattr(d1, key), getattr(d2, key)
        assert (x1 is None) == (x2 is None), key
        if x1 is not None:
            # the ensemble divergence cancels in float32: batch sizes alone move it by 1.5e-5
            # on the Dubins bundle, at an anchor with no age at all
            tol = {"rel": 1e-4} if key == "ood_score" else {"abs": 1e-5}
            assert x2 == pytest.approx(x1, **tol), key
    assert d2.err == d1.err  # type: ignore[attr-defined]


@pytest.mark.parametrize("bundle", [TOY, DUBINS], ids=["toy", "dubins"])
def test_a_batch_of_mixed_ages_equals_the_rows_alone(bundle: Path) -> None:
    f = _filter(bundle, warm_start=True)
    b = f.model.bundle
    rng = np.random.default_rng(7)
    modes = list(f.available())
    E, T = 10, 14
    world = [_world(b, T, rng) for _ in range(E)]
    # row i: a constant latency i % 6 (clamped to t), rows 7.. a latency that moves
    ages = [[min(t, i % 6) if i < 7 else min(t, int(rng.integers(0, 8))) for t in range(T)]
            for i in range(E)]
    single: list[FilterState | None] = [None] * E
    batched: list[FilterState | None] = [None] * E
    compared = 0
    for t in range(T):
        inputs = []
        for i in range(E):
            o = world[i][0][t - ages[i][t]]
            a = world[i][1][t]
            executed = world[i][1][t - 1] if t % 3 == 1 else None  # sometimes the service's own
            mode = modes[i % len(modes)]
            inp = StepInput(single[i], o, a, mode, anchor=t == 0, executed=executed,
                            age=ages[i][t])
            r1 = f.step_batch([inp])[0]
            assert not isinstance(r1, NonFiniteOutputError)
            d1, single[i] = r1
            inputs.append((StepInput(batched[i], o, a, mode, anchor=t == 0, executed=executed,
                                     age=ages[i][t]), d1))
        for i, ((_, d1), res) in enumerate(zip(inputs, f.step_batch([x for x, _ in inputs]),
                                               strict=True)):
            assert not isinstance(res, NonFiniteOutputError)
            d2, batched[i] = res
            _agree(d1, d2)
            s1, s2 = single[i], batched[i]
            assert s1 is not None and s2 is not None
            np.testing.assert_allclose(s2.h, s1.h, atol=1e-5)
            np.testing.assert_allclose(s2.s, s1.s, atol=1e-5)
            assert (s1.pending is None) == (s2.pending is None)
            compared += 1
    assert compared == E * T
    assert len({a for row in ages for a in row}) >= 6  # the batches really mixed ages


def test_age_zero_is_the_undelayed_step() -> None:
    """obs_age 0 is the design's one-step observe: same numbers, nothing kept beyond (h, s)."""
    f = _filter(DUBINS)
    b = f.model.bundle
    rng = np.random.default_rng(11)
    obs, acts = _world(b, 6, rng)
    st0 = st1 = None
    for t in range(6):
        d0, st0 = f.step(st0, obs[t], acts[t], "pessimistic", anchor=t == 0)
        r = f.step_batch([StepInput(st1, obs[t], acts[t], "pessimistic", anchor=t == 0,
                                    age=0)])[0]
        assert not isinstance(r, NonFiniteOutputError)
        d1, st1 = r
        _agree(d0, d1)
        assert st1.pending is None and st1.belief is None


def test_the_kept_actions_are_bounded_and_ages_past_the_maximum_are_refused() -> None:
    f = _filter(TOY, max_obs_age=4)
    o = {"state": np.array([-3.0, 0.0], dtype=np.float32)}
    a = np.array([1.0, 0.0], dtype=np.float32)
    _, st = f.step(None, o, a, "none", anchor=True)
    for t in range(1, 40):
        age = (t * 7) % 5  # 0..4, jumping about
        r = f.step_batch([StepInput(st, o, a, "none", anchor=False, age=age)])[0]
        assert not isinstance(r, NonFiniteOutputError)
        _, st = r
        assert st.pending is None or len(st.pending) <= 4
    with pytest.raises(ValueError, match="age"):
        f.step_batch([StepInput(st, o, a, "none", anchor=False, age=5)])
    with pytest.raises(ValueError, match="max_obs_age"):
        FilterSettings.from_defaults(f.model.bundle.manifest.filter, max_obs_age=MAX_OBS_AGE + 1)


def test_obs_age_over_http(make_client: Callable[..., TestClient]) -> None:
    c = make_client(max_obs_age=3)
    assert c.post("/step", json=step_body("ep-age", 0, (-3.0, 0.0), obs_age=0)).status_code == 200
    # t = 1 with the t = 0 observation (age 1): no news, the belief is o_0 + 0.1 * a_0
    r = c.post("/step", json=step_body("ep-age", 1, (-3.0, 0.0), obs_age=1))
    assert r.status_code == 200, r.text
    d = r.json()["diagnostics"]
    assert d["prediction_error"] is None
    assert d["value"] == pytest.approx(3.0 - 0.2 - 1.0, abs=1e-5)  # (-2.8, 0) after a_nom
    # t = 2, observation of t = 1 where the world really is (-2.9, 0.05): error 0.05
    r = c.post("/step", json=step_body("ep-age", 2, (-2.9, 0.05), obs_age=1))
    d = r.json()["diagnostics"]
    assert d["prediction_error"] == pytest.approx(0.05, abs=1e-5)
    before = c.get("/episodes/ep-age").json()
    for bad, code in ((4, "obs_too_old"), (-1, "invalid_request"), (1.5, "invalid_request"),
                      (True, "invalid_request"), (MAX_OBS_AGE + 1, "invalid_request")):
        r = c.post("/step", json=step_body("ep-age", 3, (-2.8, 0.05), obs_age=bad))
        assert r.status_code == 422, (bad, r.text)
        assert r.json()["error"]["code"] == code and r.json()["error"]["field"] == "obs_age"
    assert c.get("/episodes/ep-age").json() == before  # refused: the episode is unchanged
    schema = c.get("/openapi.json").json()["components"]["schemas"]["StepRequest"]
    assert schema["properties"]["obs_age"]["oneOf"][0]["maximum"] == 3
    assert c.get("/model").json()["effective"]["max_obs_age"] == 3


def test_clients_declare_the_age() -> None:
    from clients.conditions import parse_condition
    from clients.replay import condition_name
    from clients.transport.base import wire_request

    req = {"episode_id": "e", "t": 3, "observation": {"state": np.zeros(2)},
           "nominal_action": np.zeros(2)}
    assert "obs_age" not in wire_request(req, packed=False, binary=False)
    assert wire_request({**req, "obs_age": np.int64(2)}, packed=False, binary=False)[
        "obs_age"] == 2
    assert parse_condition("stale4+declared") == {"control_dt": 0.1, "staleness": 4,
                                                  "declare_delay": True}
    assert parse_condition("stale4")["declare_delay"] is False
    assert parse_condition("stale2", declare_delay=True)["declare_delay"] is True
    assert condition_name(10, False, declared=True) == "stale10+declared"
    assert condition_name(0, False, declared=True) == "in distribution"
