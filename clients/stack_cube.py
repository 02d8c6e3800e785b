"""The StackCube adapter of the drivers (clients/adapters.py registers it as `stack_cube`).

ManiSkill3's stock StackCube-v1 with the knock label (envs/stack_cube.py): the scripted stacker
drives on privileged state, the service sees the 64 x 64 base camera and the arm's joint
positions (`state`), as the bundle `python -m training fit` built from the recorded episodes
expects. Shifts: `control_dt` (the simulator steps 0.2 s per action while the model assumes
0.1 s) and `staleness` L (the service is sent o_{t-L}). The stacker re-plans from the simulator
state every step, so an override needs no notice.

Privileged state of a record: TCP xyz, cube A xyz, cube B xyz, cube B's horizontal shift (m);
the margin is the knock limit minus that shift (negative once B counts as knocked).
"""

from __future__ import annotations

from collections import deque
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from clients.conditions import NOMINAL_DT, StaleObservations, condition_name
from clients.records import EnvStep, StepRecord


class StackCubeAdapter(StaleObservations):
    name = "stack_cube"

    def __init__(self, control_dt: float = NOMINAL_DT, staleness: int = 0,
                 max_steps: int | None = None, declare_delay: bool = False) -> None:
        if staleness < 0:
            raise ValueError(f"staleness must be >= 0, got {staleness}")
        freq = round(1.0 / control_dt)
        if freq < 1 or 100 % freq or abs(freq * control_dt - 1) > 1e-6:
            raise ValueError(f"control_dt {control_dt} must divide 1/100 s evenly")
        from envs.stack_cube import KNOCK_SHIFT, MAX_STEPS, ScriptedStacker, make_env

        self.control_dt = float(control_dt)
        self.staleness = int(staleness)
        self.declare_delay = bool(declare_delay)
        self.knock = KNOCK_SHIFT
        self.env = make_env(max_episode_steps=max_steps or MAX_STEPS, control_freq=freq)
        self.policy = ScriptedStacker()
        self._history: deque[dict[str, np.ndarray]] = deque(maxlen=self.staleness + 1)

    def _wrap(self, obs: Any, info: dict[str, Any], truncated: bool) -> EnvStep:
        flat = {"base_camera": np.asarray(obs["sensor_data"]["base_camera"]["rgb"][0].cpu(),
                                          dtype=np.uint8),
                "state": np.asarray(obs["agent"]["qpos"][0].cpu(), dtype=np.float32)}
        self._history.append(flat)
        s = self.policy.state(self.env)
        shift = float(info["cube_b_shift"])
        outcome = None
        if bool(np.asarray(info["fail"]).reshape(-1)[0]):
            outcome = "failure"
        elif bool(np.asarray(info["success"]).reshape(-1)[0]):
            outcome = "success"
        elif truncated:
            outcome = "incompletion"
        state = np.array([*s["tcp"], *s["a"], *s["b"], shift], dtype=np.float64)
        return EnvStep(obs=flat, state=state, outcome=outcome, margin=self.knock - shift,
                       in_zone=False)

    def reset(self, seed: int) -> EnvStep:
        self._history.clear()
        obs, info = self.env.reset(seed=seed)
        self.policy.reset(seed)
        return self._wrap(obs, info, truncated=False)

    def step(self, action: np.ndarray) -> EnvStep:
        obs, _, _, truncated, info = self.env.step(np.asarray(action, np.float32).reshape(1, -1))
        return self._wrap(obs, info, truncated=bool(np.asarray(truncated).reshape(-1)[0]))

    def nominal(self, state: np.ndarray) -> np.ndarray:
        del state  # the stacker reads the simulator itself
        return np.asarray(self.policy.act(self.env), dtype=np.float64)

    def shift(self) -> dict[str, Any]:
        return {"control_dt": self.control_dt, "model_dt": NOMINAL_DT,
                "staleness": self.staleness, "declare_delay": self.declare_delay}

    def condition(self) -> str:
        return condition_name(self.control_dt, self.staleness, self.declare_delay)

    def plot(self, records: Sequence[StepRecord], path: Path, title: str = "") -> None:
        plot_stack_cube_episode(records, path, title)

    def plot_comparison(self, panels: Sequence[tuple[str, Sequence[StepRecord]]], path: Path,
                        title: str = "") -> None:
        for name, records in panels[:1]:
            plot_stack_cube_episode(records, path, f"{title} {name}".strip())

    def close(self) -> None:
        self.env.close()


def plot_stack_cube_episode(records: Sequence[Any], path: Path | str, title: str = "") -> Path:
    """Top view of the TCP (by who steered) and the cubes, beside e_t, radius, V and V_bar."""
    import matplotlib.pyplot as plt

    from clients.plots import NOMINAL_C, SAFETY_C, _get, draw_series

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig = plt.figure(figsize=(11, 5.5), layout="constrained")
    gs = fig.add_gridspec(3, 2, width_ratios=[1.0, 1.2])
    ax = fig.add_subplot(gs[:, 0])
    if records:
        st = np.array([_get(r, "state") for r in records] + [_get(records[-1], "next_state")])
        for k in range(len(records)):
            c = SAFETY_C if _get(records[k], "source") == "safety" else NOMINAL_C
            ax.plot(st[k : k + 2, 0], st[k : k + 2, 1], color=c, lw=2)
        ax.plot(st[:, 3], st[:, 4], color="#d62828", ls="--", lw=1, label="cube A")
        ax.plot(st[:, 6], st[:, 7], color="#2a9d8f", marker=".", lw=1, label="cube B")
        ax.legend(fontsize=7)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    axes = [fig.add_subplot(gs[k, 1]) for k in range(3)]
    draw_series(axes, records)
    if title:
        fig.suptitle(title, fontsize=10)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path
