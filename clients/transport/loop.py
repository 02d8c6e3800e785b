"""A rate-keeping control loop over any Transport: 15 Hz by default, with a safe fallback.

Every tick sends one StepRequest and waits for the answer until the tick's deadline, 1 / rate
after the request left. An answer in time is executed. When the deadline passes first, the
loop does not wait: it applies the client's own fallback, counts a deadline miss, and discards
the late answer when it comes (its round trip still enters the latency statistics). The next
request carries `executed_action` = what was really applied, so the service's model rolls
forward with the action the robot executed, not with the one it answered too late.

Fallbacks (`fallback=`):
- "hold" (default): repeat the last action the service answered in time, i.e. the last action
  the filter passed as safe. For a Dubins car, which cannot stop (constant speed), holding the
  last safe turn rate is the conservative choice.
- "zero": the zero action (`zero_action`, default all zeros of the action's shape): turn rate 0
  for the Dubins car, a stop for a velocity-controlled robot such as the toy point.

The first step of an episode has no deadline: the robot does not move before the filter has
answered once (it also pays the connection's warm-up). A transport failure after that (no route,
no answer at all) is handled like a miss, and so is a 503 `overloaded` refusal (the service at
capacity refuses at once rather than answer late; the first step retries it for a while); any
other refusal by the service (ServiceError) is raised.
Without a rate (`rate_hz=None`) the loop runs as fast as the service answers, with no deadlines.

A step that fails at once in a way that shows no worker took it (zenoh finalised the query
without a reply, the connection failed, 503 `not_owner` or `no_worker`) is sent again within its
own tick, `retry_gap` seconds later, while at least two gaps are left before the deadline: during
a hand-over the new owner starts serving at some instant inside a tick, and waiting for the next
tick would add up to a period to every moved robot's stall. An `overloaded` refusal is not sent
again (the service asked for less).

Fencing: every answer of a fleet names its worker (`owner`) and that worker's ownership epoch
of the episode; each request carries the last accepted pair as `fence`. An answer whose epoch
is below the fence's comes from a replaced owner (a worker that woke from a pause and answered
a step it no longer owns): it is never executed, the fallback is (`LoopStats.fenced_answers`).
A worker that holds the episode at an epoch below the fence restarts it at radius q_max.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from clients.http import ServiceError
from clients.transport.base import Pending, Transport, TransportError, latency_summary

FALLBACKS: tuple[str, ...] = ("hold", "zero")
OVERRUN_SLACK_S = 1e-3
"""A tick that starts later than this after its slot counts as an overrun (the loop fell behind:
the environment step plus the answer took longer than the period)."""
FIRST_STEP_TRIES = 20
"""How often an episode's first step is sent again while the service refuses it as overloaded."""


MISS_CODES: tuple[str, ...] = ("overloaded", "not_owner", "no_worker")
"""503 refusals that cost a tick, not the episode: the service at capacity, a fleet step that
reached a worker its shard just left (the next step reaches the new owner), or a proxy with no
worker to reach this instant (docker/nginx)."""


def _overloaded(e: Exception) -> bool:
    return isinstance(e, ServiceError) and e.status == 503 and e.code in MISS_CODES


RETRY_CODES: tuple[str, ...] = ("not_owner", "no_worker")
"""503 refusals sent again within the tick (no worker took the step); not `overloaded`."""


def _retryable(e: Exception) -> bool:
    return isinstance(e, TransportError) or (
        isinstance(e, ServiceError) and e.status == 503 and e.code in RETRY_CODES)


@dataclass
class Tick:
    """One control step: what was applied, and whether the service's answer made it."""

    t: int
    action: np.ndarray
    response: dict[str, Any] | None
    """None when the deadline was missed and the fallback was applied."""
    missed: bool
    latency_ms: float | None
    """Round trip of an answer in time (None on a miss)."""
    fenced: bool = False
    """The answer came in time from a replaced owner and was refused (`missed` too)."""
    retries: int = 0
    """Times the step was sent again within its tick (`retry_gap`)."""
    error: str | None = None
    """On a miss, why: the refusal's code, `transport` (no answer at all), or None (late)."""


@dataclass
class LoopStats:
    rate_hz: float | None
    fallback: str
    steps: int = 0
    deadline_misses: int = 0
    late_answers: int = 0
    """Answers that arrived after their deadline (discarded)."""
    lost_answers: int = 0
    """Missed requests never answered, or answered with an error, by the end of the episode."""
    refusals: int = 0
    """Steps the service refused as overloaded (the fallback was applied)."""
    transport_errors: int = 0
    retries: int = 0
    """Steps sent again within their tick after a failure that no worker took (`retry_gap`)."""
    fenced_answers: int = 0
    """Answers of a replaced owner (epoch below the fence), refused: the fallback ran."""
    overruns: int = 0
    latencies_ms: list[float] = field(default_factory=list)
    """Client round trip of every answer, in time or late."""

    def latency(self) -> dict[str, float | None]:
        return latency_summary(self.latencies_ms)

    def to_json(self) -> dict[str, Any]:
        return {"rate_hz": self.rate_hz, "fallback": self.fallback, "steps": self.steps,
                "deadline_misses": self.deadline_misses, "late_answers": self.late_answers,
                "lost_answers": self.lost_answers, "refusals": self.refusals,
                "transport_errors": self.transport_errors, "retries": self.retries,
                "fenced_answers": self.fenced_answers,
                "overruns": self.overruns, "latency_ms": self.latency()}


class RateLoop:
    def __init__(
        self,
        transport: Transport,
        rate_hz: float | None = 15.0,
        *,
        fallback: str = "hold",
        zero_action: Any | None = None,
        first_timeout: float | None = None,
        retry_gap: float | None = 0.015,
        clock: Callable[[], float] = time.perf_counter,
        sleep: Callable[[float], None] = time.sleep,
    ) -> None:
        if fallback not in FALLBACKS:
            raise ValueError(f"fallback {fallback!r} is not one of {FALLBACKS}")
        if rate_hz is not None and not (np.isfinite(rate_hz) and rate_hz > 0):
            raise ValueError(f"rate {rate_hz} Hz is not a positive number")
        self.transport = transport
        self.rate_hz = rate_hz
        self.period = None if rate_hz is None else 1.0 / rate_hz
        self.fallback = fallback
        self.zero_action = None if zero_action is None else np.asarray(zero_action, dtype=float)
        self.first_timeout = first_timeout
        self.retry_gap = retry_gap
        """Seconds before a step that no worker took is sent again within its tick (None:
        never; module docstring)."""
        self.clock, self.sleep = clock, sleep
        self.stats = LoopStats(rate_hz=rate_hz, fallback=fallback)
        self._late: list[Pending] = []
        self.begin_episode()

    def begin_episode(self) -> None:
        self._fence: dict[str, Any] | None = None
        """The owner and epoch of the last answer executed in this episode."""
        self._last_safe: np.ndarray | None = None
        self._applied: np.ndarray | None = None
        self._next: float | None = None

    def _fallback_action(self) -> np.ndarray:
        if self.fallback == "hold" and self._last_safe is not None:
            return self._last_safe.copy()
        if self.zero_action is not None:
            return self.zero_action.copy()
        assert self._last_safe is not None  # the first step always has an answer
        return np.zeros_like(self._last_safe)

    def _harvest(self) -> None:
        keep = []
        for p in self._late:
            if not p.done():
                keep.append(p)
            elif p.ok:
                self.stats.late_answers += 1
                self.stats.latencies_ms.append(p.latency_ms or 0.0)
            else:
                self.stats.lost_answers += 1
        self._late = keep

    def step(self, request: Mapping[str, Any]) -> Tick:
        """One tick: wait for the tick's slot, send, apply the answer or the fallback."""
        req = dict(request)
        t = int(req["t"])
        self._harvest()
        if self.period is None:
            return self._step_blocking(req, t)
        if self._next is not None:
            now = self.clock()
            if now < self._next:
                self.sleep(self._next - now)
            elif now > self._next + OVERRUN_SLACK_S:
                self.stats.overruns += 1
        if self._applied is not None:
            req["executed_action"] = self._applied.tolist()
        if self._fence is not None:
            req["fence"] = self._fence
        self.stats.steps += 1
        if self._applied is None:  # first step: the robot waits for the filter
            tick = self._step_blocking(req, t, count=False)
            self._next = self.clock()
            return tick
        sent = self.clock()
        self._next = deadline = sent + self.period
        pending: Pending | None = self.transport.submit(req)
        first_sent = pending.sent
        response, error, retries = None, None, 0
        while pending is not None:
            try:
                if pending.wait(max(0.0, deadline - self.clock())):
                    response = pending.result(0)
                break
            except TransportError as e:
                self.stats.transport_errors += 1
                error, failure = "transport", e
            except ServiceError as e:
                if not _overloaded(e):
                    raise
                self.stats.refusals += 1
                error, failure = e.code, e
            pending = None
            gap = self.retry_gap
            if gap is not None and _retryable(failure) and deadline - self.clock() >= 2 * gap:
                self.sleep(gap)
                retries += 1
                self.stats.retries += 1
                pending = self.transport.submit(req)
        fenced = response is not None and self._replaced(response)
        if fenced:
            self.stats.fenced_answers += 1
            response, error = None, "fenced"
        if response is None:
            self.stats.deadline_misses += 1
            if pending is not None:
                self._late.append(pending)
            action = self._fallback_action()
            self._applied = action
            return Tick(t=t, action=action, response=None, missed=True, latency_ms=None,
                        fenced=fenced, retries=retries, error=error)
        assert pending is not None
        latency = pending.latency_ms
        if retries and pending.received is not None:  # the robot's wait, from the first send
            latency = (pending.received - first_sent) * 1000.0
        self.stats.latencies_ms.append(latency or 0.0)
        tick = self._accept(t, response, latency)
        tick.retries = retries
        return tick

    def _step_blocking(self, req: dict[str, Any], t: int, count: bool = True) -> Tick:
        if count:
            self.stats.steps += 1
        t0 = self.clock()
        for attempt in range(FIRST_STEP_TRIES):
            try:
                response = self.transport.step(req, timeout=self.first_timeout)
                break
            except ServiceError as e:
                if not _overloaded(e) or attempt == FIRST_STEP_TRIES - 1:
                    raise
                self.stats.refusals += 1
                self.sleep(self.period or 0.05)
        latency = (self.clock() - t0) * 1000.0
        self.stats.latencies_ms.append(latency)
        return self._accept(t, response, latency)

    def _replaced(self, response: dict[str, Any]) -> bool:
        """Whether the answer's epoch is below the last executed one's (a replaced owner)."""
        epoch = response.get("epoch")
        return (self._fence is not None and isinstance(epoch, int)
                and epoch < int(self._fence["epoch"]))

    def _accept(self, t: int, response: dict[str, Any], latency: float | None) -> Tick:
        epoch, owner = response.get("epoch"), response.get("owner")
        if isinstance(epoch, int) and isinstance(owner, str):
            self._fence = {"owner": owner, "epoch": epoch}
        action = np.asarray(response["action"], dtype=float)
        self._last_safe = action
        self._applied = action
        return Tick(t=t, action=action, response=response, missed=False, latency_ms=latency)

    def end_episode(self, episode_id: str, grace: float = 2.0) -> dict[str, Any]:
        """End the episode on the service once its late answers are in (up to `grace` seconds;
        the end request must not overtake steps still in flight on another path, e.g. a
        pub/sub request behind which a zenoh query would otherwise be served first). Answers
        still out by then count as lost."""
        until = self.clock() + grace
        for p in self._late:
            p.wait(max(0.0, until - self.clock()))
        summary = self.transport.end(episode_id)
        self._harvest()
        self.stats.lost_answers += len(self._late)
        self._late = []
        self.begin_episode()
        return summary
