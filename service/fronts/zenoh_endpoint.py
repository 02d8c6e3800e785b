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

served by the shard's owner only (service/fronts/zenoh_fleet.py). Why the shard in the key
rather than every worker declaring skeptic/*/step and answering only its own robots: zenoh then
routes each request to the one owner, with no fan-out to workers that would drop it, no worker
that must decide to stay silent, and a client that computes k itself needs no directory.

Payloads are JSON or msgpack: the zenoh encoding says which if it is set, else the first byte
does (a msgpack map marker is msgpack; '{', and anything else, JSON). Answers use the request's
encoding; errors are the JSON error body of HTTP (service/fronts/zenoh_replies.py).

Zenoh runs the callbacks on its own network threads (`indirect=False`: no Python thread per
declaration); they stamp a step's arrival, screen it and enqueue. The screen, the parse and the
submit are the step front's, the HTTP face's too (service/fronts/step_front.py): a step the
screen refuses (its token, its size, a shard not served here, a default-deadline step that
admission would refuse now), or one that finds the inbox full, is refused there and then,
before it is queued or parsed, so that a refusal does not wait behind the answers the worker is
sending.
One worker thread takes requests in the order they were enqueued, runs the filter and replies or
publishes, so that a slow step never stalls zenoh's network threads. Order holds per key (a
declaration's callbacks run on the network task of the link they came in on, in arrival order);
between keys, say a pub/sub request and a query sent right after it, the two may enqueue in either
order, so a client ends an episode only after its steps were answered (clients.transport.loop does).
A Query object stays valid after its callback returns: the worker replies and then drops it, which
finalises the query for the querier (a query dropped without a reply ends with no answer, never with
a hang).
"""

from __future__ import annotations

import atexit
import collections
import contextlib
import logging
import queue
import re
import threading
import time
import weakref
from concurrent.futures import Future
from typing import Any, NamedTuple

import zenoh

from service.engine.runner import Answer
from service.fronts.runtime import Runtime
from service.fronts.step_front import Admitted, queue_full
from service.fronts.zenoh_fleet import FleetMember
from service.fronts.zenoh_replies import ATTACHMENT, Replies
from service.fronts.zenoh_session import (
    STEP_CONGESTION,
    ZenohSettings,
    encoding_of,
    on_zenoh_thread,
    payload_of,
    session_config,
)
from service.ops.logs import RateLimitedLog
from service.wire.errors import ProtocolError
from service.wire.names import KEY_ROOT, Keys, base_of, fleet_prefix, shard_in

log = logging.getLogger("skeptic.zenoh")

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


class _Step(NamedTuple):
    """A step query or request sample as the callback screened it."""

    origin: Any
    """The zenoh.Query or zenoh.Sample."""
    payload: bytes
    """Its body, copied out of zenoh once."""
    admitted: Admitted
    """Its client, arrival and held place (the front's screen)."""


class ZenohEndpoint(Replies, FleetMember):
    """A zenoh session serving one Runtime beside (or instead of) HTTP."""

    def __init__(self, runtime: Runtime, settings: ZenohSettings) -> None:
        self.runtime = runtime
        self.front = runtime.front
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
            s.declare_queryable(k.step, on_zenoh_thread(self._enqueue, "step"), complete=True),
            s.declare_queryable(k.model, on_zenoh_thread(self._enqueue, "model"), complete=True),
            s.declare_queryable(k.health, on_zenoh_thread(self._enqueue, "health"), complete=True),
            s.declare_queryable(f"{k.episodes}/*", on_zenoh_thread(self._enqueue, "episode")),
            s.declare_queryable(f"{k.episodes}/*/end", on_zenoh_thread(self._enqueue, "episode")),
            s.declare_subscriber(k.request, on_zenoh_thread(self._enqueue, "request")),
        ]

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
                self._refuse_here(kind, obj, queue_full(self.settings.max_pending))
                return
            kind = "overloaded_query"
        elif kind in ("step", "request"):
            obj = self._screen(kind, obj)
            if obj is None:
                return
        self._inbox.put((kind, obj))

    def _screen(self, kind: str, obj: Any) -> _Step | None:
        """The front's screen of a step, before the queue: None when it was refused here (the
        refusal sent)."""
        arrival = time.perf_counter()
        payload = payload_of(obj.payload)
        admitted = self.front.screen(payload_of(obj.attachment), payload, arrival,
                                     moved=self._not_owner(str(obj.key_expr)), where=ATTACHMENT)
        if isinstance(admitted, Admitted):
            return _Step(obj, payload, admitted)
        self._refuse_here(kind, obj, admitted, payload)
        return None

    def _refuse_here(self, kind: str, obj: Any, e: ProtocolError,
                     payload: bytes | None = None) -> None:
        """A step refused on the callback's thread: the error reply, or on `action`."""
        if kind == "step":
            try:
                self._reply_err(obj, e)
            finally:
                obj.drop()
        else:
            self._publish_error(e, payload_of(obj.payload) if payload is None else payload,
                                base_of(str(obj.key_expr)))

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

    def _submit(self, origin: Any, key: str, step: _Step, encoding: str | None) -> bool:
        """Hand one step to the engine by the front (its shard's ownership looked at again: it
        may have left while the step waited); its answer comes back to this thread as an
        "answer" item. Returns False when it was refused at once (the refusal is already
        sent)."""
        out = self.front.submit(step.admitted, step.payload, encoding, sniff=True,
                                moved=self._not_owner(key))
        if not isinstance(out, Future):
            self._refuse(origin, out, step.payload)
            return False
        self._pending += 1
        shard = shard_in(key) if self.fleet is not None else None
        if shard is not None:
            self._shard_pending[shard] += 1
        payload = step.payload
        out.add_done_callback(lambda f: self._inbox.put(("answer", (origin, key, payload, f))))
        return True

    def _refuse(self, origin: Any, e: BaseException, payload: bytes) -> None:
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
        answer = self.front.finish(fut)
        if not isinstance(answer, Answer):
            self._refuse(origin, answer, payload)
            if isinstance(origin, zenoh.Query):
                origin.drop()
            return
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

    def _step_query(self, step: _Step) -> bool:
        query = step.origin
        return self._submit(query, str(query.key_expr), step, encoding_of(query.encoding))

    def _request_sample(self, step: _Step) -> bool:
        sample = step.origin
        key = str(sample.key_expr)
        self._submit(base_of(key), key, step, encoding_of(sample.encoding))
        return False
