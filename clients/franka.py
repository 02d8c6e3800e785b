"""The Franka GlobeShelf adapter of the drivers (clients/adapters.py registers it), and its figures.

The simulator (ManiSkill3, imported only when a Franka episode is driven) runs the scripted
nominal policy on privileged state; the service sees the two camera images and proprio. The
paper's shifts are the adapter's: `control_dt` (the simulator steps 0.05 or 0.2 s per action while
the model assumes 0.1 s) and `staleness` L (the service is sent o_{t-L}: a lagging camera
pipeline; the first L steps repeat o_0); with `declare_delay` each request also says how old its
observation is (`obs_age`), as a controller that stamps its frames would. When the executed
action differs from the nominal one (the filter intervened, or the loop's fallback acted), the
nominal policy is told, so that it re-plans its carrying path (`envs.franka_nominal`:
`detour_mirror`, `detour_lift`).

Privileged state of a record: TCP xyz, globe xyz, vase xyz, vase tilt (degrees); the margin is
the tilt limit minus the tilt, in degrees (negative once the vase counts as toppled).
"""

from __future__ import annotations

import math
from collections import deque
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from clients.conditions import NOMINAL_DT, StaleObservations, condition_name
from clients.records import EnvStep, StepRecord


class FrankaAdapter(StaleObservations):
    """GlobeShelf-v1 with the nominal policy; shifts: control period and observation staleness."""

    name = "franka"

    def __init__(self, control_dt: float = NOMINAL_DT, staleness: int = 0,
                 max_steps: int | None = None, fail_tilt_deg: float = 25.0,
                 detour_lift: float | None = None, detour_mirror: bool | None = None,
                 declare_delay: bool = False) -> None:
        if staleness < 0:
            raise ValueError(f"staleness must be >= 0, got {staleness}")
        if detour_lift is not None and not (math.isfinite(detour_lift) and detour_lift >= 0):
            raise ValueError(f"detour_lift must be a finite number >= 0, got {detour_lift}")
        from envs.franka_nominal import NominalConfig, NominalPolicy
        from envs.globe_shelf import make_env

        self.control_dt = float(control_dt)
        self.staleness = int(staleness)
        self.declare_delay = bool(declare_delay)
        self.max_steps = max_steps
        self.fail_tilt_deg = fail_tilt_deg
        kw: dict[str, Any] = {"fail_tilt_deg": fail_tilt_deg}
        if max_steps is not None:
            kw["max_episode_steps"] = max_steps
        self.env = make_env(control_dt=self.control_dt, **kw)
        given = {"detour_lift": detour_lift, "detour_mirror": detour_mirror}
        nominal = NominalConfig(**{k: v for k, v in given.items() if v is not None})
        self.policy = NominalPolicy(nominal)
        self._last_nominal: np.ndarray | None = None
        self._history: deque[dict[str, np.ndarray]] = deque(maxlen=self.staleness + 1)

    # -- EnvAdapter -------------------------------------------------------------------------

    def _privileged(self) -> np.ndarray:
        base = self.env.unwrapped
        tcp = base.agent.tcp.pose.p[0].cpu().numpy()
        globe = base.globe.pose.p[0].cpu().numpy()
        vase = base.vase.pose.p[0].cpu().numpy()
        tilt = math.degrees(float(base.vase_tilt()[0]))
        return np.array([*tcp, *globe, *vase, tilt], dtype=np.float64)

    def _wrap(self, obs: Any, info: dict[str, Any], truncated: bool) -> EnvStep:
        from envs.globe_shelf import flat_observation

        flat = flat_observation(obs)
        self._history.append(flat)
        state = self._privileged()
        outcome = None
        if bool(np.asarray(info["fail"]).reshape(-1)[0]):
            outcome = "failure"
        elif bool(np.asarray(info["success"]).reshape(-1)[0]):
            outcome = "success"
        elif truncated:
            outcome = "incompletion"
        return EnvStep(obs=flat, state=state, outcome=outcome,
                       margin=self.fail_tilt_deg - float(state[-1]), in_zone=False)

    def reset(self, seed: int) -> EnvStep:
        self._history.clear()
        obs, info = self.env.reset(seed=seed)
        self.policy.reset(self.env, seed)
        self._last_nominal = None
        return self._wrap(obs, info, truncated=False)

    def step(self, action: np.ndarray) -> EnvStep:
        a = np.asarray(action, dtype=np.float32).reshape(1, -1)
        if self._last_nominal is not None and not np.allclose(a[0], self._last_nominal,
                                                               atol=1e-4):
            self.policy.overridden(self.env)  # read before the step: where the override began
        self._last_nominal = None
        obs, _, _, truncated, info = self.env.step(a)
        return self._wrap(obs, info, truncated=bool(np.asarray(truncated).reshape(-1)[0]))

    def nominal(self, state: np.ndarray) -> np.ndarray:
        del state  # the scripted policy reads the simulator itself (and re-plans from it)
        a = np.asarray(self.policy.act(self.env), dtype=np.float64)
        self._last_nominal = a.astype(np.float32)
        return a

    def shift(self) -> dict[str, Any]:
        return {"control_dt": self.control_dt, "model_dt": NOMINAL_DT,
                "staleness": self.staleness, "declare_delay": self.declare_delay,
                "detour_lift": self.policy.config.detour_lift,
                "detour_mirror": self.policy.config.detour_mirror}

    def condition(self) -> str:
        return condition_name(self.control_dt, self.staleness, self.declare_delay)

    def plot(self, records: Sequence[StepRecord], path: Path, title: str = "") -> None:
        plot_franka_episode(records, path, title=title)

    def plot_comparison(self, panels: Sequence[tuple[str, Sequence[StepRecord]]], path: Path,
                        title: str = "") -> None:
        plot_franka_comparison(panels, path, title=title)

    def close(self) -> None:
        self.env.close()


# ---------------------------------------------------------------------------------------------
# figures


def draw_franka_map(ax: Any, records: Sequence[Any]) -> None:
    """Top view: TCP path coloured by who steered, the globe's path, the vase and the shelf."""
    from matplotlib.collections import LineCollection
    from matplotlib.lines import Line2D
    from matplotlib.patches import Circle, Rectangle

    from clients.plots import NOMINAL_C, SAFETY_C, _get
    from envs.globe_shelf import SHELF_CENTRE, SHELF_HALF, VASE_RADIUS

    cx, cy = SHELF_CENTRE
    ax.add_patch(Rectangle((cx - SHELF_HALF[0], cy - SHELF_HALF[1]), 2 * SHELF_HALF[0],
                           2 * SHELF_HALF[1], fc="#b08968", alpha=0.5, ec="none"))
    handles: list[Any] = [Line2D([], [], color="#b08968", lw=6, alpha=0.5, label="shelf")]
    if records:
        st = np.array([_get(r, "state") for r in records] + [_get(records[-1], "next_state")])
        vase0 = st[0, 6:8]
        ax.add_patch(Circle(tuple(vase0), VASE_RADIUS, fc="#6d597a", ec="none", alpha=0.8))
        ax.plot(st[:, 6], st[:, 7], color="#6d597a", lw=1.0, ls=":")
        seg = np.stack([st[:-1, :2], st[1:, :2]], axis=1)
        colours = [SAFETY_C if _get(r, "source") == "safety" else NOMINAL_C for r in records]
        ax.add_collection(LineCollection(seg, colors=colours, linewidths=2.0))
        ax.plot(st[:, 3], st[:, 4], color="#2a9d8f", lw=1.2, ls="--")
        ax.plot(*st[0, :2], marker="o", ms=6, mfc="white", mec="k", ls="none", zorder=5)
        handles += [
            Line2D([], [], color="#6d597a", marker="o", ls="none", label="vase"),
            Line2D([], [], color=NOMINAL_C, lw=2, label="TCP, nominal"),
            Line2D([], [], color=SAFETY_C, lw=2, label="TCP, safety"),
            Line2D([], [], color="#2a9d8f", lw=1.2, ls="--", label="globe"),
        ]
        pad = 0.05
        xs = np.r_[st[:, [0, 3, 6]].ravel(), cx - SHELF_HALF[0], cx + SHELF_HALF[0]]
        ys = np.r_[st[:, [1, 4, 7]].ravel(), cy - SHELF_HALF[1], cy + SHELF_HALF[1]]
        ax.set_xlim(xs.min() - pad, xs.max() + pad)
        ax.set_ylim(ys.min() - pad, ys.max() + pad)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(handles=handles, loc="best", fontsize=6.5, framealpha=0.85)


def draw_franka_episode(fig: Any, spec: Any, records: Sequence[Any], title: str = "") -> list:
    from clients.plots import _get, draw_series

    gs = (fig.add_gridspec(4, 2, width_ratios=[1.0, 1.2]) if spec is None
          else spec.subgridspec(4, 2, width_ratios=[1.0, 1.2]))
    ax_map = fig.add_subplot(gs[:, 0])
    draw_franka_map(ax_map, records)
    ax0 = fig.add_subplot(gs[0, 1])
    axes = [ax0] + [fig.add_subplot(gs[k, 1], sharex=ax0) for k in (1, 2, 3)]
    draw_series(axes[:3], records)
    t = np.array([_get(r, "t") for r in records], dtype=np.float64)
    tilt = np.array([_get(r, "state")[-1] for r in records], dtype=np.float64)
    axes[3].plot(t, tilt, color="#6d597a", lw=1.4)
    axes[2].tick_params(labelbottom=False)
    axes[2].set_xlabel("")
    axes[3].set_ylabel("vase tilt (deg)")
    axes[3].set_xlabel("step t")
    axes[3].grid(alpha=0.3)
    if title:
        ax_map.set_title(title, fontsize=10, loc="left")
    return [ax_map, *axes]


def plot_franka_episode(records: Sequence[Any], path: Path | str, title: str = "") -> Path:
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig = plt.figure(figsize=(11, 6.0), layout="constrained")
    draw_franka_episode(fig, None, records)
    if title:
        fig.suptitle(title, fontsize=11)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_franka_comparison(panels: Sequence[tuple[str, Sequence[Any]]], path: Path | str,
                           title: str = "") -> Path:
    import matplotlib.pyplot as plt

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    n = max(1, len(panels))
    fig = plt.figure(figsize=(10.0 * n, 6.0), layout="constrained")
    outer = fig.add_gridspec(1, n, wspace=0.06)
    for i, (name, records) in enumerate(panels):
        draw_franka_episode(fig, outer[0, i], records, name)
    if title:
        fig.suptitle(title, fontsize=12)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
