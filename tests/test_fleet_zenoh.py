"""A zenoh fleet of two workers on a loopback router: one robot's steps reach one worker, and a
worker killed with SIGKILL hands its robots to the other, which restarts them at radius q_max
with no acknowledged step missing from the audit logs. Plus the claim protocol on a fake clock."""

from __future__ import annotations

import threading
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import httpx
import pytest

from clients.demo_fleet import Answer, FleetProcesses, ZenohSender, wait_for_owners
from clients.http import HttpClient
from clients.launch import ServiceProcess
from service.engine.audit import read_episode
from service.fronts.fleet import FleetSettings, ShardController
from service.fronts.shards import assignment
from service.wire.codec import encode_body
from service.wire.names import NUM_SHARDS, shard_of
from tests.conftest import TOY, step_body

FLEET = "t"


def robots_of(owner: str, n: int, live: list[str]) -> list[str]:
    a = assignment(live)
    return [r for r in (f"r{i}" for i in range(200)) if a[shard_of(r)] == owner][:n]


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> Iterator[FleetProcesses]:
    with FleetProcesses(TOY, "zenoh", 2, tmp_path_factory.mktemp("zfleet"), fleet=FLEET) as f:
        yield f


def q_max(fleet: FleetProcesses) -> float:
    with HttpClient(fleet.workers[0].url) as c:
        return float(c.model()["filter_defaults"]["q_max"])


def step(sender: ZenohSender, i: int, eid: str, t: int, x: float = -2.0) -> Answer:
    return sender.send(i, encode_body(step_body(eid, t, state=(x, 0.3))), timeout=2.0)


def logged(fleet: FleetProcesses, eid: str) -> set[int]:
    return {int(r["t"]) for w in range(fleet.n) for r in read_episode(fleet.audit_dir(w), eid)}


def test_a_robot_s_consecutive_steps_reach_its_one_owner(fleet: FleetProcesses) -> None:
    live = fleet.names
    robots = robots_of("w0", 3, live) + robots_of("w1", 3, live)
    sender = ZenohSender(fleet.router.endpoint, FLEET, robots)
    try:
        owners = wait_for_owners(sender, len(robots))
        assert owners == ["w0"] * 3 + ["w1"] * 3
        for t in range(10):
            for i, r in enumerate(robots):
                a = step(sender, i, f"one-{r}", t, x=-2.0 + 0.05 * t)
                assert a.status == 200, a
                assert a.worker == owners[i]
                assert a.response is not None and a.response["t"] == t
                assert not a.response["restarted"] and not a.response["gap"]
        for r in robots:
            assert logged(fleet, f"one-{r}") == set(range(10))
    finally:
        sender.close()


def test_a_worker_joining_and_leaving_moves_robots_once_each_way(fleet: FleetProcesses,
                                                                 tmp_path: Path) -> None:
    """w2 joins mid-run, then stops (SIGTERM): each robot is answered by one worker at a time,
    changes worker at most once each way (never back and forth), and its first answer from a
    new worker is a restart at q_max; only the newcomer takes robots, and it gives them back."""
    robots = [f"r{i}" for i in range(12)]
    sender = ZenohSender(fleet.router.endpoint, FLEET, robots)
    seen: list[list[tuple[str | None, dict[str, Any]]]] = [[] for _ in robots]
    phase = {"stop": False}
    acked: dict[str, set[int]] = {r: set() for r in robots}

    def drive() -> None:
        t = 0
        while not phase["stop"]:
            for i, r in enumerate(robots):
                a = step(sender, i, f"move-{r}", t, x=-2.0 + 0.01 * (t % 50))
                if a.status == 200:
                    assert a.response is not None and a.response["t"] == t
                    seen[i].append((a.worker, a.response))
                    acked[r].add(t)
            t += 1
            time.sleep(0.01)

    extra = ServiceProcess(TOY, log_dir=tmp_path / "audit-w2", extra_args=[
        "--zenoh-connect", fleet.router.endpoint, "--zenoh-mode", "client", "--fleet", FLEET,
        "--fleet-worker", "w2"])
    worker = threading.Thread(target=drive, daemon=True)

    def answered_by(owners: list[str], timeout: float = 20.0) -> None:
        """Until every robot's latest answer came from the owner its shard has now."""
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if all(seen[i] and seen[i][-1][0] == owners[i] for i in range(len(robots))):
                return
            time.sleep(0.05)

    try:
        wait_for_owners(sender, len(robots))
        worker.start()
        time.sleep(0.5)
        extra.start()  # from this thread: a child dies with the thread that started it
        joined = wait_for_owners(sender, len(robots))
        answered_by(joined)
        extra.stop()  # SIGTERM: answers what it admitted, then its claims go
        left = wait_for_owners(sender, len(robots))
        answered_by(left)
    finally:
        phase["stop"] = True
        worker.join(30)
        extra.stop()
        sender.close()
    assert "w2" in joined and "w2" not in left
    q = q_max(fleet)
    for i, r in enumerate(robots):
        # an answer that came before w2's first health answer carries its zenoh id: name it
        workers = [sender.names.get(str(w), w) for w, _ in seen[i]]
        runs = [w for k, w in enumerate(workers) if k == 0 or workers[k - 1] != w]
        if joined[i] == "w2":
            assert runs[:2] == [workers[0], "w2"] and len(runs) == 3 and runs[2] != "w2", runs
        else:
            assert runs == [workers[0]], runs  # never moved
        for k, (w, resp) in enumerate(zip(workers, [x for _, x in seen[i]], strict=True)):
            moved = k > 0 and workers[k - 1] != w
            assert resp["restarted"] == moved, (r, k, workers)
            if moved:
                assert resp["diagnostics"]["radius"] == pytest.approx(q)
        logs = {int(x["t"]) for d in [*(fleet.audit_dir(w) for w in range(fleet.n)),
                                      tmp_path / "audit-w2"]
                for x in read_episode(d, f"move-{r}")}
        assert acked[r] <= logs


def test_a_killed_worker_s_robots_go_on_at_q_max_on_the_other(fleet: FleetProcesses) -> None:
    """Last in this file: it kills w1."""
    live = fleet.names
    victim_robot, survivor_robot = robots_of("w1", 1, live)[0], robots_of("w0", 1, live)[0]
    sender = ZenohSender(fleet.router.endpoint, FLEET, [victim_robot, survivor_robot])
    ids = ["kill-victim", "kill-survivor"]
    acked: dict[str, set[int]] = {e: set() for e in ids}
    try:
        assert wait_for_owners(sender, 2) == ["w1", "w0"]
        for t in range(6):
            for i, e in enumerate(ids):
                a = step(sender, i, e, t, x=-2.5 + 0.05 * t)
                assert a.status == 200
                acked[e].add(t)
        fleet.kill(fleet.names.index("w1"))
        first: Answer | None = None
        t = 6
        for _ in range(200):  # the shard moves once the router drops w1's tokens
            a = step(sender, 0, ids[0], t)
            if a.status == 200:
                first = a
                break
            assert a.status in (0, 503), a  # no answer, or not_owner while the shard moves
            t += 1  # a robot moves on to its next step after a miss
            time.sleep(0.02)
        assert first is not None and first.response is not None
        acked[ids[0]].add(t)
        assert first.worker == "w0"
        assert first.response["restarted"]
        assert first.response["diagnostics"]["radius"] == pytest.approx(q_max(fleet))
        nxt = step(sender, 0, ids[0], t + 1)
        assert nxt.status == 200 and nxt.worker == "w0" and nxt.response is not None
        assert not nxt.response["restarted"]
        acked[ids[0]].add(t + 1)
        s = step(sender, 1, ids[1], 6)  # the survivor's robot never moved
        assert s.status == 200 and s.worker == "w0" and s.response is not None
        assert not s.response["restarted"]
        acked[ids[1]].add(6)
        for e in ids:
            assert acked[e] <= logged(fleet, e), f"{e}: acknowledged but not logged"
        metrics = httpx.get(fleet.workers[0].url + "/metrics").text
        assert f"skeptic_fleet_shards {NUM_SHARDS}.0" in metrics  # the survivor took them all
        assert "skeptic_fleet_members 1.0" in metrics
    finally:
        sender.close()


# --------------------------------------------------------------------------------------------
# The claim protocol, on a fake membership and clock


class FakeMembership:
    def __init__(self, me: str, members: set[str]) -> None:
        self.me = me
        self.members = members
        self.settings = FleetSettings("f", shards=8, settle=0.1)
        self.others: dict[int, set[str]] = {}
        self.tokens: set[int] = set()

    def view(self) -> tuple[frozenset[str], dict[int, frozenset[str]]]:
        claims = {k: set(v) for k, v in self.others.items()}
        for k in self.tokens:
            claims.setdefault(k, set()).add(self.me)
        return frozenset(self.members), {k: frozenset(v) for k, v in claims.items() if v}

    def claim(self, k: int) -> None:
        self.tokens.add(k)

    def unclaim(self, k: int) -> None:
        self.tokens.discard(k)


def controller(m: FakeMembership, now: list[float], log: list[tuple[str, int]],
               in_flight: dict[int, int]) -> ShardController:
    return ShardController(m, serve=lambda k: log.append(("serve", k)),  # type: ignore[arg-type]
                           unserve=lambda k: log.append(("unserve", k)),
                           in_flight=lambda k: in_flight.get(k, 0),
                           forget=lambda k: log.append(("forget", k)), clock=lambda: now[0])


def test_a_shard_is_served_after_its_claim_settles_and_released_after_its_last_answer() -> None:
    now, log, busy = [0.0], [], {}  # type: ignore[var-annotated]
    m = FakeMembership("a", {"a"})
    c = controller(m, now, log, busy)
    c.tick()
    assert m.tokens == set(range(8)) and not c.serving  # claimed, not served yet
    now[0] = 0.05
    c.tick()
    assert not c.serving
    now[0] = 0.2
    c.tick()
    assert c.serving == set(range(8))
    # b joins: a's shards that b now owns stop at once, but their claims stay until the steps
    # already admitted are answered and their episodes forgotten
    m.members.add("b")
    moved = {k for k, o in assignment({"a", "b"}, 8).items() if o == "b"}
    assert moved
    k = min(moved)
    busy[k] = 1
    log.clear()
    c.tick()
    assert ("unserve", k) in log and ("forget", k) not in log and k in m.tokens
    assert not c.owns(k)
    busy[k] = 0
    c.tick()
    assert ("forget", k) in log and k not in m.tokens
    assert log.index(("unserve", k)) < log.index(("forget", k))


def test_a_claim_waits_while_another_worker_still_holds_the_shard() -> None:
    now, log = [0.0], []  # type: ignore[var-annotated]
    m = FakeMembership("b", {"a", "b"})
    mine = {k for k, o in assignment({"a", "b"}, 8).items() if o == "b"}
    k = min(mine)
    m.others = {k: {"a"}}  # a has not let go yet (its view lags)
    c = controller(m, now, log, {})
    for step_t in (0.0, 0.5, 1.0):
        now[0] = step_t
        c.tick()
    assert k not in m.tokens and not c.owns(k)
    m.others = {}
    c.tick()
    now[0] = 1.2
    c.tick()
    assert c.owns(k)
