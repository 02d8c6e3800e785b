"""Per-episode state and the sequencing rules of docs/design.md ("The wire protocol").

t = last + 1 steps; t = last answers the stored response again (ACI is never updated twice);
t < last is refused (409); t > last + 1 is a gap (re-anchor, no error recorded, `gap`); an unknown
episode with t > 0 starts fresh at radius q_max, `restarted`.

The store is split in two halves around the batched filter: `plan` decides, under the lock, what
each step of a batch is (a step, a retry, a refusal), and `commit` stores the new states after the
answers are encoded and the audit lines written, so a refused or failed step leaves its episode
exactly as it was. The filter runs between the two without the lock: the step engine never has two
steps of one episode in flight, so nothing else writes that episode meanwhile.
"""

from __future__ import annotations

import collections
import hashlib
import hmac
import threading
import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from service.core.filters import SafetyFilter
from service.core.state import FilterState
from service.ops.metrics import Metrics
from service.wire.errors import ProtocolError
from service.wire.schema import encode_array
from service.wire.step_codec import Fence, StepRequest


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
    secret: bytes | None = None
    """sha256 of the episode secret its first step carried (None: anyone may step it)."""
    owner: str | None = None
    """The token's client that started it (None without tokens)."""
    epoch: int = 0
    """This worker's ownership epoch of the episode (`new_epoch`), in every answer."""

    def check_owner(self, client: str | None) -> None:
        if self.owner is not None and client != self.owner:
            raise ProtocolError(403, "not_your_episode",
                                f"episode {self.id} belongs to another client", "episode_id")

    def check_secret(self, given: str | None) -> None:
        """Refuse (403) a request without this episode's secret; state untouched."""
        if self.secret is None:
            return
        if given is None or not hmac.compare_digest(_digest(given), self.secret):
            raise ProtocolError(403, "wrong_secret",
                                f"episode {self.id} belongs to another client: present its "
                                "episode_secret", "episode_secret")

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
    max_episodes_per_client: int = 256


@dataclass
class Plan:
    """What one request of a batch is, decided under the store's lock."""

    episode: Episode
    is_new: bool
    anchor: bool
    restarted: bool = False
    gap: bool = False
    retry: dict[str, Any] | None = None
    """The stored response, when the request repeats the last answered t."""
    age: int = 0
    """The observation's declared age in steps (`obs_age`), 0 at an anchor: the belief then
    starts from the observation, since the actions before it are unknown."""


def new_epoch(fence: Fence | None) -> int:
    """The epoch of an episode (re)started here: above the robot's fence, so the robot accepts
    this worker's answers and no longer any older owner's, and otherwise the wall clock in
    microseconds, so that two owners the robot never heard of (a step written by a worker
    whose answer never left, then retried elsewhere) are ordered by when they started it."""
    return max(time.time_ns() // 1000, 0 if fence is None else fence.epoch + 1)


def _stale(ep: Episode, fence: Fence | None) -> bool:
    """The robot accepted an answer of a later owner than this state's: it moved past it."""
    return fence is not None and fence.epoch > ep.epoch


def _digest(secret: str) -> bytes:
    return hashlib.sha256(secret.encode()).digest()


class EpisodeStore:
    def __init__(
        self,
        safety: SafetyFilter,
        *,
        config: StoreConfig,
        metrics: Metrics | None = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.safety = safety
        self.config = config
        self.metrics = metrics
        self.clock = clock
        self.episodes: dict[str, Episode] = {}
        self.per_client: collections.Counter[str] = collections.Counter()
        self.lock = threading.Lock()
        self._last_sweep = -1e18

    def __len__(self) -> int:
        return len(self.episodes)

    def retry_answer(self, req: StepRequest, client: str | None = None) -> dict[str, Any] | None:
        """The stored response if `req` repeats its episode's last answered t (cheap, no queue).

        Most steps are not retries, and the step engine holds the lock while it plans and
        commits a whole batch: so a step whose t is not its episode's last is let through
        without waiting for the lock (a read under the GIL). A retry that this read misses, its
        answer being committed at that moment, is queued and answered from the store by the
        engine's plan, as every retry of a step in flight is."""
        ep = self.episodes.get(req.episode_id)
        if ep is None or ep.last_t != req.t or _stale(ep, req.fence):
            return None
        with self.lock:
            ep = self.episodes.get(req.episode_id)
            if ep is not None and ep.last_t == req.t and ep.last_response is not None:
                ep.check_owner(client)
                ep.check_secret(req.episode_secret)
                ep.last_seen = self.clock()
                if self.metrics:
                    self.metrics.steps.labels(ep.filter, "retry").inc()
                return ep.last_response
        return None

    def plan(self, req: StepRequest, pending_new: int = 0, client: str | None = None,
             client_new: int = 0) -> Plan:
        """Classify one step against its episode (call with the lock held); raises the refusal.

        `pending_new` (`client_new`): episodes this batch (this client's steps in it) already
        plans to create, counted against the caps."""
        now = self.clock()
        self._sweep(now)
        age = req.obs_age or 0
        limit = self.safety.settings.max_obs_age
        if age > limit:
            raise ProtocolError(422, "obs_too_old", f"obs_age {age} exceeds this service's "
                                f"maximum of {limit} steps", "obs_age")
        ep = self.episodes.get(req.episode_id)
        if ep is not None and _stale(ep, req.fence):
            # another worker owned the episode since this state was kept (a move, and a move
            # back): start afresh like an unknown episode rather than resume a state the robot
            # moved past
            ep.check_owner(client)
            ep.check_secret(req.episode_secret)
            self._drop(ep)
            ep = None
        if ep is None:
            live = len(self.episodes) + pending_new
            if live >= self.config.max_episodes:
                raise ProtocolError(
                    503, "too_many_episodes",
                    f"{live} live episodes (cap {self.config.max_episodes})",
                )
            if client is not None:
                held = self.per_client[client] + client_new
                if held >= self.config.max_episodes_per_client:
                    raise ProtocolError(
                        503, "too_many_episodes",
                        f"client {client} holds {held} live episodes (cap "
                        f"{self.config.max_episodes_per_client} per client)")
            mode = req.filter or self.config.default_filter
            if mode not in self.safety.available():
                raise ProtocolError(
                    422, "unavailable_filter",
                    f"filter {mode!r} needs networks this bundle does not have; available: "
                    f"{', '.join(self.safety.available())}", "filter",
                )
            ep = Episode(id=req.episode_id, filter=mode, created=now, last_seen=now,
                         secret=None if req.episode_secret is None
                         else _digest(req.episode_secret), owner=client,
                         epoch=new_epoch(req.fence))
            return Plan(ep, is_new=True, anchor=True, restarted=req.t > 0)
        assert ep.last_t is not None
        ep.check_owner(client)
        ep.check_secret(req.episode_secret)
        if req.filter is not None and req.filter != ep.filter:
            raise ProtocolError(409, "filter_mismatch",
                                f"episode {ep.id} runs {ep.filter!r}, not {req.filter!r}; a "
                                "filter is chosen when an episode starts", "filter")
        if req.t == ep.last_t and ep.last_response is not None:
            ep.last_seen = now
            if self.metrics:
                self.metrics.steps.labels(ep.filter, "retry").inc()
            return Plan(ep, is_new=False, anchor=False, retry=ep.last_response)
        if req.t < ep.last_t:
            raise ProtocolError(
                409, "stale_step", f"t = {req.t} but episode {ep.id} is at t = {ep.last_t}", "t",
            )
        gap = req.t > ep.last_t + 1
        return Plan(ep, is_new=False, anchor=gap, gap=gap, age=0 if gap else age)

    def commit(self, plan: Plan, t: int, state: FilterState, response: dict[str, Any],
               intervened: bool) -> None:
        """Store an answered step (call with the lock held). Nothing here can fail."""
        ep = plan.episode
        if plan.is_new:
            self.episodes[ep.id] = ep
            if ep.owner is not None:
                self.per_client[ep.owner] += 1
        elif self.episodes.get(ep.id) is not ep:
            return  # ended (or evicted) while its step was in flight: answered, not kept
        ep.state = state
        ep.last_t = t
        ep.last_response = response
        ep.last_seen = self.clock()
        ep.steps += 1
        ep.interventions += int(intervened)
        ep.restarts += int(plan.restarted)
        ep.gaps += int(plan.gap)

    def get(self, episode_id: str, secret: str | None = None,
            client: str | None = None) -> dict[str, Any]:
        with self.lock:
            ep = self._find(episode_id, client)
            ep.check_secret(secret)
            return {**ep.summary(), "restarts": ep.restarts, "gaps": ep.gaps,
                    "last_response": ep.last_response}

    def imagination(self, episode_id: str, secret: str | None = None,
                    client: str | None = None) -> dict[str, Any]:
        """The last step's nominal imagination feat' and, for pessimistic, the worst point of the
        ball, decoded to images by the bundle's decoder (the paper's Fig. 4 pictures)."""
        model = self.safety.model
        with self.lock:
            ep = self._find(episode_id, client)
            ep.check_secret(secret)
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

    def end(self, episode_id: str, secret: str | None = None,
            client: str | None = None) -> dict[str, Any]:
        with self.lock:
            ep = self._find(episode_id, client)
            ep.check_secret(secret)
            self._drop(ep)
            if self.metrics:
                self.metrics.episodes_live.set(len(self.episodes))
            return ep.summary(ended=True)

    def forget(self, episode_ids: Iterable[str]) -> int:
        """Drop these episodes' state (a fleet worker whose shard moved away), without ending
        them: a later step starts afresh (restarted, radius q_max). How many were live."""
        n = 0
        with self.lock:
            for eid in episode_ids:
                ep = self.episodes.get(eid)
                if ep is not None:
                    self._drop(ep)
                    n += 1
            if self.metrics:
                self.metrics.episodes_live.set(len(self.episodes))
        return n

    def _find(self, episode_id: str, client: str | None = None) -> Episode:
        ep = self.episodes.get(episode_id)
        if ep is None:
            raise ProtocolError(404, "unknown_episode", f"no live episode {episode_id!r}", "id")
        ep.check_owner(client)
        return ep

    def _drop(self, ep: Episode) -> None:
        del self.episodes[ep.id]
        if ep.owner is not None:
            self.per_client[ep.owner] -= 1
            if self.per_client[ep.owner] <= 0:
                del self.per_client[ep.owner]

    def _sweep(self, now: float) -> None:
        """Evict episodes idle past the TTL (at most once a second, or when the cap is hit)."""
        full = len(self.episodes) >= self.config.max_episodes
        if not full and now - self._last_sweep < 1.0:
            return
        self._last_sweep = now
        ttl = self.config.ttl_seconds
        for ep in [e for e in self.episodes.values() if now - e.last_seen > ttl]:
            self._drop(ep)
            if self.metrics:
                self.metrics.evictions.inc()
        if self.metrics:
            self.metrics.episodes_live.set(len(self.episodes))
