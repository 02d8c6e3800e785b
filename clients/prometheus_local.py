"""Debian's `prometheus` as a child process on loopback, scraping given targets: the fleet
dashboard's data source without Docker (tests, and the results page's fleet run).

    python -m clients.prometheus_local --target 127.0.0.1:8000 --target 127.0.0.1:9100
"""

from __future__ import annotations

import argparse
import shutil
import subprocess
import sys
import tempfile
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import httpx

from clients.launch import free_port, terminate


@dataclass
class PrometheusConfig:
    """What to scrape and how often; the token file for workers started with --token-file."""

    targets: list[str] = field(default_factory=list)
    robot_targets: list[str] = field(default_factory=list)
    scrape_interval: str = "1s"
    token_file: Path | None = None
    port: int | None = None

    def yaml(self) -> str:
        """prometheus.yml (JSON is YAML): job `skeptic` for workers, `robots` for robots."""
        import json

        auth = ({"authorization": {"credentials_file": str(self.token_file)}}
                if self.token_file else {})
        jobs = [{"job_name": "skeptic", "static_configs": [{"targets": self.targets}], **auth}]
        if self.robot_targets:
            jobs.append({"job_name": "robots",
                         "static_configs": [{"targets": self.robot_targets}]})
        return json.dumps({"global": {"scrape_interval": self.scrape_interval,
                                      "evaluation_interval": self.scrape_interval},
                           "scrape_configs": jobs}, indent=2)


def prometheus_binary() -> str | None:
    return shutil.which("prometheus") or next(
        (p for p in ("/usr/bin/prometheus",) if Path(p).is_file()), None)


class PrometheusProcess:
    """A throw-away Prometheus (its own config and TSDB in a temporary folder)."""

    def __init__(self, config: PrometheusConfig) -> None:
        self.config = config
        self.port = config.port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self._dir: tempfile.TemporaryDirectory[str] | None = None
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self, ready_timeout: float = 60.0) -> PrometheusProcess:
        exe = prometheus_binary()
        if exe is None:
            raise RuntimeError("no prometheus binary (Debian: apt-get install prometheus)")
        self._dir = tempfile.TemporaryDirectory(prefix="skeptic-prometheus-")
        root = Path(self._dir.name)
        (root / "prometheus.yml").write_text(self.config.yaml())
        self.proc = subprocess.Popen(
            [exe, f"--config.file={root / 'prometheus.yml'}",
             f"--storage.tsdb.path={root / 'data'}",
             f"--web.listen-address=127.0.0.1:{self.port}"],
            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
        deadline = time.monotonic() + ready_timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                err = self.proc.stderr.read().decode() if self.proc.stderr else ""
                raise RuntimeError(f"prometheus exited with {self.proc.returncode}: {err[-800:]}")
            try:
                if httpx.get(f"{self.url}/-/ready", timeout=1.0).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            time.sleep(0.2)
        self.stop()
        raise TimeoutError(f"prometheus on {self.url} not ready after {ready_timeout} s")

    def query(self, expr: str) -> dict[str, Any]:
        """The HTTP API's answer to an instant query (raises on an invalid expression)."""
        r = httpx.get(f"{self.url}/api/v1/query", params={"query": expr}, timeout=10.0)
        body = r.json()
        if body.get("status") != "success":
            raise ValueError(f"{expr}: {body.get('error')}")
        return body["data"]

    def wait_for(self, expr: str, timeout: float = 60.0) -> list[dict[str, Any]]:
        """The first non-empty result of expr (scrapes come every scrape_interval)."""
        deadline = time.monotonic() + timeout
        while True:
            result = self.query(expr)["result"]
            if result or time.monotonic() > deadline:
                return result
            time.sleep(0.5)

    def stop(self) -> None:
        terminate(self.proc)
        if self._dir is not None:
            self._dir.cleanup()
            self._dir = None

    def __enter__(self) -> PrometheusProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m clients.prometheus_local", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--target", action="append", default=[], help="a worker's HOST:PORT")
    p.add_argument("--robot-target", action="append", default=[],
                   help="a robot's --metrics-port HOST:PORT")
    p.add_argument("--token-file", type=Path, default=None)
    p.add_argument("--port", type=int, default=9091)
    a = p.parse_args(argv)
    cfg = PrometheusConfig(targets=a.target, robot_targets=a.robot_target,
                           token_file=a.token_file, port=a.port)
    with PrometheusProcess(cfg) as prom:
        print(f"prometheus: {prom.url}", flush=True)
        try:
            assert prom.proc is not None
            prom.proc.wait()
        except KeyboardInterrupt:
            pass
    return 0


if __name__ == "__main__":
    sys.exit(main())
