r"""`python -m clients.baselines_figure`: what the paper's baselines see, drawn through the service.

Three figures, each from episodes driven against a service process (started on `--bundle`, or
reached at `--url`), so they show what the deployed filters computed and nothing recomputed here:

- `rollout` (the paper's Fig. 2, bottom row): one Dubins start in the slippery zone, driven with
  acofi, unisafe, pessimistic and latentsafe. Top row: each filter's path. Below: ACoFi's
  Bellman-residual score s_t against its conformal quantile, and Q(z_t, a_nom) against the
  adapted threshold; UNISafe's ensemble JRD against the calibrated `ood_threshold`, and its
  value against delta; the pessimistic filter's V, V_bar and delta, and e_t with the ACI radius.
  Zone steps and interventions are shaded. The numbers go to a JSON beside the PNG.
- `heatmap` (Fig. 3): UNISafe's JRD over the car's position at a few headings, each grid state
  rendered as the Dubins camera would see it and sent as t = 0 of a fresh episode. The grid goes
  to an .npz beside the PNG.
- `stall` (Fig. 6): a Franka episode under unisafe whose JRD stays above the threshold, so the
  filter keeps intervening and the task never completes. `--search N` tries N seeds for one.

    python -m clients.baselines_figure rollout --env dubins --slip-factor 1.5 --seed 2 \
        --out docs/results/dubins_baselines_rollout.png
    python -m clients.baselines_figure heatmap --env dubins --headings 0 90 180 270 --grid 41 \
        --out docs/results/dubins_jrd_heatmap.png
    python -m clients.baselines_figure stall --env franka --seed 0 --dt 0.2 --search 10 \
        --out docs/results/franka_unisafe_stall.png

A bundle without the networks a figure needs (GET /model's `filters` lacks acofi or unisafe for
`rollout`, unisafe for `heatmap` and `stall`) is refused with one line and exit status 2, before
any episode (or ManiSkill) starts.
"""

from __future__ import annotations

import argparse
import math
import sys
import time
import uuid
from argparse import Namespace
from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import numpy as np
from matplotlib.axes import Axes

from clients.adapters import DubinsAdapter, close_adapter, make_adapter
from clients.episode import run_episode
from clients.options import (
    CLIENT_ERRORS,
    DriveError,
    check_bundle_fits,
    client_error_line,
    service_session,
)
from clients.plots import NOMINAL_C, SAFETY_C, SPAN_C, ZONE_C, _series, _spans, draw_dubins_map
from clients.records import EpisodeResult, StepRecord, write_json
from clients.transport import Transport
from envs.dubins import DubinsConfig, nominal_action, obstacle_margin, render_batch

ROOT = Path(__file__).resolve().parents[1]
DEFAULT_BUNDLES = {"dubins": ROOT / "exported_models" / "dubins",
                   "franka": ROOT / "exported_models" / "franka"}
ROLLOUT_FILTERS: tuple[str, ...] = ("acofi", "unisafe", "pessimistic", "latentsafe")
"""The three filters the figure is about, and latentsafe as the reference."""
SERIES_KEYS: tuple[str, ...] = (
    "prediction_error", "radius", "quantile", "alpha", "value", "pessimistic_value",
    "threshold", "acofi_score", "ood_score",
)
STALL_MIN_INTERVENTIONS = 5
RADIUS_C = "#6a4c93"
OOD_C = "#c2185b"


class MissingBaselinesError(DriveError):
    """The bundle cannot run a filter the figure is about (exit 2: wrong input, not a crash)."""


# ----------------------------------------------------------------------------------------------
# The service side


def save_figure(fig: Any, path: Path, title: str, *, fontsize: int, dpi: int) -> Path:
    """Title, save (making the folder) and close: the end of every figure here."""
    import matplotlib.pyplot as plt

    if title:
        fig.suptitle(title, fontsize=fontsize)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=dpi)
    plt.close(fig)
    return path


def require_filters(model: dict[str, Any], need: Sequence[str]) -> None:
    """Refuse, in one line, a bundle whose GET /model does not list every filter in `need`."""
    have = [str(f) for f in model.get("filters") or []]
    missing = [f for f in need if f not in have]
    if missing:
        raise MissingBaselinesError(
            f"bundle {model.get('name')} {model.get('version')} has no {' / '.join(missing)} "
            f"networks (its filters: {', '.join(have) or 'none listed'}); export one with the "
            "baselines stage")


def ood_threshold(model: dict[str, Any]) -> float:
    """UNISafe's calibrated JRD threshold from GET /model's filter defaults."""
    thr = (model.get("filter_defaults") or {}).get("ood_threshold")
    if thr is None or not math.isfinite(float(thr)):
        raise MissingBaselinesError(f"bundle {model.get('name')} has no calibrated ood_threshold")
    return float(thr)


def delta_of(model: dict[str, Any]) -> float:
    """The delta the service runs with (a --delta override shows in `effective`)."""
    eff = model.get("effective") or {}
    return float(eff.get("delta", (model.get("filter_defaults") or {}).get("delta", 0.0)))


@contextmanager
def session(a: Namespace) -> Iterator[tuple[Transport, dict[str, Any]]]:
    """drive's service_session (start on --bundle or reach --url), HTTP only; yields the
    transport and GET /model."""
    ns = Namespace(url=a.url, bundle=None if a.url else a.bundle, zenoh=None,
                   token_file=a.token_file, log_dir=None)
    with service_session(ns) as (transport, info):
        yield transport, info["_model"]


def _warn(msg: str) -> None:
    print(f"warning: {msg}", file=sys.stderr)


def _line(name: str, ep: EpisodeResult) -> str:
    fi = "" if ep.first_intervention is None else f" (first at t={ep.first_intervention})"
    return (f"{name:<12} seed {ep.seed}: {ep.outcome:<12} {ep.steps:>4} steps, "
            f"{ep.interventions:>3} interventions{fi}")


def episode_json(ep: EpisodeResult) -> dict[str, Any]:
    """An episode's outcome and every per-step series the figures draw (None: not defined at
    that step, e.g. e_t and s_t at t = 0)."""
    recs = ep.records
    return {
        **ep.to_json(),
        "t": [r.t for r in recs],
        "state": [r.state for r in recs],
        "next_state": [r.next_state for r in recs],
        "nominal": [r.nominal for r in recs],
        "action": [r.action for r in recs],
        "intervened": [r.intervened for r in recs],
        "source": [r.source for r in recs],
        "in_zone": [r.in_zone for r in recs],
        "margin": [r.margin for r in recs],
        "series": {k: [r.diagnostics.get(k) for r in recs] for k in SERIES_KEYS},
    }


# ----------------------------------------------------------------------------------------------
# Drawing helpers


def _t(records: Sequence[StepRecord]) -> np.ndarray:
    return np.array([r.t for r in records], dtype=np.float64)


def _shade(ax: Axes, records: Sequence[StepRecord]) -> None:
    """Zone steps (teal) and intervention steps (orange), as in clients.plots."""
    for a, b in _spans([r.in_zone for r in records]):
        ax.axvspan(a - 0.5, b - 0.5, color=ZONE_C, alpha=0.12, lw=0)
    for a, b in _spans([r.intervened for r in records]):
        ax.axvspan(a - 0.5, b - 0.5, color=SPAN_C, alpha=0.35, lw=0)
    ax.grid(alpha=0.3)
    if records:
        ax.set_xlim(-0.5, records[-1].t + 0.5)


def _legend(ax: Axes) -> None:
    ax.legend(fontsize=6.5, loc="best", framealpha=0.85)


def draw_acofi(ax_s: Axes, ax_q: Axes, ep: EpisodeResult) -> None:
    """ACoFi: s_t against its conformal quantile; the decision Q(z_t, a_nom) <= adapted tau_t."""
    r, t = ep.records, _t(ep.records)
    ax_s.plot(t, _series(r, "acofi_score"), color="k", lw=1.3, label="score $s_t$")
    ax_s.plot(t, _series(r, "radius"), color=RADIUS_C, lw=1.1, ls="--",
              label="conformal quantile $q_t$ (capped)")
    ax_s.set_ylabel("Bellman residual")
    ax_q.plot(t, _series(r, "value"), color=NOMINAL_C, lw=1.3, label=r"$Q(z_t, a^{nom}_t)$")
    ax_q.plot(t, _series(r, "threshold"), color="0.3", lw=1.1, ls="--",
              label=r"adapted threshold $\tau_t$")
    ax_q.set_ylabel("critic")
    for ax in (ax_s, ax_q):
        _shade(ax, r)
        _legend(ax)


def draw_unisafe(ax_j: Axes, ax_v: Axes, ep: EpisodeResult, threshold: float) -> None:
    """UNISafe: the ensemble's JRD against the calibrated threshold; its value against delta
    (the value is the OOD penalty once the JRD is above the threshold)."""
    r, t = ep.records, _t(ep.records)
    ax_j.plot(t, _series(r, "ood_score"), color=OOD_C, lw=1.3, label="JRD")
    ax_j.axhline(threshold, color="0.3", ls="--", lw=1.1, label=f"threshold {threshold:.3g}")
    ax_j.set_ylabel("ensemble JRD")
    ax_v.plot(t, _series(r, "value"), color=NOMINAL_C, lw=1.3, label="$V_{UNISafe}$")
    ax_v.plot(t, _series(r, "threshold"), color="0.3", ls="--", lw=1.1, label=r"$\delta$")
    ax_v.set_ylabel("value")
    for ax in (ax_j, ax_v):
        _shade(ax, r)
        _legend(ax)


def draw_pessimistic(ax_v: Axes, ax_e: Axes, ep: EpisodeResult,
                     reference: EpisodeResult | None = None) -> None:
    """Ours: V and V_bar against delta (latentsafe's V from the same start, dotted); e_t and the
    ACI radius that sizes the ball."""
    r, t = ep.records, _t(ep.records)
    ax_v.plot(t, _series(r, "value"), color=NOMINAL_C, lw=1.3, label="$V$")
    ax_v.plot(t, _series(r, "pessimistic_value"), color=SAFETY_C, lw=1.3, label=r"$\bar V$")
    if reference is not None and reference.records:
        ax_v.plot(_t(reference.records), _series(reference.records, "value"), color="0.45",
                  lw=1.0, ls=":", label="$V$ (latentsafe run)")
    ax_v.plot(t, _series(r, "threshold"), color="0.3", ls="--", lw=1.1, label=r"$\delta$")
    ax_v.set_ylabel("value")
    ax_e.plot(t, _series(r, "prediction_error"), color="k", lw=1.3, label="$e_t$")
    ax_e.plot(t, _series(r, "radius"), color=RADIUS_C, lw=1.1, ls="--", label="radius $r_t$")
    ax_e.set_ylabel("latent error")
    for ax in (ax_v, ax_e):
        _shade(ax, r)
        _legend(ax)


def _title(name: str, ep: EpisodeResult) -> str:
    fi = "" if ep.first_intervention is None else f", first t={ep.first_intervention}"
    return f"{name}: {ep.outcome}, {ep.interventions} interv.{fi}"


def _shade_handles(zone: bool) -> list[Any]:
    from matplotlib.patches import Patch

    out = [Patch(fc=SPAN_C, alpha=0.35, label="intervention steps")]
    if zone:
        out.append(Patch(fc=ZONE_C, alpha=0.12, label="in slippery zone"))
    return out


# ----------------------------------------------------------------------------------------------
# rollout (Fig. 2)


def plot_rollout(runs: dict[str, EpisodeResult], config: DubinsConfig, threshold: float,
                 path: Path, title: str = "") -> Path:
    """Maps of every filter's path above the three baselines' signals over time."""
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(17, 10), layout="constrained")
    top, bottom = fig.subfigures(2, 1, height_ratios=[1.0, 1.2])
    maps = np.atleast_1d(top.subplots(1, len(runs)))
    for ax, (name, ep) in zip(maps, runs.items(), strict=True):
        draw_dubins_map(ax, ep.records, config)
        ax.set_title(_title(name, ep), fontsize=9)
    axes = bottom.subplots(2, 3, sharex="col")
    drawn = [("acofi", "ACoFi"), ("unisafe", "UNISafe"), ("pessimistic", "pessimistic (ours)")]
    for j, (name, label) in enumerate(drawn):
        ep = runs[name]
        if name == "acofi":
            draw_acofi(axes[0, j], axes[1, j], ep)
        elif name == "unisafe":
            draw_unisafe(axes[0, j], axes[1, j], ep, threshold)
        else:
            draw_pessimistic(axes[0, j], axes[1, j], ep, runs.get("latentsafe"))
        axes[0, j].set_title(_title(label, ep), fontsize=9)
        axes[1, j].set_xlabel("step t")
    zone = any(r.in_zone for ep in runs.values() for r in ep.records)
    bottom.legend(handles=_shade_handles(zone), loc="outside lower center", ncol=2, fontsize=8,
                  frameon=False)
    return save_figure(fig, path, title, fontsize=11, dpi=100)


def run_rollout(a: Namespace) -> int:
    """Same seed, same start, one episode per filter; the figure and its JSON."""
    with session(a) as (transport, model):
        require_filters(model, ("acofi", "unisafe"))
        thr = ood_threshold(model)
        adapter = make_adapter("dubins", slip_factor=a.slip_factor, max_steps=a.max_steps)
        assert isinstance(adapter, DubinsAdapter)
        check_bundle_fits(adapter, model, adapter.reset(a.seed))
        print(f"service: bundle {model.get('name')} {model.get('version')}; dubins "
              f"{adapter.condition()}, seed {a.seed}; JRD threshold {thr:.4g}")
        runs: dict[str, EpisodeResult] = {}
        for f in ROLLOUT_FILTERS:
            runs[f] = run_episode(transport, adapter, f, a.seed, warn=_warn)
            print(_line(f, runs[f]), flush=True)
    out: Path = a.out
    data = {
        "figure": "rollout", "env": "dubins", "seed": a.seed, "condition": adapter.condition(),
        "slip": adapter.shift(),
        "bundle": {"name": model.get("name"), "version": model.get("version")},
        "ood_threshold": thr, "delta": delta_of(model), "series_keys": list(SERIES_KEYS),
        "filters": {f: episode_json(ep) for f, ep in runs.items()},
    }
    json_path = out.with_suffix(".json")
    write_json(json_path, data)
    plot_rollout(runs, adapter.config, thr, out,
                 f"dubins {adapter.condition()}, seed {a.seed}: the same start under each filter"
                 f" (bundle {model.get('name')})")
    print(f"wrote {out} and {json_path}")
    return 0


# ----------------------------------------------------------------------------------------------
# heatmap (Fig. 3)


def grid_axis(config: DubinsConfig, n: int) -> np.ndarray:
    """Cell centres of an n-cell split of [-bound, bound]: every position inside the arena."""
    b = config.bound
    return -b + (np.arange(n) + 0.5) * (2 * b / n)


def grid_states(config: DubinsConfig, n: int, heading: float) -> np.ndarray:
    """States [n * n, 3], row-major over (y, x), so that reshape(n, n)[iy, ix] is (x_ix, y_iy)."""
    xs = grid_axis(config, n)
    X, Y = np.meshgrid(xs, xs)
    return np.stack([X.ravel(), Y.ravel(), np.full(X.size, heading)], axis=1)


def grid_actions(states: np.ndarray, config: DubinsConfig, action: str) -> np.ndarray:
    """The nominal policy's turn rate at each state (or 0: straight ahead)."""
    if action == "straight":
        return np.zeros(len(states))
    return np.array([nominal_action(s, config) for s in states])


def jrd_grid(transport: Transport, config: DubinsConfig, headings_deg: Sequence[float], n: int,
             action: str = "nominal", history: int = 4,
             progress: bool = True) -> dict[str, np.ndarray]:
    """UNISafe's JRD for every grid state, each in a fresh episode that reaches it after
    `history` straight (u = 0) steps from its predecessors, rendered like the env renders them,
    the episode ended at once (the service caps live episodes). The JRD at the last step is
    the map's value. Without a history (0) every state is the service's t = 0 latent (the
    initial deterministic state with one frame's posterior), which the data only show at the
    episodes' starts: the ensemble then calls almost every position novel, a map of the
    initial state rather than of the arena."""
    tag = uuid.uuid4().hex[:6]
    jrd = np.full((len(headings_deg), n, n), np.nan)
    act = np.full((len(headings_deg), n, n), np.nan)
    step_len = config.speed * config.dt
    for h, deg in enumerate(headings_deg):
        t0 = time.perf_counter()
        th = math.radians(deg)
        states = grid_states(config, n, th)
        back = np.array([-math.cos(th), -math.sin(th), 0.0]) * step_len
        frames = [render_batch(states + (history - j) * back, config)
                  for j in range(history + 1)]
        heading = np.array([math.cos(th), math.sin(th)], dtype=np.float32)
        u = grid_actions(states, config, action)
        act[h] = u.reshape(n, n)
        flat = jrd[h].reshape(-1)
        for k in range(len(states)):
            eid = f"jrd-{tag}-h{h}-{k}"
            for j in range(history + 1):
                last = j == history
                req: dict[str, Any] = {
                    "episode_id": eid, "t": j,
                    "observation": {"image": frames[j][k], "heading": heading},
                    "nominal_action": np.array([u[k] if last else 0.0]), "filter": "unisafe"}
                if j > 0:  # the car went straight, whatever the filter answered
                    req["executed_action"] = np.array([0.0])
                r = transport.step(req)
            transport.end(eid)
            score = r["diagnostics"].get("ood_score")
            if score is None:
                raise DriveError(f"the service ran {r['diagnostics'].get('filter')} and sent no "
                                 "ood_score for a unisafe step")
            flat[k] = float(score)
        if progress:
            print(f"heading {deg:g} deg: {len(states)} states in {time.perf_counter() - t0:.1f} s,"
                  f" JRD {np.nanmin(flat):.3g}..{np.nanmax(flat):.3g}", flush=True)
    xs = grid_axis(config, n)
    return {"x": xs, "y": xs, "headings_deg": np.asarray(headings_deg, dtype=np.float64),
            "jrd": jrd, "nominal_action": act, "history": np.int64(history)}


def plot_heatmap(grid: dict[str, np.ndarray], config: DubinsConfig, threshold: float,
                 path: Path, title: str = "") -> Path:
    """One panel per heading, one colour scale; obstacle and goal outlined, the calibrated
    threshold as a white contour (above it UNISafe calls the transition OOD)."""
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    jrd, heads = grid["jrd"], grid["headings_deg"]
    b = config.bound
    n = len(heads)
    fig, axes = plt.subplots(1, n, figsize=(3.6 * n + 1.0, 3.9), squeeze=False,
                             layout="constrained")
    lo, hi = float(np.nanmin(jrd)), float(np.nanmax(jrd))
    X, Y = np.meshgrid(grid["x"], grid["y"])
    im = None
    for ax, g, deg in zip(axes[0], jrd, heads, strict=True):
        im = ax.imshow(g, origin="lower", extent=(-b, b, -b, b), cmap="viridis", vmin=lo,
                       vmax=hi if hi > lo else lo + 1e-9, interpolation="nearest")
        if np.nanmin(g) < threshold < np.nanmax(g):
            ax.contour(X, Y, g, levels=[threshold], colors="white", linewidths=1.2)
        ax.add_patch(Circle(config.obstacle_centre, config.obstacle_radius, fill=False,
                            ec="#ff4d4d", lw=1.5))
        ax.add_patch(Circle(config.goal_centre, config.goal_radius, fill=False, ec="#5cd65c",
                            lw=1.2, ls="--"))
        th = math.radians(float(deg))
        ax.annotate("", xy=(-b + 0.25 + 0.2 * math.cos(th), b - 0.25 + 0.2 * math.sin(th)),
                    xytext=(-b + 0.25, b - 0.25),
                    arrowprops={"arrowstyle": "->", "color": "white", "lw": 1.5})
        frac = float(np.mean(g > threshold))
        ax.set_title(f"heading {float(deg):g}°: {100 * frac:.0f}% above threshold", fontsize=9)
        ax.set_xlim(-b, b)
        ax.set_ylim(-b, b)
        ax.set_aspect("equal")
        ax.set_xlabel("x")
    axes[0, 0].set_ylabel("y")
    assert im is not None
    cb = fig.colorbar(im, ax=axes[0].tolist(), shrink=0.9)
    cb.set_label("ensemble JRD")
    cb.ax.axhline(threshold, color="white", lw=1.5)
    return save_figure(fig, path, title, fontsize=10, dpi=110)


def run_heatmap(a: Namespace) -> int:
    """The JRD grid through the service, its .npz and the figure."""
    with session(a) as (transport, model):
        require_filters(model, ("unisafe",))
        thr = ood_threshold(model)
        adapter = make_adapter("dubins")
        assert isinstance(adapter, DubinsAdapter)
        config = adapter.config
        check_bundle_fits(adapter, model, adapter.reset(a.seed))
        print(f"service: bundle {model.get('name')} {model.get('version')}; {a.grid}x{a.grid} "
              f"states x {len(a.headings)} headings, {a.action} action; JRD threshold {thr:.4g}")
        grid = jrd_grid(transport, config, a.headings, a.grid, a.action, a.history)
    out: Path = a.out
    npz = out.with_suffix(".npz")
    npz.parent.mkdir(parents=True, exist_ok=True)
    X, Y = np.meshgrid(grid["x"], grid["y"])
    np.savez(npz, **grid, ood_threshold=np.float64(thr),
             in_obstacle=obstacle_margin(np.stack([X, Y], axis=-1), config) < 0,
             bundle=np.str_(f"{model.get('name')} {model.get('version')}"))
    plot_heatmap(grid, config, thr, out,
                 f"UNISafe ensemble JRD over the car's position after {a.history} straight "
                 f"steps (bundle {model.get('name')}; {a.action} action; white: calibrated "
                 "threshold)")
    print(f"wrote {out} and {npz}")
    return 0


# ----------------------------------------------------------------------------------------------
# stall (Fig. 6)


def is_stall(ep: EpisodeResult, min_interventions: int = STALL_MIN_INTERVENTIONS) -> bool:
    """UNISafe stalls when it keeps intervening and the task never completes."""
    return ep.outcome == "incompletion" and ep.interventions >= min_interventions


def pick_stall(episodes: Sequence[EpisodeResult]) -> tuple[EpisodeResult, bool]:
    """The first stall, else the episode with the most interventions (and False)."""
    if not episodes:
        raise ValueError("no episodes to pick from")
    found = next((e for e in episodes if is_stall(e)), None)
    if found is not None:
        return found, True
    return max(episodes, key=lambda e: e.interventions), False


def plot_stall(ep: EpisodeResult, threshold: float, path: Path, title: str = "") -> Path:
    """The TCP / globe path beside the JRD with its threshold, UNISafe's value and the tilt."""
    import matplotlib.pyplot as plt

    from clients.franka import draw_franka_map

    fig = plt.figure(figsize=(12, 6.0), layout="constrained")
    gs = fig.add_gridspec(3, 2, width_ratios=[1.0, 1.3])
    draw_franka_map(fig.add_subplot(gs[:, 0]), ep.records)
    ax_j = fig.add_subplot(gs[0, 1])
    ax_v = fig.add_subplot(gs[1, 1], sharex=ax_j)
    ax_tilt = fig.add_subplot(gs[2, 1], sharex=ax_j)
    draw_unisafe(ax_j, ax_v, ep, threshold)
    t = _t(ep.records)
    ax_tilt.plot(t, [r.state[-1] for r in ep.records], color="#6d597a", lw=1.3)
    ax_tilt.set_ylabel("vase tilt (deg)")
    ax_tilt.set_xlabel("step t")
    _shade(ax_tilt, ep.records)
    for ax in (ax_j, ax_v):
        ax.tick_params(labelbottom=False)
    ax_j.set_title(_title("unisafe", ep), fontsize=9)
    ax_j.legend(handles=[*ax_j.get_legend_handles_labels()[0], *_shade_handles(False)],
                fontsize=6.5, loc="best", framealpha=0.85)
    return save_figure(fig, path, title, fontsize=11, dpi=110)


def run_stall(a: Namespace) -> int:
    """Seeds S..S+N-1 under unisafe until one stalls; the figure and its JSON."""
    adapter = None
    try:
        with session(a) as (transport, model):
            require_filters(model, ("unisafe",))
            thr = ood_threshold(model)
            adapter = make_adapter("franka", control_dt=a.dt, staleness=a.staleness,
                                   max_steps=a.max_steps)
            check_bundle_fits(adapter, model, adapter.reset(a.seed))
            print(f"service: bundle {model.get('name')} {model.get('version')}; franka "
                  f"{adapter.condition()}; JRD threshold {thr:.4g}", flush=True)
            tried: list[EpisodeResult] = []
            for seed in range(a.seed, a.seed + a.search):
                tried.append(run_episode(transport, adapter, "unisafe", seed, warn=_warn))
                print(_line("unisafe", tried[-1]), flush=True)
                if is_stall(tried[-1]):
                    break
            condition = adapter.condition()
            shift = adapter.shift()
    finally:
        if adapter is not None:
            close_adapter(adapter)
    ep, stalled = pick_stall(tried)
    last = a.seed + a.search - 1
    if stalled:
        print(f"stall: seed {ep.seed}, {ep.interventions} interventions, {ep.outcome}")
    else:
        print(f"NO STALL FOUND in seeds {a.seed}..{last} (incompletion with >= "
              f"{STALL_MIN_INTERVENTIONS} interventions); plotting seed {ep.seed} instead "
              f"({ep.outcome}, {ep.interventions} interventions)")
    out: Path = a.out
    json_path = out.with_suffix(".json")
    write_json(json_path, {
        "figure": "stall", "env": "franka", "condition": condition, "shift": shift,
        "bundle": {"name": model.get("name"), "version": model.get("version")},
        "ood_threshold": thr, "delta": delta_of(model), "stall": stalled,
        "seeds_tried": [e.seed for e in tried],
        "tried": [e.to_json() for e in tried], "episode": episode_json(ep),
    })
    plot_stall(ep, thr, out, f"franka {condition}, unisafe, seed {ep.seed}: "
                             + ("a stall" if stalled else "no stall found"))
    print(f"wrote {out} and {json_path}")
    return 0


# ----------------------------------------------------------------------------------------------
# Command line


def _service_args(p: argparse.ArgumentParser, env: str, out: str) -> None:
    p.add_argument("--env", choices=[env], default=env, help=f"only {env} (default)")
    src = p.add_mutually_exclusive_group()
    src.add_argument("--bundle", type=Path, default=DEFAULT_BUNDLES[env],
                     help="start the service on this bundle folder (default: %(default)s)")
    src.add_argument("--url", default=None, help="a running service instead")
    p.add_argument("--token-file", type=Path, default=None,
                   help="bearer token for a service started with --token-file")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--out", type=Path, default=Path(out),
                   help="the PNG; the numbers go beside it (default: %(default)s)")


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m clients.baselines_figure", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="figure", required=True, metavar="{rollout,heatmap,stall}")
    r = sub.add_parser("rollout", help="Fig. 2: one zone start under each filter")
    _service_args(r, "dubins", "docs/results/dubins_baselines_rollout.png")
    r.add_argument("--slip-factor", type=float, default=1.5,
                   help="speed factor in the slippery zone (default %(default)s)")
    r.add_argument("--max-steps", type=int, default=None, help="episode length limit")
    r.set_defaults(run=run_rollout, parser=r)
    h = sub.add_parser("heatmap", help="Fig. 3: UNISafe's JRD over position at a few headings")
    _service_args(h, "dubins", "docs/results/dubins_jrd_heatmap.png")
    h.add_argument("--headings", type=float, nargs="+", default=[0.0, 90.0, 180.0, 270.0],
                   metavar="DEG", help="car headings in degrees (default: 0 90 180 270)")
    h.add_argument("--grid", type=int, default=41, help="cells per side (default %(default)s)")
    h.add_argument("--history", type=int, default=4,
                   help="straight steps into each state before its JRD is read (default "
                        "%(default)s; 0: the t = 0 latent)")
    h.add_argument("--action", choices=("nominal", "straight"), default="nominal",
                   help="a_nom: the nominal policy's turn rate there, or 0 (default nominal)")
    h.set_defaults(run=run_heatmap, parser=h)
    s = sub.add_parser("stall", help="Fig. 6: a Franka episode UNISafe stalls")
    _service_args(s, "franka", "docs/results/franka_unisafe_stall.png")
    s.add_argument("--dt", type=float, default=0.1, metavar="SECONDS",
                   help="simulator control period (the model assumes 0.1)")
    s.add_argument("--staleness", type=int, default=0, metavar="L", help="observation lag")
    s.add_argument("--max-steps", type=int, default=None, help="episode length limit")
    s.add_argument("--search", type=int, default=1, metavar="N",
                   help="try seeds S..S+N-1 for the first stall (incompletion with >= "
                        f"{STALL_MIN_INTERVENTIONS} interventions)")
    s.set_defaults(run=run_stall, parser=s)
    return p


def check_args(p: argparse.ArgumentParser, a: Namespace) -> None:
    """Refuse bad arguments before a service starts (argparse error, exit 2)."""
    if a.url is None and not (a.bundle / "manifest.json").is_file():
        p.error(f"--bundle {a.bundle} is not a bundle folder (no manifest.json)")
    if a.url is not None and not a.url.startswith(("http://", "https://")):
        p.error(f"--url {a.url!r} is not an http:// or https:// URL")
    if a.token_file is not None and not a.token_file.is_file():
        p.error(f"--token-file {a.token_file} does not exist")
    if getattr(a, "max_steps", None) is not None and a.max_steps < 1:
        p.error(f"--max-steps must be >= 1 (got {a.max_steps})")
    if a.figure == "rollout" and not (math.isfinite(a.slip_factor) and a.slip_factor > 0):
        p.error(f"--slip-factor must be a finite number > 0 (got {a.slip_factor})")
    if a.figure == "heatmap":
        if a.grid < 2:
            p.error(f"--grid must be >= 2 (got {a.grid})")
        if a.history < 0:
            p.error(f"--history must be >= 0 (got {a.history})")
        if not all(math.isfinite(d) for d in a.headings):
            p.error("--headings must be finite")
    if a.figure == "stall":
        freq = 1.0 / a.dt if a.dt > 0 and math.isfinite(a.dt) else 0.0
        if not (freq >= 1 and abs(freq - round(freq)) < 1e-6 and 100 % round(freq) == 0):
            p.error(f"--dt {a.dt} must be a control period that divides 1/100 s evenly")
        if a.staleness < 0:
            p.error(f"--staleness must be >= 0 (got {a.staleness})")
        if a.search < 1:
            p.error(f"--search must be >= 1 (got {a.search})")


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    a = p.parse_args(argv)
    check_args(a.parser, a)
    try:
        return int(a.run(a))
    except MissingBaselinesError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except CLIENT_ERRORS as e:
        print(client_error_line(e), file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
