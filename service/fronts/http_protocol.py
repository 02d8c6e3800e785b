"""The HTTP server's protocol: uvicorn's, with a deadline on every request's headers and the
fast path for one POST route.

This module subclasses `uvicorn.protocols.http.*_impl`, which is not uvicorn's public API: it
relies on the exact uvicorn version pinned in pyproject.toml (the `service` extra), and
tests/test_service_house.py holds the pin to the installed version. Moving the pin is a reviewed
change: rerun tests/test_http_fast_path.py and tests/test_service_http.py against the new one.

The fast path (`FastRoute`): a fleet's 15 Hz steps are small POSTs of one path on keep-alive
connections, and uvicorn's ASGI machinery per request (a task, the scope, the receive and send
coroutines and their message dicts) cost about as much event-loop time as our own parsing. A
request to the fast route with a Content-Length within its limit, on a connection with nothing
else in flight, is answered from the parser's callbacks: the body is gathered in `on_body`,
handed to the route's handler in `on_message_complete`, and its reply written to the transport
when ready. The handler only screens the step there (a refusal is its answer at once); the rest
of its work runs a time budget's worth a turn (`Intake`), and answers resolved on another thread
come back through one wake-up a burst and go out a few a turn (`Outbox`), so the loop reads its
sockets between turns. Everything else (other paths, larger or chunked bodies, pipelined
requests) takes uvicorn's path unchanged, so the fast path only ever answers what the ASGI route
would have answered the same way.
"""

from __future__ import annotations

import asyncio
import functools
import http
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any, NamedTuple

from uvicorn.protocols.http.h11_impl import H11Protocol

from service.fronts.http_turns import Deadlines, Intake, Outbox

try:  # httptools is the fast parser (the `service` extra installs it); h11 is uvicorn's own
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol as _Base

    HTTP_IMPL = "httptools"
except ImportError:  # pragma: no cover - depends on the environment
    _Base = H11Protocol  # type: ignore[assignment,misc]
    HTTP_IMPL = "h11"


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
    per loop turn (`Intake`) and returning a Reply or a Future itself; none may raise.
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


def make_protocol(header_timeout: float, fast: FastRoute | None = None,
                   body_timeout: float = 10.0, answers_per_turn: int = 4,
                   parse_ms_per_turn: float = 1.0, keep_alive: float = 5.0) -> type:
    deadlines = Deadlines(header_timeout)
    bodies = Deadlines(body_timeout, "_expire_body")
    """Fast-path requests whose body is still arriving (the ASGI route times its own)."""
    idle = Deadlines(keep_alive, "_expire")
    """Keep-alive connections idle after a fast-path answer (uvicorn arms a timer per answer)."""
    outboxes: dict[asyncio.AbstractEventLoop, Outbox] = {}
    """One per event loop (a server has one; tests may run several)."""
    intakes: dict[asyncio.AbstractEventLoop, Intake] = {}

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
                intake = intakes[self.loop] = Intake(self.loop, parse_ms_per_turn / 1e3)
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
                box = outboxes[self.loop] = Outbox(self.loop, answers_per_turn)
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
