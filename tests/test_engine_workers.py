"""Several inference workers on one step queue: two batches run at once, and nothing else
changes: the same answers as one worker, one step per episode at a time and in order, the
episode caps across batches in flight, one audit line per answered step, admission that counts
the free worker."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from service.audit import AuditLog, read_episode
from service.engine import EngineConfig, StepEngine
from service.episodes import EpisodeStore, StoreConfig
from service.metrics import Metrics
from service.protocol import ProtocolError
from tests.conftest import TOY
from tests.test_engine import _filter, _req


def _engine(workers: int, tmp_path: Path | None = None, max_episodes: int = 256,
            **cfg: Any) -> StepEngine:
    safety = _filter(TOY)
    metrics = Metrics()
    store = EpisodeStore(safety, config=StoreConfig(max_episodes=max_episodes), metrics=metrics)
    audit = AuditLog(tmp_path / "audit") if tmp_path is not None else None
    return StepEngine(safety, store, bundle_name="toy", bundle_version="1", audit=audit,
                      metrics=metrics, config=EngineConfig(workers=workers, **cfg)).start()


def _gate_first_batch(eng: StepEngine) -> tuple[threading.Event, threading.Event]:
    """The first batch's embed waits for the returned gate; later batches run freely.
    Returns (gate, entered): `entered` is set once the first batch is inside."""
    gate, entered = threading.Event(), threading.Event()
    embed: Callable[..., Any] = eng.safety.model.embed
    calls = [0]
    lock = threading.Lock()

    def gated(obs):  # type: ignore[no-untyped-def]
        with lock:
            calls[0] += 1
            first = calls[0] == 1
        if first:
            entered.set()
            gate.wait(10)
        return embed(obs)

    eng.safety.model.embed = gated  # type: ignore[method-assign]
    return gate, entered


def test_a_second_worker_answers_while_the_first_is_held() -> None:
    eng = _engine(workers=2)
    gate, entered = _gate_first_batch(eng)
    try:
        held = eng.submit(*_req("held", 0))
        assert entered.wait(5)
        other = eng.submit(*_req("other", 0))
        assert other.result(5).response["t"] == 0  # answered with the first batch still held
        assert not held.done()
        gate.set()
        assert held.result(5).response["t"] == 0
    finally:
        gate.set()
        eng.stop()


def test_one_worker_waits_for_the_batch_in_flight() -> None:
    """The test above is about the second worker: with one, the other step waits."""
    eng = _engine(workers=1)
    gate, entered = _gate_first_batch(eng)
    try:
        held = eng.submit(*_req("held", 0))
        assert entered.wait(5)
        other = eng.submit(*_req("other", 0))
        time.sleep(0.3)
        assert not other.done()
        gate.set()
        assert held.result(5).response["t"] == 0 and other.result(5).response["t"] == 0
    finally:
        gate.set()
        eng.stop()


def _run_fleet(eng: StepEngine, episodes: int, steps: int, seed: int) -> dict[str, list[Any]]:
    """Every episode's steps, all submitted at once (a later t waits behind its predecessor);
    the answers by episode."""
    rng = np.random.default_rng(seed)
    xs = rng.uniform(-2.5, -1.0, size=(episodes, steps))
    futs = {f"e{i}": [eng.submit(*_req(f"e{i}", t, float(xs[i, t]))) for t in range(steps)]
            for i in range(episodes)}
    return {eid: [f.result(10).response for f in fs] for eid, fs in futs.items()}


def test_two_workers_answer_as_one_does(tmp_path: Path) -> None:
    one, two = _engine(workers=1), _engine(workers=2, tmp_path=tmp_path)
    try:
        a = _run_fleet(one, episodes=12, steps=8, seed=3)
        b = _run_fleet(two, episodes=12, steps=8, seed=3)
    finally:
        one.stop()
        two.stop()
    for eid in a:
        assert [r["t"] for r in b[eid]] == list(range(8))  # in order
        for r1, r2 in zip(a[eid], b[eid], strict=True):
            assert r2["intervened"] == r1["intervened"]
            np.testing.assert_allclose(r2["action"], r1["action"], atol=1e-5)
            for key in ("value", "radius", "pessimistic_value", "prediction_error"):
                x1, x2 = r1["diagnostics"][key], r2["diagnostics"][key]
                assert (x1 is None) == (x2 is None), key
                if x1 is not None:
                    assert x2 == pytest.approx(x1, abs=1e-5), key
        # every answered step has its audit line, once, in order, whichever worker ran it
        assert [x["t"] for x in read_episode(tmp_path / "audit", eid)] == list(range(8))


def test_the_episode_cap_counts_new_episodes_in_another_workers_batch() -> None:
    eng = _engine(workers=2, max_episodes=2)
    gate, entered = _gate_first_batch(eng)
    try:
        held = eng.submit(*_req("a", 0))  # new, planned, not committed while held
        assert entered.wait(5)
        assert eng.submit(*_req("b", 0)).result(5).response["t"] == 0
        with pytest.raises(ProtocolError) as e:
            eng.submit(*_req("c", 0)).result(5)
        assert e.value.code == "too_many_episodes"
        gate.set()
        assert held.result(5).response["t"] == 0
        assert sorted(eng.store.episodes) == ["a", "b"]
        # committed, the pending count is back to nothing
        assert eng._planned_new == 0 and not eng._planned_by_client
    finally:
        gate.set()
        eng.stop()


def test_admission_predicts_the_free_worker_not_the_busy_one() -> None:
    """With one worker held in a long batch and the other idle, a step is answered by the idle
    one: admitted where one worker would refuse it."""
    for workers, admitted in ((1, False), (2, True)):
        eng = _engine(workers=workers)
        now = [100.0]
        eng.clock = lambda now=now: now[0]  # type: ignore[misc]
        gate, entered = _gate_first_batch(eng)
        try:
            first = eng.submit(*_req("first", 0))
            assert entered.wait(5)
            eng.cost.fixed, eng.cost.per_row, eng.cost.memory = 0.0, 0.002, 1.0
            busy = next(i for i, end in enumerate(eng._ends) if end)
            eng._ends[busy] = now[0] + 0.080  # the held batch: 80 ms to go
            eng._rate, eng._rate_at = 0.0, now[0]
            finish = eng._expected_finish(now[0], behind=False)
            assert finish == pytest.approx(now[0] + (0.002 if admitted else 0.082))
            assert (eng.precheck() is None) == admitted
            if admitted:
                assert eng.submit(*_req("next", 0)).result(5).response["t"] == 0
            gate.set()
            assert first.result(5).response["t"] == 0
        finally:
            gate.set()
            eng.stop()


def test_batches_ahead_go_to_the_workers_in_turn() -> None:
    eng = _engine(workers=2, max_batch=4)
    now = [100.0]
    eng.clock = lambda: now[0]
    gate, entered = _gate_first_batch(eng)
    try:
        first = eng.submit(*_req("first", 0))
        assert entered.wait(5)
        eng.cost.fixed, eng.cost.per_row, eng.cost.memory = 0.010, 0.0, 1.0
        eng._rate, eng._rate_at = 0.0, now[0]
        with eng._cv:
            eng._ends[:] = [now[0] + 0.030, now[0] + 0.050]  # both busy: free at 30 and 50 ms
            # no full batch ahead: the first free worker, then its own batch
            assert eng._expected_finish(now[0], False) == pytest.approx(now[0] + 0.040)
            eng._screened = 4  # one full batch ahead takes the first free worker
            assert eng._expected_finish(now[0], False) == pytest.approx(now[0] + 0.060)
            eng._screened = 8  # two: the second round on the first worker
            assert eng._expected_finish(now[0], False) == pytest.approx(now[0] + 0.050)
            eng._screened = 0
            eng._ends[:] = [0.0, 0.0]
        gate.set()
        assert first.result(5).response["t"] == 0
    finally:
        gate.set()
        eng.stop()


def test_the_cli_sets_the_workers() -> None:
    from service.__main__ import parse_args
    from service.runtime import Runtime

    assert parse_args(["--bundle", str(TOY)]).engine_workers == EngineConfig.workers
    c = parse_args(["--bundle", str(TOY), "--engine-workers", "2"])
    rt = Runtime(c)
    try:
        assert rt.engine.config.workers == 2
        rt.warm_up()
        names = {t.name for t in threading.enumerate()}
        assert {"skeptic-engine-0", "skeptic-engine-1"} <= names
    finally:
        rt.close()
    with pytest.raises(SystemExit):
        parse_args(["--bundle", str(TOY), "--engine-workers", "0"])
