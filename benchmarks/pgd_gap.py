"""How far the service's PGD settings fall short of a much longer solve of the same minimum.

`python -m benchmarks.pgd_gap --bundle PATH [--steps 200] [--radius-scale 1.0] [--episodes-len 50]
[--centres NPZ] [--settings 20x4 5x4 ...]
[--seed 0] [--json OUT]`

PGD only ever finds an upper bound of min V over the ball, so a cheap setting is safe only as far
as its V_bar stays close to the true minimum. This records the (feat', r) pairs of an in-process
`pessimistic` run (random valid observations and nominal actions, as in step_latency) and solves
each again with `service.core.pgd.PessimisticValue` under several settings and under a reference
(100 steps, 16 restarts, its own random starts). Two radius sets: the ACI radius the filter used
(about q_max here, since random observations make large prediction errors) and r uniform in
(0, q_max], both times --radius-scale. Reported per setting: V_bar - V_bar_ref (positive: less
pessimistic than the reference), that gap relative to the reference's depth |V - V_bar_ref|, how
often the setting beats the reference, and how often the decision V_bar <= delta differs.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.step_latency import load_filter, random_action, random_observation
from service.core.filters import SafetyFilter
from service.core.pgd import PessimisticValue, PGDConfig

__all__ = ["REFERENCE", "Setting", "load_centres", "main", "parse_setting", "record_steps",
           "render_markdown", "run_pgd_gap", "settings_for"]

REF_SEED = 1
"""The reference draws its own random starts, independent of the service's (seed 0)."""


@dataclass(frozen=True)
class Setting:
    name: str
    steps: int
    restarts: int
    warm_start: bool = False
    seed: int = 0

    @property
    def value_calls(self) -> int:
        return self.steps + 1


REFERENCE = Setting("reference", 100, 16, False, REF_SEED)


def settings_for(steps: int, restarts: int) -> list[Setting]:
    """The bundle's setting and the alternatives worth comparing with it."""
    return [
        Setting(f"bundle ({steps} steps, {restarts} restarts)", steps, restarts),
        Setting("bundle + warm start", steps, restarts, warm_start=True),
        Setting(f"10 steps, {restarts} restarts", 10, restarts),
        Setting(f"10 steps, {restarts} restarts + warm start", 10, restarts, warm_start=True),
        Setting(f"{steps} steps, 2 restarts", steps, 2),
        Setting("5 steps, 16 restarts", 5, 16),
    ]


@dataclass
class Record:
    center: np.ndarray
    radius: float
    episode_start: bool


def record_steps(
    safety: SafetyFilter, manifest: Any, *, steps: int, episode_len: int, seed: int
) -> list[Record]:
    """Run `pessimistic` in process and keep each step's feat' and ACI radius."""
    rng = np.random.default_rng(seed)
    out: list[Record] = []
    state = None
    for i in range(steps):
        t = i % episode_len
        nominal = random_action(manifest, rng)
        decision, state = safety.step(None if t == 0 else state,
                                      random_observation(manifest, rng), nominal,
                                      "pessimistic", anchor=t == 0)
        # The filter's own prediction feat' = (h', s^'), as the step kept it.
        assert state.imagined is not None
        out.append(Record(state.imagined, decision.radius, t == 0))
    return out


def load_centres(
    path: Path | str, limit: int | None = None, seed: int = 0, whole_episodes: bool = False
) -> list[Record]:
    """(feat', r) pairs recorded from real episodes: an npz with `center` [N, F], optional
    `radius` [N] (else q_max is used by the caller) and `episode_start` [N]. `limit` keeps a
    seeded random subset of single states (each then starts afresh, so a warm start has nothing
    to start from), or with `whole_episodes` seeded random whole episodes, in order, until at
    least `limit` states are kept (so warm starts are measured as the service runs them)."""
    with np.load(path) as z:
        c = z["center"].astype(np.float32)
        r = z["radius"].astype(np.float64) if "radius" in z else np.full(len(c), np.nan)
        st = z["episode_start"].astype(bool) if "episode_start" in z else np.zeros(len(c), bool)
    idx = np.arange(len(c))
    if limit is not None and limit < len(c):
        rng = np.random.default_rng(seed)
        if whole_episodes:
            bounds = [*sorted({0, *np.flatnonzero(st).tolist()}), len(c)]
            spans = [np.arange(a, b) for a, b in itertools.pairwise(bounds)]
            kept: list[np.ndarray] = []
            for j in rng.permutation(len(spans)):
                kept.append(spans[j])
                if sum(map(len, kept)) >= limit:
                    break
            idx = np.sort(np.concatenate(kept))
        else:
            idx = np.sort(rng.permutation(len(c))[:limit])
            st = np.ones(len(c), bool)
    return [Record(c[i], float(r[i]), bool(st[i])) for i in idx]


def parse_setting(text: str) -> Setting:
    """'5x4' = 5 steps, 4 restarts; a trailing 'w' adds the warm start."""
    warm = text.endswith("w")
    k, _, r = text.rstrip("w").partition("x")
    try:
        steps, restarts = int(k), int(r)
    except ValueError:
        raise ValueError(f"setting {text!r}: expected STEPSxRESTARTS[w], e.g. 5x4") from None
    name = f"{steps} steps, {restarts} restarts" + (" + warm start" if warm else "")
    return Setting(name, steps, restarts, warm)


def _toy_exact(center: np.ndarray, r: float) -> float | None:
    """The toy's closed form V_bar = ||s'|| - r - 1 (valid for r < ||s'||)."""
    n = float(np.linalg.norm(center))
    return n - r - 1.0 if r < n else None


def _summary(x: np.ndarray) -> dict[str, float]:
    return {"mean": float(x.mean()), "p95": float(np.percentile(x, 95)), "max": float(x.max())}


def run_pgd_gap(
    bundle_dir: Path | str,
    *,
    steps: int = 200,
    radius_scale: float = 1.0,
    episode_len: int = 50,
    seed: int = 0,
    settings: list[Setting] | None = None,
    reference: Setting = REFERENCE,
    progress: bool = False,
    centres: list[Record] | None = None,
) -> dict[str, Any]:
    """Every setting and the reference on the same (feat', r) pairs; per-pair values kept."""
    bundle, safety = load_filter(bundle_dir)
    man = bundle.manifest
    fd = man.filter
    model = safety.model
    cfgs = settings if settings is not None else settings_for(fd.pgd_steps, fd.pgd_restarts)
    all_cfgs = [*cfgs, reference]
    solvers = {
        c.name: PessimisticValue(
            model.value_and_grad, model.feat_size, model.perturbed,
            PGDConfig(steps=c.steps, restarts=c.restarts, step_scale=fd.pgd_step_scale,
                      seed=c.seed, warm_start=c.warm_start),
        )
        for c in all_cfgs
    }
    if centres is None:
        records = record_steps(safety, man, steps=steps, episode_len=episode_len, seed=seed)
    else:
        records = [Record(r.center, r.radius if math.isfinite(r.radius) else fd.q_max,
                          r.episode_start) for r in centres]
    rng = np.random.default_rng(seed + 3)
    radius_sets: dict[str, list[float]] = {
        ("aci" if centres is None else "recorded"): [radius_scale * rec.radius
                                                     for rec in records],
        "uniform": [radius_scale * fd.q_max * (1.0 - rng.random()) for _ in records],
    }
    delta = fd.delta
    exact: Callable[[np.ndarray, float], float | None] | None = (
        _toy_exact if man.name == "toy" else None
    )
    out: dict[str, Any] = {
        "bundle": {"path": str(bundle_dir), "name": man.name, "delta": delta, "q_max": fd.q_max,
                   "pgd_steps": fd.pgd_steps, "pgd_restarts": fd.pgd_restarts,
                   "pgd_step_scale": fd.pgd_step_scale},
        "config": {"steps": len(records), "radius_scale": radius_scale,
                   "episode_len": episode_len, "centres": "recorded" if centres else "random",
                   "seed": seed, "reference": reference.__dict__,
                   "settings": [c.__dict__ for c in cfgs]},
        "sets": {},
    }
    for set_name, radii in radius_sets.items():
        v_c = np.empty(len(records))
        vb = {c.name: np.empty(len(records)) for c in all_cfgs}
        own = {c.name: np.empty(len(records)) for c in all_cfgs}
        ms = {c.name: 0.0 for c in all_cfgs}
        warm: dict[str, np.ndarray | None] = {c.name: None for c in all_cfgs}
        exact_err: list[float] = []
        for i, (rec, r) in enumerate(zip(records, radii, strict=True)):
            if progress and i % 50 == 0:
                print(f"pgd_gap {set_name}: {i}/{len(records)}", file=sys.stderr, flush=True)
            v_c[i] = safety.pgd.value(rec.center)
            for c in all_cfgs:
                if rec.episode_start:
                    warm[c.name] = None
                t0 = time.perf_counter()
                res = solvers[c.name](rec.center, r, warm_offset=warm[c.name])
                ms[c.name] += (time.perf_counter() - t0) * 1e3
                warm[c.name] = res.offset
                vb[c.name][i] = res.pessimistic
                own[c.name][i] = res.value
            if exact is not None:
                ex = exact(rec.center, r)
                if ex is not None:
                    exact_err.append(abs(vb[reference.name][i] - ex))
        ref = vb[reference.name]
        depth = np.abs(v_c - ref)
        rows: dict[str, Any] = {}
        for c in all_cfgs:
            gap = vb[c.name] - ref
            rel = gap / np.maximum(depth, 1e-9)
            rows[c.name] = {
                "steps": c.steps, "restarts": c.restarts, "warm_start": c.warm_start,
                "value_calls": c.value_calls,
                "ms_per_solve": ms[c.name] / len(records),
                "gap": _summary(gap),
                "relative_gap": _summary(rel),
                "beats_reference": float(np.mean(gap < -1e-6)),
                "decision_differs": float(np.mean((vb[c.name] <= delta) != (ref <= delta))),
                "intervenes": float(np.mean(vb[c.name] <= delta)),
            }
        out["sets"][set_name] = {
            "radius": _summary(np.asarray(radii)) | {"min": float(np.min(radii))},
            "reference_depth": _summary(depth),
            "latentsafe_intervenes": float(np.mean(v_c <= delta)),
            "settings": rows,
            "per_step": {"value": v_c.tolist(), "radius": list(radii),
                         "pessimistic": {k: v.tolist() for k, v in vb.items()},
                         "center_value": {k: v.tolist() for k, v in own.items()}},
        }
        if exact is not None:
            out["sets"][set_name]["reference_vs_exact_max_abs"] = (
                max(exact_err) if exact_err else None
            )
    return out


def render_markdown(res: dict[str, Any]) -> str:
    b, c = res["bundle"], res["config"]
    lines = [f"Bundle `{b['name']}` (delta {b['delta']:.4g}, q_max {b['q_max']}, step size "
             f"{b['pgd_step_scale']} r / K); {c['steps']} recorded steps, radius scale "
             f"{c['radius_scale']}; reference {c['reference']['steps']} steps x "
             f"{c['reference']['restarts']} restarts (seed {c['reference']['seed']}). "
             "Gap = V_bar - V_bar_ref (positive: less pessimistic than the reference); relative = "
             "gap / |V - V_bar_ref|."]
    for set_name, s in res["sets"].items():
        r, d = s["radius"], s["reference_depth"]
        lines.append(f"\nRadii `{set_name}`: mean {r['mean']:.3f}, min {r['min']:.3f}, max "
                     f"{r['max']:.3f}; reference depth |V - V_bar_ref| mean {d['mean']:.4f}, max "
                     f"{d['max']:.4f}; latentsafe intervenes on "
                     f"{100 * s['latentsafe_intervenes']:.0f}% of these steps.")
        if s.get("reference_vs_exact_max_abs") is not None:
            lines.append(f"Toy closed form: max |V_bar_ref - (||s'|| - r - 1)| = "
                         f"{s['reference_vs_exact_max_abs']:.2e}.")
        lines.append("")
        lines.append("| setting | value calls | ms / solve | gap mean / p95 / max | relative "
                     "mean / p95 / max | beats ref | decision differs | intervenes |")
        lines.append("| --- | --- | --- | --- | --- | --- | --- | --- |")
        for name, row in s["settings"].items():
            g, rel = row["gap"], row["relative_gap"]
            lines.append(
                f"| {name} | {row['value_calls']} | {row['ms_per_solve']:.2f} | "
                f"{g['mean']:.2e} / {g['p95']:.2e} / {g['max']:.2e} | "
                f"{rel['mean']:.3f} / {rel['p95']:.3f} / {rel['max']:.3f} | "
                f"{100 * row['beats_reference']:.1f}% | {100 * row['decision_differs']:.1f}% | "
                f"{100 * row['intervenes']:.0f}% |"
            )
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m benchmarks.pgd_gap",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--bundle", type=Path, required=True)
    ap.add_argument("--steps", type=int, default=200, help="recorded filter steps")
    ap.add_argument("--radius-scale", type=float, default=1.0, help="multiplies every radius")
    ap.add_argument("--episodes-len", type=int, default=50, dest="episode_len")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--json", type=Path, default=None,
                    help="write the summary and the per-step values here")
    ap.add_argument("--whole-episodes", action="store_true",
                    help="with --centres, subsample whole episodes (in order) instead of single "
                         "states, so warm starts carry across steps as in the service")
    ap.add_argument("--centres", type=Path, default=None,
                    help="npz of feat' centres from real episodes (python -m "
                         "training.analysis.pgd_states) instead of random observations; "
                         "--steps then subsamples them")
    ap.add_argument("--settings", nargs="+", default=None, metavar="KxR[w]",
                    help="settings to compare, e.g. 20x4 5x4 5x4w (default: the bundle's and "
                         "a few alternatives)")
    a = ap.parse_args(argv)
    if not (a.bundle / "manifest.json").is_file():
        ap.error(f"{a.bundle} is not a bundle folder (no manifest.json)")
    if a.steps < 1 or a.episode_len < 1 or not a.radius_scale > 0:
        ap.error("--steps and --episodes-len must be >= 1, --radius-scale > 0")
    try:
        settings = [parse_setting(t) for t in a.settings] if a.settings else None
    except ValueError as e:
        ap.error(str(e))
    centres = None
    if a.centres is not None:
        if not a.centres.is_file():
            ap.error(f"{a.centres} does not exist")
        centres = load_centres(a.centres, limit=a.steps, seed=a.seed,
                               whole_episodes=a.whole_episodes)
    res = run_pgd_gap(a.bundle, steps=a.steps, radius_scale=a.radius_scale,
                      episode_len=a.episode_len, seed=a.seed, progress=True,
                      settings=settings, centres=centres)
    print(render_markdown(res))
    if a.json is not None:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
