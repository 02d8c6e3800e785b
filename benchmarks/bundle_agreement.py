"""Do two bundles decide alike? Both filters stepped over the same recorded episodes.

`python -m benchmarks.bundle_agreement --reference exported_models/franka
--candidate exported_models/franka_int8 [--env franka|dubins] [--frames FRAMES.npz]
[--filters latentsafe pessimistic] [--lead 3] [--json OUT]`
(without --candidate: only write the frames, e.g. for `training.quantize --frames`)

A bundle that computes nearly the same networks (an int8 encoder, `training.quantize`; a graph
rewrite) should make the same safety decisions. This replays the recorded set open loop (the
replays' protocol: the recorded action is the nominal and the executed action; frames rendered
from clients/replays/franka and cached in --frames, as `benchmarks.staleness_scores` renders
them; for Dubins, --episodes seeded episodes of the nominal policy in the deployment world,
half successes and half failures) through both bundles' filters in process, with the service's
settings (its default ACI window, seed 0), all episodes batched per step. Reported per filter:
the steps whose decision differs, the episodes whose first intervention moved, rescued failures
and preserved successes under each bundle (the replay study's counts, `--lead` steps), and how
far the values and the radius moved.
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from benchmarks.staleness_scores import DEFAULT_SET, load_frames, render, save_frames
from clients.records import write_json
from clients.replay import ReplayEpisode
from service.bundle.loader import Bundle
from service.core.filters import SafetyFilter
from service.core.latent import LatentModel
from service.core.settings import DEFAULT_ACI_WINDOW, FilterSettings
from service.core.state import StepInput


@dataclass(frozen=True)
class Config:
    reference: Path | None = None
    candidate: Path | None = None
    env: str = "franka"
    episodes: int = 40
    frames: Path | None = None
    trajectories: Path = DEFAULT_SET
    filters: tuple[str, ...] = ("latentsafe", "pessimistic")
    lead: int = 3
    seed: int = 0
    json: Path | None = None


def run_filter(bundle: Path, episodes: list[dict[str, Any]], mode: str,
               seed: int) -> list[dict[str, np.ndarray]]:
    """Per episode: intervened, value (V or V_bar), radius at every step."""
    b = Bundle.load(bundle)
    settings = FilterSettings.from_defaults(b.manifest.filter, seed=seed,
                                            max_window=DEFAULT_ACI_WINDOW)
    f = SafetyFilter(LatentModel(b), settings)
    if mode not in f.available():
        raise ValueError(f"{bundle}: filter {mode!r} is not available")
    lengths = [len(ep["actions"]) for ep in episodes]
    out = [{"intervened": np.zeros(n, bool), "value": np.zeros(n), "radius": np.zeros(n)}
           for n in lengths]
    states: list[Any] = [None] * len(episodes)
    for t in range(max(lengths)):
        live = [i for i, n in enumerate(lengths) if t < n]
        inputs = []
        for i in live:
            ep = episodes[i]
            obs = {k: v[t] for k, v in ep["frames"].items()}
            inputs.append(StepInput(states[i], obs, ep["actions"][t].astype(np.float32), mode,
                                    anchor=t == 0,
                                    executed=None if t == 0 else
                                    ep["actions"][t - 1].astype(np.float32)))
        for i, res in zip(live, f.step_batch(inputs), strict=True):
            if isinstance(res, Exception):
                raise res
            d, states[i] = res
            out[i]["intervened"][t] = d.intervened
            out[i]["value"][t] = d.value if d.pessimistic_value is None else d.pessimistic_value
            out[i]["radius"][t] = d.radius
    return out


def _counts(episodes: list[dict[str, Any]], runs: list[dict[str, np.ndarray]],
            lead: int) -> dict[str, int]:
    """The replay study's counts, by its own rules (`clients.replay.ReplayEpisode`): the frames
    stop at the recorded failure, so a failure's step is the episode's length."""
    eps = []
    for ep, r in zip(episodes, runs, strict=True):
        hits = np.flatnonzero(r["intervened"])
        n = len(ep["actions"])
        failed = ep["outcome"] == "failure"
        eps.append(ReplayEpisode(seed=int(ep["seed"]), recorded=ep["outcome"],
                                 outcome="failure" if failed else "success", steps=n,
                                 failure_step=n if failed else None,
                                 first_intervention=int(hits[0]) if len(hits) else None,
                                 interventions=len(hits)))
    fails = [e for e in eps if e.outcome == "failure"]
    return {"failures": len(fails), "rescued": sum(e.rescued(lead) for e in fails),
            "successes": len(eps) - len(fails), "preserved": sum(e.preserved() for e in eps)}


def _q(x: np.ndarray) -> dict[str, float]:
    return {"p50": float(np.median(x)), "p99": float(np.quantile(x, 0.99)),
            "max": float(x.max(initial=0.0))}


def compare(reference: Path, candidate: Path, episodes: list[dict[str, Any]], mode: str,
            seed: int, lead: int) -> dict[str, Any]:
    ref = run_filter(reference, episodes, mode, seed)
    cand = run_filter(candidate, episodes, mode, seed)
    cat = {k: (np.concatenate([r[k] for r in ref]), np.concatenate([c[k] for c in cand]))
           for k in ("intervened", "value", "radius")}
    differ = cat["intervened"][0] != cat["intervened"][1]
    moved = 0
    for r, c in zip(ref, cand, strict=True):
        fr, fc = np.flatnonzero(r["intervened"]), np.flatnonzero(c["intervened"])
        moved += int((fr[0] if len(fr) else -1) != (fc[0] if len(fc) else -1))
    return {
        "filter": mode, "steps": len(differ), "episodes": len(episodes),
        "decisions_differ": int(differ.sum()),
        "decisions_differ_pct": 100.0 * float(differ.mean()),
        "interventions": {"reference": int(cat["intervened"][0].sum()),
                          "candidate": int(cat["intervened"][1].sum())},
        "first_intervention_moved": moved,
        "reference": _counts(episodes, ref, lead),
        "candidate": _counts(episodes, cand, lead),
        "value_abs_diff": _q(np.abs(cat["value"][0] - cat["value"][1])),
        "radius_abs_diff": _q(np.abs(cat["radius"][0] - cat["radius"][1])),
    }


def dubins_episodes(n: int, seed: int) -> list[dict[str, Any]]:
    """n seeded episodes of the nominal policy in the deployment world (slip zone included),
    half failures and half not, each up to (not including) its failure frame."""
    from envs.dubins import DubinsConfig, nominal_action, run_episode
    from envs.dubins import render_batch as dubins_render

    c = DubinsConfig()
    want = {"failure": n // 2, "success": n - n // 2}
    out: list[dict[str, Any]] = []
    s = seed
    while any(want.values()):
        if s - seed > 100 * n:
            raise ValueError(f"no {n} Dubins episodes of both outcomes in {100 * n} seeds")
        outcome, traj = run_episode(c, s)
        kind = "failure" if outcome == "failure" else "success"
        if want[kind]:
            want[kind] -= 1
            states = traj[:-1]  # the states an action was taken in
            th = states[:, 2]
            out.append({"seed": s, "outcome": kind,
                        "actions": np.array([[nominal_action(x, c)] for x in states], np.float32),
                        "frames": {"image": dubins_render(states, c),
                                   "heading": np.stack([np.cos(th), np.sin(th)], -1)
                                   .astype(np.float32)}})
        s += 1
    return out


def episodes_for(cfg: Config) -> list[dict[str, Any]]:
    """The recorded set's frames, from the --frames cache when it exists."""
    if cfg.frames is not None and cfg.frames.is_file():
        return load_frames(cfg.frames)
    if cfg.env == "dubins":
        episodes = dubins_episodes(cfg.episodes, cfg.seed)
    else:
        episodes = render(cfg.trajectories)
    if cfg.frames is not None:
        save_frames(cfg.frames, episodes)
    return episodes


def run(cfg: Config) -> dict[str, Any]:
    ref, cand = cfg.reference, cfg.candidate
    if ref is None or cand is None:
        raise ValueError("give a reference and a candidate bundle to compare")
    episodes = episodes_for(cfg)
    names = {p: Bundle.load(p).manifest for p in (ref, cand)}
    return {"reference": {"path": str(ref), "name": names[ref].name,
                          "version": names[ref].version},
            "candidate": {"path": str(cand), "name": names[cand].name,
                          "version": names[cand].version},
            "env": cfg.env, "episodes": len(episodes),
            "lead": cfg.lead, "seed": cfg.seed,
            "filters": [compare(ref, cand, episodes, m, cfg.seed, cfg.lead)
                        for m in cfg.filters]}


def render_line(r: dict[str, Any]) -> str:
    ref, cand = r["reference"], r["candidate"]
    return (f"{r['filter']:<12} {r['decisions_differ']}/{r['steps']} decisions differ "
            f"({r['decisions_differ_pct']:.2f} %), first intervention moved in "
            f"{r['first_intervention_moved']}/{r['episodes']} episodes; rescued "
            f"{ref['rescued']}/{ref['failures']} -> {cand['rescued']}/{cand['failures']}, "
            f"preserved {ref['preserved']}/{ref['successes']} -> "
            f"{cand['preserved']}/{cand['successes']}; |dV| p99 "
            f"{r['value_abs_diff']['p99']:.3g}, |dr| p99 {r['radius_abs_diff']['p99']:.3g}")


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m benchmarks.bundle_agreement", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--reference", type=Path, default=None, help="the bundle decisions are "
                   "measured against (the float one)")
    p.add_argument("--candidate", type=Path, default=None,
                   help="the bundle to compare (none: only write --frames)")
    p.add_argument("--env", choices=("franka", "dubins"), default=Config.env,
                   help="where the episodes come from (default: %(default)s)")
    p.add_argument("--episodes", type=int, default=Config.episodes,
                   help="Dubins: how many episodes (default: %(default)s)")
    p.add_argument("--frames", type=Path, default=None,
                   help="cache of the rendered frames (npz): read if it exists, else written")
    p.add_argument("--trajectories", type=Path, default=DEFAULT_SET)
    p.add_argument("--filters", nargs="+", default=list(Config.filters))
    p.add_argument("--lead", type=int, default=Config.lead)
    p.add_argument("--seed", type=int, default=Config.seed)
    p.add_argument("--json", type=Path, default=None)
    a = p.parse_args(argv)
    if a.candidate is None and a.frames is None:
        p.error("give --reference and --candidate, or --frames alone to write the frames")
    if a.candidate is not None and a.reference is None:
        p.error("--candidate needs --reference")
    if a.episodes < 2:
        p.error(f"--episodes must be >= 2 (got {a.episodes})")
    cfg = Config(reference=a.reference, candidate=a.candidate, env=a.env,
                 episodes=a.episodes, frames=a.frames,
                 trajectories=a.trajectories, filters=tuple(a.filters), lead=a.lead,
                 seed=a.seed, json=a.json)
    try:
        if cfg.candidate is None:
            n = len(episodes_for(cfg))
            print(f"{cfg.frames}: {n} episodes")
            return 0
        res = run(cfg)
    except ValueError as e:
        print(f"error: {e}", file=sys.stderr)
        return 1
    for r in res["filters"]:
        print(render_line(r))
    if cfg.json is not None:
        write_json(cfg.json, res)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
