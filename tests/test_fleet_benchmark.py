"""The fleet load generator: its pre-built bodies, its latency and miss accounting (pure, on
synthetic schedules) and one tiny live run per transport against the toy bundle, where the
service's own count of answered steps must equal the generator's. No timed assertions."""

from __future__ import annotations

import contextlib
import json
import re
import socket
import struct
import sys
import time
from collections.abc import Iterator
from pathlib import Path

import httpx
import msgpack
import numpy as np
import pytest

from benchmarks import fleet
from benchmarks.fleet import (
    HttpDriver,
    Ledger,
    build_step_body,
    http_step_request,
    parse_response_head,
    robot_request,
    tick_schedule,
)
from clients.launch import ServiceProcess, free_port
from service.bundle.manifest import read_manifest
from service.wire.names import MSGPACK_TYPE
from service.wire.step_codec import parse_step_request
from service.wire.validation import check_step
from tests.conftest import TOY, count_thread_starts

T_VALUES = (0, 1, 127, 128, 255, 65535, 65536, 123456789, 2**32 - 1)


def _request() -> dict:
    m = read_manifest(TOY)
    return robot_request(m, "fleet-x-0-3", np.random.default_rng(0), "pessimistic")


def test_the_fixed_width_body_round_trips_to_the_request_for_every_t() -> None:
    req = _request()
    body = build_step_body(req)
    size = len(body.data)
    assert body.data[body.t_offset - 1] == 0xCE  # the uint32 marker, whatever t is
    m = read_manifest(TOY)
    for t in T_VALUES:
        body.set_t(t)
        assert len(body.data) == size and body.t() == t
        raw = bytes(body.data)
        assert msgpack.unpackb(raw, raw=False) == {**req, "t": t}
        parsed = parse_step_request(raw, MSGPACK_TYPE)  # what the service reads
        assert parsed.t == t and parsed.episode_id == req["episode_id"]
        assert parsed.filter == "pessimistic"
        check_step(parsed, m)  # a valid step for the bundle, not merely valid msgpack
    assert msgpack.packb({**req, "t": 5}, use_bin_type=True) != bytes(body.data)  # not minimal


def test_t_outside_uint32_is_refused() -> None:
    for t in (-1, 2**32):
        with pytest.raises(ValueError):
            build_step_body({**_request(), "t": t})


def test_the_http_request_patches_t_inside_the_body_and_declares_its_length() -> None:
    body = build_step_body(_request())
    req = http_step_request("127.0.0.1:9", body, "ep-7")
    for t in (0, 7, 70000):
        req.set_t(t)
        head, _, payload = bytes(req.data).partition(b"\r\n\r\n")
        assert head.startswith(b"POST /step HTTP/1.1\r\n")
        assert b"\r\nX-Episode-Id: ep-7\r\n" in head
        length = int(re.search(rb"Content-Length: (\d+)", head).group(1))  # type: ignore[union-attr]
        assert length == len(payload)
        assert msgpack.unpackb(payload, raw=False)["t"] == t


def test_response_heads_are_found_only_when_whole() -> None:
    a = b"HTTP/1.1 200 OK\r\ncontent-type: application/msgpack\r\ncontent-length: 3\r\n\r\nabc"
    b = (b"HTTP/1.1 503 Service Unavailable\r\nContent-Length: 13\r\n\r\n"
         b'{"error":{}}\n')
    assert parse_response_head(a[:-1]) is None
    assert parse_response_head(a[:20]) is None
    status, start, end = parse_response_head(a + b)  # type: ignore[misc]
    assert (status, a[start:end], end) == (200, b"abc", len(a))
    status, start, end = parse_response_head((a + b)[end:])  # type: ignore[misc]
    assert status == 503 and end == len(b)
    with pytest.raises(ValueError):
        parse_response_head(b"HTTP/1.1 200 OK\r\ntransfer-encoding: chunked\r\n\r\n")


def test_error_codes_are_read_from_the_error_body() -> None:
    assert fleet.error_code(b'{"error": {"code": "overloaded", "message": "x"}}') == "overloaded"
    assert fleet.error_code(b"<html>") == "unreadable_error_body"


def test_ticks_follow_each_robots_phase_in_time_order() -> None:
    phases, period = [0.05, 0.0, 0.09], 0.1
    ticks = list(tick_schedule(phases, period, 10.0, 10.35))
    times = [t for t, _ in ticks]
    assert times == sorted(times) and all(10.0 <= t < 10.35 for t in times)
    for i, ph in enumerate(phases):
        mine = [t for t, r in ticks if r == i]
        assert len(mine) == (4 if ph < 0.05 else 3)
        assert np.allclose(np.diff(mine), period)
        assert mine[0] == pytest.approx(10.0 + ph)


def test_a_late_answer_is_a_miss_and_a_tick_while_outstanding_is_not_sent() -> None:
    led = Ledger(robots=1, period=0.1, window=(0.0, 1.0))
    assert led.tick(0, 0.0) == 0
    assert led.answer(0, 0, 0.04)             # 40 ms: on time
    assert led.tick(0, 0.1) == 1
    assert led.answer(0, 1, 0.25)             # 150 ms after its tick: late
    assert led.tick(0, 0.3) == 2
    assert led.tick(0, 0.4) is None           # step 2 still outstanding: not sent, missed
    assert led.tick(0, 0.5) is None
    assert led.answer(0, 2, 0.52)             # 220 ms: late as well
    assert led.tick(0, 0.6) == 3              # the next t, not the tick count
    assert led.answer(0, 3, 0.6999)
    s = led.summary(seconds=1.0)
    assert s["ticks"] == 6 and s["sent"] == 4 and s["answered"] == 4
    assert s["missed"] == {"count": 4, "pct": pytest.approx(400 / 6), "not_sent": 2, "late": 2,
                           "failed": 0, "unanswered": 0}
    assert s["latency_ms"]["max"] == pytest.approx(220.0)
    assert s["latency_ms"]["p50"] == pytest.approx((99.9 + 150.0) / 2)
    assert s["steps_per_s"] == pytest.approx(4.0)


def test_latency_runs_from_the_tick_not_from_the_send() -> None:
    led = Ledger(robots=1, period=0.1, window=(0.0, 1.0))
    assert led.tick(0, 0.2, now=0.27) == 0    # the generator itself was 70 ms late
    led.answer(0, 0, 0.33)
    s = led.summary(1.0)
    assert s["latency_ms"]["p50"] == pytest.approx(130.0)
    assert s["missed"]["late"] == 1
    assert s["send_lag_ms"]["max"] == pytest.approx(70.0)


def test_an_answer_read_late_is_timed_by_when_it_arrived() -> None:
    led = Ledger(robots=1, period=0.1, window=(0.0, 1.0))
    led.tick(0, 0.2, now=0.2)
    led.answer(0, 0, 0.23, read=0.29)
    s = led.summary(1.0)
    assert s["latency_ms"]["p50"] == pytest.approx(30.0)
    assert s["read_lag_ms"]["max"] == pytest.approx(60.0)
    assert s["missed"]["late"] == 0


def test_kernel_arrival_reads_the_stamp_and_falls_back_to_now() -> None:
    stamp = struct.pack("qq", 1000, 250_000_000)  # wall time 1000.25
    anc = [(socket.SOL_SOCKET, fleet.SO_TIMESTAMPNS or 35, stamp)]
    assert fleet.kernel_arrival(anc, now=50.0, wall=1000.30) == pytest.approx(49.95)
    assert fleet.kernel_arrival([], now=50.0, wall=1000.30) == 50.0


def _answer_read_late(kernel_timestamps: bool, hold: float) -> dict:
    """One step over HttpDriver to a bare socket that answers at once; the generator reads the
    answer `hold` seconds later."""
    # Linux turns receive stamping on in deferred work once the first socket asks for it, and
    # a packet that arrives before then is stamped when it is read: ask early, as a fleet
    # run's warm-up does (a CI run met exactly that, latency 200 ms)
    keeper = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    if kernel_timestamps:
        fleet.enable_kernel_timestamps(keeper)
        time.sleep(0.2)
    srv = socket.create_server(("127.0.0.1", 0))
    led = Ledger(robots=1, period=1.0, window=(0.0, 1e12))
    driver = HttpDriver(f"http://127.0.0.1:{srv.getsockname()[1]}", [build_step_body(_request())],
                        led, ["e"], kernel_timestamps=kernel_timestamps)
    peer, _ = srv.accept()
    try:
        now = fleet._CLOCK()
        t = led.tick(0, now, now=now)
        assert t == 0
        driver.send(0, t)
        got = b""
        while len(got) < len(driver.conns[0].req.data):  # the whole request, then the answer
            got += peer.recv(1 << 16)
        peer.sendall(b"HTTP/1.1 200 OK\r\ncontent-length: 2\r\n\r\n{}")
        answered = fleet._CLOCK()
        time.sleep(hold)
        driver.wait(0.5)
        s = led.summary(1.0)
        s["answered_after_ms"] = (answered - now) * 1e3
        return s
    finally:
        driver.close()
        peer.close()
        srv.close()
        keeper.close()


@pytest.mark.skipif(sys.platform != "linux", reason="SO_TIMESTAMPNS is Linux's")
def test_the_generators_own_delay_reading_an_answer_is_not_charged_to_the_service() -> None:
    hold = 0.2
    stamped = _answer_read_late(True, hold)
    assert stamped["answered"] == 1
    # timed when the answer reached the socket (the peer's send), not 200 ms later at the read
    assert stamped["latency_ms"]["p50"] <= stamped["answered_after_ms"] + 50
    assert stamped["read_lag_ms"]["p50"] >= hold * 1e3 - 1
    read = _answer_read_late(False, hold)
    assert read["latency_ms"]["p50"] >= hold * 1e3
    assert read["read_lag_ms"] is None


def test_warm_up_ticks_are_sent_but_not_counted_and_failures_are_misses_by_code() -> None:
    led = Ledger(robots=3, period=0.1, window=(1.0, 2.0))
    assert led.tick(0, 0.5) == 0 and led.answer(0, 0, 0.9)         # warm-up
    assert led.tick(0, 1.0) == 1 and led.answer(0, 1, 1.01, 503, "overloaded")
    assert led.tick(1, 1.0) == 0 and led.answer(1, 0, 1.02, 503, "too_many_episodes")
    assert led.tick(2, 1.0) == 0 and led.answer(2, 0, 1.03, 422, "invalid_request")
    assert led.tick(0, 1.1) == 2 and led.lost(0, 2, "timeout")
    assert not led.lost(0, 2, "no_answer")                         # settled already
    assert not led.answer(0, 2, 1.2)                               # a stray answer
    assert led.tick(1, 1.9) == 1                                   # never answered
    assert led.tick(2, 2.0) == 1                                   # after the window
    led.finish()
    s = led.summary(1.0)
    assert s["ticks"] == 5 and s["answered"] == 0 and s["answered_total"] == 1
    assert s["refusals"] == {"overloaded": 1, "too_many_episodes": 1}
    assert s["errors"] == {"invalid_request": 1, "timeout": 1}
    assert s["missed"]["failed"] == 4 and s["missed"]["unanswered"] == 1
    assert s["missed"]["count"] == 5 and s["stray_answers"] == 1


def test_requests_outstanding_past_the_timeout_are_reported() -> None:
    led = Ledger(robots=2, period=0.1, window=(0.0, 10.0))
    led.tick(0, 0.0)
    led.tick(1, 0.05)
    led.answer(1, 0, 0.06)
    assert led.expired(now=2.0, timeout=1.0) == [(0, 0)]
    assert led.expired(now=0.5, timeout=1.0) == []


# ---- live, against the toy bundle ----------------------------------------------------------


def _steps_in_metrics(url: str) -> float:
    text = httpx.get(url + "/metrics").text
    return sum(float(v) for kind, v in re.findall(
        r'^skeptic_steps_total\{[^}]*kind="(\w+)"[^}]*\} (\S+)$', text, re.M) if kind != "retry")


def _check_levels(res: dict) -> None:
    assert [r["robots"] for r in res["levels"]] == [2]
    for r in res["levels"]:
        assert r["answered"] > 0 and r["ticks"] >= r["sent"] >= r["answered"]
        assert r["answered_total"] >= r["answered"]
        assert r["service_steps"] == r["answered_total"]  # the service counted what we saw
        assert r["stray_answers"] == 0 and r["errors"] == {}
        assert len(r["loadavg"]["end"]) == 3


@pytest.mark.timeout(180)
def test_live_http_run_started_by_the_generator(tmp_path: Path) -> None:
    out = tmp_path / "http.json"
    assert fleet.main(["--bundle", str(TOY), "--robots", "2", "--seconds", "2", "--warmup",
                       "0.5", "--transport", "http", "--json", str(out), "--quiet",
                       "--episode-prefix", "fleet-test"]) == 0
    res = json.loads(out.read_text())
    _check_levels(res)
    r = res["levels"][0]
    assert r["service_cpu_cores"] is not None and r["service_rss_mb"]["end"] > 0
    assert 0 < r["service_main_thread_cores"] < r["service_cpu_cores"]  # the event loop's share
    assert r["admission"] and r["admission"][0]["margin_ms"] >= 0  # read from /metrics
    assert r["admission"][0]["batch_spread"] >= 1
    assert r["probe_ms"] > 0  # the machine's speed before the level, and its steal during it
    assert r["generator_us_per_tick"] > 0  # and its speed during it
    assert r["steal_pct"] is None or 0.0 <= r["steal_pct"] <= 100.0
    assert res["command"].startswith("python -m benchmarks.fleet --bundle")
    fig = tmp_path / "fig.png"
    assert fleet.main(["plot", str(out), str(out), "--labels", "a", "b", "--out", str(fig)]) == 0
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


@pytest.mark.timeout(180)
def test_live_zenoh_runs_match_the_services_metrics(tmp_path: Path,
                                                    monkeypatch: pytest.MonkeyPatch) -> None:
    """... and the generator starts no Python thread per get (zenoh-python's default callback
    does: that was half its CPU over zenoh)."""
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    with ServiceProcess(TOY, extra_args=["--zenoh-listen", endpoint]) as svc:
        assert _steps_in_metrics(svc.url) == 0
        starts = count_thread_starts(monkeypatch)
        totals = 0
        for path in ("query", "pubsub"):
            out = tmp_path / f"{path}.json"
            assert fleet.main(["--bundle", str(TOY), "--robots", "2", "--seconds", "2",
                               "--warmup", "0.5", "--transport", "zenoh", "--zenoh-path", path,
                               "--url", svc.url, "--zenoh-endpoint", endpoint,
                               "--episode-prefix", f"fleet-{path}", "--json", str(out),
                               "--quiet"]) == 0
            res = json.loads(out.read_text())
            _check_levels(res)
            totals += res["levels"][0]["answered_total"]
        assert totals > 60 and len(starts) <= 4, starts  # the pub/sub path's subscriber: one
        assert _steps_in_metrics(svc.url) == totals
        assert httpx.get(svc.url + "/health/ready").json()["episodes"] == 0  # all were ended


@pytest.mark.timeout(180)
@pytest.mark.parametrize("transport", ["http", "zenoh"])
def test_a_run_over_two_workers_counts_every_step_on_the_workers(tmp_path: Path,
                                                                 transport: str) -> None:
    """--workers 2: nginx or a zenoh fleet in front; the workers together counted every answer
    the generator saw, and the measured CPU covers more than one process."""
    out = tmp_path / f"{transport}.json"
    assert fleet.main(["--bundle", str(TOY), "--robots", "4", "--seconds", "1.5", "--warmup",
                       "0.5", "--transport", transport, "--workers", "2", "--json", str(out),
                       "--quiet", "--episode-prefix", f"w2-{transport}"]) == 0
    res = json.loads(out.read_text())
    assert [r["robots"] for r in res["levels"]] == [4]
    r = res["levels"][0]
    assert r["answered"] > 0 and r["service_steps"] == r["answered_total"]
    assert r["stray_answers"] == 0 and r["errors"] == {}
    assert len(res["service"]["more_pids_measured"]) == 2  # the other worker and the front
    assert "x2" in fleet.default_label(res)


def test_the_table_names_the_most_robots_held() -> None:
    from benchmarks.fleet import table

    def level(robots: int, p99: float, pct: float) -> dict:
        return {"robots": robots, "steps_per_s": robots * 15.0,
                "latency_ms": {"p50": 5.0, "p99": p99, "max": p99 + 1},
                "missed": {"pct": pct}, "refusals": {"overloaded": 3} if pct else {},
                "refusal_ms": {"p99": 1.5}, "service_cpu_cores": 1.0,
                "service_rss_mb": {"end": 100.0}}

    run = {"label": "x", "deadline_ms": 1000 / 15,
           "levels": [level(8, 20.0, 0.0), level(16, 40.0, 0.05), level(32, 70.0, 0.0),
                      level(64, 30.0, 5.0)]}
    out = table([run])
    assert "x: holds **16** robots" in out  # 32 is too slow, 64 misses too many
    assert out.count("| x |") == 4 and "3 (1.5)" in out
    assert "host-limited" not in out
    run["levels"][3]["steal_pct"] = 40.0  # the hypervisor took 40 % of the CPU in that level
    out = table([run])
    assert out.count("host-limited") == 1 and "| no (host-limited) |" in out


def test_a_level_the_host_starved_says_so() -> None:
    from benchmarks.fleet import format_row

    r = {"robots": 64, "steps_per_s": 900.0, "latency_ms": {"p50": 5.0, "p99": 90.0, "max": 99.0},
         "missed": {"count": 10, "pct": 1.0}, "refusals": {}, "errors": {},
         "service_cpu_cores": 1.0, "service_rss_mb": {"start": 1.0, "end": 2.0},
         "generator_cpu_cores": 0.1, "loadavg": {"end": [1.0]}, "steal_pct": 0.4}
    assert "host-limited" not in format_row(r)
    r["steal_pct"] = 44.9
    assert "host-limited: the hypervisor took 45 % of the CPU" in format_row(r)


def test_the_overload_plot_counts_the_runs_that_meet_both_targets(tmp_path: Path) -> None:
    def run(refusal: float | None, p99: float, refused: int = 10) -> dict:
        level = {"robots": 128, "refusals": {"overloaded": refused} if refused else {},
                 "refusal_ms": {"p50": None, "p99": refusal, "max": None},
                 "latency_ms": {"p50": 30.0, "p99": p99, "max": 90.0}}
        held = {**level, "robots": 64, "refusals": {}, "refusal_ms": {"p99": None}}
        return {"levels": [held, level]}

    paths = []
    for i, r in enumerate([run(4.0, 60.0), run(6.0, 60.0), run(4.0, 70.0), run(3.0, 66.0),
                           run(None, 50.0, refused=0)]):  # the last refused nothing: no point
        paths.append(tmp_path / f"r{i}.json")
        paths[-1].write_text(json.dumps(r))
    fig = tmp_path / "overload.png"
    assert fleet.overload_plot([("after", [json.loads(p.read_text()) for p in paths])], 128,
                               fig) == {"after": (2, 4)}
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert fleet.main(["overload", "--robots", "128", "--group", "a", *map(str, paths[:2]),
                       "--group", "b", str(paths[2]), "--out", str(fig)]) == 0
    with pytest.raises(SystemExit):
        fleet.main(["overload", "--robots", "128", "--group", "lonely", "--out", str(fig)])


@contextlib.contextmanager
def _answered_at_once(robots: int, kernel_timestamps: bool = False
                      ) -> Iterator[tuple[HttpDriver, Ledger]]:
    """`robots` steps over HttpDriver to bare sockets that have all answered before the
    generator reads any of them (a batch's answers, arriving together)."""
    srv = socket.create_server(("127.0.0.1", 0))
    led = Ledger(robots=robots, period=1.0, window=(0.0, 1e12))
    body = build_step_body(_request())
    driver = HttpDriver(f"http://127.0.0.1:{srv.getsockname()[1]}", [body] * robots, led,
                        [f"e{i}" for i in range(robots)], kernel_timestamps=kernel_timestamps)
    peers = [srv.accept()[0] for _ in range(robots)]
    try:
        now = fleet._CLOCK()
        for i in range(robots):
            assert led.tick(i, now, now=now) == 0
            driver.send(i, 0)
        size = len(driver.conns[0].req.data)
        by_port = {p.getpeername()[1]: p for p in peers}  # accept order need not be connect's
        for c in driver.conns:
            peer = by_port[c.sock.getsockname()[1]]  # type: ignore[union-attr]
            got = b""
            while len(got) < size:
                got += peer.recv(1 << 16)
            peer.sendall(b"HTTP/1.1 200 OK\r\ncontent-length: 2\r\n\r\n{}")
        time.sleep(0.1)  # every answer is in its socket
        yield driver, led
    finally:
        driver.close()
        for p in peers:
            p.close()
        srv.close()


def test_a_due_robot_is_freed_by_its_own_answer_without_draining_the_others() -> None:
    with _answered_at_once(3) as (driver, led):
        driver.collect_robot(1)
        assert led.outstanding[1] is None  # its answer was read: free for its tick
        assert led.outstanding[0] is not None and led.outstanding[2] is not None
        driver.collect()
        assert all(o is None for o in led.outstanding)
        assert led.summary(1.0)["answered"] == 3


def test_a_wait_hands_back_at_its_deadline_and_the_rest_stay_ready(
        monkeypatch: pytest.MonkeyPatch) -> None:
    with _answered_at_once(6) as (driver, led):
        clock = iter(range(10**6))
        monkeypatch.setattr(fleet, "_CLOCK", lambda: float(next(clock)))  # 1 s a reading
        driver.wait(0.0)  # the deadline passes after the first ready socket
        assert sum(o is None for o in led.outstanding) == 1
        driver.wait(0.0)
        assert sum(o is None for o in led.outstanding) == 2
        monkeypatch.undo()
        driver.collect()  # the rest were still ready: nothing was lost
        assert all(o is None for o in led.outstanding)
        assert led.summary(1e6)["answered"] == 6


@pytest.mark.parametrize("stamped", [True, False])
def test_a_wait_under_a_millisecond_sleeps_when_the_kernel_stamps_the_answers(
        monkeypatch: pytest.MonkeyPatch, stamped: bool) -> None:
    """The remainder of a wait under 1 ms is a sleep (the answers' times are the kernel's, so a
    later read does not move them), not select(2) over every socket, which cost the generator
    a quarter of its CPU; answers timed at the read still wait in select(2)."""
    with _answered_at_once(4, kernel_timestamps=stamped) as (driver, led):
        assert driver.kernel_timestamps == stamped  # Linux stamps every socket
        calls: list[str] = []
        real_sleep, real_select = time.sleep, fleet.select.select
        monkeypatch.setattr(fleet.time, "sleep",
                            lambda s: (calls.append("sleep"), real_sleep(s))[1])
        monkeypatch.setattr(fleet.select, "select",
                            lambda *a: (calls.append("select"), real_select(*a))[1])
        driver.wait(0.0005)
        assert calls == (["sleep"] if stamped else ["select"])
        assert sum(o is None for o in led.outstanding) >= 1  # what was ready was read
        monkeypatch.undo()
        driver.collect()
        assert led.summary(1e6)["answered"] == 4


def test_the_host_plot_bins_the_runs_by_the_generators_cpu_a_tick(tmp_path: Path) -> None:
    """The host's speed in a level is the generator's CPU a tick, recorded or, in older results,
    derived from its cores, window and ticks; runs are counted held per 15 us bin."""
    def run(us: float | None, pct: float, p99: float = 40.0, stored: bool = True) -> dict:
        lv: dict = {"robots": 64, "latency_ms": {"p50": 20.0, "p99": p99, "max": 60.0},
                    "missed": {"pct": pct}, "ticks": 9600, "window_s": 10.0}
        if us is not None and stored:
            lv["generator_us_per_tick"] = us
        elif us is not None:
            lv["generator_cpu_cores"] = us * 9600 / 10.0 / 1e6
        other = {**lv, "robots": 128, "generator_us_per_tick": 1.0}
        return {"deadline_ms": 1000 / 15, "levels": [lv, other]}

    assert fleet.generator_us_per_tick(run(130.0, 0, stored=False)["levels"][0]) == \
        pytest.approx(130.0)
    assert fleet.generator_us_per_tick({"robots": 64}) is None
    runs = [run(110.0, 0.0), run(125.0, 0.05, stored=False), run(131.0, 0.3),
            run(152.0, 2.0), run(158.0, 0.0, p99=70.0), run(None, 0.0)]
    pts = fleet.host_points(runs, 64)
    assert [(round(u), ok) for u, _, ok in pts] == [(110, True), (125, True), (131, False),
                                                    (152, False), (158, False)]
    assert fleet.host_bins(pts) == [(105.0, 1, 1), (120.0, 1, 2), (150.0, 0, 2)]
    paths = []
    for i, r in enumerate(runs):
        paths.append(tmp_path / f"r{i}.json")
        paths[-1].write_text(json.dumps(r))
    fig = tmp_path / "host.png"
    assert fleet.main(["host", "--robots", "64", "--group", "a", *map(str, paths[:3]),
                       "--group", "b", *map(str, paths[3:]), "--out", str(fig)]) == 0
    assert fig.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(SystemExit):
        fleet.main(["host", "--robots", "64", "--group", "lonely", "--out", str(fig)])
    newer = tmp_path / "newer.json"  # another generator's CPU a tick: another scale
    newer.write_text(json.dumps({**runs[0], "generator_revision": fleet.GENERATOR_REVISION}))
    assert fleet.generator_revision(runs[0]) == 1
    assert fleet.main(["host", "--robots", "64", "--group", "a", str(paths[0]),
                       "--group", "b", str(newer), "--out", str(fig)]) == 2
