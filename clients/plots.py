"""Figures of driven episodes (matplotlib, Agg: no display on a server or in CI).

The Dubins figure follows the paper's Fig. 2: on the left the path on the map, coloured by who
steered (nominal controller or safety policy), with the slippery zone the model never saw drawn
dashed; on the right what the filter saw over time: e_t, the ACI radius, V and V_bar against the
threshold, with the interventions shaded.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any

import matplotlib

matplotlib.use("Agg")

import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes
from matplotlib.collections import LineCollection
from matplotlib.figure import Figure
from matplotlib.gridspec import SubplotSpec
from matplotlib.lines import Line2D
from matplotlib.patches import Circle, Patch, Rectangle

from envs.dubins import DubinsConfig

if TYPE_CHECKING:
    from clients.records import StepRecord

NOMINAL_C = "#1f5fd6"
SAFETY_C = "#e8590c"
SPAN_C = "#f4a261"
ZONE_C = "#2a9d8f"


def _get(r: Any, name: str) -> Any:
    """Records are StepRecords or their dicts (say, read back from JSON)."""
    return r[name] if isinstance(r, dict) else getattr(r, name)


def _series(records: Sequence[Any], key: str) -> np.ndarray:
    """A diagnostics field over time, None as NaN (e_t at t = 0, V_bar without PGD)."""
    vals = [_get(r, "diagnostics").get(key) for r in records]
    return np.array([np.nan if v is None else float(v) for v in vals], dtype=np.float64)


def _spans(flags: Sequence[bool]) -> list[tuple[int, int]]:
    """Runs of True as [start, end) step indices."""
    out, start = [], None
    for i, f in enumerate([*flags, False]):
        if f and start is None:
            start = i
        elif not f and start is not None:
            out.append((start, i))
            start = None
    return out


def draw_dubins_map(ax: Axes, records: Sequence[Any], config: DubinsConfig) -> None:
    """The arena, obstacle, goal, zone (dashed: unseen by the model) and the coloured path."""
    b = config.bound
    ax.add_patch(Rectangle((-b, -b), 2 * b, 2 * b, fill=False, lw=1.0, ec="0.4"))
    ax.add_patch(Circle(config.obstacle_centre, config.obstacle_radius, fc="#8c1419", ec="none",
                        alpha=0.85))
    ax.add_patch(Circle(config.goal_centre, config.goal_radius, fc="#28a546", ec="none",
                        alpha=0.8))
    handles: list[Any] = [Patch(fc="#8c1419", label="obstacle"), Patch(fc="#28a546", label="goal")]
    if config.slip_enabled and config.slip_centre is not None:
        ax.add_patch(Circle(config.slip_centre, config.slip_radius, fill=False, ls="--", lw=1.5,
                            ec=ZONE_C))
        handles.append(Line2D([], [], ls="--", color=ZONE_C,
                              label=f"slippery zone (x{config.slip_factor:g})"))
    if records:
        pts = np.array([_get(r, "state")[:2] for r in records]
                       + [_get(records[-1], "next_state")[:2]])
        seg = np.stack([pts[:-1], pts[1:]], axis=1)
        colours = [SAFETY_C if _get(r, "source") == "safety" else NOMINAL_C for r in records]
        ax.add_collection(LineCollection(seg, colors=colours, linewidths=2.2))
        ax.plot(*pts[0], marker="o", ms=7, mfc="white", mec="k", zorder=5, ls="none")
        iv = np.array([_get(r, "state")[:2] for r in records if _get(r, "intervened")])
        if len(iv):
            ax.plot(iv[:, 0], iv[:, 1], marker="x", ms=6, color=SAFETY_C, ls="none", zorder=6)
        ax.plot(*pts[-1], marker="s", ms=5, color="k", zorder=5, ls="none")
        handles += [
            Line2D([], [], color=NOMINAL_C, lw=2.2, label="nominal"),
            Line2D([], [], color=SAFETY_C, lw=2.2, label="safety"),
            Line2D([], [], marker="o", mfc="white", mec="k", ls="none", label="start"),
            Line2D([], [], marker="x", color=SAFETY_C, ls="none", label="intervention"),
        ]
    ax.set_xlim(-b - 0.05, b + 0.05)
    ax.set_ylim(-b - 0.05, b + 0.05)
    ax.set_aspect("equal")
    ax.set_xlabel("x")
    ax.set_ylabel("y")
    ax.legend(handles=handles, loc="upper left", ncol=2, fontsize=6.5, framealpha=0.85)


def draw_series(axes: Sequence[Axes], records: Sequence[Any]) -> None:
    """Three stacked panels: e_t; radius; V, V_bar and the threshold. Interventions shaded."""
    t = np.array([_get(r, "t") for r in records], dtype=np.float64)
    ax_e, ax_r, ax_v = axes
    ax_e.plot(t, _series(records, "prediction_error"), color="k", lw=1.4)
    ax_e.set_ylabel("$e_t$")
    ax_r.plot(t, _series(records, "radius"), color="#6a4c93", lw=1.4, label="radius $r_t$")
    q = _series(records, "quantile")
    if np.isfinite(q).any():
        ax_r.plot(t, q, color="#6a4c93", lw=0.9, ls=":", label="ACI quantile")
        ax_r.legend(fontsize=7, loc="best")
    ax_r.set_ylabel("radius")
    ax_v.plot(t, _series(records, "value"), color=NOMINAL_C, lw=1.4, label="$V$")
    vbar = _series(records, "pessimistic_value")
    if np.isfinite(vbar).any():
        ax_v.plot(t, vbar, color=SAFETY_C, lw=1.4, label=r"$\bar V$")
    thr = _series(records, "threshold")
    if len(thr):
        ax_v.axhline(float(np.nanmax(thr)), color="0.3", ls="--", lw=1.0,
                     label=r"threshold $\delta$")
    ax_v.set_ylabel("value")
    ax_v.set_xlabel("step t")
    ax_v.legend(fontsize=7, loc="best")
    zone = _spans([bool(_get(r, "in_zone")) for r in records])
    iv = _spans([bool(_get(r, "intervened")) for r in records])
    for ax in axes:
        for a, b in zone:
            ax.axvspan(a - 0.5, b - 0.5, color=ZONE_C, alpha=0.12, lw=0)
        for a, b in iv:
            ax.axvspan(a - 0.5, b - 0.5, color=SPAN_C, alpha=0.35, lw=0)
        ax.grid(alpha=0.3)
        if len(t):
            ax.set_xlim(-0.5, t[-1] + 0.5)
    for ax in axes[:-1]:
        ax.tick_params(labelbottom=False)
    shade = [Patch(fc=SPAN_C, alpha=0.35, label="intervention")]
    if zone:
        shade.append(Patch(fc=ZONE_C, alpha=0.12, label="in zone"))
    ax_e.legend(handles=shade, fontsize=7, loc="lower right", bbox_to_anchor=(1.0, 1.0), ncol=2,
                frameon=False, borderaxespad=0.1)


def draw_dubins_episode(fig: Figure, spec: SubplotSpec | None, records: Sequence[Any],
                        config: DubinsConfig, title: str = "") -> list[Axes]:
    """One episode into a slot of a figure (``spec``; None: the whole figure), so that
    comparisons share one layout. Returns the map axes and the three series axes."""
    ratios = [1.0, 1.15]
    gs = (fig.add_gridspec(3, 2, width_ratios=ratios) if spec is None
          else spec.subgridspec(3, 2, width_ratios=ratios))
    ax_map = fig.add_subplot(gs[:, 0])
    draw_dubins_map(ax_map, records, config)
    ax0 = fig.add_subplot(gs[0, 1])
    axes = [ax0, fig.add_subplot(gs[1, 1], sharex=ax0), fig.add_subplot(gs[2, 1], sharex=ax0)]
    draw_series(axes, records)
    if title:
        ax_map.set_title(title, fontsize=10, loc="left")
    return [ax_map, *axes]


def plot_dubins_episode(records: Sequence[StepRecord] | Sequence[dict[str, Any]],
                        config: DubinsConfig, path: Path | str, title: str = "") -> Path:
    """Save the Fig. 2-style picture of one episode as a PNG."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig = plt.figure(figsize=(11, 5.0), layout="constrained")
    draw_dubins_episode(fig, None, records, config)
    if title:
        fig.suptitle(title, fontsize=11)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def plot_dubins_comparison(panels: Sequence[tuple[str, Sequence[Any]]], config: DubinsConfig,
                           path: Path | str, title: str = "") -> Path:
    """Episodes side by side (say pessimistic vs latentsafe from the same start)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    n = max(1, len(panels))
    fig = plt.figure(figsize=(10.0 * n, 5.0), layout="constrained")
    outer = fig.add_gridspec(1, n, wspace=0.06)
    for i, (name, records) in enumerate(panels):
        draw_dubins_episode(fig, outer[0, i], records, config, name)
    if title:
        fig.suptitle(title, fontsize=12)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


__all__ = ["draw_dubins_episode", "draw_dubins_map", "draw_series", "plot_dubins_comparison",
           "plot_dubins_episode"]
