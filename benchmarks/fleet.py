r"""`python -m benchmarks.fleet`: a fleet of robots stepping one service at a fixed rate.

    python -m benchmarks.fleet --bundle exported_models/dubins --robots 8 16 32 64 128 \
        --rate 15 --transport http --seconds 20 --filter pessimistic --json dubins_http.json
    python -m benchmarks.fleet plot dubins_http.json dubins_zenoh.json --out fleet.png
    python -m benchmarks.fleet table RUN.json [...]
    python -m benchmarks.fleet overload --robots 128 --group LABEL RUN.json [...] --out o.png
    python -m benchmarks.fleet host --robots 64 --group LABEL RUN.json [...] --out h.png

Each robot is its own episode and sends one step per tick at `--rate` Hz; a level runs N robots
for `--warmup` seconds (not counted) and then `--seconds` (counted), and the levels run one
after another with fresh episode ids. Without `--url` the generator starts `python -m service`
itself (clients.launch.ServiceProcess; more arguments with `--service-arg`).

Why it is built this way. The generator shares a 2-core machine with the service it measures, so
it must cost little, and it must not let a slow service slow it down into flattering numbers:

- Scheduled ticks (no coordinated omission). Robot i has a fixed phase in the period, drawn
  uniformly (seeded), and its k-th tick is due at start + phase_i + k / rate whatever happened
  before. Latency runs from that due time, not from when the request left, so queueing in the
  service (or in the generator) is always in the figure. A robot keeps at most one request in
  flight, as a control loop does: a tick that comes while its previous step is unanswered is
  not sent and is a missed deadline, and an answer later than one period after its tick is a
  miss too. The next step carries the next t (t = 0, 1, 2, ... per robot), so the service sees
  no gaps.
- Pre-built bodies. Each robot's msgpack request is encoded once, with `t` as a fixed-width
  uint32 (0xce and 4 big-endian bytes; msgpack readers accept the non-minimal form), so a step
  patches 4 bytes instead of encoding 25 KB of images.
- Raw sockets, one thread. HTTP is one keep-alive socket per robot multiplexed by `selectors` in
  the main thread, reading only the status line and Content-Length of an answer (the body only
  of a refusal, to count its code): an HTTP client library costs more CPU per request than the
  service's own parsing. zenoh is one session; its callbacks only time-stamp and enqueue, and
  the main thread does all the accounting.
- Answers timed when they reach the generator's socket. On Linux each HTTP answer's arrival is
  the kernel's receive timestamp (SO_TIMESTAMPNS), not the moment the generator's one thread got
  round to reading it: on a shared machine that thread waits for a core behind the service it
  measures, and its wait was charged to the service (`read_lag_ms`: how long answers sat in
  the socket; `--no-kernel-timestamps`: time them at the read, as before). A late send is not
  excused: latency still runs from the tick, so the generator's lag sending is in the figure.
- Ticks before reads. A batch's answers arrive together. The generator used to read every
  ready socket before sending a tick that had come due (so that the due robot would be free),
  and the tick waited behind them all. Now only the due robot's own socket is read first; a
  wait hands back when the next tick is due, and the sockets it did not reach stay ready for
  the next one. Their answers keep their kernel stamps.

`--workers W` (W > 1, or 1 for the same layout with one worker) starts W service processes: for
HTTP behind nginx (clients.proxy, docker/nginx/), routing by the episode header; for zenoh in one
fleet (`--fleet`) behind a zenoh router (clients.router), each robot on its own fleet keys
(skeptic/fleet/<F>/shard/<k>/r<i>/...), so that robots spread over the workers' shards. The
measured CPU is then the workers', the proxy's or router's included.

Per level it records the service's CPU (psutil: its process and children, cpu time over wall
time) and RSS, the generator's own CPU and the load average: on a shared machine they say how
far the numbers are the code's and how far the machine's.
"""

from __future__ import annotations

import abc
import argparse
import collections
import contextlib
import json
import math
import os
import select
import selectors
import shlex
import socket
import struct
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import asdict, dataclass, field
from functools import partial
from pathlib import Path
from typing import Any
from urllib.parse import urlsplit

import msgpack
import numpy as np
import orjson

from benchmarks.step_latency import machine_info, random_action, random_observation
from service.bundle.manifest import Manifest, read_manifest
from service.wire.names import (
    EPISODE_HEADER,
    KEY_ROOT,
    MSGPACK_TYPE,
    ROUTE_STEP,
    Keys,
    episode_route,
    shard_base,
)
from service.wire.schema import FILTERS, encode_array

TRANSPORTS: tuple[str, ...] = ("http", "zenoh")
ZENOH_PATHS: tuple[str, ...] = ("query", "pubsub")
ZENOH_KEYS: tuple[str, ...] = ("shared", "per-robot")
"""shared: every robot on skeptic/<robot>/...; per-robot: robot i on skeptic/r<i>/..., for a
service started with `--robot '*'` (serving skeptic/*/...)."""
FLEET_ROBOT = "*"
"""What `--robot` the service gets for per-robot keys."""
_UINT32 = 0xCE
_CLOCK = time.perf_counter


# --------------------------------------------------------------------------------------------
# Pre-built request bodies


@dataclass
class PatchedBody:
    """Bytes built once, with a fixed-width msgpack uint32 `t` at `t_offset` to patch per step."""

    data: bytearray
    t_offset: int
    """Index of the first of the four big-endian bytes of t (just after the 0xce marker)."""

    def set_t(self, t: int) -> None:
        struct.pack_into(">I", self.data, self.t_offset, t)

    def t(self) -> int:
        return int(struct.unpack_from(">I", self.data, self.t_offset)[0])


def _map_header(n: int) -> bytes:
    if n < 16:
        return bytes([0x80 | n])
    if n < 1 << 16:
        return b"\xde" + struct.pack(">H", n)
    return b"\xdf" + struct.pack(">I", n)


def build_step_body(request: dict[str, Any]) -> PatchedBody:
    """The msgpack of `request` (a map, keys in order) with its `t` as 0xce + 4 bytes."""
    t = request["t"]
    if not isinstance(t, int) or not 0 <= t < 1 << 32:
        raise ValueError(f"t = {t!r} does not fit a msgpack uint32")
    out = bytearray(_map_header(len(request)))
    offset = -1
    for k, v in request.items():
        out += msgpack.packb(k, use_bin_type=True)
        if k == "t":
            out.append(_UINT32)
            offset = len(out)
            out += struct.pack(">I", t)
        else:
            out += msgpack.packb(v, use_bin_type=True)
    return PatchedBody(out, offset)


def http_step_request(host: str, body: PatchedBody, episode_id: str) -> PatchedBody:
    """A whole keep-alive `POST /step` (head and msgpack body); Content-Length never changes.
    The episode header lets a proxy in front of several workers route by episode."""
    head = (f"POST {ROUTE_STEP} HTTP/1.1\r\nHost: {host}\r\nContent-Type: {MSGPACK_TYPE}\r\n"
            f"Accept: {MSGPACK_TYPE}\r\n{EPISODE_HEADER}: {episode_id}\r\n"
            f"Content-Length: {len(body.data)}\r\n\r\n").encode()
    return PatchedBody(bytearray(head) + body.data, len(head) + body.t_offset)


def robot_request(manifest: Manifest, episode_id: str, rng: np.random.Generator,
                  filter_name: str | None) -> dict[str, Any]:
    """A valid step for the manifest, t = 0: observation and nominal action drawn once."""
    obs = random_observation(manifest, rng)
    req: dict[str, Any] = {
        "episode_id": episode_id,
        "t": 0,
        "observation": {k: encode_array(v, binary=True) for k, v in obs.items()},
        "nominal_action": random_action(manifest, rng).astype(float).reshape(-1).tolist(),
    }
    if filter_name is not None:
        req["filter"] = filter_name
    return req


def parse_response_head(buf: bytes | bytearray) -> tuple[int, int, int] | None:
    """(status, body start, body end) of the first whole HTTP response in `buf`, None while it is
    incomplete. Reads only the status line and Content-Length (the service never chunks)."""
    head_end = buf.find(b"\r\n\r\n")
    if head_end < 0:
        return None
    head = bytes(buf[:head_end]).lower()
    if not head.startswith(b"http/1."):
        raise ValueError(f"not an HTTP/1.x response: {head[:40]!r}")
    status = int(head[9:12])
    i = head.find(b"\r\ncontent-length:")
    if i < 0:
        if b"\r\ntransfer-encoding:" in head:
            raise ValueError("chunked responses are not read here")
        length = 0
    else:
        j = head.find(b"\r\n", i + 2)
        length = int(head[i + 17:j if j >= 0 else len(head)])
    start = head_end + 4
    end = start + length
    return (status, start, end) if len(buf) >= end else None


def error_code(body: bytes | bytearray) -> str:
    """The `error.code` of the service's error body, or what made it unreadable."""
    try:
        data = orjson.loads(bytes(body))
        return str(data["error"]["code"])
    except (orjson.JSONDecodeError, KeyError, TypeError):
        return "unreadable_error_body"


# --------------------------------------------------------------------------------------------
# Schedule and accounting: pure, fed with explicit times


def tick_schedule(phases: Sequence[float], period: float, start: float,
                  end: float) -> Iterator[tuple[float, int]]:
    """(due time, robot) in time order: robot i's ticks fall at start + phases[i] + k * period,
    for every k with a due time before `end` (phases in [0, period))."""
    order = sorted(range(len(phases)), key=lambda i: (phases[i], i))
    k = 0
    while True:
        base = start + k * period
        for i in order:
            due = base + phases[i]
            if due >= end:
                return
            yield due, i
        k += 1


@dataclass
class Outstanding:
    t: int
    due: float
    counted: bool
    """The tick fell in the measured window."""
    sent: float | None = None
    """When the request left (None in synthetic schedules that do not say)."""


def _pct(xs: Sequence[float], q: float) -> float | None:
    return float(np.percentile(np.asarray(xs), q)) if len(xs) else None


def _spread(xs: Sequence[float]) -> dict[str, float | None]:
    """p50, p99 and max of a level's milliseconds (None where there were none)."""
    return {"p50": _pct(xs, 50), "p99": _pct(xs, 99), "max": max(xs) if xs else None}


SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35 if sys.platform == "linux" else None)
"""Ask the kernel to stamp each received packet (Linux: the socket option's number)."""
_TIMESTAMP_SPACE = socket.CMSG_SPACE(16) if hasattr(socket, "CMSG_SPACE") else 0


def enable_kernel_timestamps(sock: socket.socket) -> bool:
    """Whether the socket now carries the kernel's receive time with what it reads."""
    if SO_TIMESTAMPNS is None or not _TIMESTAMP_SPACE:
        return False
    try:
        sock.setsockopt(socket.SOL_SOCKET, SO_TIMESTAMPNS, 1)
    except OSError:
        return False
    return True


def kernel_arrival(ancdata: Sequence[tuple[int, int, bytes]], now: float, wall: float) -> float:
    """When the kernel received what a recvmsg returned, on the benchmark's clock: `now` and
    `wall` are the benchmark's clock and the wall clock read together just after the read (the
    kernel stamps with the wall clock). `now` itself if no timestamp came with the data."""
    for level, kind, data in ancdata:
        if level == socket.SOL_SOCKET and kind == SO_TIMESTAMPNS and len(data) >= 16:
            sec, nsec = struct.unpack("qq", data[:16])
            return now - min(max(wall - (sec + nsec * 1e-9), 0.0), 60.0)
    return now


class Ledger:
    """One level's bookkeeping. Every call names its time, so synthetic schedules test it.

    A tick in the window [window[0], window[1]) is counted; it is missed if it is not sent
    (the robot's previous request is outstanding), if its answer is an error or never comes, or
    if the answer comes later than one period after the tick.
    """

    def __init__(self, robots: int, period: float, window: tuple[float, float]) -> None:
        self.robots = robots
        self.period = period
        self.window = window
        self.outstanding: list[Outstanding | None] = [None] * robots
        self.next_t = [0] * robots
        self.ticks = self.sent = self.skipped = self.late = self.unanswered = 0
        self.answered_total = 0
        """Every 200 answer of the level, warm-up included: what the service should count."""
        self.stray = 0
        self.latencies: list[float] = []
        self.send_lag: list[float] = []
        self.refusal_rtt: list[float] = []
        """Request sent to refusal received, for each 503: how cheap a refusal is."""
        self.read_lag: list[float] = []
        """How long each counted answer waited in the generator's socket before it was read."""
        self.refusals: collections.Counter[str] = collections.Counter()
        self.errors: collections.Counter[str] = collections.Counter()

    def busy(self) -> int:
        return sum(o is not None for o in self.outstanding)

    def tick(self, robot: int, due: float, now: float | None = None) -> int | None:
        """The t to send at this tick, or None (counted a miss) while a request is outstanding."""
        counted = self.window[0] <= due < self.window[1]
        self.ticks += counted
        if self.outstanding[robot] is not None:
            self.skipped += counted
            return None
        t = self.next_t[robot]
        self.next_t[robot] = t + 1
        self.outstanding[robot] = Outstanding(t, due, counted, now)
        if counted:
            self.sent += 1
            if now is not None:
                self.send_lag.append(now - due)
        return t

    def _settle(self, robot: int, t: int) -> Outstanding | None:
        o = self.outstanding[robot]
        if o is None or o.t != t:
            return None
        self.outstanding[robot] = None
        return o

    def answer(self, robot: int, t: int, arrived: float, status: int = 200,
               code: str | None = None, read: float | None = None) -> bool:
        """An answer to robot's step t: 200, 503 (a refusal, by code) or another error, which
        `arrived` (and, when that is the kernel's time, was `read` by the generator later)."""
        o = self._settle(robot, t)
        if o is None:
            self.stray += 1
            return False
        self.answered_total += status == 200
        if o.counted:
            if read is not None:
                self.read_lag.append(read - arrived)
            if status == 200:
                lat = arrived - o.due
                self.latencies.append(lat)
                self.late += lat > self.period
            elif status == 503:
                self.refusals[code or "unknown"] += 1
                if o.sent is not None:
                    self.refusal_rtt.append(arrived - o.sent)
            else:
                self.errors[code or f"http_{status}"] += 1
        return True

    def lost(self, robot: int, t: int, reason: str) -> bool:
        """Robot's step t ended without an answer (timeout, closed connection); a no-op when it
        was answered already (zenoh finalises a query after its reply)."""
        o = self._settle(robot, t)
        if o is None:
            return False
        if o.counted:
            self.errors[reason] += 1
        return True

    def expired(self, now: float, timeout: float) -> list[tuple[int, int]]:
        """(robot, t) of requests outstanding for longer than `timeout` after their tick."""
        return [(i, o.t) for i, o in enumerate(self.outstanding)
                if o is not None and now - o.due > timeout]

    def finish(self) -> None:
        """The level is over: what is still outstanding is unanswered."""
        for i, o in enumerate(self.outstanding):
            if o is not None:
                self.unanswered += o.counted
                self.outstanding[i] = None

    @property
    def failed(self) -> int:
        return sum(self.refusals.values()) + sum(self.errors.values())

    @property
    def missed(self) -> int:
        return self.skipped + self.late + self.failed + self.unanswered

    def summary(self, seconds: float) -> dict[str, Any]:
        ms = [x * 1e3 for x in self.latencies]
        lag = [x * 1e3 for x in self.send_lag]
        rtt = [x * 1e3 for x in self.refusal_rtt]
        read = [x * 1e3 for x in self.read_lag]
        return {
            "robots": self.robots,
            "ticks": self.ticks,
            "sent": self.sent,
            "answered": len(ms),
            "steps_per_s": len(ms) / seconds if seconds > 0 else None,
            "latency_ms": {"p50": _pct(ms, 50), "p99": _pct(ms, 99),
                           "max": max(ms) if ms else None,
                           "mean": float(np.mean(ms)) if ms else None},
            "missed": {"count": self.missed,
                       "pct": 100.0 * self.missed / self.ticks if self.ticks else None,
                       "not_sent": self.skipped, "late": self.late, "failed": self.failed,
                       "unanswered": self.unanswered},
            "refusals": dict(self.refusals),
            "refusal_ms": _spread(rtt),
            "errors": dict(self.errors),
            "stray_answers": self.stray,
            "answered_total": self.answered_total,
            "send_lag_ms": _spread(lag),
            "read_lag_ms": _spread(read) if read else None,
        }


# --------------------------------------------------------------------------------------------
# Transports: send a robot's step, deliver answers to the ledger


class Driver(abc.ABC):
    """How a level reaches the service. `wait` blocks up to `seconds` delivering answers."""

    @abc.abstractmethod
    def send(self, robot: int, t: int) -> None:
        """Send robot's step t (its pre-built body with t patched in)."""

    def collect(self) -> None:
        """Deliver what has arrived, without blocking."""
        self.wait(0.0)

    def collect_robot(self, robot: int) -> None:
        """Deliver what has arrived for this robot, without blocking, before its tick (a robot
        whose answer is in has to be free for it); by default everything that has arrived."""
        self.collect()

    @abc.abstractmethod
    def wait(self, seconds: float) -> None:
        """Deliver answers to the ledger for up to `seconds`."""

    def abandon(self, robot: int) -> None:  # noqa: B027 - most drivers have nothing to forget
        """The robot's outstanding request was given up (its answer must not be matched)."""

    def close(self) -> None:  # noqa: B027 - most drivers hold nothing to release
        """Release sockets or sessions."""


class _Conn:
    __slots__ = ("inbuf", "out", "req", "robot", "sock")

    def __init__(self, robot: int, req: PatchedBody) -> None:
        self.robot = robot
        self.req = req
        self.sock: socket.socket | None = None
        self.inbuf = bytearray()
        self.out: memoryview | None = None


class HttpDriver(Driver):
    """One keep-alive socket per robot, all multiplexed by one selector in the calling thread."""

    def __init__(self, url: str, bodies: Sequence[PatchedBody], ledger: Ledger,
                 episode_ids: Sequence[str], kernel_timestamps: bool = True) -> None:
        self.kernel_timestamps = kernel_timestamps
        """Time answers by the kernel's receive stamp (turned off if a socket refuses it)."""
        u = urlsplit(url)
        if u.scheme != "http" or u.hostname is None:
            raise ValueError(f"{url!r}: only plain http://HOST:PORT is measured")
        self.addr = (u.hostname, u.port or 80)
        host = f"{u.hostname}:{self.addr[1]}"
        self.ledger = ledger
        self.sel = selectors.DefaultSelector()
        self.by_fd: dict[int, _Conn] = {}
        self.conns = [_Conn(i, http_step_request(host, b, e))
                      for i, (b, e) in enumerate(zip(bodies, episode_ids, strict=True))]
        for c in self.conns:
            self._connect(c)

    def _connect(self, c: _Conn) -> None:
        s = socket.create_connection(self.addr, timeout=10.0)
        s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
        if self.kernel_timestamps and not enable_kernel_timestamps(s):
            self.kernel_timestamps = False
        s.setblocking(False)
        c.sock, c.inbuf, c.out = s, bytearray(), None
        self.sel.register(s, selectors.EVENT_READ, c)
        self.by_fd[s.fileno()] = c

    def _drop(self, c: _Conn) -> None:
        if c.sock is not None:
            self.by_fd.pop(c.sock.fileno(), None)
            with contextlib.suppress(KeyError, ValueError):
                self.sel.unregister(c.sock)
            c.sock.close()
            c.sock = None

    def _reconnect(self, c: _Conn, reason: str) -> None:
        o = self.ledger.outstanding[c.robot]
        if o is not None:
            self.ledger.lost(c.robot, o.t, reason)
        self._drop(c)
        self._connect(c)

    def send(self, robot: int, t: int) -> None:
        c = self.conns[robot]
        c.req.set_t(t)
        view = memoryview(c.req.data)
        assert c.sock is not None
        try:
            n = c.sock.send(view)
        except BlockingIOError:
            n = 0
        except OSError:
            self._reconnect(c, "connection_error")
            return
        if n < len(view):
            c.out = view[n:]
            self.sel.modify(c.sock, selectors.EVENT_READ | selectors.EVENT_WRITE, c)

    def abandon(self, robot: int) -> None:
        c = self.conns[robot]  # a late answer would be read as the next step's: start afresh
        self._drop(c)
        self._connect(c)

    def collect(self) -> None:
        """Every ready socket, however long it takes."""
        self._handle(self.sel.select(0), math.inf)

    def collect_robot(self, robot: int) -> None:
        """Only the due robot's own socket: draining every answer that has arrived first (a
        batch's worth at once) held each tick up behind them, and the lag sending a tick is
        charged to the service."""
        c = self.conns[robot]
        if c.out is not None:
            self._write_more(c)
        if self.ledger.outstanding[robot] is not None and c.sock is not None:
            self._read(c)

    def wait(self, seconds: float) -> None:
        """epoll rounds its timeout up to whole milliseconds, which would make every tick up to
        1 ms late: wait with it to within a millisecond, and sleep the rest (select(2) when
        answers are timed at the read). Ready sockets are handled until `seconds` are up, no
        longer: the rest stay ready (the selector is level-triggered) for the next wait, after
        the ticks that came due. Their answers are timed by the kernel's receive stamp, so a
        later read does not move them.

        Why a sleep: at 64 robots and more the ticks are under a millisecond apart, so nearly
        every wait ended in that remainder, and select(2) over every robot's socket (the lists
        built, each socket's fileno read) was 39 % of the generator's time: its CPU a tick fell
        from 149 to 164 us to 117 to 122 at 64 robots, and from 0.33 to 0.35 cores to 0.18 to
        0.20 at 128, where it had been taking that much from the service it measures
        (`GENERATOR_REVISION`)."""
        end = _CLOCK() + seconds
        if seconds > 1e-3:
            events = self.sel.select(seconds - 1e-3)
            self._handle(events, end)
            if events:
                return
        left = max(end - _CLOCK(), 0.0)
        if seconds <= 0.0:
            self._handle(self.sel.select(0), end)
            return
        if self.kernel_timestamps:
            time.sleep(left)
            self._handle(self.sel.select(0), end)
            return
        socks = [c.sock for c in self.conns if c.sock is not None]
        writers = [c.sock for c in self.conns if c.sock is not None and c.out is not None]
        r, w, _ = select.select(socks, writers, [], left)
        for s in w:
            self._ready(self.by_fd[s.fileno()], False, True)
        self._handle([(self.sel.get_key(s), selectors.EVENT_READ) for s in r], end)

    def _handle(self, events: list[tuple[selectors.SelectorKey, int]], end: float) -> None:
        for i, (key, mask) in enumerate(events):
            if i and _CLOCK() >= end:  # at least one, so that a wait always makes progress
                return
            self._ready(key.data, mask & selectors.EVENT_READ, mask & selectors.EVENT_WRITE)

    def _ready(self, c: _Conn, readable: int | bool, writable: int | bool) -> None:
        if writable and c.out is not None:
            self._write_more(c)
        if readable and c.sock is not None:
            self._read(c)

    def _write_more(self, c: _Conn) -> None:
        assert c.sock is not None and c.out is not None
        try:
            n = c.sock.send(c.out)
        except BlockingIOError:
            return
        except OSError:
            self._reconnect(c, "connection_error")
            return
        c.out = c.out[n:] if n < len(c.out) else None
        if c.out is None:
            self.sel.modify(c.sock, selectors.EVENT_READ, c)

    def _read(self, c: _Conn) -> None:
        assert c.sock is not None
        ancdata: list[tuple[int, int, bytes]] = []
        try:
            if self.kernel_timestamps:
                chunk, ancdata, _, _ = c.sock.recvmsg(1 << 18, _TIMESTAMP_SPACE)
            else:
                chunk = c.sock.recv(1 << 18)
        except BlockingIOError:
            return
        except OSError:
            chunk = b""
        now = _CLOCK()
        read: float | None = None
        if ancdata:
            read, now = now, kernel_arrival(ancdata, now, time.time())
        if not chunk:
            self._reconnect(c, "connection_closed")
            return
        c.inbuf += chunk
        while True:
            try:
                head = parse_response_head(c.inbuf)
            except ValueError:
                self._reconnect(c, "bad_response")
                return
            if head is None:
                return
            status, start, end = head
            code = None if status == 200 else error_code(c.inbuf[start:end])
            del c.inbuf[:end]
            o = self.ledger.outstanding[c.robot]
            if o is None:
                self.ledger.stray += 1
            else:
                self.ledger.answer(c.robot, o.t, now, status, code, read=read)

    def close(self) -> None:
        for c in self.conns:
            self._drop(c)
        self.sel.close()


class ZenohDriver(Driver):
    """One session; `get` on each robot's step key, or put on its request key and match the
    answer on the action key by (episode_id, t). Callbacks time-stamp and enqueue only."""

    def __init__(self, session: Any, path: str, keys: Sequence[Keys], episode_ids: Sequence[str],
                 bodies: Sequence[PatchedBody], ledger: Ledger, timeout: float,
                 action_key: str) -> None:
        import zenoh

        self._zenoh = zenoh
        self.session = session
        self.path = path
        self.keys = keys
        self.bodies = bodies
        self.ledger = ledger
        self.timeout = timeout
        self.inbox: collections.deque[tuple[int, int, float | None, int, str | None]] = (
            collections.deque())
        self.unmatched = 0
        self.robot_of = {e: i for i, e in enumerate(episode_ids)}
        self.publishers: list[Any] = []
        self.subscriber = None
        if path == "pubsub":
            by_key: dict[str, Any] = {}
            for k in keys:
                if k.request not in by_key:
                    by_key[k.request] = session.declare_publisher(
                        k.request, encoding=MSGPACK_TYPE, express=True)
                self.publishers.append(by_key[k.request])
            self.subscriber = session.declare_subscriber(action_key, self._on_action)

    # zenoh threads ---------------------------------------------------------------------------

    def _on_reply(self, robot: int, t: int, reply: Any) -> None:
        now = _CLOCK()
        if reply.ok is not None:
            self.inbox.append((robot, t, now, 200, None))
            return
        raw = reply.err.payload.to_bytes()
        try:
            body = orjson.loads(raw)
            status, code = int(body.get("status", 500)), str(body["error"]["code"])
        except (orjson.JSONDecodeError, KeyError, TypeError, ValueError, AttributeError):
            status, code = 500, "unreadable_error_body"
        self.inbox.append((robot, t, now, status, code))

    def _on_final(self, robot: int, t: int) -> None:
        self.inbox.append((robot, t, None, 0, "no_answer"))

    def _on_action(self, sample: Any) -> None:
        now = _CLOCK()
        raw = sample.payload.to_bytes()
        try:
            if raw[:1] == b"{":
                body = orjson.loads(raw)
                status, code = int(body.get("status", 500)), str(body["error"]["code"])
            else:
                body = msgpack.unpackb(raw, raw=False)
                status, code = 200, None
            robot, t = self.robot_of[body["episode_id"]], int(body["t"])
        except Exception:  # not ours, or an error body without ids: the timeout settles it
            self.unmatched += 1
            return
        self.inbox.append((robot, t, now, status, code))

    # main thread -----------------------------------------------------------------------------

    def send(self, robot: int, t: int) -> None:
        body = self.bodies[robot]
        body.set_t(t)
        payload = bytes(body.data)
        if self.path == "pubsub":
            self.publishers[robot].put(payload)
            return
        # direct: zenoh-python's default (indirect) callback starts a Python thread per get
        handler = self._zenoh.handlers.Callback(partial(self._on_reply, robot, t),
                                                partial(self._on_final, robot, t),
                                                indirect=False)
        self.session.get(self.keys[robot].step, handler, payload=payload,
                         encoding=MSGPACK_TYPE, timeout=self.timeout, express=True)

    def wait(self, seconds: float) -> None:
        if seconds > 0:
            time.sleep(seconds)
        while self.inbox:
            robot, t, arrived, status, code = self.inbox.popleft()
            if arrived is None:
                self.ledger.lost(robot, t, code or "no_answer")
            else:
                self.ledger.answer(robot, t, arrived, status, code)

    def close(self) -> None:
        for p in {id(p): p for p in self.publishers}.values():
            with contextlib.suppress(Exception):
                p.undeclare()
        if self.subscriber is not None:
            with contextlib.suppress(Exception):
                self.subscriber.undeclare()


def drive(driver: Driver, ledger: Ledger, schedule: Iterator[tuple[float, int]], *,
          marks: Sequence[tuple[float, Callable[[], None]]], drain_until: Callable[[], float],
          timeout: float, clock: Callable[[], float] = _CLOCK) -> None:
    """Fire every tick when it is due, run each mark (time, action) once its time has come,
    then wait for the outstanding answers until `drain_until()` (called once the ticks and
    marks are done). Requests older than `timeout` are given up."""
    pending = sorted(marks, key=lambda m: m[0])
    nxt = next(schedule, None)
    drain_end: float | None = None
    last_scan = clock()
    while True:
        now = clock()
        while pending and pending[0][0] <= now:
            pending.pop(0)[1]()
        if nxt is not None and nxt[0] <= now:
            while nxt is not None and nxt[0] <= now:
                due, robot = nxt
                driver.collect_robot(robot)  # its answer may be in: it has to be free for it
                t = ledger.tick(robot, due, now)
                if t is not None:
                    driver.send(robot, t)
                nxt = next(schedule, None)
                now = clock()
            continue
        if now - last_scan > min(0.5, timeout / 2):
            last_scan = now
            for robot, t in ledger.expired(now, timeout):
                ledger.lost(robot, t, "timeout")
                driver.abandon(robot)
        if nxt is None and not pending:
            if drain_end is None:
                drain_end = drain_until()
            if not ledger.busy() or now >= drain_end:
                return
            driver.wait(min(0.05, drain_end - now))
            continue
        wakes = [x[0] for x in (nxt, pending[0] if pending else None) if x is not None]
        driver.wait(min(wakes) - now)


# --------------------------------------------------------------------------------------------
# Measuring the service process


class ProcessProbe:
    """CPU seconds (process, live children, waited-for children) and RSS of a pid tree."""

    def __init__(self, pid: int | None, *more: int) -> None:
        import psutil

        self._psutil = psutil
        pids = [x for x in (pid, *more) if x is not None]
        self.procs = [psutil.Process(x) for x in pids]
        self.proc = self.procs[0] if self.procs else None

    def sample(self) -> tuple[float, float] | None:
        """CPU seconds and RSS (MB) summed over every measured pid tree."""
        if not self.procs:
            return None
        ps = self._psutil
        cpu, rss = 0.0, 0
        try:
            for root in self.procs:
                procs = [root, *root.children(recursive=True)]
                for i, p in enumerate(procs):
                    with contextlib.suppress(ps.NoSuchProcess):
                        ct = p.cpu_times()
                        cpu += ct.user + ct.system
                        if i == 0:
                            cpu += ct.children_user + ct.children_system
                        rss += p.memory_info().rss
            return cpu, rss / 2**20
        except ps.NoSuchProcess:
            return None

    def main_threads(self) -> float | None:
        """CPU seconds of the measured processes' main threads (the service's event loop; the
        rest of `sample` is its engine, zenoh and onnxruntime threads, and the front)."""
        if not self.procs:
            return None
        total = 0.0
        try:
            for root in self.procs:
                for t in root.threads():
                    if t.id == root.pid:
                        total += t.user_time + t.system_time
            return total
        except self._psutil.Error:
            return None


def cpu_pressure() -> float | None:
    """Linux PSI `some avg10` of the CPU: the share of the last 10 s in which some runnable task
    waited for a core (how contended the shared machine was), None where there is no PSI."""
    try:
        line = Path("/proc/pressure/cpu").read_text().splitlines()[0]
        return float(line.split("avg10=")[1].split()[0])
    except (OSError, IndexError, ValueError):
        return None


def cpu_steal() -> tuple[int, int] | None:
    """(steal, total) jiffies of all CPUs from /proc/stat: on a virtual machine, the time the
    host gave to others while ours had work (None where there is no such line)."""
    try:
        fields = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
        return (fields[7] if len(fields) > 7 else 0), sum(fields)
    except (OSError, ValueError):
        return None


def speed_probe(reps: int = 3) -> float:
    """Milliseconds of a fixed pure-Python workload, the fastest of `reps`: how fast this
    machine runs the interpreter right now (a shared host can halve it), taken before a level."""
    best = math.inf
    for _ in range(reps):
        t0 = time.perf_counter()
        sum(i * i for i in range(200_000))
        best = min(best, time.perf_counter() - t0)
    return best * 1e3


def find_listening_pid(port: int) -> int | None:
    """The pid listening on a TCP port here (for `--url` without `--service-pid`), if visible."""
    import psutil

    with contextlib.suppress(psutil.Error, OSError):
        for c in psutil.net_connections(kind="tcp"):
            if c.status == psutil.CONN_LISTEN and c.laddr and c.laddr.port == port and c.pid:
                return int(c.pid)
    return None


# --------------------------------------------------------------------------------------------
# A run


@dataclass
class FleetConfig:
    bundle: Path
    robots: tuple[int, ...] = (8, 16, 32, 64, 128)
    rate: float = 15.0
    transport: str = "http"
    seconds: float = 20.0
    warmup: float = 2.0
    filter: str | None = "pessimistic"
    url: str | None = None
    service_args: tuple[str, ...] = ()
    service_pid: int | None = None
    zenoh_endpoint: str | None = None
    """Where the service's zenoh listens (with --url); started services get a free port."""
    zenoh_path: str = "query"
    zenoh_keys: str = "shared"
    zenoh_robot: str = "robot"
    zenoh_mode: str = "peer"
    seed: int = 0
    timeout: float = 10.0
    """A request unanswered this long after its tick is given up (an error, `timeout`)."""
    drain: float = 15.0
    """After the window, wait this long at most for the outstanding answers."""
    episode_prefix: str = ""
    """Episode ids are <prefix>-<level>-<i>; empty: `fleet-` and a token of the start time."""
    label: str | None = None
    quiet: bool = False
    workers: int | None = None
    """Start this many service processes (behind nginx, or in one zenoh fleet); None: one, as
    it always was, with no proxy or router."""
    fleet: str = "bench"
    kernel_timestamps: bool = True
    """HTTP answers timed by the kernel's receive stamp, not by when the generator read them."""

    @property
    def period(self) -> float:
        return 1.0 / self.rate


@dataclass
class Service:
    url: str
    pid: int | None
    zenoh_endpoint: str | None
    cmd: list[str] | None = None
    external: bool = False
    log_tail: collections.deque[str] = field(default_factory=lambda: collections.deque(maxlen=40))
    more_pids: list[int] = field(default_factory=list)
    """The other workers, and the proxy or router, measured with `pid`."""
    control_urls: list[str] = field(default_factory=list)
    """Where episodes are counted after a level (every worker of a zenoh fleet); empty: url."""
    fleet: str | None = None
    """The zenoh fleet the workers joined (robots use its keys)."""


def _drain_output(proc: Any, tail: collections.deque[str]) -> None:
    """Read the service's stdout so that a chatty service never blocks on a full pipe."""
    for line in iter(proc.stdout.readline, b""):
        tail.append(line.decode(errors="replace").rstrip())


def robot_keys(config: FleetConfig, n: int) -> list[Keys]:
    if config.workers is not None:
        return [Keys.in_fleet(config.fleet, f"r{i}") for i in range(n)]
    if config.zenoh_keys == "shared":
        return [Keys.for_robot(config.zenoh_robot)] * n
    return [Keys.for_robot(f"r{i}") for i in range(n)]


def _zenoh_session(config: FleetConfig, endpoint: str, health_key: str,
                   mode: str | None = None) -> Any:
    """A session connected to the service (or the fleet's router), checked by a health query
    answered over it."""
    import zenoh

    from clients.transport.zenoh import client_config

    session = zenoh.open(client_config([endpoint], mode=mode or config.zenoh_mode))
    deadline = time.monotonic() + 20.0
    while time.monotonic() < deadline:
        for reply in session.get(health_key, timeout=2.0):
            if reply.ok is not None:
                return session
        time.sleep(0.2)
    session.close()
    raise TimeoutError(f"no answer on {health_key} via {endpoint} within 20 s")


def _control_plane(url: str) -> Any:
    import httpx

    return httpx.Client(base_url=url, timeout=30.0)


def run_level(config: FleetConfig, manifest: Manifest, service: Service, n: int, level: int,
              prefix: str, session: Any, http: Any) -> dict[str, Any]:
    """One level: n robots, warm-up then the measured window, then the service's own count."""
    rng = np.random.default_rng([config.seed, level, n])
    period = config.period
    ids = [f"{prefix}-{level}-{i}" for i in range(n)]
    bodies = [build_step_body(robot_request(manifest, e, np.random.default_rng(
        [config.seed, level, n, i]), config.filter)) for i, e in enumerate(ids)]
    phases = rng.uniform(0.0, period, size=n).tolist()
    probe = ProcessProbe(service.pid, *service.more_pids)
    driver: Driver
    ledger = Ledger(n, period, (0.0, 0.0))
    if config.transport == "http":
        driver = HttpDriver(service.url, bodies, ledger, ids,
                            kernel_timestamps=config.kernel_timestamps)
    else:
        action = (f"{shard_base(config.fleet, '*')}/*/action" if config.workers is not None
                  else f"{KEY_ROOT}/*/action" if config.zenoh_keys == "per-robot"
                  else Keys.for_robot(config.zenoh_robot).action)
        driver = ZenohDriver(session, config.zenoh_path, robot_keys(config, n), ids, bodies,
                             ledger, config.timeout, action)
    probe_ms = speed_probe()
    t0 = _CLOCK() + 0.3
    w0, w1 = t0 + config.warmup, t0 + config.warmup + config.seconds
    ledger.window = (w0, w1)
    samples: dict[str, Any] = {}

    def mark(name: str) -> Callable[[], None]:
        def take() -> None:
            samples[name] = (_CLOCK(), time.process_time(), probe.sample(), os.getloadavg(),
                             cpu_pressure(), cpu_steal(), probe.main_threads())
        return take

    try:
        drive(driver, ledger, tick_schedule(phases, period, t0, w1),
              marks=[(w0, mark("start")), (w1, mark("end"))],
              drain_until=lambda: _CLOCK() + config.drain, timeout=config.timeout)
        driver.collect()
    finally:
        driver.close()
    ledger.finish()
    (c0, g0, s0, l0, p0, st0, m0), (c1, g1, s1, l1, p1, st1, m1) = (samples["start"],
                                                                  samples["end"])
    wall = c1 - c0
    row = ledger.summary(config.seconds)
    row.update({
        "level": level,
        "window_s": wall,
        "service_cpu_cores": (s1[0] - s0[0]) / wall if s0 and s1 else None,
        "service_main_thread_cores": (m1 - m0) / wall if m0 is not None and m1 is not None
        else None,
        "service_rss_mb": {"start": s0[1] if s0 else None, "end": s1[1] if s1 else None},
        "generator_cpu_cores": (g1 - g0) / wall,
        "loadavg": {"start": list(l0), "end": list(l1)},
        "cpu_pressure_some_avg10": {"start": p0, "end": p1},
        "steal_pct": (100.0 * (st1[0] - st0[0]) / max(st1[1] - st0[1], 1)
                      if st0 and st1 else None),
        "probe_ms": probe_ms,
        "unmatched_answers": getattr(driver, "unmatched", 0),
    })
    row["generator_us_per_tick"] = generator_us_per_tick(row)
    counted = 0
    for e in ids:
        for base in service.control_urls or [service.url]:
            r = http.get(base + episode_route(e), headers={EPISODE_HEADER: e})
            if r.status_code == 200:
                counted += int(r.json()["steps"])
                http.post(base + episode_route(e, end=True), headers={EPISODE_HEADER: e})
                break
    row["service_steps"] = counted
    row["admission"] = [admission_state(http, base) for base in service.control_urls or
                        [service.url]]
    return row


ADMISSION_GAUGES = {"skeptic_admission_margin_seconds": "margin_ms",
                    "skeptic_batch_time_spread": "batch_spread"}


def admission_state(http: Any, base: str) -> dict[str, float]:
    """Admission's learnt state at the end of a level (a worker's /metrics): the margin taken
    off every budget (ms) and the batch-time bound's spread. Empty if /metrics is unreachable."""
    import httpx

    try:
        r = http.get(base + "/metrics")
    except httpx.HTTPError:
        return {}
    if r.status_code != 200:
        return {}
    out: dict[str, float] = {}
    for line in r.text.splitlines():
        name, _, value = line.partition(" ")
        if name in ADMISSION_GAUGES:
            x = float(value)
            out[ADMISSION_GAUGES[name]] = x * 1e3 if name.endswith("_seconds") else x
    return out


def format_row(r: dict[str, Any]) -> str:
    lat, miss = r["latency_ms"], r["missed"]

    def ms(x: float | None) -> str:
        return "-" if x is None else f"{x:.1f}"

    def cnt(d: dict[str, int]) -> str:
        return ",".join(f"{k}:{v}" for k, v in sorted(d.items())) or "0"

    cores = r["service_cpu_cores"]
    rss = r["service_rss_mb"]
    pct = miss["pct"]
    return (f"robots {r['robots']:>4}  {r['steps_per_s'] or 0:7.1f} steps/s  "
            f"p50 {ms(lat['p50'])}  p99 {ms(lat['p99'])}  max {ms(lat['max'])} ms  "
            f"missed {miss['count']} ({'-' if pct is None else f'{pct:.1f}'}%)  "
            f"refused {cnt(r['refusals'])}"
            + (f" (in p99 {ms(r['refusal_ms']['p99'])} ms)" if r["refusals"] else "")
            + f"  errors {cnt(r['errors'])}  "
            + (f"generator lag p99 send {ms(r['send_lag_ms']['p99'])} read "
               f"{ms(r['read_lag_ms']['p99'])} ms  " if r.get("read_lag_ms") else "")
            + f"service {'-' if cores is None else f'{cores:.2f}'} cores"
            + (f" (main {r['service_main_thread_cores']:.2f})"
               if r.get("service_main_thread_cores") is not None else "") + " "
            f"RSS {ms(rss['start'])}->{ms(rss['end'])} MB  "
            f"generator {r['generator_cpu_cores']:.2f} cores"
            + (f" ({us:.0f} us a tick)" if (us := generator_us_per_tick(r)) is not None else "")
            + "  "
            f"load {r['loadavg']['end'][0]:.2f}"
            + (f"  steal {r['steal_pct']:.1f}%" if r.get("steal_pct") is not None else "")
            + (f"  probe {r['probe_ms']:.1f} ms" if r.get("probe_ms") is not None else "")
            + ("  margin " + "/".join(f"{a['margin_ms']:.1f}" for a in r["admission"]) + " ms"
               if r.get("admission") and all("margin_ms" in a for a in r["admission"]) else "")
            + (f"  [host-limited: the hypervisor took {r['steal_pct']:.0f} % of the CPU]"
               if host_limited(r) else ""))


STEAL_LIMIT_PCT = 5.0
"""Steal above this in a level: the virtual machine's host took that share of the CPU away, and
the level measures the host, not the code (seen here: 30 to 48 % for minutes at a time)."""


def host_limited(level: dict[str, Any]) -> bool:
    steal = level.get("steal_pct")
    return steal is not None and steal > STEAL_LIMIT_PCT


def start_fleet(config: FleetConfig) -> tuple[Service, Any]:
    """`--workers W`: W workers behind nginx (HTTP) or in one zenoh fleet behind a router; the
    stopper stops them all."""
    import tempfile

    from clients.demo_fleet import FleetProcesses, ZenohSender, wait_for_owners

    args = list(config.service_args)
    if not any(a.split("=")[0] == "--max-episodes" for a in args):
        args += ["--max-episodes", str(max(256, 2 * max(config.robots)))]
    tmp = tempfile.TemporaryDirectory(prefix="skeptic-bench-")
    fleet = FleetProcesses(config.bundle, config.transport, config.workers or 1, Path(tmp.name),
                           fleet=config.fleet, service_args=args)
    fleet.start()
    procs = [w.proc.pid for w in fleet.workers if w.proc is not None]
    front = fleet.nginx if fleet.nginx is not None else fleet.router
    if front is not None and front.proc is not None:
        procs.append(front.proc.pid)
    endpoint = fleet.router.endpoint if fleet.router is not None else None
    svc = Service(fleet.url, procs[0], endpoint, cmd=fleet.workers[0].cmd,
                  more_pids=procs[1:], fleet=config.fleet if endpoint else None,
                  control_urls=[w.url for w in fleet.workers] if endpoint else [])
    for w in fleet.workers:
        if w.proc is not None and w.proc.stdout is not None:
            threading.Thread(target=_drain_output, args=(w.proc, svc.log_tail),
                             daemon=True).start()
    if endpoint is not None:  # every robot's shard served by its owner before a level starts
        sender = ZenohSender(endpoint, config.fleet, [f"r{i}" for i in range(max(config.robots))])
        try:
            wait_for_owners(sender, max(config.robots))
        finally:
            sender.close()

    class _Stopper:
        def stop(self) -> None:
            fleet.stop()
            tmp.cleanup()

    return svc, _Stopper()


def start_service(config: FleetConfig) -> tuple[Service, Any]:
    """The service under test: the one at --url, or a `python -m service` started here."""
    if config.workers is not None:
        return start_fleet(config)
    if config.url is not None:
        port = urlsplit(config.url).port or 80
        pid = config.service_pid or find_listening_pid(port)
        return Service(config.url.rstrip("/"), pid, config.zenoh_endpoint, external=True), None
    from clients.launch import ServiceProcess, free_port

    # the benchmark's own settings by environment: a --service-arg flag still wins over them
    env = {"SKEPTIC_MAX_EPISODES": str(max(256, 2 * max(config.robots)))}
    endpoint = None
    if config.transport == "zenoh":
        endpoint = f"tcp/127.0.0.1:{free_port()}"
        robot = FLEET_ROBOT if config.zenoh_keys == "per-robot" else config.zenoh_robot
        env |= {"SKEPTIC_ZENOH_LISTEN": endpoint, "SKEPTIC_ROBOT": robot}
    proc = ServiceProcess(config.bundle, extra_args=list(config.service_args), env=env).start()
    svc = Service(proc.url, proc.proc.pid if proc.proc else None, endpoint, cmd=proc.cmd)
    if proc.proc is not None and proc.proc.stdout is not None:
        threading.Thread(target=_drain_output, args=(proc.proc, svc.log_tail),
                         daemon=True).start()
    return svc, proc


def run_fleet(config: FleetConfig, command: str | None = None) -> dict[str, Any]:
    """Every level in turn against one service; the result `--json` writes."""
    manifest = read_manifest(config.bundle)
    machine = machine_info()
    prefix = config.episode_prefix or f"fleet-{int(time.time() * 1000) % 36**6:x}"
    service, proc = start_service(config)
    session = None
    http = _control_plane(service.url)
    levels: list[dict[str, Any]] = []
    try:
        if config.transport == "zenoh":
            if service.zenoh_endpoint is None:
                raise ValueError("--transport zenoh with --url needs --zenoh-endpoint")
            session = _zenoh_session(config, service.zenoh_endpoint,
                                     robot_keys(config, 1)[0].health,
                                     mode="client" if service.fleet else config.zenoh_mode)
        for level, n in enumerate(config.robots):
            row = run_level(config, manifest, service, n, level, prefix, session, http)
            levels.append(row)
            if not config.quiet:
                print(format_row(row), flush=True)
        model = http.get("/model").json()
    finally:
        http.close()
        if session is not None:
            session.close()
        if proc is not None:
            proc.stop()
    return {
        "label": config.label,
        "command": command,
        "config": {k: (str(v) if isinstance(v, Path) else v) for k, v in asdict(config).items()},
        "bundle": {"path": str(config.bundle), "name": model.get("name"),
                   "version": model.get("version"),
                   "effective": model.get("effective")},
        "service": {"url": service.url, "cmd": service.cmd, "external": service.external,
                    "zenoh_endpoint": service.zenoh_endpoint, "pid_measured": service.pid,
                    "more_pids_measured": service.more_pids, "workers": config.workers,
                    "fleet": service.fleet},
        "machine": machine | {"loadavg_end": list(os.getloadavg())},
        "deadline_ms": 1e3 * config.period,
        "generator_revision": GENERATOR_REVISION,
        "levels": levels,
    }


# --------------------------------------------------------------------------------------------
# Plot


def default_label(res: dict[str, Any]) -> str:
    c = res.get("config", {})
    name = res.get("bundle", {}).get("name") or Path(str(c.get("bundle", "?"))).name
    transport = c.get("transport", "?")
    if transport == "zenoh":
        transport += f" {c.get('zenoh_path', '')}".rstrip()
    if c.get("workers") is not None:
        transport += f" x{c['workers']} " + ("behind nginx" if c.get("transport") == "http"
                                             else "fleet")
    return res.get("label") or f"{name} {transport}"


def plot(results: Sequence[dict[str, Any]], out: Path, labels: Sequence[str] | None = None,
         title: str | None = None) -> Path:
    """p99 latency and missed deadlines against robots (log x), one line per result."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.2))
    robots: set[int] = set()
    deadlines: set[float] = set()
    for k, res in enumerate(results):
        label = labels[k] if labels and k < len(labels) else default_label(res)
        lv = res["levels"]
        xs = [r["robots"] for r in lv]
        robots.update(xs)
        deadlines.add(float(res.get("deadline_ms", 1e3 / res["config"]["rate"])))
        p99 = [r["latency_ms"]["p99"] if r["latency_ms"]["p99"] is not None else math.nan
               for r in lv]
        miss = [r["missed"]["pct"] if r["missed"]["pct"] is not None else math.nan for r in lv]
        ax1.plot(xs, p99, marker="o", label=label)
        ax2.plot(xs, miss, marker="o", label=label)
    for d in sorted(deadlines):
        ax1.axhline(d, color="grey", ls="--", lw=1)
        ax1.annotate(f"deadline {d:.1f} ms", (min(robots), d), textcoords="offset points",
                     xytext=(2, 3), fontsize=8, color="grey")
    ticks = sorted(robots)
    for ax, ylab in ((ax1, "p99 latency from the tick (ms)"), (ax2, "missed deadlines (%)")):
        ax.set_xscale("log", base=2)
        ax.set_xticks(ticks)
        ax.set_xticklabels([str(x) for x in ticks])
        ax.set_xlabel("robots")
        ax.set_ylabel(ylab)
        ax.grid(True, which="both", alpha=0.3)
    ax1.set_yscale("log")
    ax2.set_ylim(-2, 102)
    ax2.legend(fontsize=8)
    if title:
        fig.suptitle(title)
    _save(fig, out)
    return out


def _save(fig: Any, out: Path) -> None:
    """Both figures' ending: laid out, written at 130 dpi (its folder made), closed."""
    import matplotlib.pyplot as plt

    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=130)
    plt.close(fig)


# --------------------------------------------------------------------------------------------
# CLI


def build_parser() -> argparse.ArgumentParser:
    d = FleetConfig(bundle=Path("."))
    p = argparse.ArgumentParser(prog="python -m benchmarks.fleet", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bundle", type=Path, required=True)
    p.add_argument("--robots", type=int, nargs="+", default=list(d.robots),
                   help="fleet sizes, one level each, in this order")
    p.add_argument("--rate", type=float, default=d.rate, metavar="HZ")
    p.add_argument("--transport", choices=TRANSPORTS, default=d.transport)
    p.add_argument("--seconds", type=float, default=d.seconds, help="measured seconds per level")
    p.add_argument("--warmup", type=float, default=d.warmup, help="unmeasured seconds first")
    p.add_argument("--filter", choices=FILTERS, default=d.filter,
                   help="the filter each episode asks for")
    p.add_argument("--url", default=None, help="measure this running service instead of "
                   "starting one")
    p.add_argument("--service-pid", type=int, default=None,
                   help="pid whose CPU and RSS are measured (with --url; default: the process "
                        "listening on the URL's port)")
    p.add_argument("--service-arg", action="append", default=[], dest="service_args",
                   metavar="ARG", help="passed to the started service (repeatable; write "
                                       "--service-arg=--threads=1 for dashed values)")
    z = p.add_argument_group("zenoh")
    z.add_argument("--zenoh-endpoint", default=None, metavar="tcp/HOST:PORT",
                   help="the service's --zenoh-listen (needed with --url)")
    z.add_argument("--zenoh-path", choices=ZENOH_PATHS, default=d.zenoh_path,
                   help="query: a get on the step key; pubsub: put on request, answer on action")
    z.add_argument("--zenoh-keys", choices=ZENOH_KEYS, default=d.zenoh_keys,
                   help="shared: all robots on skeptic/<robot>/...; per-robot: skeptic/r<i>/... "
                        "(a service started with --robot '*')")
    z.add_argument("--zenoh-robot", default=d.zenoh_robot, help="the shared key space's name")
    z.add_argument("--zenoh-mode", choices=("peer", "client"), default=d.zenoh_mode)
    p.add_argument("--workers", type=int, default=None, metavar="W",
                   help="start W service processes: behind nginx (http) or in one zenoh fleet "
                        "behind a router (zenoh); robots get per-robot fleet keys")
    p.add_argument("--fleet", default=d.fleet, help="the zenoh fleet's name (with --workers)")
    p.add_argument("--timeout", type=float, default=d.timeout,
                   help="give a request up this many seconds after its tick")
    p.add_argument("--drain", type=float, default=d.drain,
                   help="seconds to wait for outstanding answers after a level")
    p.add_argument("--kernel-timestamps", action=argparse.BooleanOptionalAction,
                   default=d.kernel_timestamps,
                   help="time HTTP answers when the kernel received them (SO_TIMESTAMPNS), not "
                        "when the generator read them")
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--episode-prefix", default=d.episode_prefix)
    p.add_argument("--label", default=None, help="the run's name in plots")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--plot", type=Path, default=None, metavar="OUT.png")
    p.add_argument("--quiet", action="store_true")
    return p


def overload_points(results: Sequence[dict[str, Any]],
                    robots: int) -> list[tuple[float, float]]:
    """(refusal p99, admitted p99) in ms of each result's level of `robots` that refused
    something: what the overload target reads."""
    pts = []
    for res in results:
        for r in res["levels"]:
            if (r["robots"] == robots and r["refusals"] and r["refusal_ms"]["p99"] is not None
                    and r["latency_ms"]["p99"] is not None):
                pts.append((float(r["refusal_ms"]["p99"]), float(r["latency_ms"]["p99"])))
    return pts


def overload_plot(groups: Sequence[tuple[str, Sequence[dict[str, Any]]]], robots: int, out: Path,
                  deadline_ms: float = 1e3 / 15, refusal_ms: float = 5.0,
                  title: str | None = None) -> dict[str, tuple[int, int]]:
    """Each run at `robots` as a point (refusal p99, admitted p99), one colour per group, with
    the target's corner drawn in; returns each group's (runs meeting both, runs)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.6))
    met: dict[str, tuple[int, int]] = {}
    ys: list[float] = [deadline_ms]
    for label, results in groups:
        pts = overload_points(results, robots)
        ys += [y for _, y in pts]
        ok = sum(x <= refusal_ms and y < deadline_ms for x, y in pts)
        met[label] = (ok, len(pts))
        if pts:
            ax.scatter([x for x, _ in pts], [y for _, y in pts], s=28, alpha=0.8,
                       label=f"{label}: both met in {ok} of {len(pts)}")
    ax.axhline(deadline_ms, color="grey", ls="--", lw=1)
    ax.axvline(refusal_ms, color="grey", ls="--", lw=1)
    bottom = min(40.0, min(ys) - 5.0)
    ax.fill_between([0, refusal_ms], bottom, deadline_ms, color="tab:green", alpha=0.08,
                    label=f"target: refused within {refusal_ms:g} ms, admitted p99 < "
                          f"{deadline_ms:.1f} ms")
    ax.set_xlim(left=0)
    ax.set_ylim(bottom, max(ys) + 8.0)
    ax.set_xlabel("refusal p99 (ms, from the request's send)")
    ax.set_ylabel("admitted p99 (ms, from the tick)")
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    ax.set_title(title or f"{robots} robots: one point per run", fontsize=10)
    _save(fig, out)
    return met


GENERATOR_REVISION = 3
"""Stored in every result: the generator's CPU a tick measures the host's speed only against
runs of the same revision. 1: a wait's sub-millisecond remainder was select(2) over every
socket; 2 (2026-12-24): it sleeps (`HttpDriver.wait`), about a quarter less CPU a tick; 3
(2026-12-24): over zenoh each get's reply callback runs on zenoh's network thread instead of a
Python thread started for that get (`ZenohDriver.send`), half the generator's CPU over zenoh."""


def generator_revision(result: dict[str, Any]) -> int:
    """The generator revision a result was measured with (1 before it was recorded)."""
    return int(result.get("generator_revision", 1))


def generator_us_per_tick(level: dict[str, Any]) -> float | None:
    """The generator's CPU a tick in the window, in microseconds (its cores over the window, by
    its ticks): the host's speed during the level itself. Its work a tick is fixed (one
    pre-built request sent, one answer read), so on a shared host that slows from one minute to
    the next this rises when the machine does; the speed probe is taken once, before the level.
    (A slower service, if anything, lowers it: its answers come in larger bursts and its ticks
    missed while outstanding send nothing.) Stored in each level; derived for older results."""
    if level.get("generator_us_per_tick") is not None:
        return float(level["generator_us_per_tick"])
    cores, wall, ticks = (level.get(k) for k in ("generator_cpu_cores", "window_s", "ticks"))
    if cores is None or wall is None or not ticks:
        return None
    return 1e6 * float(cores) * float(wall) / float(ticks)


def host_points(results: Sequence[dict[str, Any]], robots: int
                ) -> list[tuple[float, float, bool]]:
    """(generator us a tick, missed %, held) of every run's level at `robots`."""
    pts = []
    for res in results:
        period = float(res.get("deadline_ms") or 1000.0 / 15)
        for lv in res["levels"]:
            us = generator_us_per_tick(lv)
            if lv["robots"] == robots and us is not None and lv["missed"]["pct"] is not None:
                pts.append((us, float(lv["missed"]["pct"]), held(lv, period)))
    return pts


HOST_BIN_US = 15.0
"""The width of `host_bins`, in generator microseconds a tick."""


def host_bins(pts: Sequence[tuple[float, float, bool]], width: float = HOST_BIN_US
              ) -> list[tuple[float, int, int]]:
    """(bin start, runs held, runs) per `width` us of generator CPU a tick, slowest host last."""
    bins: dict[float, list[int]] = {}
    for us, _, ok in pts:
        b = bins.setdefault(math.floor(us / width) * width, [0, 0])
        b[0] += int(ok)
        b[1] += 1
    return [(k, v[0], v[1]) for k, v in sorted(bins.items())]


def host_plot(groups: Sequence[tuple[str, Sequence[dict[str, Any]]]], robots: int, out: Path,
              title: str | None = None) -> dict[str, list[tuple[float, int, int]]]:
    """Missed deadlines at `robots` against the host's speed during the level (the generator's
    CPU a tick), a point per run, one colour per group, the held line drawn in; returns each
    group's `host_bins`."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.6))
    binned: dict[str, list[tuple[float, int, int]]] = {}
    for label, results in groups:
        pts = host_points(results, robots)
        binned[label] = host_bins(pts)
        if pts:
            ok = sum(p[2] for p in pts)
            ax.scatter([p[0] for p in pts], [max(p[1], 0.005) for p in pts], s=26, alpha=0.75,
                       label=f"{label}: held in {ok} of {len(pts)}")
    ax.axhline(HOLD_MISS_PCT, color="grey", ls="--", lw=1,
               label=f"held: at most {HOLD_MISS_PCT:g} % missed")
    ax.set_yscale("log")
    ax.set_xlabel("generator CPU a tick in the level (us; higher = a slower host)")
    ax.set_ylabel("missed deadlines (%; 0 drawn at 0.005)")
    ax.grid(True, alpha=0.3, which="both")
    ax.legend(fontsize=7, loc="upper left")
    ax.set_title(title or f"{robots} robots: one point per run", fontsize=10)
    _save(fig, out)
    return binned


def build_groups_parser(command: str, description: str) -> argparse.ArgumentParser:
    """The parser of a figure of one level, a point per run, groups side by side."""
    p = argparse.ArgumentParser(prog=f"python -m benchmarks.fleet {command}",
                                description=description)
    p.add_argument("--robots", type=int, required=True, help="the level to read")
    p.add_argument("--group", nargs="+", action="append", required=True,
                   metavar=("LABEL", "RESULT"), help="a label, then its runs' --json files")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--title", default=None)
    return p


def parse_groups(command: str, description: str, argv: list[str]
                 ) -> tuple[argparse.Namespace, list[tuple[str, list[dict[str, Any]]]]]:
    """The arguments and each --group's label and loaded runs."""
    p = build_groups_parser(command, description)
    a = p.parse_args(argv)
    if any(len(g) < 2 for g in a.group):
        p.error("each --group needs a label and at least one result")
    return a, [(g[0], [json.loads(Path(f).read_text()) for f in g[1:]]) for g in a.group]


def build_plot_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m benchmarks.fleet plot",
                                description="p99 and missed deadlines of fleet runs, together.")
    p.add_argument("results", type=Path, nargs="+", help="--json files of fleet runs")
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--labels", nargs="+", default=None, help="one per file (default: from each)")
    p.add_argument("--title", default=None)
    return p


def config_from_args(p: argparse.ArgumentParser, a: argparse.Namespace) -> FleetConfig:
    if not (a.bundle / "manifest.json").is_file():
        p.error(f"--bundle {a.bundle} is not a bundle folder (no manifest.json)")
    if not (math.isfinite(a.rate) and a.rate > 0) or not a.seconds > 0 or a.warmup < 0:
        p.error("--rate and --seconds must be > 0, --warmup >= 0")
    if any(n < 1 for n in a.robots):
        p.error("--robots must be >= 1")
    if a.url is not None and a.service_args:
        p.error("--service-arg configures a started service; it does not apply with --url")
    if a.transport == "zenoh" and a.url is not None and a.zenoh_endpoint is None:
        p.error("--transport zenoh with --url needs --zenoh-endpoint")
    if a.workers is not None and (a.workers < 1 or a.url is not None):
        p.error("--workers must be >= 1, and starts its own services (not with --url)")
    if a.timeout <= 0 or a.drain < 0:
        p.error("--timeout must be > 0, --drain >= 0")
    return FleetConfig(
        bundle=a.bundle, robots=tuple(a.robots), rate=a.rate, transport=a.transport,
        seconds=a.seconds, warmup=a.warmup, filter=a.filter, url=a.url,
        service_args=tuple(a.service_args), service_pid=a.service_pid,
        zenoh_endpoint=a.zenoh_endpoint, zenoh_path=a.zenoh_path, zenoh_keys=a.zenoh_keys,
        zenoh_robot=a.zenoh_robot, zenoh_mode=a.zenoh_mode, seed=a.seed, timeout=a.timeout,
        drain=a.drain, episode_prefix=a.episode_prefix, label=a.label, quiet=a.quiet,
        workers=a.workers, fleet=a.fleet, kernel_timestamps=a.kernel_timestamps)


HOLD_MISS_PCT = 0.1
"""A level is held when p99 < one period and at most this share of deadlines is missed."""


def held(level: dict[str, Any], period_ms: float) -> bool:
    p99 = level["latency_ms"]["p99"]
    pct = level["missed"]["pct"]
    return p99 is not None and p99 < period_ms and pct is not None and pct <= HOLD_MISS_PCT


def table(runs: Sequence[dict[str, Any]]) -> str:
    """Markdown: per run the most robots held, then one row per level."""
    out = ["| run | robots | steps/s | p50 ms | p99 ms | max ms | missed % | refused "
           "(p99 ms to the 503) | service cores | RSS MB | steal % | probe ms | held |",
           "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"]
    summary = []
    for res in runs:
        period = float(res.get("deadline_ms") or 1000.0 / 15)
        name = default_label(res)
        best = max((lv["robots"] for lv in res["levels"] if held(lv, period)), default=0)
        summary.append(f"- {name}: holds **{best}** robots (p99 < {period:.1f} ms, "
                       f"<= {HOLD_MISS_PCT} % missed)")
        for lv in res["levels"]:
            lat, miss = lv["latency_ms"], lv["missed"]
            ref = sum(lv["refusals"].values())
            rms = (lv.get("refusal_ms") or {}).get("p99")
            f = (lambda x: "-" if x is None else f"{x:.1f}")  # noqa: E731
            out.append(
                f"| {name} | {lv['robots']} | {f(lv['steps_per_s'])} | {f(lat['p50'])} | "
                f"{f(lat['p99'])} | {f(lat['max'])} | {f(miss['pct'])} | "
                f"{ref}{'' if not ref else f' ({f(rms)})'} | {f(lv['service_cpu_cores'])} | "
                f"{f(lv['service_rss_mb']['end'])} | {f(lv.get('steal_pct'))} | "
                f"{f(lv.get('probe_ms'))} | {'yes' if held(lv, period) else 'no'}"
                f"{' (host-limited)' if host_limited(lv) else ''} |")
    return "\n".join([*summary, "", *out])


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if argv[:1] == ["table"]:
        files = [Path(x) for x in argv[1:]]
        if not files:
            print("usage: python -m benchmarks.fleet table RESULT.json [...]", file=sys.stderr)
            return 2
        print(table([json.loads(f.read_text()) for f in files]))
        return 0
    if argv[:1] == ["overload"]:
        oa, groups = parse_groups("overload", "Refusal p99 against admitted p99 at one level, "
                                  "a point per run, groups side by side.", argv[1:])
        met = overload_plot(groups, oa.robots, oa.out, title=oa.title)
        for label, (ok, n) in met.items():
            print(f"{label}: both targets met in {ok} of {n} runs at {oa.robots} robots")
        print(f"wrote {oa.out}")
        return 0
    if argv[:1] == ["host"]:
        ha, groups = parse_groups("host", "Missed deadlines at one level against the host's "
                                  "speed during it, a point per run.", argv[1:])
        revisions = {generator_revision(r) for _, rs in groups for r in rs}
        if len(revisions) > 1:
            print(f"error: these runs were measured by generator revisions "
                  f"{', '.join(map(str, sorted(revisions)))}, whose CPU a tick is not one scale "
                  "of the host's speed: plot each revision apart", file=sys.stderr)
            return 2
        for label, rows in host_plot(groups, ha.robots, ha.out, title=ha.title).items():
            cells = ", ".join(f"{lo:.0f}-{lo + HOST_BIN_US:.0f} us: {ok} of {n}"
                              for lo, ok, n in rows)
            print(f"{label}: held at {ha.robots} robots by generator CPU a tick: {cells}")
        print(f"wrote {ha.out}")
        return 0
    if argv[:1] == ["plot"]:
        a = build_plot_parser().parse_args(argv[1:])
        runs = [json.loads(f.read_text()) for f in a.results]
        print(f"wrote {plot(runs, a.out, a.labels, a.title)}")
        return 0
    p = build_parser()
    a = p.parse_args(argv)
    config = config_from_args(p, a)
    command = shlex.join(["python", "-m", "benchmarks.fleet", *argv])
    try:
        res = run_fleet(config, command)
    except (RuntimeError, TimeoutError, OSError) as e:  # the service did not start or answer
        print(f"error: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    if a.json is not None:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(res, indent=2) + "\n")
        print(f"wrote {a.json}")
    if a.plot is not None:
        print(f"wrote {plot([res], a.plot)}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
