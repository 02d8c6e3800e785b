"""The HTTP fast path (small POST /step answered from the parser's callbacks) against uvicorn's
ASGI path on the same requests: same statuses, error codes and decisions, answers in order on a
pipelined connection, `Connection: close` honoured, and whatever the fast path does not take
(a large body, chunked encoding) still answered by the ASGI route. Real service processes on
loopback; no timed assertions."""

from __future__ import annotations

import json
import socket
import time
from collections.abc import Iterator

import httpx
import msgpack
import pytest

from clients.launch import ServiceProcess
from service.fronts.step_route import INLINE_PARSE_BYTES
from tests.conftest import TOY, step_body

pytestmark = pytest.mark.timeout(120)

TOKEN = "token-fast-path-123456"
MAX_BODY = 4 * INLINE_PARSE_BYTES
"""Above what the fast path takes, so that a body between the two goes the ASGI way."""


@pytest.fixture(scope="module")
def pair(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, ServiceProcess]]:
    tokens = tmp_path_factory.mktemp("tokens") / "tokens"
    tokens.write_text(f"lab {TOKEN}\n")
    args = ["--token-file", str(tokens), "--body-timeout", "0.5",
            "--max-body-bytes", str(MAX_BODY)]
    with ServiceProcess(TOY, extra_args=[*args, "--fast-path"]) as fast, \
            ServiceProcess(TOY, extra_args=[*args, "--no-fast-path"]) as asgi:
        yield {"fast": fast, "asgi": asgi}


def _connect(svc: ServiceProcess) -> socket.socket:
    host, port = svc.url.removeprefix("http://").split(":")
    return socket.create_connection((host, int(port)), timeout=10)


def _request(body: bytes, *, ctype: str = "application/json", token: str | None = TOKEN,
             extra: bytes = b"") -> bytes:
    auth = b"Authorization: Bearer %s\r\n" % token.encode() if token else b""
    return (b"POST /step HTTP/1.1\r\nHost: x\r\nContent-Type: %s\r\n%s%s"
            b"Content-Length: %d\r\n\r\n" % (ctype.encode(), auth, extra, len(body))) + body


def _read_answers(s: socket.socket, n: int) -> list[tuple[int, dict[bytes, bytes], bytes]]:
    """n answers off one connection, in the order they came."""
    buf, out = b"", []
    while len(out) < n:
        while b"\r\n\r\n" not in buf:
            chunk = s.recv(65536)
            if not chunk:
                raise ConnectionError(f"closed after {len(out)} answers")
            buf += chunk
        head, _, buf = buf.partition(b"\r\n\r\n")
        lines = head.split(b"\r\n")
        status = int(lines[0].split()[1])
        headers = {k.strip().lower(): v.strip()
                   for k, _, v in (line.partition(b":") for line in lines[1:])}
        length = int(headers[b"content-length"])
        while len(buf) < length:
            chunk = s.recv(65536)
            if not chunk:
                raise ConnectionError("closed mid-body")
            buf += chunk
        out.append((status, headers, buf[:length]))
        buf = buf[length:]
    return out


def _decision(body: bytes, headers: dict[bytes, bytes]) -> dict:
    data = (msgpack.unpackb(body) if headers[b"content-type"].startswith(b"application/msgpack")
            else json.loads(body))
    data.pop("latency_ms", None)
    # the two services are two owners, each stamping its own epoch: both must be there
    assert data.pop("owner") and data.pop("epoch") > 0
    return data


def _one(svc: ServiceProcess, raw: bytes) -> tuple[int, dict[bytes, bytes], bytes]:
    with _connect(svc) as s:
        s.sendall(raw)
        return _read_answers(s, 1)[0]


def test_the_fast_path_answers_every_case_as_the_asgi_route_does(
        pair: dict[str, ServiceProcess]) -> None:
    cases = {
        "json step": _request(json.dumps(step_body("same-json", 0)).encode()),
        "msgpack step": _request(msgpack.packb(step_body("same-mp", 0)),
                                 ctype="application/msgpack",
                                 extra=b"Accept: application/msgpack\r\n"),
        "no token": _request(json.dumps(step_body("same-anon", 0)).encode(), token=None),
        "bad token": _request(json.dumps(step_body("same-bad", 0)).encode(), token="nope"),
        "not json": _request(b"{not json"),
        "wrong shape": _request(json.dumps({**step_body("same-shape", 0),
                                            "observation": {"state": [1.0]}}).encode()),
        "media type": _request(b"x=1", ctype="application/x-www-form-urlencoded"),
    }
    seen: dict[str, dict[str, tuple[int, object]]] = {}
    for name, svc in pair.items():
        for case, raw in cases.items():
            status, headers, body = _one(svc, raw)
            what: object = (_decision(body, headers) if status == 200
                            else json.loads(body)["error"]["code"])
            seen.setdefault(case, {})[name] = (status, what)
    for case, answers in seen.items():
        assert answers["fast"] == answers["asgi"], case
    for name, svc in pair.items():  # and each service answered them the way it was told to
        text = httpx.get(svc.url + "/metrics",
                         headers={"Authorization": f"Bearer {TOKEN}"}).text
        assert f'skeptic_http_steps_total{{path="{name}"}} {len(cases)}.0' in text, name
        other = "asgi" if name == "fast" else "fast"
        assert f'skeptic_http_steps_total{{path="{other}"}} 0.0' in text, name
    assert seen["json step"]["fast"][0] == 200 and seen["msgpack step"]["fast"][0] == 200
    assert seen["no token"]["fast"] == (401, "unauthorized")
    assert seen["not json"]["fast"][0] == 400
    assert seen["wrong shape"]["fast"][0] == 422


def test_pipelined_steps_are_answered_in_order_on_one_connection(
        pair: dict[str, ServiceProcess]) -> None:
    for name, svc in pair.items():
        eid = f"piped-{name}"
        raw = b"".join(_request(json.dumps(step_body(eid, t, state=(-2.0 + 0.1 * t, 0.1)))
                                .encode()) for t in range(4))
        with _connect(svc) as s:
            s.sendall(raw)  # four requests in one write: the parser sees them back to back
            answers = _read_answers(s, 4)
        assert [st for st, _, _ in answers] == [200] * 4, name
        assert [json.loads(b)["t"] for _, _, b in answers] == [0, 1, 2, 3], name


def test_connection_close_is_honoured_and_keep_alive_is_the_default(
        pair: dict[str, ServiceProcess]) -> None:
    svc = pair["fast"]
    with _connect(svc) as s:
        for t in range(3):  # one keep-alive connection, three steps
            s.sendall(_request(json.dumps(step_body("kept", t)).encode()))
            status, headers, _ = _read_answers(s, 1)[0]
            assert status == 200 and headers.get(b"connection") != b"close"
        s.sendall(_request(json.dumps(step_body("kept", 3)).encode(),
                           extra=b"Connection: close\r\n"))
        status, headers, _ = _read_answers(s, 1)[0]
        assert status == 200 and headers[b"connection"] == b"close"
        assert s.recv(1) == b""  # and the server closed it


def test_an_idle_keep_alive_connection_is_closed_after_its_timeout_and_a_busy_one_is_not(
) -> None:
    """After a fast-path answer the keep-alive timeout is swept (not a timer per answer): a
    connection idle past `--keep-alive` is closed; one that steps more often stays open."""
    with ServiceProcess(TOY, extra_args=["--keep-alive", "1"]) as svc, \
            _connect(svc) as busy, _connect(svc) as idle:
        idle.sendall(_request(json.dumps(step_body("idle", 0)).encode(), token=None))
        assert _read_answers(idle, 1)[0][0] == 200
        for t in range(8):  # 2 s of steps, every 0.25 s, on the other connection
            busy.sendall(_request(json.dumps(step_body("busy", t)).encode(), token=None))
            assert _read_answers(busy, 1)[0][0] == 200, t
            time.sleep(0.25)
        idle.settimeout(10)
        assert idle.recv(1) == b""  # closed by the server, 1 to 1.25 s after its answer


def test_what_the_fast_path_does_not_take_is_still_answered(
        pair: dict[str, ServiceProcess]) -> None:
    svc = pair["fast"]
    # a chunked body: the ASGI route reads it
    body = json.dumps(step_body("chunked", 0)).encode()
    raw = (b"POST /step HTTP/1.1\r\nHost: x\r\nContent-Type: application/json\r\n"
           b"Authorization: Bearer %s\r\nTransfer-Encoding: chunked\r\n\r\n"
           b"%x\r\n%s\r\n0\r\n\r\n" % (TOKEN.encode(), len(body), body))
    status, _, answer = _one(svc, raw)
    assert status == 200 and json.loads(answer)["t"] == 0
    # a body past the fast path's limit (padding whitespace is valid JSON): parsed off the loop
    big = json.dumps(step_body("padded", 0)).encode() + b" " * (2 * INLINE_PARSE_BYTES)
    status, _, answer = _one(svc, _request(big))
    assert status == 200 and json.loads(answer)["t"] == 0, answer[:200]
    # past the service's limit: refused from the Content-Length, as ever
    status, _, answer = _one(svc, _request(b" " * (MAX_BODY + 1)))
    assert status == 413 and json.loads(answer)["error"]["code"] == "too_large"
    # a body that stops arriving: 408 from the fast path's own timer, then closed
    with _connect(svc) as s:
        s.sendall(_request(b"x" * 100)[:-90])
        status, _, answer = _read_answers(s, 1)[0]
        assert status == 408 and json.loads(answer)["error"]["code"] == "body_timeout"
        assert s.recv(1) == b""
    text = httpx.get(svc.url + "/metrics", headers={"Authorization": f"Bearer {TOKEN}"}).text
    assert 'skeptic_request_errors_total{code="body_timeout"} 1.0' in text  # counted as ASGI's


def test_a_batch_answered_one_per_turn_reaches_every_connection() -> None:
    """Steps of many robots sent at once share batches; with one step parsed and one answer
    written per turn of the event loop (the intake and the outbox at their smallest) each
    connection still gets its own answer, and a second round on the same keep-alive
    connections too."""
    with ServiceProcess(TOY, extra_args=["--answers-per-turn", "1",
                                         "--parse-ms-per-turn", "0.000001"]) as svc:
        socks = [_connect(svc) for _ in range(24)]
        try:
            for t in range(2):
                for i, s in enumerate(socks):  # all sent before any is read
                    s.sendall(_request(json.dumps(step_body(f"turn-{i}", t)).encode(),
                                       token=None))
                for i, s in enumerate(socks):
                    status, _, body = _read_answers(s, 1)[0]
                    answer = json.loads(body)
                    assert status == 200, body
                    assert (answer["episode_id"], answer["t"]) == (f"turn-{i}", t)
            text = httpx.get(svc.url + "/metrics").text
            assert 'skeptic_http_steps_total{path="fast"} 48.0' in text
            sizes = [line for line in text.splitlines()
                     if line.startswith("skeptic_batch_size_count")]
            assert sizes and float(sizes[0].split()[-1]) < 48  # they did share batches
        finally:
            for s in socks:
                s.close()
