"""The name of a robot-arm run's condition, both ways: control period, staleness, declared delay.

The Franka and StackCube adapters name their shift with `condition_name` (tables, file names),
and `clients.study --conditions` reads such a name back with `parse_condition`.
"""

from __future__ import annotations

from collections import deque
from typing import Any

import numpy as np

NOMINAL_DT = 0.1
"""The control period the arm bundles' models assume (10 Hz)."""


def condition_name(control_dt: float, staleness: int, declare_delay: bool) -> str:
    """nominal, dt0.2, stale4, dt0.2+stale4, stale4+declared."""
    parts = []
    if abs(control_dt - NOMINAL_DT) > 1e-9:
        parts.append(f"dt{control_dt:g}")
    if staleness:
        parts.append(f"stale{staleness}")
        if declare_delay:
            parts.append("declared")
    return "+".join(parts) or "nominal"


def parse_condition(text: str, declare_delay: bool = False) -> dict[str, Any]:
    """"nominal" | "dt0.2" | "stale4" | "dt0.2+stale4" | "stale4+declared" -> FrankaAdapter
    keywords ("declared", or `declare_delay`: the requests say how old the observation is)."""
    out: dict[str, Any] = {"control_dt": NOMINAL_DT, "staleness": 0,
                           "declare_delay": declare_delay}
    if text == "nominal":
        return out
    for part in text.split("+"):
        try:
            if part.startswith("dt"):
                out["control_dt"] = float(part[2:])
                if not out["control_dt"] > 0:
                    raise ValueError
            elif part == "declared":
                out["declare_delay"] = True
            elif part.startswith("stale"):
                out["staleness"] = int(part[5:])
                if out["staleness"] < 0:
                    raise ValueError
            else:
                raise ValueError
        except ValueError:
            raise ValueError(f"condition {text!r}: expected nominal, dtSECONDS, staleL or "
                             "dtS+staleL, +declared for a declared delay (e.g. dt0.2, stale4, "
                             "stale4+declared)") from None
    return out


class StaleObservations:
    """What a stale camera pipeline hands the service: the adapter keeps the last L + 1
    observations in `_history` (a deque of maxlen L + 1, appended every step) and sends the
    oldest, with its age when the delay is declared."""

    _history: deque[dict[str, np.ndarray]]
    declare_delay: bool

    def observation(self, obs: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
        """o_{t-L}: the oldest of the last L + 1 observations (o_0 until L steps have passed)."""
        return self._history[0] if self._history else obs

    def observation_age(self) -> int | None:
        """How old `observation`'s frame is (min(L, t)), when the delay is declared."""
        if not self.declare_delay:
            return None
        return max(len(self._history) - 1, 0)
