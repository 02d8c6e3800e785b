"""Run Debian's nginx or HAProxy in front of several service processes, from docker/'s templates.

    with NginxProcess([w.url for w in workers], run_dir=tmp) as proxy:
        HttpTransport(proxy.url)  # POST /step reaches the episode's worker

The configuration is docker/nginx/skeptic.conf.template (why it routes and retries as it does is
written there), filled with a loopback port, the workers' addresses and a run directory of our
own: nginx runs as a child process, not a daemon, never touching /etc/nginx or /var.

`HAProxyProcess` (same interface) runs docker/haproxy/skeptic.cfg.template: consistent hashing on
the same header plus active health checks (`HealthChecks`), which notice a dead host, dropped
packets or a frozen worker that nginx's passive checks only notice by timing out.
"""

from __future__ import annotations

import os
import re
import shutil
import subprocess
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from urllib.parse import urlsplit

from clients.launch import _die_with_parent, free_port, terminate, wait_listening

TEMPLATE = Path(__file__).resolve().parents[1] / "docker" / "nginx" / "skeptic.conf.template"
FIELD = re.compile(r"@([A-Z_]+)@")
FAIL_TIMEOUT_S = 2
"""Seconds a worker that refused or dropped a connection stays out of the ring."""


def nginx_binary() -> str | None:
    """nginx on PATH or where Debian puts it (/usr/sbin is not on every PATH)."""
    return shutil.which("nginx") or next(
        (p for p in ("/usr/sbin/nginx", "/usr/local/sbin/nginx") if os.access(p, os.X_OK)), None)


def upstream_lines(workers: Sequence[str], fail_timeout: int = FAIL_TIMEOUT_S) -> str:
    """`server HOST:PORT max_fails=1 fail_timeout=Ns;` per worker URL or HOST:PORT."""
    out = []
    for w in workers:
        u = urlsplit(w if "://" in w else f"http://{w}")
        if u.hostname is None or u.port is None:
            raise ValueError(f"worker {w!r} is not HOST:PORT or http://HOST:PORT")
        out.append(f"        server {u.hostname}:{u.port} max_fails=1 "
                   f"fail_timeout={fail_timeout}s;")
    return "\n".join(out)


def render(workers: Sequence[str], *, listen: str, run_dir: str, error_log: str,
           user: str | None = None, template: Path = TEMPLATE) -> str:
    """The template with its @FIELD@s filled (nginx's own variables are $name); a field left
    unfilled fails loudly."""
    fields = {"USER_LINE": f"user {user};" if user else "", "RUN_DIR": run_dir,
              "ERROR_LOG": error_log, "LISTEN": listen, "SERVERS": upstream_lines(workers)}
    text = FIELD.sub(lambda m: fields[m.group(1)], template.read_text())
    return text


class NginxProcess:
    """nginx -p RUN_DIR -c RUN_DIR/nginx.conf -g 'daemon off;' on a free loopback port."""

    def __init__(self, workers: Sequence[str], run_dir: Path | str, *, port: int | None = None,
                 binary: str | None = None) -> None:
        self.binary = binary or nginx_binary()
        if self.binary is None:
            raise FileNotFoundError("nginx is not installed (Debian: apt-get install nginx; "
                                    "scripts/setup.sh installs it)")
        self.workers = list(workers)
        self.port = port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.run_dir = Path(run_dir).resolve()
        self.conf = self.run_dir / "nginx.conf"
        self.error_log = self.run_dir / "error.log"
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self, timeout: float = 15.0) -> NginxProcess:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        # run as root (a container, CI), nginx's workers would switch to `nobody`, who cannot
        # read a private run directory: keep them as the user who started it
        user = "root" if hasattr(os, "geteuid") and os.geteuid() == 0 else None
        self.conf.write_text(render(self.workers, listen=f"127.0.0.1:{self.port}",
                                    run_dir=str(self.run_dir), error_log=str(self.error_log),
                                    user=user))
        cmd = [self.binary, "-p", str(self.run_dir), "-e", str(self.error_log),
               "-c", str(self.conf), "-g", "daemon off;"]
        self.proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None)
        proc = self.proc

        def tail() -> str:
            out = proc.stdout.read().decode() if proc.stdout else ""
            return out + self.log_tail()

        try:
            wait_listening(proc, self.port, timeout, "nginx", tail)
        except TimeoutError:
            self.stop()
            raise
        return self

    def log_tail(self, lines: int = 20) -> str:
        try:
            return "\n".join(self.error_log.read_text().splitlines()[-lines:])
        except OSError:
            return ""

    def stop(self) -> None:
        terminate(self.proc)  # SIGTERM: a fast shutdown of master and workers

    def __enter__(self) -> NginxProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


HAPROXY_DIR = Path(__file__).resolve().parents[1] / "docker" / "haproxy"
HAPROXY_TEMPLATE = HAPROXY_DIR / "skeptic.cfg.template"


def haproxy_binary() -> str | None:
    """haproxy on PATH or where Debian puts it."""
    return shutil.which("haproxy") or next(
        (p for p in ("/usr/sbin/haproxy", "/usr/local/sbin/haproxy") if os.access(p, os.X_OK)),
        None)


@dataclass(frozen=True)
class HealthChecks:
    """HAProxy's active checks of GET /health/ready: they set how fast a silent worker is out.

    A worker whose checks fail or take longer than `timeout` is out after about inter / 2 +
    fall x timeout + (fall - 1) x fastinter (a first failure brings the next check forward to
    `fastinter`); it is back after `rise` good ones. `connect` is how long a new connection to a
    worker may take before the step is sent to the next one (and the worker is out: `observe
    layer4`). On loopback every figure can be small; on a real network keep `timeout` above
    the workers' round-trip time under load (docs/deploy.md)."""

    inter_ms: int = 50
    timeout_ms: int = 50
    fall: int = 2
    rise: int = 3
    connect_ms: int = 100
    fastinter_ms: int = 20


COMPOSE_CHECKS = HealthChecks(inter_ms=100, fastinter_ms=50, timeout_ms=100, fall=2, rise=3,
                              connect_ms=200)
"""The `fleet` profile's checks (docker/haproxy/skeptic.cfg): containers on one host, but a
heavier bundle and other containers beside them, so twice the loopback figures; a silent
worker is out after about 300 ms."""


def compose_haproxy(workers: Sequence[str], port: int = 8080) -> str:
    """docker/haproxy/skeptic.cfg: the template for the compose `fleet` profile's workers, as
    docker/Dockerfile.proxy lays it out (errors in /etc/haproxy/skeptic, the pid file in /tmp)."""
    return render_haproxy(workers, listen=f":{port}", run_dir="/tmp", checks=COMPOSE_CHECKS,
                          errors=Path("/etc/haproxy/skeptic"))


def haproxy_servers(workers: Sequence[str]) -> str:
    """`server wN HOST:PORT` per worker URL or HOST:PORT (the checks are default-server's)."""
    out = []
    for i, w in enumerate(workers):
        u = urlsplit(w if "://" in w else f"http://{w}")
        if u.hostname is None or u.port is None:
            raise ValueError(f"worker {w!r} is not HOST:PORT or http://HOST:PORT")
        out.append(f"    server w{i} {u.hostname}:{u.port}")
    return "\n".join(out)


def render_haproxy(workers: Sequence[str], *, listen: str, run_dir: str,
                   checks: HealthChecks = HealthChecks(), global_lines: str = "",
                   errors: Path = HAPROXY_DIR, template: Path = HAPROXY_TEMPLATE) -> str:
    """The HAProxy template with its @FIELD@s filled (a field left unfilled fails loudly)."""
    fields = {"RUN_DIR": run_dir, "LISTEN": listen, "SERVERS": haproxy_servers(workers),
              "GLOBAL_LINES": global_lines, "ERRORS": str(errors),
              "CONNECT_TIMEOUT": f"{checks.connect_ms}ms",
              "CHECK_TIMEOUT": f"{checks.timeout_ms}ms", "CHECK_INTER": f"{checks.inter_ms}ms",
              "CHECK_FASTINTER": f"{checks.fastinter_ms}ms",
              "FALL": str(checks.fall), "RISE": str(checks.rise)}
    return FIELD.sub(lambda m: fields[m.group(1)], template.read_text())


class HAProxyProcess:
    """haproxy -db -f RUN_DIR/haproxy.cfg on a free loopback port, as a child process."""

    def __init__(self, workers: Sequence[str], run_dir: Path | str, *, port: int | None = None,
                 checks: HealthChecks = HealthChecks(), binary: str | None = None) -> None:
        self.binary = binary or haproxy_binary()
        if self.binary is None:
            raise FileNotFoundError("haproxy is not installed (Debian: apt-get install haproxy; "
                                    "scripts/setup.sh installs it)")
        self.workers = list(workers)
        self.checks = checks
        self.port = port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        self.run_dir = Path(run_dir).resolve()
        self.conf = self.run_dir / "haproxy.cfg"
        self.log_file = self.run_dir / "haproxy.log"
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self, timeout: float = 15.0) -> HAProxyProcess:
        self.run_dir.mkdir(parents=True, exist_ok=True)
        self.conf.write_text(render_haproxy(self.workers, listen=f"127.0.0.1:{self.port}",
                                            run_dir=str(self.run_dir), checks=self.checks))
        log = self.log_file.open("ab")
        self.proc = subprocess.Popen(
            [self.binary, "-db", "-f", str(self.conf)], stdout=log, stderr=subprocess.STDOUT,
            preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None)
        log.close()
        try:
            wait_listening(self.proc, self.port, timeout, "haproxy", self.log_tail)
        except TimeoutError:
            self.stop()
            raise
        return self

    def log_tail(self, lines: int = 20) -> str:
        try:
            return "\n".join(self.log_file.read_text().splitlines()[-lines:])
        except OSError:
            return ""

    def stop(self) -> None:
        terminate(self.proc)

    def __enter__(self) -> HAProxyProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
