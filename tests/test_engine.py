"""The batched step engine: batched answers equal one-at-a-time answers, per-episode order,
admission by expected wait, retries, failures that stay in their row, and bounded state."""

from __future__ import annotations

import collections
import contextlib
import math
import threading
import time
from collections.abc import Iterator
from concurrent.futures import Future
from pathlib import Path
from typing import Any

import msgspec
import numpy as np
import pytest

from benchmarks.step_latency import random_action, random_observation
from service.bundle.loader import Bundle
from service.core.aci import ACIConfig
from service.core.filters import SafetyFilter
from service.core.latent import LatentModel
from service.core.settings import FilterSettings
from service.core.state import NonFiniteOutputError, StepInput
from service.engine.admission import OverloadedError
from service.engine.audit import AuditLog, read_episode, segments
from service.engine.config import EngineConfig
from service.engine.cost import CostModel, LateGuard
from service.engine.episodes import EpisodeStore, StoreConfig
from service.engine.runner import Job
from service.engine.scheduler import StepEngine
from service.fronts.runtime import Runtime
from service.fronts.settings_sources import settings_of
from service.ops.metrics import Metrics
from service.wire.errors import ProtocolError
from service.wire.step_codec import StepRequest
from service.wire.validation import CheckedStep, check_step
from tests.conftest import TOY


def _filter(bundle: Path, **kw: object) -> SafetyFilter:
    b = Bundle.load(bundle)
    return SafetyFilter(LatentModel(b), FilterSettings.from_defaults(b.manifest.filter, **kw))


def _compare_batched_with_single(safety: SafetyFilter, episodes: int, steps: int,
                                 seed: int) -> int:
    """Step `episodes` episodes alone and as one batch per t; every decision must agree."""
    b = safety.model.bundle
    rng = np.random.default_rng(seed)
    modes = list(safety.available())
    plan = [[(random_observation(b.manifest, rng), random_action(b.manifest, rng))
             for _ in range(steps)] for _ in range(episodes)]
    mode_of = [modes[i % len(modes)] for i in range(episodes)]
    single = [None] * episodes
    batched = [None] * episodes
    compared = 0
    for t in range(steps):
        inputs = []
        for i in range(episodes):
            obs, a = plan[i][t]
            gap = t == steps // 2 and i % 3 == 0  # some rows re-anchor mid-way
            d1, single[i] = safety.step(single[i], obs, a, mode_of[i], anchor=t == 0 or gap)
            inputs.append((StepInput(batched[i], obs, a, mode_of[i], anchor=t == 0 or gap), d1))
        results = safety.step_batch([x for x, _ in inputs])
        for i, ((_, d1), res) in enumerate(zip(inputs, results, strict=True)):
            assert not isinstance(res, NonFiniteOutputError)
            d2, batched[i] = res
            assert d2.intervened == d1.intervened, (i, t, mode_of[i])
            np.testing.assert_allclose(d2.action, d1.action, atol=1e-5)
            for key in ("value", "radius", "threshold", "alpha"):
                assert getattr(d2, key) == pytest.approx(getattr(d1, key), abs=1e-5), key
            for key in ("pessimistic_value", "prediction_error", "acofi_score", "ood_score"):
                x1, x2 = getattr(d1, key), getattr(d2, key)
                assert (x1 is None) == (x2 is None), key
                if x1 is not None:
                    assert x2 == pytest.approx(x1, abs=1e-5), key
            assert d2.err == d1.err and d2.pgd_iterations == d1.pgd_iterations
            compared += 1
    return compared


def test_batched_answers_equal_single_answers_on_the_toy_bundle() -> None:
    safety = _filter(TOY)
    assert set(safety.available()) == {"none", "latentsafe", "pessimistic", "acofi", "unisafe"}
    assert _compare_batched_with_single(safety, episodes=11, steps=12, seed=0) == 132


def test_batched_answers_equal_single_answers_on_a_trained_bundle(
    dubins_tiny_bundle: Path,
) -> None:
    safety = _filter(dubins_tiny_bundle, warm_start=True)
    assert "pessimistic" in safety.available()
    assert _compare_batched_with_single(safety, episodes=9, steps=8, seed=1) == 72


def test_the_imagined_prior_equals_the_rolled_one() -> None:
    """A step whose last step imagined the transition executed takes that prior instead of a
    dynamics call: every decision and value is the one a rolled prior gives, and the rows that
    executed the nominal action (not those the filter overrode, nor those that say they executed
    something else) skip the call."""
    safety = _filter(TOY, warm_start=True)
    b = safety.model.bundle
    modes = list(safety.available())
    rng = np.random.default_rng(3)
    episodes, steps = 10, 10
    plan = [[(random_observation(b.manifest, rng), random_action(b.manifest, rng))
             for _ in range(steps)] for _ in range(episodes)]
    rows: list[int] = []
    dynamics = safety.model.dynamics

    def counted(h: np.ndarray, s: np.ndarray, a: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        rows.append(len(h))
        return dynamics(h, s, a)

    safety.model.dynamics = counted  # type: ignore[method-assign]
    cached: list[Any] = [None] * episodes
    rolled: list[Any] = [None] * episodes
    skipped = overridden = 0
    last: list[Any] = []  # the decisions of the step before, with the cache
    for t in range(steps):
        executed = [plan[i][t - 1][1] * 0.5 if t and i == 5 else None for i in range(episodes)]
        rows.clear()
        out_c = safety.step_batch([StepInput(cached[i], *plan[i][t], modes[i % len(modes)],
                                             anchor=t == 0, executed=executed[i])
                                   for i in range(episodes)])
        with_cache = sum(rows)
        rows.clear()
        out_r = safety.step_batch([StepInput(
            None if rolled[i] is None else rolled[i].__class__(
                **{**rolled[i].__dict__, "imagined_action": None}),
            *plan[i][t], modes[i % len(modes)], anchor=t == 0, executed=executed[i])
            for i in range(episodes)])
        without = sum(rows)
        hits = 0
        for i, (rc, rr) in enumerate(zip(out_c, out_r, strict=True)):
            assert not isinstance(rc, NonFiniteOutputError)
            assert not isinstance(rr, NonFiniteOutputError)
            (dc, cached[i]), (dr, rolled[i]) = rc, rr
            assert dc.intervened == dr.intervened, (i, t)
            np.testing.assert_allclose(dc.action, dr.action, atol=1e-5)
            for key in ("value", "pessimistic_value", "radius", "prediction_error",
                        "acofi_score", "ood_score"):
                x, y = getattr(dc, key), getattr(dr, key)
                assert (x is None) == (y is None), key
                if x is not None:
                    assert x == pytest.approx(y, abs=1e-5), (key, i, t)
            np.testing.assert_allclose(cached[i].h, rolled[i].h, atol=1e-5)
            if t:
                prev = last[i]
                hits += int(not prev.intervened and executed[i] is None)
                overridden += int(prev.intervened)
        assert without - with_cache == hits, t  # one dynamics row less per row that hit
        skipped += hits
        last = [r[0] for r in out_c]  # type: ignore[index]
    assert skipped >= steps  # the cache is taken, not merely harmless
    assert overridden > 0 and skipped < (steps - 1) * episodes  # the others rolled


@pytest.mark.parametrize("imagined", [True, False])
def test_a_non_finite_row_fails_alone(imagined: bool) -> None:
    """A NaN posterior fails its own row, whether its prior is rolled or taken from the last
    step's imagination of the same transition (NaN too, since it was rolled from it)."""
    safety = _filter(TOY)
    obs = {"state": np.array([-2.0, 0.1], dtype=np.float32)}
    a = np.array([1.0, 0.0], dtype=np.float32)
    _, st = safety.step(None, obs, a, "pessimistic", anchor=True)
    assert st.imagined_action is not None  # not intervened: the next prior is the imagined one
    broken: dict[str, np.ndarray | None] = {"s": np.array([np.nan, 0.0], dtype=np.float32)}
    if imagined:
        broken["imagined"] = np.full_like(st.imagined, np.nan)
    else:
        broken["imagined_action"] = None
    bad = StepInput(st.__class__(**{**st.__dict__, **broken}), obs, a, "pessimistic",
                    anchor=False)
    good = StepInput(st, obs, a, "pessimistic", anchor=False)
    out = safety.step_batch([good, bad, good])
    assert isinstance(out[1], NonFiniteOutputError)
    assert not isinstance(out[0], NonFiniteOutputError)
    assert not isinstance(out[2], NonFiniteOutputError)
    assert out[0][0].value == pytest.approx(out[2][0].value)


# -- the engine ----------------------------------------------------------------------------------


def _engine(tmp_path: Path | None = None, **cfg: object) -> StepEngine:
    safety = _filter(TOY)
    metrics = Metrics()
    store = EpisodeStore(safety, config=StoreConfig(), metrics=metrics)
    audit = AuditLog(tmp_path / "audit") if tmp_path is not None else None
    eng = StepEngine(safety, store, bundle_name="toy", bundle_version="1", audit=audit,
                     metrics=metrics, config=EngineConfig(**cfg))  # type: ignore[arg-type]
    return eng.start()


def _req(eid: str, t: int, x: float = -2.0, **extra: object) -> tuple[StepRequest, CheckedStep]:
    req = msgspec.convert({"episode_id": eid, "t": t, "observation": {"state": [x, 0.1]},
                           "nominal_action": [1.0, 0.0], **extra}, StepRequest, strict=True)
    return req, check_step(req, Bundle.load(TOY).manifest)


def test_steps_of_one_episode_are_answered_in_order_and_retries_repeat(tmp_path: Path) -> None:
    eng = _engine(tmp_path)
    try:
        futs = [eng.submit(*_req("ep", t, -2.0 + 0.1 * t)) for t in range(6)]
        retry = eng.submit(*_req("ep", 5, -2.0 + 0.5))
        answers = [f.result(5) for f in futs]
        assert [a.response["t"] for a in answers] == list(range(6))
        assert retry.result(5).response == answers[5].response  # waited for t = 5, then repeated
        errors = [a.response["diagnostics"]["prediction_error"] for a in answers]
        assert errors[0] is None and all(e is not None for e in errors[1:])
        again = eng.submit(*_req("ep", 5)).result(5)  # idle episode: answered from the store
        assert again.response == answers[5].response
        with pytest.raises(ProtocolError) as e:
            eng.submit(*_req("ep", 2)).result(5)
        assert e.value.status == 409
        log = read_episode(tmp_path / "audit", "ep")
        assert [x["t"] for x in log] == list(range(6))  # retries are not steps
    finally:
        eng.stop()


def test_admission_does_not_wait_for_the_store_while_a_batch_holds_it() -> None:
    """The engine holds the store's lock while it plans and commits a batch; the event loop's
    submit of a new step must not wait for it (a retry of the last answered t still reads the
    stored answer under the lock: the test above)."""
    eng = _engine()
    try:
        eng.submit(*_req("ep", 0)).result(5)
        submitted: list[Future[Any]] = []
        with eng.store.lock:  # as if the worker were committing a batch
            th = threading.Thread(target=lambda: submitted.append(eng.submit(*_req("ep", 1))))
            th.start()
            th.join(5.0)
            assert submitted, "submit waited for the store's lock"
        assert submitted[0].result(5).response["t"] == 1
    finally:
        eng.stop()


def test_a_step_sent_the_moment_its_predecessor_is_answered_finds_the_queue_empty() -> None:
    """A robot stepping as soon as it is answered: its next step, submitted from the answer's
    own callback (as early as any client could), must not be refused for its predecessor still
    counting as queued, however long admission thinks a batch takes."""
    eng = _engine()
    try:
        eng.cost.high = lambda n: 10.0  # type: ignore[method-assign]  # far past any deadline
        nxt: list[Future[Any]] = []
        errors: list[BaseException] = []

        def step_again(f: Future[Any]) -> None:
            try:
                nxt.append(eng.submit(*_req("ep", 1)))
            except BaseException as e:  # the refusal under test
                errors.append(e)

        first = eng.submit(*_req("ep", 0))  # an idle engine takes any step
        first.add_done_callback(step_again)
        assert first.result(5).response["t"] == 0
        deadline = time.monotonic() + 5
        while not (nxt or errors) and time.monotonic() < deadline:
            time.sleep(0.01)
        assert not errors, errors
        assert nxt[0].result(5).response["t"] == 1
    finally:
        eng.stop()


def test_many_episodes_share_batches_but_one_step_per_episode_per_batch() -> None:
    eng = _engine(max_batch=16)
    seen: list[list[str]] = []
    original = eng.safety.step_batch

    def spy(inputs: list[StepInput]):  # type: ignore[no-untyped-def]
        seen.append([id(i.state) if i.state is not None else None for i in inputs])
        return original(inputs)

    eng.safety.step_batch = spy  # type: ignore[method-assign]
    gate = threading.Event()
    slow = eng.safety.model.embed

    def gated(obs):  # type: ignore[no-untyped-def]
        gate.wait(5)
        return slow(obs)

    eng.safety.model.embed = gated  # type: ignore[method-assign]
    try:
        first = eng.submit(*_req("e0", 0))  # occupies the worker until the gate opens
        futs = [eng.submit(*_req(f"e{i}", t)) for t in range(3) for i in range(1, 9)]
        gate.set()
        answers = [first.result(5)] + [f.result(5) for f in futs]
        sizes = [len(b) for b in seen]
        # the counters are added once a batch, and still count every step
        text = eng.metrics.render().decode()
        assert 'skeptic_steps_total{filter="pessimistic",kind="step"} 25.0' in text
        assert 'skeptic_step_latency_seconds_count{filter="pessimistic"} 25.0' in text
        assert 'skeptic_radius_count{filter="pessimistic"} 25.0' in text
        stepped = sum(a.response["intervened"] for a in answers)
        assert f'skeptic_interventions_total{{filter="pessimistic"}} {float(stepped)}' in text
        assert sum(sizes) == 1 + 24
        assert sizes == [1, 8, 8, 8], sizes  # the eight episodes' t = 0 went together, ...
        for batch in seen:  # never two steps of one episode (one state object) in a batch
            states = [s for s in batch if s is not None]
            assert len(states) == len(set(states))
    finally:
        gate.set()
        eng.stop()


def _hold_the_worker(eng: StepEngine) -> tuple[threading.Event, Future]:
    """A first step in flight until the returned gate is set."""
    gate = threading.Event()
    slow = eng.safety.model.embed

    def gated(obs):  # type: ignore[no-untyped-def]
        gate.wait(5)
        return slow(obs)

    eng.safety.model.embed = gated  # type: ignore[method-assign]
    first = eng.submit(*_req("first", 0))
    for _ in range(500):
        if eng._batch_end:  # the worker took it
            break
        time.sleep(0.01)
    assert eng._batch_end, "the worker never took the first step"
    return gate, first


@contextlib.contextmanager
def _busy(per_row: float, batch_left: float) -> Iterator[tuple[StepEngine, Future]]:
    """An engine on a frozen clock, its worker held in a batch that ends in `batch_left`
    seconds, every step costing `per_row` (no fixed cost, no arrivals expected); the batch's
    step is yielded, released on the way out."""
    eng = _engine()
    now = [100.0]
    eng.clock = lambda: now[0]
    gate, first = _hold_the_worker(eng)
    try:
        eng.cost.fixed, eng.cost.per_row, eng.cost.memory = 0.0, per_row, 1.0
        eng._batch_end = now[0] + batch_left
        eng._rate, eng._rate_at = 0.0, now[0]
        yield eng, first
        gate.set()
    finally:
        gate.set()
        eng.stop()


def test_a_step_that_would_miss_its_deadline_is_refused_at_once() -> None:
    eng = _engine()
    gate, first = _hold_the_worker(eng)
    try:
        eng.cost.fixed, eng.cost.per_row = 0.5, 0.0  # every batch predicted to take 500 ms
        eng.cost.memory = 1.0
        with pytest.raises(OverloadedError) as e:
            eng.submit(*_req("late", 0))
        assert e.value.status == 503 and e.value.code == "overloaded"
        assert e.value.retry_after > 0
        assert eng.queue_depth() == 1  # only the step in flight
        assert eng.precheck() is not None  # a body with the default deadline is not even parsed
        # the same step with a deadline it can meet is admitted
        ok = eng.submit(*_req("late", 0, deadline_ms=5000.0))
        gate.set()
        assert ok.result(5).response["t"] == 0 and first.result(5).response["t"] == 0
        assert len(eng.store) == 2
        text = eng.metrics.render().decode()
        assert 'skeptic_refusals_total{cause="deadline"} 2.0' in text
    finally:
        gate.set()
        eng.stop()


def test_an_idle_engine_takes_a_step_whatever_a_stale_cost_model_predicts() -> None:
    """A stall can leave the model predicting that no step fits; refusing everything would keep
    it so for ever (only batches correct it). An idle engine admits the step, and learns."""
    eng = _engine()
    try:
        eng.cost.fixed, eng.cost.per_row = 0.5, 0.0
        assert eng.precheck() is None
        assert eng.submit(*_req("idle", 0)).result(5).response["t"] == 0
        assert eng.cost.predict(1) < 0.5
        assert 'skeptic_refusals_total{cause="deadline"}' not in eng.metrics.render().decode()
    finally:
        eng.stop()


def test_admission_counts_the_steps_that_will_join_its_batch() -> None:
    """A step arriving while a batch runs is answered after the next batch, which also holds
    every step that arrives until it starts: a busy service must predict that batch."""
    eng = _engine()
    now = [100.0]
    eng.clock = lambda: now[0]
    gate, first = _hold_the_worker(eng)
    try:
        eng.cost.fixed, eng.cost.per_row, eng.cost.memory = 0.0, 0.002, 1.0
        eng._batch_end = now[0] + 0.040  # the batch in flight ends in 40 ms
        eng._rate, eng._rate_at = 0.0, now[0]
        eng._seen.update({f"robot{i}": now[0] for i in range(60)})  # a fleet that could join
        assert eng._expected_finish(now[0], behind=False) == pytest.approx(100.042)
        eng._rate = 500.0  # 20 more steps arrive before the next batch starts
        assert eng._expected_finish(now[0], behind=False) == pytest.approx(100.040 + 0.002 * 21)
        eng._rate = 1000.0  # 40 more: 122 ms, past the 15 Hz deadline
        with pytest.raises(OverloadedError):
            eng.submit(*_req("busy", 0))
        assert eng.queue_depth() == 1
        eng._rate = 0.0  # with nobody joining, the same step fits (42 ms)
        ok = eng.submit(*_req("busy", 0))
        gate.set()
        assert ok.result(5).response["t"] == 0 and first.result(5).response["t"] == 0
    finally:
        gate.set()
        eng.stop()


def test_saturation_turns_after_refusing_without_a_break() -> None:
    now = [100.0]
    eng = _engine(saturation_seconds=2.0)
    eng.clock = lambda: now[0]
    eng._last_unsaturated = now[0]
    eng._queued = 3  # pretend steps are queued
    assert not eng.saturated()
    now[0] += 2.5
    assert eng.saturated()
    eng._mark_unsaturated(now[0])
    assert not eng.saturated()
    eng._queued = 0
    eng.stop()


def test_cost_model_learns_a_line() -> None:
    cm = CostModel(fixed=0.01, per_row=0.01)
    for n in (1, 8, 32, 1, 64, 8, 16) * 20:
        cm.observe(n, 0.002 + 0.0005 * n)
    assert cm.fixed == pytest.approx(0.002, rel=1e-3)
    assert cm.per_row == pytest.approx(0.0005, rel=1e-3)
    one = CostModel(fixed=0.001, per_row=0.001)
    for _ in range(50):
        one.observe(4, 0.010)  # one size only: scaled, not solved
    assert one.predict(4) == pytest.approx(0.010, rel=1e-3)


def test_cost_model_bounds_batches_at_a_quantile_of_their_recent_times() -> None:
    """One batch in ten taking three times as long must widen the bound to cover it, and calm
    batches must bring it back: every batch updates it, so it cannot stick high."""
    noisy = CostModel(fixed=0.001, per_row=0.001, quantile=0.9, window=100)
    for i in range(200):
        noisy.observe(10, 0.030 if i % 10 == 9 else 0.010)  # its 90th percentile: 30 ms
    assert noisy.predict(10) < 0.016  # the fit stays a mean
    assert noisy.high(10) >= 0.9 * 0.030
    for _ in range(100):
        noisy.observe(10, 0.010)
    assert noisy.spread == pytest.approx(1.0, abs=0.05)
    assert noisy.high(10) == pytest.approx(0.010, rel=0.05)
    noisy.forget_spread()
    assert noisy.spread == 1.0
    few = CostModel(fixed=0.001, per_row=0.001, quantile=0.9)
    for _ in range(CostModel.MIN_SAMPLES - 1):  # a handful of slow batches is no evidence yet
        few.observe(10, 0.100)
    assert few.spread == 1.0
    mean_only = CostModel(fixed=0.001, per_row=0.001, quantile=0.0)
    for i in range(200):
        mean_only.observe(10, 0.030 if i % 10 == 9 else 0.010)
    assert mean_only.spread == 1.0 and mean_only.high(10) == mean_only.predict(10)


def test_admission_refuses_on_the_bound_not_the_mean() -> None:
    """A step whose wait fits the deadline at the mean batch time but not at the recent batches'
    90th percentile is refused; with the spread back to 1 the same step is admitted."""
    eng = _engine()
    now = [100.0]
    eng.clock = lambda: now[0]
    noisy = _req("noisy", 0)
    gate, first = _hold_the_worker(eng)
    try:
        eng.cost.fixed, eng.cost.per_row, eng.cost.memory = 0.020, 0.0, 1.0
        eng._batch_end = now[0] + 0.030  # in flight: 30 ms to go, then 20 ms its own
        eng.cost.spread = 2.0  # its own batch at the bound: 30 + 40 ms, past 63.7
        with pytest.raises(OverloadedError):
            eng.submit(*noisy)
        assert eng.queue_depth() == 1
        eng.cost.spread = 1.0  # 30 + 20 ms
        ok = eng.submit(*noisy)
        gate.set()
        assert ok.result(5).response["t"] == 0 and first.result(5).response["t"] == 0
    finally:
        gate.set()
        eng.stop()


def test_a_screened_step_holds_its_place_until_it_is_submitted() -> None:
    """The HTTP front screens a step (`precheck(hold=True)`) in the loop turn that reads it and
    parses it a few turns later: meanwhile it counts as queued, so a burst screened before any
    of its parses cannot all pass; once screened it is admitted, whatever came since."""
    eng = _engine()
    now = [100.0]
    eng.clock = lambda: now[0]
    gate, first = _hold_the_worker(eng)
    try:
        eng.cost.fixed, eng.cost.per_row, eng.cost.memory = 0.0, 0.010, 1.0
        eng._batch_end = now[0] + 0.030  # 30 ms to go, then 10 ms a step of its own batch
        eng._rate, eng._rate_at = 0.0, now[0]
        # 40, 50 and 60 ms fit the 63.7 ms budget; a fourth held place would make it 70
        assert [eng.precheck(hold=True) for _ in range(3)] == [None] * 3
        assert eng._screened == 3
        assert isinstance(eng.precheck(hold=True), OverloadedError)
        assert eng._screened == 3
        with pytest.raises(OverloadedError):  # an unscreened step sees the held places too
            eng.submit(*_req("unscreened", 0))
        eng.cost.spread = 3.0  # the host slowed down after the screen: a held place is kept
        futs = [eng.submit(*_req(f"held{i}", 0), screened=True) for i in range(3)]
        assert eng._screened == 0 and eng.queue_depth() == 4
        gate.set()
        assert [f.result(5).response["t"] for f in [first, *futs]] == [0] * 4
        assert eng.precheck(hold=True) is None and eng._screened == 1
        eng.release()  # refused or invalid after all: the place is given back
        assert eng._screened == 0
    finally:
        gate.set()
        eng.stop()


def test_a_screened_step_naming_its_own_deadline_is_checked_on_it() -> None:
    """The screen decides on the default deadline, before the parse. A step whose body names a
    deadline of its own gives its held place back when submitted and is admitted or refused on
    that deadline, as an unscreened step is."""
    with _busy(per_row=0.010, batch_left=0.030) as (eng, first):  # answered in about 40 ms
        assert eng.precheck(hold=True) is None and eng._screened == 1
        with pytest.raises(OverloadedError):  # 40 ms is past its own 20 ms
            eng.submit(*_req("own", 0, deadline_ms=20.0), screened=True)
        assert eng._screened == 0 and eng.queue_depth() == 1
        assert eng.precheck(hold=True) is None
        fut = eng.submit(*_req("own", 0, deadline_ms=500.0), screened=True)
        assert eng._screened == 0 and eng.queue_depth() == 2
    assert fut.result(5).response["t"] == 0 and first.result(5).response["t"] == 0


def test_an_invalid_screened_body_gives_its_place_back() -> None:
    rt = Runtime(settings_of(bundle=TOY))
    try:
        assert rt.engine.precheck(hold=True) is None and rt.engine._screened == 1
        with pytest.raises(ProtocolError):
            rt.submit(b"\xc1", "application/msgpack", screened=True)
        assert rt.engine._screened == 0
    finally:
        rt.close()


def test_a_steps_deadline_runs_from_its_arrival() -> None:
    """A step the front held before submitting it has that much less of its deadline left."""
    eng = _engine()
    now = [100.0]
    eng.clock = lambda: now[0]
    gate, first = _hold_the_worker(eng)
    try:
        eng.cost.fixed, eng.cost.per_row, eng.cost.memory = 0.010, 0.0, 1.0
        eng._batch_end = now[0] + 0.010  # answered 20 ms after submission
        eng._rate, eng._rate_at = 0.0, now[0]
        with pytest.raises(OverloadedError):  # arrived 50 ms ago: 70 ms in all
            eng.submit(*_req("held-long", 0), arrival=now[0] - 0.050)
        ok = eng.submit(*_req("held-short", 0), arrival=now[0] - 0.030)  # 50 ms in all
        job = eng._ready[-1]
        assert job.deadline == pytest.approx(now[0] - 0.030 + 1 / 15)
        gate.set()
        assert ok.result(5).response["t"] == 0 and first.result(5).response["t"] == 0
    finally:
        gate.set()
        eng.stop()


def test_late_guard_is_zero_while_nothing_is_late_and_capped() -> None:
    guard = LateGuard(target=0.005, gain=0.0005, cap=0.02)
    for _ in range(200):
        guard.observe(0, 25)
    assert guard.margin == 0.0
    for _ in range(100):
        guard.observe(25, 25)
    assert guard.margin == 0.02
    for _ in range(8000 // 25 + 1):  # 2.5 us back for every answer in time
        guard.observe(0, 25)
    assert guard.margin == 0.0
    off = LateGuard(target=0.0)
    off.observe(25, 25)
    assert off.margin == 0.0


def test_late_guard_with_a_quiet_time_falls_back_in_seconds_after_a_stall() -> None:
    """A stall's burst of late answers raises the margin to its cap; per answer alone, 1,000
    answers a second in time bring it down by 2.5 ms a second. With `quiet`, once no answer
    has been late for that long, it also halves every `quiet` seconds; while answers keep
    coming late it is the per-answer guard."""
    slow = LateGuard(target=0.005, gain=0.0005, cap=0.02, quiet=None)
    fast = LateGuard(target=0.005, gain=0.0005, cap=0.02, quiet=1.0)
    for g in (slow, fast):
        for k in range(50):
            g.observe(1, 1, 9.99 + k * 1e-3)
        assert g.margin == 0.02
    for k in range(1, 3001):  # 3 s of answers in time, 1,000 a second
        now = 10.04 + k * 1e-3
        slow.observe(0, 1, now)
        fast.observe(0, 1, now)
        if k == 900:  # inside the quiet second: no decay yet, only the per-answer steps
            assert fast.margin == pytest.approx(slow.margin)
    assert slow.margin == pytest.approx(0.02 - 3000 * 0.0005 * 0.005)
    # 1 s quiet (20 -> 17.5 ms), then 2 s of halving every second as well as 2.5 ms a second
    # down: dm/dt = -m ln 2 - 0.0025
    c = 0.0025 / math.log(2)
    assert fast.margin == pytest.approx((0.0175 + c) * 0.25 - c, rel=0.02)
    # answers late at the target share keep the margin where the plain guard holds it
    held = LateGuard(target=0.005, gain=0.0005, cap=0.02, quiet=1.0)
    held.margin = plain = 0.01
    for k in range(20_000):
        late = int(k % 200 == 0)
        held.observe(late, 1, k * 1e-3)
        plain += 0.0005 * (late - 0.005)
    assert held.margin == pytest.approx(plain, abs=1e-9)


def test_late_guard_settles_where_the_late_share_is_its_target() -> None:
    """A host on which a step is answered late with probability 10 % at no margin, falling by
    one point a millisecond of margin: the guard settles near 9.5 ms, at 0.5 % late."""
    rng = np.random.default_rng(0)
    guard = LateGuard(target=0.005, gain=0.0005, cap=0.05)
    late = answered = 0
    for k in range(40_000):
        p = max(0.10 - 10.0 * guard.margin, 0.0)
        n_late = int(rng.binomial(25, p))
        guard.observe(n_late, 25)
        if k >= 20_000:
            late, answered = late + n_late, answered + 25
    assert late / answered == pytest.approx(0.005, abs=0.0015)
    assert guard.margin == pytest.approx(0.0095, abs=0.0015)


def test_late_answers_raise_the_margin_and_the_margin_refuses() -> None:
    eng = _engine()
    try:
        answer = eng.submit(*_req("late", 0)).result(5)
        assert math.isfinite(answer.deadline)
        eng.clock = lambda: answer.deadline - 0.010  # sent 10 ms early, within the slack of 3
        eng.delivered(answer)
        assert eng.late.margin == 0.0
        eng.clock = lambda: answer.deadline - 0.002  # 2 ms early: inside the slack, so late
        eng.delivered(answer)
        margin = eng.late.margin
        assert margin == pytest.approx(eng.late.gain * (1 - eng.late.target))
        assert "skeptic_admission_margin_seconds " + repr(margin) in eng.metrics.render().decode()
        retry = eng.submit(*_req("late", 0)).result(5)  # a retry's stored answer: no evidence
        assert retry.deadline == math.inf
        eng.delivered(retry)
        assert eng.late.margin == margin
    finally:
        eng.stop()
    eng = _engine()
    now = [100.0]
    eng.clock = lambda: now[0]
    gate, first = _hold_the_worker(eng)
    try:
        eng.cost.fixed, eng.cost.per_row, eng.cost.memory = 0.020, 0.0, 1.0
        eng._batch_end = now[0] + 0.030  # 30 + 20 ms: within 63.7 ms, not within 48.7
        eng._rate, eng._rate_at = 0.0, now[0]
        eng.late.margin = 0.015
        assert isinstance(eng.precheck(), OverloadedError)
        with pytest.raises(OverloadedError):
            eng.submit(*_req("margin", 0))
        eng.late.margin = 0.0
        assert eng.precheck() is None
        ok = eng.submit(*_req("margin", 0))
        gate.set()
        assert ok.result(5).response["t"] == 0 and first.result(5).response["t"] == 0
    finally:
        gate.set()
        eng.stop()


# -- bounded state -------------------------------------------------------------------------------


def test_aci_window_bounds_the_episode_state() -> None:
    safety = _filter(TOY, max_window=16)
    assert safety.settings.aci.window == 16 and safety.settings.acofi_aci is not None
    assert safety.settings.acofi_aci.window == 16
    obs = {"state": np.array([-2.0, 0.1], dtype=np.float32)}
    a = np.array([1.0, 0.0], dtype=np.float32)
    _, st = safety.step(None, obs, a, "pessimistic", anchor=True)
    for k in range(100):
        o = {"state": np.array([-2.0 + 0.01 * k, 0.1 + 0.03 * (k % 3)], dtype=np.float32)}
        _, st = safety.step(st, o, a, "pessimistic", anchor=False)
    assert st.aci.steps == 100 and len(st.aci.scores) == 16
    # a bundle window smaller than the cap is kept
    small = FilterSettings.from_defaults(
        Bundle.load(TOY).manifest.filter.model_copy(update={"window": 8}), max_window=16)
    assert small.aci.window == 8
    assert ACIConfig(window=16).window == 16
    with pytest.raises(ValueError, match="aci_window"):
        FilterSettings.from_defaults(Bundle.load(TOY).manifest.filter, max_window=0)


def test_audit_rotates_by_size_and_keeps_every_line(tmp_path: Path) -> None:
    log = AuditLog(tmp_path, segment_bytes=2048)
    for t in range(200):
        log.append_many([(f"ep{t % 3}", {"t": t // 3, "pad": "x" * 20})])
        assert log.open_files() == 1
    log.close()
    files = segments(tmp_path)
    assert len(files) > 3
    assert all(p.stat().st_size <= 2048 for p in files)
    for e in range(3):
        ts = [r["t"] for r in read_episode(tmp_path, f"ep{e}")]
        assert ts == list(range(len(ts))) and len(ts) == len(range(e, 200, 3))
    # a torn last line (a crash mid-write) is skipped, the rest read
    with files[-1].open("ab") as f:
        f.write(b'{"episode_id": "ep0", "t": ')
    assert len(read_episode(tmp_path, "ep0")) == len(range(0, 200, 3))
    assert not math.isnan(files[0].stat().st_mtime)


def test_a_flood_of_errors_is_logged_once_a_period_with_a_count(
    caplog: pytest.LogCaptureFixture,
) -> None:
    import logging

    from service.ops.logs import RateLimitedLog

    rl = RateLimitedLog(logging.getLogger("skeptic.test"), period=3600.0)
    with caplog.at_level(logging.ERROR, logger="skeptic.test"):
        for i in range(1000):
            rl("internal", "boom %d", i)
        rl("other", "another kind")
    msgs = [r.getMessage() for r in caplog.records]
    assert msgs == ["boom 0", "another kind"]
    rl.period = 0.0  # the period is over: the next line says how many were held back
    with caplog.at_level(logging.ERROR, logger="skeptic.test"):
        rl("internal", "boom again")
    assert caplog.records[-1].getMessage() == "boom again (999 more like it in the last 0 s)"


def test_a_lone_robot_never_waits_for_a_batch_to_gather() -> None:
    eng = _engine(linger_ms=50.0)
    try:
        now = eng.clock()
        req, checked = _req("lone", 0)
        job = Job(req, checked, now, "application/json", None, deadline=now + 0.0667)
        eng._ready.append(job)
        eng._rate, eng._rate_at = 15.0, now  # one robot at 15 Hz: 0.75 arrivals in 50 ms
        assert eng._linger(now) == 0.0
        eng._rate = 200.0  # at a fleet's rate, but no other episode has stepped: nobody to wait for
        assert eng._linger(now) == 0.0
        eng._seen.update({f"robot{i}": now for i in range(20)})
        assert eng._linger(now) == 0.0  # ...and no two steps were ever unanswered at once
        eng._overlap_at = now
        # a fleet of 20 stepping concurrently: 10 expected in 50 ms, so the batch waits for them
        assert eng._linger(now) == pytest.approx(0.050, abs=1e-6)
        eng.cost.fixed, eng.cost.per_row, eng.cost.memory = 0.030, 0.0, 1.0
        # never past the deadline: 66.7 ms - a 30 ms batch - 3 ms of slack leaves 33.7 ms
        assert eng._linger(now) == pytest.approx(0.0667 - 0.030 - 0.003, abs=1e-6)
        eng._ready.clear()
    finally:
        eng.stop()


def test_a_lone_client_stepping_as_fast_as_it_is_answered_is_never_waited_for() -> None:
    # its next step cannot arrive before this one's answer, whatever its rate says: a replay
    # or a 100 Hz robot made every step wait out the whole linger
    eng = _engine(linger_ms=60_000.0)
    try:
        t0 = time.monotonic()
        for t in range(40):
            assert eng.submit(*_req("fast", t)).result(10).response["t"] == t
        assert eng._rate > 30  # a rate that alone would have asked for the linger...
        assert time.monotonic() - t0 < 30  # ...and 40 minute-long waits did not happen
        eng._seen.update({"other": eng.clock()})  # another robot that could join...
        eng._overlap_at = eng.clock()  # ...and steps seen overlapping: wait again
        req, checked = _req("fast", 40)
        now = eng.clock()
        eng._ready.append(Job(req, checked, now, "application/json", None,
                               deadline=now + 120.0))
        eng._busy["fast"] = collections.deque()
        assert eng._linger(now) > 1.0
        eng._ready.clear()
        eng._busy.clear()
    finally:
        eng.stop()


def test_a_client_stepping_its_episodes_one_after_another_is_never_waited_for() -> None:
    # a controller of several robots (or a benchmark) stepping each episode as soon as the last
    # step was answered: a fleet's rate and active episodes, but no step ever joins a batch
    eng = _engine(linger_ms=60_000.0)
    try:
        for t in range(8):
            for i in range(4):
                fut = eng.submit(*_req(f"arm{i}", t, deadline_ms=60_000.0))
                assert fut.result(10).response["t"] == t  # a minute's linger would time out
        # a rate that expects many steps within a minute's linger, and four episodes to send them
        assert eng._rate > 1 and eng._joinable(eng.clock()) == 4
        assert eng._overlap_at == float("-inf")
        # two steps unanswered at once (the worker held at its plan): batches may linger again
        with eng.store.lock:
            first = eng.submit(*_req("arm0", 8))
            second = eng.submit(*_req("arm1", 8))
            assert eng.clock() - eng._overlap_at < 1.0
        assert first.result(10).response["t"] == second.result(10).response["t"] == 8
    finally:
        eng.stop()


def test_under_load_a_batch_waits_for_the_steps_about_to_arrive() -> None:
    eng = _engine(linger_ms=60_000.0, max_batch=6)
    sizes: list[int] = []
    original = eng.safety.step_batch

    def spy(inputs: list[StepInput]):  # type: ignore[no-untyped-def]
        sizes.append(len(inputs))
        return original(inputs)

    eng.safety.step_batch = spy  # type: ignore[method-assign]
    try:
        eng._rate, eng._rate_at = 1000.0, eng.clock()  # a busy fleet
        eng._seen.update({f"fleet{i}": eng.clock() for i in range(6)})
        eng._overlap_at = eng.clock()
        futs = []
        for i in range(6):
            futs.append(eng.submit(*_req(f"fleet{i}", 0, deadline_ms=60_000.0)))
            time.sleep(0.02)
        for f in futs:  # started when full: a minute's linger would time these out
            assert f.result(10).response["t"] == 0
        # six steps 20 ms apart made one batch
        assert sizes == [6]
    finally:
        eng.stop()


def test_the_cli_sets_the_late_guard_the_parse_budget_and_the_keep_alive() -> None:
    from service.__main__ import parse_args

    default = parse_args(["--bundle", str(TOY)])
    assert default.engine.late_target == EngineConfig.late_target
    assert default.http.parse_ms_per_turn == 1.0
    assert default.engine.late_quiet_s == 1.0 and default.http.keep_alive == 5.0
    c = parse_args(["--bundle", str(TOY), "--late-target", "0.01", "--parse-ms-per-turn", "0.5",
                    "--late-cap-ms", "30", "--late-quiet-s", "2", "--keep-alive", "2"])
    assert c.engine.late_target == 0.01 and c.http.parse_ms_per_turn == 0.5
    assert c.http.keep_alive == 2.0
    rt = Runtime(c)
    try:
        late = rt.engine.late
        assert late.target == 0.01 and late.cap == 0.030 and late.quiet == 2.0
    finally:
        rt.close()
    for bad in (["--late-target", "1"], ["--late-target", "-0.1"], ["--parse-ms-per-turn", "0"],
                ["--late-cap-ms", "-1"], ["--late-quiet-s", "-1"], ["--keep-alive", "0"]):
        with pytest.raises(SystemExit):
            parse_args(["--bundle", str(TOY), *bad])
