"""The HTTP face of the service (FastAPI): POST /step, episodes, model, health and metrics.

`POST /step` is answered by a plain ASGI handler in front of FastAPI (`StepRoute`): a fleet's
15 Hz steps are the hot path, and the handler refuses an oversized body from its Content-Length
before reading it, reads the body under a timeout, parses it (large bodies on a worker thread, so
one client's megabytes never hold up the others' steps), hands it to the runtime's step engine
and awaits the answer without blocking the event loop. Small steps on an idle keep-alive
connection skip ASGI altogether: `StepRoute.fast_route()` gives the HTTP server the same checks,
parse and submit to run from its parser's callbacks (service.http_server, the fast path). The
same parser serves JSON and msgpack (and zenoh), and every refusal has the one error body of the
wire protocol. FastAPI still declares the route, so the OpenAPI document describes it. The
bearer-token check is plain ASGI too.
"""

from __future__ import annotations

import asyncio
import logging
import re
import time
from collections.abc import Awaitable, Callable, MutableMapping
from concurrent.futures import Future
from contextlib import asynccontextmanager
from typing import Any

import orjson
from fastapi import FastAPI, Header, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException

from service.auth import bearer
from service.engine.admission import OverloadedError
from service.engine.runner import Answer
from service.http_server import FastRoute, Reply
from service.ops.logs import RateLimitedLog
from service.ops.watchdog import Watchdog
from service.runtime import Runtime
from service.wire.codec import default_deadline
from service.wire.errors import ProtocolError
from service.wire.names import (
    EPISODE_HEADER,
    EPISODE_ID_PATTERN,
    HEALTH_PREFIX,
    JSON_TYPE,
    MSGPACK_TYPE,
    ROUTE_EPISODE,
    ROUTE_EPISODE_END,
    ROUTE_IMAGINATION,
    ROUTE_LIVE,
    ROUTE_METRICS,
    ROUTE_MODEL,
    ROUTE_READY,
    ROUTE_STEP,
    SECRET_HEADER,
)
from service.wire.openapi import complete
from service.wire.schema import EpisodeSummary, StepResponse

log = logging.getLogger("skeptic.service")

Scope = MutableMapping[str, Any]
Message = MutableMapping[str, Any]
Receive = Callable[[], Awaitable[Message]]
Send = Callable[[Message], Awaitable[None]]
ASGIApp = Callable[[Scope, Receive, Send], Awaitable[None]]

INLINE_PARSE_BYTES = 64 * 1024
"""Bodies up to this size are parsed on the event loop (a Franka msgpack step is ~25 KB and
parses in tens of microseconds); larger ones on a worker thread."""


EPISODE_HEADER_KEY = EPISODE_HEADER.lower().encode()
"""How the header's name appears in ASGI's (lower-cased) headers."""


def _headers(scope: Scope) -> dict[bytes, bytes]:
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


class TokenGuard:
    """Every route but /health/* needs `Authorization: Bearer <token>` when a token is set
    (compared in constant time)."""

    def __init__(self, app: ASGIApp, runtime: Runtime) -> None:
        self.app = app
        self.runtime = runtime

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        if self.runtime.tokens is None or scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        header = _headers(scope).get(b"authorization", b"")
        ok, client = self.runtime.client_of(bearer(header) if header else b"")
        scope.setdefault("state", {})[CLIENT_KEY] = client
        if not ok and not scope["path"].startswith(HEALTH_PREFIX):
            self.runtime.metrics.error("unauthorized")
            await send_error(send, ProtocolError(401, "unauthorized",
                                                 "a valid bearer token is required"))
            return
        await self.app(scope, receive, send)


def _is_step(scope: Scope) -> bool:
    return scope["type"] == "http" and scope["path"] == ROUTE_STEP and scope["method"] == "POST"


class ServiceApp(FastAPI):
    """FastAPI, except that `POST /step` is answered before FastAPI's middleware stack: a fleet's
    15 Hz steps are the hot path, and the stack's layers (error wrapper, body limit, telemetry,
    the token guard's scope copy) cost a tenth of the event loop's time per step."""

    step_route: StepRoute | None = None

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        route = self.step_route
        if route is not None and _is_step(scope):
            await route(scope, receive, send)
            return
        await super().__call__(scope, receive, send)


class StepRoute:
    """`POST /step` without FastAPI's per-request machinery (the token is checked here too)."""

    def __init__(self, runtime: Runtime) -> None:
        self.runtime = runtime
        self.log = RateLimitedLog(log)

    async def __call__(self, scope: Scope, receive: Receive, send: Send) -> None:
        rt = self.runtime
        rt.metrics.http_asgi.inc()
        try:
            headers = _headers(scope)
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
        own only when the precheck refuses: a 25 KB search costs 8 us."""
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

    # -- the fast path (service.http_server) ---------------------------------------------------

    def fast_route(self) -> FastRoute:
        """Small steps answered from the HTTP parser's callbacks, with the checks above."""
        limit = min(INLINE_PARSE_BYTES, self.runtime.max_body_bytes)
        return FastRoute(ROUTE_STEP.encode(), limit, self._fast, self._finish, self._timed_out)

    def _fast(self, headers: dict[bytes, bytes], body: bytes,
              arrival: float) -> Reply | Callable[[], Reply | Future[Answer]]:
        """The screen, in the turn that read the request: the token and the overload precheck,
        answered at once; what passes is parsed and submitted later (service.http_server's
        _Intake), so that the loop's next reads do not wait behind it."""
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
                             f"{self.runtime.config.body_timeout:g} s")

    def _failed(self, e: BaseException) -> Reply:
        if not isinstance(e, ProtocolError):
            self.log("internal", "unhandled error on POST /step", exc_info=e)
            e = ProtocolError(500, "internal", "internal error; the episode was not changed")
        self.runtime.metrics.error(e.code)
        return error_reply(e)

    async def _read(self, receive: Receive, limit: int) -> bytes:
        timeout = self.runtime.config.body_timeout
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


LAG_PERIOD = 0.005
"""How often the event loop's lag is sampled."""


async def _watch_loop_lag(runtime: Runtime) -> None:
    """How late a timer fires is how long a request's next callback waits on the event loop:
    the engine adds it to every step's predicted wait (a smoothed maximum: it rises at once and
    decays over about 20 samples), so admission also sees a saturated event loop."""
    loop = asyncio.get_running_loop()
    engine = runtime.engine
    while True:
        t0 = loop.time()
        await asyncio.sleep(LAG_PERIOD)
        late = max(loop.time() - t0 - LAG_PERIOD, 0.0)
        engine.front_lag = max(late, 0.95 * engine.front_lag + 0.05 * late)


def _error(status: int, code: str, message: str, field: str | None = None) -> JSONResponse:
    return JSONResponse({"error": {"code": code, "message": message, "field": field}}, status,
                        headers={"Retry-After": "1"} if status == 503 else None)


def create_app(runtime: Runtime, watchdog: Watchdog | None = None) -> FastAPI:
    """`watchdog`: while it sees this worker stalled, /health/ready answers 503, so an HTTP
    proxy's active health check takes the worker out of its ring (docker/haproxy)."""
    @asynccontextmanager
    async def lifespan(app: FastAPI):
        if not runtime.ready:
            runtime.warm_up()
        lag = asyncio.create_task(_watch_loop_lag(runtime))
        yield
        lag.cancel()
        runtime.close()

    app = ServiceApp(
        title="Skeptic safety filter",
        version="0.1.0",
        description="Latent safety filter with ACI-calibrated pessimism (docs/design.md).",
        lifespan=lifespan,
    )
    app.state.runtime = runtime
    app.step_route = StepRoute(runtime)
    app.add_middleware(TokenGuard, runtime=runtime)

    @app.exception_handler(ProtocolError)
    async def protocol_error(request: Request, exc: ProtocolError) -> JSONResponse:
        runtime.metrics.error(exc.code)
        return _error(exc.status, exc.code, exc.message, exc.field)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, "http_error")
        r = _error(exc.status_code, code, str(exc.detail))
        r.headers.update(exc.headers or {})  # 405 names the allowed methods (Allow)
        return r

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        err = exc.errors()[0] if exc.errors() else {}
        loc = ".".join(str(p) for p in err.get("loc", ()))
        return _error(422, "invalid_request", str(err.get("msg", "invalid")), loc or None)

    @app.post(ROUTE_STEP, response_model=StepResponse)
    async def step(request: Request) -> Response:  # answered by StepRoute; declared for OpenAPI
        raise ProtocolError(500, "internal", "POST /step is served in front of this route")

    secret_header = Header(None, alias=SECRET_HEADER,
                           description="the episode_secret of the episode's first step, if any")

    @app.get(ROUTE_EPISODE)
    async def get_episode(request: Request, episode_id: str,
                          secret: str | None = secret_header) -> dict[str, Any]:
        _check_id(episode_id)
        return runtime.store.get(episode_id, secret, _client(request))

    @app.get(ROUTE_IMAGINATION)
    async def imagination(request: Request, episode_id: str,
                          secret: str | None = secret_header) -> dict[str, Any]:
        """The last step's nominal and worst-case imaginations, decoded (base64 uint8 images)."""
        _check_id(episode_id)
        return runtime.store.imagination(episode_id, secret, _client(request))

    @app.post(ROUTE_EPISODE_END, response_model=EpisodeSummary)
    async def end_episode(request: Request, episode_id: str,
                          secret: str | None = secret_header) -> dict[str, Any]:
        _check_id(episode_id)
        return runtime.store.end(episode_id, secret, _client(request))

    @app.get(ROUTE_MODEL)
    async def model() -> dict[str, Any]:
        return runtime.model_info()

    @app.get(ROUTE_LIVE)
    async def live() -> dict[str, str]:
        return {"status": "live"}

    @app.get(ROUTE_READY)
    async def ready(request: Request) -> Response:
        """Ready or not; the bundle and the live episode count only to an authorised caller
        (anyone, when the service has no token)."""
        ok, why = runtime.health()
        if ok and watchdog is not None and watchdog.stalled:
            ok, why = False, f"stalled ({watchdog.reason}): withdrawn until it progresses again"
        if not ok:
            return _error(503, "not_ready", why)
        if runtime.tokens is not None and _client(request) is None:
            return JSONResponse({"status": "ready"})
        return JSONResponse({"status": "ready", "bundle": runtime.bundle.name,
                             "episodes": len(runtime.store)})

    @app.get(ROUTE_METRICS)
    async def metrics() -> Response:
        return Response(runtime.metrics.render(), media_type="text/plain; version=0.0.4")

    original_openapi = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            app.openapi_schema = complete(original_openapi(), runtime.bundle.manifest,
                                          list(runtime.filter.available()),
                                          token=runtime.tokens is not None,
                                          max_obs_age=runtime.filter.settings.max_obs_age)
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    return app


CLIENT_KEY = "skeptic_client"
"""Where the token guard leaves the request's client (the ASGI scope's state)."""


def _client(request: Request) -> str | None:
    return getattr(request.state, CLIENT_KEY, None)


def _check_id(episode_id: str) -> None:
    if not re.fullmatch(EPISODE_ID_PATTERN, episode_id):
        raise ProtocolError(422, "invalid_episode_id", "ids are 1 to 64 of [A-Za-z0-9_.-]", "id")
