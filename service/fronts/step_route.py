"""`POST /step` over HTTP: a plain ASGI handler in front of FastAPI, and the HTTP server's fast
path; both only move bytes, the step itself goes through the runtime's one way in
(service/fronts/step_front.py: the screen, the parse, the submit and every refusal's words).

A fleet's 15 Hz steps are the hot path. `StepRoute` checks the token and the Content-Length
before it reads a body, reads it under a timeout, screens it, parses it (large bodies on a
worker thread, so one client's megabytes never hold up the others' steps) and awaits the
answer without blocking the event loop. Small steps on an idle keep-alive connection skip ASGI
altogether: `StepRoute.fast_route()` gives the HTTP server (service/fronts/http_protocol.py) the
same front to run from its parser's callbacks. An error is read, never raised, where a raised
one's traceback would make a reference cycle per refusal.
"""

from __future__ import annotations

import asyncio
import time
from collections.abc import Awaitable, Callable, MutableMapping
from concurrent.futures import Future
from typing import Any

from service.engine.runner import Answer
from service.fronts.http_protocol import FastRoute, Reply
from service.fronts.runtime import Runtime
from service.fronts.step_front import (
    Admitted,
    body_timeout,
    disconnected,
    refusal_json,
    retry_after,
)
from service.wire.errors import ProtocolError, too_large
from service.wire.names import EPISODE_HEADER, JSON_TYPE, MSGPACK_TYPE, ROUTE_STEP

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
                extra: tuple[tuple[bytes, bytes], ...] = ()) -> None:
    headers = [(b"content-type", content_type.encode()),
               (b"content-length", str(len(body)).encode()), *extra]
    await send({"type": "http.response.start", "status": status, "headers": headers})
    await send({"type": "http.response.body", "body": body})


def _error_headers(e: ProtocolError) -> tuple[tuple[bytes, bytes], ...]:
    wait = retry_after(e)
    return () if wait is None else ((b"retry-after", str(wait).encode()),)


async def send_error(send: Send, e: ProtocolError) -> None:
    await _send(send, e.status, refusal_json(e), JSON_TYPE, _error_headers(e))


def error_reply(e: ProtocolError) -> Reply:
    return Reply(e.status, JSON_TYPE, refusal_json(e), _error_headers(e))


def _media(headers: dict[bytes, bytes]) -> tuple[str | None, str, str | None]:
    """The step's content type, the answer's (msgpack if accepted) and its X-Episode-Id."""
    ctype = headers.get(b"content-type", b"").decode("latin-1") or None
    reply = MSGPACK_TYPE if MSGPACK_TYPE in headers.get(b"accept", b"").decode("latin-1") \
        else JSON_TYPE
    header = headers.get(EPISODE_HEADER_KEY)
    return ctype, reply, None if header is None else header.decode("latin-1")


CLIENT_KEY = "skeptic_client"
"""Where the token guard leaves the request's client (the ASGI scope's state)."""


class StepRoute:
    """`POST /step` without FastAPI's per-request machinery (the token is checked here too)."""

    def __init__(self, runtime: Runtime) -> None:
        self.runtime = runtime
        self.front = runtime.front

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        rt = self.runtime
        rt.metrics.http_asgi.inc()
        try:
            answer = await self._step(scope, receive)
        except Exception as e:  # the service never falls over on a request
            await send_error(send, self.front.refused(e, "POST /step"))
            return
        await _send(send, 200, answer.body, answer.content_type)
        rt.engine.delivered(answer)

    async def _step(self, scope: Scope, receive: Receive) -> Answer:
        """The front's screen in two parts around reading the body: the token and the declared
        size first, then admission; a refusal is raised here (one per request, off the fast
        path), an answer awaited."""
        arrival = time.perf_counter()
        front = self.front
        headers = asgi_headers(scope)
        client, refused = front.authorize(headers.get(b"authorization", b""))
        if client is not None:
            scope.setdefault("state", {})[CLIENT_KEY] = client
        declared = headers.get(b"content-length")
        if refused is None and declared is not None and declared.isdigit():
            refused = front.oversized(int(declared))
        if refused is not None:
            raise refused
        body = await self._read(receive, front.max_body_bytes)
        admitted = front.admit(client, body, arrival)
        if not isinstance(admitted, Admitted):
            raise admitted
        ctype, reply, header = _media(headers)
        if len(body) <= INLINE_PARSE_BYTES:
            out = front.submit(admitted, body, ctype, reply_type=reply, episode_header=header)
        else:
            out = await asyncio.get_running_loop().run_in_executor(None, lambda: front.submit(
                admitted, body, ctype, reply_type=reply, episode_header=header))
        if not isinstance(out, Future):
            raise out
        try:
            return await asyncio.wrap_future(out)
        finally:
            del out  # an error raised here holds this frame: without the future, no cycle

    # -- the fast path (service.fronts.http_protocol) -------------------------------------

    def fast_route(self) -> FastRoute:
        """Small steps answered from the HTTP parser's callbacks, by the same front."""
        limit = min(INLINE_PARSE_BYTES, self.front.max_body_bytes)
        return FastRoute(ROUTE_STEP.encode(), limit, self._fast, self._finish, self._timed_out)

    def _fast(self, headers: dict[bytes, bytes], body: bytes,
              arrival: float) -> Reply | Callable[[], Reply | Future[Answer]]:
        """The screen, in the turn that read the request, answered at once if it refuses; what
        passes is parsed and submitted later (the HTTP server's `Intake`,
        service/fronts/http_turns.py), so that the loop's next reads do not wait behind it."""
        self.runtime.metrics.http_fast.inc()
        try:
            admitted = self.front.screen(headers.get(b"authorization", b""), body, arrival)
        except Exception as e:  # none may raise (FastRoute)
            return self._failed(e)
        if isinstance(admitted, Admitted):
            return lambda: self._admit(headers, body, admitted)
        return self._failed(admitted)  # not raised: no traceback, no cycle

    def _admit(self, headers: dict[bytes, bytes], body: bytes,
               admitted: Admitted) -> Reply | Future[Answer]:
        ctype, reply, header = _media(headers)
        out = self.front.submit(admitted, body, ctype, reply_type=reply, episode_header=header)
        return out if isinstance(out, Future) else self._failed(out)

    def _finish(self, fut: Future[Answer]) -> Reply:
        answer = self.front.finish(fut)
        if not isinstance(answer, Answer):
            return self._failed(answer)
        self.runtime.engine.delivered(answer)  # written next, in this turn
        return Reply(200, answer.content_type, answer.body)

    def _timed_out(self) -> Reply:
        return self._failed(body_timeout(self.runtime.config.http.body_timeout))

    def _failed(self, e: BaseException) -> Reply:
        return error_reply(self.front.refused(e, "POST /step"))

    async def _read(self, receive: Receive, limit: int) -> bytes:
        timeout = self.runtime.config.http.body_timeout
        chunks, size = [], 0
        try:
            async with asyncio.timeout(timeout):  # one timer per body (wait_for makes a Task)
                while True:
                    msg = await receive()
                    if msg["type"] == "http.disconnect":
                        raise disconnected()
                    chunk = msg.get("body", b"")
                    size += len(chunk)
                    if size > limit:
                        raise too_large(limit)
                    chunks.append(chunk)
                    if not msg.get("more_body", False):
                        return b"".join(chunks)
        except TimeoutError as e:
            raise body_timeout(timeout) from e
