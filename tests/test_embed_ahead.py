"""The step engine embeds admitted steps on a thread of their own while they wait for their
batch: the batch then skips the encoder for them, and nothing else changes (the same answers,
within 1e-5, as a batch that embeds its own rows; a failure there is the batch's to report)."""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from benchmarks.step_latency import random_action, random_observation
from service.engine import EngineConfig, StepEngine
from service.episodes import EpisodeStore, StoreConfig
from service.filters import NonFiniteOutputError, SafetyFilter, StepInput
from service.metrics import Metrics
from tests.conftest import TOY
from tests.test_engine import _filter, _req


def _engine(safety: SafetyFilter | None = None, **cfg: Any) -> StepEngine:
    safety = safety or _filter(TOY)
    metrics = Metrics()
    store = EpisodeStore(safety, config=StoreConfig(), metrics=metrics)
    return StepEngine(safety, store, bundle_name="toy", bundle_version="1", metrics=metrics,
                      config=EngineConfig(**cfg)).start()


def _spy_embed(safety: SafetyFilter) -> list[tuple[str, int]]:
    """Every encoder call: the calling thread's name and the rows."""
    calls: list[tuple[str, int]] = []
    embed: Callable[..., Any] = safety.model.embed

    def spy(obs):  # type: ignore[no-untyped-def]
        calls.append((threading.current_thread().name, len(next(iter(obs.values())))))
        return embed(obs)

    safety.model.embed = spy  # type: ignore[method-assign]
    return calls


def _until(cond: Callable[[], bool], seconds: float = 5.0) -> bool:
    end = time.monotonic() + seconds
    while not cond() and time.monotonic() < end:
        time.sleep(0.005)
    return cond()


def test_steps_waiting_for_a_batch_are_embedded_ahead_and_their_batch_skips_the_encoder(
) -> None:
    safety = _filter(TOY)
    calls = _spy_embed(safety)
    gate, entered = threading.Event(), threading.Event()
    posterior = safety.model.posterior
    step_batch = safety.step_batch
    sizes: list[int] = []

    def held(*args):  # type: ignore[no-untyped-def]  # the first batch, past its encoder
        if not entered.is_set():
            entered.set()
            gate.wait(10)
        return posterior(*args)

    def counted(inputs):  # type: ignore[no-untyped-def]
        sizes.append(len(inputs))
        return step_batch(inputs)

    safety.model.posterior = held  # type: ignore[method-assign]
    safety.step_batch = counted  # type: ignore[method-assign]
    eng = _engine(safety)
    try:
        first = eng.submit(*_req("first", 0))
        assert entered.wait(5)
        futs = [eng.submit(*_req(f"e{i}", 0, -2.0 + 0.05 * i)) for i in range(6)]
        # embedded while the worker is held: by the embedding thread, before their batch
        assert _until(lambda: sum(n for _, n in calls) >= 7)
        assert sum(n for name, n in calls if name == "skeptic-embed") >= 6
        before = list(calls)
        gate.set()
        answers = [f.result(5) for f in futs]
        assert first.result(5).response["t"] == 0
        assert sizes == [1, 6]
        assert calls == before  # the batch of six ran no encoder call of its own
        assert all(a.response["t"] == 0 for a in answers)
    finally:
        gate.set()
        eng.stop()


def _run(eng: StepEngine, episodes: int, steps: int, seed: int) -> dict[str, list[Any]]:
    rng = np.random.default_rng(seed)
    xs = rng.uniform(-2.5, -1.0, size=(episodes, steps))
    futs = {f"e{i}": [eng.submit(*_req(f"e{i}", t, float(xs[i, t]))) for t in range(steps)]
            for i in range(episodes)}
    return {eid: [f.result(10).response for f in fs] for eid, fs in futs.items()}


def test_answers_embedded_ahead_equal_answers_embedded_in_their_batch() -> None:
    ahead, inline = _engine(embed_ahead=True), _engine(embed_ahead=False)
    calls = _spy_embed(ahead.safety)
    try:
        a = _run(ahead, episodes=12, steps=8, seed=5)
        b = _run(inline, episodes=12, steps=8, seed=5)
    finally:
        ahead.stop()
        inline.stop()
    assert any(name == "skeptic-embed" for name, _ in calls)
    for eid in a:
        assert [r["t"] for r in a[eid]] == list(range(8))
        for r1, r2 in zip(b[eid], a[eid], strict=True):
            assert r2["intervened"] == r1["intervened"]
            np.testing.assert_allclose(r2["action"], r1["action"], atol=1e-5)
            for key in ("value", "radius", "pessimistic_value", "prediction_error"):
                x1, x2 = r1["diagnostics"][key], r2["diagnostics"][key]
                assert (x1 is None) == (x2 is None), key
                if x1 is not None:
                    assert x2 == pytest.approx(x1, abs=1e-5), key


def test_a_batch_with_some_rows_embedded_equals_one_that_embeds_them_all(
    dubins_tiny_bundle: Any,
) -> None:
    """The mixed case of `step_batch`: given embeddings for some rows, one encoder call for the
    rest, in the right rows (a trained bundle, so that rows differ in what they see)."""
    safety = _filter(dubins_tiny_bundle, warm_start=True)
    b = safety.model.bundle
    rng = np.random.default_rng(2)
    rows = [(random_observation(b.manifest, rng), random_action(b.manifest, rng))
            for _ in range(5)]
    plain = [StepInput(None, o, a, "pessimistic", anchor=True) for o, a in rows]
    embeds = safety.model.embed({k: np.stack([o[k] for o, _ in rows]) for k in rows[0][0]})
    calls = _spy_embed(safety)
    some = [StepInput(None, o, a, "pessimistic", anchor=True,
                      embedding=embeds[i] if i in (1, 3) else None)
            for i, (o, a) in enumerate(rows)]
    want, got = safety.step_batch(plain), safety.step_batch(some)
    assert calls[-1][1] == 3  # only the three rows without one went through the encoder
    for (d1, s1), (d2, s2) in zip(want, got, strict=True):  # type: ignore[misc]
        np.testing.assert_allclose(d2.action, d1.action, atol=1e-5)
        np.testing.assert_allclose(s2.s, s1.s, atol=1e-5)
        assert d2.value == pytest.approx(d1.value, abs=1e-5)
    # a wrong embedding in a row changes that row only: the given ones are used
    wrong = [StepInput(None, o, a, "pessimistic", anchor=True,
                       embedding=embeds[(i + 1) % 5] if i == 2 else None)
             for i, (o, a) in enumerate(rows)]
    moved = safety.step_batch(wrong)
    for i, ((_, s1), (_, s3)) in enumerate(zip(want, moved, strict=True)):  # type: ignore[misc]
        assert np.allclose(s3.s, s1.s, atol=1e-5) == (i != 2), i


def test_a_failing_embedding_thread_leaves_the_encoder_to_the_batch() -> None:
    safety = _filter(TOY)
    embed: Callable[..., Any] = safety.model.embed

    def broken_ahead(obs):  # type: ignore[no-untyped-def]
        if threading.current_thread().name == "skeptic-embed":
            raise RuntimeError("encoder unavailable on this thread")
        return embed(obs)

    safety.model.embed = broken_ahead  # type: ignore[method-assign]
    eng = _engine(safety)
    try:
        answers = [eng.submit(*_req(f"e{i}", 0)).result(5) for i in range(4)]
        assert all(not isinstance(a, NonFiniteOutputError) for a in answers)
        assert [a.response["t"] for a in answers] == [0, 0, 0, 0]
    finally:
        eng.stop()


def test_the_cli_turns_the_embedding_thread_off() -> None:
    from service.__main__ import parse_args
    from service.runtime import Runtime

    assert parse_args(["--bundle", str(TOY)]).embed_ahead is True
    c = parse_args(["--bundle", str(TOY), "--no-embed-ahead"])
    rt = Runtime(c)
    try:
        assert rt.engine.config.embed_ahead is False
        rt.warm_up()
        assert "skeptic-embed" not in {t.name for t in threading.enumerate()}
    finally:
        rt.close()
