"""Per-episode state and the sequencing rules of the wire protocol (docs/design.md).

t = last + 1 steps; t = last answers the stored response again (ACI is never updated twice);
t < last is refused (409); t > last + 1 is a gap (re-anchor, no error recorded, `gap`); an unknown
episode with t > 0 starts fresh at radius q_max, `restarted`. New state is committed only after
the audit line is written, so a refused or failed request leaves the episode as it was.
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from service.audit import AuditLog
from service.filters import FilterState, SafetyFilter
from service.metrics import Metrics
from service.protocol import ProtocolError, StepRequest, encode_array
from service.validation import CheckedStep


@dataclass
class Episode:
    id: str
    filter: str
    created: float
    last_seen: float
    state: FilterState | None = None
    last_t: int | None = None
    last_response: dict[str, Any] | None = None
    steps: int = 0
    interventions: int = 0
    restarts: int = 0
    gaps: int = 0

    def summary(self, ended: bool = False) -> dict[str, Any]:
        aci = self.state.aci if self.state is not None else None
        return {
            "episode_id": self.id,
            "filter": self.filter,
            "steps": self.steps,
            "last_t": self.last_t,
            "interventions": self.interventions,
            "miscoverage": aci.miscoverage if aci is not None else None,
            "alpha": aci.config.alpha if aci is not None else None,
            "ended": ended,
        }


@dataclass(frozen=True)
class StoreConfig:
    default_filter: str = "pessimistic"
    ttl_seconds: float = 600.0
    max_episodes: int = 256


class EpisodeStore:
    def __init__(
        self,
        safety: SafetyFilter,
        *,
        bundle_name: str,
        bundle_version: str,
        config: StoreConfig,
        audit: AuditLog | None = None,
        metrics: Metrics | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.safety = safety
        self.bundle_name = bundle_name
        self.bundle_version = bundle_version
        self.config = config
        self.audit = audit
        self.metrics = metrics
        self.clock = clock
        self.episodes: dict[str, Episode] = {}
        self.lock = threading.Lock()
        self._last_sweep = -1e18

    def __len__(self) -> int:
        return len(self.episodes)

    def step(self, req: StepRequest, checked: CheckedStep, started: float | None = None) -> dict:
        """Answer one step request (already validated against the manifest)."""
        t0 = time.perf_counter() if started is None else started
        with self.lock:
            now = self.clock()
            self._sweep(now)
            ep = self.episodes.get(req.episode_id)
            restarted = gap = False
            if ep is None:
                if len(self.episodes) >= self.config.max_episodes:
                    raise ProtocolError(
                        503, "too_many_episodes",
                        f"{len(self.episodes)} live episodes (cap {self.config.max_episodes})",
                    )
                mode = req.filter or self.config.default_filter
                if mode not in self.safety.available():
                    raise ProtocolError(
                        422, "unavailable_filter",
                        f"filter {mode!r} needs networks bundle {self.bundle_name} does not "
                        f"have; available: {', '.join(self.safety.available())}", "filter",
                    )
                ep = Episode(id=req.episode_id, filter=mode, created=now, last_seen=now)
                restarted = req.t > 0
                anchor = True
                is_new = True
            else:
                is_new = False
                assert ep.last_t is not None
                if req.t == ep.last_t and ep.last_response is not None:
                    ep.last_seen = now
                    if self.metrics:
                        self.metrics.steps.labels(ep.filter, "retry").inc()
                    return ep.last_response
                if req.t < ep.last_t:
                    raise ProtocolError(
                        409, "stale_step",
                        f"t = {req.t} but episode {ep.id} is at t = {ep.last_t}", "t",
                    )
                gap = req.t > ep.last_t + 1
                anchor = gap

            decision, new_state = self.safety.step(
                ep.state, checked.observation, checked.nominal, ep.filter,
                anchor=anchor, executed=None if anchor else checked.executed,
            )
            latency_ms = (time.perf_counter() - t0) * 1e3
            response = {
                "episode_id": ep.id,
                "t": req.t,
                "action": [float(x) for x in decision.action.reshape(-1)],
                "intervened": decision.intervened,
                "source": "safety" if decision.intervened else "nominal",
                "diagnostics": decision.diagnostics(),
                "restarted": restarted,
                "gap": gap,
                "latency_ms": latency_ms,
                "bundle": self.bundle_name,
                "bundle_version": self.bundle_version,
            }
            if self.audit is not None:
                self.audit.append(ep.id, {
                    "t": req.t,
                    "nominal_action": [float(x) for x in checked.nominal.reshape(-1)],
                    "executed_action": None if checked.executed is None
                    else [float(x) for x in checked.executed.reshape(-1)],
                    "err": decision.err,
                    "response": response,
                })
            # Commit: nothing below can fail.
            if is_new:
                self.episodes[ep.id] = ep
            ep.state = new_state
            ep.last_t = req.t
            ep.last_response = response
            ep.last_seen = now
            ep.steps += 1
            ep.interventions += int(decision.intervened)
            ep.restarts += int(restarted)
            ep.gaps += int(gap)
            if self.metrics:
                m = self.metrics
                kind = "restart" if restarted else "gap" if gap else "step"
                m.steps.labels(ep.filter, kind).inc()
                m.interventions.labels(ep.filter).inc(int(decision.intervened))
                m.radius.labels(ep.filter).observe(decision.radius)
                # the metric includes the audit write; the response's latency_ms cannot
                m.step_latency.labels(ep.filter).observe(time.perf_counter() - t0)
                m.episodes_live.set(len(self.episodes))
            return response

    def get(self, episode_id: str) -> dict[str, Any]:
        with self.lock:
            ep = self._find(episode_id)
            return {**ep.summary(), "restarts": ep.restarts, "gaps": ep.gaps,
                    "last_response": ep.last_response}

    def imagination(self, episode_id: str) -> dict[str, Any]:
        """The last step's nominal imagination feat' and, for pessimistic, the worst point of the
        ball, decoded to images by the bundle's decoder (the paper's Fig. 4 pictures)."""
        model = self.safety.model
        with self.lock:
            ep = self._find(episode_id)
            st = ep.state
            if st is None or st.imagined is None:
                raise ProtocolError(409, "no_step", f"episode {episode_id!r} has no step yet",
                                    "id")
            feats = [st.imagined] + ([st.worst] if st.worst is not None else [])
            t = ep.last_t
            last = ep.last_response or {}
        if not model.has_decoder:
            raise ProtocolError(404, "no_decoder", "the bundle has no decoder", None)
        images = model.decode(np.stack(feats))
        pick = {k: [encode_array(v[i]) for i in range(len(feats))] for k, v in images.items()}
        diag = last.get("diagnostics", {})
        return {"episode_id": episode_id, "t": t, "radius": diag.get("radius"),
                "value": diag.get("value"), "pessimistic_value": diag.get("pessimistic_value"),
                "nominal": {k: v[0] for k, v in pick.items()},
                "worst": {k: v[1] for k, v in pick.items()} if len(feats) > 1 else None}

    def end(self, episode_id: str) -> dict[str, Any]:
        with self.lock:
            ep = self._find(episode_id)
            del self.episodes[episode_id]
            if self.audit is not None:
                self.audit.close(episode_id)
            if self.metrics:
                self.metrics.episodes_live.set(len(self.episodes))
            return ep.summary(ended=True)

    def _find(self, episode_id: str) -> Episode:
        ep = self.episodes.get(episode_id)
        if ep is None:
            raise ProtocolError(404, "unknown_episode", f"no live episode {episode_id!r}", "id")
        return ep

    def _sweep(self, now: float) -> None:
        """Evict episodes idle past the TTL (at most once a second, or when the cap is hit)."""
        full = len(self.episodes) >= self.config.max_episodes
        if not full and now - self._last_sweep < 1.0:
            return
        self._last_sweep = now
        ttl = self.config.ttl_seconds
        for eid in [e.id for e in self.episodes.values() if now - e.last_seen > ttl]:
            del self.episodes[eid]
            if self.audit is not None:
                self.audit.close(eid)
            if self.metrics:
                self.metrics.evictions.inc()
        if self.metrics:
            self.metrics.episodes_live.set(len(self.episodes))
