"""`python -m clients.router --listen tcp/127.0.0.1:7447`: a zenoh router without zenohd.

zenohd (the eclipse/zenoh image of docker-compose.yml) is the router to deploy; this is the same
zenoh runtime opened in router mode from eclipse-zenoh's Python wheel, so the fleet demo, the
benchmark and the tests run a real router on a machine without Docker. Multicast scouting is off
(explicit endpoints only, as everywhere in Skeptic); gossip stays on so that the router tells
its clients about each other's declarations.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Sequence
from types import FrameType

import zenoh

from clients.launch import _die_with_parent, free_port, terminate


def router_config(listen: Sequence[str], connect: Sequence[str] = ()) -> zenoh.Config:
    c = zenoh.Config()
    c.insert_json5("mode", json.dumps("router"))
    c.insert_json5("listen/endpoints", json.dumps(list(listen)))
    c.insert_json5("connect/endpoints", json.dumps(list(connect)))
    c.insert_json5("scouting/multicast/enabled", "false")
    # a link that cannot take a message that may not be dropped (a declaration, a token) for
    # 1 s is closed rather than holding up the router for zenoh's default 5 s; steps travel
    # droppable and wait 1 ms at most (docker/zenoh/router.json5 says the same for zenohd)
    congestion = "transport/link/tx/queue/congestion_control"
    c.insert_json5(f"{congestion}/block/wait_before_close", "1000000")
    c.insert_json5(f"{congestion}/drop/wait_before_drop", "1000")
    return c


class RouterProcess:
    """`python -m clients.router` as a child process on a free loopback port."""

    def __init__(self, port: int | None = None, python: str | None = None) -> None:
        self.port = port or free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.port}"
        self.cmd = [python or sys.executable, "-m", "clients.router", "--listen", self.endpoint]
        self.proc: subprocess.Popen[bytes] | None = None

    def start(self, timeout: float = 20.0) -> RouterProcess:
        self.proc = subprocess.Popen(
            self.cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
            preexec_fn=_die_with_parent if sys.platform.startswith("linux") else None)
        assert self.proc.stdout is not None
        deadline = time.monotonic() + timeout
        line = b""
        while time.monotonic() < deadline:  # the router prints one line once it listens
            line = self.proc.stdout.readline()
            if b"listening" in line or self.proc.poll() is not None:
                break
        if self.proc.poll() is not None or b"listening" not in line:
            self.stop()
            raise RuntimeError(f"zenoh router on {self.endpoint} did not start: {line!r}")
        threading.Thread(target=self._drain, daemon=True).start()
        return self

    def _drain(self) -> None:
        assert self.proc is not None and self.proc.stdout is not None
        for _ in iter(self.proc.stdout.readline, b""):
            pass

    def stop(self) -> None:
        terminate(self.proc)

    def __enter__(self) -> RouterProcess:
        return self.start()

    def __exit__(self, *exc: object) -> None:
        self.stop()


class _StopError(Exception):
    pass


def _on_signal(signum: int, frame: FrameType | None) -> None:
    raise _StopError


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m clients.router", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--listen", action="append", required=True, metavar="tcp/HOST:PORT")
    p.add_argument("--connect", action="append", default=[], metavar="tcp/HOST:PORT",
                   help="another router of the same site (repeatable)")
    a = p.parse_args(argv)
    signal.signal(signal.SIGTERM, _on_signal)
    session = zenoh.open(router_config(a.listen, a.connect))
    print(f"zenoh router listening on {', '.join(a.listen)}", flush=True)
    try:
        while True:
            time.sleep(3600)
    except (_StopError, KeyboardInterrupt):
        pass
    finally:
        session.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
