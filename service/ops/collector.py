"""The garbage collector's policy for a long-running service: what start-up built is frozen.

Why: CPython's full (generation 2) collection walks every tracked object. After start-up that is
tens of thousands of objects (the modules, onnx and pydantic schemas, the FastAPI app) that live
as long as the process, and a full collection over them pauses every thread: every robot's step
in flight, and every refusal, waits for it. `gc.freeze()` moves them to a permanent generation
the collector no longer scans; full collections then cover only what the service made since
(episode state, caches). Cycles made later are still collected as before.

Young collections, each pausing every thread too, ran many times a second at CPython's default
threshold of 700 containers: a step allocates far more than that, and nearly all of it is freed
by reference counting anyway. A higher threshold makes them rare (the measured pauses:
docs/results/fleet_runs/2026-12-20/event-loop/).

`settle` does both once the service has started, then times every later collection into
`skeptic_gc_pause_seconds{generation}`, so an operator sees the pauses a robot's step can be stuck
behind (the freeze's own collection is not counted).
"""

from __future__ import annotations

import gc
import time
from collections.abc import Callable
from typing import Any

YOUNG_THRESHOLD = 7000
"""Net new containers between young collections (CPython's default is 700)."""


def settle(histogram: Any, *, freeze: bool = True, young_threshold: int = YOUNG_THRESHOLD) -> None:
    """The service's collector policy, applied once start-up is done: freeze what start-up built
    (`freeze`), collect the young generation every `young_threshold` net new containers (0:
    CPython's default), and time every collection from then on."""
    if freeze:
        freeze_startup()
    if young_threshold > 0:
        _, older, oldest = gc.get_threshold()
        gc.set_threshold(young_threshold, older, oldest)
    watch_pauses(histogram)


def freeze_startup() -> int:
    """Collect once, then freeze every object alive; returns how many were frozen."""
    gc.collect()
    gc.freeze()
    return gc.get_freeze_count()


def watch_pauses(histogram: Any) -> Callable[[str, dict[str, Any]], None]:
    """Time every collection into `histogram` (labelled by generation); returns the callback,
    which `gc.callbacks.remove` takes out again. One clock is enough: a collection holds the GIL
    from its start to its stop, so two never overlap."""
    started: dict[str, float] = {}
    children = [histogram.labels(str(g)) for g in range(3)]

    def callback(phase: str, info: dict[str, Any]) -> None:
        if phase == "start":
            started["t"] = time.perf_counter()
        elif "t" in started:
            children[min(int(info["generation"]), 2)].observe(
                time.perf_counter() - started.pop("t"))

    gc.callbacks.append(callback)
    return callback
