r"""`python -m benchmarks.stages`: where a batched step's time goes, stage by stage.

    python -m benchmarks.stages --bundle exported_models/franka --batches 1 8 64 \
        --filter pessimistic --reps 50 [--encoder-threads 2] [--json OUT]

Runs `SafetyFilter.step_batch` on batches of B episodes (states carried between reps, random
valid observations) and times every network call the batch makes (the encoder, the recurrent
step with its prior, the posterior, the value-and-gradient calls of PGD, the safety policy and
the baselines' networks) by wrapping the world model's methods; the rest of the batch is the
Python around them (ACI, the PGD arithmetic, decisions). Prints, per batch size, milliseconds per
batch and per row of each stage. In process, one thread: what the step engine's worker spends.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.step_latency import machine_info, random_action, random_observation
from service.bundle.loader import Bundle, SessionOptions
from service.core.filters import SafetyFilter
from service.core.latent import LatentModel
from service.core.settings import FilterSettings
from service.core.state import StepInput
from service.wire.schema import FILTERS

STAGES = ("embed", "dynamics", "posterior", "value_and_grad", "policy", "margin", "critic", "ood",
          "unisafe_value")


def _timed(model: LatentModel, clock: dict[str, float]) -> None:
    """Replace the model's network calls by timed ones (accumulating seconds into `clock`)."""
    for name in STAGES:
        fn: Callable[..., Any] = getattr(model, name)

        def wrapped(*a: Any, _fn: Callable[..., Any] = fn, _n: str = name) -> Any:
            t0 = time.perf_counter()
            try:
                return _fn(*a)
            finally:
                clock[_n] += time.perf_counter() - t0

        setattr(model, name, wrapped)


def profile(bundle_dir: Path, batches: list[int], mode: str, reps: int, seed: int,
            encoder_threads: int) -> dict[str, Any]:
    bundle = Bundle.load(bundle_dir, SessionOptions(role_threads={"encoder": encoder_threads}))
    m = bundle.manifest
    safety = SafetyFilter(LatentModel(bundle), FilterSettings.from_defaults(m.filter))
    if mode not in safety.available():
        raise SystemExit(f"error: bundle {m.name} cannot run filter {mode!r}")
    clock: dict[str, float] = defaultdict(float)
    _timed(safety.model, clock)
    safety.pgd.value_fn = safety.model.value_and_grad  # PGD holds the network call itself
    rng = np.random.default_rng(seed)
    out: dict[str, Any] = {"bundle": m.name, "version": m.version, "filter": mode,
                           "encoder_threads": encoder_threads, "levels": []}
    for B in batches:
        states: list[Any] = [None] * B
        obs = [random_observation(m, rng) for _ in range(B)]
        acts = [random_action(m, rng) for _ in range(B)]
        for warm in range(3):
            res = safety.step_batch([StepInput(states[i], obs[i], acts[i], mode,
                                               anchor=states[i] is None) for i in range(B)])
            states = [r[1] for r in res]  # type: ignore[index]
            del warm
        clock.clear()
        total = 0.0
        for _ in range(reps):
            inputs = [StepInput(states[i], obs[i], acts[i], mode, anchor=False) for i in range(B)]
            t0 = time.perf_counter()
            res = safety.step_batch(inputs)
            total += time.perf_counter() - t0
            states = [r[1] for r in res]  # type: ignore[index]
        stages = {k: v / reps * 1e3 for k, v in clock.items() if v > 0}
        stages["python"] = total / reps * 1e3 - sum(stages.values())
        level = {"batch": B, "ms_per_batch": total / reps * 1e3,
                 "ms_per_row": total / reps * 1e3 / B, "stages_ms": stages}
        out["levels"].append(level)
    return out


def render(res: dict[str, Any]) -> str:
    names = [s for s in (*STAGES, "python")
             if any(s in lv["stages_ms"] for lv in res["levels"])]
    head = "| stage | " + " | ".join(f"B = {lv['batch']} (ms / row)" for lv in res["levels"])
    lines = [f"{res['bundle']} {res['version']}, {res['filter']}, encoder threads "
             f"{res['encoder_threads']}", "", head + " |",
             "| --- |" + " --- |" * len(res["levels"])]
    for s in names:
        cells = []
        for lv in res["levels"]:
            ms = lv["stages_ms"].get(s, 0.0)
            cells.append(f"{ms:.3f} ({ms / lv['batch']:.3f})")
        lines.append(f"| {s} | " + " | ".join(cells) + " |")
    lines.append("| **batch** | " + " | ".join(
        f"**{lv['ms_per_batch']:.3f} ({lv['ms_per_row']:.3f})**" for lv in res["levels"]) + " |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.stages", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bundle", type=Path, required=True)
    p.add_argument("--batches", type=int, nargs="+", default=[1, 8, 64])
    p.add_argument("--filter", choices=FILTERS, default="pessimistic")
    p.add_argument("--reps", type=int, default=50)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--encoder-threads", type=int, default=2)
    p.add_argument("--json", type=Path, default=None)
    a = p.parse_args(argv)
    if any(b < 1 for b in a.batches) or a.reps < 1:
        p.error("--batches and --reps must be >= 1")
    res = profile(a.bundle, a.batches, a.filter, a.reps, a.seed, a.encoder_threads)
    res["machine"] = machine_info()
    res["command"] = " ".join(["python -m benchmarks.stages", *(argv or sys.argv[1:])])
    print(render(res))
    if a.json:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(res, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
