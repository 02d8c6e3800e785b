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

import pytest

from benchmarks.failover import FailoverConfig, can_drop, run
from clients.proxy import haproxy_binary
from clients.transport.loop import RateLoop
from service.audit import counted, double_writes
from service.episodes import _stale, new_epoch
from service.protocol import Fence, StepRequest
from service.watchdog import Watchdog, WatchdogSettings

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


@pytest.mark.docker
def test_failover_docker_kill() -> None:
    """The compose `fleet` profile with its worker-1 container killed: where a daemon runs."""
    if shutil.which("docker") is None or subprocess.run(
            ["docker", "info"], capture_output=True).returncode != 0:
        pytest.skip("no Docker daemon")
    pytest.skip("the compose failover run is not automated yet (docs/results/failover.md)")


def test_fence_newer_than_state_restarts() -> None:
    """A worker holding an episode at epoch e restarts it on a fence above e, never below."""
    from service.episodes import Episode

    ep = Episode(id="e", filter="pessimistic", created=0.0, last_seen=0.0, epoch=100)
    assert _stale(ep, Fence(owner="w1", epoch=101))
    assert not _stale(ep, Fence(owner="w0", epoch=100))
    assert not _stale(ep, None)
    assert new_epoch(Fence(owner="w1", epoch=2**62)) == 2**62 + 1
    assert new_epoch(None) > 0


def test_step_request_fence_is_optional() -> None:
    base = {"episode_id": "e", "t": 3, "observation": {}, "nominal_action": [0.0]}
    assert StepRequest.model_validate(base).fence is None
    req = StepRequest.model_validate({**base, "fence": {"owner": "h:8000", "epoch": 7}})
    assert req.fence == Fence(owner="h:8000", epoch=7)
    with pytest.raises(ValueError):
        StepRequest.model_validate({**base, "fence": {"owner": "a/b", "epoch": 7}})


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

    from service.protocol import ProtocolError
    from service.runtime import Runtime, ServiceConfig

    rt = Runtime(ServiceConfig(bundle=BUNDLE))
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
    from service.fleet import FleetSettings, ShardController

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

    from service.wire import Keys
    from service.zenoh_endpoint import ZenohEndpoint, ZenohSettings, session_config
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
