"""Real nginx (Debian's, docker/nginx's template) in front of two service processes on loopback:
one episode reaches one worker, and a worker killed with SIGKILL hands its episodes to the other,
which restarts them at radius q_max with no acknowledged step missing from the audit logs.

nginx must be installed (scripts/setup.sh installs it); without it these tests fail, they do not
skip."""

from __future__ import annotations

from collections.abc import Iterator
from pathlib import Path

import pytest

from clients.demo_fleet import Answer, FleetProcesses, HttpSender
from clients.http import HttpClient
from clients.proxy import TEMPLATE, nginx_binary, render
from service.engine.audit import read_episode
from service.wire.codec import encode_body
from tests.conftest import TOY, step_body


@pytest.fixture(scope="module")
def fleet(tmp_path_factory: pytest.TempPathFactory) -> Iterator[FleetProcesses]:
    if nginx_binary() is None:
        pytest.fail("nginx is not installed: run scripts/setup.sh (scripts/install_nginx.sh)")
    with FleetProcesses(TOY, "http", 2, tmp_path_factory.mktemp("hfleet")) as f:
        yield f


def step(sender: HttpSender, i: int, eid: str, t: int, x: float = -2.0) -> Answer:
    return sender.send(i, encode_body(step_body(eid, t, state=(x, 0.3))), eid)


def logged(fleet: FleetProcesses, eid: str) -> set[int]:
    return {int(r["t"]) for w in range(fleet.n) for r in read_episode(fleet.audit_dir(w), eid)}


def test_the_template_leaves_no_field_unfilled(tmp_path: Path) -> None:
    conf = render(["127.0.0.1:1", "127.0.0.1:2"], listen="127.0.0.1:3", run_dir=str(tmp_path),
                  error_log=str(tmp_path / "e.log"))
    assert "@" not in conf.replace("@no_worker", "")
    assert conf.count(" max_fails=1 fail_timeout=") == 2
    assert "hash $skeptic_episode consistent;" in conf
    assert "proxy_next_upstream error non_idempotent;" in conf  # never on timeout or 5xx
    assert TEMPLATE.read_text().count("@SERVERS@") == 1


def test_one_episode_reaches_one_worker_and_its_routes_follow(fleet: FleetProcesses) -> None:
    ids = [f"route-{i}" for i in range(12)]
    sender = HttpSender(fleet.url, len(ids), fleet, timeout=5.0)
    try:
        workers: dict[str, set[str | None]] = {e: set() for e in ids}
        for t in range(4):
            for i, e in enumerate(ids):
                a = step(sender, i, e, t)
                assert a.status == 200, a
                assert a.response is not None and not a.response["restarted"]
                workers[e].add(a.worker)
        assert all(len(w) == 1 and None not in w for w in workers.values()), workers
        assert {w for ws in workers.values() for w in ws} == {"w0", "w1"}
        with HttpClient(fleet.url) as c:  # GET /episodes/<id> is routed by the path's id
            for e in ids:
                assert c.episode(e)["steps"] == 4
    finally:
        sender.close()


def test_a_killed_worker_s_episodes_go_on_at_q_max_on_the_other(fleet: FleetProcesses) -> None:
    """Last in this file: it kills a worker."""
    ids = [f"kill-{i}" for i in range(8)]
    sender = HttpSender(fleet.url, len(ids), fleet, timeout=5.0)
    acked: dict[str, set[int]] = {e: set() for e in ids}
    try:
        owner: dict[str, str | None] = {}
        for t in range(5):
            for i, e in enumerate(ids):
                a = step(sender, i, e, t, x=-2.5 + 0.05 * t)
                assert a.status == 200
                acked[e].add(t)
                owner[e] = a.worker
        assert set(owner.values()) == {"w0", "w1"}
        with HttpClient(fleet.workers[0].url) as c:
            q_max = float(c.model()["filter_defaults"]["q_max"])
        fleet.kill(fleet.names.index("w1"))
        for t in (5, 6):
            for i, e in enumerate(ids):
                a = step(sender, i, e, t, x=-2.2)
                # nginx retries the connection error on the other worker: no step is lost
                assert a.status == 200 and a.worker == "w0", a
                assert a.response is not None
                moved = owner[e] == "w1" and t == 5
                assert a.response["restarted"] == moved, (e, t)
                if moved:
                    assert a.response["diagnostics"]["radius"] == pytest.approx(q_max)
                acked[e].add(t)
        for e in ids:
            assert acked[e] <= logged(fleet, e), f"{e}: acknowledged but not logged"
    finally:
        sender.close()
