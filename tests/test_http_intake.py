"""The fast path's intake: steps that passed their screen are parsed and submitted within a time
budget per turn of the event loop, with the loop reading its sockets between turns (so a
request that arrives behind a burst of parses, a refusal among them, is read before all of them
are done). On asyncio's own loop and on uvloop, which the service runs. The budget is measured
on a fake clock that each step advances by one unit, so the turns are exact."""

from __future__ import annotations

import asyncio
import socket
from collections.abc import Callable
from typing import Any

import pytest
import uvloop

from service.http_server import _Intake

LOOPS: dict[str, Callable[[], asyncio.AbstractEventLoop]] = {
    "asyncio": asyncio.new_event_loop, "uvloop": uvloop.new_event_loop}


def _burst(make_loop: Callable[[], asyncio.AbstractEventLoop], budget: float, n: int,
           fail: frozenset[int] = frozenset()) -> list[Any]:
    """n steps put at once, each costing one unit of the fake clock; a request arrives on a
    socket as the first runs. What ran, in order: the steps' numbers and "read"."""
    loop = make_loop()
    events: list[Any] = []
    units = [0.0]
    rsock, wsock = socket.socketpair()
    rsock.setblocking(False)
    try:
        intake = _Intake(loop, budget, clock=lambda: units[0])

        def run(cycle: int, later: str) -> None:
            units[0] += 1.0
            if cycle == 0:
                wsock.send(b"x")  # a request arriving while the burst is parsed
            if cycle in fail:
                raise RuntimeError("a parse failed")
            events.append(cycle)

        def on_read() -> None:
            rsock.recv(16)
            events.append("read")

        def put_all() -> None:  # one turn's reads screened n steps
            for i in range(n):
                intake.put(run, i, "later")

        def check() -> None:
            if len(events) == n - len(fail) + 1:
                loop.stop()
            else:
                loop.call_later(0.005, check)

        loop.add_reader(rsock.fileno(), on_read)
        loop.call_soon(put_all)
        loop.call_soon(check)
        loop.call_later(10.0, loop.stop)  # bounded, whatever happens
        loop.run_forever()
        loop.remove_reader(rsock.fileno())
        assert len(intake) == 0
    finally:
        rsock.close()
        wsock.close()
        loop.close()
    return events


@pytest.mark.parametrize("loop_name", sorted(LOOPS))
def test_a_burst_is_parsed_in_order_within_a_budget_a_turn(loop_name: str) -> None:
    events = _burst(LOOPS[loop_name], budget=2.0, n=40)
    assert [e for e in events if e != "read"] == list(range(40))
    # two steps a turn: the request that arrived during the first turn was read within two
    # turns (uvloop polls before the next; asyncio queues the read behind the turn already
    # scheduled), not after all 40 parses
    assert events.index("read") <= 2 * 2


@pytest.mark.parametrize("loop_name", sorted(LOOPS))
def test_an_unlimited_budget_parses_the_whole_burst_before_reading(loop_name: str) -> None:
    """The control: with no budget the read waits behind the whole burst (what the intake
    exists to avoid), so the test above measures the turns."""
    events = _burst(LOOPS[loop_name], budget=1e9, n=40)
    assert events == [*range(40), "read"]


@pytest.mark.parametrize("loop_name", sorted(LOOPS))
def test_a_turn_runs_one_step_at_least_and_a_failure_strands_none(loop_name: str) -> None:
    events = _burst(LOOPS[loop_name], budget=0.0, n=12, fail=frozenset({0, 4, 5}))
    assert [e for e in events if e != "read"] == [i for i in range(12) if i not in {0, 4, 5}]
    assert events.index("read") <= 2
