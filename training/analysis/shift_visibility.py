r"""`python -m training.analysis.shift_visibility`: how visible a recorded shift is in the true
state's one-step transitions, a reference for what e_t's AUROC can reach.

A world model's one-step error can only see a shift that changes what one step does. Where a
recording holds the simulator's true state (ManiSkill's `env_states`, the joint positions and
velocities), a small regression of the next state on the current state and the action, fitted on
half of the nominal episodes, gives the same kind of error on the other half and on the shifted
episodes; its AUROC says how separable the two are from one step of true state, with no images and
no learned latent. It is a reference, not a bound (a richer predictor or a longer history can do
better), but a learned error far below it says the model lost something, and a target above it
says the shift is hard to see in one step at all.

    python -m training.analysis.shift_visibility --nominal D/test_*.h5 --shift D/shift_*.h5 \
        --state obs/agent/qpos env_states/actors/cube --json out.json

Two predictors, each a ridge regression of the standardised state change: linear in (state,
action), and with every pairwise product of the state and action added (quadratic). numpy only:
a linear solve of a few hundred columns needs no learning library.
"""

from __future__ import annotations

import argparse
import json
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from service.bundle.quality import auroc
from training.recordings import ReadOptions, Recording, concat, read


@dataclass(frozen=True)
class Visibility:
    state_keys: tuple[str, ...]
    nominal_fit_episodes: int
    nominal_eval_transitions: int
    shift_transitions: int
    auroc_linear: float
    auroc_quadratic: float


def transitions(rec: Recording) -> tuple[np.ndarray, np.ndarray]:
    """Per transition of every episode: inputs (state, the action taken) and the state's
    change (a frame's action is the one taken there, as `fit` reads it)."""
    xs, ys = [], []
    for sl in rec.slices():
        s, act = rec.state[sl].astype(np.float64), rec.action[sl].astype(np.float64)
        if len(s) < 2:
            continue
        xs.append(np.concatenate([s[:-1], act[:-1]], axis=1))
        ys.append(s[1:] - s[:-1])
    if not xs:
        raise ValueError(f"{rec.source}: no episode with a transition")
    return np.concatenate(xs), np.concatenate(ys)


def _quadratic(x: np.ndarray) -> np.ndarray:
    iu = np.triu_indices(x.shape[1])
    return np.concatenate([x, (x[:, :, None] * x[:, None, :])[:, iu[0], iu[1]]], axis=1)


def _ridge_errors(x_fit: np.ndarray, y_fit: np.ndarray, evals: list[np.ndarray],
                  evals_y: list[np.ndarray], ridge: float) -> list[np.ndarray]:
    mu, sd = x_fit.mean(0), x_fit.std(0) + 1e-8
    ysd = y_fit.std(0) + 1e-8

    def design(x: np.ndarray) -> np.ndarray:
        z = (x - mu) / sd
        return np.concatenate([z, np.ones((len(z), 1))], axis=1)

    a = design(x_fit)
    w = np.linalg.solve(a.T @ a + ridge * np.eye(a.shape[1]), a.T @ (y_fit / ysd))
    return [np.linalg.norm(design(x) @ w - y / ysd, axis=1) for x, y in zip(evals, evals_y,
                                                                              strict=True)]


def visibility(nominal: Recording, shift: Recording, ridge: float = 1e-2) -> tuple[float, float,
                                                                                    int, int, int]:
    """AUROC of the linear and the quadratic predictor's error, nominal (every other episode,
    the rest fit it) against the shift; and the counts behind them."""
    idx = np.arange(len(nominal.episode_frames))
    fit_part, eval_part = nominal.select(idx[::2]), nominal.select(idx[1::2])
    x_fit, y_fit = transitions(fit_part)
    x_ev, y_ev = transitions(eval_part)
    x_sh, y_sh = transitions(shift)
    out = []
    for lift in (lambda x: x, _quadratic):
        xf = lift(x_fit)
        e_ev, e_sh = _ridge_errors(xf, y_fit, [lift(x_ev), lift(x_sh)], [y_ev, y_sh],
                                   ridge * len(xf))
        out.append(auroc(e_ev, e_sh))
    return out[0], out[1], len(fit_part.episode_frames), len(x_ev), len(x_sh)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m training.analysis.shift_visibility",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--nominal", type=Path, nargs="+", required=True)
    ap.add_argument("--shift", type=Path, nargs="+", required=True)
    ap.add_argument("--state", nargs="+", required=True, metavar="KEY",
                    help="true-state arrays per frame (e.g. obs/agent/qpos env_states/actors/cube)")
    ap.add_argument("--ridge", type=float, default=1e-2)
    ap.add_argument("--json", type=Path, default=None)
    a = ap.parse_args(argv)
    opts = ReadOptions(state=tuple(a.state), progress=False)
    nominal = concat([read(p, opts) for p in a.nominal])
    shift = concat([read(p, opts) for p in a.shift])
    lin, quad, n_fit, n_ev, n_sh = visibility(nominal, shift, a.ridge)
    res = Visibility(tuple(a.state), n_fit, n_ev, n_sh, lin, quad)
    print(f"one-step predictability of the true state ({', '.join(a.state)}): AUROC nominal "
          f"against the shift, linear {lin:.3f}, quadratic {quad:.3f} ({n_ev} nominal and "
          f"{n_sh} shifted transitions; fitted on {n_fit} nominal episodes)")
    if a.json is not None:
        a.json.parent.mkdir(parents=True, exist_ok=True)
        a.json.write_text(json.dumps(asdict(res), indent=2) + "\n")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
