"""Recording scripted episodes of a ManiSkill task in ManiSkill's own trajectory format.

ManiSkill's `RecordEpisode` writes the .h5 + .json pair; what this adds is what a long recording
needs: shards written under a .part name and renamed when complete (a killed run resumes at the
next shard), n processes filling one folder (each shard's index modulo n), every episode's seed
fixed by its index, and an episode ended a few frames after its first failure (what a real
recording looks like: the operator stops the robot) or when the task says it is finished.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

import gymnasium as gym
import numpy as np


class Perturbation:
    """The data policies' perturbation of a scripted action (3-D motion, then the gripper):
    with probability `p_random` a step starts a random segment of 1 to 4 steps of motion drawn
    from U(-span, span) (the gripper kept), otherwise Gaussian noise of std `noise` on the
    motion. Random segments cover states the script never visits; noise widens its own."""

    def __init__(self, noise: float, p_random: float, span: float) -> None:
        self.noise, self.p_random, self.span = noise, p_random, span
        self.reset()

    def reset(self) -> None:
        self._left, self._rand = 0, np.zeros(4)

    def __call__(self, act: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        if self._left == 0 and self.p_random > 0 and rng.random() < self.p_random:
            self._left = int(rng.integers(1, 5))
            self._rand = np.concatenate([rng.uniform(-self.span, self.span, 3), [act[3]]])
        if self._left > 0:
            self._left -= 1
            act = self._rand.copy()
        elif self.noise > 0:
            act = act + np.concatenate([rng.normal(0, self.noise, 3), [0.0]])
        return np.clip(act, -1.0, 1.0).astype(np.float32)


class ScriptedPolicy(Protocol):
    def reset(self, seed: int) -> None: ...

    def act(self, env: gym.Env) -> np.ndarray: ...


@dataclass(frozen=True)
class Split:
    """One recorded split: its first seed, how its env is made and its policy, and when an
    episode is finished (from the step's info; a failure ends it `failure_tail` frames later)."""

    seed: int
    make_env: Callable[[], gym.Env]
    make_policy: Callable[[], ScriptedPolicy]
    finished: Callable[[dict[str, Any], ScriptedPolicy], bool]
    max_steps: int
    description: str


def _flag(info: dict[str, Any], key: str) -> bool:
    return bool(np.asarray(info[key]).reshape(-1)[0])


def record_split(out: str | Path, name: str, split: Split, episodes: int, shard_size: int = 25,
                 failure_tail: int = 5, progress: bool = True,
                 worker: tuple[int, int] = (0, 1)) -> list[str]:
    """The split's shards `NAME_000.h5`, ... in `out` (existing complete shards are kept)."""
    from mani_skill.utils.wrappers import RecordEpisode
    from tqdm import tqdm

    folder = Path(out)
    folder.mkdir(parents=True, exist_ok=True)
    written = []
    bar = tqdm(total=episodes, desc=f"record {name}", disable=not progress)
    k, n = worker
    for first in range(0, episodes, shard_size):
        stem = f"{name}_{first // shard_size:03d}"
        count = min(shard_size, episodes - first)
        if (first // shard_size) % n != k:
            bar.update(count)
            continue
        if (folder / f"{stem}.h5").is_file() and (folder / f"{stem}.json").is_file():
            bar.update(count)
            written.append(str(folder / f"{stem}.h5"))
            continue
        env = RecordEpisode(split.make_env(), output_dir=str(folder),
                            trajectory_name=f"{stem}.part", save_video=False,
                            source_type="scripted", source_desc=split.description)
        policy = split.make_policy()
        for i in range(first, first + count):
            seed = split.seed + i
            env.reset(seed=seed)
            policy.reset(seed)
            failed, tail = False, 0
            for _ in range(split.max_steps):
                _, _, _, _, info = env.step(policy.act(env))
                failed = failed or _flag(info, "fail")
                if failed:
                    tail += 1
                    if tail > failure_tail:
                        break
                elif split.finished(info, policy):
                    break
            bar.update(1)
        env.close()
        for suffix in (".h5", ".json"):
            (folder / f"{stem}.part{suffix}").replace(folder / f"{stem}{suffix}")
        written.append(str(folder / f"{stem}.h5"))
    bar.close()
    return written


def recorder_main(prog: str, description: str, splits: dict[str, Split],
                  argv: list[str] | None = None) -> int:
    """The command line of a task's recorder: --out, --split, --episodes, --worker K/N."""
    import argparse

    p = argparse.ArgumentParser(prog=prog, description=description)
    p.add_argument("--out", required=True, help="folder of the .h5 + .json shards")
    p.add_argument("--split", choices=sorted(splits), required=True)
    p.add_argument("--episodes", type=int, required=True)
    p.add_argument("--shard-size", type=int, default=25)
    p.add_argument("--worker", default="0/1", metavar="K/N",
                   help="record only shards K, K+N, ... (N processes in parallel; default 0/1)")
    p.add_argument("--no-progress", action="store_true")
    a = p.parse_args(argv)
    if a.episodes < 1 or a.shard_size < 1:
        p.error("--episodes and --shard-size must be >= 1")
    try:
        k, n = (int(x) for x in a.worker.split("/"))
    except ValueError:
        p.error(f"--worker wants K/N such as 0/2, got {a.worker!r}")
    if not 0 <= k < n:
        p.error(f"--worker {a.worker}: K must be in 0..N-1")
    for path in record_split(a.out, a.split, splits[a.split], a.episodes, a.shard_size,
                             progress=not a.no_progress, worker=(k, n)):
        print(path)
    return 0
