"""The runtime both fronts serve: the verified bundle, the filter, the episodes and the engine.

`service.fronts.app` (HTTP) and `service.fronts.zenoh_endpoint` build on one `Runtime`, so an
episode can step over either transport and every step goes through the one step engine. It is
the fronts' shared part (it parses and checks a step's body, checks a token, answers /model and
/health), so it lives with them: the engine below it knows nothing of bodies or tokens.
"""

from __future__ import annotations

import logging
import math
import time
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from service.bundle.loader import Bundle, SessionOptions
from service.bundle.manifest import BundleError, Manifest
from service.bundle.quality import explain
from service.core.filters import SafetyFilter
from service.core.latent import LatentModel
from service.core.settings import FilterSettings
from service.core.state import StepInput
from service.engine.audit import DEFAULT_SEGMENT_BYTES, AuditLog
from service.engine.config import EngineConfig
from service.engine.episodes import EpisodeStore, StoreConfig
from service.engine.runner import Answer
from service.engine.scheduler import StepEngine
from service.fronts.auth import Tokens
from service.ops.collector import YOUNG_THRESHOLD
from service.ops.metrics import Metrics
from service.wire.errors import ProtocolError
from service.wire.names import EPISODE_HEADER, JSON_TYPE
from service.wire.quick_step import QuickStep
from service.wire.schema import MAX_OBS_AGE, parse_step_request
from service.wire.validation import StepChecker

log = logging.getLogger("skeptic.service")

DEFAULT_ACI_WINDOW = 1024
"""Scores ACI keeps per episode when the bundle keeps all (`window: null`). Any window keeps the
coverage bound (it holds for any sequence of quantiles); 1,024 is 68 s at 15 Hz, longer than every
recorded and simulated episode of the shipped bundles (at most a few hundred steps), so their
decisions are those of the unbounded window, while a robot stepping for hours costs a fixed
~40 KB and a fixed step time."""


@dataclass(frozen=True)
class ServiceConfig:
    """Everything `python -m service` configures; defaults are the safe ones."""

    bundle: Path = Path("exported_models/toy")
    trusted_key: Path | None = None
    """Public key (PEM) the bundle's signature must verify against; None loads it unverified."""
    allow_weak_bundle: bool = False
    """Serve a bundle whose held-out quality verdict is weak (refused otherwise); every answer,
    GET /model and /metrics then say that it is weak."""
    host: str = "127.0.0.1"
    port: int = 8000
    log_dir: Path | None = None
    filter: str | None = None
    """Default filter for new episodes; None takes the bundle's default."""
    token_file: Path | None = None
    ttl_seconds: float = 600.0
    max_episodes: int = 256
    max_episodes_per_client: int | None = None
    """Live episodes one token's client may hold; None: all of them with one client, three
    quarters with several, so that no client takes every slot."""
    delta: float | None = None
    pgd_steps: int | None = None
    pgd_restarts: int | None = None
    warm_start: bool | None = None
    """PGD warm start; None takes the bundle's default."""
    seed: int = 0
    start_radius: float | None = None
    """Radius before ACI's quantile is finite (None: q_max, as the design says)."""
    aci_window: int = DEFAULT_ACI_WINDOW
    max_obs_age: int = MAX_OBS_AGE
    """The oldest observation (steps) a request may declare with `obs_age`."""
    error_steps: int = 1
    """k of the prediction error fed to ACI (1: the paper's e_t; k >= 2 needs the bundle's
    calibrated k_step_q_max[k])."""
    intra_op_threads: int = 1
    encoder_threads: int = 2
    """The encoder is most of a batched step and gains from a second core; the small networks
    do not."""
    linger_ms: float = EngineConfig.linger_ms
    """Under load, how long a batch may wait for more steps (service.engine.config.EngineConfig)."""
    slack_ms: float = EngineConfig.slack_ms
    """Of each deadline, what admission keeps for what its prediction misses (EngineConfig)."""
    cost_quantile: float = EngineConfig.cost_quantile
    """Admission bounds batch times at this quantile of the recent ones (EngineConfig)."""
    late_target: float = EngineConfig.late_target
    late_cap_ms: float = EngineConfig.late_cap_ms
    late_quiet_s: float = EngineConfig.late_quiet_s
    """The share of admitted steps admission lets be answered late (LateGuard); 0: off."""
    fsync: bool = False
    audit_segment_bytes: int = DEFAULT_SEGMENT_BYTES
    max_batch: int = 64
    deadline_ms: float = 1000.0 / 15.0
    max_body_bytes: int | None = None
    """None: what the bundle's largest possible request needs (`body_limit`)."""
    header_timeout: float = 10.0
    body_timeout: float = 10.0
    keep_alive: float = 5.0
    """Seconds an idle keep-alive connection stays open after its last answer (whole seconds,
    at least 1: uvicorn's)."""
    max_connections: int = 320
    http: bool = True
    """Serve HTTP (uvicorn); off with --no-http for a zenoh-only service."""
    fast_path: bool = True
    """Small POST /step requests answered from the HTTP parser's callbacks
    (service.fronts.http_protocol)."""
    answers_per_turn: int = 4
    """Fast-path answers written per turn of the event loop (service.fronts.http_turns.Outbox)."""
    parse_ms_per_turn: float = 1.0
    """Milliseconds a turn of the event loop parsing fast-path steps (Intake)."""
    gc_freeze: bool = True
    """Freeze what start-up built out of the garbage collector's scans (service.ops.collector)."""
    gc_young_threshold: int = YOUNG_THRESHOLD
    """Net new containers between young collections (service.ops.collector; 0: CPython's 700)."""
    zenoh_listen: tuple[str, ...] = ()
    zenoh_connect: tuple[str, ...] = ()
    zenoh_mode: str = "peer"
    zenoh_multicast: bool = False
    robot: str = "robot"
    """The zenoh key space is skeptic/<robot>/...; '*' serves every robot's."""
    fleet: str | None = None
    """Join this zenoh fleet: serve the shards this worker owns (service.fronts.fleet)."""
    fleet_worker: str | None = None
    """This worker's name in the fleet and in every answer's `owner` (None: its zenoh
    session id in a fleet, else HOST:PORT)."""
    zenoh_lease_ms: int = 1000
    """zenoh's lease: how long the router waits on a silent session before it drops it and
    its tokens (service.fronts.zenoh_session.ZenohSettings.lease_ms)."""
    fleet_settle: float = 0.15
    """Seconds a fresh shard claim stands unchallenged before it is served
    (service.fronts.fleet)."""
    stall_timeout: float = 0.3
    """Seconds without progress, work waiting, before the watchdog withdraws the worker."""
    rejoin_after: float = 2.0
    """Seconds of progress after a stall before the worker serves again (service.ops.watchdog)."""
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def zenoh(self) -> bool:
        """Whether a zenoh endpoint runs beside (or instead of) HTTP."""
        return bool(self.zenoh_listen or self.zenoh_connect or self.zenoh_multicast)


def body_limit(manifest: Manifest) -> int:
    """The largest body a valid step of this bundle can need: every observation and both actions
    as JSON lists of numbers of up to 24 characters each, plus 64 KiB of the rest. A larger body
    is refused from its Content-Length before it is read, so no client makes the service parse
    megabytes."""
    elements = sum(math.prod(o.shape) for o in manifest.observation)
    elements += 2 * math.prod(manifest.action.shape)
    return 64 * 1024 + 24 * elements


class Runtime:
    """The loaded bundle, the filter, the episode store and the step engine."""

    def __init__(self, config: ServiceConfig) -> None:
        self.config = config
        self.bundle = Bundle.load(
            config.bundle,
            SessionOptions(intra_op_threads=config.intra_op_threads,
                           role_threads={"encoder": config.encoder_threads}),
            trusted_key=config.trusted_key,
        )
        m = self.bundle.manifest
        self.quality = m.quality_verdict
        if self.quality == "weak" and not config.allow_weak_bundle:
            raise BundleError(explain(m.name, m.quality) + ". Refit it (python -m training fit "
                              "prints what fell short), or start the service with "
                              "--allow-weak-bundle to serve it knowingly")
        if self.quality != "usable":
            log.warning("%s%s", explain(m.name, m.quality),
                        "; served because of --allow-weak-bundle" if self.quality == "weak"
                        else "")
        if not self.bundle.verified:
            log.warning("bundle %s %s (digest %s) is unverified: no --trusted-key", m.name,
                        m.version, self.bundle.digest[:16])
        settings = FilterSettings.from_defaults(
            m.filter,
            delta=config.delta,
            pgd_steps=config.pgd_steps,
            pgd_restarts=config.pgd_restarts,
            warm_start=config.warm_start,
            seed=config.seed,
            start_radius=config.start_radius,
            max_window=config.aci_window,
            max_obs_age=config.max_obs_age,
            error_steps=config.error_steps,
        )
        self.filter = SafetyFilter(LatentModel(self.bundle), settings)
        default = config.filter or m.filter.default_filter
        if default not in self.filter.available():
            raise BundleError(f"filter {default!r} needs networks bundle {m.name} does not have; "
                              f"available: {', '.join(self.filter.available())}")
        self.max_body_bytes = config.max_body_bytes or body_limit(m)
        self.check = StepChecker(m)
        self.quick = QuickStep(m)
        """The common msgpack step in one pass; None sends a body the general way."""
        self.metrics = Metrics()
        self.metrics.bundle(m.name, m.version, self.quality)
        self.audit = (AuditLog(config.log_dir, fsync=config.fsync,
                               segment_bytes=config.audit_segment_bytes)
                      if config.log_dir else None)
        self.tokens = Tokens.read(config.token_file) if config.token_file else None
        per_client = config.max_episodes_per_client
        if per_client is None:
            several = self.tokens is not None and self.tokens.named
            per_client = -(-3 * config.max_episodes // 4) if several else config.max_episodes
        self.store = EpisodeStore(
            self.filter,
            config=StoreConfig(default_filter=default, ttl_seconds=config.ttl_seconds,
                               max_episodes=config.max_episodes,
                               max_episodes_per_client=per_client),
            metrics=self.metrics,
        )
        self.engine = StepEngine(
            self.filter, self.store, bundle_name=m.name, bundle_version=m.version,
            bundle_digest=self.bundle.digest, bundle_quality=self.quality,
            config=EngineConfig(max_batch=config.max_batch, deadline_ms=config.deadline_ms,
                                linger_ms=config.linger_ms, slack_ms=config.slack_ms,
                                cost_quantile=config.cost_quantile,
                                late_target=config.late_target,
                                late_cap_ms=config.late_cap_ms,
                                late_quiet_s=config.late_quiet_s),
            audit=self.audit, metrics=self.metrics,
        )
        self.ready = False

    def warm_up(self) -> None:
        """Throwaway steps outside the store: every filter once, then batches of the default
        filter at a few sizes, which also give the engine's cost model its first measurements;
        then the engine starts."""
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
        mode = self.store.config.default_filter
        _, state = self.filter.step(None, obs, a, mode, anchor=True)
        for n in (1, 8, 1, 8, min(32, self.config.max_batch), 1):
            batch = [StepInput(state, obs, a, mode, anchor=False)] * n
            t0 = time.perf_counter()
            self.filter.step_batch(batch)
            self.engine.cost.observe(n, time.perf_counter() - t0)
        self.engine.cost.forget_spread()  # the warm-up fitted the mean; the bound starts now
        self.engine.start()
        self.ready = True

    def close(self) -> None:
        self.engine.stop()
        if self.audit is not None:
            self.audit.close()

    def submit(self, body: bytes, content_type: str | None, *, arrival: float | None = None,
               reply_type: str = JSON_TYPE, client: str | None = None,
               screened: bool = False, episode_header: str | None = None) -> Future[Answer]:
        """Parse, validate and queue one step body (raises the ProtocolError refusing it);
        `client`: the token's client, who owns the episodes it starts; `screened`: it holds
        a place from `engine.precheck(hold=True)`, given up here whatever happens;
        `episode_header`: the X-Episode-Id a proxy routed the step by, which must name the
        body's episode (else the step may have reached a worker that does not own it)."""
        t0 = time.perf_counter() if arrival is None else arrival
        try:
            quick = self.quick(body, content_type, self.max_body_bytes)
            if quick is not None:
                req, checked = quick
            else:
                req = parse_step_request(body, content_type, max_bytes=self.max_body_bytes)
                checked = self.check(req)
            if episode_header is not None and episode_header != req.episode_id:
                raise ProtocolError(400, "episode_header_mismatch",
                                    f"{EPISODE_HEADER} names another episode than the body's "
                                    "episode_id (the proxy routed the step by the header)",
                                    "episode_id")
        except BaseException:
            if screened:
                self.engine.release()
            raise
        return self.engine.submit(req, checked, arrival=t0, reply_type=reply_type, client=client,
                                  screened=screened)

    def client_of(self, token: bytes) -> tuple[bool, str | None]:
        """Whether a presented bearer token may pass, and the client it names."""
        if self.tokens is None:
            return True, None
        name = self.tokens.client(token)
        return name is not None, name

    def step(self, body: bytes, content_type: str | None) -> dict[str, Any]:
        """One step, waiting for its answer (for callers without an event loop)."""
        return self.submit(body, content_type).result().response

    def health(self) -> tuple[bool, str]:
        """Ready or not, and why not."""
        if not self.ready or not self.engine.running:
            return False, "warm-up has not finished"
        if self.engine.saturated():
            return False, "saturated: refusing steps that would miss their deadlines"
        return True, "ready"

    def model_info(self) -> dict[str, Any]:
        m = self.bundle.manifest
        st = self.filter.settings
        return {
            "name": m.name,
            "version": m.version,
            "created": m.created,
            "git_revision": m.git_revision,
            "digest": self.bundle.digest,
            "verified": self.bundle.verified,
            "signer": self.bundle.signer,
            "quality": {"verdict": self.quality, "summary": explain(m.name, m.quality),
                        "record": None if m.quality is None
                        else m.quality.model_dump(mode="json")},
            "observation": {
                o.name: {"shape": o.shape, "dtype": o.dtype, "low": o.low, "high": o.high}
                for o in m.observation
            },
            "action": {"shape": m.action.shape, "low": m.action.low, "high": m.action.high},
            "latent": m.latent.model_dump(),
            "filter_defaults": m.filter.model_dump(mode="json"),  # k_step_q_max keys as str
            "default_filter": self.store.config.default_filter,
            "filters": list(self.filter.available()),
            "effective": {
                "delta": st.delta,
                "pgd_steps": st.pgd.steps,
                "pgd_restarts": st.pgd.restarts,
                "warm_start": st.pgd.warm_start,
                "start_radius": st.start_radius,
                "aci_window": st.aci.window,
                "max_obs_age": st.max_obs_age,
                "error_steps": st.error_steps,
                "q_max": st.aci.q_max,
                "max_batch": self.engine.config.max_batch,
                "deadline_ms": self.engine.config.deadline_ms,
                "max_body_bytes": self.max_body_bytes,
            },
            "networks": sorted(m.networks),
            "calibration": m.calibration.model_dump(),
            "training": m.training.model_dump(),
        }


