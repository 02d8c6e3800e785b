"""The k-step prediction error (`--error-steps K`): the posterior at t against the prior rolled k
steps open loop from the posterior at t - k through the executed actions, checked against a
hand-rolled chain of the bundle's networks; ACI is capped at the bundle's k_step_q_max[k]; with a
constant declared delay the scores are those of the undelayed episode k steps behind; batches
equal rows stepped alone; the state stays bounded; a bundle without the calibration is refused
with what to do."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from benchmarks.step_latency import random_action, random_observation
from service.bundle.loader import Bundle
from service.bundle.manifest import FilterDefaults
from service.core.filters import SafetyFilter
from service.core.latent import LatentModel
from service.core.settings import FilterSettings
from service.core.state import StepInput
from tests.conftest import ROOT, TOY

DUBINS = ROOT / "exported_models" / "dubins"


def _filter(bundle: Path, k: int, cap: float = 0.7) -> SafetyFilter:
    b = Bundle.load(bundle)
    d: FilterDefaults = b.manifest.filter.model_copy(update={"k_step_q_max": {k: cap}})
    return SafetyFilter(LatentModel(b), FilterSettings.from_defaults(d, error_steps=k))


def _one(x: np.ndarray) -> np.ndarray:
    return np.asarray(x, dtype=np.float32)[None]


def _hand_rolled(m: LatentModel, obs: list[dict[str, np.ndarray]], acts: list[np.ndarray],
                 k: int) -> list[float | None]:
    """The k-step errors of one undelayed episode, call by call from the definition."""
    h = m.initial(1)
    H, S = [h], [m.posterior(h, m.embed({n: v[None] for n, v in obs[0].items()}))]
    out: list[float | None] = [None]
    c = m.compared
    for t in range(1, len(obs)):
        h, _ = m.dynamics(H[-1], S[-1], _one(acts[t - 1]))
        s = m.posterior(h, m.embed({n: v[None] for n, v in obs[t].items()}))
        H.append(h)
        S.append(s)
        if t < k:
            out.append(None)
            continue
        hk, sk = H[t - k], S[t - k]
        for a in acts[t - k:t]:
            hk, sk = m.dynamics(hk, sk, _one(a))
        out.append(float(np.linalg.norm(m.feat(h, s)[0, c] - m.feat(h, sk)[0, c])))
    return out


def _world(bundle: Path, steps: int, seed: int = 0
           ) -> tuple[list[dict[str, np.ndarray]], list[np.ndarray]]:
    m = Bundle.load(bundle).manifest
    rng = np.random.default_rng(seed)
    return ([random_observation(m, rng) for _ in range(steps)],
            [random_action(m, rng) for _ in range(steps)])


def _run(f: SafetyFilter, obs: list[dict[str, np.ndarray]], acts: list[np.ndarray],
         ages: list[int] | None = None, mode: str = "latentsafe") -> list:
    state, out = None, []
    for t, o in enumerate(obs):
        age = 0 if ages is None else ages[t]
        inp = StepInput(state, o, acts[t], mode, anchor=t == 0,
                        executed=None if t == 0 else acts[t - 1], age=age)
        res = f.step_batch([inp])[0]
        assert not isinstance(res, Exception)
        d, state = res
        out.append((d, state))
    return out


@pytest.mark.parametrize("bundle", [TOY, DUBINS], ids=["toy", "dubins"])
@pytest.mark.parametrize("k", [2, 4])
def test_k_step_error_is_the_hand_rolled_chain(bundle: Path, k: int) -> None:
    f = _filter(bundle, k)
    obs, acts = _world(bundle, 12)
    got = [d.prediction_error for d, _ in _run(f, obs, acts)]
    want = _hand_rolled(f.model, obs, acts, k)
    assert [g is None for g in got] == [w is None for w in want] == [t < k for t in range(12)]
    np.testing.assert_allclose([g for g in got if g is not None],
                               [w for w in want if w is not None], rtol=1e-5, atol=1e-6)
    # a k-step score differs from the one-step one (else the test could not tell them apart)
    one = [d.prediction_error for d, _ in _run(_filter(bundle, 1), obs, acts)]
    assert not np.allclose([g for g in got if g is not None], one[k:], rtol=1e-3)


def test_one_step_setting_is_the_papers_score() -> None:
    b = Bundle.load(DUBINS)
    plain = SafetyFilter(LatentModel(b), FilterSettings.from_defaults(b.manifest.filter))
    obs, acts = _world(DUBINS, 8)
    a = _run(plain, obs, acts)
    c = _run(_filter(DUBINS, 1), obs, acts)
    assert [x.prediction_error for x, _ in a] == [x.prediction_error for x, _ in c]
    assert all(st.past == () for _, st in c)


def test_aci_is_capped_at_the_k_step_calibration() -> None:
    f = _filter(DUBINS, 3, cap=0.05)  # below the one-step q_max (0.120)
    assert f.settings.aci.q_max == pytest.approx(0.05)
    obs, acts = _world(DUBINS, 6)
    out = _run(f, obs, acts, mode="pessimistic")
    assert all(d.radius <= 0.05 + 1e-9 for d, _ in out)
    assert out[0][0].radius == pytest.approx(0.05)  # the start: never past the cap


def test_the_start_radius_is_the_one_step_cap() -> None:
    """Before ACI's quantile is finite the ball is the one-step q_max's (not the larger k-step
    cap), unless the operator sets --start-radius."""
    b = Bundle.load(DUBINS)
    q1 = b.manifest.filter.q_max
    f = _filter(DUBINS, 4, cap=3 * q1)
    assert f.settings.start_radius == pytest.approx(q1)
    obs, acts = _world(DUBINS, 3)
    assert _run(f, obs, acts, mode="pessimistic")[0][0].radius == pytest.approx(q1)
    d = b.manifest.filter.model_copy(update={"k_step_q_max": {4: 3 * q1}})
    own = FilterSettings.from_defaults(d, error_steps=4, start_radius=2 * q1)
    assert own.start_radius == pytest.approx(2 * q1)


def test_constant_declared_delay_scores_the_episode_behind() -> None:
    """With a constant age L, the observed steps are the undelayed episode's, L behind: the
    k-step scores at t are that episode's at t - L."""
    k, L, n = 3, 2, 14
    f = _filter(DUBINS, k)
    obs, acts = _world(DUBINS, n)
    fresh = [d.prediction_error for d, _ in _run(f, obs, acts)]
    stale_obs = [obs[max(t - L, 0)] for t in range(n)]
    ages = [min(t, L) for t in range(n)]
    late = [d.prediction_error for d, _ in _run(f, stale_obs, acts, ages)]
    for t in range(L, n):
        if fresh[t - L] is None:
            assert late[t] is None
        else:
            assert late[t] == pytest.approx(fresh[t - L], rel=1e-5, abs=1e-6)


def test_a_skipped_step_gives_no_score_until_k_steps_are_held_again() -> None:
    k = 2
    f = _filter(DUBINS, k)
    obs, acts = _world(DUBINS, 8)
    ages = [0, 0, 0, 0, 2, 0, 0, 0]  # step 4 sees o_2 (no newer than held): nothing assimilated
    seen = [obs[t - a] for t, a in enumerate(ages)]
    errs = [d.prediction_error for d, _ in _run(f, seen, acts, ages)]
    assert errs[:2] == [None, None] and errs[2] is not None and errs[3] is not None
    assert errs[4] is None  # no new observation
    # step 5 observes o_5, two steps after the posterior of step 3: the posterior 2 steps back
    # (step 3) is held, so the score is defined again
    assert errs[5] is not None


def test_batched_rows_equal_rows_alone_and_state_stays_bounded() -> None:
    k = 4
    f = _filter(DUBINS, k)
    worlds = [_world(DUBINS, 20, seed=s) for s in range(3)]
    alone = [_run(f, o, a, mode=m) for (o, a), m in
             zip(worlds, ["latentsafe", "pessimistic", "none"], strict=True)]
    states: list = [None, None, None]
    for t in range(20):
        inputs = [StepInput(states[i], worlds[i][0][t], worlds[i][1][t],
                            ["latentsafe", "pessimistic", "none"][i], anchor=t == 0,
                            executed=None if t == 0 else worlds[i][1][t - 1])
                  for i in range(3)]
        res = f.step_batch(inputs)
        for i, r in enumerate(res):
            assert not isinstance(r, Exception)
            d, states[i] = r
            want = alone[i][t][0]
            assert d.intervened == want.intervened
            if want.prediction_error is None:
                assert d.prediction_error is None
            else:
                assert d.prediction_error == pytest.approx(want.prediction_error, abs=1e-5)
            assert d.value == pytest.approx(want.value, abs=1e-5)
            assert len(states[i].past) <= k - 1
            assert sum(len(p[2]) for p in states[i].past) <= k - 1


def test_a_bundle_without_the_calibration_is_refused_in_words() -> None:
    b = Bundle.load(DUBINS)
    with pytest.raises(ValueError, match="no q_max calibrated for a 4-step error"):
        FilterSettings.from_defaults(b.manifest.filter, error_steps=4)
    r = subprocess.run([sys.executable, "-m", "service", "--bundle", str(TOY),
                        "--error-steps", "4", "--port", "65001"],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "training.calibrate_score" in r.stderr
    with pytest.raises(ValueError, match="k must be >= 2"):
        FilterDefaults(q_max=1.0, k_step_q_max={1: 0.5})


def test_the_model_info_of_a_k_step_bundle_encodes_for_every_transport(tmp_path: Path) -> None:
    """k_step_q_max has integer keys in the schema; /model (HTTP and zenoh) sends them as
    strings (orjson refuses non-string keys, which left zenoh's model query unanswered)."""
    import json
    import shutil

    from service.fronts.runtime import Runtime
    from service.fronts.settings_sources import settings_of
    from service.wire.codec import decode_body, encode_body
    from service.wire.names import JSON_TYPE, MSGPACK_TYPE

    b = tmp_path / "dubins_k"
    shutil.copytree(DUBINS, b)
    doc = json.loads((b / "manifest.json").read_text())
    doc["filter"]["k_step_q_max"] = {"3": 0.3}
    (b / "manifest.json").write_text(json.dumps(doc))
    (b / "manifest.sig").unlink()
    rt = Runtime(settings_of(bundle=b, error_steps=3, log_dir=tmp_path / "audit"))
    info = rt.model_info()
    sent = decode_body(encode_body(info), JSON_TYPE)
    assert sent["filter_defaults"]["k_step_q_max"] == {"3": 0.3}
    assert decode_body(encode_body(info, MSGPACK_TYPE), MSGPACK_TYPE)["effective"][
        "error_steps"] == 3
