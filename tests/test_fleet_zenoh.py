"""A zenoh fleet of two workers on a loopback router: one robot's steps reach one worker, and a
worker killed with SIGKILL hands its robots to the other, which restarts them at radius q_max
with no acknowledged step missing from the audit logs. Plus the claim protocol on a fake clock."""

from __future__ import annotations

import time
from collections.abc import Iterator

import httpx
import pytest

from clients.demo_fleet import Answer, FleetProcesses, ZenohSender, wait_for_owners
from clients.http import HttpClient
from service.audit import read_episode
from service.fleet import FleetSettings, ShardController
from service.protocol import encode_body
from service.shards import assignment
from service.wire import NUM_SHARDS, shard_of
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
