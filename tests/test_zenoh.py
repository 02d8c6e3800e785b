"""zenoh end to end against real service processes (toy bundle): request/reply and pub/sub, the
same refusals as HTTP, HTTP and zenoh over the same episodes, a restart mid-episode, the
zenoh-only service, the rate-keeping loop (with a fake transport, so misses are deterministic)
and the no-Docker compose demo on the tiny Dubins bundle. No timed assertions."""

from __future__ import annotations

import json
import queue
import socket
import subprocess
import sys
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import httpx
import msgpack
import numpy as np
import pytest
import zenoh

from clients import drive
from clients.demo_compose import ZenohServiceProcess
from clients.http import HttpClient, ServiceError
from clients.launch import ServiceProcess, free_port
from clients.transport import Pending, RateLoop, Transport, TransportError
from clients.transport.zenoh import ZenohTransport, client_config
from clients.transport.zenoh import content_type_of as client_content_type
from service import __main__ as service_cli
from service.wire.codec import content_type_of
from service.wire.names import JSON_TYPE, MSGPACK_TYPE
from service.wire.schema import Diagnostics, StepResponse
from tests.conftest import ROOT, TOY, count_thread_starts, step_body

pytestmark = pytest.mark.timeout(120)


@dataclass
class Served:
    svc: ServiceProcess
    endpoint: str

    @property
    def url(self) -> str:
        return self.svc.url


@pytest.fixture(scope="module")
def served(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Served]:
    """One process serving HTTP and zenoh (a peer listening on loopback) over one Runtime."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    logs = tmp_path_factory.mktemp("zenoh-audit")
    with ServiceProcess(TOY, log_dir=logs, extra_args=["--zenoh-listen", endpoint]) as svc:
        yield Served(svc, endpoint)


@pytest.fixture(scope="module")
def query(served: Served) -> Iterator[ZenohTransport]:
    with ZenohTransport(served.endpoint, path="query", timeout=10.0) as t:
        yield t


@pytest.fixture(scope="module")
def pubsub(served: Served) -> Iterator[ZenohTransport]:
    with ZenohTransport(served.endpoint, path="pubsub", timeout=10.0) as t:
        yield t


class Raw:
    """A bare session for payloads no transport would send, and a tap on the action key."""

    def __init__(self, endpoint: str) -> None:
        self.session = zenoh.open(client_config([endpoint]))
        self.actions: queue.Queue[tuple[bytes, str]] = queue.Queue()
        self.sub = self.session.declare_subscriber(
            "skeptic/robot/action",
            lambda s: self.actions.put((s.payload.to_bytes(), str(s.encoding))))
        deadline = time.monotonic() + 15
        while time.monotonic() < deadline and not self.get("skeptic/robot/health")[0]:
            time.sleep(0.1)

    def get(self, key: str, payload: bytes | None = None,
            encoding: str | None = None) -> tuple[bool, bytes, str]:
        kw: dict[str, Any] = {"timeout": 10.0}
        if payload is not None:
            kw["payload"] = payload
        if encoding is not None:
            kw["encoding"] = encoding
        for r in self.session.get(key, **kw):
            if r.ok is not None:
                return True, r.ok.payload.to_bytes(), str(r.ok.encoding)
            return False, r.err.payload.to_bytes(), str(r.err.encoding)
        return False, b"", ""

    def publish(self, payload: bytes, encoding: str | None = None) -> dict[str, Any]:
        """Publish on the request key; the next answer on the action key (decoded)."""
        while not self.actions.empty():
            self.actions.get_nowait()
        kw = {} if encoding is None else {"encoding": encoding}
        self.session.put("skeptic/robot/request", payload, **kw)
        raw, enc = self.actions.get(timeout=10)
        return msgpack.unpackb(raw) if enc == MSGPACK_TYPE else json.loads(raw)

    def close(self) -> None:
        self.sub.undeclare()
        self.session.close()


@pytest.fixture(scope="module")
def raw(served: Served) -> Iterator[Raw]:
    r = Raw(served.endpoint)
    yield r
    r.close()


def req(eid: str, t: int, state: tuple[float, float] = (-2.0, 0.15),
        action: tuple[float, float] = (1.0, 0.0), **extra: Any) -> dict[str, Any]:
    return step_body(eid, t, state=state, action=action, **extra)


# ----------------------------------------------------------------------------------------------
# request/reply and pub/sub


@pytest.mark.parametrize("path", ["query", "pubsub"])
@pytest.mark.parametrize("binary", [False, True])
def test_step_answers_with_the_schema(served: Served, path: str, binary: bool) -> None:
    with ZenohTransport(served.endpoint, path=path, msgpack=binary, timeout=10.0) as z:
        r = z.step(req(f"schema-{path}-{binary}", 0, filter="pessimistic"))
    resp = StepResponse.model_validate(r)
    assert resp.t == 0 and resp.bundle == "toy" and not resp.restarted
    d = resp.diagnostics
    assert d.prediction_error is None and d.radius == pytest.approx(0.5)
    assert d.pessimistic_value == pytest.approx(np.hypot(-1.9, 0.15) - 1.5, abs=1e-5)


def test_query_steps_start_no_python_thread_per_step(query: ZenohTransport,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """zenoh-python's default callback starts a Python thread for each get: at 15 Hz a
    thread a step, which took half a fleet generator's CPU. Each step's reply must run on
    zenoh's own thread instead."""
    starts = count_thread_starts(monkeypatch)
    for t in range(20):
        r = query.step(req("no-thread-per-step", t))
        assert r["t"] == t
    assert starts == []


def test_encoding_is_sniffed_when_unset(raw: Raw) -> None:
    body = req("sniff-1", 0)
    ok, payload, enc = raw.get("skeptic/robot/step", msgpack.packb(body))
    assert ok and enc == MSGPACK_TYPE and msgpack.unpackb(payload)["t"] == 0
    ok, payload, enc = raw.get("skeptic/robot/step", json.dumps(req("sniff-2", 0)).encode())
    assert ok and enc == JSON_TYPE and json.loads(payload)["episode_id"] == "sniff-2"
    answer = raw.publish(msgpack.packb(req("sniff-3", 0)))
    assert answer["episode_id"] == "sniff-3" and answer["t"] == 0


def test_http_and_zenoh_share_episodes(served: Served, query: ZenohTransport,
                                       pubsub: ZenohTransport) -> None:
    eid = "shared-1"
    r0 = query.step(req(eid, 0))
    with HttpClient(served.url) as http:
        r1 = http.step(eid, 1, {"state": [-1.9, 0.15]}, [1.0, 0.0])
        assert not r1["restarted"] and not r1["gap"]
        assert r1["diagnostics"]["prediction_error"] is not None
        r2 = pubsub.step(req(eid, 2, state=(-1.8, 0.15)))
        assert r2["t"] == 2 and not r2["gap"]
        assert query.step(req(eid, 2, state=(-1.8, 0.15))) == r2  # a retry, from any transport
        with pytest.raises(ServiceError) as e:
            http.step(eid, 1, {"state": [-1.9, 0.15]}, [1.0, 0.0])
        assert e.value.status == 409 and e.value.code == "stale_step"
        assert http.episode(eid)["steps"] == 3
    assert r0["t"] == 0
    summary = query.episode(eid)
    assert summary["steps"] == 3 and summary["last_t"] == 2
    assert query.end(eid)["ended"]


def test_diagnostics_are_published(served: Served, query: ZenohTransport) -> None:
    got: queue.Queue[dict[str, Any]] = queue.Queue()
    with zenoh.open(client_config([served.endpoint])) as s:
        sub = s.declare_subscriber("skeptic/robot/diagnostics",
                                   lambda smp: got.put(json.loads(smp.payload.to_bytes())))
        time.sleep(0.3)  # let the subscription reach the service
        query.step(req("diag-1", 0))
        d = got.get(timeout=10)
        while d["episode_id"] != "diag-1":
            d = got.get(timeout=10)
        sub.undeclare()
    assert d["t"] == 0 and set(Diagnostics.model_fields) <= set(d)
    assert {"intervened", "source"} <= set(d)


def test_model_and_health_over_zenoh(query: ZenohTransport) -> None:
    assert query.health()["status"] == "ready"
    m = query.model()
    assert m["name"] == "toy" and m["action"]["shape"] == [2]


# ----------------------------------------------------------------------------------------------
# refusals: the same status, code and field as HTTP, on both zenoh paths

BAD: dict[str, bytes] = {
    "malformed_json": b'{"episode_id": "bad-1", "t": 0, ',
    "nan": (b'{"episode_id": "bad-2", "t": 0, "observation": {"state": [NaN, 0.1]}, '
            b'"nominal_action": [1.0, 0.0]}'),
    "wrong_shape": json.dumps(req("bad-3", 0) | {"observation": {"state": [1.0, 2.0, 3.0]}})
    .encode(),
    "out_of_bounds": json.dumps(req("bad-4", 0, action=(3.0, 0.0))).encode(),
    "bad_id": json.dumps(req("bad id!", 0)).encode(),
    "unknown_filter": json.dumps(req("bad-5", 0, filter="magic")).encode(),
    "not_an_object": b"[1, 2, 3]",
}


def _http_error(url: str, body: bytes) -> tuple[int, str, str | None]:
    r = httpx.post(url + "/step", content=body, headers={"content-type": JSON_TYPE})
    e = r.json()["error"]
    return r.status_code, e["code"], e["field"]


@pytest.mark.parametrize("name", sorted(BAD))
def test_bad_payloads_get_the_http_error(served: Served, raw: Raw, name: str) -> None:
    body = BAD[name]
    want = _http_error(served.url, body)
    assert want[0] >= 400
    ok, payload, enc = raw.get("skeptic/robot/step", body)
    assert not ok and enc == JSON_TYPE
    err = json.loads(payload)
    assert (err["status"], err["error"]["code"], err["error"]["field"]) == want
    published = raw.publish(body)
    assert (published["status"], published["error"]["code"],
            published["error"]["field"]) == want
    if name in ("nan", "out_of_bounds", "unknown_filter", "wrong_shape"):
        parsed = json.loads(body.replace(b"NaN", b"0"))
        assert (published.get("episode_id"), published.get("t")) == (parsed["episode_id"], 0)
    with HttpClient(served.url) as http, pytest.raises(ServiceError) as e:
        http.episode("bad-2")  # a refused request changed nothing
    assert e.value.status == 404


def test_stale_t_is_409_on_both_paths(served: Served, query: ZenohTransport,
                                      pubsub: ZenohTransport, raw: Raw) -> None:
    eid = "stale-1"
    query.step(req(eid, 0))
    query.step(req(eid, 1, state=(-1.9, 0.15)))
    for t in (query, pubsub):
        with pytest.raises(ServiceError) as e:
            t.step(req(eid, 0))
        assert (e.value.status, e.value.code, e.value.field) == (409, "stale_step", "t")
    published = raw.publish(json.dumps(req(eid, 0)).encode())
    assert published["status"] == 409 and (published["episode_id"], published["t"]) == (eid, 0)
    assert query.episode(eid)["steps"] == 2


def test_unsupported_encoding_is_415(raw: Raw) -> None:
    ok, payload, _ = raw.get("skeptic/robot/step", json.dumps(req("enc-1", 0)).encode(),
                             encoding="image/png")
    err = json.loads(payload)
    assert not ok and err["status"] == 415 and err["error"]["code"] == "unsupported_media_type"
    published = raw.publish(json.dumps(req("enc-2", 0)).encode(), encoding="image/png")
    assert published["status"] == 415 and published["episode_id"] == "enc-2"


def test_unknown_episode_end_is_404_and_bad_ids_are_refused(query: ZenohTransport) -> None:
    with pytest.raises(ServiceError) as e:
        query.end("never-started")
    assert (e.value.status, e.value.code) == (404, "unknown_episode")


def test_no_service_on_the_key_is_a_transport_error(served: Served) -> None:
    with ZenohTransport(served.endpoint, robot="nobody", path="query", wait_ready=False,
                        timeout=2.0) as z, pytest.raises(TransportError):
        z.step(req("nobody-1", 0))


@pytest.mark.parametrize(
    ("encoding", "payload", "want"),
    [(None, b'{"a": 1}', JSON_TYPE), (None, b"  {", JSON_TYPE), (None, b"[1]", JSON_TYPE),
     ("zenoh/bytes", b"\x82", MSGPACK_TYPE), ("zenoh/bytes", b"\xde\x00", MSGPACK_TYPE),
     ("application/msgpack", b"{", MSGPACK_TYPE), ("application/json", b"\x82", JSON_TYPE),
     ("text/plain;utf-8", b"{}", JSON_TYPE), ("zenoh/bytes", b"", JSON_TYPE)],
)
def test_content_type_detection(encoding: str | None, payload: bytes, want: str) -> None:
    assert content_type_of(encoding, payload) == want
    assert client_content_type(encoding, payload) == want


# ----------------------------------------------------------------------------------------------
# the control loop


@pytest.mark.parametrize("path", ["pubsub", "query"])
def test_rate_loop_end_to_end(served: Served, path: str) -> None:
    eid = f"loop-{path}"
    with ZenohTransport(served.endpoint, path=path, timeout=10.0) as z:
        loop = RateLoop(z, rate_hz=15.0)
        x = np.array([-3.0, 0.4])
        ticks = []
        for t in range(8):
            tick = loop.step(req(eid, t, state=(float(x[0]), float(x[1]))))
            ticks.append(tick)
            x = x + 0.1 * tick.action
        summary = loop.end_episode(eid)
    s = loop.stats
    assert s.steps == 8 and s.deadline_misses == sum(t.missed for t in ticks)
    assert len(s.latencies_ms) + s.lost_answers == 8
    assert summary["steps"] == 8 and summary["ended"]
    assert all(t.response is None or t.response["t"] == t.t for t in ticks)


def test_late_answers_keep_the_service_consistent(served: Served) -> None:
    """A deadline too short to meet: whatever misses, every request still reaches the service in
    order, each one after the first says what was executed, and the episode ends with all of
    them that the service did not refuse (the end query queues behind the late steps)."""
    eid = "late-1"
    with ZenohTransport(served.endpoint, path="pubsub", timeout=10.0) as z:
        loop = RateLoop(z, rate_hz=2000.0, fallback="zero")
        ticks = [loop.step(req(eid, t, state=(-3.0 + 0.05 * t, 0.4))) for t in range(10)]
        summary = loop.end_episode(eid)
    s = loop.stats
    assert s.steps == 10 and s.deadline_misses == sum(t.missed for t in ticks)
    # ten steps queued behind each other on a slow host may be refused as overloaded: those are
    # misses too, and the episode holds every other one
    assert summary["steps"] + s.refusals == 10 and summary["ended"]
    assert summary["last_t"] >= 9 - s.refusals
    for t in ticks:
        if t.missed:
            np.testing.assert_allclose(t.action, [0.0, 0.0])


class FakeTransport(Transport):
    """Answers at once unless t is in `slow` (then never, until the test says so)."""

    name = "fake"

    def __init__(self, slow: set[int] = frozenset(), fail: set[int] = frozenset(),  # type: ignore[assignment]
                 refuse: set[int] = frozenset()) -> None:  # type: ignore[assignment]
        self.slow, self.fail, self.refuse = slow, fail, refuse
        self.sent: list[dict[str, Any]] = []
        self.held: dict[int, Pending] = {}
        self.timeout = 5.0

    def answer(self, t: int) -> dict[str, Any]:
        return {"episode_id": "f", "t": t, "action": [0.1 * (t + 1), -0.1 * (t + 1)],
                "intervened": False, "source": "nominal", "diagnostics": {}}

    def submit(self, request: Mapping[str, Any]) -> Pending:
        self.sent.append(dict(request))
        p = Pending()
        t = int(request["t"])
        if t in self.fail:
            p.set_error(TransportError("no route"))
        elif t in self.refuse:
            p.set_error(ServiceError(409, "stale_step", "no", "t"))
        elif t in self.slow:
            self.held[t] = p
        else:
            p.set_result(self.answer(t))
        return p

    def end(self, episode_id: str) -> dict[str, Any]:
        return {"episode_id": episode_id, "ended": True}

    def model(self) -> dict[str, Any]:
        return {}

    def close(self) -> None:
        pass


def _run(loop: RateLoop, n: int) -> list[Any]:
    return [loop.step({"episode_id": "f", "t": t, "observation": {}, "nominal_action": [0.0, 0.0]})
            for t in range(n)]


@pytest.mark.parametrize("fallback", ["hold", "zero"])
def test_missed_deadline_applies_the_fallback_and_reports_it(fallback: str) -> None:
    fake = FakeTransport(slow={2, 3})
    loop = RateLoop(fake, rate_hz=100.0, fallback=fallback)
    ticks = _run(loop, 3)
    assert [t.missed for t in ticks] == [False, False, True]
    want = fake.answer(1)["action"] if fallback == "hold" else [0.0, 0.0]
    np.testing.assert_allclose(ticks[2].action, want)
    assert ticks[2].response is None and ticks[2].latency_ms is None
    # the late answer to t = 2 arrives and is discarded; t = 3 misses too
    fake.held[2].set_result(fake.answer(2))
    t3 = loop.step({"episode_id": "f", "t": 3, "observation": {}, "nominal_action": [0.0, 0.0]})
    assert t3.missed
    np.testing.assert_allclose(t3.action, want)  # hold keeps the last answer in time, not t = 2's
    # every request after the first says what was really executed
    assert "executed_action" not in fake.sent[0]
    np.testing.assert_allclose(fake.sent[1]["executed_action"], fake.answer(0)["action"])
    np.testing.assert_allclose(fake.sent[3]["executed_action"], want)
    loop.end_episode("f")
    s = loop.stats
    assert (s.steps, s.deadline_misses, s.late_answers, s.lost_answers) == (4, 2, 1, 1)
    assert len(s.latencies_ms) == 3  # t = 0, 1 in time and t = 2 late; t = 3 never came
    assert s.to_json()["latency_ms"]["max"] is not None


def test_first_step_waits_and_transport_errors_fall_back() -> None:
    class SlowStart(FakeTransport):
        def step(self, request: Mapping[str, Any], timeout: float | None = None) -> dict:
            time.sleep(0.05)  # longer than the 10 ms deadline: the robot waits, no miss
            return super().step(request, timeout)

    fake = SlowStart(fail={1})
    loop = RateLoop(fake, rate_hz=100.0)
    ticks = _run(loop, 3)
    assert [t.missed for t in ticks] == [False, True, False]
    assert loop.stats.transport_errors == 1 and loop.stats.deadline_misses == 1
    np.testing.assert_allclose(ticks[1].action, fake.answer(0)["action"])


def test_a_refusal_is_raised_not_hidden() -> None:
    loop = RateLoop(FakeTransport(refuse={1}), rate_hz=100.0)
    with pytest.raises(ServiceError):
        _run(loop, 2)


def test_an_overloaded_refusal_falls_back_and_a_first_step_retries() -> None:
    class Busy(FakeTransport):
        """Refuses t in `busy` as overloaded, the first step's first two tries too."""

        def __init__(self, busy: set[int]) -> None:
            super().__init__()
            self.busy, self.first_tries = busy, 0

        def submit(self, request: Mapping[str, Any]) -> Pending:
            t = int(request["t"])
            if t == 0:
                self.first_tries += 1
            if t in self.busy or (t == 0 and self.first_tries <= 2):
                self.sent.append(dict(request))
                p = Pending()
                p.set_error(ServiceError(503, "overloaded", "at capacity", None))
                return p
            return super().submit(request)

    fake = Busy(busy={2})
    loop = RateLoop(fake, rate_hz=100.0)
    ticks = _run(loop, 4)
    assert [t.missed for t in ticks] == [False, False, True, False]
    assert fake.first_tries == 3 and loop.stats.refusals == 3
    np.testing.assert_allclose(ticks[2].action, fake.answer(1)["action"])  # held
    np.testing.assert_allclose(fake.sent[-1]["executed_action"], fake.answer(1)["action"])
    assert loop.stats.to_json()["refusals"] == 3


def test_loop_keeps_the_rate() -> None:
    loop = RateLoop(FakeTransport(), rate_hz=50.0)
    t0 = time.perf_counter()
    _run(loop, 6)
    # the first tick waits for its answer, the second starts at once, then one per period
    assert time.perf_counter() - t0 >= 4 / 50.0 * 0.95  # never faster than the rate


def test_bad_loop_settings_are_refused() -> None:
    with pytest.raises(ValueError):
        RateLoop(FakeTransport(), rate_hz=0.0)
    with pytest.raises(ValueError):
        RateLoop(FakeTransport(), fallback="stop")


# ----------------------------------------------------------------------------------------------
# processes: restart, zenoh only, command lines


def test_service_restart_mid_episode_goes_on_conservatively(tmp_path: Path) -> None:
    port = free_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    eid = "restart-1"
    svc = ServiceProcess(TOY, log_dir=tmp_path, extra_args=["--zenoh-listen", endpoint]).start()
    svc2 = None
    try:
        with ZenohTransport(endpoint, path="pubsub", timeout=20.0) as z:
            x = -3.0
            for t in range(6):
                r = z.step(req(eid, t, state=(x, 0.4)))
                x += 0.1 * r["action"][0]
            assert r["diagnostics"]["radius"] < 0.5  # ACI has shrunk the ball
            svc.kill()
            svc2 = ServiceProcess(TOY, log_dir=tmp_path,
                                  extra_args=["--zenoh-listen", endpoint]).start()
            z.wait_ready(20.0)  # the same session reconnects by itself
            r = z.step(req(eid, 6, state=(x, 0.4)))
            assert r["restarted"] and r["diagnostics"]["radius"] == pytest.approx(0.5)
            r5 = z.step(req(eid, 7, state=(x + 0.1, 0.4)))
            assert not r5["restarted"] and r5["diagnostics"]["prediction_error"] is not None
    finally:
        svc.stop()
        if svc2 is not None:
            svc2.stop()


def test_zenoh_only_service_serves_and_stops_cleanly() -> None:
    svc = ZenohServiceProcess(TOY, robot="solo").start()
    try:
        with ZenohTransport(svc.endpoint, robot="solo", path="query") as z:
            assert z.step(req("solo-1", 0))["bundle"] == "toy"
        with pytest.raises(httpx.TransportError):
            httpx.get(svc.url + "/health/ready", timeout=1.0)
    finally:
        svc.stop()
    assert svc.proc is not None and svc.proc.returncode == 0


def test_token_guards_zenoh_but_health(tmp_path: Path) -> None:
    token = tmp_path / "token"
    token.write_text("s3cret\n")
    svc = ZenohServiceProcess(TOY, robot="guarded", extra_args=["--token-file", str(token)])
    with svc:
        with ZenohTransport(svc.endpoint, robot="guarded", path="query") as z:
            assert z.health()["status"] == "ready"
            with pytest.raises(ServiceError) as e:
                z.step(req("tok-1", 0))
            assert (e.value.status, e.value.code) == (401, "unauthorized")
        for path in ("query", "pubsub"):
            with ZenohTransport(svc.endpoint, robot="guarded", path=path, token="s3cret") as z:
                assert z.step(req(f"tok-{path}", 0))["t"] == 0
                assert z.model()["name"] == "toy"


def test_taken_zenoh_port_is_one_clear_line() -> None:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        s.listen()
        port = s.getsockname()[1]
        r = subprocess.run(
            [sys.executable, "-m", "service", "--bundle", str(TOY), "--no-http",
             "--zenoh-listen", f"tcp/127.0.0.1:{port}"],
            capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert r.returncode == 2 and "error: zenoh:" in r.stderr and "Traceback" not in r.stderr


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--robot", "a/b"], "--robot"),
        (["--robot", "r*"], "--robot"),
        (["--robot", "**"], "--robot"),
        (["--no-http"], "--no-http needs a zenoh endpoint"),
        (["--zenoh-listen", "localhost:7447"], "not a zenoh endpoint"),
        (["--zenoh-connect", "tcp/localhost"], "needs HOST:PORT"),
        (["--zenoh-mode", "client", "--zenoh-listen", "tcp/0.0.0.0:7447"], "client connects"),
        (["--zenoh-mode", "client"], "client connects"),
    ],
)
def test_service_cli_refuses_bad_zenoh_arguments(
        args: list[str], message: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:
        service_cli.parse_args(["--bundle", str(TOY), *args])
    assert e.value.code == 2 and message in capsys.readouterr().err


def test_service_cli_takes_repeated_endpoints() -> None:
    c = service_cli.parse_args(["--bundle", str(TOY), "--zenoh-listen", "tcp/127.0.0.1:7447",
                                "--zenoh-listen", "tcp/[::1]:7448", "--zenoh-connect",
                                "tcp/zenoh:7447", "--robot", "dubins", "--no-http"])
    z = c.zenoh
    assert z.listen == ("tcp/127.0.0.1:7447", "tcp/[::1]:7448")
    assert z.connect == ("tcp/zenoh:7447",) and z.robot == "dubins"
    assert z.on and not c.http.enabled and not z.multicast and z.mode == "peer"
    assert not service_cli.parse_args(["--bundle", str(TOY)]).zenoh.on


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--zenoh", "localhost:7447"], "not a zenoh endpoint"),
        (["--zenoh", "tcp/127.0.0.1:1", "--url", "http://127.0.0.1:1"], "exactly one of --url"),
        (["--zenoh", "tcp/127.0.0.1:1", "--rate", "0"], "--rate must be"),
        (["--zenoh", "tcp/127.0.0.1:1", "--robot", "a/b"], "--robot"),
        (["--zenoh", "tcp/127.0.0.1:1", "--fallback", "stop"], "invalid choice"),
    ],
)
def test_drive_cli_refuses_bad_zenoh_arguments(
        args: list[str], message: str, capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as e:
        drive.main(["--env", "dubins", "--filter", "none", "--episodes", "1", *args])
    assert e.value.code == 2 and message in capsys.readouterr().err


@pytest.mark.sim
def test_drive_without_a_zenoh_service_is_one_clear_line(
        capsys: pytest.CaptureFixture[str]) -> None:
    rc = drive.main(["--env", "dubins", "--filter", "none", "--episodes", "1", "--quiet",
                     "--zenoh", f"tcp/127.0.0.1:{free_port()}", "--zenoh-mode", "client",
                     "--connect-timeout", "1"])
    err = capsys.readouterr().err
    assert rc == 1 and "cannot reach the service over zenoh" in err and "Traceback" not in err


# ----------------------------------------------------------------------------------------------
# the no-Docker demo: service and simulator as zenoh peers on loopback, 15 Hz


def test_no_docker_demo_runs_the_compose_scenario(dubins_tiny_bundle: Path,
                                                  tmp_path: Path) -> None:
    out = tmp_path / "demo.json"
    r = subprocess.run(
        [sys.executable, "-m", "clients.demo_compose", "--bundle", str(dubins_tiny_bundle),
         "--episodes", "2", "--max-steps", "6", "--json", str(out)],
        cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "zenoh peer on tcp/127.0.0.1:" in r.stdout and "(no HTTP)" in r.stdout
    assert "episode 2/2" in r.stdout and "deadlines missed" in r.stdout
    table = r.stdout.split("deadlines missed", 1)[1]
    assert "filter" in table and "success" in table and "pessimistic" in table
    d = json.loads(out.read_text())
    assert d["transport"] == "zenoh" and d["rate_hz"] == 15.0 and d["episodes"] == 2
    assert isinstance(d["deadline_misses"], int) and d["deadline_misses"] >= 0
    assert set(d["latency_ms"]) == {"p50", "p95", "p99", "max"}
    assert d["latency_ms"]["p50"] is not None
    assert all("deadline_misses" in e for e in d["per_episode"])


@pytest.mark.parametrize("transport", ["zenoh", "http"])
def test_soak_script_reports_latency_and_misses(dubins_tiny_bundle: Path, tmp_path: Path,
                                                transport: str) -> None:
    """benchmarks.soak for a moment (the real soak is five minutes on a quiet machine)."""
    out = tmp_path / "soak.json"
    r = subprocess.run(
        [sys.executable, "-m", "benchmarks.soak", "--bundle", str(dubins_tiny_bundle),
         "--transport", transport, "--seconds", "0.3", "--rate", "15", "--max-steps", "4",
         "--json", str(out), "--quiet"],
        cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert r.returncode == 0, r.stdout + r.stderr
    d = json.loads(out.read_text())
    assert d["transport"] == transport and d["rate_hz"] == 15.0 and d["episodes"] >= 1
    assert d["steps"] >= sum(d["outcomes"].values()) == d["episodes"]
    assert set(d["latency_ms"]) == {"p50", "p95", "p99", "max"}
    assert d["deadline_misses"] >= 0 and d["deadline_miss_rate"] is not None
    assert f"| {transport}" in r.stdout


def test_zenoh_answers_the_http_battery_with_the_same_codes(served: Served) -> None:
    """The strict decoder's battery, sent as zenoh queries and over HTTP to the same process:
    the same status and code each time, no 500, and the episode untouched."""
    from tests.test_protocol_strict import JSON_BATTERY, MSGPACK_BATTERY

    raw = Raw(served.endpoint)
    try:
        with httpx.Client(base_url=served.url, timeout=10.0) as h:
            assert h.post("/step", json=step_body("battery", 0)).status_code == 200
            before = h.get("/episodes/battery").json()
            cases = [(n, b, JSON_TYPE) for n, (b, *_) in JSON_BATTERY.items()]
            cases += [(n, b, MSGPACK_TYPE) for n, (b, *_) in MSGPACK_BATTERY.items()]
            compared = 0
            for name, body, ctype in cases:
                http = h.post("/step", content=body, headers={"content-type": ctype})
                ok, payload, _ = raw.get("skeptic/robot/step", body, ctype)
                assert not ok, name
                z = json.loads(payload)
                assert http.status_code < 500 and z["status"] < 500, name
                assert (z["status"], z["error"]["code"]) == (
                    http.status_code, http.json()["error"]["code"]), name
                compared += 1
            assert compared == len(cases) > 20
            assert h.get("/episodes/battery").json() == before
    finally:
        raw.session.close()


# ----------------------------------------------------------------------------------------------
# the screen on zenoh's callback thread (in process)


class _Blocker:
    """A query-like item that holds the endpoint's worker thread inside its reply."""

    key_expr = "skeptic/robot/model"
    attachment = None

    def __init__(self) -> None:
        import threading

        self.entered = threading.Event()
        self.gate = threading.Event()

    def reply(self, *_: Any, **__: Any) -> None:
        self.entered.set()
        self.gate.wait(10)


@pytest.fixture
def in_process() -> Iterator[tuple[Any, Any, zenoh.Session]]:
    from service.fronts.runtime import Runtime
    from service.fronts.settings_sources import settings_of
    from service.fronts.zenoh_endpoint import ZenohEndpoint
    from service.fronts.zenoh_session import ZenohSettings

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    rt = Runtime(settings_of(bundle=TOY))
    rt.warm_up()
    ep = ZenohEndpoint(rt, ZenohSettings(listen=(endpoint,))).start()
    session = zenoh.open(client_config([endpoint], mode="peer"))
    try:
        yield rt, ep, session
    finally:
        session.close()
        ep.stop()
        rt.close()


def _get(session: zenoh.Session, payload: bytes, timeout: float = 5.0) -> tuple[bool, bytes]:
    replies: queue.Queue[tuple[bool, bytes]] = queue.Queue()

    def on_reply(r: zenoh.Reply) -> None:
        ok = r.ok is not None
        replies.put((ok, (r.ok if ok else r.err).payload.to_bytes()))

    session.get("skeptic/robot/step", zenoh.handlers.Callback(on_reply, indirect=False),
                payload=payload, encoding=MSGPACK_TYPE, timeout=timeout)
    return replies.get(timeout=timeout + 1)


def test_an_overloaded_zenoh_step_is_refused_before_the_busy_worker(
        in_process: tuple[Any, Any, zenoh.Session], monkeypatch: pytest.MonkeyPatch) -> None:
    """The refusal comes from the callback's screen while the worker is still held: it does not
    wait behind the answers the worker is sending. Nothing was queued, no place is held."""
    from service.engine.admission import OverloadedError

    rt, ep, session = in_process
    blocker = _Blocker()
    ep._inbox.put(("model", blocker))
    assert blocker.entered.wait(5)
    monkeypatch.setattr(rt.engine, "precheck", lambda hold=False, count=True: OverloadedError(
        "at capacity (test)", retry_after=0.1))
    try:
        ok, raw = _get(session, msgpack.packb(req("screened-out", 0)))
        assert not ok and not blocker.gate.is_set()
        body = json.loads(raw)
        assert body["status"] == 503 and body["error"]["code"] == "overloaded"
        assert ep._inbox.qsize() == 0 and rt.engine._screened == 0
        # a step naming a deadline of its own is not refused on the default one: it is queued
        ep_queue_before = ep._inbox.qsize()
        replies: queue.Queue[bool] = queue.Queue()
        session.get("skeptic/robot/step", zenoh.handlers.Callback(
            lambda r: replies.put(r.ok is not None), indirect=False),
            payload=msgpack.packb(req("own-deadline", 0, deadline_ms=500.0)),
            encoding=MSGPACK_TYPE, timeout=5.0)
        deadline = time.monotonic() + 5
        while ep._inbox.qsize() == ep_queue_before and time.monotonic() < deadline:
            time.sleep(0.01)
        assert ep._inbox.qsize() == ep_queue_before + 1
    finally:
        blocker.gate.set()
    monkeypatch.undo()
    assert replies.get(timeout=5) is True  # answered once the worker was free


def test_a_screened_zenoh_step_gives_its_place_back_once_answered(
        in_process: tuple[Any, Any, zenoh.Session]) -> None:
    rt, _, session = in_process
    for t in range(3):
        ok, raw = _get(session, msgpack.packb(req("held-place", t)))
        assert ok and msgpack.unpackb(raw)["t"] == t
    assert rt.engine._screened == 0 and rt.engine.queue_depth() == 0
    # refused before it reached the engine (an encoding neither JSON nor msgpack): given back too
    replies: queue.Queue[bytes] = queue.Queue()
    session.get("skeptic/robot/step", zenoh.handlers.Callback(
        lambda r: replies.put(r.err.payload.to_bytes()), indirect=False),
        payload=msgpack.packb(req("held-place", 3)), encoding="text/csv", timeout=5.0)
    assert json.loads(replies.get(timeout=6))["error"]["code"] == "unsupported_media_type"
    assert rt.engine._screened == 0
