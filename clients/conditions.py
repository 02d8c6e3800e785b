"""The name of a robot-arm run's condition, both ways: control period, staleness, declared delay.

The Franka and StackCube adapters name their shift with `condition_name` (tables, file names),
and `clients.study --conditions` reads such a name back with `parse_condition`.
"""

from __future__ import annotations

from typing import Any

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
