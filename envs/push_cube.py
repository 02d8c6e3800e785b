"""ManiSkill3's PushCube-v1 with a failure a lab cares about: pushing the cube off the edge.

The task is ManiSkill's own (push the blue cube into the target in front of it), registered as
`PushCubeEdge-v1` with the cube and the target placed `SHIFT_BACK` closer to the robot (so that
the Panda can reach past the target at table height: it stops at about x = 0.18). What this
module adds is the failure label and the policies that record data and drive evaluation:

- `EdgeLabel`, a gymnasium wrapper that puts ``fail`` into ``info`` (so that `RecordEpisode`
  records it per step): the cube's centre past a line `EDGE_PAST_GOAL` beyond the target's
  centre, where a real bench would end. ``edge_gap`` is the distance left to that line.
- `ScriptedPusher`, a waypoint policy on privileged state (`pd_ee_delta_pos`, 4-D: TCP motion
  and gripper): behind the cube, down to the table, push along +x to a stop point, back up.
  The stop point is drawn per episode around the target; past about `EDGE_PAST_GOAL` the push
  carries the cube over the edge (a failure), short of it the push succeeds. With `noise` and
  `p_random` (random segments) it is the data policy.

Control at 10 Hz, one 64 x 64 camera looking down on the bench (the stock base camera moved
through ManiSkill's `sensor_configs`, so the cube and the edge region are in view), the stock
Panda without a wrist camera. Imports nothing of ours beyond envs.recording.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import gymnasium as gym
import numpy as np

from envs.recording import Perturbation, ScriptedPolicy, Split, record_split, recorder_main

ENV_ID = "PushCubeEdge-v1"
CONTROL_MODE = "pd_ee_delta_pos"
IMAGE_SIZE = 64
CONTROL_FREQ = 10
MAX_STEPS = 60
EDGE_PAST_GOAL = 0.04
"""Metres past the target's centre where the bench ends (success needs the cube's centre within
the target's radius 0.1 of its centre, so 14 cm of the push's length are safe)."""
SHIFT_BACK = 0.15
"""Metres the cube and the target are moved towards the robot from the stock layout."""
CAMERA_EYE = (0.0, 0.0, 0.5)
CAMERA_TARGET = (0.01, 0.0, 0.0)
CAMERA_FOV = 1.2
"""Looking down on x in about [-0.33, 0.35]: the cube's start region, the target and the edge
(a 4 cm cube is about 4 pixels at 64 x 64)."""
HALF = 0.02
RANDOM_SPAN = 0.4
"""The data policy's random segments move up to this action norm per axis."""
ACTION_SCALE = 0.1
"""Metres of commanded TCP motion per unit action (ManiSkill's Panda pd_ee_delta_pos)."""


def _np(x: Any) -> np.ndarray:
    return np.asarray(x.cpu().numpy() if hasattr(x, "cpu") else x, dtype=np.float64)


class EdgeLabel(gym.Wrapper):
    """info["fail"]: the cube's centre is past the edge line (x > goal x + EDGE_PAST_GOAL)."""

    def __init__(self, env: gym.Env, past_goal: float = EDGE_PAST_GOAL) -> None:
        super().__init__(env)
        self.past_goal = past_goal

    def edge_x(self) -> float:
        return float(_np(self.env.unwrapped.goal_region.pose.p)[0, 0] + self.past_goal)

    def _label(self, info: dict[str, Any]) -> dict[str, Any]:
        import torch

        gap = self.edge_x() - float(_np(self.env.unwrapped.obj.pose.p)[0, 0])
        info["fail"] = torch.tensor([gap < 0])
        info["edge_gap"] = gap
        return info

    def reset(self, **kw: Any) -> tuple[Any, dict[str, Any]]:
        obs, info = self.env.reset(**kw)
        return obs, self._label(info)

    def step(self, action: Any) -> tuple[Any, Any, Any, Any, dict[str, Any]]:
        obs, rew, term, trunc, info = self.env.step(action)
        return obs, rew, term, trunc, self._label(info)


_REGISTERED = False


def _register() -> None:
    """PushCubeEdge-v1: the stock task with the cube and target SHIFT_BACK towards the robot."""
    global _REGISTERED
    if _REGISTERED:
        return
    import mani_skill.envs  # noqa: F401  (registers the stock tasks)
    import torch
    from mani_skill.envs.tasks.tabletop.push_cube import PushCubeEnv
    from mani_skill.utils.registration import register_env
    from mani_skill.utils.structs import Pose

    class PushCubeEdgeEnv(PushCubeEnv):
        def _initialize_episode(self, env_idx: torch.Tensor, options: dict) -> None:
            super()._initialize_episode(env_idx, options)
            back = torch.tensor([SHIFT_BACK, 0.0, 0.0], device=self.device)
            for actor in (self.obj, self.goal_region):
                p = actor.pose
                actor.set_pose(Pose.create_from_pq(p=p.p - back, q=p.q))

    register_env(ENV_ID, max_episode_steps=MAX_STEPS)(PushCubeEdgeEnv)
    _REGISTERED = True


def make_env(max_episode_steps: int = MAX_STEPS, obs_mode: str = "rgb",
             control_freq: int = CONTROL_FREQ, **kw: Any) -> gym.Env:
    """The task at 10 Hz with one 64 x 64 downward camera, wrapped with the edge label."""
    from mani_skill.utils import sapien_utils

    _register()
    pose = sapien_utils.look_at(list(CAMERA_EYE), list(CAMERA_TARGET)).raw_pose[0].tolist()
    env = gym.make(ENV_ID, obs_mode=obs_mode, robot_uids="panda", control_mode=CONTROL_MODE,
                   sensor_configs={"width": IMAGE_SIZE, "height": IMAGE_SIZE,
                                   "base_camera": {"pose": pose, "fov": CAMERA_FOV}},
                   sim_backend="cpu", sim_config={"sim_freq": 100, "control_freq": control_freq},
                   max_episode_steps=max_episode_steps, **kw)
    return EdgeLabel(env)


@dataclass(frozen=True)
class PusherConfig:
    stop_low: float = -0.08
    stop_high: float = 0.12
    """Where the push stops, past the target's centre, drawn per episode from U(low, high)
    (metres); past EDGE_PAST_GOAL the cube goes over the edge."""
    push_speed: float = 0.15
    """Action norm while pushing (0.15 = 1.5 cm per 0.1 s step)."""
    gain: float = 0.9
    max_step: float = 0.6
    noise: float = 0.0
    """Std of Gaussian noise added to the position action (data policy)."""
    p_random: float = 0.0
    """Per step, the probability of starting a random segment of 1 to 4 steps (data policy)."""


class ScriptedPusher:
    """Waypoints on privileged state; re-plans from wherever the arm is (after an override)."""

    def __init__(self, config: PusherConfig | None = None) -> None:
        self.config = config or PusherConfig()
        self.rng = np.random.default_rng(0)
        self.stop = 0.0
        self.phase = "behind"
        self.done = False
        self._perturb = Perturbation(self.config.noise, self.config.p_random, RANDOM_SPAN)

    def reset(self, seed: int) -> None:
        c = self.config
        self.rng = np.random.default_rng(seed + 7919)
        self.stop = float(self.rng.uniform(c.stop_low, c.stop_high))
        self.phase, self.done = "behind", False
        self._perturb.reset()

    def state(self, env: gym.Env) -> dict[str, np.ndarray]:
        u = env.unwrapped
        return {"tcp": _np(u.agent.tcp.pose.p)[0], "cube": _np(u.obj.pose.p)[0],
                "goal": _np(u.goal_region.pose.p)[0]}

    def _towards(self, tcp: np.ndarray, target: np.ndarray, cap: float | None = None) -> np.ndarray:
        c = self.config
        v = c.gain * (target - tcp) / ACTION_SCALE
        n = float(np.linalg.norm(v))
        m = c.max_step if cap is None else cap
        return v * (m / n) if n > m else v

    def act(self, env: gym.Env) -> np.ndarray:
        s = self.state(env)
        tcp, cube, goal = s["tcp"], s["cube"], s["goal"]
        behind = np.array([cube[0] - HALF - 0.03, cube[1], 0.06])
        cap = None
        if self.phase == "behind":
            target = behind
            if np.linalg.norm(tcp - target) < 0.015:
                self.phase = "down"
        if self.phase == "down":
            target = np.array([behind[0], cube[1], HALF])
            if tcp[2] < HALF + 0.008:
                self.phase = "push"
        if self.phase == "push":
            stop_x = goal[0] + self.stop
            target = np.array([stop_x - HALF - 0.005, cube[1], HALF])
            cap = self.config.push_speed
            if cube[0] >= stop_x - 0.003 or tcp[0] >= stop_x - HALF - 0.008:
                self.phase = "retract"
        if self.phase == "retract":
            target = np.array([tcp[0] - 0.02, tcp[1], 0.12])
            if tcp[2] > 0.1:
                self.done = True
        act = np.concatenate([self._towards(tcp, target, cap), [-1.0]])
        return self._perturb(act, self.rng)


# -- recording -----------------------------------------------------------------------------------

SPLITS = {
    "train": {"seed": 0, "config": PusherConfig(stop_high=0.2, noise=0.1, p_random=0.08),
              "control_freq": 10},
    "test": {"seed": 500_000, "config": PusherConfig(), "control_freq": 10},
    "shift": {"seed": 600_000, "config": PusherConfig(), "control_freq": 5},
    "calib": {"seed": 700_000, "config": PusherConfig(), "control_freq": 10},
}
"""train: the data policy (what a lab records; its stop points reach further than the nominal
policy's, since its noise and random segments cut many pushes short: about a quarter of its
episodes fail, against about a tenth with the nominal range); test: the nominal policy on seeds
the fit never saw; shift: the nominal policy with control at 5 Hz while the model assumes
10 Hz; calib: the nominal policy on its own seeds, what a lab records of the policy it will
deploy, for the conformal calibration (`fit --calib`)."""


def _finished(_info: dict[str, Any], policy: ScriptedPolicy) -> bool:
    return bool(getattr(policy, "done", False))


def _split(name: str) -> Split:
    spec = SPLITS[name]
    return Split(seed=spec["seed"],
                 make_env=lambda: make_env(control_freq=spec["control_freq"]),
                 make_policy=lambda: ScriptedPusher(spec["config"]), finished=_finished,
                 max_steps=MAX_STEPS, description=f"skeptic ScriptedPusher, {name} split")


def record(out: str, split: str, episodes: int, shard_size: int = 25, failure_tail: int = 5,
           progress: bool = True, worker: tuple[int, int] = (0, 1)) -> list[str]:
    """ManiSkill trajectory files of one split (envs/recording.py)."""
    return record_split(out, split, _split(split), episodes, shard_size, failure_tail, progress,
                        worker)


def main(argv: list[str] | None = None) -> int:
    return recorder_main("python -m envs.push_cube", "Record PushCube-v1 episodes with the edge "
                         "label in ManiSkill's trajectory format.",
                         {name: _split(name) for name in SPLITS}, argv)


if __name__ == "__main__":
    raise SystemExit(main())
