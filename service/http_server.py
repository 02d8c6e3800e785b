"""uvicorn, hardened for a fleet: header timeouts, bounded connections, a quiet log under attack.

- A connection must finish a request's headers within `header_timeout` seconds of opening (or of
  starting its next request), else it is closed: half-open connections (slowloris) cannot pile up
  until real robots' requests time out. Keep-alive idle connections close after uvicorn's
  `timeout_keep_alive`; the body has its own timeout in the step handler.
- Connections are capped below the process's file-descriptor limit (`RLIMIT_NOFILE`, raised to
  its hard limit where allowed): past the cap uvicorn answers 503 instead of failing accept().
- Errors the event loop reports (accept() out of file descriptors, a transport failing) are
  logged at most once per 10 s per kind, with a count of the rest.
"""

from __future__ import annotations

import asyncio
import logging
import resource
from dataclasses import dataclass
from typing import Any

import uvicorn
from uvicorn.protocols.http.h11_impl import H11Protocol

from service.logs import RateLimitedLog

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
    keep_alive: float = 5.0
    max_connections: int = 1024
    backlog: int = 2048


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


class _HeaderDeadlines:
    """Connections whose request headers are still arriving, swept a few times per timeout.

    One sweep timer for the whole server instead of a timer armed and cancelled per request: a
    keep-alive robot at 15 Hz starts a request every 67 ms, and two timer heap operations per
    request were a measurable share of the event loop."""

    def __init__(self, timeout: float) -> None:
        self.timeout = timeout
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
            c._expire()
        if self.pending:
            loop.call_later(self.period, self._sweep, loop)
        else:
            self._armed = False


def _make_protocol(header_timeout: float) -> type:
    deadlines = _HeaderDeadlines(header_timeout)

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
            super().connection_lost(exc)

        def on_message_begin(self) -> None:
            super().on_message_begin()
            deadlines.start(self, self.loop.time())

        def on_headers_complete(self) -> None:
            deadlines.done(self)
            super().on_headers_complete()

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


def serve(app: Any, settings: HttpSettings) -> None:
    """Run uvicorn on `app` until it is told to stop (SIGINT / SIGTERM)."""
    cap, warning = connection_cap(settings.max_connections)
    if warning:
        log.warning(warning)
    config = uvicorn.Config(
        app, host=settings.host, port=settings.port, log_level="warning", access_log=False,
        http=_make_protocol(settings.header_timeout), loop="auto",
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
