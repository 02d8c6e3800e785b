"""The zenoh session a service opens, and what its callbacks are: explicit endpoints only, a
short lease, answers that are dropped rather than block on a robot that stopped reading.

Multicast scouting is off unless asked (container networks drop multicast). zenoh runs a
declaration's callbacks on its own network threads (`on_zenoh_thread`), which only screen and
enqueue, so that no Python thread is started per declaration.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import zenoh

MODES: tuple[str, ...] = ("peer", "client")
"""The session's zenoh modes: a peer (listening or connecting), or a client of a router."""


@dataclass(frozen=True)
class ZenohSettings:
    """Where the session listens and connects; empty lists mean exactly none (no defaults)."""

    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    robot: str = "robot"
    mode: str = "peer"
    """peer: others connect to our listen endpoints (or we to theirs); client: through a router."""
    multicast: bool = False
    max_pending: int = 64
    """Requests waiting for the worker beyond this are refused with 503 (the filter is busy)."""
    fleet: str | None = None
    """Join this fleet: serve the shards this worker owns (service.fronts.fleet), not one key
    space."""
    fleet_worker: str | None = None
    """This worker's name in the fleet (None: the zenoh session id)."""
    fleet_settle: float = 0.15
    """Seconds a fresh shard claim stands unchallenged before it is served
    (service.fronts.fleet)."""
    lease_ms: int = 1000
    """zenoh's lease (`transport/link/tx/lease`): a peer that hears nothing of this zenoh session
    for this long (a dead host, dropped packets, a stopped process) closes it, and the router
    deletes its liveliness tokens, so its shards move. zenoh's own default is 10 s."""
    keep_alive: int = 4
    """Keep-alive messages sent per lease (`transport/link/tx/keep_alive`)."""
    wait_before_close_ms: int = 1000
    """`transport/link/tx/queue/congestion_control/block/wait_before_close`: a message that
    may not be dropped (a declaration, a liveliness token) that waited this long for room on a
    link closes that link, so a peer that stopped reading costs at most this, not zenoh's
    default 5 s. Step answers are never of that kind: they are sent droppable
    (`STEP_CONGESTION`)."""
    wait_before_drop_us: int = 1000
    """`.../congestion_control/drop/wait_before_drop` (zenoh's default, set explicitly): how
    long a droppable message (a step's answer) waits for room on a congested link before it
    is dropped."""


STEP_CONGESTION = zenoh.CongestionControl.DROP
"""Step answers (replies and `action` samples) are dropped, after `wait_before_drop_us`, when
the robot's link has no room: the one worker thread that answers every robot must not block on
a robot that stopped reading (zenoh's default for a reply is to block). The robot then misses
that tick and sends the step again (clients.transport.loop); the stored answer is replayed."""


def session_config(s: ZenohSettings) -> zenoh.Config:
    """Explicit endpoints only: multicast scouting off unless asked (containers drop it)."""
    if s.mode not in MODES:
        raise ValueError(f"zenoh mode {s.mode!r} is not one of {MODES}")
    if s.mode == "client" and (s.listen or not s.connect):
        raise ValueError("zenoh client mode connects to a router: give --zenoh-connect only")
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(s.mode))
    if s.listen or not s.multicast:
        c.insert_json5("listen/endpoints", json.dumps(list(s.listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(s.connect)))
    c.insert_json5("scouting/multicast/enabled", json.dumps(bool(s.multicast)))
    # reconnect quickly to a router that restarts (the default backs off to 4 s)
    c.insert_json5("connect/retry",
                   '{"period_init_ms": 200, "period_max_ms": 2000, "period_increase_factor": 2}')
    if s.mode == "client":
        c.insert_json5("connect/timeout_ms", "10000")
    c.insert_json5("transport/link/tx/lease", str(int(s.lease_ms)))
    c.insert_json5("transport/link/tx/keep_alive", str(int(s.keep_alive)))
    congestion = "transport/link/tx/queue/congestion_control"
    c.insert_json5(f"{congestion}/block/wait_before_close",
                   str(int(s.wait_before_close_ms) * 1000))  # microseconds
    c.insert_json5(f"{congestion}/drop/wait_before_drop", str(int(s.wait_before_drop_us)))
    return c


def payload_of(x: zenoh.ZBytes | None) -> bytes:
    return b"" if x is None else x.to_bytes()


def on_zenoh_thread(enqueue: Callable[[str, Any], None], kind: str) -> zenoh.handlers.Callback:
    """A declaration's callback run on zenoh's own thread (`indirect=False`): it only screens
    and enqueues. zenoh-python's default starts a Python thread per declaration, six a shard:
    a worker taking over a third of 64 shards started about 130 threads on the thread that
    also delivers its other robots' answers, which then came late."""
    return zenoh.handlers.Callback(lambda obj: enqueue(kind, obj), indirect=False)


def encoding_of(e: zenoh.Encoding | None) -> str | None:
    return None if e is None else str(e)
