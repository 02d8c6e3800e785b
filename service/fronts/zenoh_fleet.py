"""The zenoh endpoint in a fleet: the shards it serves, how it hands them over, and how the
watchdog withdraws it while it is stuck.

In a fleet (`--fleet NAME`, docs/deploy.md) a robot's keys live under its shard,
skeptic/fleet/<NAME>/shard/<k>/<robot>/..., k = service.wire.names.shard_of(robot), and a worker
declares the queryables and the subscriber of the shards it owns only (service/fronts/fleet.py
says how ownership moves). A step that still reaches a worker after its shard left (queued in
the inbox meanwhile) is refused with 503 `not_owner`, and the client sends it again to the new
owner. A shard's episodes leave with it, so a worker that owns it again starts them afresh.
"""

from __future__ import annotations

import collections
import contextlib
import logging
import queue
import threading
import time
from collections.abc import Callable
from typing import Any

import zenoh

from service.fronts.runtime import Runtime
from service.fronts.step_front import NotOwnerError
from service.fronts.zenoh_session import ZenohSettings
from service.wire.errors import ProtocolError
from service.wire.names import Keys, shard_in

log = logging.getLogger("skeptic.zenoh")


class FleetMember:
    """The zenoh endpoint's part in a fleet (a part of `ZenohEndpoint`, which holds the state
    below); every zenoh call here runs on the endpoint's worker thread, but `withdraw`, which
    runs on the watchdog's."""

    runtime: Runtime
    settings: ZenohSettings
    fleet: Any
    worker_id: str | None
    fenced: bool
    handled_at: float
    _session: zenoh.Session | None
    _inbox: queue.Queue[tuple[str, Any] | None]
    _wake: threading.Event
    _stopped: threading.Event
    _ticker: threading.Thread | None
    _fleet_queued: bool
    _fence_cleared: bool
    _membership: Any
    _decl_lock: threading.Lock
    _shard_decls: dict[int, list[Any]]
    _shard_pending: collections.Counter[int]
    _shard_episodes: dict[int, set[str]]
    _declare: Callable[[zenoh.Session, Keys], list[Any]]

    def _join_fleet(self, s: zenoh.Session) -> None:
        from service.fronts.fleet import FleetSettings, Membership, ShardController

        fs = FleetSettings(self.settings.fleet or "", settle=self.settings.fleet_settle)
        self.worker_id = self.settings.fleet_worker or str(s.zid())
        self._membership = Membership(s, fs, self.worker_id, self._wake.set).start()
        self.fleet = ShardController(self._membership, serve=self._serve_shard,
                                     unserve=self._unserve_shard,
                                     in_flight=lambda k: self._shard_pending[k],
                                     forget=self._forget_shard)
        self._inbox.put(("join", None))
        self._ticker = threading.Thread(target=self._tick_fleet, name="skeptic-fleet",
                                        daemon=True)
        self._ticker.start()

    def _tick_fleet(self) -> None:
        """Wakes the worker thread for the controller: every tick, at once on news, and when
        a claim has stood its settle time (so a hand-over waits `settle`, not settle + tick)."""
        fleet = self.fleet
        tick = fleet.settings.tick
        while not self._stopped.is_set():
            due = fleet.due_at
            wait = tick if due is None else min(tick, max(due - fleet.clock(), 0.0) + 1e-3)
            self._wake.wait(wait)
            self._wake.clear()
            if not self._stopped.is_set() and not self._fleet_queued:
                self._fleet_queued = True  # one look queued at a time: it reads the latest view
                self._inbox.put(("fleet", None))

    def _serve_shard(self, shard: int) -> None:
        assert self._session is not None and self.settings.fleet is not None
        self.handled_at = time.perf_counter()  # a tick serving many shards is progress
        with self._decl_lock:
            if self.fenced:
                return
            self._shard_decls[shard] = self._declare(
                self._session, Keys.for_shard(self.settings.fleet, shard))
        self.runtime.metrics.fleet_moves.labels("in").inc()
        log.info("fleet %s: serving shard %d", self.settings.fleet, shard)

    def _unserve_shard(self, shard: int) -> None:
        self.handled_at = time.perf_counter()
        with self._decl_lock:
            decls = self._shard_decls.pop(shard, [])
        for d in decls:
            with contextlib.suppress(Exception):
                d.undeclare()
        self.runtime.metrics.fleet_moves.labels("out").inc()
        log.info("fleet %s: shard %d moves away", self.settings.fleet, shard)

    def _forget_shard(self, shard: int) -> None:
        """The shard's episodes leave with it: a worker that owns it again later starts them
        afresh (restarted, radius q_max) instead of resuming a state the robot moved past."""
        ids = self._shard_episodes.pop(shard, set())
        self.runtime.store.forget(ids)

    # -- the watchdog (service.ops.watchdog): its thread, not this one, withdraws ----------------

    def withdraw(self, reason: str = "") -> None:
        """From the watchdog's thread, while this endpoint's worker may be stuck: drop the
        member and claim tokens and every shard's declarations, so zenoh routes the shards'
        steps to the next owners and no pub/sub request reaches this worker any more."""
        if self.fleet is None:
            return
        with self._decl_lock:
            self.fenced = True
            self._fence_cleared = False
            decls = [d for ds in self._shard_decls.values() for d in ds]
            self._shard_decls.clear()
        self._membership.withdraw()
        for d in decls:
            with contextlib.suppress(Exception):
                d.undeclare()
        self.runtime.metrics.error("fleet_withdrawn")
        self._wake.set()

    def rejoin(self) -> None:
        """The watchdog saw progress again: take part in the fleet as a new member."""
        if self.fleet is not None and self.fenced:
            self._inbox.put(("rejoin", None))

    def _rejoin_item(self, _: Any) -> None:
        if not self._fence_cleared:
            self._clear_fence()
        with self._decl_lock:
            self.fenced = False
        self._membership.rejoin()
        self.fleet.tick()

    def _clear_fence(self) -> None:
        """On this thread after a withdrawal: forget every shard's episodes (their robots
        moved on; if the shards come back they start afresh) and the controller's state."""
        c = self.fleet
        for k in sorted(c.serving | c.draining | set(c.claimed)):
            self._forget_shard(k)
        c.serving.clear()
        c.draining.clear()
        c.claimed.clear()
        self._fence_cleared = True

    def inbox_probe(self, now: float) -> float:
        """Seconds this endpoint's worker has been stuck with items waiting (0: fine)."""
        if self._inbox.empty():
            return 0.0
        return max(time.perf_counter() - self.handled_at, 0.0)

    def _fleet_item(self, _: Any) -> None:
        self._fleet_queued = False
        if self.fenced:
            if not self._fence_cleared:
                self._clear_fence()
            return
        if self.fleet is not None and self._session is not None:
            self.fleet.tick()
            m = self.runtime.metrics
            m.fleet_shards.set(len(self.fleet.serving))
            m.fleet_members.set(len(self._membership.view()[0]))

    def _join_item(self, _: Any) -> None:
        if self._membership is not None:
            self._membership.join()
            self.fleet.tick()

    def _not_owner(self, key: str) -> ProtocolError | None:
        """In a fleet, the refusal of a step whose shard this worker does not serve (now)."""
        if self.fleet is None or (not self.fenced and self.fleet.owns(shard_in(key))):
            return None
        return NotOwnerError(shard_in(key))
