"""Run Debian's nginx in front of several service processes, from docker/nginx's template.

    with NginxProcess([w.url for w in workers], run_dir=tmp) as proxy:
        HttpTransport(proxy.url)  # POST /step reaches the episode's worker

The configuration is docker/nginx/skeptic.conf.template (why it routes and retries as it does is
written there), filled with a loopback port, the workers' addresses and a run directory of our
own: nginx runs as a child process, not a daemon, never touching /etc/nginx or /var.
"""

from __future__ import annotations

import os
import re
import shutil
import socket
import subprocess
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from urllib.parse import urlsplit

from clients.launch import _die_with_parent, free_port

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
        deadline = time.monotonic() + timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                out = self.proc.stdout.read().decode() if self.proc.stdout else ""
                raise RuntimeError(f"nginx exited with {self.proc.returncode}: {out}"
                                   f"{self.log_tail()}")
            try:
                with socket.create_connection(("127.0.0.1", self.port), timeout=0.5):
                    return self
            except OSError:
                time.sleep(0.05)
        self.stop()
        raise TimeoutError(f"nginx on {self.url} did not listen within {timeout} s")

    def log_tail(self, lines: int = 20) -> str:
        try:
            return "\n".join(self.error_log.read_text().splitlines()[-lines:])
        except OSError:
            return ""

    def stop(self) -> None:
        if self.proc is not None and self.proc.poll() is None:
            self.proc.terminate()  # SIGTERM: fast shutdown of the master and its worker
            try:
                self.proc.wait(10)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(10)

    def __enter__(self) -> NginxProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
