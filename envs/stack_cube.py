"""ManiSkill3's stock StackCube-v1 with a failure a lab cares about: knocking the base cube over.

The task is ManiSkill's own (pick the red cube A, stack it on the green cube B); what this module
adds is the failure label and the policies that record data and drive evaluation:

- `KnockLabel`, a gymnasium wrapper that puts ``fail`` into ``info`` (so that ManiSkill's
  ``RecordEpisode`` records it per step): cube B pushed more than `KNOCK_SHIFT` from where it
  started, or tipped past `KNOCK_TILT_DEG`: what happens when the carried cube is swept into it.
- `ScriptedStacker`, a waypoint policy on privileged state (`pd_ee_delta_pos` actions, 4-D: TCP
  motion and gripper): above A, down, grasp, lift to a carry height, across to B, down, release.
  The carry height is drawn per episode: below about 6 cm the held cube's bottom is under B's
  top and the straight carry sweeps it into B (a failure), above it the stack succeeds. With
  `noise` and `p_random` (random segments) it is the data policy.

Control at 10 Hz (`sim_config` control_freq 10, physics at 100 Hz), one 64 x 64 camera (the
stock base camera, resized), the stock Panda without a wrist camera: CPU rendering (Mesa
lavapipe) costs about 0.2 s a step on this machine, a wrist camera five times that. Imports
nothing of ours.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from envs.recording import Perturbation, Split, record_split, recorder_main

ENV_ID = "StackCube-v1"
CONTROL_MODE = "pd_ee_delta_pos"
IMAGE_SIZE = 64
CONTROL_FREQ = 10
MAX_STEPS = 50
KNOCK_SHIFT = 0.025
"""Metres cube B may move horizontally before it counts as knocked (placing A nudges it less)."""
KNOCK_TILT_DEG = 20.0
CAMERA_EYE = (0.25, 0.0, 0.42)
CAMERA_TARGET = (-0.03, 0.0, 0.0)
CAMERA_FOV = 1.25
"""The base camera moved closer than the stock pose (eye 0.3, 0, 0.6, fov 90 degrees), through
ManiSkill's own `sensor_configs`: at 64 x 64 a 4 cm cube is about 5 pixels instead of 1.5, so a
knock is visible to the world model; the cubes' spawn region stays in view."""
HALF = 0.02
"""The cubes' half size (ManiSkill's StackCube)."""
RANDOM_SPAN = 0.6
"""The data policy's random segments move up to this action norm per axis."""
ACTION_SCALE = 0.1
"""Metres of commanded TCP motion per unit action (ManiSkill's Panda pd_ee_delta_pos)."""


def _np(x: Any) -> np.ndarray:
    return np.asarray(x.cpu().numpy() if hasattr(x, "cpu") else x, dtype=np.float64)


def _tilt_deg(q: np.ndarray) -> float:
    """Angle between the cube's z axis and the world's, from a (w, x, y, z) quaternion."""
    _, x, y, _ = q
    return math.degrees(math.acos(max(-1.0, min(1.0, 1 - 2 * (x * x + y * y)))))


class KnockLabel(gym.Wrapper):
    """info["fail"]: cube B knocked (moved or tipped) since the reset."""

    def __init__(self, env: gym.Env, shift: float = KNOCK_SHIFT,
                 tilt_deg: float = KNOCK_TILT_DEG) -> None:
        super().__init__(env)
        self.shift, self.tilt_deg = shift, tilt_deg
        self._b0 = np.zeros(3)

    def _label(self, info: dict[str, Any]) -> dict[str, Any]:
        import torch

        pose = self.env.unwrapped.cubeB.pose
        p, q = _np(pose.p)[0], _np(pose.q)[0]
        moved = float(np.hypot(*(p[:2] - self._b0[:2])))
        knocked = moved > self.shift or _tilt_deg(q) > self.tilt_deg
        info["fail"] = torch.tensor([knocked])
        info["cube_b_shift"] = moved
        return info

    def reset(self, **kw: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kw)
        self._b0 = _np(self.env.unwrapped.cubeB.pose.p)[0].copy()
        return obs, self._label(info)

    def step(self, action: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        obs, rew, term, trunc, info = self.env.step(action)
        return obs, rew, term, trunc, self._label(info)


def make_env(max_episode_steps: int = MAX_STEPS, obs_mode: str = "rgb",
             control_freq: int = CONTROL_FREQ, **kw: Any) -> gym.Env:
    """The stock task at 10 Hz with one 64 x 64 camera, wrapped with the knock label."""
    import mani_skill.envs  # noqa: F401  (registers the stock tasks)
    from mani_skill.utils import sapien_utils

    pose = sapien_utils.look_at(list(CAMERA_EYE), list(CAMERA_TARGET)).raw_pose[0].tolist()
    camera = {"pose": pose, "fov": CAMERA_FOV}
    env = gym.make(ENV_ID, obs_mode=obs_mode, robot_uids="panda", control_mode=CONTROL_MODE,
                   sensor_configs={"width": IMAGE_SIZE, "height": IMAGE_SIZE,
                                   "base_camera": camera},
                   sim_backend="cpu", sim_config={"sim_freq": 100, "control_freq": control_freq},
                   max_episode_steps=max_episode_steps, **kw)
    return KnockLabel(env)


@dataclass(frozen=True)
class StackerConfig:
    carry_low: float = 0.03
    carry_high: float = 0.11
    """TCP height while carrying, drawn per episode from U(carry_low, carry_high) (metres)."""
    gain: float = 0.9
    max_step: float = 0.6
    """Norm cap of the position action (0.6 = 6 cm per 0.1 s step)."""
    noise: float = 0.0
    """Std of Gaussian noise added to the position action (data policy)."""
    p_random: float = 0.0
    """Per step, the probability of starting a random segment of 1 to 4 steps (data policy)."""


class ScriptedStacker:
    """Waypoints on privileged state; re-plans from wherever the arm is (after an override)."""

    def __init__(self, config: StackerConfig | None = None) -> None:
        self.config = config or StackerConfig()
        self.rng = np.random.default_rng(0)
        self.carry = 0.08
        self.phase = "above_a"
        self.grip_steps = 0
        self._perturb = Perturbation(self.config.noise, self.config.p_random, RANDOM_SPAN)

    def reset(self, seed: int) -> None:
        c = self.config
        self.rng = np.random.default_rng(seed + 7919)
        self.carry = float(self.rng.uniform(c.carry_low, c.carry_high))
        self.phase, self.grip_steps = "above_a", 0
        self._perturb.reset()

    def state(self, env: gym.Env) -> dict[str, np.ndarray]:
        u = env.unwrapped
        return {"tcp": _np(u.agent.tcp.pose.p)[0], "a": _np(u.cubeA.pose.p)[0],
                "b": _np(u.cubeB.pose.p)[0],
                "grasped": np.array(bool(_np(u.agent.is_grasping(u.cubeA))[0]))}

    def _towards(self, tcp: np.ndarray, target: np.ndarray) -> np.ndarray:
        c = self.config
        v = c.gain * (target - tcp) / ACTION_SCALE
        n = float(np.linalg.norm(v))
        return v * (c.max_step / n) if n > c.max_step else v

    def act(self, env: gym.Env) -> np.ndarray:
        s = self.state(env)
        tcp, a, b, grasped = s["tcp"], s["a"], s["b"], bool(s["grasped"])
        grip = 1.0
        if self.phase in ("above_a", "down_a") and grasped:
            self.phase = "lift"
        if self.phase in ("lift", "carry", "down_b") and not grasped:
            self.phase = "above_a"  # dropped it: start again
        if self.phase == "above_a":
            target = np.array([a[0], a[1], a[2] + 0.08])
            if np.linalg.norm(tcp - target) < 0.015:
                self.phase = "down_a"
        if self.phase == "down_a":
            target = np.array([a[0], a[1], a[2]])
            if np.linalg.norm(tcp[:2] - a[:2]) < 0.01 and tcp[2] - a[2] < 0.008:
                self.phase, self.grip_steps = "grasp", 0
        if self.phase == "grasp":
            target, grip = tcp.copy(), -1.0
            self.grip_steps += 1
            if self.grip_steps >= 3:
                self.phase = "lift"
        if self.phase == "lift":
            target, grip = np.array([tcp[0], tcp[1], self.carry]), -1.0
            if abs(tcp[2] - self.carry) < 0.01:
                self.phase = "carry"
        if self.phase == "carry":
            target, grip = np.array([b[0], b[1], self.carry]), -1.0
            if np.linalg.norm(tcp[:2] - b[:2]) < 0.008:
                self.phase = "down_b"
        if self.phase == "down_b":
            target, grip = np.array([b[0], b[1], b[2] + 2 * HALF + 0.003]), -1.0
            if tcp[2] - (b[2] + 2 * HALF) < 0.008:
                self.phase = "release"
        if self.phase == "release":
            target, grip = tcp.copy(), 1.0
        act = np.concatenate([self._towards(tcp, target), [grip]])
        return self._perturb(act, self.rng)


# -- recording -----------------------------------------------------------------------------------

SPLITS = {
    "train": {"seed": 0, "config": StackerConfig(noise=0.15, p_random=0.1), "control_freq": 10},
    "calib": {"seed": 100_000, "config": StackerConfig(), "control_freq": 10},
    "shift": {"seed": 200_000, "config": StackerConfig(), "control_freq": 5},
}
"""train: the data policy; calib: the nominal policy (q_max); shift: the nominal policy with
control at 5 Hz while the model assumes 10 Hz (the quality gate's recorded shift)."""


def _split(name: str) -> Split:
    spec = SPLITS[name]
    return Split(seed=spec["seed"],
                 make_env=lambda: make_env(control_freq=spec["control_freq"]),
                 make_policy=lambda: ScriptedStacker(spec["config"]),
                 finished=lambda info, _policy: bool(np.asarray(info["success"]).reshape(-1)[0]),
                 max_steps=MAX_STEPS, description=f"skeptic ScriptedStacker, {name} split")


def record(out: str, split: str, episodes: int, shard_size: int = 25, failure_tail: int = 5,
           progress: bool = True, worker: tuple[int, int] = (0, 1)) -> list[str]:
    """ManiSkill trajectory files of one split (envs/recording.py: resumable shards, n
    processes in parallel)."""
    return record_split(out, split, _split(split), episodes, shard_size, failure_tail, progress,
                        worker)


def main(argv: list[str] | None = None) -> int:
    return recorder_main("python -m envs.stack_cube", "Record StackCube-v1 episodes with the "
                         "knock label in ManiSkill's trajectory format.",
                         {name: _split(name) for name in SPLITS}, argv)


if __name__ == "__main__":
    raise SystemExit(main())
