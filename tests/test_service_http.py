"""HTTP end to end on the toy bundle: the happy path, sequencing, every refusal, limits, auth."""

from __future__ import annotations

import contextlib
import gc
import json
from collections.abc import Callable, Iterator
from concurrent.futures import Future, wait
from pathlib import Path
from typing import Any

import msgpack
import numpy as np
import pytest
from fastapi.testclient import TestClient

from service.engine.admission import OverloadedError
from service.engine.audit import read_episode
from service.fronts.app import create_app
from service.fronts.http_protocol import Reply
from service.fronts.runtime import Runtime
from service.fronts.settings_sources import settings_of
from service.wire.codec import decode_body, encode_body
from service.wire.errors import ProtocolError
from service.wire.names import JSON_TYPE
from service.wire.schema import StepResponse, encode_array
from tests.conftest import TOY, step_body


def post(c: TestClient, body: object, headers: dict[str, str] | None = None):
    h = {"content-type": "application/json", **(headers or {})}
    return c.post("/step", content=json.dumps(body), headers=h)


def episode(c: TestClient, eid: str = "ep-1") -> dict:
    r = c.get(f"/episodes/{eid}")
    assert r.status_code == 200, r.text
    return r.json()


def test_step_answers_with_the_schema(client: TestClient) -> None:
    r = post(client, step_body(filter="pessimistic"))
    assert r.status_code == 200, r.text
    resp = StepResponse.model_validate(r.json())
    assert resp.t == 0 and resp.source == "nominal" and not resp.intervened
    d = resp.diagnostics
    assert d.prediction_error is None and d.quantile is None
    assert d.radius == pytest.approx(0.5) and d.filter == "pessimistic"
    assert d.pessimistic_value == pytest.approx(np.hypot(-1.9, 0.15) - 1.5, abs=1e-5)
    assert resp.bundle == "toy" and resp.latency_ms > 0


def test_intervention_returns_the_safety_action(client: TestClient) -> None:
    r = post(client, step_body(state=(-1.3, 0.0), filter="pessimistic")).json()
    assert r["intervened"] and r["source"] == "safety"
    np.testing.assert_allclose(r["action"], [-1.0, 0.0], atol=1e-6)


def drive(c: TestClient, eid: str, n: int, filter: str = "pessimistic") -> list[dict]:
    out, x = [], -3.0
    for t in range(n):
        r = post(c, step_body(eid, t, state=(x, 0.5), filter=filter))
        assert r.status_code == 200, r.text
        out.append(r.json())
        x += 0.1 * out[-1]["action"][0]
    return out


def test_retry_returns_the_stored_answer_and_updates_aci_once(client: TestClient) -> None:
    drive(client, "ep-r", 4)
    before = episode(client, "ep-r")
    again = post(client, step_body("ep-r", 3, state=(5.0, 5.0)))  # a retry, even with new data
    assert again.json() == before["last_response"]
    after = episode(client, "ep-r")
    assert after["steps"] == before["steps"] == 4
    assert after["last_response"]["diagnostics"]["alpha"] == before["last_response"][
        "diagnostics"]["alpha"]


def test_stale_t_is_409_and_changes_nothing(client: TestClient) -> None:
    drive(client, "ep-s", 3)
    before = episode(client, "ep-s")
    r = post(client, step_body("ep-s", 1))
    assert r.status_code == 409
    assert r.json()["error"]["code"] == "stale_step" and r.json()["error"]["field"] == "t"
    assert episode(client, "ep-s") == before


def test_gap_reanchors_without_an_error(client: TestClient) -> None:
    drive(client, "ep-g", 3)
    r = post(client, step_body("ep-g", 7)).json()
    assert r["gap"] and not r["restarted"]
    assert r["diagnostics"]["prediction_error"] is None
    nxt = post(client, step_body("ep-g", 8, state=(-1.9, 0.15))).json()
    assert not nxt["gap"] and nxt["diagnostics"]["prediction_error"] is not None
    assert episode(client, "ep-g")["gaps"] == 1


def test_unknown_episode_with_t_above_zero_restarts_conservatively(client: TestClient) -> None:
    r = post(client, step_body("never-seen", 12)).json()
    assert r["restarted"] and r["t"] == 12
    assert r["diagnostics"]["radius"] == pytest.approx(0.5)  # q_max
    nxt = post(client, step_body("never-seen", 13, state=(-1.9, 0.15))).json()
    assert not nxt["restarted"]


def test_end_reports_miscoverage(client: TestClient) -> None:
    steps = drive(client, "ep-e", 30)
    r = client.post("/episodes/ep-e/end")
    assert r.status_code == 200
    s = r.json()
    assert s["steps"] == 30 and s["ended"]
    assert s["interventions"] == sum(x["intervened"] for x in steps)
    audit = read_episode(client.app.state.runtime.config.audit.log_dir, "ep-e")
    errs = [a["err"] for a in audit if a["err"] is not None]
    assert s["miscoverage"] == pytest.approx(np.mean(errs))
    assert client.get("/episodes/ep-e").status_code == 404
    assert client.post("/episodes/ep-e/end").status_code == 404


def test_msgpack_round_trip(client: TestClient) -> None:
    body = step_body("ep-m")
    body["observation"]["state"] = encode_array(np.array([-2.0, 0.15], np.float32), binary=True)
    r = client.post("/step", content=msgpack.packb(body),
                    headers={"content-type": "application/msgpack",
                             "accept": "application/msgpack"})
    assert r.status_code == 200
    data = msgpack.unpackb(r.content)
    assert data["episode_id"] == "ep-m" and len(data["action"]) == 2


def test_base64_array_in_json(client: TestClient) -> None:
    body = step_body("ep-b")
    body["observation"]["state"] = encode_array(np.array([-2.0, 0.15], np.float32))
    r = post(client, body)
    assert r.status_code == 200, r.text


def test_json_codec_agrees_with_the_standard_library() -> None:
    """orjson does the work; what it encodes and decodes is what json would. What its
    stricter grammar refuses stays refused (UTF-16: RFC 8259 JSON is UTF-8), and integers
    beyond int64 are refused rather than read as floats (tests/test_protocol_strict.py)."""
    doc = {"a": [1, 2.5, -0.0, 1e-300, 2**53 + 1], "s": "caf\u00e9 \u2713", "n": None, "b": True,
           "nested": {"x": [[1.0], []]}, "img": encode_array(np.arange(12, dtype=np.uint8))}
    raw = encode_body(doc)
    assert json.loads(raw) == doc and decode_body(raw, JSON_TYPE) == doc
    with pytest.raises(ProtocolError) as utf16:
        decode_body(json.dumps(doc).encode("utf-16"), JSON_TYPE)
    assert (utf16.value.status, utf16.value.code) == (400, "malformed_body")
    with pytest.raises(ProtocolError) as big:
        decode_body(b"[18446744073709551616]", JSON_TYPE)
    assert big.value.status == 422
    for value in (float("nan"), float("inf"), -float("inf")):
        with pytest.raises(ValueError, match="not JSON compliant"):
            encode_body({"diagnostics": {"value": [0.0, value]}})
        with pytest.raises(ValueError, match="not JSON compliant"):
            encode_body((value,))


def bad(**changes: object) -> dict:
    b = step_body("ep-bad", 1)
    b.update(changes)
    return b


BAD_BODIES = {
    "nan": (b'{"episode_id": "ep-bad", "t": 1, "observation": {"state": [NaN, 0]},'
            b' "nominal_action": [0, 0]}', 422, "non_finite"),
    "infinity": (b'{"episode_id": "ep-bad", "t": 1, "observation": {"state": [0, 0]},'
                 b' "nominal_action": [Infinity, 0]}', 422, "non_finite"),
    "huge-float": (b'{"episode_id": "ep-bad", "t": 1, "observation": {"state": [1e999, 0]},'
                   b' "nominal_action": [0, 0]}', 422, "non_finite"),
    "malformed": (b'{"episode_id": "ep-bad", "t": 1,', 400, "malformed_body"),
    "not-object": (b"[1, 2, 3]", 422, "invalid_request"),
    "t-beyond-64-bits": (b'{"episode_id": "ep-bad", "t": 18446744073709551616,'
                         b' "observation": {"state": [0, 0]}, "nominal_action": [0, 0]}',
                         422, "invalid_request"),
}


@pytest.mark.parametrize("name", list(BAD_BODIES))
def test_bad_raw_bodies(client: TestClient, name: str) -> None:
    drive(client, "ep-bad", 1)
    before = episode(client, "ep-bad")
    raw, status, code = BAD_BODIES[name]
    r = client.post("/step", content=raw, headers={"content-type": "application/json"})
    assert r.status_code == status, r.text
    assert r.json()["error"]["code"] == code
    assert set(r.json()["error"]) == {"code", "message", "field"}
    assert episode(client, "ep-bad") == before


BAD_REQUESTS = {
    "wrong-shape": (bad(observation={"state": [1.0, 2.0, 3.0]}), "observation.state"),
    "ragged": (bad(observation={"state": [[1.0], [2.0, 3.0]]}), "observation.state"),
    "strings": (bad(observation={"state": ["a", "b"]}), "observation.state"),
    "booleans": (bad(observation={"state": [True, False]}), "observation.state"),
    "wrong-dtype": (bad(observation={"state": encode_array(np.array([1, 2], np.uint8))}),
                    "observation.state"),
    "missing-key": (bad(observation={}), "observation"),
    "unknown-key": (bad(observation={"state": [-2.0, 0.0], "lidar": [1.0]}), "observation"),
    "obs-out-of-range": (bad(observation={"state": [50.0, 0.0]}), "observation.state"),
    "action-high": (bad(nominal_action=[1.5, 0.0]), "nominal_action"),
    "action-low": (bad(nominal_action=[0.0, -1.01]), "nominal_action"),
    "action-shape": (bad(nominal_action=[0.0]), "nominal_action"),
    "executed-out": (bad(executed_action=[2.0, 0.0]), "executed_action"),
    "bad-id": (bad(episode_id="has space"), "episode_id"),
    "long-id": (bad(episode_id="x" * 65), "episode_id"),
    "slash-id": (bad(episode_id="../etc"), "episode_id"),
    "negative-t": (bad(t=-1), "t"),
    "float-t": (bad(t=1.5), "t"),
    "string-t": (bad(t="2"), "t"),
    "unknown-filter": (bad(filter="magic"), "filter"),
    "extra-field": (bad(surprise=1), "surprise"),
    "bad-base64": (bad(observation={"state": {"dtype": "float32", "shape": [2],
                                              "data": "!!!"}}), "observation.state"),
    "short-bytes": (bad(observation={"state": {"dtype": "float32", "shape": [2],
                                               "data": "AAAA"}}), "observation.state"),
}


@pytest.mark.parametrize("name", list(BAD_REQUESTS))
def test_invalid_requests_are_422_and_change_nothing(client: TestClient, name: str) -> None:
    drive(client, "ep-bad", 1)
    before = episode(client, "ep-bad")
    body, field = BAD_REQUESTS[name]
    r = post(client, body)
    assert r.status_code == 422, r.text
    err = r.json()["error"]
    assert err["field"] == field, err
    assert err["message"]
    assert episode(client, "ep-bad") == before
    assert episode(client, "ep-bad")["steps"] == 1


def test_unsupported_media_type_is_415(client: TestClient) -> None:
    r = client.post("/step", content=b"episode_id=1", headers={"content-type": "text/plain"})
    assert r.status_code == 415 and r.json()["error"]["code"] == "unsupported_media_type"


def test_oversized_body_is_413(client: TestClient) -> None:
    big = b'{"pad": "' + b"x" * (4 * 1024 * 1024 + 10) + b'"}'
    r = client.post("/step", content=big, headers={"content-type": "application/json"})
    assert r.status_code == 413 and r.json()["error"]["code"] == "too_large"


def test_unknown_route_has_the_error_body(client: TestClient) -> None:
    r = client.get("/nowhere")
    assert r.status_code == 404 and r.json()["error"]["code"] == "not_found"
    r = client.get("/episodes/bad id")
    assert r.status_code == 422


def test_ttl_eviction_and_episode_cap(make_client: Callable[..., TestClient]) -> None:
    c = make_client(max_episodes=2, ttl=10.0)
    store = c.app.state.runtime.store
    now = [1000.0]
    store.clock = lambda: now[0]
    assert post(c, step_body("a")).status_code == 200
    assert post(c, step_body("b")).status_code == 200
    r = post(c, step_body("c"))
    assert r.status_code == 503 and r.json()["error"]["code"] == "too_many_episodes"
    assert c.get("/episodes/c").status_code == 404  # the refusal created nothing
    now[0] += 5.0
    assert post(c, step_body("a", 1, state=(-1.9, 0.15))).status_code == 200  # keeps a alive
    now[0] += 6.0  # b idle 11 s > TTL, a idle 6 s
    assert post(c, step_body("c")).status_code == 200
    assert c.get("/episodes/b").status_code == 404
    assert c.get("/episodes/a").status_code == 200
    assert "skeptic_episodes_evicted_total 1.0" in c.get("/metrics").text


def test_token_guards_everything_but_health(
    make_client: Callable[..., TestClient], tmp_path: Path
) -> None:
    tok = tmp_path / "token"
    tok.write_text("s3cret\n")
    c = make_client(token_file=tok)
    assert post(c, step_body()).status_code == 401
    assert post(c, step_body(), headers={"authorization": "Bearer wrong"}).status_code == 401
    assert c.get("/model").status_code == 401
    assert c.get("/metrics").status_code == 401
    assert c.get("/health/live").status_code == 200
    assert c.get("/health/ready").status_code == 200
    r = post(c, step_body(), headers={"authorization": "Bearer s3cret"})
    assert r.status_code == 200, r.text


def test_model_health_metrics_docs(client: TestClient) -> None:
    m = client.get("/model").json()
    assert m["name"] == "toy" and m["observation"] == {
        "state": {"shape": [2], "dtype": "float32", "low": -10.0, "high": 10.0}}
    assert m["action"] == {"shape": [2], "low": [-1.0, -1.0], "high": [1.0, 1.0]}
    assert m["filter_defaults"]["q_max"] == 0.5
    assert client.get("/health/ready").json()["status"] == "ready"
    drive(client, "metric-episode-xyz", 3)
    text = client.get("/metrics").text
    assert "skeptic_step_latency_seconds_bucket" in text
    assert 'skeptic_steps_total{filter="pessimistic",kind="step"} 3.0' in text
    assert "skeptic_radius" in text and "metric-episode-xyz" not in text
    assert client.get("/docs").status_code == 200
    spec = client.get("/openapi.json").json()
    assert "StepRequest" in spec["components"]["schemas"]
    assert "/step" in spec["paths"]


def test_audit_log_has_every_answered_step(client: TestClient) -> None:
    steps = drive(client, "ep-audit", 5)
    post(client, step_body("ep-audit", 4))  # a retry is not a new step
    post(client, step_body("ep-audit", 1))  # refused
    log = read_episode(client.app.state.runtime.config.audit.log_dir, "ep-audit")
    assert [x["t"] for x in log] == [0, 1, 2, 3, 4]
    assert [x["response"] for x in log] == steps
    assert log[0]["nominal_action"] == [1.0, 0.0]


@contextlib.contextmanager
def _cyclic_garbage() -> Iterator[list[int]]:
    """What the block left that only the cyclic collector frees: the list gets its count."""
    enabled = gc.isenabled()
    gc.collect()
    gc.disable()
    found: list[int] = []
    try:
        yield found
        found.append(gc.collect())
    finally:
        if enabled:
            gc.enable()


def test_refused_and_invalid_steps_leave_no_cycle_for_the_collector() -> None:
    """Every refused step's error was once kept alive by a cycle (the error's traceback holds the
    frame that held the error, and the body with it; an error of the engine's, the whole batch)
    that only the cyclic collector freed: under overload, hundreds a second, and a young
    collection pausing every thread every second or two. Refusals, errors and answers must all
    be freed by reference counting alone."""
    rt = Runtime(settings_of(bundle=TOY))
    rt.warm_up()
    route = create_app(rt).step_route
    assert route is not None
    headers = {b"content-type": b"application/msgpack", b"accept": b"application/msgpack"}
    cases = {
        "answered": lambda t: msgpack.packb(step_body(t=t)),
        "malformed": lambda t: b"\xc1",
        "invalid": lambda t: msgpack.packb(step_body(t=t, action=(1.0, 0.0, 0.0))),
        "stale": lambda t: msgpack.packb(step_body(t=0)),  # refused by the engine: 409
    }
    try:
        for overloaded in (False, True):
            if overloaded:  # the engine refuses every default-deadline step before parsing
                rt.engine.precheck = (  # type: ignore[method-assign]
                    lambda hold=False, count=True: OverloadedError("at capacity",
                                                                   retry_after=0.01))
            for name, body in cases.items():
                with _cyclic_garbage() as found:
                    for t in range(50):
                        out = route._fast(headers, body(100 + t), 0.0)
                        if not isinstance(out, Reply | Future):  # parsed later (Intake)
                            out = out()
                        if isinstance(out, Future):
                            wait([out], timeout=10)
                            out = route._finish(out)
                        del out
                assert found == [0], (name, overloaded)
            if overloaded:
                refused = route._fast(headers, cases["answered"](0), 0.0)
                assert isinstance(refused, Reply) and refused.status == 503
    finally:
        rt.close()


def test_the_fast_route_answers_a_refusal_at_once_and_parses_the_rest_later() -> None:
    """In the loop turn that reads a step, the fast route only screens it (token, overload
    precheck): a refusal is its answer there and then, unparsed; a step that passes holds its
    place in admission and comes back as the rest of the work, which the loop runs later."""
    rt = Runtime(settings_of(bundle=TOY))
    rt.warm_up()
    route = create_app(rt).step_route
    assert route is not None
    headers = {b"content-type": b"application/msgpack", b"accept": b"application/msgpack"}
    parsed: list[bytes] = []
    decode = rt.front.decode

    def counting_decode(body: bytes, *args: Any) -> Any:
        parsed.append(body)
        return decode(body, *args)

    rt.front.decode = counting_decode  # type: ignore[assignment]
    try:
        later = route._fast(headers, msgpack.packb(step_body("screened", 0)), 0.0)
        assert callable(later) and not isinstance(later, Reply | Future)
        assert rt.engine._screened == 1 and parsed == []
        fut = later()
        assert isinstance(fut, Future) and rt.engine._screened == 0 and len(parsed) == 1
        assert msgpack.unpackb(route._finish(fut).body)["t"] == 0
        bad = route._fast(headers, b"\xc1", 0.0)
        assert callable(bad) and rt.engine._screened == 1
        reply = bad()
        assert isinstance(reply, Reply) and reply.status == 400 and rt.engine._screened == 0
        rt.engine.precheck = (  # type: ignore[method-assign]
            lambda hold=False, count=True: OverloadedError("at capacity", retry_after=0.01))
        parsed.clear()
        refused = route._fast(headers, msgpack.packb(step_body("screened", 1)), 0.0)
        assert isinstance(refused, Reply) and refused.status == 503 and parsed == []
        assert json.loads(refused.body)["error"]["code"] == "overloaded"
        # a step naming a deadline of its own is not refused on the default one: parsed, and
        # decided on its own (the engine is idle, so it is answered)
        own = route._fast(headers, msgpack.packb(step_body("screened", 1, deadline_ms=500.0)),
                          0.0)
        assert callable(own) and not isinstance(own, Reply | Future) and parsed == []
        fut = own()
        assert isinstance(fut, Future) and len(parsed) == 1 and rt.engine._screened == 0
        assert msgpack.unpackb(route._finish(fut).body)["t"] == 1
        text = rt.metrics.render().decode()
        # the refusal counted once, by the route (the mock counts nothing), the other not at all
        assert 'skeptic_refusals_total{cause="deadline"} 1.0' in text
        assert 'skeptic_request_errors_total{code="overloaded"} 1.0' in text
    finally:
        rt.close()


def test_an_error_on_the_asgi_route_leaves_no_more_garbage_than_an_answer(
        client: TestClient) -> None:
    """The ASGI route (bodies past the fast path's limit) awaits the engine's future; an error
    raised there must not keep that future, and its batch, in a cycle. The test client makes
    cyclic garbage of its own on every request, so an error is compared with an answer."""
    # a deadline admission cannot miss: this test is about garbage, not about a busy host
    far = 60_000.0
    post(client, step_body(t=5, deadline_ms=far))
    answer, stale = (lambda t: step_body(t=10 + t, deadline_ms=far),
                     lambda t: step_body(t=0, deadline_ms=far))
    with _cyclic_garbage() as after_answers:
        codes = {post(client, answer(t)).status_code for t in range(40)}
    assert codes == {200}
    with _cyclic_garbage() as after_errors:
        codes = {post(client, stale(t)).status_code for t in range(40)}
    assert codes == {409}
    assert after_errors[0] <= after_answers[0] + 40  # was about 86 more objects per error
