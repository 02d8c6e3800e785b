r"""`python -m clients.oracle`: what a perfect safety value could do in the Dubins zone.

A privileged filter on the grid HJ value of the nominal dynamics (envs/dubins_hj.py) with the
pessimistic rule of docs/design.md (The algorithm) in world coordinates: intervene when
min V_HJ over a disc of radius rho around the predicted next position <= eps, then steer with the
grid's safest action. rho stands for the physical reach of the latent ball (q_max divided by the
latent's scale per unit of position), eps for delta in the margin's units. It separates what the
geometry allows from what the learned model delivers, and tells how large a ball the zone's
wider turns need:

    python -m clients.oracle --grid runs/dubins/hj_81x81x48.npz --episodes 100 \
        --rho 0 0.036 0.07 0.1 0.15 --eps 0 0.045 0.075 --out docs/results/dubins_oracle.md
"""

from __future__ import annotations

import argparse
import sys
from dataclasses import replace
from pathlib import Path

import numpy as np

from envs.dubins import (
    DubinsConfig,
    classify,
    nominal_action,
    sample_start,
    step_dynamics,
)
from envs.dubins_hj import HJGrid, solve_hj

RING = np.linspace(0.0, 2 * np.pi, 16, endpoint=False)


def ball_min(grid: HJGrid, state: np.ndarray, rho: float) -> float:
    """min V over the disc of radius rho around the position (two rings and the centre)."""
    if rho <= 0:
        return float(grid.value_at(state[None])[0])
    pts = [state]
    for r in (rho, rho / 2):
        off = np.stack([r * np.cos(RING), r * np.sin(RING), np.zeros_like(RING)], axis=1)
        pts.extend(state + off)
    return float(grid.value_at(np.asarray(pts)).min())


def run_oracle(grid: HJGrid, config: DubinsConfig, rho: float, eps: float, episodes: int,
               seed: int = 0) -> dict[str, int]:
    """Outcome counts of the privileged pessimistic filter over episodes seed .. seed+n-1."""
    model = config.no_slip()  # the filter predicts with the dynamics it was built for
    out = {"success": 0, "failure": 0, "incompletion": 0}
    for i in range(episodes):
        s = sample_start(config, np.random.default_rng(seed + i))
        outcome = None
        for t in range(config.max_steps):
            u = nominal_action(s, config)
            if ball_min(grid, step_dynamics(s[None], u, model)[0], rho) <= eps:
                u = float(grid.safest_action(s[None])[0])
            s = step_dynamics(s[None], u, config)[0]
            outcome = classify(s, t + 1, config)
            if outcome:
                break
        out[outcome or "incompletion"] += 1
    return out


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="python -m clients.oracle", description=__doc__,
                                formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("--grid", type=Path, default=None,
                   help="a saved HJ grid (.npz); default: solve a 61x61x36 grid now")
    p.add_argument("--episodes", type=int, default=100)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--slip-factor", type=float, default=1.5)
    p.add_argument("--rho", type=float, nargs="+", default=[0.0, 0.036, 0.07, 0.1, 0.15])
    p.add_argument("--eps", type=float, nargs="+", default=[0.0, 0.075])
    p.add_argument("--no-zone-too", action="store_true",
                   help="also run every setting without the zone")
    p.add_argument("--out", type=Path, default=None, help="write the markdown table here")
    return p


def main(argv: list[str] | None = None) -> int:
    p = build_parser()
    a = p.parse_args(argv)
    if a.episodes < 1:
        p.error(f"--episodes must be >= 1 (got {a.episodes})")
    if any(r < 0 for r in a.rho):
        p.error("--rho values must be >= 0")
    if a.grid is not None and not a.grid.is_file():
        p.error(f"--grid {a.grid} does not exist")
    grid = HJGrid.load(a.grid) if a.grid else solve_hj(DubinsConfig().no_slip(), nx=61, ny=61,
                                                       ntheta=36)
    zone = replace(DubinsConfig(), slip_factor=a.slip_factor)
    conditions = [(f"zone x{a.slip_factor:g}", zone)]
    if a.no_zone_too:
        conditions.append(("no zone", zone.no_slip()))
    lines = [f"Privileged HJ filter, {a.episodes} episodes per row (seeds {a.seed}.."
             f"{a.seed + a.episodes - 1}); rho = radius of the position disc, eps = threshold "
             "on V_HJ (units of position).", "",
             "| condition | eps | rho | Success | Failure | Incompletion |",
             "| --- | ---: | ---: | ---: | ---: | ---: |"]
    for name, cfg in conditions:
        for eps in a.eps:
            for rho in a.rho:
                c = run_oracle(grid, cfg, rho, eps, a.episodes, a.seed)
                row = (f"| {name} | {eps:g} | {rho:g} | {c['success']} | {c['failure']} | "
                       f"{c['incompletion']} |")
                print(row, flush=True)
                lines.append(row)
    if a.out is not None:
        a.out.parent.mkdir(parents=True, exist_ok=True)
        a.out.write_text("\n".join(lines) + "\n")
        print(f"wrote {a.out}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
