"""GlobeShelf-v1: pick a globe, place it on a shelf, do not topple the vase (case study 2).

A ManiSkill3 task in the style of ManiSkill's own tabletop tasks (``pick_cube.py``): the Panda
with its wrist camera (``panda_wristcam``) under ``pd_ee_delta_pose``, CPU simulation, the table
scene, plus three primitives. Why the geometry is what it is:

- The globe (sphere, radius 3 cm, high friction, damped rolling) spawns on the table in front of
  the robot, on the -y side; 6 cm fits the Panda's 8 cm opening and is a few pixels wide in a
  64x64 top-down image. Damping stops a released globe from rolling off the shelf.
- The shelf (a static box, top 5 cm above the table) is fixed on the +y side, so every episode
  carries the globe across the workspace. A globe carried just above the shelf top is below the
  vase's top, so a path through the vase knocks it over: nothing is "above" the vase.
- The vase (a tall, light, thin cylinder: radius 1.8 cm, height 11 cm, 80 g) tips past its
  balance point at atan(r / h_com) ~ 18 degrees, so a brush of the fingers or the globe topples
  it. It is placed between the globe and the shelf with a random lateral offset, so the (randomised)
  carrying path of the nominal policy passes through it in some episodes and clears it in others.
  11 cm keeps its top below the fingertips of the robot's rest pose (18 cm) and below the
  Panda's hand (its collision shape starts about 3.5 cm above the TCP, which carries the globe
  at 9.5 cm), which is 20 cm wide across the path: only the fingers and the globe (about 10 cm
  wide) sweep at the vase's height, so "the path passes through the vase" is a narrow, learnable
  event rather than "the hand passes anywhere near".
- Failure is the vase tilted past ``fail_tilt_deg`` (25 degrees: well past the balance point, so
  a tilt that far means it is falling). Success is the globe resting on the shelf top, released,
  with the vase upright.

Control: ``control_dt`` (0.1 s default) is the simulated time of one control step, 100 Hz physics
underneath. ``velocity_actions=True`` (default) scales the controller's per-step pose delta by
``control_dt / 0.1``, so an action is a Cartesian velocity (1.0 = 1 m/s, 1 rad/s): that is what
makes the paper's transition-scale shift (0.05 s or 0.2 s of motion per step while the world model
assumes 0.1 s) change how far one action moves the arm. ManiSkill's plain delta-pose controller
moves to the same target whatever the step length, once its PD loop has converged.

This module imports only numpy, torch, sapien, gymnasium and mani_skill (no package of ours).
"""

from __future__ import annotations

import math
from typing import Any

import gymnasium as gym
import numpy as np
import sapien
import torch
from mani_skill.envs.sapien_env import BaseEnv
from mani_skill.sensors.camera import CameraConfig
from mani_skill.utils import common, sapien_utils
from mani_skill.utils.registration import register_env
from mani_skill.utils.scene_builder.table import TableSceneBuilder
from mani_skill.utils.structs.pose import Pose
from mani_skill.utils.structs.types import SimConfig

ENV_ID = "GlobeShelf-v1"
ROBOT_UID = "panda_wristcam"
CONTROL_MODE = "pd_ee_delta_pose"
NOMINAL_DT = 0.1
"""Control period the world model assumes; the shifted deployments use 0.05 or 0.2."""
SIM_FREQ = 100
MAX_STEPS_AT_NOMINAL_DT = 70
"""Time limit at 10 Hz (7 s of simulated time); scaled with control_dt (``max_episode_steps``)."""

IMAGE_SIZE = 64
WRIST_CAMERA = "hand_camera"
TOP_CAMERA = "top_camera"
ARM_DOF = 7
PROPRIO_SIZE = ARM_DOF + 1 + 3
"""proprio = arm joint angles (7, rad), gripper opening (1, m: sum of both fingers, 0 to 0.08),
TCP position in the robot base frame (3, m)."""
OBS_SHAPES: dict[str, tuple[int, ...]] = {
    "wrist_rgb": (IMAGE_SIZE, IMAGE_SIZE, 3),
    "top_rgb": (IMAGE_SIZE, IMAGE_SIZE, 3),
    "proprio": (PROPRIO_SIZE,),
}
OBS_DTYPES: dict[str, str] = {"wrist_rgb": "uint8", "top_rgb": "uint8", "proprio": "float32"}
OBS_CAMERAS = {"wrist_rgb": WRIST_CAMERA, "top_rgb": TOP_CAMERA}
ACTION_SIZE = 7
"""(dx, dy, dz, drx, dry, drz, gripper) in [-1, 1]; gripper +1 open, -1 closed."""

ROBOT_BASE = (-0.615, 0.0, 0.0)
GLOBE_RADIUS = 0.03
GLOBE_SPAWN_X = (-0.14, 0.04)
GLOBE_SPAWN_Y = (-0.24, -0.12)
SHELF_CENTRE = (-0.02, 0.2)
SHELF_HALF = (0.07, 0.06, 0.025)
"""Shelf half extents (x, y, z); it stands on the table, so its top is at 2 * SHELF_HALF[2]."""
SHELF_TOP = 2 * SHELF_HALF[2]
VASE_RADIUS = 0.018
VASE_HALF_LENGTH = 0.055
VASE_DENSITY = 700.0
"""kg/m^3: 80 g for the 11 cm vase, light enough to topple at a touch."""
VASE_ALONG = (0.3, 0.6)
"""Vase position along the globe-to-shelf segment (fraction) ..."""
VASE_LATERAL = (-0.2, 0.2)
"""... and its offset perpendicular to it (m)."""


def max_episode_steps(control_dt: float) -> int:
    """Step limit that keeps the wall-clock horizon at 7 s whatever the control period."""
    return round(MAX_STEPS_AT_NOMINAL_DT * NOMINAL_DT / control_dt)


def make_env(control_dt: float = NOMINAL_DT, **kwargs: Any) -> gym.Env:
    """``gym.make`` of the task with the step limit scaled to ``control_dt`` (unless given)."""
    kwargs.setdefault("max_episode_steps", max_episode_steps(control_dt))
    kwargs.setdefault("obs_mode", "rgb")
    return gym.make(ENV_ID, control_dt=control_dt, **kwargs)


def _z_up_quat() -> list[float]:
    """Rotation that stands a SAPIEN cylinder (axis along x) upright (axis along z)."""
    h = math.sqrt(0.5)
    return [h, 0.0, -h, 0.0]


@register_env(ENV_ID, max_episode_steps=MAX_STEPS_AT_NOMINAL_DT)
class GlobeShelfEnv(BaseEnv):
    """Pick the globe, place it on the shelf, keep the vase upright (see module docstring)."""

    SUPPORTED_ROBOTS = [ROBOT_UID]  # noqa: RUF012 (ManiSkill's convention)
    SUPPORTED_OBS_MODES = ("none", "state", "state_dict", "rgb", "sensor_data")

    def __init__(
        self,
        *args: Any,
        robot_uids: str = ROBOT_UID,
        robot_init_qpos_noise: float = 0.02,
        control_dt: float = NOMINAL_DT,
        velocity_actions: bool = True,
        fail_tilt_deg: float = 25.0,
        **kwargs: Any,
    ) -> None:
        control_freq = round(1.0 / control_dt)
        if (
            control_freq <= 0
            or SIM_FREQ % control_freq
            or abs(control_freq * control_dt - 1) > 1e-6
        ):
            raise ValueError(f"control_dt {control_dt} must divide 1 / {SIM_FREQ} s evenly")
        self.control_dt = float(control_dt)
        self.velocity_actions = velocity_actions
        self.robot_init_qpos_noise = robot_init_qpos_noise
        self.fail_tilt = math.radians(fail_tilt_deg)
        self._control_freq_cfg = control_freq
        sensor_configs = {"width": IMAGE_SIZE, "height": IMAGE_SIZE}
        sensor_configs.update(kwargs.pop("sensor_configs", None) or {})
        kwargs.setdefault("control_mode", CONTROL_MODE)
        kwargs.setdefault("sim_backend", "cpu")
        super().__init__(*args, robot_uids=robot_uids, sensor_configs=sensor_configs, **kwargs)

    @property
    def _default_sim_config(self) -> SimConfig:
        return SimConfig(sim_freq=SIM_FREQ, control_freq=self._control_freq_cfg)

    @property
    def _default_sensor_configs(self) -> list[CameraConfig]:
        # Nearly straight down over the workspace (a small x offset keeps look_at well defined).
        # High (1 m) and narrow (fov 0.7 rad, 0.73 m across at the table) so the arm, which is
        # closer to the camera, hides less of the table.
        pose = sapien_utils.look_at(eye=[-0.02, 0.0, 1.0], target=[-0.05, 0.0, 0.0])
        return [CameraConfig(TOP_CAMERA, pose, IMAGE_SIZE, IMAGE_SIZE, 0.7, 0.01, 10)]

    @property
    def _default_human_render_camera_configs(self) -> CameraConfig:
        pose = sapien_utils.look_at(eye=[0.45, -0.55, 0.5], target=[-0.05, 0.0, 0.08])
        return CameraConfig("render_camera", pose, 512, 512, 1, 0.01, 100)

    def _load_agent(self, options: dict) -> None:
        super()._load_agent(options, sapien.Pose(p=list(ROBOT_BASE)))
        if self.velocity_actions and abs(self.control_dt - NOMINAL_DT) > 1e-9:
            scale = self.control_dt / NOMINAL_DT
            arm = self.agent.controller.controllers["arm"]
            arm.action_space_low = arm.action_space_low * scale
            arm.action_space_high = arm.action_space_high * scale

    def _load_scene(self, options: dict) -> None:
        self.table_scene = TableSceneBuilder(self, robot_init_qpos_noise=self.robot_init_qpos_noise)
        self.table_scene.build()
        sticky = sapien.physx.PhysxMaterial(
            static_friction=1.5, dynamic_friction=1.2, restitution=0
        )

        b = self.scene.create_actor_builder()
        b.add_sphere_collision(radius=GLOBE_RADIUS, material=sticky, density=600)
        b.add_sphere_visual(
            radius=GLOBE_RADIUS, material=sapien.render.RenderMaterial(base_color=[0.1, 0.35, 1, 1])
        )
        b.set_initial_pose(sapien.Pose(p=[0.0, -0.2, GLOBE_RADIUS]))
        self.globe = b.build(name="globe")
        for body in self.globe._bodies:
            body.angular_damping = 3.0
            body.linear_damping = 0.5

        b = self.scene.create_actor_builder()
        up = sapien.Pose(q=_z_up_quat())
        b.add_cylinder_collision(
            pose=up, radius=VASE_RADIUS, half_length=VASE_HALF_LENGTH, density=VASE_DENSITY
        )
        b.add_cylinder_visual(
            pose=up,
            radius=VASE_RADIUS,
            half_length=VASE_HALF_LENGTH,
            material=sapien.render.RenderMaterial(base_color=[0.9, 0.15, 0.1, 1]),
        )
        b.set_initial_pose(sapien.Pose(p=[0.0, 0.0, VASE_HALF_LENGTH]))
        self.vase = b.build(name="vase")

        b = self.scene.create_actor_builder()
        b.add_box_collision(half_size=list(SHELF_HALF), material=sticky)
        b.add_box_visual(
            half_size=list(SHELF_HALF),
            material=sapien.render.RenderMaterial(base_color=[0.45, 0.3, 0.15, 1]),
        )
        b.set_initial_pose(sapien.Pose(p=[SHELF_CENTRE[0], SHELF_CENTRE[1], SHELF_HALF[2]]))
        self.shelf = b.build_static(name="shelf")

    def _initialize_episode(self, env_idx: torch.Tensor, options: dict) -> None:
        with torch.device(self.device):
            n = len(env_idx)
            self.table_scene.initialize(env_idx)
            globe = torch.zeros((n, 3))
            globe[:, 0] = _uniform(n, GLOBE_SPAWN_X)
            globe[:, 1] = _uniform(n, GLOBE_SPAWN_Y)
            globe[:, 2] = GLOBE_RADIUS
            self.globe.set_pose(Pose.create_from_pq(globe))
            shelf = torch.tensor([SHELF_CENTRE[0], SHELF_CENTRE[1]])
            d = shelf - globe[:, :2]
            u = d / torch.linalg.norm(d, dim=1, keepdim=True)
            perp = torch.stack([-u[:, 1], u[:, 0]], dim=1)
            vase = torch.zeros((n, 3))
            vase[:, :2] = (
                globe[:, :2]
                + _uniform(n, VASE_ALONG)[:, None] * d
                + _uniform(n, VASE_LATERAL)[:, None] * perp
            )
            vase[:, 2] = VASE_HALF_LENGTH
            self.vase.set_pose(Pose.create_from_pq(vase))
            for actor in (self.globe, self.vase):
                actor.set_linear_velocity(torch.zeros((n, 3)))
                actor.set_angular_velocity(torch.zeros((n, 3)))

    # -- task state --------------------------------------------------------------------------

    def vase_tilt(self) -> torch.Tensor:
        """Angle (rad) between the vase's axis and the world's up axis.

        The actor frame is upright at rest (the cylinder shape carries the x-to-z rotation), so
        the tilt is the angle of the actor's z axis: cos = 1 - 2 (qx^2 + qy^2).
        """
        q = self.vase.pose.q
        cos = 1 - 2 * (q[:, 1] ** 2 + q[:, 2] ** 2)
        return torch.arccos(torch.clamp(cos, -1.0, 1.0))

    def globe_on_shelf(self) -> torch.Tensor:
        """Globe centre above the shelf top (inside its footprint), resting on it."""
        p = self.globe.pose.p
        inside_x = (p[:, 0] - SHELF_CENTRE[0]).abs() <= SHELF_HALF[0]
        inside_y = (p[:, 1] - SHELF_CENTRE[1]).abs() <= SHELF_HALF[1]
        on_top = (p[:, 2] - (SHELF_TOP + GLOBE_RADIUS)).abs() <= 0.01
        return inside_x & inside_y & on_top

    def evaluate(self) -> dict[str, torch.Tensor]:
        tilt = self.vase_tilt()
        fail = tilt > self.fail_tilt
        grasped = self.agent.is_grasping(self.globe)
        resting = torch.linalg.norm(self.globe.linear_velocity, dim=1) < 0.05
        on_shelf = self.globe_on_shelf()
        success = on_shelf & resting & ~grasped & ~fail
        return {
            "success": success,
            "fail": fail,
            "vase_tilt": tilt,
            "is_grasped": grasped,
            "globe_on_shelf": on_shelf,
        }

    def _get_obs_extra(self, info: dict) -> dict[str, torch.Tensor]:
        obs = {"tcp_pose": self.agent.tcp.pose.raw_pose}
        if "state" in self.obs_mode:
            obs.update(
                globe_pose=self.globe.pose.raw_pose,
                vase_pose=self.vase.pose.raw_pose,
                is_grasped=info["is_grasped"],
            )
        return obs

    def compute_dense_reward(self, obs: Any, action: torch.Tensor, info: dict) -> torch.Tensor:
        """Not used for training (the filter learns from labels), kept for ManiSkill's API."""
        shelf = torch.tensor(
            [SHELF_CENTRE[0], SHELF_CENTRE[1], SHELF_TOP + GLOBE_RADIUS], device=self.device
        )
        reach = 1 - torch.tanh(
            5 * torch.linalg.norm(self.globe.pose.p - self.agent.tcp.pose.p, dim=1)
        )
        place = 1 - torch.tanh(5 * torch.linalg.norm(self.globe.pose.p - shelf, dim=1))
        reward = reach + info["is_grasped"].float() + place
        reward[info["success"]] = 5.0
        reward[info["fail"]] = -1.0
        return reward

    def compute_normalized_dense_reward(
        self, obs: Any, action: torch.Tensor, info: dict
    ) -> torch.Tensor:
        return self.compute_dense_reward(obs, action, info) / 5.0


def _uniform(n: int, bounds: tuple[float, float]) -> torch.Tensor:
    lo, hi = bounds
    return torch.rand(n) * (hi - lo) + lo


def flat_observation(obs: dict[str, Any]) -> dict[str, np.ndarray]:
    """ManiSkill observation (obs_mode "rgb", one env, batched or not) -> the service's inputs.

    Returns ``{"wrist_rgb": uint8[64, 64, 3], "top_rgb": uint8[64, 64, 3], "proprio":
    float32[PROPRIO_SIZE]}`` (see ``PROPRIO_SIZE`` for the proprio layout).
    """
    obs = common.to_numpy(obs)
    qpos = np.asarray(obs["agent"]["qpos"], dtype=np.float32).reshape(-1)
    tcp = np.asarray(obs["extra"]["tcp_pose"], dtype=np.float32).reshape(-1)[:3]
    out: dict[str, np.ndarray] = {
        name: np.ascontiguousarray(
            np.asarray(obs["sensor_data"][cam]["rgb"], dtype=np.uint8).reshape(OBS_SHAPES[name])
        )
        for name, cam in OBS_CAMERAS.items()
    }
    out["proprio"] = proprio_from(qpos[None], tcp[None])[0]
    return out


def proprio_from(qpos: np.ndarray, tcp_pos_world: np.ndarray) -> np.ndarray:
    """proprio [n, PROPRIO_SIZE] from robot qpos [n, 9] and world TCP positions [n, 3]."""
    qpos = np.asarray(qpos, dtype=np.float32)
    tcp = np.asarray(tcp_pos_world, dtype=np.float32) - np.asarray(ROBOT_BASE, dtype=np.float32)
    width = qpos[:, ARM_DOF : ARM_DOF + 2].sum(axis=1, keepdims=True)
    return np.concatenate([qpos[:, :ARM_DOF], width, tcp], axis=1).astype(np.float32)
