r"""`python -m clients.demo_compose`: the docker-compose demo without Docker, in one command.

What `docker compose up` runs (docker-compose.yml), as two processes on loopback: the service as
a zenoh peer listening on a free TCP port (zenoh only, no HTTP), and clients.drive as a zenoh
peer connecting to it, driving Dubins episodes through the pub/sub pair at 15 Hz. It ends with
the outcome table, like the compose demo. (Compose adds a zenoh router between the two; here
the simulator connects to the service directly, which is what a router-less robot does.)

    python -m clients.demo_compose --bundle exported_models/dubins --episodes 3
    python -m clients.demo_compose --bundle PATH --episodes 2 --max-steps 20 --json out.json
"""

from __future__ import annotations

import argparse
import subprocess
import sys
import time
from pathlib import Path

from clients import drive
from clients.launch import ServiceProcess, free_port
from clients.options import ZENOH_PATHS
from clients.transport import FALLBACKS, TransportError
from service.wire.names import KEY_ROOT
from service.wire.schema import FILTERS

DEFAULT_BUNDLE = Path("exported_models/dubins")


class ZenohServiceProcess(ServiceProcess):
    """`python -m service` serving zenoh on a loopback port, ready when skeptic/<robot>/health
    answers over zenoh (ServiceProcess itself waits on HTTP, which this one may not serve)."""

    def __init__(self, bundle: Path | str, *, zenoh_port: int | None = None,
                 robot: str = "robot", http: bool = False,
                 extra_args: list[str] | None = None, **kw: object) -> None:
        self.zenoh_port = zenoh_port or free_port()
        self.endpoint = f"tcp/127.0.0.1:{self.zenoh_port}"
        self.robot = robot
        args = ["--zenoh-listen", self.endpoint, "--robot", robot, *([] if http else ["--no-http"])]
        super().__init__(bundle, extra_args=args + (extra_args or []), **kw)  # type: ignore[arg-type]

    def start(self) -> ZenohServiceProcess:
        from clients.transport.zenoh import ZenohTransport

        self.proc = subprocess.Popen(self.cmd, env=self.env, stdout=subprocess.PIPE,
                                     stderr=subprocess.STDOUT)
        deadline = time.monotonic() + self.ready_timeout
        probe = ZenohTransport(self.endpoint, robot=self.robot, path="query", wait_ready=False)
        try:
            while time.monotonic() < deadline:
                if self.proc.poll() is not None:
                    out = self.proc.stdout.read().decode() if self.proc.stdout else ""
                    raise RuntimeError(f"service exited with {self.proc.returncode}:\n{out}")
                try:
                    probe.health(timeout=0.5)
                    return self
                except (TransportError, RuntimeError):
                    time.sleep(0.1)
        finally:
            probe.close()
        self.stop()
        raise TimeoutError(f"service on {self.endpoint} not ready after {self.ready_timeout} s")

    def __enter__(self) -> ZenohServiceProcess:
        return self.start()


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m clients.demo_compose", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bundle", type=Path, default=DEFAULT_BUNDLE,
                   help="a Dubins bundle folder (default: %(default)s)")
    p.add_argument("--episodes", type=int, default=3)
    p.add_argument("--filter", choices=FILTERS, default="pessimistic")
    p.add_argument("--rate", type=float, default=15.0, metavar="HZ")
    p.add_argument("--fallback", choices=FALLBACKS, default="hold")
    p.add_argument("--zenoh-path", choices=ZENOH_PATHS, default="pubsub")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--slip-factor", type=float, default=1.5,
                   help="the slippery zone's speed factor (default %(default)s; 1 for none)")
    p.add_argument("--max-steps", type=int, default=None)
    p.add_argument("--robot", default="dubins")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--quiet", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    a = p.parse_args(argv)
    if not (a.bundle / "manifest.json").is_file():
        p.error(f"--bundle {a.bundle} is not a bundle folder (no manifest.json)")
    svc = ZenohServiceProcess(a.bundle, robot=a.robot)
    try:
        svc.start()
    except (RuntimeError, TimeoutError) as e:
        print(f"error: could not start the service on {a.bundle}: {e}", file=sys.stderr)
        return 1
    print(f"service: zenoh peer on {svc.endpoint} (no HTTP), key space {KEY_ROOT}/{a.robot}/",
          flush=True)
    args = ["--env", "dubins", "--zenoh", svc.endpoint, "--robot", a.robot,
            "--zenoh-path", a.zenoh_path, "--rate", str(a.rate), "--fallback", a.fallback,
            "--filter", a.filter, "--episodes", str(a.episodes), "--seed", str(a.seed)]
    if a.slip_factor != 1.0:
        args += ["--slip-factor", str(a.slip_factor)]
    if a.max_steps is not None:
        args += ["--max-steps", str(a.max_steps)]
    if a.json is not None:
        args += ["--json", str(a.json)]
    if a.quiet:
        args.append("--quiet")
    try:
        return drive.main(args)
    finally:
        svc.stop()


if __name__ == "__main__":
    sys.exit(main())
