r"""`python -m clients.replay_recorded`: a served bundle judged on recorded episodes it never saw.

Each episode of the given ManiSkill trajectory files (or LeRobot folders, read as `fit` reads
them, training/recordings.py) is replayed open loop through `POST /step`: the recorded action is
the nominal action and, one step later, the executed one. From the answers' diagnostics come the
figures the quality gate stands on (service/bundle/quality.py defines them once): e_t's AUROC
between the nominal episodes and the `--shift` ones, V's AUROC within `--horizon` steps of a
failure, how often the filter intervenes on never-failing episodes, and the share of failures
with an intervention in the `--horizon` steps before them.

    python -m clients.replay_recorded --bundle exported_models/push_cube \
        --data runs/push_cube/data/test_*.h5 --shift runs/push_cube/data/shift_*.h5 \
        --json docs/results/push_cube_heldout.json

The reader is `fit`'s own (numpy and h5py only, no torch), with the keys the bundle was fitted
on (its manifest's `training.metrics.read`: which cameras, which state arrays), so the frames and
the failure labels are exactly the ones a fit of the same files would see. `--traces OUT.npz`
keeps every step's e_t, V and decision for a closer look.
"""

from __future__ import annotations

import argparse
import json
import sys
import uuid
from dataclasses import asdict, dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from clients.http import HttpClient, ServiceError
from clients.launch import ServiceProcess
from service.bundle.quality import (
    EpisodeTrace,
    error_auroc,
    failures_foreseen,
    safe_intervention_rate,
    value_auroc,
)
from training.recordings import ReadOptions, Recording, concat, read

LEGACY_MANISKILL_STATE = ("obs/agent/qpos",)
"""ManiSkill's default state keys for bundles whose manifest does not name them."""

TARGETS = {"error_auroc": (">=", 0.80), "value_auroc": (">=", 0.80),
           "safe_intervention_rate": ("<=", 0.25), "failures_foreseen": (">=", 0.70)}
"""The held-out targets a fitted bundle is measured against (the gate's thresholds)."""


@dataclass
class HeldOut:
    episodes: int
    failing: int
    shift_episodes: int
    steps: int
    error_auroc: float
    value_auroc: float
    safe_intervention_rate: float
    failures_foreseen: float
    filter: str
    bundle: str

    def verdicts(self) -> dict[str, bool]:
        out = {}
        for k, (op, th) in TARGETS.items():
            v = getattr(self, k)
            out[k] = bool(np.isfinite(v) and (v >= th if op == ">=" else v <= th))
        return out

    def lines(self) -> list[str]:
        ok = self.verdicts()
        head = (f"{self.bundle}, filter {self.filter}: {self.episodes} held-out episodes "
                f"({self.failing} failing), {self.shift_episodes} shifted, {self.steps} steps")
        return [head] + [f"  {'PASS' if ok[k] else 'FAIL'}  {k} = {getattr(self, k):.3f} "
                         f"(target {op} {th})" for k, (op, th) in TARGETS.items()]


def skip_recording(rec: Recording, every: int) -> Recording:
    """The episodes with only every `every`-th frame, each with the action taken there: the
    robot's stream at 1/every of the rate the model was fitted at (a control-rate shift in the
    observations, where a recorded one is not at hand). A frame's label is its own."""
    keep = np.concatenate([np.arange(sl.start, sl.stop, every) for sl in rec.slices()])
    frames = np.array([len(range(sl.start, sl.stop, every)) for sl in rec.slices()])
    return Recording(cameras={k: v[keep] for k, v in rec.cameras.items()}, state=rec.state[keep],
                     action=rec.action[keep], fail=rec.fail[keep], episode_frames=frames,
                     source=f"{rec.source}, every {every}th frame",
                     episode_ids=list(rec.episode_ids), state_keys=rec.state_keys)


def fitted_read_options(manifest: dict[str, Any]) -> ReadOptions:
    """How the bundle's `fit` read its recordings (cameras, state keys, action, failure). A
    bundle without that record was read with the defaults; one that records no state keys was
    fitted when the ManiSkill default was the joint positions alone."""
    read_record = dict((manifest.get("training", {}).get("metrics", {}) or {}).get("read") or {})
    if read_record and not read_record.get("state"):
        read_record["state"] = list(LEGACY_MANISKILL_STATE)
    known = {f for f in ReadOptions.__dataclass_fields__ if f not in ("progress", "privileged",
                                                                       "distance")}
    kw = {k: (tuple(v) if isinstance(v, list) else v) for k, v in read_record.items()
          if k in known}
    return ReadOptions(progress=False, **kw)


def _observation(rec: Recording, k: int) -> dict[str, Any]:
    obs: dict[str, Any] = {name: frames[k] for name, frames in rec.cameras.items()}
    obs["state"] = rec.state[k].astype(np.float32)
    return obs


def replay_episodes(client: HttpClient, rec: Recording, filter_name: str,
                    prefix: str) -> list[EpisodeTrace]:
    """Every episode of `rec` through the service, as a robot replaying its recording would."""
    traces = []
    for i, sl in enumerate(rec.slices()):
        eid = f"{prefix}-{i}-{uuid.uuid4().hex[:6]}"
        T = sl.stop - sl.start
        errors, value = np.full(T, np.nan), np.full(T, np.nan)
        intervened = np.zeros(T, dtype=bool)
        for t in range(T):
            k = sl.start + t
            executed = rec.action[k - 1] if t > 0 else None
            r = client.step(eid, t, _observation(rec, k), rec.action[k],
                            executed_action=executed, filter=filter_name if t == 0 else None)
            d = r["diagnostics"]
            errors[t] = np.nan if d["prediction_error"] is None else d["prediction_error"]
            value[t] = d["value"]
            intervened[t] = r["intervened"]
        client.end(eid)
        traces.append(EpisodeTrace(errors=errors, value=value, intervened=intervened,
                                   fail=rec.fail[sl].astype(bool)))
    return traces


def measure(client: HttpClient, nominal: Recording, shift: Recording, filter_name: str,
            horizon: int, traces_out: Path | None = None) -> HeldOut:
    bundle = client.model()
    traces = replay_episodes(client, nominal, filter_name, "heldout")
    shifted = replay_episodes(client, shift, filter_name, "shift")
    if traces_out is not None:
        save_traces(traces_out, traces, shifted)
    return HeldOut(
        episodes=len(traces), failing=sum(t.first_failure is not None for t in traces),
        shift_episodes=len(shifted), steps=sum(len(t.value) for t in traces + shifted),
        error_auroc=error_auroc(traces, [s.errors for s in shifted]),
        value_auroc=value_auroc(traces, horizon),
        safe_intervention_rate=safe_intervention_rate(traces),
        failures_foreseen=failures_foreseen(traces, horizon), filter=filter_name,
        bundle=f"{bundle['name']} {bundle['version']} ({bundle['quality']['verdict']})")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m clients.replay_recorded",
                                description=__doc__.split("\n\n")[0],
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    where = p.add_mutually_exclusive_group(required=True)
    where.add_argument("--bundle", type=Path, help="start a service on this bundle")
    where.add_argument("--url", help="a running service")
    p.add_argument("--data", type=Path, nargs="+", required=True, metavar="PATH",
                   help="nominal held-out episodes (ManiSkill .h5 or LeRobot folders)")
    shift = p.add_mutually_exclusive_group(required=True)
    shift.add_argument("--shift", type=Path, nargs="+", metavar="PATH",
                       help="episodes recorded under a shift (for e_t's AUROC)")
    shift.add_argument("--skip-frames", type=int, metavar="K",
                       help="instead, the --data episodes with every K-th frame kept")
    p.add_argument("--filter", default="pessimistic")
    p.add_argument("--horizon", type=int, default=10)
    p.add_argument("--allow-weak-bundle", action="store_true",
                   help="start the service on a weak bundle (to measure it)")
    p.add_argument("--state", nargs="+", default=None, metavar="KEY",
                   help="state keys (default: the ones the bundle was fitted on)")
    p.add_argument("--json", type=Path, default=None, help="write the figures here")
    p.add_argument("--traces", type=Path, default=None,
                   help="every step's e_t, V, decision and failure label (.npz)")
    return p


def save_traces(path: Path, nominal: list[EpisodeTrace], shifted: list[EpisodeTrace]) -> None:
    """The replays, flat, with each step's episode and time index."""
    out: dict[str, np.ndarray] = {}
    for name, traces in (("nominal", nominal), ("shift", shifted)):
        if not traces:
            continue
        out[f"{name}_episode"] = np.concatenate([np.full(len(t.value), i)
                                                 for i, t in enumerate(traces)])
        out[f"{name}_t"] = np.concatenate([np.arange(len(t.value)) for t in traces])
        for field_name in ("errors", "value", "intervened", "fail"):
            out[f"{name}_{field_name}"] = np.concatenate([getattr(t, field_name)
                                                          for t in traces])
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **out)


def main(argv: list[str] | None = None) -> int:
    a = build_parser().parse_args(argv)
    opts = ReadOptions(progress=False)
    if a.bundle is not None:
        opts = fitted_read_options(json.loads((a.bundle / "manifest.json").read_text()))
    if a.state:
        opts = replace(opts, state=tuple(a.state))
    nominal = concat([read(p, opts) for p in a.data])
    if a.skip_frames is not None and a.skip_frames < 2:
        raise SystemExit(f"error: --skip-frames must be >= 2, got {a.skip_frames}")
    shift = (concat([read(p, opts) for p in a.shift]) if a.shift
             else skip_recording(nominal, a.skip_frames))
    svc = None
    if a.bundle is not None:
        svc = ServiceProcess(a.bundle, extra_args=["--allow-weak-bundle"]
                             if a.allow_weak_bundle else []).start()
    try:
        with HttpClient(svc.url if svc else a.url, timeout=30.0, packed_arrays=True) as c:
            res = measure(c, nominal, shift, a.filter, a.horizon, a.traces)
    except ServiceError as e:
        print(f"error: the service refused a step: {e}", file=sys.stderr)
        return 1
    finally:
        if svc is not None:
            svc.stop()
    print("\n".join(res.lines()))
    if a.json is not None:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps({**asdict(res), "targets": TARGETS,
                                      "pass": res.verdicts()}, indent=2) + "\n")
    return 0 if all(res.verdicts().values()) else 3


if __name__ == "__main__":
    raise SystemExit(main())
