"""The HTTP event loop's work in turns: what the fast path defers runs a budget's worth a turn,
so the loop reads its sockets between turns and a refusal is never stuck behind a burst.

`Deadlines` sweeps connections whose headers (or fast-path body) are late, one timer for all;
`Outbox` writes answers resolved on other threads a few a turn, after one wake-up a burst;
`Intake` parses and submits the steps that passed their screen within a time budget a turn.
"""

from __future__ import annotations

import asyncio
import collections
import logging
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any

from service.ops.logs import RateLimitedLog

log = logging.getLogger("skeptic.http")


class Deadlines:
    """Connections whose request headers (or fast-path body) are still arriving, swept a few
    times per timeout.

    One sweep timer for the whole server instead of a timer armed and cancelled per request: a
    keep-alive robot at 15 Hz starts a request every 67 ms, and two timer heap operations per
    request were a share of the event loop worth saving."""

    def __init__(self, timeout: float, expire: str = "_expire") -> None:
        self.timeout = timeout
        self.expire = expire
        self.period = min(max(timeout / 4, 0.05), 1.0)
        self.pending: dict[Any, float] = {}
        self._armed = False

    def start(self, conn: Any, now: float) -> None:
        self.pending[conn] = now
        if not self._armed:
            self._armed = True
            conn.loop.call_later(self.period, self._sweep, conn.loop)

    def done(self, conn: Any) -> None:
        self.pending.pop(conn, None)

    def _sweep(self, loop: asyncio.AbstractEventLoop) -> None:
        now = loop.time()
        late = [c for c, t in self.pending.items() if now - t > self.timeout]
        for c in late:
            del self.pending[c]
            getattr(c, self.expire)()
        if self.pending:
            loop.call_later(self.period, self._sweep, loop)
        else:
            self._armed = False


class Outbox:
    """Fast-path answers resolved on other threads, written by the event loop a few per turn.

    The step engine resolves a whole batch's futures at once. Written in one go, a big batch's
    answers held the loop for milliseconds, and a step that arrived meanwhile (a refusal, due at
    once) waited behind all of them. Written `per_turn` at a time, the loop reads its sockets
    between turns. A burst also costs one thread-safe wake-up instead of one per answer."""

    def __init__(self, loop: asyncio.AbstractEventLoop, per_turn: int) -> None:
        self.loop = loop
        self.per_turn = max(per_turn, 1)
        self._items: collections.deque[tuple[Callable[[Any, Future[Any]], None], Any,
                                             Future[Any]]] = collections.deque()
        self._lock = threading.Lock()
        self._armed = False
        self._log = RateLimitedLog(log)

    def put(self, done: Callable[[Any, Future[Any]], None], cycle: Any,
            fut: Future[Any]) -> None:
        """From any thread: `done(cycle, fut)` will run on the loop."""
        with self._lock:
            self._items.append((done, cycle, fut))
            if self._armed:
                return
            self._armed = True
        self.loop.call_soon_threadsafe(self._drain)

    def _drain(self) -> None:
        for _ in range(self.per_turn):
            with self._lock:
                if not self._items:
                    self._armed = False
                    return
                done, cycle, fut = self._items.popleft()
            try:
                done(cycle, fut)
            except Exception:  # one failed write must not stop the answers behind it
                self._log("outbox", "writing a fast-path answer failed", exc_info=True)
        self.loop.call_soon(self._drain)  # the loop polls its sockets before this runs


class Intake:
    """Fast-path requests that passed the route's cheap screen, parsed and submitted within a
    time budget a turn of the event loop.

    A step's parse, check and submit cost the loop many times its screen (the token and the overload
    precheck). Run where its bytes were read, a loop turn that found many steps ready held every
    request behind them for milliseconds, a refusal (due at once) included. Deferred here, the
    loop answers what it can answer at once (refusals, errors) in the turn that reads it, and
    spends at most `budget` seconds a turn on the rest (at least one step, so the queue always
    moves) before it reads its sockets again. Loop-only: no lock."""

    def __init__(self, loop: asyncio.AbstractEventLoop, budget: float,
                 clock: Callable[[], float] = time.perf_counter) -> None:
        self.loop = loop
        self.budget = budget
        self.clock = clock
        self._items: collections.deque[tuple[Callable[[Any, Any], None], Any, Any]] = (
            collections.deque())
        self._armed = False
        self._log = RateLimitedLog(log)

    def put(self, run: Callable[[Any, Any], None], cycle: Any, later: Any) -> None:
        """`run(cycle, later)` will run on the loop, after at least one poll of its sockets."""
        self._items.append((run, cycle, later))
        if not self._armed:
            self._armed = True
            self.loop.call_soon(self._drain)

    def __len__(self) -> int:
        return len(self._items)

    def _drain(self) -> None:
        items, clock = self._items, self.clock
        end = clock() + self.budget
        while items:
            run, cycle, later = items.popleft()
            try:
                run(cycle, later)
            except Exception:  # one failure must not strand the steps behind it
                self._log("intake", "running a fast-path step failed", exc_info=True)
            if clock() >= end:
                break
        if items:
            self.loop.call_soon(self._drain)
        else:
            self._armed = False
