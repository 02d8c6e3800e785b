"""The compose stack in real Docker, with Compose v1 (`docker-compose`, the version the README
names): the README's command drives the demo's five episodes and exits with the simulator's
code (nothing is torn down early), and the dashboard profile's Prometheus, over the fleet
profile, scrapes every worker and robot, read back through its HTTP API (steps, the robots'
own series, every shard owned by exactly one worker). Grafana joins only where its image
(GRAFANA_IMAGE) is present locally: no Debian or PyPI package has it.

Skipped where no Docker daemon answers. The base images (debian:bookworm-slim,
python:3.11-slim-bookworm) must be there; without a registry the zenoh router is
docker/Dockerfile.zenoh unless ZENOH_IMAGE names a present image. A few minutes on two cores.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import time
from collections.abc import Iterator
from typing import Any

import httpx
import pytest
import yaml

from service.wire.names import NUM_SHARDS
from tests.conftest import ROOT

pytestmark = pytest.mark.docker

PROJECT = "skeptictest"
PROMETHEUS = "http://127.0.0.1:9091"
"""The dashboard profile's Prometheus on the host (docker-compose.yml)."""
GRAFANA = "http://127.0.0.1:3000"
LOCAL_ZENOH = "skeptic-zenoh:local"
BASE_IMAGES = ("debian:bookworm-slim", "python:3.11-slim-bookworm")
EPISODE = re.compile(r"episode (\d+)/(\d+) seed \d+: (success|failure|incomplete)")
TOTALS = re.compile(r"(\d+)/(\d+) deadlines missed")


def _daemon_answers() -> bool:
    if shutil.which("docker") is None:
        return False
    try:
        return subprocess.run(["docker", "info", "--format", "{{.ServerVersion}}"],
                              capture_output=True, timeout=15).returncode == 0
    except subprocess.TimeoutExpired:
        return False


def _image_present(name: str) -> bool:
    return subprocess.run(["docker", "image", "inspect", name], capture_output=True,
                          timeout=30).returncode == 0


def _compose_image_default(service: str, variable: str) -> str:
    """The image a service names by default, e.g. ${ZENOH_IMAGE:-eclipse/zenoh:1.10.2}."""
    image = yaml.safe_load((ROOT / "docker-compose.yml").read_text())["services"][service]["image"]
    m = re.fullmatch(r"\$\{" + variable + r":-([^}]+)\}", image)
    assert m, f"{service}'s image is not behind {variable}: {image}"
    return m.group(1)


class Stack:
    """`docker-compose -p PROJECT ...` with the stack's environment; `down -v` at the end."""

    def __init__(self, env: dict[str, str]) -> None:
        self.env = env

    def run(self, *args: str, timeout: float = 900.0) -> subprocess.CompletedProcess[str]:
        return subprocess.run(["docker-compose", "-p", PROJECT, *args], cwd=ROOT, env=self.env,
                              capture_output=True, text=True, timeout=timeout)

    def down(self) -> None:
        self.run("--profile", "fleet", "--profile", "dashboard", "--profile", "rerun",
                 "--profile", "franka", "down", "-v", "--remove-orphans", timeout=300)

    def container(self, *profile_args: str, service: str) -> str:
        r = self.run(*profile_args, "ps", "-q", service, timeout=60)
        assert r.returncode == 0 and r.stdout.strip(), f"no container for {service}: {r.stderr}"
        return r.stdout.split()[0]

    def wait(self, container: str, timeout: float = 600.0) -> int:
        """The container's exit code once it has exited."""
        r = subprocess.run(["docker", "wait", container], capture_output=True, text=True,
                           timeout=timeout)
        assert r.returncode == 0, r.stderr
        return int(r.stdout.strip())

    def logs(self, container: str) -> str:
        r = subprocess.run(["docker", "logs", container], capture_output=True, text=True,
                           timeout=60)
        return r.stdout + r.stderr


@pytest.fixture(scope="module")
def stack() -> Iterator[Stack]:
    if not _daemon_answers():
        pytest.skip("no Docker daemon answers")
    assert shutil.which("docker-compose"), "docker-compose (Compose v1) is not installed"
    missing = [b for b in BASE_IMAGES if not _image_present(b)]
    assert not missing, f"base images missing (no registry to pull them from): {missing}"
    env = {k: v for k, v in os.environ.items() if k not in ("SKEPTIC_RERUN", "GRAFANA_IMAGE")}
    zenoh = env.get("ZENOH_IMAGE") or _compose_image_default("zenoh", "ZENOH_IMAGE")
    if not _image_present(zenoh):
        b = subprocess.run(["docker", "build", "-q", "-f", "docker/Dockerfile.zenoh", "-t",
                            LOCAL_ZENOH, "."], cwd=ROOT, capture_output=True, text=True,
                           timeout=600)
        assert b.returncode == 0, b.stderr[-2000:]
        zenoh = LOCAL_ZENOH
    env["ZENOH_IMAGE"] = zenoh
    grafana = os.environ.get("GRAFANA_IMAGE") or _compose_image_default("grafana",
                                                                         "GRAFANA_IMAGE")
    if _image_present(grafana):
        env["GRAFANA_IMAGE"] = grafana
    s = Stack(env)
    s.down()  # a previous run's leftovers (its token volume included)
    try:
        yield s
    finally:
        s.down()


def _episodes(log: str) -> list[tuple[int, int, str]]:
    return [(int(a), int(b), o) for a, b, o in EPISODE.findall(log)]


def _steps_sent(log: str) -> int:
    """The steps a robot sent, from its closing line 'M/N deadlines missed'."""
    (m,) = TOTALS.findall(log)
    return int(m[1])


def test_the_readme_command_drives_every_episode_with_compose_v1(stack: Stack) -> None:
    readme = (ROOT / "README.md").read_text()
    command = "docker-compose up --build --abort-on-container-exit --exit-code-from sim-dubins"
    assert command in readme
    r = stack.run(*command.split()[1:])
    out = r.stdout + r.stderr
    assert r.returncode == 0, out[-3000:]
    assert "docker-compose version 1." in subprocess.run(
        ["docker-compose", "version"], capture_output=True, text=True).stdout
    episodes = _episodes(out)
    assert [(i, n) for i, n, _ in episodes] == [(i, 5) for i in range(1, 6)], out[-3000:]
    # the simulator's own end, then the abort: nothing stopped it first
    assert out.index("episode 5/5") < out.index("sim-dubins_1 exited with code 0")
    assert _steps_sent(out) > 5


def _query(expr: str) -> list[dict[str, Any]]:
    r = httpx.get(f"{PROMETHEUS}/api/v1/query", params={"query": expr}, timeout=10.0)
    body = r.json()
    assert body["status"] == "success", body
    return body["data"]["result"]


def _by(result: list[dict[str, Any]], label: str) -> dict[str, float]:
    return {x["metric"].get(label, ""): float(x["value"][1]) for x in result}


def _wait_ready(url: str, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while True:
        try:
            if httpx.get(url, timeout=2.0).status_code == 200:
                return
        except httpx.TransportError:
            pass
        assert time.monotonic() < deadline, f"{url} not ready after {timeout} s"
        time.sleep(1.0)


def test_prometheus_in_the_stack_scrapes_the_workers_and_the_robots(stack: Stack) -> None:
    profiles = ("--profile", "fleet", "--profile", "dashboard")
    services = ["zenoh", "skeptic", "sim-dubins", "worker-1", "worker-2", "proxy",
                "sim-fleet-1", "sim-fleet-2", "prometheus"]
    with_grafana = "GRAFANA_IMAGE" in stack.env
    if with_grafana:
        services.append("grafana")
    stack.down()  # fresh containers and counters, not the README test's stopped ones
    r = stack.run(*profiles, "up", "-d", "--build", *services)
    assert r.returncode == 0, (r.stdout + r.stderr)[-3000:]
    robots = {"sim-dubins": "dubins", "sim-fleet-1": "dubins-1", "sim-fleet-2": "dubins-2"}
    sent: dict[str, int] = {}
    for name in robots:
        c = stack.container(*profiles, service=name)
        code = stack.wait(c)
        log = stack.logs(c)
        assert code == 0, f"{name} exited {code}:\n{log[-3000:]}"
        assert len(_episodes(log)) == 5, log[-3000:]
        sent[name] = _steps_sent(log)
    _wait_ready(f"{PROMETHEUS}/-/ready")
    time.sleep(3.0)  # a scrape after the robots' last answers (scrape_interval 1s)

    up = _by(_query('up{job="skeptic"}'), "instance")
    assert {i: up.get(i) for i in ("skeptic:8000", "worker-1:8000", "worker-2:8000")} == {
        "skeptic:8000": 1.0, "worker-1:8000": 1.0, "worker-2:8000": 1.0}, up
    # every step a robot sent was answered and counted by the worker that owned it
    # (a worker that answered none has no series: both robots' shards may be the other's)
    steps = _by(_query('sum by (instance) (skeptic_steps_total{job="skeptic"})'), "instance")
    assert steps["skeptic:8000"] == sent["sim-dubins"]
    fleet = steps.get("worker-1:8000", 0.0) + steps.get("worker-2:8000", 0.0)
    assert fleet == sent["sim-fleet-1"] + sent["sim-fleet-2"], steps
    # the robots' own series, scraped while they drove (they have exited since)
    seen = _by(_query('max by (robot) (max_over_time(skeptic_robot_steps_total[15m]))'),
               "robot")
    assert set(seen) == set(robots.values()), seen
    for name, robot in robots.items():
        assert 0 < seen[robot] <= sent[name], (robot, seen[robot], sent[name])
    assert _query("max_over_time(skeptic_robot_radius[15m])")
    # shard owners: every shard served by exactly one of the fleet's two workers
    owners = _query('sum by (shard) (skeptic_fleet_shard_owned{instance=~"worker-.*"})')
    assert len(owners) == NUM_SHARDS and {float(x["value"][1]) for x in owners} == {1.0}
    per_worker = _by(_query("sum by (instance) (skeptic_fleet_shard_owned)"), "instance")
    assert per_worker["worker-1:8000"] > 0 and per_worker["worker-2:8000"] > 0
    if with_grafana:
        _wait_ready(f"{GRAFANA}/api/health")
        board = httpx.get(f"{GRAFANA}/api/dashboards/uid/skeptic-fleet", timeout=10.0)
        assert board.status_code == 200 and board.json()["dashboard"]["panels"]
