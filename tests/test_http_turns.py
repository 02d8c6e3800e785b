"""The fast path's work per turn of the event loop: the outbox (answers resolved on another
thread, written a few per turn) and the intake (steps that passed their screen, parsed within a
time budget a turn). Both must do all their work, in order, with the loop reading its sockets
between turns, so that a request arriving behind a burst (a refusal among them, due within
5 ms) is read before the burst is done. On asyncio's own loop and on uvloop, which the service
runs. The intake's budget is measured on a fake clock that each step advances by one unit, so
its turns are exact."""

from __future__ import annotations

import asyncio
import socket
import threading
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any

import pytest
import uvloop

from service.fronts.http_turns import Intake, Outbox

LOOPS: dict[str, Callable[[], asyncio.AbstractEventLoop]] = {
    "asyncio": asyncio.new_event_loop, "uvloop": uvloop.new_event_loop}

Work = Callable[[int], None]
"""One unit of a burst's work, by its number: records it (and raises for a failing one)."""


def _burst(make_loop: Callable[[], asyncio.AbstractEventLoop],
           start: Callable[[asyncio.AbstractEventLoop, Work], None], n: int,
           fail: frozenset[int] = frozenset()) -> list[Any]:
    """`start(loop, work)` queues n units at once; a request arrives on a socket as the first
    runs. What ran, in order: the units' numbers and "read"."""
    loop = make_loop()
    events: list[Any] = []
    rsock, wsock = socket.socketpair()
    rsock.setblocking(False)
    try:
        def work(i: int) -> None:
            if i == 0:
                wsock.send(b"x")  # a request arriving while the burst runs
            if i in fail:
                raise RuntimeError("this one failed")
            events.append(i)

        def on_read() -> None:
            rsock.recv(16)
            events.append("read")

        def check() -> None:
            if len(events) == n - len(fail) + 1:
                loop.stop()
            else:
                loop.call_later(0.005, check)

        loop.add_reader(rsock.fileno(), on_read)
        loop.call_soon(start, loop, work)
        loop.call_soon(check)
        loop.call_later(10.0, loop.stop)  # bounded, whatever happens
        loop.run_forever()
        loop.remove_reader(rsock.fileno())
    finally:
        rsock.close()
        wsock.close()
        loop.close()
    return events


def _answers(per_turn: int, n: int) -> Callable[[asyncio.AbstractEventLoop, Work], None]:
    """A batch of n futures resolved together, their answers written through an outbox."""
    def start(loop: asyncio.AbstractEventLoop, work: Work) -> None:
        box = Outbox(loop, per_turn)
        futures: list[Future[int]] = [Future() for _ in range(n)]
        for f in futures:
            f.add_done_callback(lambda f: box.put(lambda _c, f: work(f.result()), None, f))
        for i, f in enumerate(futures):
            f.set_result(i)
    return start


def _parses(budget: float, n: int) -> Callable[[asyncio.AbstractEventLoop, Work], None]:
    """n screened steps put in an intake at once, each costing one unit of its fake clock."""
    def start(loop: asyncio.AbstractEventLoop, work: Work) -> None:
        units = [0.0]
        intake = Intake(loop, budget, clock=lambda: units[0])

        def run(i: int, later: object) -> None:
            units[0] += 1.0
            work(i)

        for i in range(n):
            intake.put(run, i, None)
    return start


QUEUES = {"outbox": _answers, "intake": _parses}
"""Each queue by its limit a turn (answers, or units of the intake's fake clock) and burst."""


@pytest.mark.parametrize("queue", sorted(QUEUES))
@pytest.mark.parametrize("loop_name", sorted(LOOPS))
def test_a_burst_runs_in_order_with_reads_between_turns(loop_name: str, queue: str) -> None:
    events = _burst(LOOPS[loop_name], QUEUES[queue](2, 40), 40)
    assert [e for e in events if e != "read"] == list(range(40))
    # two a turn: the request that arrived during the first turn was read within two turns
    # (uvloop polls before the next turn; asyncio queues the read behind the turn already
    # scheduled), not after all 40
    assert events.index("read") <= 2 * 2


@pytest.mark.parametrize("queue", sorted(QUEUES))
@pytest.mark.parametrize("loop_name", sorted(LOOPS))
def test_no_limit_a_turn_runs_the_whole_burst_before_reading(loop_name: str, queue: str) -> None:
    """The control: with no limit a turn the read waits behind the whole burst (what both
    queues exist to avoid), so the test above measures the turns."""
    events = _burst(LOOPS[loop_name], QUEUES[queue](10**9, 40), 40)
    assert events == [*range(40), "read"]


# -- the outbox ------------------------------------------------------------------------------


@pytest.mark.parametrize("loop_name", sorted(LOOPS))
def test_a_failed_write_does_not_stop_the_answers_behind_it(loop_name: str) -> None:
    fail = frozenset({0, 4, 5})
    events = _burst(LOOPS[loop_name], _answers(per_turn=3, n=12), 12, fail)
    assert [e for e in events if e != "read"] == [i for i in range(12) if i not in fail]


def test_answers_put_from_other_threads_all_arrive_in_each_threads_order() -> None:
    loop = uvloop.new_event_loop()
    got: list[tuple[int, int]] = []
    total = 4 * 500
    try:
        box = Outbox(loop, 4)

        def done(cycle: tuple[int, int], fut: Future[None]) -> None:
            got.append(cycle)
            if len(got) == total:
                loop.stop()

        def producer(k: int) -> None:
            for i in range(500):
                f: Future[None] = Future()
                f.add_done_callback(lambda f, c=(k, i): box.put(done, c, f))
                f.set_result(None)

        threads = [threading.Thread(target=producer, args=(k,)) for k in range(4)]
        loop.call_soon(lambda: [t.start() for t in threads])
        loop.call_later(10.0, loop.stop)
        loop.run_forever()
        for t in threads:
            t.join(timeout=10)
    finally:
        loop.close()
    assert len(got) == total
    for k in range(4):
        assert [i for kk, i in got if kk == k] == list(range(500))


# -- the intake ------------------------------------------------------------------------------


@pytest.mark.parametrize("loop_name", sorted(LOOPS))
def test_a_turn_runs_one_step_at_least_and_a_failure_strands_none(loop_name: str) -> None:
    fail = frozenset({0, 4, 5})
    events = _burst(LOOPS[loop_name], _parses(budget=0.0, n=12), 12, fail)
    assert [e for e in events if e != "read"] == [i for i in range(12) if i not in fail]
    assert events.index("read") <= 2
