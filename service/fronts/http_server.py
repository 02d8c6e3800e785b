"""uvicorn, hardened for a fleet: header timeouts, bounded connections, a quiet log under attack.

- A connection must finish a request's headers within `header_timeout` seconds of opening (or of
  starting its next request), else it is closed: half-open connections (slowloris) cannot pile up
  until real robots' requests time out. Keep-alive idle connections close after uvicorn's
  `timeout_keep_alive`; the body has its own timeout in the step handler.
- Connections are capped below the process's file-descriptor limit (`RLIMIT_NOFILE`, raised to
  its hard limit where allowed): past the cap uvicorn answers 503 instead of failing accept().
- Errors the event loop reports (accept() out of file descriptors, a transport failing) are
  logged at most once per 10 s per kind, with a count of the rest.
- The fast path for `POST /step` (service/fronts/http_protocol.py, the protocol these run with).
"""

from __future__ import annotations

import asyncio
import logging
import resource
from typing import Any

import uvicorn

from service.fronts.http_protocol import FastRoute, make_protocol
from service.fronts.settings import HttpSettings
from service.ops.logs import RateLimitedLog

log = logging.getLogger("skeptic.http")

FD_RESERVE = 64
"""Descriptors kept for everything but client connections: bundle files, the audit log, zenoh,
the event loop's own."""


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


def serve(app: Any, settings: HttpSettings, connections: int,
          fast: FastRoute | None = None) -> None:
    """Run uvicorn on `app` until it is told to stop (SIGINT / SIGTERM); `connections`: wanted
    at most (`ServiceSettings.connections`); `fast`: a route answered from the parser's
    callbacks (the module's docstring)."""
    cap, warning = connection_cap(connections)
    if warning:
        log.warning(warning)
    config = uvicorn.Config(
        app, host=settings.host, port=settings.port, log_level="warning", access_log=False,
        http=make_protocol(settings.header_timeout, fast, settings.body_timeout,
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
