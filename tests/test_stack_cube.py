"""StackCube-v1 with the knock label (envs/stack_cube.py): the label, the recorder's ManiSkill
files as `fit` reads them, and the drive options of its adapter."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from tests.conftest import ROOT

pytestmark = pytest.mark.train  # ManiSkill


def test_moving_cube_b_is_a_failure() -> None:
    import sapien
    import torch

    from envs.stack_cube import KNOCK_SHIFT, make_env

    env = make_env(obs_mode="state")
    try:
        _, info = env.reset(seed=3)
        assert not bool(info["fail"][0]) and info["cube_b_shift"] == 0.0
        _, _, _, _, info = env.step(np.zeros((1, 4), np.float32))
        assert not bool(info["fail"][0])
        b = env.unwrapped.cubeB
        p = b.pose.p[0].cpu().numpy().copy()
        p[0] += 2 * KNOCK_SHIFT
        b.set_pose(sapien.Pose(p=p.tolist(), q=b.pose.q[0].cpu().numpy().tolist()))
        _, _, _, _, info = env.step(torch.zeros((1, 4)))
        assert bool(info["fail"][0]) and info["cube_b_shift"] > KNOCK_SHIFT
    finally:
        env.close()


def test_recorded_episodes_read_as_fit_reads_them(tmp_path: Path) -> None:
    from envs.stack_cube import record
    from training.recordings import ReadOptions, read

    (path,) = record(str(tmp_path), "calib", episodes=2, shard_size=2, progress=False)
    rec = read(Path(path), ReadOptions(progress=False))
    assert list(rec.cameras) == ["base_camera"] and rec.cameras["base_camera"].shape[1:] == (
        64, 64, 3)
    assert rec.state_keys == ("obs/agent/qpos", "obs/agent/qvel")  # 9 joints, both
    assert rec.state.shape[1] == 18 and rec.action.shape[1] == 4 and len(rec.episode_frames) == 2
    assert not list(tmp_path.glob("*.part*"))  # renamed when complete
    # a second run finds the shard and records nothing
    assert record(str(tmp_path), "calib", episodes=2, shard_size=2, progress=False) == [path]


def test_drive_options_of_the_stack_cube_env() -> None:
    def run(*args: str) -> subprocess.CompletedProcess[str]:
        return subprocess.run([sys.executable, "-m", "clients.drive", "--env", "stack_cube",
                               *args, "--url", "http://127.0.0.1:1", "--filter", "none",
                               "--episodes", "1"], capture_output=True, text=True, cwd=ROOT)

    r = run("--detour-lift", "0.1")
    assert r.returncode == 2 and "franka options" in r.stderr
    r = run("--slip-factor", "1.5")
    assert r.returncode == 2 and "dubins shift" in r.stderr
    r = run("--staleness", "-2")
    assert r.returncode == 2 and "--staleness" in r.stderr


@pytest.mark.parametrize("condition", ["nominal", "dt0.2", "stale2", "stale2+declared"])
def test_every_study_condition_builds_the_adapter(condition: str) -> None:
    """clients.study's conditions (control period, staleness, a declared delay) reach the
    adapter; a declared delay stamps each observation with its age, min(L, t)."""
    from clients.adapters import close_adapter, make_adapter
    from clients.conditions import parse_condition

    ad = make_adapter("stack_cube", **parse_condition(condition, False), max_steps=4)
    try:
        assert ad.condition() == condition
        step = ad.reset(0)
        ages = []
        for _ in range(3):
            ad.observation(step.obs)
            ages.append(ad.observation_age())
            step = ad.step(ad.nominal(step.state))
        assert ages == ([0, 1, 2] if condition.endswith("declared") else [None] * 3)
    finally:
        close_adapter(ad)
