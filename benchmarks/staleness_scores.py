r"""Which error score sees undeclared stale observations: the one-step e_t against k-step errors.

`python -m benchmarks.staleness_scores --bundle exported_models/franka [--lags 2 4 10]
[--ks 2 4 8] [--window 4] [--frames runs/stale/frames.npz] [--json OUT]`

Fed o_{t-L} without being told, the filter's belief lags the arm by L steps of motion; the
one-step error e_t (the posterior at t against the prior from the posterior at t - 1) sees that
lag only where the command changed between a_{t-1-L} and a_{t-1}. A k-step error compares the
posterior at t with the prior rolled open loop k steps from the posterior at t - k through the
executed actions, so it accumulates k steps of the lag. This renders the recorded replay set
(clients/replays/franka, the frames the replays send; cached in --frames), runs the bundle's
networks (service.core.latent, no service process) along each episode fresh (L = 0) and at each lag,
and reports per score the AUROC of stale against fresh on the same transitions (every score on
the steps t >= max k, so each sees the same ones), plus a window score (the mean of the last
--window one-step errors).

ACI's coverage bound holds for any score sequence, so any of these could feed it; the radius
would then be in that score's units and q_max would need its own calibration (not done here).
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from service.bundle.loader import Bundle
from service.core.latent import LatentModel

DEFAULT_SET = Path(__file__).resolve().parents[1] / "clients" / "replays" / "franka"


@dataclass(frozen=True)
class Config:
    bundle: Path = Path("exported_models/franka")
    trajectories: Path = DEFAULT_SET
    lags: tuple[int, ...] = (2, 4, 10)
    ks: tuple[int, ...] = (2, 4, 8)
    window: int = 4
    frames: Path | None = None
    json: Path | None = None


def render(folder: Path) -> list[dict[str, Any]]:
    """Every recorded episode's frames (the flat observation the replays send) and actions, up
    to the recorded failure (ManiSkill, CPU rendering: the slow part, so cache it)."""
    import h5py
    from mani_skill.trajectory import utils as tu
    from mani_skill.trajectory.dataset import load_h5_data
    from mani_skill.utils import common

    from envs.globe_shelf import flat_observation, make_env

    doc = json.loads((folder / "trajectories.json").read_text())
    kw = dict(doc["env_info"].get("env_kwargs") or {})
    dt = float(kw.pop("control_dt", 0.1))
    kw.pop("obs_mode", None)
    env = make_env(control_dt=dt, obs_mode="rgb", max_episode_steps=10_000, **kw)
    base = env.unwrapped
    out = []
    try:
        with h5py.File(folder / "trajectories.h5", "r") as f:
            for ep in doc["episodes"]:
                g = f[f"traj_{ep['episode_id']}"]
                states = tu.dict_to_list_of_dicts(load_h5_data(g["env_states"]))
                actions = np.asarray(g["actions"][:], dtype=np.float32)
                env.reset(seed=int(ep["reset_kwargs"]["seed"]))
                frames: list[dict[str, np.ndarray]] = []
                for t in range(len(actions)):
                    base.set_state_dict(common.batch(states[t]))
                    if bool(base.evaluate()["fail"][0]):
                        break
                    frames.append(flat_observation(base.get_obs()))
                n = len(frames)
                out.append({"seed": int(ep["reset_kwargs"]["seed"]), "outcome": ep["outcome"],
                            "actions": actions[:n],
                            "frames": {k: np.stack([fr[k] for fr in frames]) for k in frames[0]}})
    finally:
        env.close()
    return out


def save_frames(path: Path, episodes: list[dict[str, Any]]) -> None:
    arrays: dict[str, np.ndarray] = {}
    for i, ep in enumerate(episodes):
        arrays[f"{i}/actions"] = ep["actions"]
        arrays[f"{i}/meta"] = np.array([ep["seed"], ep["outcome"] == "failure"])
        for k, v in ep["frames"].items():
            arrays[f"{i}/frame/{k}"] = v
    path.parent.mkdir(parents=True, exist_ok=True)
    np.savez_compressed(path, **arrays)


def load_frames(path: Path) -> list[dict[str, Any]]:
    z = np.load(path)
    n = 1 + max(int(k.split("/")[0]) for k in z.files)
    out = []
    for i in range(n):
        meta = z[f"{i}/meta"]
        frames = {k.split("/", 2)[2]: z[k] for k in z.files if k.startswith(f"{i}/frame/")}
        out.append({"seed": int(meta[0]), "outcome": "failure" if meta[1] else "success",
                    "actions": z[f"{i}/actions"], "frames": frames})
    return out


def filtered(m: LatentModel, embed: np.ndarray, actions: np.ndarray,
             lag: int) -> tuple[np.ndarray, np.ndarray]:
    """The undeclared filter's (h_t, s_t) along one episode fed o_{max(t - lag, 0)}."""
    seen = embed[np.maximum(np.arange(len(embed)) - lag, 0)]
    h = m.initial(1)
    s = m.posterior(h, seen[:1])
    hs, ss = [h[0]], [s[0]]
    for t in range(1, len(embed)):
        h, _ = m.dynamics(h, s, actions[t - 1][None])
        s = m.posterior(h, seen[t:t + 1])
        hs.append(h[0])
        ss.append(s[0])
    return np.stack(hs), np.stack(ss)


def belief_gaps(m: LatentModel, embed: np.ndarray, actions: np.ndarray, lag: int
                ) -> tuple[np.ndarray, np.ndarray]:
    """Per step t >= lag, the distance on the perturbed coordinates from the belief fresh
    observations give to the belief fed o_{t-lag}: undeclared (the stale posterior) and declared
    (with a constant age the service's posterior at t - lag is the fresh one, rolled open loop
    through a_{t-lag} .. a_{t-1})."""
    p = m.perturbed
    H0, S0 = filtered(m, embed, actions, 0)
    _, SL = filtered(m, embed, actions, lag)
    t = np.arange(lag, len(embed))
    hk, sk = H0[t - lag], S0[t - lag]
    for j in range(lag):
        hk, sk = m.dynamics(hk, sk, actions[t - lag + j])
    fresh = m.feat(H0[t], S0[t])[:, p]
    undeclared = np.linalg.norm(m.feat(H0[t], SL[t])[:, p] - fresh, axis=1)
    declared = np.linalg.norm(m.feat(hk, sk)[:, p] - fresh, axis=1)
    return undeclared, declared


def scores(m: LatentModel, embed: np.ndarray, actions: np.ndarray, lag: int,
           ks: Sequence[int], window: int) -> dict[str, np.ndarray]:
    """Scores at steps 1..T-1 of one episode fed o_{max(t - lag, 0)} (undeclared)."""
    T = len(embed)
    seen = embed[np.maximum(np.arange(T) - lag, 0)]
    c = m.compared
    h = m.initial(1)
    s = m.posterior(h, seen[:1])
    hs, ss = [h[0]], [s[0]]
    e1 = np.zeros(T)
    for t in range(1, T):
        h, prior = m.dynamics(h, s, actions[t - 1][None])
        s = m.posterior(h, seen[t:t + 1])
        e1[t] = float(np.linalg.norm(m.feat(h, s)[0, c] - m.feat(h, prior)[0, c]))
        hs.append(h[0])
        ss.append(s[0])
    H, S = np.stack(hs), np.stack(ss)
    out = {"one-step e_t": e1}
    for k in ks:
        ek = np.full(T, np.nan)
        if k < T:
            t = np.arange(k, T)
            hk, sk = H[t - k], S[t - k]
            for j in range(k):
                hk, sk = m.dynamics(hk, sk, actions[t - k + j])
            ek[k:] = np.linalg.norm(m.feat(H[t], S[t])[:, c] - m.feat(H[t], sk)[:, c], axis=1)
        out[f"{k}-step"] = ek
    w = np.full(T, np.nan)
    cs = np.concatenate([[0.0], np.cumsum(e1[1:])])
    for t in range(window, T):
        w[t] = (cs[t] - cs[t - window]) / window
    out[f"window mean of {window}"] = w
    return out


def auroc(neg: np.ndarray, pos: np.ndarray) -> float:
    """P(a positive scores above a negative), ties half (the Mann-Whitney statistic)."""
    x = np.concatenate([neg, pos])
    order = np.argsort(x, kind="mergesort")
    ranks = np.empty(len(x))
    sx = x[order]
    i = 0
    while i < len(x):  # average ranks over ties
        j = i
        while j + 1 < len(x) and sx[j + 1] == sx[i]:
            j += 1
        ranks[order[i:j + 1]] = (i + j) / 2 + 1
        i = j + 1
    rp = ranks[len(neg):].sum()
    return float((rp - len(pos) * (len(pos) + 1) / 2) / (len(pos) * len(neg)))


def run(cfg: Config) -> dict[str, Any]:
    if cfg.frames is not None and cfg.frames.is_file():
        episodes = load_frames(cfg.frames)
    else:
        episodes = render(cfg.trajectories)
        if cfg.frames is not None:
            save_frames(cfg.frames, episodes)
    m = LatentModel(Bundle.load(cfg.bundle))
    start = max(max(cfg.ks), cfg.window)
    per_lag: dict[int, dict[str, list[np.ndarray]]] = {}
    gaps: dict[int, tuple[list[np.ndarray], list[np.ndarray]]] = {L: ([], []) for L in cfg.lags}
    for ep in episodes:
        emb = m.embed(ep["frames"])
        for lag in cfg.lags:
            u, d = belief_gaps(m, emb, ep["actions"], lag)
            gaps[lag][0].append(u)
            gaps[lag][1].append(d)
        for lag in (0, *cfg.lags):
            sc = scores(m, emb, ep["actions"], lag, cfg.ks, cfg.window)
            for name, v in sc.items():
                per_lag.setdefault(lag, {}).setdefault(name, []).append(v[start:])
    fresh = {k: np.concatenate(v) for k, v in per_lag[0].items()}
    rows = []
    for lag in cfg.lags:
        stale = {k: np.concatenate(v) for k, v in per_lag[lag].items()}
        for name in fresh:
            rows.append({"staleness": lag, "score": name, "transitions": len(fresh[name]),
                         "mean_fresh": float(fresh[name].mean()),
                         "mean_stale": float(stale[name].mean()),
                         "auroc": auroc(fresh[name], stale[name])})
    q_max = m.bundle.manifest.filter.q_max
    gap_rows = []
    for lag, (u, d) in gaps.items():
        uu, dd = np.concatenate(u), np.concatenate(d)
        gap_rows.append({"staleness": lag, "steps": len(uu),
                         "undeclared_p50": float(np.median(uu)),
                         "declared_p50": float(np.median(dd)),
                         "undeclared_p90": float(np.quantile(uu, 0.9)),
                         "declared_p90": float(np.quantile(dd, 0.9)),
                         "undeclared_within_q_max": float((uu <= q_max).mean()),
                         "declared_within_q_max": float((dd <= q_max).mean())})
    return {"bundle": str(cfg.bundle), "episodes": len(episodes), "from_step": start,
            "q_max": q_max, "rows": rows, "belief_gap": gap_rows}


def main(argv: Sequence[str] | None = None) -> int:
    d = Config()
    p = argparse.ArgumentParser(prog="python -m benchmarks.staleness_scores", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--bundle", type=Path, default=d.bundle)
    p.add_argument("--trajectories", type=Path, default=d.trajectories)
    p.add_argument("--lags", type=int, nargs="+", default=list(d.lags))
    p.add_argument("--ks", type=int, nargs="+", default=list(d.ks))
    p.add_argument("--window", type=int, default=d.window)
    p.add_argument("--frames", type=Path, default=None,
                   help="cache of the rendered frames (npz): read if it exists, else written")
    p.add_argument("--json", type=Path, default=None)
    a = p.parse_args(argv)
    if any(x < 1 for x in [*a.lags, *a.ks, a.window]):
        p.error("--lags, --ks and --window must be >= 1")
    cfg = Config(bundle=a.bundle, trajectories=a.trajectories, lags=tuple(a.lags),
                 ks=tuple(a.ks), window=a.window, frames=a.frames, json=a.json)
    res = run(cfg)
    print(f"{res['episodes']} recorded episodes, transitions from step {res['from_step']}")
    print("| staleness | score | transitions | mean fresh / stale | AUROC stale vs fresh |")
    print("| ---: | --- | ---: | --- | ---: |")
    for r in res["rows"]:
        print(f"| {r['staleness']} | {r['score']} | {r['transitions']} | "
              f"{r['mean_fresh']:.3f} / {r['mean_stale']:.3f} | {r['auroc']:.3f} |")
    print(f"\nbelief gap to the fresh belief (perturbed coordinates), against q_max "
          f"{res['q_max']:.3f}")
    print("| staleness | steps | undeclared p50 / p90 | declared p50 / p90 | <= q_max undeclared "
          "/ declared |")
    print("| ---: | ---: | --- | --- | --- |")
    for g in res["belief_gap"]:
        print(f"| {g['staleness']} | {g['steps']} | {g['undeclared_p50']:.2f} / "
              f"{g['undeclared_p90']:.2f} | {g['declared_p50']:.2f} / {g['declared_p90']:.2f} | "
              f"{100 * g['undeclared_within_q_max']:.0f} % / "
              f"{100 * g['declared_within_q_max']:.0f} % |")
    if cfg.json is not None:
        cfg.json.parent.mkdir(parents=True, exist_ok=True)
        cfg.json.write_text(json.dumps(res, indent=2) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
