"""The zenoh face of the service (eclipse-zenoh 1.x): the same Runtime.step as HTTP.

Key space (no leading slash; <robot> from `--robot`, default "robot"):

    skeptic/<robot>/step              queryable: a StepRequest body in, the StepResponse out
    skeptic/<robot>/request           subscribed: a StepRequest body (the 15 Hz pub/sub path)
    skeptic/<robot>/action            published: the StepResponse, or the error body, of a request
    skeptic/<robot>/diagnostics       published: every answer's diagnostics, episode_id and t (JSON)
    skeptic/<robot>/model             queryable: what GET /model answers
    skeptic/<robot>/health            queryable: what GET /health/ready answers
    skeptic/<robot>/episodes/<id>     queryable: GET /episodes/{id}
    skeptic/<robot>/episodes/<id>/end queryable: POST /episodes/{id}/end

In a fleet (`--fleet NAME`, docs/deploy.md) the same keys live under each robot's shard,

    skeptic/fleet/<NAME>/shard/<k>/<robot>/{step,request,action,diagnostics,model,health,episodes}

with k = service.wire.names.shard_of(robot), and a worker declares the queryables and the subscriber
of the shards it owns only (service.fleet says how ownership moves). Why the shard in the key
rather than every worker declaring skeptic/*/step and answering only its own robots: zenoh then
routes each request to the one owner, with no fan-out to workers that would drop it, no worker
that must decide to stay silent, and a client that computes k itself needs no directory. A step
that still reaches a worker after its shard left (queued in the inbox meanwhile) is refused
with 503 `not_owner`, and the client sends it again to the new owner.

Payloads are JSON or msgpack: the zenoh encoding says which if it is set, else the first byte
does (a msgpack map marker is msgpack; '{', and anything else, JSON). Answers use the request's
encoding; errors are always the JSON error body of HTTP, `{"error": {"code", "message",
"field"}}`, plus `"status"` (the HTTP status), sent as an error reply on queries and on `action`
for the pub/sub path (with `episode_id` and `t` when the request let them be read), so that a
client never waits for an answer that will not come.

Zenoh runs the callbacks on its own network threads (`indirect=False`: no Python thread per
declaration); they stamp a step's arrival, screen it and enqueue.
The screen is the HTTP front's: a default-deadline step that admission would refuse now, or one
that finds the inbox full, is refused there and then, before it is queued or parsed, so that a
refusal does not wait behind the answers the worker is sending (refusal p99 at 192 Franka robots
8 to 9 ms, against 19 to 23 ms when refusals were queued).
One worker thread takes requests in the order they were enqueued, runs the filter and replies or
publishes, so that a slow step never stalls zenoh's network threads. Order holds per key (a
declaration's callbacks run on the network task of the link they came in on, in arrival order);
between keys, say a pub/sub request and a query sent right after it, the two may enqueue in
either order, so a
client ends an episode only after its steps were answered (clients.transport.loop does). A Query
object stays valid after its callback returns: the worker replies and then drops it, which
finalises the query for the querier (a query dropped without a reply ends with no answer, never
with a hang).
"""

from __future__ import annotations

import atexit
import collections
import contextlib
import json
import logging
import queue
import re
import threading
import time
import weakref
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any, NamedTuple

import zenoh

from service.auth import bearer
from service.engine.admission import OverloadedError
from service.ops.logs import RateLimitedLog
from service.runtime import Runtime
from service.wire.codec import content_type_of, decode_body, default_deadline, encode_body
from service.wire.errors import ProtocolError
from service.wire.names import (
    EPISODE_ID_PATTERN,
    JSON_TYPE,
    KEY_ROOT,
    MSGPACK_TYPE,
    Keys,
    base_of,
    fleet_prefix,
    shard_in,
)

log = logging.getLogger("skeptic.zenoh")

MODES: tuple[str, ...] = ("peer", "client")
"""First bytes of a msgpack map (a request is always a map); '{' and the rest mean JSON."""


HARD_LIMIT = 8
"""The inbox never holds more than this many times `max_pending` items (plus the engine's
answers, which are bounded by what was admitted)."""

_LIVE: weakref.WeakSet[ZenohEndpoint] = weakref.WeakSet()


def _stop_live_endpoints() -> None:
    for e in list(_LIVE):
        e.stop()


# zenoh's Python callbacks run on non-daemon threads that live until the session closes; an
# endpoint left open would make the interpreter wait forever at exit. threading's exit hook
# runs before that wait (plain atexit runs after it).
getattr(threading, "_register_atexit", atexit.register)(_stop_live_endpoints)


@dataclass(frozen=True)
class ZenohSettings:
    """Where the session listens and connects; empty lists mean exactly none (no defaults)."""

    listen: tuple[str, ...] = ()
    connect: tuple[str, ...] = ()
    robot: str = "robot"
    mode: str = "peer"
    """peer: others connect to our listen endpoints (or we to theirs); client: through a router."""
    multicast: bool = False
    max_pending: int = 64
    """Requests waiting for the worker beyond this are refused with 503 (the filter is busy)."""
    fleet: str | None = None
    """Join this fleet: serve the shards this worker owns (service.fleet), not one key space."""
    fleet_worker: str | None = None
    """This worker's name in the fleet (None: the zenoh session id)."""
    fleet_settle: float = 0.15
    """Seconds a fresh shard claim stands unchallenged before it is served (service.fleet)."""
    lease_ms: int = 1000
    """zenoh's lease (`transport/link/tx/lease`): a peer that hears nothing of this zenoh session
    for this long (a dead host, dropped packets, a stopped process) closes it, and the router
    deletes its liveliness tokens, so its shards move. zenoh's own default is 10 s."""
    keep_alive: int = 4
    """Keep-alive messages sent per lease (`transport/link/tx/keep_alive`)."""
    wait_before_close_ms: int = 1000
    """`transport/link/tx/queue/congestion_control/block/wait_before_close`: a message that
    may not be dropped (a declaration, a liveliness token) that waited this long for room on a
    link closes that link, so a peer that stopped reading costs at most this, not zenoh's
    default 5 s. Step answers are never of that kind: they are sent droppable
    (`STEP_CONGESTION`)."""
    wait_before_drop_us: int = 1000
    """`.../congestion_control/drop/wait_before_drop` (zenoh's default, set explicitly): how
    long a droppable message (a step's answer) waits for room on a congested link before it
    is dropped."""


STEP_CONGESTION = zenoh.CongestionControl.DROP
"""Step answers (replies and `action` samples) are dropped, after `wait_before_drop_us`, when
the robot's link has no room: the one worker thread that answers every robot must not block on
a robot that stopped reading (zenoh's default for a reply is to block). The robot then misses
that tick and sends the step again (clients.transport.loop); the stored answer is replayed."""


def session_config(s: ZenohSettings) -> zenoh.Config:
    """Explicit endpoints only: multicast scouting off unless asked (containers drop it)."""
    if s.mode not in MODES:
        raise ValueError(f"zenoh mode {s.mode!r} is not one of {MODES}")
    if s.mode == "client" and (s.listen or not s.connect):
        raise ValueError("zenoh client mode connects to a router: give --zenoh-connect only")
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(s.mode))
    if s.listen or not s.multicast:
        c.insert_json5("listen/endpoints", json.dumps(list(s.listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(s.connect)))
    c.insert_json5("scouting/multicast/enabled", json.dumps(bool(s.multicast)))
    # reconnect quickly to a router that restarts (the default backs off to 4 s)
    c.insert_json5("connect/retry",
                   '{"period_init_ms": 200, "period_max_ms": 2000, "period_increase_factor": 2}')
    if s.mode == "client":
        c.insert_json5("connect/timeout_ms", "10000")
    c.insert_json5("transport/link/tx/lease", str(int(s.lease_ms)))
    c.insert_json5("transport/link/tx/keep_alive", str(int(s.keep_alive)))
    congestion = "transport/link/tx/queue/congestion_control"
    c.insert_json5(f"{congestion}/block/wait_before_close",
                   str(int(s.wait_before_close_ms) * 1000))  # microseconds
    c.insert_json5(f"{congestion}/drop/wait_before_drop", str(int(s.wait_before_drop_us)))
    return c


def error_body(e: ProtocolError, **ids: Any) -> dict[str, Any]:
    return {**e.body(), "status": e.status, **{k: v for k, v in ids.items() if v is not None}}


def _peek_ids(payload: bytes) -> dict[str, Any]:
    """episode_id and t of a refused request, when it can be read at all."""
    try:
        if content_type_of(None, payload) == MSGPACK_TYPE:
            data = decode_body(payload, MSGPACK_TYPE)
        else:  # leniently: a NaN refused by the parser should not hide the ids
            data = json.loads(payload, parse_constant=lambda _: None)
    except Exception:
        return {}
    if not isinstance(data, dict):
        return {}
    eid, t = data.get("episode_id"), data.get("t")
    return {"episode_id": eid if isinstance(eid, str) else None,
            "t": t if isinstance(t, int) and not isinstance(t, bool) else None}


class _Step(NamedTuple):
    """A step query or request sample as the callback screened it."""

    origin: Any
    """The zenoh.Query or zenoh.Sample."""
    arrival: float
    """When the callback saw it (time.perf_counter): its deadline runs from here."""
    held: bool
    """It holds a place from `engine.precheck(hold=True)`, given up at submit or release."""


def _bytes(x: zenoh.ZBytes | None) -> bytes:
    return b"" if x is None else x.to_bytes()


class ZenohEndpoint:
    """A zenoh session serving one Runtime beside (or instead of) HTTP."""

    def __init__(self, runtime: Runtime, settings: ZenohSettings) -> None:
        self.runtime = runtime
        self.settings = settings
        self.keys = Keys.for_robot(settings.robot)
        self.fleet: Any = None
        self.worker_id: str | None = None
        """This worker's name in the fleet (default: its zenoh session id, what a reply's
        replier_id names)."""
        """The ShardController in a fleet (None: one key space, `robot`)."""
        self._shard_decls: dict[int, list[Any]] = {}
        self._shard_pending: collections.Counter[int] = collections.Counter()
        self._shard_episodes: dict[int, set[str]] = collections.defaultdict(set)
        self._membership: Any = None
        self._decl_lock = threading.Lock()
        """Shard declarations are undeclared by the watchdog's thread too (`withdraw`)."""
        self.fenced = False
        """Withdrawn by the watchdog: no shard is served, every step is refused `not_owner`."""
        self._fence_cleared = True
        self.handled_at = time.perf_counter()
        """When the worker thread last took an item (the watchdog's probe)."""
        self._wake = threading.Event()
        self._fleet_queued = False
        """A "fleet" item waits in the inbox (the ticker adds no second one)."""
        self._ticker: threading.Thread | None = None
        self._stopped = threading.Event()
        self._inbox: queue.Queue[tuple[str, Any] | None] = queue.Queue()
        self._session: zenoh.Session | None = None
        self._declared: list[Any] = []
        self._worker: threading.Thread | None = None
        self._pending = 0
        """Steps taken from the inbox and handed to the engine, not yet answered."""
        self._log = RateLimitedLog(log)
        robot = r"[^/]+" if self.keys.wildcard else re.escape(settings.robot)
        root = (rf"{re.escape(fleet_prefix(settings.fleet))}/shard/\d+/[^/]+"
                if settings.fleet else rf"{KEY_ROOT}/{robot}")
        self._episode_key = re.compile(rf"^{root}/episodes/([^/]+)(/end)?$")

    # -- lifecycle -----------------------------------------------------------------------------

    def start(self) -> ZenohEndpoint:
        self._session = s = zenoh.open(session_config(self.settings))
        _LIVE.add(self)
        k = self.keys
        fleet = self.settings.fleet is not None
        self._action = None if k.wildcard or fleet else s.declare_publisher(
            k.action, express=True, congestion_control=STEP_CONGESTION)
        self._diagnostics = None if k.wildcard or fleet else s.declare_publisher(
            k.diagnostics, encoding=zenoh.Encoding.APPLICATION_JSON)
        self._worker = threading.Thread(target=self._run, name="skeptic-zenoh", daemon=True)
        self._worker.start()
        if fleet:
            self._join_fleet(s)
        else:
            self._declared = self._declare(s, k)
        return self

    def _declare(self, s: zenoh.Session, k: Keys) -> list[Any]:
        return [
            s.declare_queryable(k.step, _direct(self._enqueue, "step"), complete=True),
            s.declare_queryable(k.model, _direct(self._enqueue, "model"), complete=True),
            s.declare_queryable(k.health, _direct(self._enqueue, "health"), complete=True),
            s.declare_queryable(f"{k.episodes}/*", _direct(self._enqueue, "episode")),
            s.declare_queryable(f"{k.episodes}/*/end", _direct(self._enqueue, "episode")),
            s.declare_subscriber(k.request, _direct(self._enqueue, "request")),
        ]

    # -- the fleet -----------------------------------------------------------------------------

    def _join_fleet(self, s: zenoh.Session) -> None:
        from service.fleet import FleetSettings, Membership, ShardController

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

    def stop(self) -> None:
        """Stop taking requests, answer the ones already queued, close the session (in a
        fleet the claims go with the session, so the next owners start after our last
        answer)."""
        self._stopped.set()
        self._wake.set()
        if self._ticker is not None:
            self._ticker.join(2)
            self._ticker = None
        if self._worker is not None and self.fleet is not None:
            self._inbox.put(("unserve", None))
        for d in self._declared:
            with contextlib.suppress(Exception):  # already gone with the session
                d.undeclare()
        self._declared = []
        if self._worker is not None:
            self._inbox.put(None)
            self._worker.join(10)
            self._worker = None
        if self._session is not None:
            self._session.close()
            self._session = None
        _LIVE.discard(self)

    def describe(self) -> str:
        s = self.settings
        where = ", ".join([*(f"listening on {e}" for e in s.listen),
                           *(f"connecting to {e}" for e in s.connect)]) or "no endpoints"
        keys = (f"fleet {s.fleet} as worker {self.worker_id} "
                f"({fleet_prefix(s.fleet)}/shard/<k>/<robot>/...)" if s.fleet
                else f"{KEY_ROOT}/{s.robot}/{{step,request,action,diagnostics}}")
        return f"zenoh {s.mode} ({where}; multicast {'on' if s.multicast else 'off'}) on {keys}"

    # -- callbacks: enqueue only ---------------------------------------------------------------

    def _enqueue(self, kind: str, obj: Any) -> None:
        """Past `max_pending` waiting items a step is refused (503) rather than queued, and so
        is every other query past twice that; past `HARD_LIMIT` times it, even the refusal is
        not queued (a query is finalised unanswered): the inbox stays bounded whatever arrives,
        and each refusal is counted."""
        waiting = self._inbox.qsize()
        if waiting >= HARD_LIMIT * self.settings.max_pending and kind != "answer":
            self.runtime.metrics.refused("zenoh_dropped")
            if isinstance(obj, zenoh.Query):
                obj.drop()  # finalised without a reply: the querier stops waiting at once
            return
        limit = self.settings.max_pending * (1 if kind in ("step", "request") else 2)
        if waiting >= limit:
            self.runtime.metrics.refused("zenoh_queue")
            if kind in ("step", "request"):  # refused from here, not queued behind the rest
                self._refuse_here(kind, obj, self._overloaded())
                return
            kind = "overloaded_query"
        elif kind in ("step", "request"):
            obj = self._screen(kind, obj)
            if obj is None:
                return
        self._inbox.put((kind, obj))

    def _screen(self, kind: str, obj: Any) -> _Step | None:
        """A step's arrival, and admission's verdict on the default deadline before the queue:
        None when it was refused here (the refusal sent). Only an authorised step of a shard
        served here is screened; the worker answers the others as before."""
        arrival = time.perf_counter()
        if not self._authorized(obj.attachment) or self._not_owner(str(obj.key_expr)):
            return _Step(obj, arrival, False)
        engine = self.runtime.engine
        refusal = engine.precheck(hold=True, count=False)
        if refusal is None:
            return _Step(obj, arrival, True)
        payload = _bytes(obj.payload)
        if not default_deadline(payload):  # its own deadline decides, after the parse
            return _Step(obj, arrival, False)
        self.runtime.metrics.refused("deadline")
        self._refuse_here(kind, obj, refusal)
        return None

    def _refuse_here(self, kind: str, obj: Any, e: ProtocolError) -> None:
        """A step refused on the callback's thread: the error reply, or on `action`."""
        if kind == "step":
            try:
                self._reply_err(obj, e)
            finally:
                obj.drop()
        else:
            self._publish_error(e, _bytes(obj.payload), base_of(str(obj.key_expr)))

    # -- the worker ----------------------------------------------------------------------------

    def _run(self) -> None:
        """Every zenoh call of the endpoint happens on this thread: parsing a request and handing
        it to the step engine, and replying when the engine's answer comes back (as an
        "answer" item the engine's callback puts in the same inbox)."""
        handlers = {"step": self._step_query, "request": self._request_sample,
                    "model": self._model_query, "health": self._health_query,
                    "episode": self._episode_query, "answer": self._deliver,
                    "overloaded_query": self._overloaded_query,
                    "fleet": self._fleet_item, "join": self._join_item,
                    "rejoin": self._rejoin_item,
                    "unserve": lambda _: self.fleet.stop()}
        stopping = False
        while True:
            if stopping and self._pending == 0 and self._inbox.empty():
                return
            try:
                item = self._inbox.get(timeout=10.0 if stopping else None)
            except queue.Empty:
                return  # the engine never answered: give up rather than hang the shutdown
            self.handled_at = time.perf_counter()
            if item is None:
                stopping = True
                continue
            kind, obj = item
            deferred = False
            try:
                deferred = bool(handlers[kind](obj))
            except Exception:  # the worker never dies on a request
                self._log(kind, "zenoh %s handler failed", kind, exc_info=True)
            finally:
                query = obj.origin if isinstance(obj, _Step) else obj
                if isinstance(query, zenoh.Query) and not deferred:
                    query.drop()  # finalise now: the querier stops waiting for more replies

    def _count_error(self, e: ProtocolError) -> None:
        self.runtime.metrics.error(e.code)

    def _authorized(self, attachment: zenoh.ZBytes | None) -> bool:
        return self.runtime.client_of(bearer(_bytes(attachment)))[0]

    def _client(self, attachment: zenoh.ZBytes | None) -> str | None:
        return self.runtime.client_of(bearer(_bytes(attachment)))[1]

    def _unauthorized(self) -> ProtocolError:
        return ProtocolError(401, "unauthorized",
                             "a valid bearer token is required (as the zenoh attachment)")

    def _reply_err(self, query: zenoh.Query, e: ProtocolError, **ids: Any) -> None:
        self._count_error(e)
        query.reply_err(encode_body(error_body(e, **ids)), encoding=zenoh.Encoding.APPLICATION_JSON)

    def _reply(self, query: zenoh.Query, key: str, data: Any, ctype: str = JSON_TYPE) -> None:
        query.reply(key, encode_body(data, ctype), encoding=ctype, express=True)

    def _submit(self, origin: Any, key: str, payload: bytes, encoding: str | None,
                attachment: zenoh.ZBytes | None, arrival: float, held: bool) -> bool:
        """Hand one step to the engine; its answer comes back to this thread as an "answer"
        item. Returns False when it was refused at once (the refusal is already sent)."""
        try:
            try:
                if not self._authorized(attachment):
                    raise self._unauthorized()
                ctype = content_type_of(encoding, payload)
            except BaseException:
                if held:  # from here on runtime.submit gives the place back, whatever happens
                    self.runtime.engine.release()
                raise
            fut = self.runtime.submit(payload, ctype, arrival=arrival, reply_type=ctype,
                                      client=self._client(attachment), screened=held)
        except ProtocolError as e:
            self._refuse(origin, e, payload)
            return False
        self._pending += 1
        shard = shard_in(key) if self.fleet is not None else None
        if shard is not None:
            self._shard_pending[shard] += 1
        fut.add_done_callback(lambda f: self._inbox.put(("answer", (origin, key, payload, f))))
        return True

    def _not_owner(self, key: str) -> ProtocolError | None:
        """In a fleet, the refusal of a step whose shard this worker does not serve (now)."""
        if self.fleet is None or (not self.fenced and self.fleet.owns(shard_in(key))):
            return None
        return NotOwnerError(f"shard {shard_in(key)} is not served here (it is moving): "
                             "send the step again")

    def _refuse(self, origin: Any, e: ProtocolError, payload: bytes) -> None:
        if isinstance(origin, zenoh.Query):
            self._reply_err(origin, e)
        else:
            self._publish_error(e, payload, base=origin)

    def _deliver(self, item: tuple[Any, str, bytes, Any]) -> None:
        """The engine's answer (or refusal) of a step this endpoint submitted."""
        origin, key, payload, fut = item
        self._pending -= 1
        shard = shard_in(key) if self.fleet is not None else None
        if shard is not None:
            self._shard_pending[shard] -= 1
        # the error read, not raised: raised here, its traceback would hold this frame, which
        # holds the future, which holds the error (a cycle per error, for the collector)
        error = fut.exception()
        if error is not None:
            if not isinstance(error, ProtocolError):  # logged as the HTTP face logs it
                self._log("answer", "unhandled error answering a zenoh step", exc_info=error)
                error = _internal()
            self._refuse(origin, error, payload)
            if isinstance(origin, zenoh.Query):
                origin.drop()
            return
        answer = fut.result()
        try:
            if shard is not None:
                self._shard_episodes[shard].add(answer.response["episode_id"])
            if isinstance(origin, zenoh.Query):
                origin.reply(key, answer.body, encoding=answer.content_type, express=True,
                             congestion_control=STEP_CONGESTION)
            else:
                self._put(self.keys.action if self._action else f"{origin}/action",
                          answer.body, answer.content_type, self._action)
            self.runtime.engine.delivered(answer)
            self._publish_diagnostics(answer.response, base_of(key))
        finally:
            if isinstance(origin, zenoh.Query):
                origin.drop()

    def _put(self, key: str, body: bytes, encoding: str, publisher: Any) -> None:
        if publisher is not None:
            publisher.put(body, encoding=encoding)
        else:
            assert self._session is not None
            self._session.put(key, body, encoding=encoding, express=True,
                              congestion_control=STEP_CONGESTION)

    def _step_query(self, step: _Step) -> bool:
        query = step.origin
        key = str(query.key_expr)
        moved = self._not_owner(key)
        if moved is not None:  # the shard left since the screen
            if step.held:
                self.runtime.engine.release()
            self._reply_err(query, moved)
            return False
        return self._submit(query, key, _bytes(query.payload), _encoding(query.encoding),
                            query.attachment, step.arrival, step.held)

    def _request_sample(self, step: _Step) -> bool:
        sample = step.origin
        key = str(sample.key_expr)
        moved = self._not_owner(key)
        if moved is not None:
            if step.held:
                self.runtime.engine.release()
            self._publish_error(moved, _bytes(sample.payload), base_of(key))
            return False
        self._submit(base_of(key), key, _bytes(sample.payload), _encoding(sample.encoding),
                     sample.attachment, step.arrival, step.held)
        return False

    def _publish_error(self, e: ProtocolError, payload: bytes, base: str) -> None:
        self._count_error(e)
        body = error_body(e, **_peek_ids(payload))
        self._put(f"{base}/action", encode_body(body), JSON_TYPE, self._action)

    def _publish_diagnostics(self, r: dict[str, Any], base: str) -> None:
        """For monitors: JSON whatever the request's encoding (a retry publishes again)."""
        d = {"episode_id": r["episode_id"], "t": r["t"], "intervened": r["intervened"],
             "source": r["source"], **r["diagnostics"]}
        self._put(f"{base}/diagnostics", encode_body(d), JSON_TYPE,
                  self._diagnostics)

    def _overloaded(self) -> ProtocolError:
        return OverloadedError(f"more than {self.settings.max_pending} requests are waiting",
                          retry_after=1.0)

    def _overloaded_query(self, query: zenoh.Query) -> None:
        self._reply_err(query, self._overloaded())

    def _model_query(self, query: zenoh.Query) -> None:
        if not self._authorized(query.attachment):
            self._reply_err(query, self._unauthorized())
            return
        self._reply(query, str(query.key_expr), self.runtime.model_info())

    def _health_query(self, query: zenoh.Query) -> None:
        rt = self.runtime
        ok, why = rt.health()
        if not ok:
            self._reply_err(query, ProtocolError(503, "not_ready", why))
            return
        if rt.tokens is not None and self._client(query.attachment) is None:
            self._reply(query, str(query.key_expr), {"status": "ready"})
            return
        info: dict[str, Any] = {"status": "ready", "bundle": rt.bundle.name,
                                "episodes": len(rt.store)}
        if self.fleet is not None:
            info |= {"fleet": self.settings.fleet, "worker": self.worker_id,
                     "shards": sorted(self.fleet.serving)}
        self._reply(query, str(query.key_expr), info)

    def _episode_query(self, query: zenoh.Query) -> None:
        key = str(query.key_expr)
        m = self._episode_key.match(key)
        try:
            if not self._authorized(query.attachment):
                raise self._unauthorized()
            if m is None or not re.fullmatch(EPISODE_ID_PATTERN, m.group(1)):
                raise ProtocolError(422, "invalid_episode_id",
                                    "ids are 1 to 64 of [A-Za-z0-9_.-]", "id")
            eid = m.group(1)
            secret = _bytes(query.payload).decode(errors="replace") or None  # episode_secret
            store, client = self.runtime.store, self._client(query.attachment)
            data = (store.end(eid, secret, client) if m.group(2)
                    else store.get(eid, secret, client))
        except ProtocolError as e:
            self._reply_err(query, e)
            return
        self._reply(query, key, data)


class NotOwnerError(ProtocolError):
    """503 `not_owner`: a fleet step reached a worker its shard just left; nothing changed."""

    def __init__(self, message: str) -> None:
        super().__init__(503, "not_owner", message)


def _direct(enqueue: Callable[[str, Any], None], kind: str) -> zenoh.handlers.Callback:
    """A declaration's callback run on zenoh's own thread (`indirect=False`): it only screens
    and enqueues. zenoh-python's default starts a Python thread per declaration, six a shard:
    a worker taking over a third of 64 shards started about 130 threads on the thread that
    also delivers its other robots' answers, which then came late."""
    return zenoh.handlers.Callback(lambda obj: enqueue(kind, obj), indirect=False)


def _encoding(e: zenoh.Encoding | None) -> str | None:
    return None if e is None else str(e)


def _internal() -> ProtocolError:
    return ProtocolError(500, "internal", "internal error; the episode was not changed")
