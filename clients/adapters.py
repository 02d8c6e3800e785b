"""The simulator side of an episode: the EnvAdapter interface, the Dubins adapter, and the
registry by env name. A simulator is imported when its adapter is built (the Franka adapter lives
in clients/franka.py), so the command lines parse, and refuse bad options, without gymnasium or
ManiSkill installed.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any, Protocol

import numpy as np

from clients.records import EnvStep, StepRecord

if TYPE_CHECKING:
    from envs.dubins import DubinsConfig


class EnvAdapter(Protocol):
    """The simulator side of an episode; everything else in this module is env-agnostic."""

    name: str

    def reset(self, seed: int) -> EnvStep: ...

    def step(self, action: np.ndarray) -> EnvStep: ...

    def nominal(self, state: np.ndarray) -> np.ndarray: ...

    def observation(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]: ...

    def observation_age(self) -> int | None:
        """The age in steps the next request declares for `observation` (`obs_age`), or None
        to declare none (the service then takes the observation as current)."""
        ...

    def shift(self) -> dict[str, Any]:
        """The deployment shift, as recorded in the JSON (for dubins: the slippery zone)."""
        ...

    def condition(self) -> str:
        """A short label of the shift for tables and file names (e.g. noslip, slip1.5)."""
        ...

    def plot(self, records: Sequence[StepRecord], path: Path, title: str = "") -> None: ...

    def plot_comparison(self, panels: Sequence[tuple[str, Sequence[StepRecord]]], path: Path,
                        title: str = "") -> None:
        """Episodes from the same start side by side (the study's rollout figure)."""
        ...


class DubinsAdapter:
    """Dubins car: the zone is part of the config, never of the observation."""

    name = "dubins"

    def __init__(self, config: DubinsConfig) -> None:
        from envs.dubins import DubinsEnv, nominal_action

        self.config = config
        self.env = DubinsEnv(config)
        self._nominal = nominal_action

    def _wrap(self, obs: dict[str, np.ndarray], info: dict[str, Any]) -> EnvStep:
        return EnvStep(obs=obs, state=np.asarray(info["state"], dtype=np.float64).copy(),
                       outcome=info["outcome"], margin=float(info["margin"]),
                       in_zone=bool(info["in_zone"]))

    def reset(self, seed: int) -> EnvStep:
        obs, info = self.env.reset(seed=seed)
        return self._wrap(obs, info)

    def step(self, action: np.ndarray) -> EnvStep:
        obs, _, _, _, info = self.env.step(np.asarray(action, dtype=np.float32).reshape(1))
        return self._wrap(obs, info)

    def nominal(self, state: np.ndarray) -> np.ndarray:
        return np.array([self._nominal(state, self.config)], dtype=np.float64)

    def observation(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        return {"image": obs["image"], "heading": obs["heading"]}

    def observation_age(self) -> int | None:
        return None  # the Dubins observations are always fresh

    def shift(self) -> dict[str, Any]:
        c = self.config
        on = c.slip_enabled
        return {
            "enabled": on,
            "factor": c.slip_factor if on else 1.0,
            "centre": list(c.slip_centre) if on and c.slip_centre is not None else None,
            "radius": c.slip_radius if on else None,
        }

    def condition(self) -> str:
        return f"slip{self.config.slip_factor:g}" if self.config.slip_enabled else "noslip"

    def plot(self, records: Sequence[StepRecord], path: Path, title: str = "") -> None:
        from clients.plots import plot_dubins_episode

        plot_dubins_episode(records, self.config, path, title=title)

    def plot_comparison(self, panels: Sequence[tuple[str, Sequence[StepRecord]]], path: Path,
                        title: str = "") -> None:
        from clients.plots import plot_dubins_comparison

        plot_dubins_comparison(panels, self.config, path, title=title)


def dubins_config(
    slip_factor: float | None = None,
    slip_centre: tuple[float, float] | None = None,
    slip_radius: float | None = None,
    max_steps: int | None = None,
) -> DubinsConfig:
    """No factor means no zone (DubinsConfig's own default has the zone on, so say 1.0)."""
    from envs.dubins import DubinsConfig

    base = DubinsConfig()
    kw: dict[str, Any] = {"slip_factor": 1.0 if slip_factor is None else slip_factor}
    if slip_centre is not None:
        kw["slip_centre"] = tuple(slip_centre)
    if slip_radius is not None:
        kw["slip_radius"] = slip_radius
    if max_steps is not None:
        kw["max_steps"] = max_steps
    return replace(base, **kw)


def make_adapter(env: str, **shift: Any) -> EnvAdapter:
    """An adapter by name; the keyword arguments are the env's shift and episode length."""
    if env not in ADAPTERS:
        raise ValueError(f"unknown env {env!r}; known: {', '.join(ADAPTERS)}")
    return ADAPTERS[env](**shift)


def _franka(**kw: Any) -> EnvAdapter:
    from clients.franka import FrankaAdapter  # ManiSkill only when a Franka episode is driven

    return FrankaAdapter(**kw)


def _stack_cube(**kw: Any) -> EnvAdapter:
    from clients.stack_cube import StackCubeAdapter  # ManiSkill only when one is driven

    return StackCubeAdapter(**kw)


ADAPTERS: dict[str, Callable[..., EnvAdapter]] = {
    "dubins": lambda **kw: DubinsAdapter(dubins_config(**kw)),
    "franka": _franka,
    "stack_cube": _stack_cube,
}



def close_adapter(adapter: EnvAdapter) -> None:
    """Release a simulator that holds native resources (ManiSkill); plain envs need nothing."""
    close = getattr(adapter, "close", None)
    if callable(close):
        close()
