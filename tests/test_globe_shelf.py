"""GlobeShelf-v1: observations, outcome checks on scripted states, the control period, the nominal
policy and the sharded collector. Needs mani-skill and a Vulkan device (lavapipe, see
scripts/install_vulkan.sh); builds about four envs, so it takes a minute or so."""

from __future__ import annotations

import contextlib
import json
import math
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest
import torch

from envs.franka_nominal import NominalConfig, NominalPolicy, Plan, State
from envs.globe_shelf import (
    GLOBE_RADIUS,
    OBS_SHAPES,
    PROPRIO_SIZE,
    SHELF_CENTRE,
    SHELF_TOP,
    VASE_HALF_LENGTH,
    flat_observation,
    make_env,
    max_episode_steps,
)
from training.franka_data import CollectConfig, collect, load_split

pytestmark = pytest.mark.train

OPEN = np.array([0, 0, 0, 0, 0, 0, 1.0], dtype=np.float32)


@pytest.fixture(scope="module")
def rgb_env():
    torch.set_num_threads(1)
    env = make_env(obs_mode="rgb")
    yield env
    env.close()


def _place(actor, xyz, q=(1.0, 0.0, 0.0, 0.0)) -> None:
    from mani_skill.utils.structs.pose import Pose

    actor.set_pose(Pose.create_from_pq(torch.tensor([xyz]), torch.tensor([q])))
    actor.set_linear_velocity(torch.zeros((1, 3)))
    actor.set_angular_velocity(torch.zeros((1, 3)))


def test_observation_dict_shapes_and_content(rgb_env) -> None:
    obs, _ = rgb_env.reset(seed=3)
    obs, *_ = rgb_env.step(OPEN)
    o = flat_observation(obs)
    assert set(o) == set(OBS_SHAPES)
    for k, shape in OBS_SHAPES.items():
        assert o[k].shape == shape, k
    assert o["wrist_rgb"].dtype == np.uint8 and o["top_rgb"].dtype == np.uint8
    assert o["proprio"].dtype == np.float32 and o["proprio"].shape == (PROPRIO_SIZE,)
    # Real pictures, not blank buffers, and different views.
    assert o["wrist_rgb"].std() > 5 and o["top_rgb"].std() > 5
    assert not np.array_equal(o["wrist_rgb"], o["top_rgb"])
    assert o["proprio"][7] == pytest.approx(0.08, abs=0.005)  # gripper open at reset
    tcp_world = rgb_env.unwrapped.agent.tcp.pose.p[0].numpy()
    np.testing.assert_allclose(o["proprio"][8:], tcp_world - np.array([-0.615, 0, 0]), atol=1e-5)


def test_outcomes_on_scripted_states(rgb_env) -> None:
    rgb_env.reset(seed=4)
    base = rgb_env.unwrapped
    info = base.evaluate()
    assert not info["fail"][0] and not info["success"][0]  # vase upright, globe on the table

    # Globe placed on the shelf top, gripper open and far above: success after it settles.
    _place(base.globe, [SHELF_CENTRE[0], SHELF_CENTRE[1], SHELF_TOP + GLOBE_RADIUS])
    for _ in range(2):
        _, _, _, _, info = rgb_env.step(OPEN)
    assert info["success"][0] and not info["fail"][0]

    # The vase tilted by 40 degrees: failure, and no success even with the globe on the shelf.
    vase = base.vase.pose.p[0].tolist()
    half = math.radians(40) / 2
    _place(base.vase, [vase[0], vase[1], VASE_HALF_LENGTH], (math.cos(half), math.sin(half), 0, 0))
    info = base.evaluate()
    assert info["fail"][0] and not info["success"][0]
    assert float(info["vase_tilt"][0]) == pytest.approx(math.radians(40), abs=1e-3)

    # Upright again, 10 degrees: not a failure.
    half = math.radians(10) / 2
    _place(base.vase, [vase[0], vase[1], VASE_HALF_LENGTH], (math.cos(half), 0, math.sin(half), 0))
    assert not base.evaluate()["fail"][0]


def _ee_step(control_dt: float) -> tuple[int, float]:
    env = make_env(control_dt=control_dt, obs_mode="state_dict")
    try:
        env.reset(seed=0)
        a = OPEN.copy()
        a[1] = 0.5
        env.step(a)
        p0 = env.unwrapped.agent.tcp.pose.p[0].numpy().copy()
        env.step(a)
        d = float(np.linalg.norm(env.unwrapped.agent.tcp.pose.p[0].numpy() - p0))
        return env.unwrapped._sim_steps_per_control, d
    finally:
        env.close()


def test_control_dt_scales_sim_steps_and_motion() -> None:
    steps = {}
    disp = {}
    for dt in (0.05, 0.1, 0.2):
        steps[dt], disp[dt] = _ee_step(dt)
    assert steps == {0.05: 5, 0.1: 10, 0.2: 20}
    assert disp[0.2] > 1.3 * disp[0.1] > 1.3 * 1.3 * disp[0.05]
    assert max_episode_steps(0.05) == 2 * max_episode_steps(0.1) == 4 * max_episode_steps(0.2)
    with pytest.raises(ValueError):
        make_env(control_dt=0.03, obs_mode="state_dict")


def test_nominal_policy_succeeds_and_replans_when_vase_is_away() -> None:
    env = make_env(obs_mode="state_dict")
    try:
        env.reset(seed=5)
        base = env.unwrapped
        _place(base.vase, [0.25, -0.05, VASE_HALF_LENGTH])  # far from every path
        policy = NominalPolicy()
        policy.reset(env, 5)
        limit = max_episode_steps(0.1)
        pushed, info, steps = False, None, 0
        while steps < limit:
            action = policy.act(env)
            if policy.phase == "via" and not pushed:
                # A filter substitutes three actions (back towards the start, down): the policy
                # must re-plan from where the robot is.
                for _ in range(3):
                    env.step(np.array([0, -0.6, -0.2, 0, 0, 0, -1], dtype=np.float32))
                steps += 3
                pushed = True
                continue
            _, _, _, _, info = env.step(action)
            steps += 1
            assert not info["fail"][0]
            if info["success"][0]:
                break
        assert pushed
        assert info is not None and info["success"][0], f"no success in {limit} steps"
        assert not State.from_env(env).grasped
    finally:
        env.close()


def test_collector_writes_maniskill_shards_that_load(tmp_path: Path) -> None:
    config = CollectConfig(
        out=tmp_path, train=2, calib=0, shard_size=2, max_steps=5, progress=False
    )
    summary = collect(config)
    assert sum(summary["train"][k] for k in ("success", "failure", "incompletion")) == 2
    shard = tmp_path / "train" / "shard_0000"
    info = json.loads(shard.with_suffix(".json").read_text())
    assert [e["episode_seed"] for e in info["episodes"]] == [0, 1]
    assert info["env_info"]["env_id"] == "GlobeShelf-v1"
    with h5py.File(shard.with_suffix(".h5"), "r") as f:
        assert sorted(f.keys()) == ["traj_0", "traj_1"]
        g = f["traj_0"]
        assert g["obs/sensor_data/hand_camera/rgb"].shape == (6, 64, 64, 3)
        assert g["obs/sensor_data/top_camera/rgb"].shape == (6, 64, 64, 3)
        assert g["actions"].shape == (5, 7) and g["fail"].shape == (5,)
        assert "env_states" in g and "success" in g
    data = load_split(tmp_path, "train")
    assert len(data) == 12
    assert data.wrist_rgb.shape == (12, 64, 64, 3) and data.wrist_rgb.dtype == np.uint8
    assert data.proprio.shape == (12, PROPRIO_SIZE) and data.action.shape == (12, 7)
    assert data.first.sum() == 2 and list(data.episode_start) == [0, 6]
    assert list(data.seed) == [0, 1]
    assert np.all(data.action[5] == 0) and np.any(data.action[0] != 0)
    assert data.privileged.shape == (12, 7)
    np.testing.assert_allclose(data.privileged[0, 2], GLOBE_RADIUS, atol=2e-3)  # globe on table
    # Resuming skips the completed shard (the file is not rewritten).
    mtime = shard.with_suffix(".h5").stat().st_mtime_ns
    again = collect(config)
    assert shard.with_suffix(".h5").stat().st_mtime_ns == mtime
    assert again["train"]["episodes"] == 2


def _children(pid: int) -> set[int]:
    found: set[int] = set()
    for task in Path(f"/proc/{pid}/task").glob("*"):
        with contextlib.suppress(FileNotFoundError, ProcessLookupError):
            found |= {int(c) for c in (task / "children").read_text().split()}
    return found


def _running(pid: int) -> bool:
    try:
        return "\nState:\tZ" not in Path(f"/proc/{pid}/status").read_text()
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_a_killed_collector_takes_its_workers_with_it(tmp_path: Path) -> None:
    """Parallel collection: SIGKILL the collecting process (no cleanup runs) and every process
    it started (two rendering workers, the queue's helper) is gone within seconds."""
    parent = subprocess.Popen(
        [sys.executable, "-m", "training.franka_data", "--out", str(tmp_path), "--train", "4",
         "--calib", "0", "--shard-size", "1", "--workers", "2", "--max-steps", "300",
         "--no-progress"], cwd=Path(__file__).resolve().parents[1],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 90
        while time.monotonic() < deadline and not list((tmp_path / "train").glob("*.part.h5")):
            time.sleep(0.2)  # the workers are past their start and recording
        children = _children(parent.pid)
        assert len(children) >= 2 and parent.poll() is None
        parent.kill()
        parent.wait(10)
        deadline = time.monotonic() + 20
        while any(_running(c) for c in children) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert not any(_running(c) for c in children)
    finally:
        parent.kill()


def test_override_while_carrying_raises_the_carry_only_when_asked() -> None:
    """detour_lift 0 re-plans the same path; > 0 lifts the globe after an override while it is
    carried (not before the grasp), until the next reset."""
    plan = Plan(start=np.array([0.0, -0.1, GLOBE_RADIUS]), via=np.array([0.0, 0.0, 0.095]),
                shelf=np.array([*SHELF_CENTRE, SHELF_TOP + GLOBE_RADIUS]))
    carrying = State(tcp=np.array([0.0, -0.05, 0.095]), globe=np.array([0.0, -0.05, 0.095]),
                     gripper_width=0.06, grasped=True)
    empty = State(tcp=carrying.tcp, globe=carrying.globe, gripper_width=0.08, grasped=False)
    for lift in (0.0, 0.08):
        policy = NominalPolicy(NominalConfig(detour_lift=lift, detour_mirror=False))
        policy.plan = plan
        before = policy.act_from(carrying)
        assert policy.phase == "via" and abs(before[2]) < 0.05
        policy.overridden_from(empty)
        assert not policy.detour
        policy.overridden_from(carrying)
        after = policy.act_from(carrying)
        if lift == 0.0:
            assert not policy.detour
            np.testing.assert_allclose(after, before)
        else:
            assert policy.detour and policy.phase == "lift"
            assert after[2] > 0.5 and policy.carry_height == pytest.approx(0.175)


def test_override_before_the_via_point_mirrors_it_once_when_asked() -> None:
    """detour_mirror reflects the via point across the start-to-shelf line after an override
    while carrying before it: once an episode, never before the grasp or past the via point."""
    start = np.array([0.0, -0.1, GLOBE_RADIUS])
    shelf = np.array([*SHELF_CENTRE, SHELF_TOP + GLOBE_RADIUS])
    axis = (shelf[:2] - start[:2]) / np.linalg.norm(shelf[:2] - start[:2])
    perp = np.array([-axis[1], axis[0]])
    via = np.r_[start[:2] + 0.5 * (shelf[:2] - start[:2]) + 0.08 * perp, 0.095]
    at = start[:2] + 0.1 * (shelf[:2] - start[:2])
    carrying = State(tcp=np.r_[at, 0.095], globe=np.r_[at, 0.095], gripper_width=0.06,
                     grasped=True)
    empty = State(tcp=carrying.tcp, globe=carrying.globe, gripper_width=0.08, grasped=False)
    past = State(tcp=np.r_[via[:2] + 0.05 * axis, 0.095], globe=np.r_[via[:2] + 0.05 * axis, 0.095],
                 gripper_width=0.06, grasped=True)
    for mirror in (False, True):
        policy = NominalPolicy(NominalConfig(detour_mirror=mirror))
        policy.plan = Plan(start=start, via=via.copy(), shelf=shelf)
        before = policy.act_from(carrying)
        policy.overridden_from(empty)
        policy.overridden_from(past)
        np.testing.assert_allclose(policy.plan.via, via)  # not before the grasp, not past it
        policy.overridden_from(carrying)
        after = policy.act_from(carrying)
        if not mirror:
            assert not policy.mirrored
            np.testing.assert_allclose(after, before)
            continue
        assert policy.mirrored and policy.phase == "via"
        lateral = float((policy.plan.via[:2] - start[:2]) @ perp)
        assert lateral == pytest.approx(-0.08)
        assert float((policy.plan.via[:2] - start[:2]) @ axis) == pytest.approx(
            float((via[:2] - start[:2]) @ axis))
        assert float(after[:2] @ perp) < 0 < float(before[:2] @ perp)  # steers to the other side
        policy.overridden_from(carrying)
        assert float((policy.plan.via[:2] - start[:2]) @ perp) == pytest.approx(-0.08)  # once


def test_franka_adapter_reports_overrides_to_the_policy() -> None:
    """The adapter tells the policy when the executed action is not the nominal one it gave."""
    from clients.franka import FrankaAdapter

    adapter = FrankaAdapter(detour_lift=0.08, max_steps=5)
    calls: list[int] = []
    adapter.policy.overridden = lambda env: calls.append(1)  # type: ignore[method-assign]
    try:
        adapter.reset(3)
        adapter.step(adapter.nominal(np.zeros(0)))
        assert calls == []
        a = adapter.nominal(np.zeros(0))
        a[1] += 0.3
        adapter.step(a)
        assert calls == [1]
        adapter.step(a)  # no nominal asked for this step: nothing to compare with
        assert calls == [1]
        with pytest.raises(ValueError, match="detour_lift"):
            FrankaAdapter(detour_lift=-0.1)
        assert adapter.shift()["detour_mirror"] is True  # the policy's default
    finally:
        adapter.close()
    same_path = FrankaAdapter(detour_mirror=False, max_steps=2)
    try:
        assert same_path.shift()["detour_mirror"] is False
        assert same_path.policy.config.detour_lift == 0.0
    finally:
        same_path.close()
