"""uvicorn, hardened for a fleet: header timeouts, bounded connections, a quiet log under attack.

- A connection must finish a request's headers within `header_timeout` seconds of opening (or of
  starting its next request), else it is closed: half-open connections (slowloris) cannot pile up
  until real robots' requests time out. Keep-alive idle connections close after uvicorn's
  `timeout_keep_alive`; the body has its own timeout in the step handler.
- Connections are capped below the process's file-descriptor limit (`RLIMIT_NOFILE`, raised to
  its hard limit where allowed): past the cap uvicorn answers 503 instead of failing accept().
- Errors the event loop reports (accept() out of file descriptors, a transport failing) are
  logged at most once per 10 s per kind, with a count of the rest.
- The fast path (`FastRoute`): a fleet's 15 Hz steps are small POSTs of one path on keep-alive
  connections, and uvicorn's ASGI machinery per request (a task, the scope, the receive and send
  coroutines and their message dicts) cost about as much event-loop time as our own parsing.
  A request to the fast route with a Content-Length within its limit, on a connection with
  nothing else in flight, is answered from the parser's callbacks: the body is gathered in
  `on_body`, handed to the route's handler in `on_message_complete`, and its reply written to
  the transport when ready. The handler only screens the step there (a refusal is its answer at
  once); the rest of its work runs a time budget's worth a turn (`_Intake`), and answers
  resolved on another thread come back through one wake-up a burst and go out a few a turn
  (`_Outbox`), so the loop reads its sockets between turns. Everything else (other paths,
  larger or chunked bodies, pipelined requests) takes uvicorn's path unchanged, so the fast
  path only ever answers what the ASGI route would have answered the same way.
"""

from __future__ import annotations

import asyncio
import collections
import functools
import http
import logging
import resource
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any, NamedTuple

import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

from service.ops.logs import RateLimitedLog

try:  # httptools is the fast parser (the `service` extra installs it); h11 is uvicorn's own
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol as _Base

    HTTP_IMPL = "httptools"
except ImportError:  # pragma: no cover - depends on the environment
    _Base = H11Protocol  # type: ignore[assignment,misc]
    HTTP_IMPL = "h11"

log = logging.getLogger("skeptic.http")

FD_RESERVE = 64
"""Descriptors kept for everything but client connections: bundle files, the audit log, zenoh,
the event loop's own."""


@dataclass(frozen=True)
class HttpSettings:
    host: str = "127.0.0.1"
    port: int = 8000
    header_timeout: float = 10.0
    body_timeout: float = 10.0
    keep_alive: float = 5.0
    max_connections: int = 1024
    backlog: int = 2048
    answers_per_turn: int = 4
    """Fast-path answers the event loop writes before it reads its sockets again (_Outbox)."""
    parse_ms_per_turn: float = 1.0
    """Milliseconds a turn the loop spends parsing and submitting fast-path steps that passed
    their screen, at least one step (_Intake)."""


def connection_cap(wanted: int) -> tuple[int, str | None]:
    """Connections the process can hold: `wanted`, or fewer if file descriptors are short (the
    soft limit is raised toward the hard one first). Returns the cap and a warning if lowered."""
    soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
    need = wanted + FD_RESERVE
    if soft != resource.RLIM_INFINITY and soft < need:
        target = need if hard == resource.RLIM_INFINITY else min(need, hard)
        try:
            resource.setrlimit(resource.RLIMIT_NOFILE, (target, hard))
            soft = target
        except (ValueError, OSError):
            pass
    if soft != resource.RLIM_INFINITY and soft < need:
        cap = max(soft - FD_RESERVE, 1)
        return cap, (f"RLIMIT_NOFILE is {soft}: serving at most {cap} connections, "
                     f"not {wanted}; raise `ulimit -n` for more")
    return wanted, None


class _Deadlines:
    """Connections whose request headers (or fast-path body) are still arriving, swept a few
    times per timeout.

    One sweep timer for the whole server instead of a timer armed and cancelled per request: a
    keep-alive robot at 15 Hz starts a request every 67 ms, and two timer heap operations per
    request were a measurable share of the event loop."""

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


class _Outbox:
    """Fast-path answers resolved on other threads, written by the event loop a few per turn.

    The step engine resolves a whole batch's futures at once. Written in one go, 48 answers
    held the loop for milliseconds, and a step that arrived meanwhile (a refusal, due within
    5 ms) waited behind all of them. Written `per_turn` at a time, the loop reads its sockets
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


class _Intake:
    """Fast-path requests that passed the route's cheap screen, parsed and submitted within a
    time budget a turn of the event loop.

    A step's parse, check and submit cost the loop about ten times its screen (the token and
    the overload precheck). Run where its bytes were read, a loop turn that found 20 steps
    ready held every request behind them for milliseconds, a refusal (due within 5 ms)
    included. Deferred here, the loop answers what it can answer at once (refusals, errors) in
    the turn that reads it, and spends at most `budget` seconds a turn on the rest (at least
    one step, so the queue always moves) before it reads its sockets again. Loop-only: no
    lock."""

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


class Reply(NamedTuple):
    """A fast-path answer: status, content type, body and extra headers."""

    status: int
    content_type: str
    body: bytes
    headers: tuple[tuple[bytes, bytes], ...] = ()


@dataclass(frozen=True)
class FastRoute:
    """One POST path answered from the parser's callbacks. `handle(headers, body, arrival)`
    returns a Reply (written at once), a Future (resolved on any thread) that `finish` turns
    into one on the event loop, or a zero-argument callable, the rest of the work, run a few
    per loop turn (`_Intake`) and returning a Reply or a Future itself; none may raise.
    `timed_out()`: the answer to a body that stops arriving."""

    path: bytes
    max_body: int
    handle: Callable[[dict[bytes, bytes], bytes, float],
                     Reply | Future[Any] | Callable[[], Reply | Future[Any]]]
    finish: Callable[[Future[Any]], Reply]
    timed_out: Callable[[], Reply]


class _Unawaited:
    """The message event of a fast-path cycle: uvicorn sets it when the client leaves, and
    nothing waits on it (an asyncio.Event per request was a measurable cost)."""

    __slots__ = ()

    def set(self) -> None:
        pass


_UNAWAITED = _Unawaited()


class _FastCycle:
    """Stands in for uvicorn's RequestResponseCycle while a fast-path request is in flight, so
    uvicorn queues a pipelined request behind it and a shutdown waits for its answer."""

    __slots__ = ("body", "disconnected", "keep_alive", "message_event", "more_body",
                 "response_complete", "response_started")

    def __init__(self, keep_alive: bool) -> None:
        self.body: list[bytes] = []
        self.keep_alive = keep_alive
        self.more_body = True
        self.response_started = False
        self.response_complete = False
        self.disconnected = False
        self.message_event = _UNAWAITED


@functools.cache
def _status_line(status: int) -> bytes:
    """Built once per status, not once per answer."""
    try:
        phrase = http.HTTPStatus(status).phrase
    except ValueError:
        phrase = ""
    return f"HTTP/1.1 {status} {phrase}\r\n".encode("latin-1")


def _make_protocol(header_timeout: float, fast: FastRoute | None = None,
                   body_timeout: float = 10.0, answers_per_turn: int = 4,
                   parse_ms_per_turn: float = 1.0, keep_alive: float = 5.0) -> type:
    deadlines = _Deadlines(header_timeout)
    bodies = _Deadlines(body_timeout, "_expire_body")
    """Fast-path requests whose body is still arriving (the ASGI route times its own)."""
    idle = _Deadlines(keep_alive, "_expire")
    """Keep-alive connections idle after a fast-path answer (uvicorn arms a timer per answer)."""
    outboxes: dict[asyncio.AbstractEventLoop, _Outbox] = {}
    """One per event loop (a server has one; tests may run several)."""
    intakes: dict[asyncio.AbstractEventLoop, _Intake] = {}

    class HeaderTimeoutProtocol(_Base):  # type: ignore[valid-type,misc]
        """uvicorn's HTTP protocol with a deadline on every request's headers."""

        def _expire(self) -> None:
            if not self.transport.is_closing():
                self.transport.close()

        def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
            super().connection_made(transport)
            deadlines.start(self, self.loop.time())

        def connection_lost(self, exc: Exception | None) -> None:
            deadlines.done(self)
            bodies.done(self)
            idle.done(self)
            super().connection_lost(exc)

        def data_received(self, data: bytes) -> None:
            idle.done(self)
            super().data_received(data)

        def on_message_begin(self) -> None:
            super().on_message_begin()
            deadlines.start(self, self.loop.time())

        def on_headers_complete(self) -> None:
            deadlines.done(self)
            if fast is not None and self._take_fast():
                return
            super().on_headers_complete()

        # -- the fast path -----------------------------------------------------------------

        def _take_fast(self) -> bool:
            """Whether this request is the fast route's (then this protocol answers it)."""
            assert fast is not None
            if self.url != fast.path or self.parser.get_method() != b"POST":
                return False
            if self.cycle is not None and not self.cycle.response_complete:
                return False  # pipelined behind a request in flight: uvicorn queues it
            if self.parser.should_upgrade() or self.expect_100_continue:
                return False
            if self.limit_concurrency is not None and (
                    len(self.connections) >= self.limit_concurrency
                    or len(self.tasks) >= self.limit_concurrency):
                return False  # uvicorn answers its own 503
            length = None
            for name, value in self.headers:
                if name == b"content-length":
                    if length is not None or not value.isdigit():
                        return False
                    length = int(value)
                elif name == b"transfer-encoding":
                    return False
            if length is None or length > fast.max_body:
                return False
            keep = (self.parser.get_http_version() == "1.1" and self.parser.should_keep_alive()
                    and time.monotonic() < self.deadline)
            self.cycle = _FastCycle(keep)  # type: ignore[assignment]
            self._fast_headers = dict(self.headers)
            self._fast_arrival = time.perf_counter()
            if length:
                bodies.start(self, self.loop.time())
            return True

        def _expire_body(self) -> None:
            cycle = self.cycle
            if isinstance(cycle, _FastCycle) and cycle.more_body:
                assert fast is not None
                cycle.keep_alive = False
                self._fast_write(cycle, fast.timed_out())

        def on_body(self, body: bytes) -> None:
            cycle = self.cycle
            if isinstance(cycle, _FastCycle):
                if cycle.more_body:  # the parser stops at the Content-Length (at most max_body)
                    cycle.body.append(body)
                return
            super().on_body(body)

        def on_message_complete(self) -> None:
            cycle = self.cycle
            if not isinstance(cycle, _FastCycle):
                super().on_message_complete()
                return
            assert fast is not None
            bodies.done(self)
            cycle.more_body = False
            self.flow.pause_reading()  # the next request waits for this answer
            out = fast.handle(self._fast_headers, b"".join(cycle.body), self._fast_arrival)
            cycle.body = []
            if isinstance(out, Reply | Future):
                self._fast_answer(cycle, out)
                return
            intake = intakes.get(self.loop)
            if intake is None:
                intake = intakes[self.loop] = _Intake(self.loop, parse_ms_per_turn / 1e3)
            intake.put(self._fast_later, cycle, out)

        def _fast_later(self, cycle: _FastCycle,
                        later: Callable[[], Reply | Future[Any]]) -> None:
            self._fast_answer(cycle, later())  # run even if the client left: it may hold a place

        def _fast_answer(self, cycle: _FastCycle, out: Reply | Future[Any]) -> None:
            if isinstance(out, Reply):
                self._fast_write(cycle, out)
                return
            box = outboxes.get(self.loop)
            if box is None:
                box = outboxes[self.loop] = _Outbox(self.loop, answers_per_turn)
            done = self._fast_done
            out.add_done_callback(lambda f: box.put(done, cycle, f))

        def _fast_done(self, cycle: _FastCycle, fut: Future[Any]) -> None:
            assert fast is not None
            self._fast_write(cycle, fast.finish(fut))

        def _fast_write(self, cycle: _FastCycle, reply: Reply) -> None:
            cycle.response_started = True
            if cycle.disconnected or self.transport.is_closing():
                cycle.response_complete = True
                return
            head = [_status_line(reply.status)]
            for name, value in self.server_state.default_headers:
                head += [name, b": ", value, b"\r\n"]
            head += [b"content-type: ", reply.content_type.encode("latin-1"),
                     b"\r\ncontent-length: ", str(len(reply.body)).encode(), b"\r\n"]
            for name, value in reply.headers:
                head += [name, b": ", value, b"\r\n"]
            if not cycle.keep_alive:
                head.append(b"connection: close\r\n")
            head.append(b"\r\n")
            self.transport.write(b"".join(head) + reply.body)
            cycle.response_complete = True
            if not cycle.keep_alive:
                self.transport.close()
                return
            self._fast_complete()

        def _fast_complete(self) -> None:
            """uvicorn's `on_response_complete`, with the keep-alive timeout swept (`idle`)
            instead of a timer armed per answer."""
            self.server_state.total_requests += 1
            if self.transport.is_closing():
                return
            self._unset_keepalive_if_required()
            self.flow.resume_reading()
            if self.pipeline:
                cycle, app = self.pipeline.pop()
                self._start_asgi_task(cycle, app)
            else:
                idle.start(self, self.loop.time())

    if _Base is H11Protocol:  # h11 has no parser callbacks: time the whole connection's start
        class H11HeaderTimeout(H11Protocol):
            _header_timer: asyncio.TimerHandle | None = None

            def connection_made(self, transport: asyncio.Transport) -> None:  # type: ignore[override]
                super().connection_made(transport)
                self._header_timer = self.loop.call_later(header_timeout, self._expire)

            def _expire(self) -> None:
                if self.cycle is None and not self.transport.is_closing():
                    self.transport.close()

        return H11HeaderTimeout
    return HeaderTimeoutProtocol


def serve(app: Any, settings: HttpSettings, fast: FastRoute | None = None) -> None:
    """Run uvicorn on `app` until it is told to stop (SIGINT / SIGTERM); `fast`: a route
    answered from the parser's callbacks (the module's docstring)."""
    cap, warning = connection_cap(settings.max_connections)
    if warning:
        log.warning(warning)
    config = uvicorn.Config(
        app, host=settings.host, port=settings.port, log_level="warning", access_log=False,
        http=_make_protocol(settings.header_timeout, fast, settings.body_timeout,
                            settings.answers_per_turn, settings.parse_ms_per_turn,
                            float(int(max(settings.keep_alive, 1)))),
        loop="auto",
        timeout_keep_alive=int(max(settings.keep_alive, 1)), limit_concurrency=cap,
        backlog=settings.backlog,
    )
    server = uvicorn.Server(config)
    quiet = RateLimitedLog(logging.getLogger("skeptic.loop"))

    def handler(loop: asyncio.AbstractEventLoop, context: dict[str, Any]) -> None:
        kind = str(context.get("message", "event loop error"))
        exc = context.get("exception")
        quiet(kind, "%s%s", kind, f": {exc!r}" if exc is not None else "")

    async def main() -> None:
        asyncio.get_running_loop().set_exception_handler(handler)
        await server.serve()

    factory = config.get_loop_factory()
    with asyncio.Runner(loop_factory=factory) as runner:
        runner.run(main())
