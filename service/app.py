"""The HTTP face of the service (FastAPI): POST /step, episodes, model, health and metrics.

The step body is read and parsed by hand rather than by FastAPI's model binding, so that the
same parser serves JSON and msgpack (and zenoh), oversized bodies are cut off while streaming, and
every refusal has the one error body of docs/design.md. The step handler is `async` and runs
the filter inline: the work is a few milliseconds of CPU under one lock, and a thread-pool hop
would cost more than it frees.
"""

from __future__ import annotations

import hmac
import logging
import re
import time
from contextlib import asynccontextmanager
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse, Response
from starlette.exceptions import HTTPException as StarletteHTTPException

from service.audit import AuditLog
from service.bundle import Bundle, BundleError, SessionOptions
from service.episodes import EpisodeStore, StoreConfig
from service.filters import FilterSettings, NonFiniteOutputError, SafetyFilter
from service.latent import LatentModel
from service.metrics import Metrics
from service.protocol import (
    EPISODE_ID_PATTERN,
    MAX_BODY_BYTES,
    MSGPACK_TYPE,
    EpisodeSummary,
    ProtocolError,
    StepRequest,
    StepResponse,
    encode_body,
    parse_step_request,
)
from service.validation import check_step

log = logging.getLogger("skeptic.service")


@dataclass(frozen=True)
class ServiceConfig:
    """Everything `python -m service` configures; defaults are the safe ones."""

    bundle: Path = Path("exported_models/toy")
    host: str = "127.0.0.1"
    port: int = 8000
    log_dir: Path | None = None
    filter: str | None = None
    """Default filter for new episodes; None takes the bundle's default."""
    token_file: Path | None = None
    ttl_seconds: float = 600.0
    max_episodes: int = 256
    delta: float | None = None
    pgd_steps: int | None = None
    pgd_restarts: int | None = None
    warm_start: bool | None = None
    """PGD warm start; None takes the bundle's default."""
    seed: int = 0
    start_radius: float | None = None
    """Radius before ACI's quantile is finite (None: q_max, as docs/design.md says)."""
    intra_op_threads: int = 1
    fsync: bool = False
    http: bool = True
    """Serve HTTP (uvicorn); off with --no-http for a zenoh-only service."""
    zenoh_listen: tuple[str, ...] = ()
    zenoh_connect: tuple[str, ...] = ()
    zenoh_mode: str = "peer"
    zenoh_multicast: bool = False
    robot: str = "robot"
    """The zenoh key space is skeptic/<robot>/..."""
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def zenoh(self) -> bool:
        """Whether a zenoh endpoint runs beside (or instead of) HTTP."""
        return bool(self.zenoh_listen or self.zenoh_connect or self.zenoh_multicast)


class Runtime:
    """The loaded bundle, the filter and the episode store: what HTTP and zenoh both serve."""

    def __init__(self, config: ServiceConfig) -> None:
        self.config = config
        self.bundle = Bundle.load(
            config.bundle, SessionOptions(intra_op_threads=config.intra_op_threads)
        )
        m = self.bundle.manifest
        settings = FilterSettings.from_defaults(
            m.filter,
            delta=config.delta,
            pgd_steps=config.pgd_steps,
            pgd_restarts=config.pgd_restarts,
            warm_start=config.warm_start,
            seed=config.seed,
            start_radius=config.start_radius,
        )
        self.filter = SafetyFilter(LatentModel(self.bundle), settings)
        default = config.filter or m.filter.default_filter
        if default not in self.filter.available():
            raise BundleError(f"filter {default!r} needs networks bundle {m.name} does not have; "
                              f"available: {', '.join(self.filter.available())}")
        self.metrics = Metrics()
        self.audit = AuditLog(config.log_dir, fsync=config.fsync) if config.log_dir else None
        self.store = EpisodeStore(
            self.filter,
            bundle_name=m.name,
            bundle_version=m.version,
            config=StoreConfig(
                default_filter=config.filter or m.filter.default_filter,
                ttl_seconds=config.ttl_seconds,
                max_episodes=config.max_episodes,
            ),
            audit=self.audit,
            metrics=self.metrics,
        )
        self.token = _read_token(config.token_file) if config.token_file else None
        self.ready = False

    def warm_up(self) -> None:
        """One throwaway step per filter on a neutral observation, outside the store."""
        m = self.bundle.manifest
        obs = {}
        for o in m.observation:
            lo = 0.0 if o.low is None else o.low
            hi = lo if o.high is None else o.high
            fill = min(max(0.0, lo), hi)
            dtype = np.uint8 if o.dtype == "uint8" else np.float32
            obs[o.name] = np.full(o.shape, fill, dtype=dtype)
        a = ((np.asarray(m.action.low) + np.asarray(m.action.high)) / 2).astype(np.float32)
        a = a.reshape(m.action.shape)
        for mode in self.filter.available()[1:]:
            _, state = self.filter.step(None, obs, a, mode, anchor=True)
            self.filter.step(state, obs, a, mode, anchor=False)
        self.ready = True

    def step(self, body: bytes, content_type: str | None) -> dict[str, Any]:
        t0 = time.perf_counter()
        req = parse_step_request(body, content_type)
        checked = check_step(req, self.bundle.manifest)
        try:
            return self.store.step(req, checked, started=t0)
        except NonFiniteOutputError as e:
            raise ProtocolError(422, "non_finite_model_output", str(e), "observation") from e

    def model_info(self) -> dict[str, Any]:
        m = self.bundle.manifest
        return {
            "name": m.name,
            "version": m.version,
            "created": m.created,
            "git_revision": m.git_revision,
            "observation": {
                o.name: {"shape": o.shape, "dtype": o.dtype, "low": o.low, "high": o.high}
                for o in m.observation
            },
            "action": {"shape": m.action.shape, "low": m.action.low, "high": m.action.high},
            "latent": m.latent.model_dump(),
            "filter_defaults": m.filter.model_dump(),
            "default_filter": self.store.config.default_filter,
            "filters": list(self.filter.available()),
            "effective": {
                "delta": self.filter.settings.delta,
                "pgd_steps": self.filter.settings.pgd.steps,
                "pgd_restarts": self.filter.settings.pgd.restarts,
                "warm_start": self.filter.settings.pgd.warm_start,
                "start_radius": self.filter.settings.start_radius,
            },
            "networks": sorted(m.networks),
            "calibration": m.calibration.model_dump(),
            "training": m.training.model_dump(),
        }


def _read_token(path: Path) -> str:
    token = Path(path).read_text().strip()
    if not token:
        raise ValueError(f"token file {path} is empty")
    return token


def _error(status: int, code: str, message: str, field: str | None = None) -> JSONResponse:
    return JSONResponse({"error": {"code": code, "message": message, "field": field}}, status)


def _reply(data: Any, request: Request) -> Response:
    if MSGPACK_TYPE in request.headers.get("accept", ""):
        return Response(encode_body(data, MSGPACK_TYPE), media_type=MSGPACK_TYPE)
    return Response(encode_body(data), media_type="application/json")


async def _read_limited(request: Request) -> bytes:
    declared = request.headers.get("content-length")
    if declared is not None and declared.isdigit() and int(declared) > MAX_BODY_BYTES:
        raise ProtocolError(413, "too_large", f"body of {declared} bytes exceeds {MAX_BODY_BYTES}")
    chunks, size = [], 0
    async for chunk in request.stream():
        size += len(chunk)
        if size > MAX_BODY_BYTES:
            raise ProtocolError(413, "too_large", f"body exceeds {MAX_BODY_BYTES} bytes")
        chunks.append(chunk)
    return b"".join(chunks)


def create_app(runtime: Runtime) -> FastAPI:
    @asynccontextmanager
    async def lifespan(app: FastAPI):
        if not runtime.ready:
            runtime.warm_up()
        yield
        if runtime.audit is not None:
            runtime.audit.close_all()

    app = FastAPI(
        title="Skeptic safety filter",
        version="0.1.0",
        description="Latent safety filter with ACI-calibrated pessimism (DESIGN.md sections 2, 4).",
        lifespan=lifespan,
    )
    app.state.runtime = runtime

    @app.middleware("http")
    async def auth(request: Request, call_next):
        if runtime.token is not None and not request.url.path.startswith("/health/"):
            header = request.headers.get("authorization", "")
            given = header[7:] if header.lower().startswith("bearer ") else ""
            if not hmac.compare_digest(given.encode(), runtime.token.encode()):
                runtime.metrics.errors.labels("unauthorized").inc()
                return _error(401, "unauthorized", "a valid bearer token is required")
        try:
            return await call_next(request)
        except Exception:  # the service never falls over on a request
            log.exception("unhandled error on %s", request.url.path)
            runtime.metrics.errors.labels("internal").inc()
            return _error(500, "internal", "internal error; the episode was not changed")

    @app.exception_handler(ProtocolError)
    async def protocol_error(request: Request, exc: ProtocolError) -> JSONResponse:
        runtime.metrics.errors.labels(exc.code).inc()
        return JSONResponse(exc.body(), exc.status)

    @app.exception_handler(StarletteHTTPException)
    async def http_error(request: Request, exc: StarletteHTTPException) -> JSONResponse:
        code = {404: "not_found", 405: "method_not_allowed"}.get(exc.status_code, "http_error")
        return _error(exc.status_code, code, str(exc.detail))

    @app.exception_handler(RequestValidationError)
    async def validation_error(request: Request, exc: RequestValidationError) -> JSONResponse:
        err = exc.errors()[0] if exc.errors() else {}
        loc = ".".join(str(p) for p in err.get("loc", ()))
        return _error(422, "invalid_request", str(err.get("msg", "invalid")), loc or None)

    step_schema = {
        "requestBody": {
            "required": True,
            "content": {
                "application/json": {"schema": {"$ref": "#/components/schemas/StepRequest"}},
                MSGPACK_TYPE: {"schema": {"$ref": "#/components/schemas/StepRequest"}},
            },
        }
    }

    @app.post("/step", response_model=StepResponse, openapi_extra=step_schema)
    async def step(request: Request) -> Response:
        body = await _read_limited(request)
        return _reply(runtime.step(body, request.headers.get("content-type")), request)

    @app.get("/episodes/{episode_id}")
    async def get_episode(episode_id: str) -> dict[str, Any]:
        _check_id(episode_id)
        return runtime.store.get(episode_id)

    @app.get("/episodes/{episode_id}/imagination")
    async def imagination(episode_id: str) -> dict[str, Any]:
        """The last step's nominal and worst-case imaginations, decoded (base64 uint8 images)."""
        _check_id(episode_id)
        return runtime.store.imagination(episode_id)

    @app.post("/episodes/{episode_id}/end", response_model=EpisodeSummary)
    async def end_episode(episode_id: str) -> dict[str, Any]:
        _check_id(episode_id)
        return runtime.store.end(episode_id)

    @app.get("/model")
    async def model() -> dict[str, Any]:
        return runtime.model_info()

    @app.get("/health/live")
    async def live() -> dict[str, str]:
        return {"status": "live"}

    @app.get("/health/ready")
    async def ready() -> Response:
        if not runtime.ready:
            return _error(503, "not_ready", "warm-up has not finished")
        return JSONResponse({"status": "ready", "bundle": runtime.bundle.name,
                             "episodes": len(runtime.store)})

    @app.get("/metrics")
    async def metrics() -> Response:
        return Response(runtime.metrics.render(), media_type="text/plain; version=0.0.4")

    original_openapi = app.openapi

    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            schema = original_openapi()
            defs = StepRequest.model_json_schema(ref_template="#/components/schemas/{model}")
            comps = schema.setdefault("components", {}).setdefault("schemas", {})
            comps.update(defs.pop("$defs", {}))
            comps["StepRequest"] = defs
            app.openapi_schema = schema
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    return app


def _check_id(episode_id: str) -> None:
    if not re.fullmatch(EPISODE_ID_PATTERN, episode_id):
        raise ProtocolError(422, "invalid_episode_id", "ids are 1 to 64 of [A-Za-z0-9_.-]", "id")
