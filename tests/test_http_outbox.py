"""The fast path's outbox: answers resolved on another thread are all written, in order, a few
per turn of the event loop, with the loop reading its sockets between turns (so a step that
arrives while a batch's answers go out is not held behind all of them). On asyncio's own loop
and on uvloop, which the service runs."""

from __future__ import annotations

import asyncio
import socket
import threading
from collections.abc import Callable
from concurrent.futures import Future
from typing import Any

import pytest
import uvloop

from service.http_server import _Outbox

LOOPS: dict[str, Callable[[], asyncio.AbstractEventLoop]] = {
    "asyncio": asyncio.new_event_loop, "uvloop": uvloop.new_event_loop}


def _burst(make_loop: Callable[[], asyncio.AbstractEventLoop], per_turn: int, n: int,
           fail: frozenset[int] = frozenset()) -> list[Any]:
    """n answers resolved at once; a request arrives on a socket as the first is written.
    What ran, in order: the answers' values and "read"."""
    loop = make_loop()
    events: list[Any] = []
    rsock, wsock = socket.socketpair()
    rsock.setblocking(False)
    try:
        box = _Outbox(loop, per_turn)

        def done(cycle: int, fut: Future[int]) -> None:
            if cycle == 0:
                wsock.send(b"x")  # a step arriving while the batch's answers go out
            if cycle in fail:
                raise RuntimeError("a write failed")
            events.append(fut.result())

        def on_read() -> None:
            rsock.recv(16)
            events.append("read")

        def resolve_all() -> None:  # one batch's futures resolved together
            futures: list[Future[int]] = [Future() for _ in range(n)]
            for i, f in enumerate(futures):
                f.add_done_callback(lambda f, i=i: box.put(done, i, f))
            for i, f in enumerate(futures):
                f.set_result(i)

        def check() -> None:
            if len(events) == n - len(fail) + 1:
                loop.stop()
            else:
                loop.call_later(0.005, check)

        loop.add_reader(rsock.fileno(), on_read)
        loop.call_soon(resolve_all)
        loop.call_soon(check)
        loop.call_later(10.0, loop.stop)  # bounded, whatever happens
        loop.run_forever()
        loop.remove_reader(rsock.fileno())
    finally:
        rsock.close()
        wsock.close()
        loop.close()
    return events


@pytest.mark.parametrize("loop_name", sorted(LOOPS))
def test_a_burst_of_answers_is_written_in_order_with_reads_between_turns(loop_name: str) -> None:
    events = _burst(LOOPS[loop_name], per_turn=2, n=40)
    assert [e for e in events if e != "read"] == list(range(40))
    # the request that arrived during the first turn was read within two turns (uvloop polls
    # before the next turn; asyncio queues the read behind the turn already scheduled), not
    # after all 40 answers
    assert events.index("read") <= 2 * 2


@pytest.mark.parametrize("loop_name", sorted(LOOPS))
def test_one_turn_for_everything_writes_the_whole_burst_before_reading(loop_name: str) -> None:
    """The control: with no limit per turn the read waits behind the whole burst (what the
    outbox exists to avoid), so the test above measures the turns."""
    events = _burst(LOOPS[loop_name], per_turn=10_000, n=40)
    assert events == [*range(40), "read"]


@pytest.mark.parametrize("loop_name", sorted(LOOPS))
def test_a_failed_write_does_not_stop_the_answers_behind_it(loop_name: str) -> None:
    events = _burst(LOOPS[loop_name], per_turn=3, n=12, fail=frozenset({0, 4, 5}))
    assert [e for e in events if e != "read"] == [i for i in range(12) if i not in {0, 4, 5}]


def test_answers_put_from_other_threads_all_arrive_in_each_threads_order() -> None:
    loop = uvloop.new_event_loop()
    got: list[tuple[int, int]] = []
    total = 4 * 500
    try:
        box = _Outbox(loop, 4)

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
