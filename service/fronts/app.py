"""The HTTP face of the service (FastAPI): episodes, model, health and metrics, and the OpenAPI
document of every route.

`POST /step` is answered in front of FastAPI (`ServiceApp`, service/fronts/step_route.py): the
middleware stack's layers cost the hot path more than they give it. FastAPI still declares the
route, so the OpenAPI document describes it. The bearer-token check is plain ASGI too, and every
refusal has the one error body of the wire protocol.
"""

from __future__ import annotations

import asyncio
import re
from contextlib import asynccontextmanager
from typing import Any

from fastapi import FastAPI, Header, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException

from service.fronts.runtime import Runtime
from service.fronts.step_route import (
    CLIENT_KEY,
    ASGIApp,
    Receive,
    Scope,
    Send,
    StepRoute,
    asgi_headers,
    send_error,
)
from service.ops.watchdog import Watchdog
from service.wire.errors import ProtocolError
from service.wire.names import (
    EPISODE_ID_PATTERN,
    HEALTH_PREFIX,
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
        front = self.runtime.front
        client, refused = front.authorize(asgi_headers(scope).get(b"authorization", b""))
        scope.setdefault("state", {})[CLIENT_KEY] = client
        if refused is not None and not scope["path"].startswith(HEALTH_PREFIX):
            await send_error(send, front.refused(refused))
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


def _client(request: Request) -> str | None:
    return getattr(request.state, CLIENT_KEY, None)


def _check_id(episode_id: str) -> None:
    if not re.fullmatch(EPISODE_ID_PATTERN, episode_id):
        raise ProtocolError(422, "invalid_episode_id", "ids are 1 to 64 of [A-Za-z0-9_.-]", "id")
