r"""`python -m benchmarks.soak`: Dubins episodes at a fixed control rate for a while, one transport.

    python -m benchmarks.soak --bundle exported_models/dubins --transport zenoh --seconds 300 \
        --rate 15 --json docs/results/soak_zenoh.json
    python -m benchmarks.soak --bundle exported_models/dubins --transport http --seconds 300 \
        --rate 15 --json docs/results/soak_http.json

One service process (HTTP and a zenoh peer on loopback, whichever transport is measured, so
both runs meet the same process), and the drivers' episode loop (clients/episode.py) under a
RateLoop: every step has a deadline of 1 / rate, a late answer is replaced by the fallback.
Reports the client's round trip p50 / p95 / p99 / max, the service's own step time, and the
missed deadlines.
Episodes run to their end, so a run lasts `--seconds` plus at most one episode. Run it on a
quiet machine: the figures are the machine's as much as the code's.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
from pathlib import Path
from typing import Any

from clients.adapters import make_adapter
from clients.episode import run_episode
from clients.http import ServiceError
from clients.launch import ServiceProcess, free_port
from clients.options import ZENOH_PATHS
from clients.records import OUTCOMES, EpisodeResult
from clients.transport import (
    FALLBACKS,
    HttpTransport,
    RateLoop,
    Transport,
    TransportError,
    latency_summary,
)
from service.wire.schema import FILTERS


def open_transport(kind: str, svc: ServiceProcess, zenoh_endpoint: str, path: str) -> Transport:
    if kind == "http":
        return HttpTransport(svc.url, packed_arrays=True)
    from clients.transport.zenoh import ZenohTransport

    return ZenohTransport(zenoh_endpoint, path=path)


def soak(a: argparse.Namespace) -> dict[str, Any]:
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    adapter = make_adapter("dubins", slip_factor=a.slip_factor, max_steps=a.max_steps)
    load0 = os.getloadavg()
    with ServiceProcess(a.bundle, extra_args=["--zenoh-listen", endpoint]) as svc:
        transport = open_transport(a.transport, svc, endpoint, a.zenoh_path)
        try:
            model = transport.model()
            loop = RateLoop(transport, rate_hz=a.rate, fallback=a.fallback)
            episodes: list[EpisodeResult] = []
            t0 = time.perf_counter()
            while time.perf_counter() - t0 < a.seconds:
                episodes.append(run_episode(transport, adapter, a.filter,
                                                  a.seed + len(episodes), loop=loop))
                if not a.quiet:
                    e = episodes[-1]
                    print(f"episode {len(episodes)}: {e.outcome:<12} {e.steps:>4} steps, "
                          f"{e.deadline_misses} missed, {time.perf_counter() - t0:6.1f} s",
                          flush=True)
            wall = time.perf_counter() - t0
        finally:
            transport.close()
    stats = loop.stats
    served = [r.latency_ms for e in episodes for r in e.records if math.isfinite(r.latency_ms)]
    return {
        "transport": a.transport,
        "zenoh_path": a.zenoh_path if a.transport == "zenoh" else None,
        "rate_hz": a.rate,
        "deadline_ms": round(1000.0 / a.rate, 3),
        "fallback": a.fallback,
        "filter": a.filter,
        "slip_factor": a.slip_factor,
        "seconds": round(wall, 2),
        "episodes": len(episodes),
        "steps": stats.steps,
        "outcomes": {o: sum(e.outcome == o for e in episodes) for o in OUTCOMES},
        "deadline_misses": stats.deadline_misses,
        "deadline_miss_rate": (round(stats.deadline_misses / stats.steps, 6)
                               if stats.steps else None),
        "late_answers": stats.late_answers,
        "lost_answers": stats.lost_answers,
        "transport_errors": stats.transport_errors,
        "overruns": stats.overruns,
        "latency_ms": stats.latency(),
        "service_latency_ms": latency_summary(served),
        "bundle": {"name": model.get("name"), "version": model.get("version"),
                   "path": str(a.bundle)},
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                    "loadavg_start": [round(x, 2) for x in load0],
                    "loadavg_end": [round(x, 2) for x in os.getloadavg()]},
    }


def markdown_row(r: dict[str, Any]) -> str:
    lat = r["latency_ms"]
    name = r["transport"] + (f" ({r['zenoh_path']})" if r["zenoh_path"] else "")

    def ms(x: float | None) -> str:
        return "-" if x is None else f"{x:.2f}"

    return (f"| {name} | {r['rate_hz']:g} Hz | {r['seconds']:.0f} s | {r['steps']} | "
            f"{ms(lat['p50'])} | {ms(lat['p95'])} | {ms(lat['p99'])} | {ms(lat['max'])} | "
            f"{r['deadline_misses']} |")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m benchmarks.soak", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bundle", type=Path, required=True, help="a Dubins bundle folder")
    p.add_argument("--transport", choices=("zenoh", "http"), required=True)
    p.add_argument("--zenoh-path", choices=ZENOH_PATHS, default="pubsub")
    p.add_argument("--seconds", type=float, default=300.0)
    p.add_argument("--rate", type=float, default=15.0, metavar="HZ")
    p.add_argument("--fallback", choices=FALLBACKS, default="hold")
    p.add_argument("--filter", choices=FILTERS, default="pessimistic")
    p.add_argument("--slip-factor", type=float, default=1.5)
    p.add_argument("--max-steps", type=int, default=None, help="episode length (default: env's)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--quiet", action="store_true")
    return p


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    a = p.parse_args(argv)
    if not (a.bundle / "manifest.json").is_file():
        p.error(f"--bundle {a.bundle} is not a bundle folder (no manifest.json)")
    if not (math.isfinite(a.rate) and a.rate > 0) or not a.seconds > 0:
        p.error("--rate and --seconds must be > 0")
    try:
        r = soak(a)
    except (TransportError, ServiceError, RuntimeError, TimeoutError) as e:
        print(f"error: {type(e).__name__}: {e}", file=sys.stderr)
        return 1
    print("| transport | rate | duration | steps | p50 ms | p95 ms | p99 ms | max ms | missed |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: |")
    print(markdown_row(r))
    print(f"service step time ms: {r['service_latency_ms']}; late {r['late_answers']}, "
          f"lost {r['lost_answers']}, overruns {r['overruns']}; load {r['machine']['loadavg_end']}")
    if a.json is not None:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(r, indent=2) + "\n")
        print(f"wrote {a.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
