"""The privileged HJ oracle of clients.oracle: a bigger ball and threshold save zone episodes."""

from __future__ import annotations

import subprocess
import sys
from dataclasses import replace

import numpy as np
import pytest

from clients.oracle import ball_min, run_oracle
from envs.dubins import DubinsConfig
from envs.dubins_hj import solve_hj
from tests.conftest import ROOT

pytestmark = pytest.mark.sim


def test_ball_min_is_below_the_centre_and_zero_radius_is_the_centre() -> None:
    grid = solve_hj(DubinsConfig().no_slip(), nx=21, ny=21, ntheta=12, iters=300)
    s = np.array([-0.9, 0.1, 0.0])
    centre = float(grid.value_at(s[None])[0])
    assert ball_min(grid, s, 0.0) == centre
    assert ball_min(grid, s, 0.2) < centre  # heading at the obstacle: nearer is worse


def test_pessimism_saves_zone_episodes_a_plain_filter_loses() -> None:
    grid = solve_hj(DubinsConfig().no_slip(), nx=41, ny=41, ntheta=24, iters=600)
    zone = replace(DubinsConfig(), slip_factor=1.5)
    plain = run_oracle(grid, zone, rho=0.0, eps=0.0, episodes=30)
    careful = run_oracle(grid, zone, rho=0.15, eps=0.075, episodes=30)
    assert sum(plain.values()) == sum(careful.values()) == 30
    assert plain["failure"] >= 5, plain
    assert careful["failure"] < plain["failure"] / 2, (plain, careful)


def test_oracle_cli_rejects_bad_arguments() -> None:
    r = subprocess.run([sys.executable, "-m", "clients.oracle", "--episodes", "0"],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 2 and "--episodes" in r.stderr
    r = subprocess.run([sys.executable, "-m", "clients.oracle", "--grid", "/nonexistent.npz"],
                       capture_output=True, text=True, cwd=ROOT)
    assert r.returncode == 2 and "does not exist" in r.stderr
