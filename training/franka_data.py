"""Franka (GlobeShelf-v1) data: resumable, sharded collection in ManiSkill's trajectory format.

``python -m training.franka_data [--train 600] [--calib 100] [--workers 2] [--out DIR]``

Layout under ``--out`` (default ``runs/franka/data``, not committed)::

    <split>/shard_0000.h5     ManiSkill RecordEpisode trajectories (obs with both cameras, agent
    <split>/shard_0000.json   qpos/qvel, TCP pose; actions; per-step success/fail; env states)
    <split>/shard_0000.meta.json   our per-episode record, written last: marks the shard complete
    collect.log, summary.json

Why shards: two cameras cost about 0.11 s a step, so the full collection runs for an hour or
more; a killed run restarts by skipping shards whose meta file exists (a shard is written under a
``.part`` name and renamed when complete), and shards are the unit of parallel work. Episode i of
split S always uses seed ``base(S) + i`` (env reset and policy), so a resumed or parallel run
produces the same episodes as a serial one.

Splits: ``train`` uses the data policy (nominal plus random segments and noise, so that failures
and safe episodes are both well represented); ``calib`` uses the pure nominal policy (the nominal
dynamics whose prediction errors calibrate q_max). Failed episodes run on for a few steps past the
first failure so that the margin head sees more than one failed frame.
"""

from __future__ import annotations

import argparse
import json
import logging
import multiprocessing as mp
import os
import re
import time
from collections.abc import Sequence
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field, fields
from pathlib import Path
from typing import Any

import numpy as np

SPLIT_SEED_OFFSET = {"train": 0, "calib": 1_000_000}
"""Seed base of each split relative to ``--seed``, far apart so splits never share an episode."""
OUTCOMES = ("success", "failure", "incompletion")
log = logging.getLogger("skeptic.franka_data")


@dataclass
class CollectConfig:
    """What to collect and where; every field is a CLI option."""

    out: Path = Path("runs") / "franka" / "data"
    train: int = 600
    calib: int = 100
    shard_size: int = 25
    workers: int = 1
    seed: int = 0
    control_dt: float = 0.1
    p_random: float = 0.3
    """Data policy: per-episode random-segment probability ~ U(0, p_random) (train split only)."""
    failure_tail: int = 5
    """Steps recorded after the first failure (capped by the time limit)."""
    max_steps: int | None = None
    """Override of the env's time limit (tests use short episodes); None: the task's own."""
    progress: bool = True

    def episodes(self, split: str) -> int:
        return {"train": self.train, "calib": self.calib}[split]


@dataclass
class ShardJob:
    """One shard: episodes [first, first + count) of a split."""

    split: str
    index: int
    first: int
    count: int
    config: CollectConfig = field(repr=False)

    @property
    def directory(self) -> Path:
        return self.config.out / self.split

    @property
    def stem(self) -> str:
        return f"shard_{self.index:04d}"

    @property
    def meta_path(self) -> Path:
        return self.directory / f"{self.stem}.meta.json"

    def done(self) -> bool:
        return self.meta_path.exists() and (self.directory / f"{self.stem}.h5").exists()


def shard_jobs(config: CollectConfig) -> list[ShardJob]:
    jobs = []
    for split in SPLIT_SEED_OFFSET:
        n = config.episodes(split)
        for k, first in enumerate(range(0, n, config.shard_size)):
            jobs.append(ShardJob(split, k, first, min(config.shard_size, n - first), config))
    return jobs


def run_shard(job: ShardJob, queue: Any = None) -> dict[str, Any]:
    """Collect one shard (in this process) and return its meta record."""
    import torch
    from mani_skill.utils.wrappers import RecordEpisode

    from envs.franka_nominal import DataConfig, DataPolicy, NominalPolicy
    from envs.globe_shelf import make_env, max_episode_steps

    torch.set_num_threads(1)
    c = job.config
    job.directory.mkdir(parents=True, exist_ok=True)
    part = f"{job.stem}.part"
    for suffix in (".h5", ".json"):
        (job.directory / f"{part}{suffix}").unlink(missing_ok=True)
    limit = c.max_steps or max_episode_steps(c.control_dt)
    env = make_env(control_dt=c.control_dt, obs_mode="rgb", max_episode_steps=limit)
    env = RecordEpisode(
        env,
        output_dir=str(job.directory),
        trajectory_name=part,
        save_video=False,
        record_env_state=True,
        source_type="scripted",
        source_desc=f"skeptic {'data' if job.split == 'train' else 'nominal'} policy, {job.split}",
    )
    if job.split == "train":
        policy: Any = DataPolicy(DataConfig(p_random=c.p_random))
    else:
        policy = NominalPolicy()
    episodes = []
    for i in range(job.first, job.first + job.count):
        seed = c.seed + SPLIT_SEED_OFFSET[job.split] + i
        env.reset(seed=seed)
        policy.reset(env, seed)
        outcome, first_event, tail, steps = None, None, 0, 0
        t0 = time.perf_counter()
        while steps < limit:
            _, _, _, _, info = env.step(policy.act(env))
            steps += 1
            if outcome is None and bool(info["fail"]):
                outcome, first_event = "failure", steps
            elif outcome is None and bool(info["success"]):
                outcome, first_event = "success", steps
                break
            if outcome == "failure":
                tail += 1
                if tail > c.failure_tail:
                    break
        seconds = time.perf_counter() - t0
        rec = {
            "episode": i,
            "seed": seed,
            "outcome": outcome or "incompletion",
            "first_event_step": first_event,
            "steps": steps,
            "seconds": seconds,
            "p_random": float(getattr(policy, "p", 0.0)),
        }
        episodes.append(rec)
        log.info(
            "%s ep %d seed %d: %s after %d steps (%.2f s)",
            job.split,
            i,
            seed,
            rec["outcome"],
            steps,
            seconds,
        )
        if queue is not None:
            queue.put(1)
    env.close()  # flushes the last episode and closes the h5 file
    for suffix in (".h5", ".json"):
        (job.directory / f"{part}{suffix}").replace(job.directory / f"{job.stem}{suffix}")
    meta = {
        "split": job.split,
        "shard": job.index,
        "control_dt": c.control_dt,
        "max_steps": limit,
        "episodes": episodes,
    }
    tmp = job.meta_path.with_suffix(".tmp")
    tmp.write_text(json.dumps(meta, indent=1))
    tmp.replace(job.meta_path)
    return meta


def collect(config: CollectConfig) -> dict[str, Any]:
    """Run every incomplete shard (``workers`` at a time) and return the summary."""
    from tqdm import tqdm

    config.out.mkdir(parents=True, exist_ok=True)
    _log_to(config.out / "collect.log")
    jobs = shard_jobs(config)
    todo = [j for j in jobs if not j.done()]
    total = sum(j.count for j in todo)
    log.info(
        "collect: %d of %d shards to do (%d episodes), %d workers",
        len(todo),
        len(jobs),
        total,
        config.workers,
    )
    bar = tqdm(total=total, desc="episodes", unit="ep", disable=not config.progress)
    if config.workers <= 1:
        for job in todo:
            run_shard(job, _BarQueue(bar))
    elif todo:
        ctx = mp.get_context("spawn")
        queue = ctx.Queue()
        with ProcessPoolExecutor(config.workers, mp_context=ctx, initializer=_worker_init,
                                 initargs=(queue, os.getpid())) as pool:
            pending = {pool.submit(_pooled_shard, job) for job in todo}
            while pending:
                finished, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
                while not queue.empty():
                    bar.update(queue.get())
                for f in finished:
                    f.result()  # re-raise a worker's error
            while not queue.empty():
                bar.update(queue.get())
    bar.close()
    summary = summarise(config.out)
    (config.out / "summary.json").write_text(json.dumps(summary, indent=2))
    log.info("summary: %s", json.dumps(summary))
    return summary


_PROGRESS: Any = None
"""In a pool worker: the queue its episode counts go to (`_worker_init`)."""


def _worker_init(progress: Any, parent: int) -> None:
    """In each pool worker, first: ask Linux to SIGTERM it when the collecting process dies (a
    killed collection used to leave its spawned workers rendering on both cores for minutes),
    and exit at once if that process is already gone; keep the progress queue (a queue reaches a
    worker by inheritance, not as a task argument)."""
    global _PROGRESS
    _PROGRESS = progress
    try:
        import ctypes
        import signal

        ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGTERM, 0, 0, 0)  # PR_SET_PDEATHSIG
    except (OSError, AttributeError):  # not Linux: the pool's own shutdown is all there is
        pass
    if os.getppid() != parent:
        os._exit(1)


def _pooled_shard(job: ShardJob) -> dict[str, Any]:
    return run_shard(job, _PROGRESS)


class _BarQueue:
    """The queue interface ``run_shard`` needs, feeding a tqdm bar in the same process."""

    def __init__(self, bar: Any) -> None:
        self.bar = bar

    def put(self, n: int) -> None:
        self.bar.update(n)


def _log_to(path: Path) -> None:
    if not any(
        isinstance(h, logging.FileHandler) and Path(h.baseFilename) == path.resolve()
        for h in log.handlers
    ):
        h = logging.FileHandler(path)
        h.setFormatter(logging.Formatter("%(asctime)s %(processName)s %(message)s"))
        log.addHandler(h)
    log.propagate = False
    log.setLevel(logging.INFO)


def summarise(out: Path) -> dict[str, Any]:
    """Outcome counts, steps and seconds per step of every completed shard, per split."""
    result: dict[str, Any] = {}
    for split in SPLIT_SEED_OFFSET:
        metas = sorted((out / split).glob("shard_*.meta.json"))
        eps = [e for m in metas for e in json.loads(m.read_text())["episodes"]]
        if not eps:
            continue
        steps = sum(e["steps"] for e in eps)
        secs = sum(e["seconds"] for e in eps)
        row: dict[str, Any] = {k: sum(e["outcome"] == k for e in eps) for k in OUTCOMES}
        row.update(
            episodes=len(eps),
            shards=len(metas),
            steps=steps,
            seconds_per_step=secs / max(steps, 1),
            seconds=secs,
        )
        result[split] = row
    return result


# -- loading ---------------------------------------------------------------------------------


@dataclass
class FrankaData:
    """Every frame of a split, episodes back to back (frame-aligned, like the Dubins stream).

    ``action[k]`` is the action taken at frame k (zero on an episode's last frame); ``fail[k]``
    and ``success[k]`` are the env's labels of frame k (False on reset frames). ``privileged``
    holds training-time targets read from the env states: globe xyz, vase xyz, vase tilt (rad).
    """

    wrist_rgb: np.ndarray
    top_rgb: np.ndarray
    proprio: np.ndarray
    action: np.ndarray
    fail: np.ndarray
    success: np.ndarray
    first: np.ndarray
    privileged: np.ndarray
    episode_start: np.ndarray
    episode_frames: np.ndarray
    outcome: np.ndarray
    seed: np.ndarray

    def __len__(self) -> int:
        return len(self.first)


def load_split(out: Path, split: str, limit: int | None = None) -> FrankaData:
    """Read the completed shards of a split (optionally only its first ``limit`` episodes)."""
    import h5py

    from envs.globe_shelf import OBS_CAMERAS, proprio_from

    parts: dict[str, list[np.ndarray]] = {f.name: [] for f in fields(FrankaData)}
    n_frames, n_eps = 0, 0
    for meta_path in sorted((out / split).glob("shard_*.meta.json")):
        stem = meta_path.name.removesuffix(".meta.json")
        meta = json.loads(meta_path.read_text())
        info = json.loads((out / split / f"{stem}.json").read_text())
        seeds = {e["episode_id"]: int(e["episode_seed"]) for e in info["episodes"]}
        outcome_by_seed = {e["seed"]: e["outcome"] for e in meta["episodes"]}
        with h5py.File(out / split / f"{stem}.h5", "r") as f:
            for traj in sorted(f.keys(), key=lambda k: int(re.sub(r"\D", "", k))):
                if limit is not None and n_eps >= limit:
                    break
                g = f[traj]
                obs = g["obs"]
                T = g["actions"].shape[0]
                for name, cam in OBS_CAMERAS.items():
                    parts[name].append(obs["sensor_data"][cam]["rgb"][:])
                parts["proprio"].append(
                    proprio_from(obs["agent"]["qpos"][:], obs["extra"]["tcp_pose"][:, :3])
                )
                act = np.zeros((T + 1, g["actions"].shape[1]), dtype=np.float32)
                act[:T] = g["actions"][:]
                parts["action"].append(act)
                for key in ("fail", "success"):
                    lab = np.zeros(T + 1, dtype=bool)
                    lab[1:] = g[key][:]
                    parts[key].append(lab)
                first = np.zeros(T + 1, dtype=bool)
                first[0] = True
                parts["first"].append(first)
                parts["privileged"].append(_privileged(g["env_states"]["actors"]))
                seed = seeds[int(re.sub(r"\D", "", traj))]
                parts["episode_start"].append(np.array([n_frames]))
                parts["episode_frames"].append(np.array([T + 1]))
                parts["outcome"].append(np.array([outcome_by_seed[seed]]))
                parts["seed"].append(np.array([seed]))
                n_frames += T + 1
                n_eps += 1
    if n_eps == 0:
        raise FileNotFoundError(f"no completed shards of split {split!r} under {out}")
    return FrankaData(**{k: np.concatenate(v) for k, v in parts.items()})


def _privileged(actors: Any) -> np.ndarray:
    """globe xyz, vase xyz, vase tilt from the recorded actor states (pose p, q, velocities)."""
    globe = next(actors[k][:] for k in actors if k.endswith("globe"))
    vase = next(actors[k][:] for k in actors if k.endswith("vase"))
    q = vase[:, 3:7]
    tilt = np.arccos(np.clip(1 - 2 * (q[:, 1] ** 2 + q[:, 2] ** 2), -1.0, 1.0))
    return np.concatenate([globe[:, :3], vase[:, :3], tilt[:, None]], axis=1).astype(np.float32)


# -- command line ----------------------------------------------------------------------------


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m training.franka_data",
        description="Collect GlobeShelf-v1 episodes (resumable shards, ManiSkill format).",
    )
    d = CollectConfig()
    p.add_argument("--out", type=Path, default=d.out, help=f"output folder (default: {d.out})")
    for name in ("train", "calib", "shard_size", "workers", "seed", "failure_tail"):
        p.add_argument(f"--{name.replace('_', '-')}", type=int, default=getattr(d, name))
    p.add_argument("--max-steps", type=int, default=None, help="override the env's time limit")
    p.add_argument("--control-dt", type=float, default=d.control_dt)
    p.add_argument("--p-random", type=float, default=d.p_random)
    p.add_argument("--no-progress", action="store_true")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    config = CollectConfig(
        out=args.out,
        train=args.train,
        calib=args.calib,
        shard_size=args.shard_size,
        workers=args.workers,
        seed=args.seed,
        control_dt=args.control_dt,
        p_random=args.p_random,
        failure_tail=args.failure_tail,
        max_steps=args.max_steps,
        progress=not args.no_progress,
    )
    logging.basicConfig(level=logging.WARNING)
    summary = collect(config)
    print(
        json.dumps(
            {"config": {k: str(v) for k, v in asdict(config).items()}, "summary": summary}, indent=2
        )
    )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
