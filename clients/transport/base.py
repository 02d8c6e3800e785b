"""The client interface every transport implements, and the Pending answer a loop waits on."""

from __future__ import annotations

import math
import threading
import time
from abc import ABC, abstractmethod
from collections.abc import Mapping, Sequence
from typing import Any, Self

import numpy as np

from service.wire.schema import encode_array


class TransportError(RuntimeError):
    """No answer: the service is unreachable, or did not answer within the timeout."""


class Pending:
    """One request in flight; the transport's receiving side completes it from any thread."""

    __slots__ = ("_done", "_error", "_lock", "_response", "received", "sent")

    def __init__(self) -> None:
        self.sent = time.perf_counter()
        self.received: float | None = None
        self._done = threading.Event()
        self._lock = threading.Lock()
        self._response: dict[str, Any] | None = None
        self._error: BaseException | None = None

    def set_result(self, response: dict[str, Any]) -> None:
        self._finish(response, None)

    def set_error(self, error: BaseException) -> None:
        self._finish(None, error)

    def _finish(self, response: dict[str, Any] | None, error: BaseException | None) -> None:
        with self._lock:
            if self._done.is_set():  # the first answer wins (a resend may answer twice)
                return
            self.received = time.perf_counter()
            self._response, self._error = response, error
            self._done.set()

    def done(self) -> bool:
        return self._done.is_set()

    def wait(self, timeout: float | None = None) -> bool:
        return self._done.wait(timeout)

    @property
    def ok(self) -> bool:
        return self.done() and self._error is None

    @property
    def latency_ms(self) -> float | None:
        """Round trip as the client saw it (None until answered)."""
        return None if self.received is None else (self.received - self.sent) * 1000.0

    def result(self, timeout: float | None = None) -> dict[str, Any]:
        """The response; raises the service's error, or TransportError on timeout."""
        if not self._done.wait(timeout):
            raise TransportError(f"no answer within {timeout:.3g} s")
        if self._error is not None:
            raise self._error
        assert self._response is not None
        return self._response


class Transport(ABC):
    """step / end / model / close, whatever carries the bytes."""

    name: str = "transport"
    timeout: float = 30.0

    @abstractmethod
    def submit(self, request: Mapping[str, Any]) -> Pending:
        """Send a StepRequest now; the answer completes the returned Pending."""

    def step(self, request: Mapping[str, Any], timeout: float | None = None) -> dict[str, Any]:
        """Send and wait (up to `timeout`, default the transport's) for the StepResponse."""
        return self.submit(request).result(self.timeout if timeout is None else timeout)

    @abstractmethod
    def end(self, episode_id: str) -> dict[str, Any]:
        """End the episode on the service; its summary."""

    @abstractmethod
    def model(self) -> dict[str, Any]:
        """The bundle's description (what GET /model answers)."""

    @abstractmethod
    def close(self) -> None: ...

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def wire_value(x: Any, packed: bool, binary: bool) -> Any:
    """An array in wire form: packed (base64, or raw bytes in msgpack) or a nested list."""
    a = np.asarray(x)
    if packed or a.dtype == np.uint8:
        return encode_array(a, binary=binary)
    return a.tolist()


def wire_request(request: Mapping[str, Any], *, packed: bool, binary: bool) -> dict[str, Any]:
    """A StepRequest with numpy arrays turned into what service.wire.schema accepts."""
    body: dict[str, Any] = {
        "episode_id": request["episode_id"],
        "t": int(request["t"]),
        "observation": {k: wire_value(v, packed, binary)
                        for k, v in request["observation"].items()},
        "nominal_action": np.asarray(request["nominal_action"], dtype=float).tolist(),
    }
    if request.get("executed_action") is not None:
        body["executed_action"] = np.asarray(request["executed_action"], dtype=float).tolist()
    if request.get("filter") is not None:
        body["filter"] = request["filter"]
    if request.get("obs_age") is not None:
        body["obs_age"] = int(request["obs_age"])
    if request.get("fence") is not None:
        fence = request["fence"]
        body["fence"] = {"owner": str(fence["owner"]), "epoch": int(fence["epoch"])}
    return body


def latency_summary(latencies_ms: Sequence[float]) -> dict[str, float | None]:
    """p50, p95, p99 and max in milliseconds (None without samples)."""
    xs = [x for x in latencies_ms if math.isfinite(x)]
    if not xs:
        return {"p50": None, "p95": None, "p99": None, "max": None}
    a = np.asarray(xs, dtype=float)
    q = np.percentile(a, [50, 95, 99])
    return {"p50": round(float(q[0]), 3), "p95": round(float(q[1]), 3),
            "p99": round(float(q[2]), 3), "max": round(float(a.max()), 3)}
