"""The runtime both fronts serve: the verified bundle, the filter, the episodes and the engine.

`service.fronts.app` (HTTP) and `service.fronts.zenoh_endpoint` build on one `Runtime`, so an
episode can step over either transport and every step goes through the one step engine, by the
one way in (`front`, service/fronts/step_front.py: the token, the screen, the parse and every
refusal's words). It is the fronts' shared part (it also answers /model and /health), so it
lives with them: the engine below it knows nothing of bodies or tokens.
"""

from __future__ import annotations

import logging
import math
import time
from concurrent.futures import Future
from typing import Any

import numpy as np

from service.bundle.loader import Bundle, SessionOptions
from service.bundle.manifest import BundleError, Manifest
from service.bundle.quality import explain
from service.core.filters import SafetyFilter
from service.core.latent import LatentModel
from service.core.settings import FilterSettings
from service.core.state import StepInput
from service.engine.audit import AuditLog
from service.engine.episodes import EpisodeStore, StoreConfig
from service.engine.runner import Answer
from service.engine.scheduler import StepEngine
from service.fronts.auth import Tokens
from service.fronts.settings import ServiceSettings
from service.fronts.step_front import Admitted, StepFront
from service.ops.metrics import Metrics
from service.wire.names import JSON_TYPE
from service.wire.step_codec import StepCodec

log = logging.getLogger("skeptic.service")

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

    def __init__(self, config: ServiceSettings) -> None:
        self.config = config
        """The process's settings (service/fronts/settings.py), read here by section."""
        b = config.bundle
        if b.path is None:
            raise BundleError("no bundle: give --bundle, SKEPTIC_BUNDLE or [bundle] path")
        self.bundle = Bundle.load(
            b.path,
            SessionOptions(intra_op_threads=b.threads,
                           role_threads={"encoder": b.encoder_threads}),
            trusted_key=b.trusted_key,
        )
        m = self.bundle.manifest
        self.quality = m.quality_verdict
        if self.quality == "weak" and not b.allow_weak:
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
        self.filter = SafetyFilter(LatentModel(self.bundle),
                                   FilterSettings.from_overrides(m.filter, config.filter))
        default = config.filter.default or m.filter.default_filter
        if default not in self.filter.available():
            raise BundleError(f"filter {default!r} needs networks bundle {m.name} does not have; "
                              f"available: {', '.join(self.filter.available())}")
        self.max_body_bytes = config.http.max_body_bytes or body_limit(m)
        self.decode = StepCodec(m, self.max_body_bytes)
        self.metrics = Metrics()
        self.metrics.bundle(m.name, m.version, self.quality)
        a = config.audit
        self.audit = (AuditLog(a.log_dir, fsync=a.fsync, segment_bytes=a.segment_bytes)
                      if a.log_dir else None)
        token_file = config.access.token_file
        self.tokens = Tokens.read(token_file) if token_file else None
        e = config.episodes
        per_client = config.access.max_episodes_per_client
        if per_client is None:
            several = self.tokens is not None and self.tokens.named
            per_client = -(-3 * e.max_episodes // 4) if several else e.max_episodes
        self.store = EpisodeStore(
            self.filter,
            config=StoreConfig(default_filter=default, ttl_seconds=e.ttl,
                               max_episodes=e.max_episodes,
                               max_episodes_per_client=per_client),
            metrics=self.metrics,
        )
        self.engine = StepEngine(
            self.filter, self.store, bundle_name=m.name, bundle_version=m.version,
            bundle_digest=self.bundle.digest, bundle_quality=self.quality,
            config=config.engine, audit=self.audit, metrics=self.metrics,
        )
        self.front = StepFront(self.engine, self.decode, self.metrics, self.tokens,
                               self.max_body_bytes)
        """Every face's way in for a step (HTTP and zenoh alike)."""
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
        for n in (1, 8, 1, 8, min(32, self.config.engine.max_batch), 1):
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
        """One step body by the front's way in, without a transport (raises the ProtocolError
        refusing it); `client`: the token's client, who owns the episodes it starts;
        `screened`: it holds a place from `engine.precheck(hold=True)`, given up here whatever
        happens; `episode_header`: the X-Episode-Id a proxy routed the step by."""
        step = Admitted(client, time.perf_counter() if arrival is None else arrival, screened)
        out = self.front.submit(step, body, content_type, reply_type=reply_type,
                                episode_header=episode_header)
        if isinstance(out, Future):
            return out
        raise out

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


