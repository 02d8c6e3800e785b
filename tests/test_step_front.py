"""The one way in for a step (service/fronts/step_front.py), through every face of one process:
the HTTP fast path (the parser's callbacks, driven in process), the ASGI route and zenoh (query
and pub/sub, a real session on loopback). The same bad step gets the same refusal (status, code,
text, field) whichever face it came through, a header naming another episode than the body is
refused by the front whoever hands it the header, and overload is refused by each face with the
same words. No timed assertions."""

from __future__ import annotations

import json
import queue
import time
from collections.abc import Iterator
from concurrent.futures import Future, wait
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import msgpack
import pytest
import zenoh
from fastapi.testclient import TestClient

from clients.launch import free_port
from clients.transport.zenoh import client_config
from service.engine.admission import OverloadedError
from service.fronts.app import create_app
from service.fronts.http_protocol import Reply
from service.fronts.runtime import Runtime
from service.fronts.settings_sources import settings_of
from service.fronts.step_front import Admitted, refusal_json
from service.fronts.step_route import StepRoute
from service.fronts.zenoh_endpoint import ZenohEndpoint
from service.fronts.zenoh_replies import error_json
from service.fronts.zenoh_session import ZenohSettings
from service.wire.errors import ProtocolError
from service.wire.names import EPISODE_HEADER, JSON_TYPE, MSGPACK_TYPE
from tests.conftest import TOY, step_body

pytestmark = pytest.mark.timeout(120)

TOKEN = "token-step-front-123456"
MAX_BODY = 4096
"""Small, so an oversized body is cheap to send."""

Refusal = tuple[int, str, str, str | None]
"""status, code, message, field: what a client reads of a refusal."""


@dataclass
class Faces:
    runtime: Runtime
    http: TestClient
    route: StepRoute
    endpoint: ZenohEndpoint
    session: zenoh.Session
    actions: queue.Queue[bytes]


@pytest.fixture(scope="module")
def faces(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Faces]:
    tokens = tmp_path_factory.mktemp("tokens") / "tokens"
    tokens.write_text(f"lab {TOKEN}\n")
    rt = Runtime(settings_of(bundle=TOY, token_file=tokens, max_body_bytes=MAX_BODY))
    app = create_app(rt)
    http = TestClient(app, raise_server_exceptions=False)
    http.__enter__()  # warms the runtime up
    route = app.step_route
    assert route is not None
    where = f"tcp/127.0.0.1:{free_port()}"
    ep = ZenohEndpoint(rt, ZenohSettings(listen=(where,))).start()
    session = zenoh.open(client_config([where], mode="peer"))
    actions: queue.Queue[bytes] = queue.Queue()
    sub = session.declare_subscriber("skeptic/robot/action",
                                     lambda s: actions.put(s.payload.to_bytes()))
    try:
        yield Faces(rt, http, route, ep, session, actions)
    finally:
        sub.undeclare()
        session.close()
        ep.stop()
        http.__exit__(None, None, None)


def _read(status: int, body: bytes) -> Refusal:
    e = json.loads(body)["error"]
    return status, e["code"], e["message"], e["field"]


def asgi(f: Faces, body: bytes, token: str | None = TOKEN, **headers: str) -> Refusal:
    headers = {"content-type": JSON_TYPE, **headers}
    if token:
        headers["authorization"] = f"Bearer {token}"
    r = f.http.post("/step", content=body, headers=headers)
    return _read(r.status_code, r.content)


def fast_reply(f: Faces, body: bytes, token: str | None = TOKEN, **headers: str) -> Reply:
    """What the fast path writes, driven as the HTTP server drives it (service/fronts/
    http_protocol.py): the screen, the rest of the work if it passed, the answer."""
    h = {b"content-type": JSON_TYPE.encode(),
         **{k.replace("_", "-").lower().encode(): v.encode() for k, v in headers.items()}}
    if token:
        h[b"authorization"] = f"Bearer {token}".encode()
    out: Any = f.route._fast(h, body, time.perf_counter())
    if not isinstance(out, Reply | Future):
        out = out()
    if isinstance(out, Future):
        wait([out], timeout=10)
        out = f.route._finish(out)
    assert isinstance(out, Reply)
    return out


def fast(f: Faces, body: bytes, token: str | None = TOKEN, **headers: str) -> Refusal:
    reply = fast_reply(f, body, token, **headers)
    return _read(reply.status, reply.body)


def zenoh_query(f: Faces, body: bytes, token: str | None = TOKEN) -> Refusal:
    replies: queue.Queue[tuple[bool, bytes]] = queue.Queue()

    def on_reply(r: zenoh.Reply) -> None:
        ok = r.ok is not None
        replies.put((ok, (r.ok if ok else r.err).payload.to_bytes()))

    kw: dict[str, Any] = {"payload": body, "encoding": JSON_TYPE, "timeout": 10.0}
    if token:
        kw["attachment"] = f"Bearer {token}".encode()
    f.session.get("skeptic/robot/step", zenoh.handlers.Callback(on_reply, indirect=False), **kw)
    ok, payload = replies.get(timeout=11)
    assert not ok, payload
    status = json.loads(payload)["status"]
    return _read(status, payload)


def zenoh_pubsub(f: Faces, body: bytes, token: str | None = TOKEN) -> Refusal:
    while not f.actions.empty():
        f.actions.get_nowait()
    kw: dict[str, Any] = {"encoding": JSON_TYPE}
    if token:
        kw["attachment"] = f"Bearer {token}".encode()
    f.session.put("skeptic/robot/request", body, **kw)
    payload = f.actions.get(timeout=10)
    return _read(json.loads(payload)["status"], payload)


def every_face(f: Faces, body: bytes, token: str | None = TOKEN) -> dict[str, Refusal]:
    return {"asgi": asgi(f, body, token), "fast": fast(f, body, token),
            "zenoh query": zenoh_query(f, body, token),
            "zenoh pub/sub": zenoh_pubsub(f, body, token)}


BAD: dict[str, bytes] = {
    "malformed": b'{"episode_id": "front-1", "t": 0, ',
    "out_of_bounds": json.dumps(step_body("front-2", action=(3.0, 0.0))).encode(),
    "wrong_shape": json.dumps(step_body("front-3") | {"observation": {"state": [1.0]}}).encode(),
    "unknown_filter": json.dumps(step_body("front-4", filter="magic")).encode(),
    "bad_id": json.dumps(step_body("bad id!")).encode(),
    "oversized": json.dumps(step_body("front-5")).encode().ljust(MAX_BODY + 1),
}


@pytest.mark.parametrize("name", sorted(BAD))
def test_a_bad_step_gets_the_same_refusal_from_every_face(faces: Faces, name: str) -> None:
    seen = every_face(faces, BAD[name])
    assert len(set(seen.values())) == 1, seen
    status, code, message, _ = seen["asgi"]
    assert 400 <= status < 500 and code and message
    if name == "oversized":
        assert (status, code, message) == (413, "too_large",
                                           f"body of {MAX_BODY + 1} bytes exceeds {MAX_BODY}")
    assert faces.runtime.engine._screened == 0  # every place held by the screen given back
    assert len(faces.runtime.store) == 0  # a refused step changes nothing


def test_a_missing_token_is_refused_alike_and_zenoh_says_where_the_token_goes(
        faces: Faces) -> None:
    seen = every_face(faces, json.dumps(step_body("front-token")).encode(), token=None)
    http = seen["asgi"]
    assert http == seen["fast"] == (401, "unauthorized", "a valid bearer token is required", None)
    for z in (seen["zenoh query"], seen["zenoh pub/sub"]):
        assert z == (401, "unauthorized", f"{http[2]} (as the zenoh attachment)", None)


def test_a_header_naming_another_episode_is_refused_by_the_front(faces: Faces) -> None:
    """A proxy routed the step by its X-Episode-Id: naming another episode than the body, it may
    have reached a worker that does not own it. The HTTP face hands the front the header; any
    face that hands it one gets the same refusal, worded alike (zenoh routes by its key and has
    no such header, so its wording is checked on the front's refusal)."""
    rt = faces.runtime
    body = json.dumps(step_body("front-routed")).encode()
    want = (400, "episode_header_mismatch",
            f"{EPISODE_HEADER} names another episode than the body's episode_id (the proxy "
            "routed the step by the header)", "episode_id")
    header = {EPISODE_HEADER: "another"}
    assert asgi(faces, body, **header) == fast(faces, body, **header) == want
    # the front itself, with each face's inputs: HTTP's named content type, zenoh's sniffed one
    for ctype, sniff in ((JSON_TYPE, False), (None, True)):
        step = rt.front.screen(f"Bearer {TOKEN}".encode(), body, time.perf_counter())
        assert isinstance(step, Admitted) and step.held and rt.engine._screened == 1
        e = rt.front.submit(step, body, ctype, sniff=sniff, episode_header="another")
        assert isinstance(e, ProtocolError) and rt.engine._screened == 0
        assert _read(e.status, refusal_json(e)) == want
        assert _read(json.loads(error_json(e))["status"], error_json(e)) == want
    assert len(rt.store) == 0
    ok = fast_reply(faces, body, **{EPISODE_HEADER: "front-routed"})
    assert ok.status == 200 and json.loads(ok.body)["episode_id"] == "front-routed"


def test_overload_is_refused_by_every_face_before_the_parse(
        faces: Faces, monkeypatch: pytest.MonkeyPatch) -> None:
    rt = faces.runtime
    monkeypatch.setattr(rt.engine, "precheck", lambda hold=False, count=True: OverloadedError(
        "at capacity (test)", retry_after=0.3))
    episodes = len(rt.store)
    body = msgpack.packb(step_body("front-busy"))
    seen = every_face(faces, body)  # msgpack sent as JSON: refused before anything reads it
    assert set(seen.values()) == {(503, "overloaded", "at capacity (test)", None)}, seen
    r = faces.http.post("/step", content=body, headers={
        "content-type": MSGPACK_TYPE, "authorization": f"Bearer {TOKEN}"})
    assert r.status_code == 503 and r.headers["retry-after"] == "1"
    reply = fast_reply(faces, body)
    assert reply.status == 503 and dict(reply.headers)[b"retry-after"] == b"1"
    # a step naming a deadline of its own is decided on it, after the parse (the engine is idle)
    own = json.dumps(step_body("front-own", deadline_ms=500.0)).encode()
    assert fast_reply(faces, own).status == 200
    assert rt.engine._screened == 0 and len(rt.store) == episodes + 1
    monkeypatch.undo()
    rt.store.forget({"front-own"})


def test_a_face_is_only_its_transport() -> None:
    """No face words a refusal or screens a step itself: each imports the front for that, and
    none builds a ProtocolError of its own for a step."""
    fronts = Path(__file__).resolve().parents[1] / "service" / "fronts"
    for face in ("step_route.py", "zenoh_endpoint.py"):
        text = (fronts / face).read_text()
        assert "service.fronts.step_front" in text, face
        assert "ProtocolError(" not in text and "precheck(" not in text, face
        assert "self.decode(" not in text and "runtime.submit(" not in text, face
