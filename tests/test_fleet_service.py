"""The fleet-facing edges of a real service process: refusals before reading, header timeouts,
503 with Retry-After, the new metrics, and one zenoh service answering many robots' key spaces.
No timed assertions: timeouts are set short and the tests wait far longer than them."""

from __future__ import annotations

import socket
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from fastapi.testclient import TestClient

from clients.launch import ServiceProcess, free_port
from clients.transport.zenoh import ZenohTransport
from service.bundle.manifest import read_manifest
from service.engine.audit import read_episode
from service.fronts.runtime import body_limit
from tests.conftest import TOY, step_body

pytestmark = pytest.mark.timeout(120)


@pytest.fixture(scope="module")
def logs(tmp_path_factory: pytest.TempPathFactory) -> Path:
    return tmp_path_factory.mktemp("fleet-audit")


@pytest.fixture(scope="module")
def svc(logs: Path) -> Iterator[ServiceProcess]:
    with ServiceProcess(TOY, log_dir=logs,
                        extra_args=["--header-timeout", "0.5", "--body-timeout", "0.5"]) as s:
        yield s


def _connect(svc: ServiceProcess) -> socket.socket:
    host, port = svc.url.removeprefix("http://").split(":")
    s = socket.create_connection((host, int(port)), timeout=10)
    return s


def _read_all(s: socket.socket) -> bytes:
    out = b""
    while True:
        try:
            chunk = s.recv(65536)
        except (TimeoutError, ConnectionResetError):
            break
        if not chunk:
            break
        out += chunk
        if b"\r\n\r\n" in out:
            head, _, rest = out.partition(b"\r\n\r\n")
            for line in head.split(b"\r\n"):
                if (line.lower().startswith(b"content-length:")
                        and len(rest) >= int(line.split(b":")[1])):
                    return out
    return out


def test_an_oversized_body_is_refused_from_its_content_length(svc: ServiceProcess) -> None:
    limit = body_limit(read_manifest(TOY))
    with _connect(svc) as s:
        s.sendall(b"POST /step HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                  b"Content-Length: %d\r\n\r\n" % (limit + 1))
        answer = _read_all(s)  # nothing of the body was sent: the refusal cannot have read it
    assert answer.startswith(b"HTTP/1.1 413"), answer[:200]
    assert b'"too_large"' in answer


def test_a_connection_that_never_finishes_its_headers_is_closed(svc: ServiceProcess) -> None:
    with _connect(svc) as s:
        s.sendall(b"POST /step HTTP/1.1\r\nHost: x\r\n")  # and then nothing
        t0 = time.monotonic()
        assert _read_all(s) == b""  # the server closed it (the socket's own timeout is 10 s)
        assert time.monotonic() - t0 < 9.0
    # the service still answers
    with _connect(svc) as s:
        s.sendall(b"GET /health/live HTTP/1.1\r\nHost: x\r\n\r\n")
        assert _read_all(s).startswith(b"HTTP/1.1 200")


def test_a_body_that_never_arrives_is_refused(svc: ServiceProcess) -> None:
    with _connect(svc) as s:
        s.sendall(b"POST /step HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
                  b"Content-Length: 100\r\n\r\n{\"episode_id\"")
        answer = _read_all(s)
    assert answer.startswith(b"HTTP/1.1 408"), answer[:200]
    assert b'"body_timeout"' in answer


def test_steps_answered_over_http_are_in_the_audit_log(svc: ServiceProcess, logs: Path) -> None:
    import httpx

    with httpx.Client(base_url=svc.url) as c:
        for t in range(3):
            assert c.post("/step", json=step_body("audited", t)).status_code == 200
    assert [r["t"] for r in read_episode(logs, "audited")] == [0, 1, 2]


def test_a_step_past_its_deadline_is_503_with_retry_after(make_client) -> None:  # type: ignore[no-untyped-def]
    client: TestClient = make_client()
    rt = client.app.state.runtime
    rt.engine.cost.fixed, rt.engine.cost.per_row, rt.engine.cost.memory = 0.2, 0.0, 1.0
    rt.engine._queued = 1  # a busy engine (an idle one takes any step: test_engine.py)
    r = client.post("/step", json=step_body("slow", 0, deadline_ms=50.0))
    rt.engine._queued = 0
    assert r.status_code == 503 and r.json()["error"]["code"] == "overloaded"
    assert int(r.headers["retry-after"]) >= 1
    assert client.get("/episodes/slow").status_code == 404  # nothing was created
    r = client.post("/step", json=step_body("slow", 0, deadline_ms=5000.0))
    assert r.status_code == 200
    text = client.get("/metrics").text
    assert 'skeptic_refusals_total{cause="deadline"} 1.0' in text
    for name in ("skeptic_queue_depth", "skeptic_batch_size_bucket", "skeptic_queue_wait_seconds",
                 "skeptic_batch_seconds_bucket"):
        assert name in text
    assert client.get("/model").json()["effective"]["aci_window"] == 1024


def test_a_bad_deadline_is_refused(client: TestClient) -> None:
    for bad in (0, 5.0, -1.0, 1e9, "soon"):
        r = client.post("/step", json=step_body("dl", 0, deadline_ms=bad))
        assert r.status_code == 422, bad
    assert client.get("/episodes/dl").status_code == 404


def test_one_zenoh_service_serves_every_robots_key_space(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    args = ["--zenoh-listen", endpoint, "--robot", "*"]
    with ServiceProcess(TOY, log_dir=tmp_path, extra_args=args), \
            ZenohTransport(endpoint, robot="arm-1", path="query", timeout=10) as q, \
            ZenohTransport(endpoint, robot="arm-2", path="pubsub", timeout=10) as p:
        for t in range(3):
            a = q.step(step_body("ep-arm-1", t))
            b = p.step(step_body("ep-arm-2", t, state=(-2.5, 0.2)))
            assert a["episode_id"] == "ep-arm-1" and a["t"] == t
            assert b["episode_id"] == "ep-arm-2" and b["t"] == t
        assert q.episode("ep-arm-1")["steps"] == 3
        assert p.end("ep-arm-2")["steps"] == 3
    assert [r["t"] for r in read_episode(tmp_path, "ep-arm-2")] == [0, 1, 2]


SECRET = "robot-7-secret-0123456789"


def test_an_episode_with_a_secret_belongs_to_its_robot(client: TestClient) -> None:
    assert client.post("/step", json=step_body("owned", 0, episode_secret=SECRET)).status_code \
        == 200
    for body in (step_body("owned", 1), step_body("owned", 1, episode_secret="x" * 20),
                 step_body("owned", 0)):  # a retry without the secret too
        r = client.post("/step", json=body)
        assert r.status_code == 403 and r.json()["error"]["code"] == "wrong_secret"
    assert client.post("/episodes/owned/end").status_code == 403
    assert client.get("/episodes/owned", headers={"X-Episode-Secret": "y" * 20}).status_code \
        == 403
    got = client.get("/episodes/owned", headers={"X-Episode-Secret": SECRET}).json()
    assert got["last_t"] == 0 and got["steps"] == 1  # nothing above moved it
    assert client.post("/step", json=step_body("owned", 1, episode_secret=SECRET)).status_code \
        == 200
    r = client.post("/episodes/owned/end", headers={"X-Episode-Secret": SECRET})
    assert r.status_code == 200 and r.json()["steps"] == 2


def test_a_filter_other_than_the_episodes_is_refused(client: TestClient) -> None:
    assert client.post("/step", json=step_body("f", 0, filter="latentsafe")).status_code == 200
    r = client.post("/step", json=step_body("f", 1, filter="pessimistic"))
    assert r.status_code == 409 and r.json()["error"]["code"] == "filter_mismatch"
    assert client.get("/episodes/f").json()["last_t"] == 0
    assert client.post("/step", json=step_body("f", 1, filter="latentsafe")).status_code == 200
    assert client.post("/step", json=step_body("f", 2)).status_code == 200  # None: the episode's


KEY = TOY.parents[1] / "keys" / "skeptic-bundles.pub"


def test_a_service_given_the_key_serves_the_signed_bundle_and_names_its_digest(
    make_client,  # type: ignore[no-untyped-def]
) -> None:
    from service.bundle.manifest import bundle_digest

    client: TestClient = make_client(trusted_key=KEY)
    info = client.get("/model").json()
    assert info["verified"] is True and info["digest"] == bundle_digest(TOY)
    r = client.post("/step", json=step_body("signed", 0)).json()
    assert r["bundle_digest"] == info["digest"]
    audit = read_episode(client.app.state.runtime.config.audit.log_dir, "signed")
    assert audit[0]["response"]["bundle_digest"] == info["digest"]


def test_a_tampered_bundle_is_refused_by_a_service_given_the_key(tmp_path: Path) -> None:
    import json
    import shutil
    import subprocess
    import sys

    bundle = tmp_path / "toy"
    shutil.copytree(TOY, bundle)
    m = json.loads((bundle / "manifest.json").read_text())
    m["filter"]["delta"] = -1000.0
    (bundle / "manifest.json").write_text(json.dumps(m))
    r = subprocess.run([sys.executable, "-m", "service", "--bundle", str(bundle),
                        "--trusted-key", str(KEY), "--port", str(free_port())],
                       capture_output=True, text=True, timeout=60)
    assert r.returncode == 2
    assert "refused" in r.stderr and "changed after it was signed" in r.stderr, r.stderr


def test_under_overload_a_step_is_refused_before_its_body_is_parsed(make_client) -> None:  # type: ignore[no-untyped-def]
    client: TestClient = make_client()
    eng = client.app.state.runtime.engine
    eng.cost.fixed, eng.cost.per_row, eng.cost.memory = 0.2, 0.0, 1.0
    eng._queued = 1  # a busy engine (an idle one takes any step: test_engine.py)
    r = client.post("/step", content=b"{not json at all", headers={"content-type":
                                                                  "application/json"})
    eng._queued = 0
    assert r.status_code == 503 and r.json()["error"]["code"] == "overloaded"  # not a 400
    eng.cost.fixed = 0.0001
    eng.front_lag = 0.5  # a slow event loop, but nothing queued: the step is admitted
    assert client.post("/step", json=step_body("lagged", 0)).status_code == 200
    eng._queued = 1  # with steps queued, the lag counts as much as the queue
    r = client.post("/step", json=step_body("lagged", 1))
    eng._queued = 0
    assert r.status_code == 503
    eng.front_lag = 0.0
    assert client.post("/step", content=b"{not json at all").status_code == 400


def test_tokens_name_clients_that_own_their_episodes(make_client, tmp_path: Path) -> None:  # type: ignore[no-untyped-def]
    tok = tmp_path / "tokens"
    tok.write_text("# two clients\nlab-a token-a-123456\nlab-b token-b-654321\n")
    c: TestClient = make_client(token_file=tok, max_episodes=4)
    a = {"authorization": "Bearer token-a-123456"}
    b = {"authorization": "Bearer token-b-654321"}
    assert c.post("/step", json=step_body("a-1", 0), headers=a).status_code == 200
    for r in (c.post("/step", json=step_body("a-1", 1), headers=b),
              c.post("/step", json=step_body("a-1", 0), headers=b),  # a retry too
              c.post("/episodes/a-1/end", headers=b), c.get("/episodes/a-1", headers=b)):
        assert r.status_code == 403 and r.json()["error"]["code"] == "not_your_episode"
    assert c.get("/episodes/a-1", headers=a).json()["last_t"] == 0
    # three quarters of the 4 slots per client: a third episode of lab-a is refused
    assert c.post("/step", json=step_body("a-2", 0), headers=a).status_code == 200
    assert c.post("/step", json=step_body("a-3", 0), headers=a).status_code == 200
    r = c.post("/step", json=step_body("a-4", 0), headers=a)
    assert r.status_code == 503 and "per client" in r.json()["error"]["message"]
    assert r.headers["retry-after"]
    assert c.post("/step", json=step_body("b-1", 0), headers=b).status_code == 200
    assert c.post("/episodes/a-3/end", headers=a).status_code == 200
    assert c.post("/step", json=step_body("a-4", 0), headers=a).status_code == 200
    # readiness says only ready or not without a token
    assert c.get("/health/ready").json() == {"status": "ready"}
    assert c.get("/health/ready", headers=a).json()["episodes"] == 4


def test_a_bad_token_file_is_refused_with_its_line(tmp_path: Path) -> None:
    from service.fronts.auth import Tokens

    f = tmp_path / "t"
    for text, why in (("", "empty"), ("a b c\n", ":1"), ("bad/name tok\n", "client name"),
                      ("x tok\ny tok\n", "twice")):
        f.write_text(text)
        with pytest.raises(ValueError, match=why):
            Tokens.read(f)
