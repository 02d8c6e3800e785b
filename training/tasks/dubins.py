"""The Dubins car (case study 1) as a pipeline task: `python -m training dubins`.

Data are rolled on the privileged state (training/dubins_data.py) and rendered when read. The
margin is graded by the signed distance to the obstacle; the safety policy is the greedy argmax
over three turn rates; the quality gate is the AUROC of e_t under slip factors 1.25 and 1.5 (the
next state recomputed with a faster car), its response to displacements, and V against the
grid-solved HJ value.
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import asdict, dataclass, replace
from typing import Any

import numpy as np
import torch
from torch import Tensor

from envs.dubins import DubinsConfig, obstacle_margin, render_batch, step_dynamics
from training import dubins_data
from training.pipeline import TINY, EpisodeInputs, Job, Preset, Run, Task, merge, overlay
from training.quality import (
    auroc,
    binary_scores,
    filter_means,
    history_feats,
    one_step_errors,
    to_tensor,
)
from training.rssm import RSSM
from training.value import ValueTrainConfig
from training.world_model import Stream, WMTrainConfig

ACTIONS = np.array([-1.25, 0.0, 1.25], dtype=np.float32)


@dataclass(frozen=True)
class DubinsPreset(Preset):
    train_episodes: int = 1500
    calib_episodes: int = 100
    test_episodes: int = 100
    calib_p_random: tuple[float, float] = (0.0, 0.5)
    hj_grid: tuple[int, int, int] = (81, 81, 48)
    v_score_grid: tuple[int, int, int] = (41, 41, 8)
    max_quality_transitions: int = 4000


DEFAULTS = DubinsPreset(
    wm=WMTrainConfig(steps=3000, chunk=16),
    value=ValueTrainConfig(steps=12000, tau=0.02),
    margin_scale=0.5,
    # the obstacle's radius, about the head-on doom distance (0.525 at turn radius 0.8)
    policy="greedy",
    pgd_steps=1,
    pgd_restarts=1,
    pgd_warm_start=False,
    # The bundle's PGD default: 1 step x 1 restart (from the centre), no warm start. The balls
    # are small (q_max 0.12) and V is nearly linear across them, so one normalised-gradient step
    # projected onto the sphere is within 1e-3 of a 100-step x 16-restart solve. On 14,680 states
    # of 300 episodes driven without and with the slippery zone (`training.analysis.pgd_states
    # --env dubins`, `benchmarks.pgd_gap --whole-episodes`) no decision differed from that
    # reference, for this as for 20 x 4; random restarts and the warm start changed no decision
    # either, and cost a few per cent a step. Two value calls a step instead of 21.
)

TINY_DUBINS: dict[str, Any] = {
    "train_episodes": 40, "calib_episodes": 12, "test_episodes": 6,
    "wm": {"steps": 30, "batch": 8, "chunk": 8},
    "value": {"steps": 60, "warmup_steps": 20, "ckpt_every": 30},
    "alpha_cal": 0.2,
    "hj_grid": (21, 21, 12), "v_score_grid": (9, 9, 4), "max_quality_transitions": 300,
    "margin_fit": {"steps": 40, "batch": 256},
    "baselines": {"ensemble": {"steps": 30}},
}

PRESETS: dict[str, DubinsPreset] = {
    "full": DEFAULTS,
    "tiny": overlay(DEFAULTS, merge(TINY, TINY_DUBINS)),
}


class DubinsTask(Task):
    name = "dubins"
    version = "1.1.0"
    cameras = ("image",)
    calibration_source = "held-out nominal-dynamics episodes"
    action_low, action_high = -1.25, 1.25

    def __init__(self, preset: DubinsPreset, env: DubinsConfig | None = None) -> None:
        super().__init__(preset)
        self.p: DubinsPreset = preset
        self.env = (env or DubinsConfig()).no_slip()

    # -- data
    def collect(self, job: Job) -> dict[str, Any]:
        p, data = self.p, {}
        # calibration and quality use the task's own starts (nominal operation); training data
        # starts half of its episodes anywhere, for coverage
        splits = {"train": (p.train_episodes, job.seed, None, 0.5),
                  "calib": (p.calib_episodes, job.seed + 10_000, p.calib_p_random, 0.0),
                  "test": (p.test_episodes, job.seed + 20_000, p.calib_p_random, 0.0)}
        for split, (n, seed, pr, anywhere) in splits.items():
            path = job.work / "data" / f"{split}.npz"
            if path.is_file():
                data[split] = dubins_data.load(path)
            else:
                data[split] = dubins_data.collect(self.env, n, seed, progress=job.progress,
                                                  p_random=pr, p_anywhere=anywhere)
                dubins_data.save(path, data[split])
            self.log(f"data {split}: {dubins_data.summary(data[split])}")
        return data

    def stream(self, train: dict, job: Job) -> Stream:
        return dubins_data.to_stream(train, self.env, progress=job.progress)

    def states(self, data: dict) -> Iterator[tuple[np.ndarray, np.ndarray]]:
        """(states [L + 1, 3], actions [L]) per episode."""
        for i, L in enumerate(data["lengths"]):
            yield data["states"][i, : int(L) + 1], data["actions"][i, : int(L)]

    def episode_inputs(self, split: dict, staleness: int = 0) -> Iterator[EpisodeInputs]:
        for st, acts in self.states(split):
            if staleness:
                st = st[np.maximum(np.arange(len(st)) - staleness, 0)]
            obs = dubins_data.observation(st, self.env)
            yield (to_tensor(obs["image"]), to_tensor(obs["heading"]),
                   to_tensor(acts.reshape(-1, 1).astype(np.float32)))

    def margin_distance(self, split: dict) -> list[np.ndarray]:
        return [obstacle_margin(st, self.env) for st, _ in self.states(split)]

    def candidate_actions(self) -> np.ndarray:
        return ACTIONS

    # -- quality
    @torch.no_grad()
    def quality(self, run: Run) -> dict[str, Any]:
        """AUROC of e_t (slip 1.25, 1.5), response to displacements, V against the HJ grid."""
        p, env, model, test = self.p, self.env, run.model, run.data["test"]
        assert run.learner is not None
        rng = np.random.default_rng(run.job.seed + 7)
        H, S, A, prev_states, next_states = [], [], [], [], []
        for st, acts in self.states(test):
            obs = dubins_data.observation(st, env)
            h, post, _ = filter_means(model, to_tensor(obs["image"]), to_tensor(obs["heading"]),
                                      to_tensor(acts.reshape(-1, 1)))
            # transitions t -> t+1 whose start is outside the obstacle
            keep = np.nonzero(np.hypot(st[:-1, 0], st[:-1, 1]) > env.obstacle_radius)[0]
            H.append(h[keep])
            S.append(post[keep])
            A.append(acts[keep])
            prev_states.append(st[:-1][keep])
            next_states.append(st[1:][keep])
        h = torch.cat(H)
        s = torch.cat(S)
        a = np.concatenate(A)
        prev = np.concatenate(prev_states)
        nxt = np.concatenate(next_states)
        if len(a) > p.max_quality_transitions:
            pick = rng.choice(len(a), p.max_quality_transitions, replace=False)
            h, s, a, prev, nxt = h[pick], s[pick], a[pick], prev[pick], nxt[pick]
        at = to_tensor(a.reshape(-1, 1).astype(np.float32))

        def errors(states: np.ndarray) -> np.ndarray:
            out = []
            for k in range(0, len(states), 512):
                obs = dubins_data.observation(states[k : k + 512], env)
                out.append(one_step_errors(model, h[k : k + 512], s[k : k + 512],
                                           at[k : k + 512], to_tensor(obs["image"]),
                                           to_tensor(obs["heading"])).numpy())
            return np.concatenate(out)

        e_nom = errors(nxt)
        result: dict[str, Any] = {"transitions": len(e_nom), "e_nominal_mean": float(e_nom.mean()),
                                  "e_nominal_p90": float(np.quantile(e_nom, 0.9))}
        for f in (1.25, 1.5):
            e_f = errors(_shifted_next(prev, a, env, f))
            result[f"auroc_slip_{f}"] = auroc(e_nom, e_f)
            result[f"e_slip_{f}_mean"] = float(e_f.mean())
        disp = {}
        for d in (0.025, 0.05, 0.1, 0.2):
            ang = rng.uniform(0, 2 * np.pi, len(nxt))
            moved = nxt.copy()
            moved[:, 0] += d * np.cos(ang)
            moved[:, 1] += d * np.sin(ang)
            e_d = errors(moved)
            disp[str(d)] = {"e_mean": float(e_d.mean()), "auroc": auroc(e_nom, e_d)}
        result["displacement"] = disp

        from envs.dubins_hj import HJGrid, solve_hj

        hj_path = run.job.work / f"hj_{'x'.join(map(str, p.hj_grid))}.npz"
        if hj_path.is_file():
            grid = HJGrid.load(hj_path)
        else:
            nx, ny, nt = p.hj_grid
            grid = solve_hj(env.no_slip(), nx=nx, ny=ny, ntheta=nt)
            grid.save(hj_path)
        gx, gy, gt = p.v_score_grid
        b = env.bound - 0.1
        X, Y, TH = np.meshgrid(np.linspace(-b, b, gx), np.linspace(-b, b, gy),
                               np.linspace(-np.pi, np.pi, gt, endpoint=False), indexing="ij")
        states = np.stack([X.ravel(), Y.ravel(), TH.ravel()], -1)
        states = states[np.hypot(states[:, 0], states[:, 1]) > env.obstacle_radius]
        v_learned = []
        for k in range(0, len(states), 512):
            f = _history_feat(model, states[k : k + 512], env)
            v_learned.append(run.learner.value(f).squeeze(-1).numpy())
        v = np.concatenate(v_learned)
        v_true = grid.value_at(states)
        result["value_vs_hj"] = binary_scores(v > 0.0, v_true > 0.0)
        result["value_vs_hj_at_delta"] = binary_scores(v > p.delta, v_true > 0.0)
        if p.margin_scale is not None:  # V should be the HJ value in the margin's units
            graded = np.clip(v_true / p.margin_scale, -1.0, 1.0)
            result["value_vs_hj_graded_mae"] = float(np.abs(v - graded).mean())
            near = np.abs(graded) < 0.5
            result["value_vs_hj_graded_mae_near"] = float(np.abs(v - graded)[near].mean())
        self.log("quality: " + json.dumps({k: v for k, v in result.items()
                                           if k != "displacement"}))
        self.log("quality: displacement " + json.dumps(disp))
        return result

    # -- export
    def observation(self) -> list[dict[str, Any]]:
        return [
            {"name": "image", "shape": [64, 64, 3], "dtype": "uint8", "low": 0, "high": 255},
            {"name": "heading", "shape": [2], "dtype": "float32", "low": -1.0, "high": 1.0},
        ]

    def encoder_examples(self, data: dict[str, Any]) -> tuple[Tensor, ...]:
        img = torch.from_numpy(render_batch(np.array([[-1.0, 0.2, 0.1], [0.5, -0.8, 2.0]]),
                                            self.env))
        return img, torch.tensor([[1.0, 0.0], [0.0, 1.0]])

    def example_actions(self) -> Tensor:
        return torch.tensor([[0.5], [-1.0]])

    def description(self) -> str:
        return ("Dubins car (case study 1): 64x64 RGB + (cos, sin) heading, turn rate in "
                "[-1.25, 1.25]. RSSM with Gaussian stochastic units (means as summaries), value "
                "by discounted safety Bellman backups in imagination, q_max by trajectory-level "
                "conformal calibration. Trained without the slippery zone.")

    def dataset(self, data: dict[str, Any]) -> str:
        return (f"dubins mixed random/nominal, no slippery zone "
                f"({dubins_data.summary(data['train'])})")

    def metrics(self, quality: dict[str, Any], model: RSSM) -> dict[str, Any]:
        return {"quality": quality, "env": asdict(self.env), "preset": self.preset.name}


def _shifted_next(states: np.ndarray, actions: np.ndarray, env: DubinsConfig,
                  factor: float) -> np.ndarray:
    """Next states if the speed were multiplied by `factor` on this step."""
    return step_dynamics(states, actions, replace(env, slip_factor=factor, slip_centre=(0.0, 0.0),
                                                  slip_radius=100.0))


def _history_feat(model: RSSM, states: np.ndarray, env: DubinsConfig, steps: int = 4) -> Tensor:
    """Encode states as the service holds them: after `steps` straight (u = 0) predecessors."""
    hist = [states]
    for _ in range(steps):
        q = hist[-1].copy()
        q[:, 0] -= env.speed * env.dt * np.cos(q[:, 2])
        q[:, 1] -= env.speed * env.dt * np.sin(q[:, 2])
        hist.append(q)
    frames = []
    for st in reversed(hist):
        obs = dubins_data.observation(st, env)
        frames.append((to_tensor(obs["image"]), to_tensor(obs["heading"])))
    zeros = torch.zeros(len(states), 1)
    return history_feats(model, frames, [zeros] * steps)


def task(preset: str = "full", **changes: Any) -> DubinsTask:
    """The task with a named preset and optional overrides (an overlay mapping)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; known: {sorted(PRESETS)}")
    return DubinsTask(overlay(PRESETS[preset], changes) if changes else PRESETS[preset])

