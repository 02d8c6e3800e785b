"""skeptic_fleet_shard_owned{shard}: which worker owns which shard, as the dashboard's "Shard
owners" panel reads it. Read at scrape time; on a live zenoh fleet of two workers every shard
counts exactly one owner, the one rendezvous hashing names, and a killed worker's shards show
up on the survivor."""

from __future__ import annotations

import time
from pathlib import Path

import httpx
from prometheus_client.parser import text_string_to_metric_families

from clients.demo_fleet import FleetProcesses
from service.fronts.shards import assignment
from service.ops.metrics import Metrics
from service.wire.names import NUM_SHARDS
from tests.conftest import TOY


def owned(text: str) -> dict[int, float]:
    """{shard: value} of skeptic_fleet_shard_owned in a /metrics page."""
    out: dict[int, float] = {}
    for fam in text_string_to_metric_families(text):
        if fam.name == "skeptic_fleet_shard_owned":
            for s in fam.samples:
                out[int(s.labels["shard"])] = s.value
    return out


def test_every_shard_has_a_series_and_a_scrape_reads_the_current_owners() -> None:
    serving = {1, 3}
    m = Metrics()
    m.watch_shards(lambda: serving, 8)
    first = owned(m.render().decode())
    assert first == {k: 1.0 if k in (1, 3) else 0.0 for k in range(8)}
    serving.discard(1)  # a shard moved away: the next scrape says so
    serving.add(7)
    assert {k for k, v in owned(m.render().decode()).items() if v == 1.0} == {3, 7}


def test_a_worker_without_a_fleet_exports_no_shard_owners() -> None:
    assert owned(Metrics().render().decode()) == {}


def _owners(fleet: FleetProcesses, alive: list[int]) -> dict[int, list[str]]:
    """shard -> the workers whose /metrics say they own it."""
    out: dict[int, list[str]] = {k: [] for k in range(NUM_SHARDS)}
    for i in alive:
        text = httpx.get(fleet.workers[i].url + "/metrics", timeout=5.0).text
        for k, v in owned(text).items():
            if v == 1.0:
                out[k].append(fleet.names[i])
    return out


def _wait_for(fleet: FleetProcesses, alive: list[int], want: dict[int, list[str]],
              timeout: float = 60.0) -> dict[int, list[str]]:
    """The owners once they are `want` (moves settle over a few ticks), or the last seen."""
    deadline = time.monotonic() + timeout
    while True:
        got = _owners(fleet, alive)
        if got == want or time.monotonic() > deadline:
            return got
        time.sleep(0.3)


def test_a_live_fleet_owns_every_shard_once_and_the_survivor_takes_them_all(
        tmp_path: Path) -> None:
    with FleetProcesses(TOY, "zenoh", 2, tmp_path, fleet="owners") as fleet:
        plan = assignment(fleet.names)
        want = {k: [plan[k]] for k in range(NUM_SHARDS)}
        assert {w for (w,) in want.values()} == set(fleet.names)  # both own some
        assert _wait_for(fleet, [0, 1], want) == want
        fleet.kill(1)
        everything = {k: [fleet.names[0]] for k in range(NUM_SHARDS)}
        assert _wait_for(fleet, [0], everything) == everything
