"""The garbage collector's policy for a long-running service: what start-up built is frozen.

Why: CPython's full (generation 2) collection walks every tracked object. After start-up that is
some 70,000 objects (the modules, onnx and pydantic schemas, the FastAPI app) that live as long
as the process, and a full collection over them paused every thread of the Franka service for
52 to 64 ms, a few times a minute: every robot's step in flight, and every refusal, waited for
it (refusal p99 about 60 ms at 48 robots). `gc.freeze()` moves them to a permanent generation
the collector no longer scans; full collections then cover only what the service made since
(episode state, caches) and took 2 to 4 ms. Cycles made later are still collected as before.

`watch_pauses` times every collection into `skeptic_gc_pause_seconds{generation}`, so an operator
sees the pauses a robot's step can be stuck behind.
"""

from __future__ import annotations

import gc
import time
from collections.abc import Callable
from typing import Any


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
