"""The zenoh session a service opens, and what its callbacks are: explicit endpoints only, a
short lease, answers that are dropped rather than block on a robot that stopped reading.

Multicast scouting is off unless asked (container networks drop multicast). zenoh runs a
declaration's callbacks on its own network threads (`on_zenoh_thread`), which only screen and
enqueue, so that no Python thread is started per declaration.
"""

from __future__ import annotations

import json
import re
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

import zenoh

from service.wire.names import ANY_ROBOT, ROBOT_PATTERN

MODES: tuple[str, ...] = ("peer", "client")
"""The session's zenoh modes: a peer (listening or connecting), or a client of a router."""

DEFAULT_ROBOT = "robot"
"""The key space of a service told no robot (skeptic/robot/...)."""

_ENDPOINT = re.compile(r"^(?P<proto>[a-z][a-z0-9+-]*)/(?P<addr>\S+)$")


def endpoint_problem(value: str) -> str | None:
    """Why `value` is not a zenoh locator such as tcp/127.0.0.1:7447 (tcp and udp need a
    port), or None."""
    m = _ENDPOINT.match(value)
    if m is None:
        return f"{value!r} is not a zenoh endpoint like tcp/HOST:PORT"
    if m["proto"] in ("tcp", "udp"):
        host, _, port = m["addr"].split("#")[0].rpartition(":")
        if not host or not port.isdigit() or not 0 <= int(port) < 65536:
            return f"{value!r} needs HOST:PORT, e.g. tcp/0.0.0.0:7447"
    return None


@dataclass(frozen=True)
class ZenohSettings:
    """Where the session listens and connects; empty lists mean exactly none (no defaults).
    zenoh is off unless an endpoint or multicast is given (`on`)."""

    listen: tuple[str, ...] = field(default=(), metadata={
        "metavar": "tcp/HOST:PORT", "help": "listen here for peers and clients (repeatable)"})
    connect: tuple[str, ...] = field(default=(), metadata={
        "metavar": "tcp/HOST:PORT", "help": "connect to a router or peer (repeatable)"})
    robot: str = field(default=DEFAULT_ROBOT, metadata={
        "flag": "robot", "help": "key space skeptic/<robot>/...; '*' serves every robot's key "
                                 "space, each robot its own episodes"})
    mode: str = field(default="peer", metadata={
        "choices": MODES, "help": "peer, or client when only connecting to a router"})
    """peer: others connect to our listen endpoints (or we to theirs); client: through a router."""
    multicast: bool = field(default=False, metadata={
        "help": "multicast scouting (off by default: containers drop multicast)"})
    max_pending: int = field(default=64, metadata={
        "help": "requests waiting for the zenoh worker beyond this are refused with 503"})
    """Requests waiting for the worker beyond this are refused with 503 (the filter is busy)."""
    fleet: str | None = field(default=None, metadata={
        "flag": "fleet", "metavar": "NAME",
        "help": "join fleet NAME: serve the shards of skeptic/fleet/NAME/shard/<k>/... this "
                "worker owns among the live workers (instead of --robot)"})
    """Join this fleet: serve the shards this worker owns (service.fronts.fleet), not one key
    space."""
    fleet_worker: str | None = field(default=None, metadata={
        "flag": "fleet-worker", "metavar": "NAME",
        "help": "this worker's name in the fleet and in every answer's owner, unique in it "
                "(default: its zenoh session id in a fleet, else HOST:PORT)"})
    """This worker's name in the fleet (None: the zenoh session id)."""
    fleet_settle: float = field(default=0.15, metadata={
        "flag": "fleet-settle", "metavar": "S",
        "help": "seconds a fresh shard claim must stand unchallenged before it is served; above "
                "how long liveliness news takes to reach every worker"})
    """Seconds a fresh shard claim stands unchallenged before it is served
    (service.fronts.fleet)."""
    lease_ms: int = field(default=1000, metadata={
        "metavar": "MS", "help": "the router drops a session silent this long (a dead host, "
                                 "dropped packets, a stopped process) and its fleet tokens, so "
                                 "its shards move (zenoh's own is 10000)"})
    """zenoh's lease (`transport/link/tx/lease`): a peer that hears nothing of this zenoh session
    for this long (a dead host, dropped packets, a stopped process) closes it, and the router
    deletes its liveliness tokens, so its shards move. zenoh's own default is 10 s."""
    keep_alive: int = field(default=4, metadata={"help": "keep-alive messages sent per lease"})
    """Keep-alive messages sent per lease (`transport/link/tx/keep_alive`)."""
    wait_before_close_ms: int = field(default=1000, metadata={
        "metavar": "MS", "help": "a link that cannot take a declaration or token this long is "
                                 "closed (zenoh's own: 5000)"})
    """`transport/link/tx/queue/congestion_control/block/wait_before_close`: a message that
    may not be dropped (a declaration, a liveliness token) that waited this long for room on a
    link closes that link, so a peer that stopped reading costs at most this, not zenoh's
    default 5 s. Step answers are never of that kind: they are sent droppable
    (`STEP_CONGESTION`)."""
    wait_before_drop_us: int = field(default=1000, metadata={
        "metavar": "US", "help": "a step's answer waits this long for room on a congested link "
                                 "before it is dropped"})
    """`.../congestion_control/drop/wait_before_drop` (zenoh's default, set explicitly): how
    long a droppable message (a step's answer) waits for room on a congested link before it
    is dropped."""

    def __post_init__(self) -> None:
        for name in ("listen", "connect"):
            for e in getattr(self, name):
                if (why := endpoint_problem(e)) is not None:
                    raise ValueError(f"{name} {why}")
        if self.mode not in MODES:
            raise ValueError(f"mode {self.mode!r} is not one of {', '.join(MODES)}")
        if self.mode == "client" and (self.listen or not self.connect):
            raise ValueError("mode client connects to a router: give connect endpoints "
                             "(--zenoh-connect), not listen ones")
        if self.robot != ANY_ROBOT and not re.fullmatch(ROBOT_PATTERN, self.robot):
            raise ValueError(f"robot {self.robot!r} is not 1 to 64 of [A-Za-z0-9_.-] (or '*')")
        for name in ("fleet", "fleet_worker"):
            value = getattr(self, name)
            if value is not None and not re.fullmatch(ROBOT_PATTERN, value):
                raise ValueError(f"{name} {value!r} is not 1 to 64 of [A-Za-z0-9_.-]")
        if self.fleet is not None:
            if not self.on:
                raise ValueError("fleet needs a zenoh endpoint (connect to the fleet's router)")
            if self.robot != DEFAULT_ROBOT:
                raise ValueError("fleet and robot exclude each other: a fleet worker serves "
                                 "shards")
        if not 10 <= self.lease_ms <= 3_600_000:
            raise ValueError(f"lease_ms must be in [10, 3600000], got {self.lease_ms}")
        for name in ("fleet_settle", "max_pending", "keep_alive", "wait_before_close_ms"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")
        if self.wait_before_drop_us < 0:
            raise ValueError(f"wait_before_drop_us must be >= 0, got {self.wait_before_drop_us}")

    @property
    def on(self) -> bool:
        """Whether a zenoh endpoint runs at all."""
        return bool(self.listen or self.connect or self.multicast)


STEP_CONGESTION = zenoh.CongestionControl.DROP
"""Step answers (replies and `action` samples) are dropped, after `wait_before_drop_us`, when
the robot's link has no room: the one worker thread that answers every robot must not block on
a robot that stopped reading (zenoh's default for a reply is to block). The robot then misses
that tick and sends the step again (clients.transport.loop); the stored answer is replayed."""


def session_config(s: ZenohSettings) -> zenoh.Config:
    """Explicit endpoints only: multicast scouting off unless asked (containers drop it); the
    settings checked their mode and endpoints when they were made."""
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
