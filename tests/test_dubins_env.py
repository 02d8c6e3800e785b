"""The Dubins environment and its HJ grid: dynamics, the unseen zone, rendering, labels, policy."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest

from envs.dubins import (
    DubinsConfig,
    DubinsEnv,
    in_slip_zone,
    mixed_action,
    nominal_action,
    obstacle_margin,
    render_batch,
    render_state,
    run_episode,
    step_dynamics,
)
from envs.dubins_hj import HJGrid, solve_hj

pytestmark = pytest.mark.sim

CFG = DubinsConfig()
NO_SLIP = CFG.no_slip()


def _step_from(state: tuple[float, float, float], u: float, config: DubinsConfig = CFG) -> dict:
    env = DubinsEnv(config)
    env.reset(seed=0, options={"state": state})
    _, reward, terminated, truncated, info = env.step(np.array([u], dtype=np.float32))
    return {"reward": reward, "terminated": terminated, "truncated": truncated, **info}


# ------------------------------------------------------------------------------ dynamics


def test_one_step_moves_v_dt_along_heading() -> None:
    th = 0.7
    info = _step_from((1.0, -1.0, th), 0.0)
    s = info["state"]
    assert s[0] == pytest.approx(1.0 + CFG.speed * CFG.dt * math.cos(th))
    assert s[1] == pytest.approx(-1.0 + CFG.speed * CFG.dt * math.sin(th))
    assert s[2] == pytest.approx(th)


def test_turn_rate_changes_heading_and_is_clipped() -> None:
    for u, expected in ((1.0, 1.0), (9.0, CFG.u_max), (-9.0, -CFG.u_max)):
        assert _step_from((1.0, -1.0, 0.2), u)["state"][2] == pytest.approx(0.2 + expected * CFG.dt)


def test_heading_wraps() -> None:
    s = step_dynamics(np.array([1.0, -1.0, math.pi - 0.01]), CFG.u_max, CFG)
    assert -math.pi <= s[2] < math.pi
    assert s[2] == pytest.approx(math.pi - 0.01 + CFG.u_max * CFG.dt - 2 * math.pi)


# ------------------------------------------------------------------------------ slippery zone


def test_zone_scales_step_length_only_inside() -> None:
    assert CFG.slip_centre is not None
    inside = (*CFG.slip_centre, 0.3)
    outside = (1.0, 1.0, 0.3)
    for start, factor in ((inside, CFG.slip_factor), (outside, 1.0)):
        info = _step_from(start, 1.0)
        step = math.hypot(info["state"][0] - start[0], info["state"][1] - start[1])
        assert step == pytest.approx(factor * CFG.speed * CFG.dt)
        assert info["in_zone"] == (factor != 1.0)
        # The turn rate is not affected by the zone.
        assert info["state"][2] == pytest.approx(0.3 + CFG.dt)


@pytest.mark.parametrize(
    "config", [NO_SLIP, replace(CFG, slip_centre=None), replace(CFG, slip_radius=0.0)]
)
def test_zone_absent_when_disabled(config: DubinsConfig) -> None:
    assert not config.slip_enabled
    info = _step_from((-0.75, 0.0, 0.0), 0.0, config)
    assert not info["in_zone"]
    assert info["state"][0] == pytest.approx(-0.75 + CFG.speed * CFG.dt)
    assert not in_slip_zone(np.array([-0.75, 0.0, 0.0]), config)


# ------------------------------------------------------------------------------ rendering


def test_render_shape_dtype_and_observation() -> None:
    env = DubinsEnv()
    obs, info = env.reset(seed=3)
    assert obs["image"].shape == (64, 64, 3) and obs["image"].dtype == np.uint8
    assert obs["heading"].dtype == np.float32
    th = info["state"][2]
    np.testing.assert_allclose(obs["heading"], [math.cos(th), math.sin(th)], atol=1e-6)
    assert env.observation_space.contains(obs)
    assert info["outcome"] is None


def test_car_moves_in_image_and_subpixel_shifts_show() -> None:
    s = np.array([-0.8, 0.3, 0.5])
    a = render_state(s, CFG).astype(int)
    b = render_state(s + np.array([0.02, 0.0, 0.0]), CFG).astype(int)
    c = render_state(s + np.array([0.01, 0.0, 0.0]), CFG).astype(int)
    d = render_state(s + np.array([0.0, 0.01, 0.0]), CFG).astype(int)
    blue = np.array([20, 50, 235])

    def centroid(img: np.ndarray) -> np.ndarray:
        w = np.clip(1.0 - np.abs(img - blue).sum(-1) / 200.0, 0.0, None)
        rows, cols = np.indices(w.shape)
        return np.array([(cols * w).sum(), (rows * w).sum()]) / w.sum()

    # 0.02 to the right is 0.43 px: the blue mass moves right, not up or down.
    shift = centroid(b) - centroid(a)
    assert 0.2 < shift[0] < 0.7 and abs(shift[1]) < 0.1
    assert np.abs(a - c).max() >= 10 and np.abs(a - d).max() >= 10


def test_heading_changes_image() -> None:
    a = render_state(np.array([0.8, -0.8, 0.0]), CFG).astype(int)
    b = render_state(np.array([0.8, -0.8, 0.5]), CFG).astype(int)
    assert np.abs(a - b).max() >= 20


def test_zone_is_invisible() -> None:
    s = np.array([-0.75, 0.0, 0.1])  # the car sits in the zone
    ref = render_state(s, CFG)
    for cfg in (NO_SLIP, replace(CFG, slip_factor=3.0, slip_radius=0.9, slip_centre=(0.3, 0.2))):
        np.testing.assert_array_equal(render_state(s, cfg), ref)


def test_render_batch_matches_single_and_handles_edges() -> None:
    states = np.array([[-0.8, 0.3, 0.5], [1.49, 1.49, 2.0], [-1.6, 0.0, 0.0], [0.0, 0.55, -1.5]])
    batch = render_batch(states, CFG)
    assert batch.shape == (4, 64, 64, 3)
    for i, s in enumerate(states):
        np.testing.assert_array_equal(batch[i], render_state(s, CFG))


# ------------------------------------------------------------------------------ labels


def test_failure_inside_obstacle() -> None:
    info = _step_from((-0.52, 0.0, 0.0), 0.0)
    assert info["outcome"] == "failure" and info["terminated"] and not info["truncated"]
    assert info["margin"] < 0 and info["reward"] == 0.0


def test_success_in_goal() -> None:
    gx, gy = CFG.goal_centre
    info = _step_from((gx - CFG.goal_radius - 0.01, gy, 0.0), 0.0)
    assert info["outcome"] == "success" and info["terminated"] and info["reward"] == 1.0


def test_incompletion_out_of_bounds() -> None:
    info = _step_from((CFG.bound - 0.01, 0.9, 0.0), 0.0)
    assert info["outcome"] == "incompletion" and info["truncated"] and not info["terminated"]


def test_incompletion_at_time_limit() -> None:
    env = DubinsEnv(replace(CFG, max_steps=10))
    env.reset(options={"state": (-1.0, 1.0, math.pi / 2)})  # turn on the spot in a safe corner
    outcomes = []
    for _ in range(10):
        _, _, terminated, truncated, info = env.step(np.array([CFG.u_max]))
        outcomes.append((info["outcome"], terminated, truncated))
    assert all(o == (None, False, False) for o in outcomes[:-1])
    assert outcomes[-1] == ("incompletion", False, True)


def test_margin_is_signed_distance() -> None:
    assert obstacle_margin(np.array([0.8, 0.0, 0.0]), CFG) == pytest.approx(0.3)
    assert obstacle_margin(np.array([0.0, 0.1, 0.0]), CFG) == pytest.approx(-0.4)


# ------------------------------------------------------------------------------ determinism


def test_seeded_reset_is_deterministic() -> None:
    def roll(seed: int) -> np.ndarray:
        env = DubinsEnv()
        _, info = env.reset(seed=seed)
        rng = np.random.default_rng(seed)
        states = [info["state"]]
        for _ in range(20):
            u = mixed_action(info["state"], CFG, rng, 0.5)
            _, _, term, trunc, info = env.step(np.array([u]))
            states.append(info["state"])
            if term or trunc:
                break
        return np.stack(states)

    np.testing.assert_array_equal(roll(7), roll(7))
    assert not np.array_equal(roll(7)[0], roll(8)[0])


# ------------------------------------------------------------------------------ nominal policy


def test_nominal_reaches_goal_without_zone() -> None:
    env = DubinsEnv(NO_SLIP)
    _, info = env.reset(options={"state": (-1.2, 0.1, 0.0)})
    for _ in range(NO_SLIP.max_steps):
        u = nominal_action(info["state"], NO_SLIP)
        assert -NO_SLIP.u_max <= u <= NO_SLIP.u_max
        _, reward, terminated, truncated, info = env.step(np.array([u]))
        if terminated or truncated:
            break
    assert info["outcome"] == "success" and reward == 1.0


def test_zone_makes_the_nominal_fail_more() -> None:
    seeds = range(40)
    fail_nominal = sum(run_episode(NO_SLIP, s)[0] == "failure" for s in seeds)
    fail_zone = sum(run_episode(CFG, s)[0] == "failure" for s in seeds)
    assert fail_nominal <= 4 and fail_zone >= fail_nominal + 6


def test_mixed_action_bounds_and_extremes() -> None:
    rng = np.random.default_rng(0)
    s = np.array([-1.2, 0.1, 0.0])
    us = [mixed_action(s, CFG, rng, 0.5) for _ in range(200)]
    assert all(-CFG.u_max <= u <= CFG.u_max for u in us)
    assert len(set(us)) > 50  # random draws present
    assert all(mixed_action(s, CFG, rng, 0.0) == nominal_action(s, CFG) for _ in range(5))


# ------------------------------------------------------------------------------ HJ grid


@pytest.fixture(scope="module")
def hj() -> HJGrid:
    return solve_hj(CFG, nx=31, ny=31, ntheta=16)


def test_hj_negative_inside_obstacle(hj: HJGrid) -> None:
    pts = np.array([[0.0, 0.0, 0.0], [0.3, -0.2, 1.0], [-0.2, 0.35, -2.0]])
    assert (hj.value_at(pts) < 0).all()


def test_hj_head_on_close_is_unsafe_although_outside(hj: HJGrid) -> None:
    s = np.array([-0.75, 0.0, 0.0])  # 0.25 from the edge, heading at it: turn radius is 0.8
    assert obstacle_margin(s, CFG) > 0
    assert hj.value_at(s) < 0


def test_hj_heading_away_is_safe(hj: HJGrid) -> None:
    assert hj.value_at(np.array([-0.75, 0.0, math.pi])) > 0
    assert hj.value_at(np.array([0.0, 0.7, 0.0])) > 0  # tangent to the obstacle, above it


def test_hj_value_never_exceeds_margin(hj: HJGrid) -> None:
    S = hj.grid_states()
    assert (hj.values.ravel() <= obstacle_margin(S, hj.config) + 1e-12).all()
    assert hj.info["final_delta"] < 1e-4


def test_hj_solved_without_zone_and_roundtrips(hj: HJGrid, tmp_path: Path) -> None:
    assert not hj.config.slip_enabled
    path = tmp_path / "hj.npz"
    hj.save(path)
    back = HJGrid.load(path)
    np.testing.assert_array_equal(back.values, hj.values)
    assert back.config == hj.config and back.gamma == hj.gamma
    pts = np.random.default_rng(0).uniform(-1.5, 1.5, (50, 3))
    np.testing.assert_allclose(back.value_at(pts), hj.value_at(pts))


def test_hj_safest_action_avoids_from_a_savable_state(hj: HJGrid) -> None:
    s = np.array([-1.3, 0.05, 0.0])
    assert hj.value_at(s) > 0
    for _ in range(60):
        s = step_dynamics(s, float(hj.safest_action(s)), NO_SLIP)
        assert obstacle_margin(s, NO_SLIP) > 0


def test_gymnasium_env_checker() -> None:
    from gymnasium.utils.env_checker import check_env

    with pytest.warns(UserWarning):  # the action range is [-u_max, u_max] by design, not [-1, 1]
        check_env(DubinsEnv(), skip_render_check=True)
