"""The Franka GlobeShelf task (case study 2, ManiSkill3) for the pipeline: `python -m training
franka`, on ManiSkill trajectories (training/franka_data.py). What it brings:

- Two cameras: the wrist and top-down images are stacked on the channel axis inside the model
  (the bundle's encoder still takes them as two named inputs, the decoder returns two images),
  so one encoder sees both views; the centroid branch finds the globe, vase and gripper in either.
- Privileged training targets (never exported): globe and vase positions (decimetres, so that they
  weigh like the Dubins arena's units) and the vase's tilt, read from the recorded env states.
- The graded margin's distance (training/margin.py): l* = clip(d / 0.1 m, -1, 1), d the clearance
  between the vase and what can hit it (the globe, the fingers) where they overlap in height, and
  -1 once the vase is tilted past the failure limit: "do not touch the vase", graded over the
  10 cm (two to three steps of carrying motion) in which a stop is still possible.
- The safety policy is continuous (7-D pd_ee_delta_pose actions): actor-critic in imagination
  (training/value.py, actor = "ddpg") with a few fixed candidate motions in the backup's max;
  the actor moves the hand only (PINNED: no rotation, gripper closed). After calibration it is
  fine-tuned against the pessimistic value of its successor at radii up to q_max
  (training/robust_actor.py), since the pessimistic filter calls it where V is flat.
- The quality gate is the AUROC of e_t between nominal transitions and transitions under the
  paper's shifts: control at dt 0.05 and 0.2 s (held-out episodes recorded at those rates), and
  observation staleness 2 and 4 (the model fed o_{t-L}).
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from training import franka_data
from training.franka_data import CollectConfig, FrankaData
from training.pipeline import (
    TINY,
    EpisodeInputs,
    Job,
    Preset,
    Run,
    Task,
    imminent_failure_scores,
    merge,
    overlay,
)
from training.quality import auroc, filter_means, to_tensor
from training.robust_actor import RobustActorConfig
from training.rssm import RSSM, RSSMConfig
from training.value import ValueTrainConfig
from training.world_model import Stream, WMTrainConfig

PROPRIO = 11
ACTION = 7
IMAGE = 64
PRIV_SCALE = np.array([10, 10, 10, 10, 10, 10, 1], dtype=np.float32)
"""globe xyz, vase xyz in decimetres; tilt in radians."""
ROBOT_BASE = np.array([-0.615, 0.0, 0.0], dtype=np.float32)
VASE_RADIUS, VASE_HEIGHT, GLOBE_RADIUS, FINGER_RADIUS = 0.018, 0.11, 0.03, 0.03
"""FINGER_RADIUS: the fingers around the TCP when closed on the globe (its radius)."""
FAIL_TILT = np.radians(25.0)

PINNED: tuple[float | None, ...] = (None, None, None, 0.0, 0.0, 0.0, -1.0)
"""The safety policy moves the hand (3 learned dims), never rotates it (the data never rotates:
the unpinned actor of the first Franka bundle, 2026-12-13T19:00, turned the hand at 0.98 of full
rate in low-V states, which the nominal policy does not undo) and never lets go (it opened the
gripper in 59 % of states, dropping the globe: an incompletion)."""


def vase_clearance(d: FrankaData) -> np.ndarray:
    """Signed clearance (m) of the vase per frame: the smaller horizontal gap to the globe and to
    the fingers where they reach below the vase's top (else 1 m); -1 once the vase has failed."""
    globe, vase, tilt = d.privileged[:, 0:3], d.privileged[:, 3:6], d.privileged[:, 6]
    tcp = d.proprio[:, 8:11] + ROBOT_BASE
    far = np.float32(1.0)
    g = np.hypot(*(globe[:, :2] - vase[:, :2]).T) - (GLOBE_RADIUS + VASE_RADIUS)
    g = np.where(globe[:, 2] - GLOBE_RADIUS < VASE_HEIGHT, g, far)
    f = np.hypot(*(tcp[:, :2] - vase[:, :2]).T) - (FINGER_RADIUS + VASE_RADIUS)
    f = np.where(tcp[:, 2] - 0.01 < VASE_HEIGHT, f, far)
    return np.where(tilt > FAIL_TILT, -1.0, np.minimum(g, f)).astype(np.float32)


def candidate_actions() -> np.ndarray:
    """Backup candidates: hold still, lift, and a slow move along +-x, +-y; gripper closed (hold
    what is held: opening would drop the globe wherever the arm is)."""
    acts = [np.zeros(ACTION, dtype=np.float32)]
    for axis, sign in ((2, 1.0), (0, 1.0), (0, -1.0), (1, 1.0), (1, -1.0)):
        a = np.zeros(ACTION, dtype=np.float32)
        a[axis] = 0.5 * sign
        acts.append(a)
    out = np.stack(acts)
    out[:, 6] = -1.0
    return out


@dataclass(frozen=True)
class FrankaPreset(Preset):
    train_episodes: int = 600
    calib_episodes: int = 100
    test_episodes: int = 20
    """Held-out nominal-policy episodes per condition (dt 0.1, 0.05, 0.2) for the quality gate."""
    max_steps: int | None = None
    workers: int = 2
    staleness: tuple[int, ...] = (2, 4)
    shift_dts: tuple[float, ...] = (0.05, 0.2)
    fail_horizon: int = 10
    """V's score: does V(feat) <= 0 flag the steps within this many steps of a failure?"""


DEFAULTS = FrankaPreset(
    rssm=RSSMConfig(image_channels=6, proprio_size=PROPRIO, action_size=ACTION, privileged_size=7,
                    deter=128, stoch=32, hidden=256, embed=128, cnn_depth=32, keypoints=12,
                    decoder_depth=24),
    # 9,000 updates (earlier bundles had 3,000): mean nominal e_t 0.61 -> 0.30 and the AUROC of
    # e_t against dt 0.2 / staleness 2 / 4 from 0.77 / 0.60 / 0.67 to 0.88 / 0.73 / 0.82, which
    # turned into fewer failures under the shifts (docs/results/franka.md).
    wm=WMTrainConfig(steps=9000, chunk=16),
    value=ValueTrainConfig(steps=8000, tau=0.02, actor="ddpg", pinned=PINNED),
    margin_scale=0.1,  # metres of clearance
    robust_actor=RobustActorConfig(),
    policy="actor",
    # The bundle's PGD default: 2 steps with the warm start. 4 restarts were chosen on the
    # 3,000-update bundle of 2026-12-14T00:59: on 1,200 calibration states, whole episodes at
    # their recorded ACI radii (`benchmarks.pgd_gap --centres --whole-episodes`), it changed the
    # decision of a 100-step x 16-restart cold solve in 2.0 % of states against 2.3 % for 5 x 4
    # cold, for 3 value calls instead of 6; on the 9,000-update bundle no setting changes it at
    # the recorded radii (docs/results/franka.md), and pessimistic / latentsafe stays under 1.5x.
    # Two restarts since bundle 1.2.0: over the 1,060 steps of the recorded replay set
    # (`benchmarks.bundle_agreement` against the 100 x 16 cold solve) neither 2 x 4 nor 2 x 2
    # changes a decision, and on 600 random observations both change 0.2 % (`benchmarks.pgd_gap`),
    # for half the rows in every value call.
    pgd_steps=2,
    pgd_restarts=2,
    pgd_warm_start=True,
    export_before_baselines=True,
)

TINY_FRANKA: dict[str, Any] = {
    "train_episodes": 3, "calib_episodes": 3, "test_episodes": 1, "max_steps": 12, "workers": 1,
    "wm": {"steps": 20, "batch": 4, "chunk": 6},
    "value": {"steps": 40, "warmup_steps": 10, "ckpt_every": 20},
    "alpha_cal": 0.5, "alpha_traj": 0.5,
    "margin_fit": {"steps": 30, "batch": 64},
    "baselines": {"ensemble": {"steps": 20}},
    "robust_actor": {"steps": 10, "batch": 64, "pgd_steps": 2, "log_every": 5, "ckpt_every": 5},
}

PRESETS: dict[str, FrankaPreset] = {
    "full": DEFAULTS,
    "tiny": overlay(DEFAULTS, merge(TINY, TINY_FRANKA)),
}


def test_dir(work: Path, dt: float) -> Path:
    """Where the quality gate's held-out episodes at control period dt live."""
    return work / f"test_dt{dt:g}"


def images(d: FrankaData, idx: slice | np.ndarray | None = None) -> np.ndarray:
    """Both cameras stacked on the channel axis: uint8 [N, 64, 64, 6]."""
    sel = slice(None) if idx is None else idx
    return np.concatenate([d.wrist_rgb[sel], d.top_rgb[sel]], axis=-1)


def episodes(d: FrankaData) -> list[slice]:
    return [slice(int(s), int(s) + int(n)) for s, n in zip(d.episode_start, d.episode_frames,
                                                            strict=True)]


def inputs(d: FrankaData, sl: slice, staleness: int = 0) -> EpisodeInputs:
    idx = np.arange(sl.start, sl.stop)
    obs_idx = np.maximum(idx - staleness, sl.start)
    return (to_tensor(images(d, obs_idx)), to_tensor(d.proprio[obs_idx]),
            to_tensor(d.action[idx]))


@torch.no_grad()
def filtered(model: RSSM, d: FrankaData, sl: slice, staleness: int = 0) -> tuple[Tensor, ...]:
    """h, posterior and prior means along one episode; with staleness L the model sees
    o_{max(t - L, 0)} at step t while the actions are the ones really taken."""
    return filter_means(model, *inputs(d, sl, staleness))


def episode_errors(model: RSSM, d: FrankaData, staleness: int = 0) -> list[np.ndarray]:
    """e_t along each episode (from step 1), the model fed observations `staleness` steps old."""
    out = []
    for sl in episodes(d):
        _, post, prior = filtered(model, d, sl, staleness)
        out.append((post - prior)[1:].norm(dim=-1).numpy())
    return out


class FrankaTask(Task):
    name = "franka"
    version = "1.0.0"
    cameras = ("wrist_rgb", "top_rgb")
    calibration_source = "held-out nominal-policy episodes"

    def __init__(self, preset: FrankaPreset) -> None:
        super().__init__(preset)
        self.p: FrankaPreset = preset

    # -- data
    def _collect(self, job: Job, out: Path, train: int, calib: int, seed: int,
                 control_dt: float = 0.1) -> None:
        franka_data.collect(CollectConfig(out=out, train=train, calib=calib,
                                          workers=self.p.workers, seed=seed,
                                          control_dt=control_dt, max_steps=self.p.max_steps,
                                          progress=job.progress))

    def collect(self, job: Job) -> dict[str, FrankaData]:
        """Training (data policy) and calibration (nominal policy) splits, and the held-out
        nominal episodes of the quality gate at dt 0.1 and at each shifted dt."""
        p, data_dir = self.p, job.work / "data"
        self._collect(job, data_dir, p.train_episodes, p.calib_episodes, job.seed)
        out = {"train": franka_data.load_split(data_dir, "train"),
               "calib": franka_data.load_split(data_dir, "calib")}
        for k, dt in enumerate((0.1, *p.shift_dts)):
            d = test_dir(job.work, dt)
            self._collect(job, d, 0, p.test_episodes, job.seed + 50_000 * (k + 1), control_dt=dt)
            out[f"test_dt{dt:g}"] = franka_data.load_split(d, "calib")
        for name, d in out.items():
            counts = {o: int((d.outcome == o).sum()) for o in franka_data.OUTCOMES}
            self.log(f"data {name}: {len(d.outcome)} episodes, {len(d)} frames, {counts}")
        return out

    def stream(self, train: FrankaData, job: Job) -> Stream:
        return Stream(image=images(train), proprio=train.proprio.astype(np.float32),
                      action=train.action.astype(np.float32),
                      privileged=(train.privileged * PRIV_SCALE).astype(np.float32),
                      failure=train.fail.astype(bool), first=train.first.astype(bool))

    def episode_inputs(self, split: FrankaData, staleness: int = 0) -> Iterator[EpisodeInputs]:
        for sl in episodes(split):
            yield inputs(split, sl, staleness)

    def margin_distance(self, split: FrankaData) -> list[np.ndarray]:
        clr = vase_clearance(split)
        return [clr[sl] for sl in episodes(split)]

    def failures(self, split: FrankaData) -> list[np.ndarray]:
        return [split.fail[sl].astype(bool) for sl in episodes(split)]

    def candidate_actions(self) -> np.ndarray:
        return candidate_actions()

    # -- quality
    def quality(self, run: Run) -> dict[str, Any]:
        """AUROC of e_t against the shifts, and how well V flags imminent failures."""
        p, model, data = self.p, run.model, run.data
        assert run.learner is not None
        nominal = data["test_dt0.1"]
        e_nom = np.concatenate(episode_errors(model, nominal) or [np.zeros(0)])
        res: dict[str, Any] = {"transitions": len(e_nom), "e_nominal_mean": float(e_nom.mean()),
                               "e_nominal_p90": float(np.quantile(e_nom, 0.9))}
        for dt in p.shift_dts:
            e = np.concatenate(episode_errors(model, data[f"test_dt{dt:g}"]))
            res[f"auroc_dt_{dt:g}"] = auroc(e_nom, e)
            res[f"e_dt_{dt:g}_mean"] = float(e.mean())
        for L in p.staleness:
            e = np.concatenate(episode_errors(model, nominal, staleness=L))
            res[f"auroc_staleness_{L}"] = auroc(e_nom, e)
            res[f"e_staleness_{L}_mean"] = float(e.mean())
        # V against "fails within fail_horizon steps" on every held-out episode (all conditions)
        tests = [data[k] for k in data if k.startswith("test_")]
        res.update(imminent_failure_scores(model, run.learner.value, self, tests,
                                           p.fail_horizon))
        self.log("quality: " + json.dumps(res))
        return res

    # -- export
    def observation(self) -> list[dict[str, Any]]:
        return [
            {"name": "wrist_rgb", "shape": [IMAGE, IMAGE, 3], "dtype": "uint8", "low": 0,
             "high": 255},
            {"name": "top_rgb", "shape": [IMAGE, IMAGE, 3], "dtype": "uint8", "low": 0,
             "high": 255},
            {"name": "proprio", "shape": [PROPRIO], "dtype": "float32", "low": -4.0,
             "high": 4.0},
        ]

    def encoder_examples(self, data: dict[str, Any]) -> tuple[Tensor, ...]:
        d = data["calib"]
        return (to_tensor(d.wrist_rgb[:2]), to_tensor(d.top_rgb[:2]),
                to_tensor(d.proprio[:2].astype(np.float32)))

    def example_actions(self) -> Tensor:
        return torch.from_numpy(candidate_actions()[1:3].copy())

    def description(self) -> str:
        return ("Franka Panda GlobeShelf-v1 (ManiSkill3, panda_wristcam, pd_ee_delta_pose at "
                "10 Hz): wrist and top-down 64x64 RGB + 11-D proprio, 7-D actions. RSSM with "
                "Gaussian stochastic units (means as summaries), value and continuous safety "
                "policy by actor-critic in imagination, q_max by trajectory-level conformal "
                "calibration.")

    def dataset(self, data: dict[str, Any]) -> str:
        counts = {k: {o: int((v.outcome == o).sum()) for o in franka_data.OUTCOMES}
                  for k, v in data.items()}
        return f"GlobeShelf-v1 scripted episodes, ManiSkill trajectory format {counts}"

    def metrics(self, quality: dict[str, Any], model: RSSM) -> dict[str, Any]:
        return {"quality": quality, "preset": self.preset.name, "rssm": asdict(model.cfg)}


def task(preset: str = "full", **changes: Any) -> FrankaTask:
    """The task with a named preset and optional overrides (an overlay mapping)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; known: {sorted(PRESETS)}")
    return FrankaTask(overlay(PRESETS[preset], changes) if changes else PRESETS[preset])
