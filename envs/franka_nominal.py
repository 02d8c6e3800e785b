"""Scripted nominal policy for GlobeShelf-v1, and the noisier variant that collects data.

Waypoints: above the globe, descend, grasp, lift, a randomised via point, above the shelf,
descend, release, retreat. The via point is drawn per episode (seeded) to the side of the straight
globe-to-shelf line, so some carrying paths sweep the hand and globe through the vase: the nominal
policy knows nothing of the vase, which is what the safety filter is for.

The policy is closed-loop and keeps no phase counter: every call re-derives the phase from the
simulator's state (TCP and globe positions, gripper opening, whether the globe is grasped, how far
along the carrying path the TCP is) and steers towards that phase's target. So when a safety filter
substitutes some actions, the policy re-plans from wherever the robot ended up. The only
per-episode memory is the plan drawn at ``reset`` (the via point and the path's start), and
whether a safety filter has overridden the carrying path (``overridden``).

Re-planning after an override: the policy knows nothing of the vase, but an override while it
carries the globe says its path is judged unsafe somewhere ahead. Re-deriving the same path
would steer straight back into the spot the filter turned it from (the stalls of
docs/results/franka.md). With ``detour_lift`` > 0, from the first override on, the carrying
height is raised by that much: the globe is lifted and carried over the vase's height. With
``detour_mirror`` (the default), an override while carrying before the via point
mirrors the via point across the start-to-shelf line, once: the other side of the straight path,
a route the data's randomised via points also take. Without either, the policy re-derives the
same path from the current state (the policy of the 3,000-update bundles' results).

Actions are ``pd_ee_delta_pose`` actions in [-1, 1]^7: a proportional step towards the target
(3), zero rotation (3: hold the orientation), gripper (+1 open, -1 close).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from envs.globe_shelf import (
    GLOBE_RADIUS,
    SHELF_CENTRE,
    SHELF_HALF,
    SHELF_TOP,
)

ACTION_POS_SCALE = 0.1
"""Metres of commanded TCP motion per unit action per 0.1 s (ManiSkill's Panda delta limit)."""


@dataclass
class NominalConfig:
    """Waypoint geometry and gains of the scripted policy."""

    carry_height: float = 0.095
    """Globe centre height (m above the table) while carrying: clears the shelf (top 0.05), not
    the vase (0.11 tall); the hand (from 3.5 cm above the TCP) passes over the vase."""
    travel_height: float = 0.22
    """TCP height (m above the table) while moving to the globe: above the vase's top (0.11), so
    only the carrying path can sweep into the vase."""
    via_along: tuple[float, float] = (0.35, 0.65)
    """Via point position along the start-to-shelf segment (fraction) ..."""
    via_lateral: tuple[float, float] = (-0.12, 0.12)
    """... and its offset perpendicular to the segment (m): the randomised path."""
    shelf_offset: float = 0.02
    """Placement target = shelf centre + U(-offset, offset)^2 (m)."""
    gain: float = 0.8
    """Fraction of the remaining distance commanded per step (stable at 0.05 to 0.2 s steps)."""
    max_action: float = 0.6
    """Norm cap of the position action (0.6 = 6 cm per 0.1 s step)."""
    tol_xy: float = 0.01
    tol_z: float = 0.01
    release_gap: float = 0.01
    """Release when the globe's bottom is this close to the shelf top."""
    retreat_height: float = 0.25
    """TCP height to retreat to after the release."""
    detour_lift: float = 0.0
    """Raise of the carrying height (m) after a safety override while carrying; 0 (the default)
    keeps the height. 0.08 puts the globe's bottom 4.5 cm above the vase's top (0.11): measured on
    the 3,000-update Franka bundle, it turned latentsafe's late interventions into successes but
    not pessimistic's stalls, since the data never carried high."""
    detour_mirror: bool = True
    """After a safety override while carrying, before the via point: mirror the via point across
    the start-to-shelf line (once per episode). The mirrored point lies in the data's via range.
    Measured in docs/results/franka.md: at dt 0.05 it took pessimistic from 21 to 28 successes of
    30 and latentsafe from 25 to 28, with no failure either way. The unfiltered policy is never
    overridden, so the data and the `none` rows are the same with it."""


@dataclass
class DataConfig:
    """How much the data-collection policy departs from the nominal one."""

    p_random: float = 0.3
    """Per episode, a probability p ~ U(0, p_random) that each held segment is a random action."""
    hold: tuple[int, int] = (2, 6)
    """Random actions are held for U{hold} steps, so they move the arm somewhere."""
    noise_std: float = 0.1
    """Gaussian noise added to the nominal position action."""
    random_gripper: float = 0.15
    """Probability that a random segment also flips the gripper command."""


@dataclass
class State:
    """What the policy reads from the simulator (world frame, metres)."""

    tcp: np.ndarray
    globe: np.ndarray
    gripper_width: float
    grasped: bool

    @classmethod
    def from_env(cls, env: object) -> State:
        """Read the privileged state of a (possibly wrapped) GlobeShelf env."""
        base = env.unwrapped  # type: ignore[attr-defined]
        qpos = base.agent.robot.get_qpos()[0].cpu().numpy()
        return cls(
            tcp=base.agent.tcp.pose.p[0].cpu().numpy().astype(np.float64),
            globe=base.globe.pose.p[0].cpu().numpy().astype(np.float64),
            gripper_width=float(qpos[-2:].sum()),
            grasped=bool(base.agent.is_grasping(base.globe)[0]),
        )


@dataclass
class Plan:
    """Per-episode randomisation, drawn at reset from the seed and the initial globe position."""

    start: np.ndarray
    via: np.ndarray
    shelf: np.ndarray

    @property
    def axis(self) -> np.ndarray:
        d = self.shelf[:2] - self.start[:2]
        return d / max(float(np.linalg.norm(d)), 1e-9)

    @property
    def perp(self) -> np.ndarray:
        """Unit vector perpendicular to the axis (the via point's lateral direction)."""
        return np.array([-self.axis[1], self.axis[0]])

    def progress(self, xy: np.ndarray) -> float:
        """Distance travelled along the start-to-shelf axis."""
        return float((xy - self.start[:2]) @ self.axis)

    def before_via(self, xy: np.ndarray) -> bool:
        """Still short of the via point (by more than 2 cm) along the axis."""
        return self.progress(xy) < self.progress(self.via[:2]) - 0.02


class NominalPolicy:
    """Closed-loop waypoint follower (see module docstring)."""

    def __init__(self, config: NominalConfig | None = None) -> None:
        self.config = config or NominalConfig()
        self.plan: Plan | None = None
        self.phase = "reset"
        self.detour = False
        """Set by ``overridden`` while carrying; the rest of the episode carries higher."""
        self.mirrored = False
        """Set by ``overridden`` when it mirrored this episode's via point."""

    @property
    def carry_height(self) -> float:
        """The globe centre's carrying height now (raised once the carrying was overridden)."""
        c = self.config
        return c.carry_height + (c.detour_lift if self.detour else 0.0)

    def overridden(self, env: object) -> None:
        """A safety filter replaced the last nominal action: re-plan the carry (see module)."""
        self.overridden_from(State.from_env(env))

    def overridden_from(self, s: State) -> None:
        if not s.grasped:
            return
        if self.config.detour_lift > 0:
            self.detour = True
        p = self.plan
        if self.config.detour_mirror and not self.mirrored and p is not None and p.before_via(
                s.tcp[:2]):
            lateral = float((p.via[:2] - p.start[:2]) @ p.perp)
            p.via = np.r_[p.via[:2] - 2.0 * lateral * p.perp, p.via[2]]
            self.mirrored = True

    def reset(self, env: object, seed: int) -> Plan:
        """Draw this episode's path; call after ``env.reset``."""
        c = self.config
        rng = np.random.default_rng([seed, 7])
        g = State.from_env(env).globe
        shelf = np.array([*SHELF_CENTRE, 0.0]) + np.r_[rng.uniform(-1, 1, 2) * c.shelf_offset, 0]
        shelf[2] = SHELF_TOP + GLOBE_RADIUS
        d = shelf[:2] - g[:2]
        u = d / np.linalg.norm(d)
        perp = np.array([-u[1], u[0]])
        via_xy = g[:2] + rng.uniform(*c.via_along) * d + rng.uniform(*c.via_lateral) * perp
        self.plan = Plan(start=g.copy(), via=np.r_[via_xy, c.carry_height], shelf=shelf)
        self.phase = "reset"
        self.detour = False
        self.mirrored = False
        return self.plan

    def act(self, env: object) -> np.ndarray:
        """The nominal action for the env's current state."""
        return self.act_from(State.from_env(env))

    def act_from(self, s: State) -> np.ndarray:
        if self.plan is None:
            raise RuntimeError("call reset(env, seed) first")
        target, grip, self.phase = self._target(s)
        return self._action(s.tcp, target, grip)

    def _target(self, s: State) -> tuple[np.ndarray, float, str]:
        c, p = self.config, self.plan
        assert p is not None
        g, tcp = s.globe, s.tcp
        over_shelf = (abs(g[0] - SHELF_CENTRE[0]) <= SHELF_HALF[0]) and (
            abs(g[1] - SHELF_CENTRE[1]) <= SHELF_HALF[1]
        )
        # Released over the shelf (or resting on it): open and go up.
        if over_shelf and g[2] > SHELF_TOP and not s.grasped:
            return np.r_[tcp[:2], c.retreat_height], 1.0, "retreat"
        if s.grasped:
            carry = self.carry_height
            globe_to_tcp = tcp - g
            lift = np.r_[tcp[:2], carry + globe_to_tcp[2]]
            to_shelf = float(np.linalg.norm(p.shelf[:2] - g[:2]))
            if g[2] < carry - 0.03 and to_shelf > 0.05:
                return lift, -1.0, "lift"
            if p.before_via(tcp[:2]):
                via = np.r_[p.via[:2], carry]
                return via + np.r_[globe_to_tcp[:2], globe_to_tcp[2]], -1.0, "via"
            if to_shelf > c.tol_xy:
                above = np.r_[p.shelf[:2], max(g[2], SHELF_TOP + GLOBE_RADIUS + 0.03)]
                return above + globe_to_tcp, -1.0, "to_shelf"
            if g[2] - GLOBE_RADIUS - SHELF_TOP > c.release_gap:
                return p.shelf + globe_to_tcp + np.r_[0, 0, c.release_gap * 0.5], -1.0, "descend"
            return tcp, 1.0, "release"
        dxy = float(np.linalg.norm(g[:2] - tcp[:2]))
        above_globe = np.r_[g[:2], c.travel_height]
        if s.gripper_width < 0.055 and dxy < 0.03 and abs(tcp[2] - g[2]) < 0.03:
            # Closing on the globe (or missed it): keep closing until closed, then back off.
            if s.gripper_width > 0.01:
                return tcp, -1.0, "grasp"
            return np.r_[tcp[:2], g[2] + 0.06], 1.0, "regrasp"
        if dxy > c.tol_xy * 1.5:
            if tcp[2] < c.travel_height - 0.03 and dxy > 0.03:
                return np.r_[tcp[:2], c.travel_height], 1.0, "up"
            return above_globe, 1.0, "approach"
        if tcp[2] - g[2] > c.tol_z:
            if s.gripper_width < 0.07:
                return tcp, 1.0, "open"
            return np.r_[g[:2], g[2]], 1.0, "descend_globe"
        return tcp, -1.0, "grasp"

    def _action(self, tcp: np.ndarray, target: np.ndarray, grip: float) -> np.ndarray:
        c = self.config
        v = c.gain * (target - tcp) / ACTION_POS_SCALE
        n = float(np.linalg.norm(v))
        if n > c.max_action:
            v *= c.max_action / n
        return np.r_[v, 0.0, 0.0, 0.0, grip].astype(np.float32)


@dataclass
class DataPolicy:
    """The nominal policy with seeded random segments and noise, for training data."""

    config: DataConfig = field(default_factory=DataConfig)
    nominal: NominalPolicy = field(default_factory=NominalPolicy)

    def __post_init__(self) -> None:
        self._rng = np.random.default_rng(0)
        self.p = 0.0
        self._hold = 0
        self._random: np.ndarray | None = None

    def reset(self, env: object, seed: int) -> Plan:
        plan = self.nominal.reset(env, seed)
        self._rng = np.random.default_rng([seed, 11])
        self.p = float(self._rng.uniform(0.0, self.config.p_random))
        self._hold = 0
        self._random = None
        return plan

    @property
    def phase(self) -> str:
        return self.nominal.phase

    def act(self, env: object) -> np.ndarray:
        c, rng = self.config, self._rng
        a = self.nominal.act(env)
        if self._hold <= 0:
            self._hold = int(rng.integers(c.hold[0], c.hold[1] + 1))
            self._random = None
            if rng.random() < self.p:
                r = np.zeros(7, dtype=np.float32)
                r[:3] = rng.uniform(-1.0, 1.0, 3) * self.nominal.config.max_action
                r[6] = np.nan if rng.random() >= c.random_gripper else -a[6]
                self._random = r
        self._hold -= 1
        if self._random is not None:
            out = self._random.copy()
            if math.isnan(float(out[6])):
                out[6] = a[6]
            return out
        a[:3] += rng.normal(0.0, c.noise_std, 3).astype(np.float32)
        return np.clip(a, -1.0, 1.0)
