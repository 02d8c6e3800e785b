"""`python -m training.replay_set`: the committed set of recorded Franka episodes for replays.

Records nominal-policy GlobeShelf episodes (training/franka_data.py, its `calib` split: the pure
nominal policy) under their own seeds, then keeps the first N successes and N failures as a
ManiSkill trajectory file (h5 + json) of environment states and actions only: no observations,
since clients.replay re-renders every frame from the states, so the committed file stays small.

    python -m training.replay_set --episodes 60 --per-outcome 20 --out clients/replays/franka
"""

from __future__ import annotations

import argparse
import json
import sys
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from training.franka_data import CollectConfig, collect

REPLAY_SEED = 200_000
"""Seed base of the source episodes (calib split: seeds REPLAY_SEED + 1_000_000 + i), apart from
every training, calibration and test seed."""
KEEP = ("actions", "success", "fail", "terminated", "truncated")


@dataclass(frozen=True)
class ReplaySetConfig:
    source: Path = Path("runs/franka/replay_source")
    out: Path = Path("clients/replays/franka")
    episodes: int = 60
    per_outcome: int = 20
    seed: int = REPLAY_SEED
    workers: int = 2
    progress: bool = True


def _copy(src: Any, dst: Any) -> None:
    import h5py

    for k, v in src.items():
        if isinstance(v, h5py.Dataset):
            dst.create_dataset(k, data=v[:], compression="gzip", compression_opts=6)
        else:
            _copy(v, dst.create_group(k))


def build(cfg: ReplaySetConfig) -> dict[str, Any]:
    import h5py

    collect(CollectConfig(out=cfg.source, train=0, calib=cfg.episodes, seed=cfg.seed,
                          workers=cfg.workers, progress=cfg.progress))
    picked: dict[str, list[tuple[Path, int, dict[str, Any], dict[str, Any]]]] = {
        "success": [], "failure": []}
    for meta_path in sorted((cfg.source / "calib").glob("shard_*.meta.json")):
        stem = meta_path.name.removesuffix(".meta.json")
        meta = json.loads(meta_path.read_text())
        info = json.loads((meta_path.parent / f"{stem}.json").read_text())
        for k, (m, e) in enumerate(zip(meta["episodes"], info["episodes"], strict=True)):
            want = picked.get(m["outcome"])
            if want is not None and len(want) < cfg.per_outcome:
                want.append((meta_path.parent / f"{stem}.h5", k, m, e | {"env_info":
                                                                          info["env_info"]}))
    short = {o: len(v) for o, v in picked.items() if len(v) < cfg.per_outcome}
    if short:
        raise RuntimeError(f"only {short} of {cfg.per_outcome} per outcome in {cfg.episodes} "
                           "episodes: collect more (--episodes)")
    cfg.out.mkdir(parents=True, exist_ok=True)
    episodes, env_info = [], None
    with h5py.File(cfg.out / "trajectories.h5", "w") as dst:
        n = 0
        for outcome in ("failure", "success"):
            for h5, k, m, e in picked[outcome]:
                env_info = e.pop("env_info")
                with h5py.File(h5, "r") as src:
                    g = src[f"traj_{k}"]
                    out = dst.create_group(f"traj_{n}")
                    _copy(g["env_states"], out.create_group("env_states"))
                    for key in KEEP:
                        out.create_dataset(key, data=g[key][:], compression="gzip")
                episodes.append({**e, "episode_id": n, "outcome": outcome,
                                 "first_event_step": m["first_event_step"]})
                n += 1
    doc = {"env_info": env_info, "source": {"policy": "nominal", "seed_base": cfg.seed,
                                            "collected": cfg.episodes},
           "episodes": episodes}
    (cfg.out / "trajectories.json").write_text(json.dumps(doc, indent=1) + "\n")
    size = (cfg.out / "trajectories.h5").stat().st_size
    return {"episodes": len(episodes), "bytes": size, "out": str(cfg.out)}


def main(argv: Sequence[str] | None = None) -> int:
    d = ReplaySetConfig()
    p = argparse.ArgumentParser(prog="python -m training.replay_set", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--source", type=Path, default=d.source)
    p.add_argument("--out", type=Path, default=d.out)
    p.add_argument("--episodes", type=int, default=d.episodes)
    p.add_argument("--per-outcome", type=int, default=d.per_outcome)
    p.add_argument("--seed", type=int, default=d.seed)
    p.add_argument("--workers", type=int, default=d.workers)
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    if a.episodes < 1 or a.per_outcome < 1:
        p.error("--episodes and --per-outcome must be >= 1")
    print(json.dumps(build(ReplaySetConfig(
        source=a.source, out=a.out, episodes=a.episodes, per_outcome=a.per_outcome, seed=a.seed,
        workers=a.workers, progress=not a.no_progress))))
    return 0


if __name__ == "__main__":
    sys.exit(main())
