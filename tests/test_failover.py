"""Failover under the three faults of a fleet worker, on both transports (benchmarks.failover).

Counts only, never times (speed is benchmarks.failover's to measure): no acknowledged step is
missing from the audit logs or counted from another record than the one the robot executed,
no answer of a replaced owner is executed, every moved robot executes answers again, each
restart comes at radius q_max. Plus the fencing rules themselves, in process.
"""

from __future__ import annotations

import shutil
import subprocess
from pathlib import Path
from typing import Any

import orjson
import pytest

from benchmarks.failover import FailoverConfig, can_drop, run
from clients.proxy import haproxy_binary
from clients.transport.loop import RateLoop
from service.engine.audit import counted, double_writes
from service.engine.episodes import _stale, new_epoch
from service.ops.watchdog import Watchdog, WatchdogSettings
from service.wire.errors import ProtocolError
from service.wire.names import JSON_TYPE
from service.wire.step_codec import Fence, parse_step_request

BUNDLE = Path(__file__).resolve().parents[1] / "exported_models" / "toy"


def _check(res: dict) -> None:
    assert res["robot_errors"] == []
    assert res["moved_robots"] >= 1
    assert res["acknowledged_lost"] == 0
    assert res["replaced_owner_answers_executed"] == 0
    assert res["written_twice_counted_is_executed"] == res["written_twice"]
    assert res["moved_answered_again_max_ms"] is not None  # every moved robot answered again
    assert res["restarts_at_q_max"] == res["restarts"]


@pytest.mark.parametrize("transport", ["zenoh", "http"])
@pytest.mark.parametrize("fault", ["kill", "stop", "drop"])
def test_failover(transport: str, fault: str) -> None:
    if transport == "http" and haproxy_binary() is None:
        pytest.skip("haproxy is not installed (scripts/install_haproxy.sh)")
    if fault == "drop" and not can_drop():
        pytest.skip("dropping packets needs root and iptables")
    res = run(FailoverConfig(bundle=BUNDLE, transport=transport, fault=fault, workers=2,
                             robots=6, seconds=4.0, fault_at=1.8, cont_after=0.8))
    _check(res)


COMPOSE_PROJECT = "skepticfailover"
FLEET = ("zenoh", "worker-1", "worker-2", "proxy")
"""The compose `fleet` profile without its simulators: the test's own robots drive it."""


def _docker(*args: str, timeout: float = 120.0, **kw: Any) -> subprocess.CompletedProcess[str]:
    return subprocess.run(["docker", *args], capture_output=True, text=True, timeout=timeout,
                          **kw)


def _daemon_answers() -> bool:
    if shutil.which("docker") is None:
        return False
    try:
        return _docker("info", "--format", "{{.ServerVersion}}", timeout=15).returncode == 0
    except subprocess.TimeoutExpired:
        return False


def _zenoh_image(root: Path) -> str:
    """The router's image: ZENOH_IMAGE, compose's default if present, else one built here from
    docker/Dockerfile.zenoh (no registry serves eclipse/zenoh on every machine)."""
    import os
    import re

    import yaml

    if os.environ.get("ZENOH_IMAGE"):
        return os.environ["ZENOH_IMAGE"]
    spec = yaml.safe_load((root / "docker-compose.yml").read_text())["services"]["zenoh"]
    m = re.fullmatch(r"\$\{ZENOH_IMAGE:-([^}]+)\}", spec["image"])
    default = m.group(1) if m else spec["image"]
    if _docker("image", "inspect", default).returncode == 0:
        return default
    local = "skeptic-zenoh:local"
    if _docker("image", "inspect", local).returncode != 0:
        assert (root / "docker" / "Dockerfile.zenoh").exists(), f"no image {default}"
        b = _docker("build", "-q", "-f", "docker/Dockerfile.zenoh", "-t", local, ".",
                    cwd=root, timeout=900)
        assert b.returncode == 0, b.stderr[-2000:]
    return local


@pytest.mark.docker
def test_failover_docker_kill(tmp_path: Path) -> None:
    """The compose `fleet` profile (router, two workers, nginx), driven from the host by robots
    over zenoh and over HTTP; the container of the worker whose loss moves robots of both
    transports (where one does) is killed mid-run. No step a robot executed is missing from the
    audit (read from the stack's volume) or counted from another owner's record, no answer of a
    replaced owner is executed, every restart is at q_max, and every robot executes answers
    again after the kill, all from the survivor, the moved ones at a higher epoch."""
    import itertools
    import math
    import os
    import threading
    import time

    import numpy as np

    from benchmarks.failover import Robot, audit_check, build_request, drive
    from clients.transport import HttpTransport, ZenohTransport
    from service.engine.audit import read_episode
    from service.fronts.shards import assignment
    from service.wire.names import NUM_SHARDS, shard_of

    if not _daemon_answers():
        pytest.skip("no Docker daemon answers")
    assert shutil.which("docker-compose"), "docker-compose (Compose v1) is not installed"
    root = BUNDLE.parents[1]
    env = {**os.environ, "ZENOH_IMAGE": _zenoh_image(root)}
    env.pop("SKEPTIC_RERUN", None)
    compose = ["docker-compose", "-p", COMPOSE_PROJECT, "--profile", "fleet"]

    def dc(*args: str, timeout: float = 900.0) -> subprocess.CompletedProcess[str]:
        return subprocess.run([*compose, *args], cwd=root, env=env, capture_output=True,
                              text=True, timeout=timeout)

    def container(service: str) -> str:
        r = dc("ps", "-q", service, timeout=60)
        assert r.returncode == 0 and r.stdout.strip(), r.stderr
        return r.stdout.split()[0]

    dc("down", "-v", "--remove-orphans", timeout=300)
    transports: list[Any] = []
    try:
        up = dc("up", "-d", "--build", *FLEET)
        assert up.returncode == 0, (up.stdout + up.stderr)[-3000:]
        token = _docker("exec", container("worker-2"), "cat", "/run/skeptic/token").stdout.strip()
        assert token
        for tr in range(60):  # the proxy starts after the workers' health: wait for its port
            try:
                transports = [HttpTransport("http://127.0.0.1:8090", token=token, timeout=2.0)]
                model = transports[0].model()
                break
            except Exception:
                for t in transports:
                    t.close()
                transports = []
                assert tr < 59, "the fleet's proxy did not answer"
                time.sleep(1.0)
        q_max = float(model["effective"]["start_radius"] or model["effective"]["q_max"])
        # zenoh robots named so that each worker owns two (the fleet's own rendezvous hash)
        owners = assignment({"worker-1", "worker-2"}, NUM_SHARDS)
        names = [f"dz{i}" for i in range(64)]
        zenoh_names = ([n for n in names if owners[shard_of(n)] == "worker-1"][:2]
                       + [n for n in names if owners[shard_of(n)] == "worker-2"][:2])
        robots = [Robot(n, f"dk-{n}") for n in zenoh_names]
        robots += [Robot(f"dh{i}", f"dk-h{i}") for i in range(6)]
        transports = [ZenohTransport("tcp/127.0.0.1:7447", robot=r.name, path="query",
                                     mode="client", fleet="dubins", token=token, timeout=2.0,
                                     connect_timeout=30.0) for r in robots[:4]]
        transports += [HttpTransport("http://127.0.0.1:8090", token=token, timeout=2.0)
                       for _ in robots[4:]]
        stop = threading.Event()
        threads = [threading.Thread(target=drive, args=(
            r, tr, build_request(model, r.episode_id, np.random.default_rng(i)), 15.0,
            time.perf_counter(), math.inf, stop), daemon=True)
            for i, (r, tr) in enumerate(zip(robots, transports, strict=True))]
        for th in threads:
            th.start()
        deadline = time.perf_counter() + 60.0  # every robot answered for a while, then the kill
        while not all(sum(not x.missed for x in r.ticks) >= 30 for r in robots):
            assert time.perf_counter() < deadline and not any(r.error for r in robots), [
                (r.name, len(r.ticks), r.error) for r in robots]
            time.sleep(0.2)
        owner = [next(x.owner for x in reversed(r.ticks) if not x.missed) for r in robots]
        assert set(owner) <= {"worker-1", "worker-2"}, owner

        def moves(w: str) -> tuple[int, int]:  # robots of each transport that would move
            z, h = sum(o == w for o in owner[:4]), sum(o == w for o in owner[4:])
            return min(z, h), z + h

        victim = max(("worker-1", "worker-2"), key=moves)
        print(f"owners before the kill {dict(zip((r.name for r in robots), owner, strict=True))}: "
              f"killing {victim}")
        victim_container = container(victim)
        killed_at = time.perf_counter()
        kill = _docker("kill", victim_container)
        dead_at = time.perf_counter()  # the victim may answer until `docker kill` returns
        assert kill.returncode == 0, kill.stderr
        time.sleep(8.0)
        stop.set()
        for th in threads:
            th.join(30)
        survivor = "worker-2" if victim == "worker-1" else "worker-1"
        cp = _docker("cp", f"{container(survivor)}:/data/audit", str(tmp_path / "audit"))
        assert cp.returncode == 0, cp.stderr
    finally:
        for t in transports:
            t.close()
        dc("down", "-v", "--remove-orphans", timeout=300)
    assert [r.error for r in robots] == [None] * len(robots)
    moved = 0
    for r, was in zip(robots, owner, strict=True):
        records = [rec for d in (tmp_path / "audit").iterdir() if d.is_dir()
                   for rec in read_episode(d, r.episode_id)]
        checks = audit_check(r, records, q_max)
        assert checks["lost"] == 0 and checks["executed_stale"] == 0, (r.name, checks)
        assert checks["twice_right"] == checks["twice"] and checks["restarts"] == \
            checks["restarts_at_q_max"]
        before = [x for x in r.ticks if not x.missed and x.at < killed_at]
        ran = [x for x in r.ticks if x.at < killed_at]
        after = [x for x in r.ticks if not x.missed and x.at > dead_at]
        assert after, f"{r.name} executed no answer after the kill"
        assert {x.owner for x in after} == {survivor}, (r.name, {x.owner for x in after})
        if was == victim:  # moved: the new owner's epoch is above the fence
            moved += 1
            assert after[0].epoch > max(x.epoch for x in before), r.name  # type: ignore[operator]
        back = next(x for x in r.ticks if not x.missed and x.at > killed_at
                    and x.owner == survivor)
        switches = sum(a.owner != b.owner for a, b in itertools.pairwise(before))
        print(f"{r.name}: {switches} owner changes before the kill; "
              f"{'moved' if was == victim else 'stayed'}, answered by {survivor} "
              f"{1e3 * (back.at - killed_at):.0f} ms after `docker kill` began (it returned "
              f"after {1e3 * (dead_at - killed_at):.0f} ms), "
              f"{sum(x.missed for x in r.ticks if x.at > killed_at)} deadlines missed since "
              f"({sorted((x.error or 'late') for x in r.ticks if x.missed and x.at > killed_at)}"
              f"), {sum(x.missed for x in ran)} of {len(ran)} before")
    assert moved >= 1


def test_fence_newer_than_state_restarts() -> None:
    """A worker holding an episode at epoch e restarts it on a fence above e, never below."""
    from service.engine.episodes import Episode

    ep = Episode(id="e", filter="pessimistic", created=0.0, last_seen=0.0, epoch=100)
    assert _stale(ep, Fence(owner="w1", epoch=101))
    assert not _stale(ep, Fence(owner="w0", epoch=100))
    assert not _stale(ep, None)
    assert new_epoch(Fence(owner="w1", epoch=2**62)) == 2**62 + 1
    assert new_epoch(None) > 0


def test_step_request_fence_is_optional() -> None:
    base = {"episode_id": "e", "t": 3, "observation": {}, "nominal_action": [0.0]}
    assert parse_step_request(orjson.dumps(base), JSON_TYPE).fence is None
    req = parse_step_request(orjson.dumps({**base, "fence": {"owner": "h:8000", "epoch": 7}}),
                             JSON_TYPE)
    assert req.fence == Fence(owner="h:8000", epoch=7)
    with pytest.raises(ProtocolError):
        parse_step_request(orjson.dumps({**base, "fence": {"owner": "a/b", "epoch": 7}}),
                           JSON_TYPE)


def test_audit_counts_the_higher_epoch() -> None:
    recs = [{"t": 5, "owner": "a", "epoch": 10, "logged_at": 2.0},
            {"t": 5, "owner": "b", "epoch": 11, "logged_at": 1.0},
            {"t": 6, "owner": "b", "epoch": 11, "logged_at": 3.0}]
    assert counted(recs)[5]["owner"] == "b"
    twice = double_writes(recs)
    assert list(twice) == [5] and twice[5][0]["owner"] == "b"


class _Fixed:
    """A transport whose answers are scripted (owner, epoch) pairs."""

    name = "fixed"
    timeout = 1.0

    def __init__(self, answers: list[tuple[str, int]]) -> None:
        self.answers = answers
        self.requests: list[dict] = []

    def submit(self, request):
        from clients.transport.base import Pending

        self.requests.append(dict(request))
        owner, epoch = self.answers[len(self.requests) - 1]
        p = Pending()
        p.set_result({"episode_id": "e", "t": request["t"], "action": [1.0], "owner": owner,
                      "epoch": epoch})
        return p

    def step(self, request, timeout=None):
        return self.submit(request).result(1.0)


def test_rate_loop_never_executes_a_replaced_owner() -> None:
    tr = _Fixed([("a", 1), ("b", 5), ("a", 1), ("b", 5)])
    loop = RateLoop(tr, 1000.0, sleep=lambda s: None)  # type: ignore[arg-type]
    ticks = [loop.step({"episode_id": "e", "t": t, "observation": {}, "nominal_action": [0.0]})
             for t in range(4)]
    assert [t.missed for t in ticks] == [False, False, True, False]
    assert ticks[2].fenced and loop.stats.fenced_answers == 1
    assert tr.requests[2]["fence"] == {"owner": "b", "epoch": 5}


def test_watchdog_withdraws_on_a_stall_and_rejoins_after_progress() -> None:
    now = [0.0]
    lag = [0.0]
    events: list[str] = []
    wd = Watchdog({"engine": lambda _: lag[0]}, WatchdogSettings(stall=0.3, period=0.02,
                                                                 rejoin_after=1.0),
                  on_stall=lambda why: events.append("stall"),
                  on_recover=lambda: events.append("recover"), clock=lambda: now[0])
    for lg in (0.0, 0.1, 0.4, 0.5, 0.0):
        lag[0] = lg
        now[0] += 0.02
        wd.look()
    assert events == ["stall"] and wd.stalled
    for _ in range(60):
        now[0] += 0.02
        wd.look()
    assert events == ["stall", "recover"] and not wd.stalled
    now[0] += 5.0  # the process was stopped: the watchdog's own sleep overran
    wd.look()
    assert events[-1] == "stall"


def test_step_whose_header_names_another_episode_is_refused() -> None:
    """The proxy routed it by the header: it may have reached a worker that does not own it."""
    import json

    from service.fronts.runtime import Runtime
    from service.fronts.settings_sources import settings_of
    from service.wire.errors import ProtocolError

    rt = Runtime(settings_of(bundle=BUNDLE))
    rt.warm_up()
    try:
        model = rt.model_info()
        obs = {k: [[0.0] * v["shape"][-1]] * v["shape"][0] if len(v["shape"]) == 2
               else [0.0] * v["shape"][0] for k, v in model["observation"].items()}
        body = json.dumps({"episode_id": "e1", "t": 0, "observation": obs,
                           "nominal_action": [0.0] * model["action"]["shape"][0]}).encode()
        with pytest.raises(ProtocolError) as err:
            rt.submit(body, "application/json", episode_header="e2")
        assert err.value.code == "episode_header_mismatch" and len(rt.store) == 0
        answer = rt.submit(body, "application/json", episode_header="e1").result(10)
        assert answer.response["epoch"] > 0
    finally:
        rt.close()


def test_a_claim_is_due_when_it_has_stood_its_settle_time() -> None:
    """The ticker wakes at `due_at`, so a hand-over waits the settle time, not up to a tick more."""
    from service.fronts.fleet import FleetSettings, ShardController

    class Members:
        me, settings = "a", FleetSettings("f", shards=4, settle=0.1)

        def view(self) -> tuple[frozenset[str], dict[int, frozenset[str]]]:
            return frozenset({"a"}), {}

        def claim(self, k: int) -> None: ...

        def unclaim(self, k: int) -> None: ...

    now, served = [1.0], []  # type: ignore[var-annotated]
    c = ShardController(Members(), serve=served.append, unserve=lambda k: None,  # type: ignore[arg-type]
                        in_flight=lambda k: 0, forget=lambda k: None, clock=lambda: now[0])
    assert c.due_at is None
    c.tick()
    assert c.due_at is not None and abs(c.due_at - 1.1) < 1e-9 and not served
    now[0] = c.due_at
    c.tick()
    assert sorted(served) == [0, 1, 2, 3] and c.due_at is None


def test_serving_a_shard_starts_no_thread(monkeypatch: pytest.MonkeyPatch) -> None:
    """zenoh-python's default callback starts a Python thread per declaration: six a shard, on
    the thread that also answers the worker's other robots while it takes over a third of 64."""
    import zenoh

    from service.fronts.zenoh_endpoint import ZenohEndpoint
    from service.fronts.zenoh_session import ZenohSettings, session_config
    from service.wire.names import Keys
    from tests.conftest import count_thread_starts

    session = zenoh.open(session_config(ZenohSettings()))
    try:
        ep = ZenohEndpoint.__new__(ZenohEndpoint)  # only _declare, which needs _enqueue
        got: list[str] = []
        ep._enqueue = lambda kind, obj: got.append(kind)  # type: ignore[method-assign]
        starts = count_thread_starts(monkeypatch)
        decls = [d for k in range(8) for d in ep._declare(session, Keys.for_shard("f", k))]
        assert len(decls) == 48 and starts == []
        for d in decls:
            d.undeclare()
    finally:
        session.close()


class _Scripted:
    """A transport whose submits fail or answer as scripted, in order (errors at once)."""

    name = "scripted"
    timeout = 1.0

    def __init__(self, outcomes: list[Exception | None]) -> None:
        self.outcomes = outcomes
        self.sent = 0

    def submit(self, request):
        from clients.transport.base import Pending

        p = Pending()
        outcome = self.outcomes[min(self.sent, len(self.outcomes) - 1)]
        self.sent += 1
        if outcome is None:
            p.set_result({"episode_id": "e", "t": request["t"], "action": [0.5]})
        else:
            p.set_error(outcome)
        return p

    def step(self, request, timeout=None):
        return {"episode_id": "e", "t": request["t"], "action": [0.0]}


def _second_tick(outcomes: list[Exception | None]) -> tuple[object, _Scripted]:
    tr = _Scripted(outcomes)
    loop = RateLoop(tr, 10.0, retry_gap=0.01)  # type: ignore[arg-type]
    req = {"episode_id": "e", "observation": {}, "nominal_action": [0.0]}
    loop.step({**req, "t": 0})  # the first step (blocking, never retried)
    return loop.step({**req, "t": 1}), tr


def test_a_step_no_worker_took_is_sent_again_within_its_tick() -> None:
    from clients.http import ServiceError
    from clients.transport.base import TransportError

    tick, tr = _second_tick([TransportError("no answer"), ServiceError(503, "not_owner", "", None),
                             None])
    assert not tick.missed and tick.retries == 2 and tr.sent == 3  # type: ignore[attr-defined]
    # an overloaded service asked for less: the tick misses, nothing is sent again
    tick, tr = _second_tick([ServiceError(503, "overloaded", "", None), None])
    assert tick.missed and tick.retries == 0 and tr.sent == 1  # type: ignore[attr-defined]
    assert tick.error == "overloaded"  # type: ignore[attr-defined]
    # failing until the deadline leaves no room: a miss, after at most a period / gap sends
    tick, tr = _second_tick([TransportError("no answer")])
    assert tick.missed and tick.error == "transport"  # type: ignore[attr-defined]
    assert 2 <= tr.sent <= 10


def test_haproxy_config_takes_a_worker_out_on_its_first_failed_connection() -> None:
    from clients.proxy import HealthChecks, render_haproxy

    text = render_haproxy(["127.0.0.1:1", "127.0.0.1:2"], listen="127.0.0.1:3", run_dir="/tmp",
                          checks=HealthChecks(inter_ms=50, fastinter_ms=20))
    line = next(x for x in text.splitlines() if x.strip().startswith("default-server"))
    assert "inter 50ms fastinter 20ms" in line
    assert "observe layer4 error-limit 1 on-error mark-down" in line
    assert "on-marked-down shutdown-sessions" in line and "@" not in text


def test_summary_gives_each_fault_its_median_and_worst() -> None:
    from benchmarks.failover import SUMMARY, summarize

    def res(transport: str, x: float) -> dict:
        return {"config": {"transport": transport, "fault": "stop"}, "load_average": [x, 0, 0],
                **dict.fromkeys(SUMMARY, x)}

    rows = summarize([res("zenoh", 1.0), res("zenoh", 5.0), res("zenoh", 2.0), res("http", 7.0)])
    assert [(r["transport"], r["runs"]) for r in rows] == [("zenoh", 3), ("http", 1)]
    assert rows[0]["detect_ms"] == {"median": 2.0, "worst": 5.0}
    assert rows[0]["load_average_1min"] == [1.0, 5.0, 2.0]
