"""The zenoh transport: the service's queryable, or the request -> action pub/sub pair.

    t = ZenohTransport("tcp/127.0.0.1:7447", robot="robot", path="pubsub")

The key expressions are service.wire.names.Keys (skeptic/<robot>/...), the service's own. With
`fleet="NAME"` they are the robot's keys in that sharded fleet
(skeptic/fleet/NAME/shard/<k>/<robot>/..., k = service.wire.names.shard_of(robot)): zenoh routes
each request to whichever worker owns the shard now, so the client needs no list of workers.

`path="query"` sends each step as a get on skeptic/<robot>/step: one request, one reply (or an
error reply), finalised by the service. `path="pubsub"` publishes on skeptic/<robot>/request and
matches the answer on skeptic/<robot>/action by (episode_id, t): one message each way, the path
for a 15 Hz loop. A pub/sub message can be lost (say across a reconnection); `step` then sends
the same t again, which the service answers from its stored response without stepping twice.

Session: explicit endpoints only, multicast scouting off. mode "peer" (default) connects to the
given endpoint (a service that listens, or a router if the service can reach this peer);
"client" goes through a router. Zenoh's callbacks only complete a Pending; nothing blocks there.
"""

from __future__ import annotations

import atexit
import contextlib
import json
import threading
import time
import weakref
from collections.abc import Mapping, Sequence
from typing import Any

import zenoh

from clients.http import ServiceError
from clients.transport.base import Pending, Transport, TransportError, wire_request
from service.wire.codec import content_type_of as protocol_content_type
from service.wire.codec import decode_body, encode_body
from service.wire.errors import ProtocolError
from service.wire.names import JSON_TYPE, MSGPACK_TYPE, Keys

PATHS: tuple[str, ...] = ("pubsub", "query")
STEP_CONGESTION = zenoh.CongestionControl.DROP
"""Steps go droppable both ways (the service answers them so too): `_get`."""
MODES: tuple[str, ...] = ("peer", "client")


_OPEN: weakref.WeakSet[ZenohTransport] = weakref.WeakSet()


def _close_open_sessions() -> None:
    for t in list(_OPEN):
        t.close()


# zenoh runs Python callbacks on non-daemon threads that live until their session closes, so an
# unclosed session would make the interpreter wait forever at exit. threading's own exit hook
# runs before that wait (plain atexit runs after it).
getattr(threading, "_register_atexit", atexit.register)(_close_open_sessions)


def client_config(connect: Sequence[str], *, mode: str = "peer", listen: Sequence[str] = (),
                  multicast: bool = False, connect_timeout: float = 10.0) -> zenoh.Config:
    """Explicit endpoints; retry a connection quickly (a service may still be starting)."""
    if mode not in MODES:
        raise ValueError(f"zenoh mode {mode!r} is not one of {MODES}")
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps(mode))
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    if mode == "peer" and (listen or not multicast):
        c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    c.insert_json5("scouting/multicast/enabled", json.dumps(bool(multicast)))
    c.insert_json5("connect/retry",
                   '{"period_init_ms": 100, "period_max_ms": 1000, "period_increase_factor": 2}')
    if mode == "client":
        c.insert_json5("connect/timeout_ms", str(int(connect_timeout * 1000)))
    # as the service's (service.fronts.zenoh_session.ZenohSettings): a link that cannot take a
    # message that may not be dropped for 1 s is closed (zenoh's default: 5 s); a droppable one
    # (a step) waits 1 ms for room at most
    congestion = "transport/link/tx/queue/congestion_control"
    c.insert_json5(f"{congestion}/block/wait_before_close", "1000000")
    c.insert_json5(f"{congestion}/drop/wait_before_drop", "1000")
    return c


def content_type_of(encoding: str | None, payload: bytes) -> str:
    """The protocol's sniffing; an answer in an encoding it does not name is read as JSON."""
    try:
        return protocol_content_type(encoding, payload)
    except ProtocolError:
        return JSON_TYPE


def _decode(payload: bytes, encoding: Any) -> Any:
    try:
        return decode_body(payload, content_type_of(str(encoding), payload))
    except ProtocolError as e:
        raise TransportError(f"undecodable answer: {e}") from e


def service_error(body: Any) -> ServiceError | None:
    """The service's error body (with its HTTP status) as the exception clients already catch."""
    if not isinstance(body, dict) or not isinstance(body.get("error"), dict):
        return None
    err = body["error"]
    return ServiceError(int(body.get("status", 500)), str(err.get("code", "error")),
                        str(err.get("message", "")), err.get("field"))


class ZenohTransport(Transport):
    name = "zenoh"

    def __init__(
        self,
        endpoint: str | Sequence[str],
        *,
        robot: str = "robot",
        path: str = "pubsub",
        mode: str = "peer",
        msgpack: bool = False,
        packed_arrays: bool = True,
        timeout: float = 30.0,
        connect_timeout: float = 15.0,
        resend_after: float = 1.0,
        token: str | None = None,
        multicast: bool = False,
        wait_ready: bool = True,
        fleet: str | None = None,
    ) -> None:
        if path not in PATHS:
            raise ValueError(f"zenoh path {path!r} is not one of {PATHS}")
        self.endpoints = [endpoint] if isinstance(endpoint, str) else list(endpoint)
        self.robot, self.path, self.mode = robot, path, mode
        self.content_type = MSGPACK_TYPE if msgpack else JSON_TYPE
        self.packed_arrays = packed_arrays
        self.timeout = timeout
        self.resend_after = resend_after
        self.attachment = f"Bearer {token}".encode() if token else None
        self.fleet = fleet
        self.keys = Keys.in_fleet(fleet, robot) if fleet else Keys.for_robot(robot)
        self._lock = threading.Lock()
        self._pending: dict[tuple[str, int], Pending] = {}
        self._publisher: zenoh.Publisher | None = None
        self._subscriber: zenoh.Subscriber | None = None
        self.unmatched = 0
        """Answers on the action key that no outstanding request of ours was waiting for."""
        try:
            self.session = zenoh.open(client_config(self.endpoints, mode=mode, multicast=multicast,
                                                    connect_timeout=connect_timeout))
        except zenoh.ZError as e:
            raise TransportError(f"zenoh: cannot open a session to {self.endpoints}: {e}") from e
        _OPEN.add(self)
        try:
            if path == "pubsub":
                self._publisher = self.session.declare_publisher(
                    self.keys.request, encoding=self.content_type, express=True,
                    congestion_control=STEP_CONGESTION)
                self._subscriber = self.session.declare_subscriber(self.keys.action,
                                                                   self._on_action)
            if wait_ready:
                self.wait_ready(connect_timeout)
        except BaseException:
            self.close()
            raise

    # -- plumbing ------------------------------------------------------------------------------

    def _encode(self, request: Mapping[str, Any]) -> bytes:
        binary = self.content_type == MSGPACK_TYPE
        return encode_body(wire_request(request, packed=self.packed_arrays, binary=binary),
                           self.content_type)

    def _get(self, key: str, payload: bytes | None, timeout: float,
             congestion: zenoh.CongestionControl | None = None) -> Pending:
        """One get whose first reply completes the Pending; finalised without one: an error.
        A step is sent droppable (`congestion`): zenoh's default for a query is to block, and
        a router forwarding it to a worker that stopped reading would then hold up the robot's
        other traffic for up to `wait_before_close`; a dropped step is a missed tick."""
        pending = Pending()

        def on_reply(reply: zenoh.Reply) -> None:
            if reply.ok is not None:
                try:
                    pending.set_result(_decode(reply.ok.payload.to_bytes(), reply.ok.encoding))
                except TransportError as e:
                    pending.set_error(e)
                return
            raw = reply.err.payload.to_bytes()
            try:
                err = service_error(_decode(raw, reply.err.encoding))
            except TransportError:
                err = None
            pending.set_error(err or TransportError(
                f"zenoh get {key}: {raw.decode(errors='replace')[:200]}"))

        def on_final() -> None:
            pending.set_error(TransportError(
                f"zenoh get {key}: no answer (is a service serving {self.keys.base}/ "
                f"reachable at {', '.join(self.endpoints)}?)"))

        kw: dict[str, Any] = {"timeout": timeout, "express": True}
        if congestion is not None:
            kw["congestion_control"] = congestion
        if payload is not None:
            kw.update(payload=payload, encoding=self.content_type)
        if self.attachment is not None:
            kw["attachment"] = self.attachment
        # indirect=False: the callbacks run on zenoh's network thread; zenoh-python's default
        # starts a Python thread for every get, one a step (a fleet generator spent half its
        # CPU on it); these only decode an answer and complete the Pending
        self.session.get(key, zenoh.handlers.Callback(on_reply, on_final, indirect=False), **kw)
        return pending

    def _query(self, key: str, payload: bytes | None = None,
               timeout: float | None = None) -> dict[str, Any]:
        t = self.timeout if timeout is None else timeout
        return self._get(key, payload, t).result(t + 1.0)

    def _on_action(self, sample: zenoh.Sample) -> None:
        """Runs on a zenoh thread: decode and complete the matching Pending, nothing more."""
        try:
            body = _decode(sample.payload.to_bytes(), sample.encoding)
        except TransportError:
            self.unmatched += 1
            return
        if not isinstance(body, dict):
            self.unmatched += 1
            return
        key = (body.get("episode_id"), body.get("t"))
        with self._lock:
            pending = self._pending.pop(key, None)  # type: ignore[arg-type]
        if pending is None:
            self.unmatched += 1  # a late answer after a resend, or another client's
            return
        err = service_error(body)
        if err is not None:
            pending.set_error(err)
        else:
            pending.set_result(body)

    def _forget_stale(self, now: float) -> None:
        """Requests never answered (lost, or refused without ids) are dropped after a while."""
        horizon = now - max(60.0, 2 * self.timeout)
        for k in [k for k, p in self._pending.items() if p.sent < horizon]:
            self._pending.pop(k).set_error(TransportError("no answer on the action key"))

    # -- Transport -----------------------------------------------------------------------------

    def submit(self, request: Mapping[str, Any]) -> Pending:
        payload = self._encode(request)
        if self.path == "query":
            return self._get(self.keys.step, payload, self.timeout, STEP_CONGESTION)
        key = (str(request["episode_id"]), int(request["t"]))
        with self._lock:
            self._forget_stale(time.perf_counter())
            pending = self._pending.get(key)
            if pending is None:
                pending = self._pending[key] = Pending()
        assert self._publisher is not None
        if self.attachment is not None:
            self._publisher.put(payload, attachment=self.attachment)
        else:
            self._publisher.put(payload)
        return pending

    def step(self, request: Mapping[str, Any], timeout: float | None = None) -> dict[str, Any]:
        """Blocking step; on the pub/sub path the same t is sent again every `resend_after`."""
        total = self.timeout if timeout is None else timeout
        if self.path == "query":
            return self._get(self.keys.step, self._encode(request), total,
                             STEP_CONGESTION).result(total + 1.0)
        deadline = time.perf_counter() + total
        while True:
            pending = self.submit(request)
            left = deadline - time.perf_counter()
            if pending.wait(min(self.resend_after, max(left, 0.0))):
                return pending.result(0)
            if time.perf_counter() >= deadline:
                raise TransportError(f"no answer on {self.keys.action} within {total:.3g} s")

    def end(self, episode_id: str) -> dict[str, Any]:
        return self._query(self.keys.episode(episode_id, end=True))

    def episode(self, episode_id: str) -> dict[str, Any]:
        return self._query(self.keys.episode(episode_id))

    def model(self) -> dict[str, Any]:
        return self._query(self.keys.model)

    def health(self, timeout: float = 1.0) -> dict[str, Any]:
        return self._query(self.keys.health, timeout=timeout)

    def wait_ready(self, timeout: float) -> dict[str, Any]:
        """Poll skeptic/<robot>/health until the service answers ready (connections and
        declarations take a moment to propagate after the session opens)."""
        deadline = time.perf_counter() + timeout
        last: Exception | None = None
        while time.perf_counter() < deadline:
            try:
                info = self.health(timeout=min(1.0, max(deadline - time.perf_counter(), 0.05)))
                if self.path == "pubsub":
                    self._await_route(deadline)
                return info
            except (TransportError, ServiceError) as e:
                last = e
                time.sleep(0.1)
        raise TransportError(f"zenoh: no ready service on {self.keys.health} at "
                             f"{', '.join(self.endpoints)} after {timeout:.3g} s ({last})")

    def _await_route(self, deadline: float) -> None:
        """The publisher knows of the service's subscriber, so the first request is not lost."""
        assert self._publisher is not None
        while not self._publisher.matching_status.matching and time.perf_counter() < deadline:
            time.sleep(0.02)

    def close(self) -> None:
        with self._lock:
            for p in self._pending.values():
                p.set_error(TransportError("transport closed"))
            self._pending.clear()
        for d in (self._subscriber, self._publisher):
            if d is not None:
                with contextlib.suppress(zenoh.ZError):
                    d.undeclare()
        self._subscriber = self._publisher = None
        if getattr(self, "session", None) is not None:
            self.session.close()
            self.session = None  # type: ignore[assignment]
        _OPEN.discard(self)
