"""Start `python -m service` as a child process and wait until it is ready.

Used by the demo, the benchmarks and the tests, so that all of them exercise the real process
(CLI, uvicorn, warm-up) rather than an in-process app.
"""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from collections.abc import Callable
from pathlib import Path

import httpx

from service.wire.names import ROUTE_READY


def _die_with_parent() -> None:
    """In the child, before exec: ask Linux to SIGTERM it when the parent dies, so a killed study
    or demo does not leave a service holding a core (found when a study was killed mid-run).
    Linux sends it when the thread that started the child exits: start services from the main
    thread or one that outlives them."""
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, signal.SIGTERM, 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux: the parent's stop() is all there is
        pass


def terminate(proc: subprocess.Popen[bytes] | None, grace: float = 10.0) -> None:
    """SIGTERM a child still running, and SIGKILL it if it has not exited within `grace` s:
    every helper process (service, proxies, router, Prometheus) stops the same way."""
    if proc is None or proc.poll() is not None:
        return
    proc.terminate()
    try:
        proc.wait(grace)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait(grace)


def wait_listening(proc: subprocess.Popen[bytes], port: int, timeout: float, what: str,
                   tail: Callable[[], str]) -> None:
    """Until something accepts TCP on 127.0.0.1:`port`; a child that exits first, or a port
    still closed after `timeout` s, raises with `tail()` (its log) in the message."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"{what} exited with {proc.returncode}: {tail()}")
        try:
            with socket.create_connection(("127.0.0.1", port), timeout=0.5):
                return
        except OSError:
            time.sleep(0.05)
    raise TimeoutError(f"{what} on port {port} did not listen within {timeout} s")


_HANDED_OUT: set[int] = set()


def free_port() -> int:
    """A free TCP port on 127.0.0.1, never one this process was given before: the OS may hand a
    just-closed port out again, and a zenoh endpoint and the service's HTTP port drawn one after
    the other once got the same port that way (CI, test_zenoh)."""
    for _ in range(100):
        with socket.socket() as s:
            s.bind(("127.0.0.1", 0))
            port = int(s.getsockname()[1])
        if port not in _HANDED_OUT:
            _HANDED_OUT.add(port)
            return port
    raise RuntimeError("no free port this process has not already been given, after 100 tries")


class ServiceProcess:
    def __init__(
        self,
        bundle: Path | str,
        *,
        port: int | None = None,
        log_dir: Path | str | None = None,
        extra_args: list[str] | None = None,
        python: str | None = None,
        env: dict[str, str] | None = None,
        ready_timeout: float = 60.0,
    ) -> None:
        self.port = port or free_port()
        self.url = f"http://127.0.0.1:{self.port}"
        cmd = [python or sys.executable, "-m", "service", "--bundle", str(bundle),
               "--port", str(self.port)]
        if log_dir is not None:
            cmd += ["--log-dir", str(log_dir)]
        cmd += extra_args or []
        self.cmd = cmd
        self.env = {**os.environ, **(env or {})}
        self.ready_timeout = ready_timeout
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self) -> ServiceProcess:
        self.proc = subprocess.Popen(
            self.cmd, env=self.env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None,
        )
        deadline = time.monotonic() + self.ready_timeout
        while time.monotonic() < deadline:
            if self.proc.poll() is not None:
                out = self.proc.stdout.read().decode() if self.proc.stdout else ""
                raise RuntimeError(f"service exited with {self.proc.returncode}:\n{out}")
            try:
                if httpx.get(self.url + ROUTE_READY, timeout=1.0).status_code == 200:
                    return self
            except httpx.TransportError:
                pass
            time.sleep(0.1)
        self.stop()
        raise TimeoutError(f"service on {self.url} not ready after {self.ready_timeout} s")

    def kill(self) -> None:
        """SIGKILL: no shutdown handlers run (what the audit log must survive)."""
        if self.proc and self.proc.poll() is None:
            self.proc.send_signal(signal.SIGKILL)
            self.proc.wait(10)

    def stop(self) -> None:
        terminate(self.proc)

    def __enter__(self) -> ServiceProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()
