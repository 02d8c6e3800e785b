"""`POST /step` over HTTP: a plain ASGI handler in front of FastAPI, and the same checks for
the HTTP server's fast path.

A fleet's 15 Hz steps are the hot path. `StepRoute` refuses an oversized body from its
Content-Length before reading it, reads the body under a timeout, parses it (large bodies on a
worker thread, so one client's megabytes never hold up the others' steps), hands it to the
runtime's step engine and awaits the answer without blocking the event loop. Small steps on an
idle keep-alive connection skip ASGI altogether: `StepRoute.fast_route()` gives the HTTP server
(service/fronts/http_protocol.py) the same checks, parse and submit to run from its parser's
callbacks. Every refusal is the wire's one error body; an error is read, never raised, where a
raised one's traceback would make a reference cycle per refusal.
"""

from __future__ import annotations

import asyncio
import logging
import time
from collections.abc import Awaitable, Callable, MutableMapping
from concurrent.futures import Future
from typing import Any

import orjson

from service.engine.admission import OverloadedError
from service.engine.runner import Answer
from service.fronts.auth import bearer
from service.fronts.http_protocol import FastRoute, Reply
from service.fronts.runtime import Runtime
from service.ops.logs import RateLimitedLog
from service.wire.codec import default_deadline
from service.wire.errors import ProtocolError
from service.wire.names import EPISODE_HEADER, JSON_TYPE, MSGPACK_TYPE, ROUTE_STEP

log = logging.getLogger("skeptic.service")

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

INLINE_PARSE_BYTES = 64 * 1024
"""Bodies up to this size are parsed on the event loop (a camera step's msgpack body fits, and
parses quickly); larger ones on a worker thread."""


EPISODE_HEADER_KEY = EPISODE_HEADER.lower().encode()
"""How the header's name appears in ASGI's (lower-cased) headers."""


def asgi_headers(scope: Scope) -> dict[bytes, bytes]:
    return {k.lower(): v for k, v in scope.get("headers", ())}


async def _send(send: Send, status: int, body: bytes, content_type: str,
                extra: list[tuple[bytes, bytes]] | None = None) -> None:
    headers = [(b"content-type", content_type.encode()),
               (b"content-length", str(len(body)).encode()), *(extra or [])]
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


def _error_headers(e: ProtocolError) -> list[tuple[bytes, bytes]]:
    if e.status != 503:
        return []
    wait = getattr(e, "retry_after", 1.0)
    return [(b"retry-after", str(max(1, round(wait + 0.4999))).encode())]


def _error_body(e: ProtocolError) -> bytes:
    """The error body: strings and null only, so no finiteness walk (`encode_body`'s) is due;
    at overload every other step gets one."""
    return orjson.dumps(e.body())


async def send_error(send: Send, e: ProtocolError) -> None:
    await _send(send, e.status, _error_body(e), JSON_TYPE, _error_headers(e))


def error_reply(e: ProtocolError) -> Reply:
    return Reply(e.status, JSON_TYPE, _error_body(e), tuple(_error_headers(e)))


CLIENT_KEY = "skeptic_client"
"""Where the token guard leaves the request's client (the ASGI scope's state)."""


class StepRoute:
    """`POST /step` without FastAPI's per-request machinery (the token is checked here too)."""

    def __init__(self, runtime: Runtime) -> None:
        self.runtime = runtime
        self.log = RateLimitedLog(log)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        rt = self.runtime
        rt.metrics.http_asgi.inc()
        try:
            headers = asgi_headers(scope)
            client = self.authorize(headers)
            if client is not None:
                scope.setdefault("state", {})[CLIENT_KEY] = client
            answer = await self._step(headers, receive, client)
        except ProtocolError as e:
            rt.metrics.error(e.code)
            await send_error(send, e)
            return
        except Exception:  # the service never falls over on a request
            self.log("internal", "unhandled error on POST /step", exc_info=True)
            rt.metrics.error("internal")
            await send_error(send, ProtocolError(500, "internal",
                                                 "internal error; the episode was not changed"))
            return
        await _send(send, 200, answer.body, answer.content_type)
        rt.engine.delivered(answer)

    def authorize(self, headers: dict[bytes, bytes]) -> str | None:
        """The token's client (None without tokens), or the 401."""
        rt = self.runtime
        if rt.tokens is None:
            return None
        header = headers.get(b"authorization", b"")
        ok, client = rt.client_of(bearer(header) if header else b"")
        if not ok:
            raise ProtocolError(401, "unauthorized", "a valid bearer token is required")
        return client

    def refusal(self, body: bytes) -> OverloadedError | None:
        """The overload refusal of a default-deadline step, decided before its body is parsed
        (None: parse it and let admission decide). The body is searched for a deadline of its
        own only when the precheck refuses: the search reads the whole body."""
        engine = self.runtime.engine
        refusal = engine.precheck(count=False)
        if refusal is None or not default_deadline(body):
            return None
        self.runtime.metrics.refused("deadline")
        return refusal

    def submit(self, headers: dict[bytes, bytes], body: bytes, arrival: float,
               client: str | None, screened: bool = False) -> Future[Answer]:
        """Parse, validate and submit a read body (raises the ProtocolError refusing it)."""
        ctype = headers.get(b"content-type", b"").decode("latin-1") or None
        accept = headers.get(b"accept", b"").decode("latin-1")
        reply = MSGPACK_TYPE if MSGPACK_TYPE in accept else JSON_TYPE
        header = headers.get(EPISODE_HEADER_KEY)
        return self.runtime.submit(body, ctype, arrival=arrival, reply_type=reply, client=client,
                                   screened=screened,
                                   episode_header=None if header is None
                                   else header.decode("latin-1"))

    def start(self, headers: dict[bytes, bytes], body: bytes, arrival: float,
              client: str | None) -> Future[Answer]:
        """A read body to the engine: the refusal before parsing, then `submit` (inline: the
        caller decides where a large body is parsed)."""
        refusal = self.refusal(body)
        if refusal is not None:
            # the traceback keeps this frame: with the error still in one of its locals the
            # two would make a cycle (with the body in it) for every refusal, which only the
            # cyclic collector frees, in a pause of every thread (docs/results/fleet.md)
            try:
                raise refusal
            finally:
                del refusal
        return self.submit(headers, body, arrival, client)

    async def _step(self, headers: dict[bytes, bytes], receive: Receive,
                    client: str | None) -> Answer:
        arrival = time.perf_counter()
        limit = self.runtime.max_body_bytes
        declared = headers.get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > limit:
            raise ProtocolError(413, "too_large",
                                f"body of {int(declared)} bytes exceeds {limit}")
        body = await self._read(receive, limit)
        if len(body) <= INLINE_PARSE_BYTES:
            fut = self.start(headers, body, arrival, client)
        else:
            loop = asyncio.get_running_loop()
            fut = await loop.run_in_executor(
                None, lambda: self.start(headers, body, arrival, client))
        try:
            return await asyncio.wrap_future(fut)
        finally:
            del fut  # an error raised here holds this frame: without the future, no cycle

    # -- the fast path (service.fronts.http_protocol) -------------------------------------

    def fast_route(self) -> FastRoute:
        """Small steps answered from the HTTP parser's callbacks, with the checks above."""
        limit = min(INLINE_PARSE_BYTES, self.runtime.max_body_bytes)
        return FastRoute(ROUTE_STEP.encode(), limit, self._fast, self._finish, self._timed_out)

    def _fast(self, headers: dict[bytes, bytes], body: bytes,
              arrival: float) -> Reply | Callable[[], Reply | Future[Answer]]:
        """The screen, in the turn that read the request: the token and the overload precheck,
        answered at once; what passes is parsed and submitted later (the HTTP server's
        `Intake`, service/fronts/http_turns.py), so that the loop's next reads do not wait
        behind it."""
        rt = self.runtime
        rt.metrics.http_fast.inc()
        try:
            client = self.authorize(headers)
            refusal = rt.engine.precheck(hold=True, count=False)
        except Exception as e:
            return self._failed(e)
        if refusal is None:  # its place held (given back if it names a deadline of its own)
            return lambda: self._admit(headers, body, arrival, client, True)
        if not default_deadline(body):  # its own deadline decides, after the parse
            return lambda: self._admit(headers, body, arrival, client, False)
        rt.metrics.refused("deadline")
        return self._failed(refusal)  # not raised: no traceback, no cycle

    def _admit(self, headers: dict[bytes, bytes], body: bytes, arrival: float,
               client: str | None, held: bool) -> Reply | Future[Answer]:
        try:
            return self.submit(headers, body, arrival, client, screened=held)
        except Exception as e:
            return self._failed(e)

    def _finish(self, fut: Future[Answer]) -> Reply:
        # the error read, not raised: raised here, its traceback would hold this frame, which
        # holds the future, which holds the error (a cycle per error, for the collector)
        error = fut.exception()
        if error is not None:
            return self._failed(error)
        answer = fut.result()
        self.runtime.engine.delivered(answer)  # written next, in this turn
        return Reply(200, answer.content_type, answer.body)

    def _timed_out(self) -> Reply:
        return self._failed(self._body_timeout())

    def _body_timeout(self) -> ProtocolError:
        """The one 408 of both routes, fast and ASGI."""
        return ProtocolError(408, "body_timeout", "the body did not arrive within "
                             f"{self.runtime.config.http.body_timeout:g} s")

    def _failed(self, e: BaseException) -> Reply:
        if not isinstance(e, ProtocolError):
            self.log("internal", "unhandled error on POST /step", exc_info=e)
            e = ProtocolError(500, "internal", "internal error; the episode was not changed")
        self.runtime.metrics.error(e.code)
        return error_reply(e)

    async def _read(self, receive: Receive, limit: int) -> bytes:
        timeout = self.runtime.config.http.body_timeout
        chunks, size = [], 0
        try:
            async with asyncio.timeout(timeout):  # one timer per body (wait_for makes a Task)
                while True:
                    msg = await receive()
                    if msg["type"] == "http.disconnect":
                        raise ProtocolError(400, "disconnected", "the client went away mid-body")
                    chunk = msg.get("body", b"")
                    size += len(chunk)
                    if size > limit:
                        raise ProtocolError(413, "too_large", f"body exceeds {limit} bytes")
                    chunks.append(chunk)
                    if not msg.get("more_body", False):
                        return b"".join(chunks)
        except TimeoutError as e:
            raise self._body_timeout() from e
