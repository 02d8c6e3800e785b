r"""`python -m benchmarks.long_episode`: one episode of a million steps, latency and memory flat.

    python -m benchmarks.long_episode --bundle exported_models/toy --steps 1000000 \
        [--log-dir DIR] [--json OUT]

Drives one episode through the service's runtime in process (parse, validate, the step engine,
the audit log when --log-dir is given; no HTTP), with an observation that wanders so ACI keeps
receiving new scores, and reports the step latency (median over windows of 1,000 steps) at
t = 100, 10k, 100k and 1M, and the process's RSS at the same points. The targets: latency at
t = 1M within 20 % of t = 100, RSS growth under 10 MB. What keeps them is the bounded ACI window
(`--aci-window`, default 1,024) and a step that copies no O(t) state.
"""

from __future__ import annotations

import argparse
import collections
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import psutil

from benchmarks.step_latency import machine_info
from service.fronts.runtime import Runtime
from service.fronts.settings_sources import settings_of
from service.wire.codec import encode_body
from service.wire.names import MSGPACK_TYPE

CHECKPOINTS = (100, 1_000, 10_000, 100_000, 1_000_000)


def run(bundle: Path, steps: int, log_dir: Path | None, window: int,
        pgd: tuple[int | None, int | None] = (None, None)) -> dict[str, Any]:
    rt = Runtime(settings_of(bundle=bundle, log_dir=log_dir, aci_window=window,
                             pgd_steps=pgd[0], pgd_restarts=pgd[1]))
    rt.warm_up()
    m = rt.bundle.manifest
    if [o.name for o in m.observation] != ["state"]:
        raise SystemExit("error: this benchmark drives the toy bundle (observation 'state')")
    proc = psutil.Process()
    rng = np.random.default_rng(0)
    lat: collections.deque[float] = collections.deque(maxlen=1000)  # bounded like the service
    cpu: collections.deque[float] = collections.deque(maxlen=1001)  # process CPU at each step
    marks: list[dict[str, Any]] = []
    want = [c for c in CHECKPOINTS if c <= steps]
    x = np.array([-3.0, 0.5])
    a = [0.0, 0.0]
    t0 = time.perf_counter()
    try:
        for t in range(steps):
            x = 3.0 * np.array([math.cos(t * 1e-3), math.sin(t * 1e-3)]) + rng.normal(0, 0.01, 2)
            body = encode_body({"episode_id": "long", "t": t, "observation": {"state": list(x)},
                                "nominal_action": a}, MSGPACK_TYPE)
            s = time.perf_counter()
            rt.step(body, MSGPACK_TYPE)
            lat.append(time.perf_counter() - s)
            cpu.append(time.process_time())
            if want and t + 1 >= want[0]:
                window_ms = np.median(lat) * 1e3
                cpu_ms = (cpu[-1] - cpu[0]) / max(len(cpu) - 1, 1) * 1e3
                marks.append({"t": t + 1, "latency_ms_median_last_1000": float(window_ms),
                              "cpu_ms_per_step_last_1000": cpu_ms,
                              "rss_mb": proc.memory_info().rss / 2**20,
                              "elapsed_s": time.perf_counter() - t0})
                print(f"t = {t + 1:>9,}: step {window_ms:.3f} ms (median of the last 1,000), "
                      f"CPU {cpu_ms:.3f} ms a step, RSS {marks[-1]['rss_mb']:.1f} MB", flush=True)
                want.pop(0)
    finally:
        ep = rt.store.get("long") if len(rt.store) else None
        rt.close()
    first, last = marks[0], marks[-1]
    return {
        "bundle": m.name, "version": m.version, "steps": steps, "aci_window": window,
        "pgd": {"steps": rt.filter.settings.pgd.steps, "restarts": rt.filter.settings.pgd.restarts},
        "checkpoints": marks,
        "cpu_ratio": last["cpu_ms_per_step_last_1000"] / first["cpu_ms_per_step_last_1000"],
        "latency_ratio": last["latency_ms_median_last_1000"] / first[
            "latency_ms_median_last_1000"],
        "rss_growth_mb": last["rss_mb"] - first["rss_mb"],
        "episode": {k: ep[k] for k in ("steps", "last_t")} if ep else None,
        "audit": str(log_dir) if log_dir else None,
    }


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.long_episode", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bundle", type=Path, default=Path("exported_models/toy"))
    p.add_argument("--steps", type=int, default=1_000_000)
    p.add_argument("--log-dir", type=Path, default=None)
    p.add_argument("--aci-window", type=int, default=1024)
    p.add_argument("--pgd-steps", type=int, default=None,
                   help="override the bundle's PGD steps (a shorter run: what grows or not "
                        "with t is the episode's state, not PGD)")
    p.add_argument("--pgd-restarts", type=int, default=None)
    p.add_argument("--json", type=Path, default=None)
    a = p.parse_args(argv)
    if a.steps < 100:
        p.error("--steps must be >= 100")
    res = run(a.bundle, a.steps, a.log_dir, a.aci_window, (a.pgd_steps, a.pgd_restarts))
    res["machine"] = machine_info()
    res["command"] = " ".join(["python -m benchmarks.long_episode", *(argv or sys.argv[1:])])
    print(f"latency t = {res['checkpoints'][-1]['t']:,} / t = 100: {res['latency_ratio']:.2f} "
          f"(target <= 1.2), CPU a step {res['cpu_ratio']:.2f}; "
          f"RSS growth {res['rss_growth_mb']:.1f} MB (target < 10)")
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
