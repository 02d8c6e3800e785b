"""`python -m training franka`: the Franka GlobeShelf bundle, stage by stage, each resumable.

collect -> world model -> safety value -> calibrate -> quality -> export, as for Dubins
(training/dubins.py), on ManiSkill trajectories (training/franka_data.py). What differs:

- Two cameras: the wrist and top-down images are stacked on the channel axis inside the model
  (the bundle's encoder still takes them as two named inputs, the decoder returns two images),
  so one encoder sees both views; the centroid branch finds the globe, vase and gripper in either.
- Privileged training targets (never exported): globe and vase positions (decimetres, so that they
  weigh like the Dubins arena's units) and the vase's tilt, read from the recorded env states.
- The margin is graded like Dubins's (training/margin.py): the world model's hinge head is
  refitted on frozen features to l* = clip(d / 0.1 m, -1, 1), d the clearance between the vase
  and what can hit it (the globe, the fingers) where they overlap in height, and -1 once
  the vase is tilted past the failure limit: "do not touch the vase", graded over the 10 cm
  (two to three steps of carrying motion) in which a stop is still possible.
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
import math
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor, nn

from service.bundle import Manifest
from training import franka_data
from training.baselines import BaselineConfig, BaselineParts, EnsembleConfig, baselines_stage
from training.export import ValueAndGrad, write_bundle
from training.franka_data import CollectConfig, FrankaData
from training.margin import MarginFitConfig, episode_samples, graded_target, margin_stage
from training.quality import auroc, filter_means, to_tensor, trajectory_q_max
from training.robust_actor import RobustActorConfig, train_robust_actor
from training.rssm import RSSM, DynamicsRole, MarginRole, PosteriorRole, RSSMConfig
from training.value import ValueLearner, ValueTrainConfig, train_value
from training.world_model import Stream, WMTrainConfig, finished_world_model, train_world_model

PROPRIO = 11
ACTION = 7
IMAGE = 64
PRIV_SCALE = np.array([10, 10, 10, 10, 10, 10, 1], dtype=np.float32)
"""globe xyz, vase xyz in decimetres; tilt in radians."""
ROBOT_BASE = np.array([-0.615, 0.0, 0.0], dtype=np.float32)
VASE_RADIUS, VASE_HEIGHT, GLOBE_RADIUS, FINGER_RADIUS = 0.018, 0.11, 0.03, 0.03
"""FINGER_RADIUS: the fingers around the TCP when closed on the globe (its radius)."""
FAIL_TILT = np.radians(25.0)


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


PINNED: tuple[float | None, ...] = (None, None, None, 0.0, 0.0, 0.0, -1.0)
"""The safety policy moves the hand (3 learned dims), never rotates it (the data never rotates:
the unpinned actor of the first Franka bundle, 2026-12-13T19:00, turned the hand at 0.98 of full
rate in low-V states, which the nominal policy does not undo) and never lets go (it opened the
gripper in 59 % of states, dropping the globe: an incompletion)."""


@dataclass(frozen=True)
class FrankaPreset:
    name: str = "full"
    train_episodes: int = 600
    calib_episodes: int = 100
    test_episodes: int = 20
    """Held-out nominal-policy episodes per condition (dt 0.1, 0.05, 0.2) for the quality gate."""
    max_steps: int | None = None
    workers: int = 2
    rssm: RSSMConfig = field(default_factory=lambda: RSSMConfig(
        image_channels=6, proprio_size=PROPRIO, action_size=ACTION, privileged_size=7,
        deter=128, stoch=32, hidden=256, embed=128, cnn_depth=32, keypoints=12,
        decoder_depth=24))
    wm: WMTrainConfig = field(default_factory=lambda: WMTrainConfig(steps=9000, chunk=16))
    """9,000 updates (earlier bundles had 3,000): mean nominal e_t 0.61 -> 0.30 and the AUROC of
    e_t against dt 0.2 / staleness 2 / 4 from 0.77 / 0.60 / 0.67 to 0.88 / 0.73 / 0.82, which
    turned into fewer failures under the shifts (docs/results/franka.md)."""
    value: ValueTrainConfig = field(default_factory=lambda: ValueTrainConfig(
        steps=8000, tau=0.02, actor="ddpg", pinned=PINNED))
    alpha_cal: float = 0.05
    alpha_traj: float = 0.1
    delta: float = 0.15
    staleness: tuple[int, ...] = (2, 4)
    shift_dts: tuple[float, ...] = (0.05, 0.2)
    fail_horizon: int = 10
    """V's score: does V(feat) <= 0 flag the steps within this many steps of a failure?"""
    margin_scale: float | None = 0.1
    """Graded margin clip(clearance / scale, -1, 1) in metres; None keeps the hinge head."""
    margin_fit: MarginFitConfig = field(default_factory=MarginFitConfig)
    baselines: BaselineConfig | None = field(default_factory=BaselineConfig)
    """ACoFi's and UNISafe's networks (None: the bundle ships the paper's method only)."""
    pgd_steps: int = 2
    """The bundle's PGD default: 2 steps x 4 restarts with the warm start. Chosen on the
    3,000-update bundle of 2026-12-14T00:59: on 1,200 calibration states, whole episodes at their
    recorded ACI radii (`benchmarks.pgd_gap --centres --whole-episodes`), it changed the decision
    of a 100-step x 16-restart cold solve in 2.0 % of states against 2.3 % for 5 x 4 cold, for 3
    value calls instead of 6; on the 9,000-update bundle no setting changes it at the recorded
    radii (docs/results/franka.md), and pessimistic / latentsafe stays under 1.5x."""
    pgd_restarts: int = 4
    pgd_warm_start: bool = True
    """One restart starts at the previous step's worst-case offset (service/pgd.py)."""
    robust_actor: RobustActorConfig | None = field(default_factory=RobustActorConfig)
    """Fine-tune the safety policy against the pessimistic successor value at q_max-scale
    radii (training/robust_actor.py); None exports the DDPG actor as trained."""


PRESETS: dict[str, FrankaPreset] = {
    "full": FrankaPreset(),
    "tiny": FrankaPreset(
        name="tiny",
        train_episodes=3,
        calib_episodes=3,
        test_episodes=1,
        max_steps=12,
        workers=1,
        rssm=RSSMConfig(image_channels=6, proprio_size=PROPRIO, action_size=ACTION,
                        privileged_size=7, deter=32, stoch=8, hidden=64, embed=32, cnn_depth=8,
                        keypoints=4, decoder_depth=8),
        wm=WMTrainConfig(steps=20, batch=4, chunk=6, ckpt_every=10, log_every=10),
        value=ValueTrainConfig(steps=40, batch=64, horizon=3, hidden=64, layers=2,
                               warmup_steps=10, log_every=20, ckpt_every=20, actor="ddpg",
                               pinned=PINNED),
        alpha_cal=0.5,
        alpha_traj=0.5,
        margin_fit=MarginFitConfig(steps=30, batch=64),
        baselines=BaselineConfig(ensemble=EnsembleConfig(members=5, hidden=32, steps=20,
                                                         batch=64)),
        robust_actor=RobustActorConfig(steps=10, batch=64, pgd_steps=2, log_every=5,
                                       ckpt_every=5),
    ),
}


@dataclass(frozen=True)
class FrankaJob:
    work: Path = Path("runs/franka")
    out: Path = Path("exported_models/franka")
    preset: str = "full"
    seed: int = 0
    progress: bool = True
    threads: int = 2
    wm_steps: int | None = None
    """World-model updates instead of the preset's (a longer run in its own work folder)."""


def log(msg: str) -> None:
    print(f"[franka {time.strftime('%H:%M:%S')}] {msg}", flush=True)


# ---------------------------------------------------------------------------------------------
# data


def _collect(job: FrankaJob, p: FrankaPreset, out: Path, train: int, calib: int, seed: int,
             control_dt: float = 0.1) -> None:
    franka_data.collect(CollectConfig(out=out, train=train, calib=calib, workers=p.workers,
                                      seed=seed, control_dt=control_dt, max_steps=p.max_steps,
                                      progress=job.progress))


def test_dir(job: FrankaJob, dt: float) -> Path:
    return job.work / f"test_dt{dt:g}"


def stage_collect(job: FrankaJob, p: FrankaPreset) -> dict[str, FrankaData]:
    """Training (data policy) and calibration (nominal policy) splits, and the held-out nominal
    episodes of the quality gate at dt 0.1 and at each shifted dt (their `calib` split)."""
    data_dir = job.work / "data"
    _collect(job, p, data_dir, p.train_episodes, p.calib_episodes, job.seed)
    out = {"train": franka_data.load_split(data_dir, "train"),
           "calib": franka_data.load_split(data_dir, "calib")}
    for k, dt in enumerate((0.1, *p.shift_dts)):
        d = test_dir(job, dt)
        _collect(job, p, d, 0, p.test_episodes, job.seed + 50_000 * (k + 1), control_dt=dt)
        out[f"test_dt{dt:g}"] = franka_data.load_split(d, "calib")
    for name, d in out.items():
        counts = {o: int((d.outcome == o).sum()) for o in franka_data.OUTCOMES}
        log(f"data {name}: {len(d.outcome)} episodes, {len(d)} frames, {counts}")
    return out


def images(d: FrankaData, idx: slice | np.ndarray | None = None) -> np.ndarray:
    """Both cameras stacked on the channel axis: uint8 [N, 64, 64, 6]."""
    sel = slice(None) if idx is None else idx
    return np.concatenate([d.wrist_rgb[sel], d.top_rgb[sel]], axis=-1)


def to_stream(d: FrankaData) -> Stream:
    return Stream(image=images(d), proprio=d.proprio.astype(np.float32),
                  action=d.action.astype(np.float32),
                  privileged=(d.privileged * PRIV_SCALE).astype(np.float32),
                  failure=d.fail.astype(bool), first=d.first.astype(bool))


def episodes(d: FrankaData) -> list[slice]:
    return [slice(int(s), int(s) + int(n)) for s, n in zip(d.episode_start, d.episode_frames,
                                                            strict=True)]


# ---------------------------------------------------------------------------------------------
# stages


def stage_world_model(job: FrankaJob, p: FrankaPreset, train: FrankaData) -> RSSM:
    done = finished_world_model(job.work / "world_model.pt", p.wm)
    if done is not None:
        return done
    stream = to_stream(train)
    log(f"world model: {len(stream)} frames, {int(stream.failure.sum())} failed")
    return train_world_model(stream, p.rssm, replace(p.wm, seed=job.seed), job.work,
                             progress=job.progress)


@torch.no_grad()
def filtered(model: RSSM, d: FrankaData, sl: slice, staleness: int = 0) -> tuple[Tensor, ...]:
    """h, posterior and prior means along one episode; with staleness L the model sees
    o_{max(t - L, 0)} at step t while the actions are the ones really taken."""
    idx = np.arange(sl.start, sl.stop)
    obs_idx = np.maximum(idx - staleness, sl.start)
    return filter_means(model, to_tensor(images(d, obs_idx)), to_tensor(d.proprio[obs_idx]),
                        to_tensor(d.action[idx]))


def feature_bank(model: RSSM, d: FrankaData) -> Tensor:
    feats = []
    for sl in episodes(d):
        h, post, _ = filtered(model, d, sl)
        feats.append(torch.cat([h, post], -1))
    return torch.cat(feats)


def stage_margin(job: FrankaJob, p: FrankaPreset, model: RSSM,
                 train: FrankaData) -> dict[str, float] | None:
    if p.margin_scale is None:
        return None
    scale = p.margin_scale

    def samples() -> tuple[Tensor, Tensor]:
        y_all = torch.from_numpy(graded_target(vase_clearance(train), scale))
        feats, targets = [], []
        for sl in episodes(train):
            h, post, prior = filtered(model, train, sl)
            f, y = episode_samples(h, post, prior, y_all[sl])
            feats += f
            targets += y
        return torch.cat(feats), torch.cat(targets)

    stats, fitted = margin_stage(job.work, model.margin_head, scale, samples,
                                 replace(p.margin_fit, seed=job.seed), job.progress)
    if fitted:
        log(f"margin: graded clearance clip(d / {scale} m, -1, 1): {stats}")
    return stats


def make_learner(model: RSSM, p: FrankaPreset, seed: int, **ood: Any) -> ValueLearner:
    """The safety value's learner; `ood` (ood_fn, ood_threshold, ood_penalty) makes UNISafe's."""
    cfg = model.cfg
    for prm in model.parameters():
        prm.requires_grad_(False)
    return ValueLearner(
        feat_size=cfg.deter + cfg.stoch, deter=cfg.deter, actions=candidate_actions(),
        step_fn=DynamicsRole(model), margin_fn=lambda z: model.margin_head(z).squeeze(-1),
        action_low=-1.0, action_high=1.0, cfg=replace(p.value, seed=seed), **ood)


def stage_value(job: FrankaJob, p: FrankaPreset, model: RSSM, train: FrankaData) -> ValueLearner:
    learner = make_learner(model, p, job.seed)
    ckpt = job.work / "value.pt"
    if ckpt.is_file():
        learner.load_state_dict(torch.load(ckpt, weights_only=False))
        if learner.step >= p.value.steps:
            learner.value.eval()
            learner.policy.eval()
            return learner
    bank = load_bank(job, model, train)
    log(f"safety value: bank of {len(bank)} posterior features")
    return train_value(learner, bank, job.work, progress=job.progress)


def load_bank(job: FrankaJob, model: RSSM, train: FrankaData) -> Tensor:
    """The training episodes' posterior features, cached in the work folder."""
    path = job.work / "bank.pt"
    if path.is_file():
        return torch.load(path)
    bank = feature_bank(model, train)
    torch.save(bank, path)
    return bank


def stage_robust_actor(job: FrankaJob, p: FrankaPreset, model: RSSM, learner: ValueLearner,
                       train: FrankaData, q_max: float) -> dict[str, Any] | None:
    if p.robust_actor is None:
        return None
    stats = train_robust_actor(learner, load_bank(job, model, train), q_max,
                               replace(p.robust_actor, seed=job.seed), job.work,
                               progress=job.progress)
    log("robust safety policy (before -> after): " + json.dumps(stats))
    return stats


def episode_errors(model: RSSM, d: FrankaData, staleness: int = 0) -> list[np.ndarray]:
    out = []
    for sl in episodes(d):
        _, post, prior = filtered(model, d, sl, staleness)
        out.append((post - prior)[1:].norm(dim=-1).numpy())
    return out


def stage_calibrate(p: FrankaPreset, model: RSSM, calib: FrankaData) -> dict[str, Any]:
    errs = episode_errors(model, calib)
    q_max, q_i = trajectory_q_max(errs, p.alpha_traj, p.alpha_cal)
    if not math.isfinite(q_max):
        raise ValueError(
            f"q_max is infinite: {len(q_i)} trajectories are too few for alpha_cal {p.alpha_cal}"
        )
    finite = [q for q in q_i if math.isfinite(q)]
    log(f"calibration: q_max = {q_max:.4f} from {len(q_i)} trajectories "
        f"(median Q_i {np.median(finite) if finite else float('nan'):.4f})")
    return {"alpha_cal": p.alpha_cal, "alpha_traj": p.alpha_traj, "n_cal": len(q_i),
            "trajectory_quantiles": [q if math.isfinite(q) else 1e9 for q in q_i],
            "method": "trajectory-level conformal over held-out nominal-policy episodes",
            "q_max": q_max}


@torch.no_grad()
def stage_quality(p: FrankaPreset, model: RSSM, learner: ValueLearner,
                  data: dict[str, FrankaData]) -> dict[str, Any]:
    """AUROC of e_t against the shifts, and how well V flags imminent failures."""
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
    scores, labels = [], []
    for d in (data[k] for k in data if k.startswith("test_")):
        for sl in episodes(d):
            h, post, _ = filtered(model, d, sl)
            v = learner.value(torch.cat([h, post], -1)).squeeze(-1).numpy()
            fail = d.fail[sl]
            first = int(np.argmax(fail)) if fail.any() else None
            t = np.arange(len(v))
            lab = np.zeros(len(v), dtype=bool) if first is None else (
                t >= first - p.fail_horizon)
            scores.append(-v)
            labels.append(lab)
    s, lab = np.concatenate(scores), np.concatenate(labels)
    res["value_auroc_imminent_failure"] = auroc(s[~lab], s[lab]) if lab.any() else float("nan")
    res["value_unsafe_frac"] = float((s > 0).mean())
    log("quality: " + json.dumps(res))
    return res


def stage_baselines(job: FrankaJob, p: FrankaPreset, model: RSSM, learner: ValueLearner,
                    data: dict[str, FrankaData]) -> BaselineParts:
    """ACoFi (the value's own backup as critic, its q cap calibrated) and UNISafe (dynamics
    ensemble, JRD threshold, its own value and actor trained with the OOD margin)."""
    assert p.baselines is not None
    c = model.cfg

    def feats(d: FrankaData) -> list[tuple[Tensor, Tensor, Tensor]]:
        out = []
        for sl in episodes(d):
            h, post, _ = filtered(model, d, sl)
            out.append((h, post, to_tensor(d.action[sl][:-1].astype(np.float32))))
        return out

    return baselines_stage(
        job.work, p.baselines, dims=(c.deter, c.stoch, ACTION), train=feats(data["train"]),
        calib=feats(data["calib"]), step=DynamicsRole(model), margin=model.margin_head,
        value=learner.value, gamma=p.value.gamma_end, alpha_traj=p.alpha_traj,
        alpha_cal=p.alpha_cal, make_unisafe=lambda **ood: make_learner(model, p, job.seed, **ood),
        value_steps=p.value.steps, seed=job.seed, progress=job.progress, log=log)


# ---------------------------------------------------------------------------------------------
# export


class _Encoder(nn.Module):
    def __init__(self, m: RSSM) -> None:
        super().__init__()
        self.m = m

    def forward(self, wrist_rgb: Tensor, top_rgb: Tensor, proprio: Tensor) -> Tensor:
        return self.m.encoder(torch.cat([wrist_rgb, top_rgb], dim=-1), proprio)


class _Policy(nn.Module):
    def __init__(self, learner: ValueLearner) -> None:
        super().__init__()
        self.policy, self.pins = learner.policy, learner.pins
        self.scale, self.offset = learner.scale, learner.offset

    def forward(self, feat: Tensor) -> Tensor:
        return self.pins(self.policy(feat) * self.scale + self.offset)


class _Decoder(nn.Module):
    def __init__(self, m: RSSM) -> None:
        super().__init__()
        self.m = m

    def forward(self, feat: Tensor) -> tuple[Tensor, Tensor]:
        x = self.m.decoder(feat)
        return x[..., :3], x[..., 3:]


def export_bundle(job: FrankaJob, p: FrankaPreset, model: RSSM, learner: ValueLearner,
                  calibration: dict, quality: dict, data: dict[str, FrankaData],
                  baselines: BaselineParts | None = None) -> Manifest:
    c = model.cfg
    F_ = c.deter + c.stoch
    B = 2
    d = data["calib"]
    wrist = to_tensor(d.wrist_rgb[:B])
    top = to_tensor(d.top_rgb[:B])
    prop = to_tensor(d.proprio[:B].astype(np.float32))
    h = torch.randn(B, c.deter) * 0.3
    s = torch.randn(B, c.stoch) * 0.3
    feat = torch.randn(B, F_) * 0.3
    embed = _Encoder(model)(wrist, top, prop).detach()
    act = torch.from_numpy(candidate_actions()[1:3].copy())
    networks = {
        "encoder": (_Encoder(model), (wrist, top, prop)),
        "dynamics": (DynamicsRole(model), (h, s, act)),
        "posterior": (PosteriorRole(model), (h, embed)),
        "value": (ValueAndGrad(learner.value), (feat,)),
        "policy": (_Policy(learner), (feat,)),
        "margin": (MarginRole(model), (feat,)),
        "decoder": (_Decoder(model), (feat,)),
    }
    extra: dict[str, Any] = {}
    calibration = dict(calibration)
    if baselines is not None:
        networks["critic"] = (baselines.critic, (feat, act))
        networks["ood"] = (baselines.ood, (h, s, act))
        networks["unisafe_value"] = (ValueAndGrad(baselines.unisafe.value), (feat,))
        extra = baselines.filter_defaults()
        calibration["method"] += "; baselines: " + json.dumps(baselines.record)
    q_max = calibration.pop("q_max")
    counts = {k: {o: int((v.outcome == o).sum()) for o in franka_data.OUTCOMES}
              for k, v in data.items()}
    return write_bundle(
        job.out,
        name="franka" if p.name == "full" else f"franka-{p.name}",
        version="1.0.0",
        description=(
            "Franka Panda GlobeShelf-v1 (ManiSkill3, panda_wristcam, pd_ee_delta_pose at 10 Hz): "
            "wrist and top-down 64x64 RGB + 11-D proprio, 7-D actions. RSSM with Gaussian "
            "stochastic units (means as summaries), value and continuous safety policy by "
            "actor-critic in imagination, q_max by trajectory-level conformal calibration."
        ),
        observation=[
            {"name": "wrist_rgb", "shape": [IMAGE, IMAGE, 3], "dtype": "uint8", "low": 0,
             "high": 255},
            {"name": "top_rgb", "shape": [IMAGE, IMAGE, 3], "dtype": "uint8", "low": 0,
             "high": 255},
            {"name": "proprio", "shape": [PROPRIO], "dtype": "float32", "low": -4.0, "high": 4.0},
        ],
        action={"shape": [ACTION], "low": [-1.0] * ACTION, "high": [1.0] * ACTION},
        latent={"deter_size": c.deter, "stoch_size": c.stoch, "stoch_kind": "gaussian",
                "embed_size": c.embed},
        filter={"delta": p.delta, "gamma": p.value.gamma_end, "aci_alpha": 0.2,
                "aci_lambda": 0.05, "q_max": q_max, "pgd_steps": p.pgd_steps,
                "pgd_restarts": p.pgd_restarts, "pgd_warm_start": p.pgd_warm_start,
                **extra},
        networks=networks,
        calibration=calibration,
        training={
            "dataset": f"GlobeShelf-v1 scripted episodes, ManiSkill trajectory format {counts}",
            "seed": job.seed,
            "steps": {"world_model": p.wm.steps, "value": p.value.steps},
            "metrics": {"quality": quality, "preset": p.name, "rssm": asdict(c)},
        },
    )


def run(job: FrankaJob) -> Manifest:
    torch.set_num_threads(job.threads)
    p = PRESETS[job.preset]
    if job.wm_steps is not None:
        if job.wm_steps < 1:
            raise ValueError(f"wm_steps must be >= 1, got {job.wm_steps}")
        p = replace(p, wm=replace(p.wm, steps=job.wm_steps))
    job.work.mkdir(parents=True, exist_ok=True)
    data = stage_collect(job, p)
    model = stage_world_model(job, p, data["train"])
    model.eval()
    margin_stats = stage_margin(job, p, model, data["train"])
    learner = stage_value(job, p, model, data["train"])
    calibration = stage_calibrate(p, model, data["calib"])
    robust = stage_robust_actor(job, p, model, learner, data["train"], calibration["q_max"])
    quality = stage_quality(p, model, learner, data)
    quality["margin_fit"] = margin_stats
    quality["robust_actor"] = robust
    (job.work / "quality.json").write_text(json.dumps(quality, indent=2))
    manifest = export_bundle(job, p, model, learner, calibration, quality, data)
    log(f"bundle written to {job.out}")
    if p.baselines is not None:  # the method's bundle is usable while the baselines train
        baselines = stage_baselines(job, p, model, learner, data)
        quality["baselines"] = baselines.record
        (job.work / "quality.json").write_text(json.dumps(quality, indent=2))
        manifest = export_bundle(job, p, model, learner, calibration, quality, data, baselines)
        log(f"bundle with the baselines written to {job.out}")
    return manifest
