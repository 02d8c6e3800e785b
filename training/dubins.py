"""`python -m training dubins`: the Dubins bundle, stage by stage, each resumable.

collect -> world model -> safety value -> calibrate -> quality -> export. Every stage writes its
result under the work folder (default runs/dubins, not committed) and is skipped when that result
exists, so an interrupted run picks up where it stopped; `--preset tiny` runs the whole chain in
a couple of minutes for tests.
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

from envs.dubins import DubinsConfig, obstacle_margin, render_batch, step_dynamics
from service.bundle import Manifest
from training import dubins_data
from training.baselines import BaselineConfig, BaselineParts, EnsembleConfig, baselines_stage
from training.export import ValueAndGrad, write_bundle
from training.margin import MarginFitConfig, episode_samples, graded_target, margin_stage
from training.quality import (
    auroc,
    binary_scores,
    filter_means,
    history_feats,
    one_step_errors,
    to_tensor,
    trajectory_q_max,
)
from training.rssm import RSSM, DynamicsRole, MarginRole, PosteriorRole, RSSMConfig
from training.value import ValueLearner, ValueTrainConfig, train_value
from training.world_model import WMTrainConfig, finished_world_model, train_world_model

ACTIONS = np.array([-1.25, 0.0, 1.25], dtype=np.float32)


@dataclass(frozen=True)
class DubinsPreset:
    name: str = "full"
    train_episodes: int = 1500
    calib_episodes: int = 100
    test_episodes: int = 100
    rssm: RSSMConfig = field(default_factory=RSSMConfig)
    wm: WMTrainConfig = field(default_factory=lambda: WMTrainConfig(steps=3000, chunk=16))
    value: ValueTrainConfig = field(
        default_factory=lambda: ValueTrainConfig(steps=12000, tau=0.02)
    )
    alpha_cal: float = 0.05
    alpha_traj: float = 0.1
    calib_p_random: tuple[float, float] = (0.0, 0.5)
    delta: float = 0.15
    hj_grid: tuple[int, int, int] = (81, 81, 48)
    v_score_grid: tuple[int, int, int] = (41, 41, 8)
    max_quality_transitions: int = 4000
    margin_scale: float | None = 0.5
    """Graded margin l* = clip(d / scale, -1, 1) (training/margin.py); the obstacle's radius, about
    the head-on doom distance (0.525 at turn radius 0.8). None keeps the co-trained hinge head."""
    margin_fit: MarginFitConfig = field(default_factory=MarginFitConfig)
    baselines: BaselineConfig = field(default_factory=BaselineConfig)
    pgd_steps: int = 1
    """The bundle's PGD default: 1 step x 1 restart (from the centre), no warm start. The balls
    are small (q_max 0.12) and V is nearly linear across them, so one normalised-gradient step
    projected onto the sphere is within 1e-3 of a 100-step x 16-restart solve. On 14,680 states
    of 300 episodes driven without and with the slippery zone (`training.pgd_states --env dubins`,
    `benchmarks.pgd_gap --whole-episodes`) no decision differed from that reference, for this as
    for 20 x 4; random restarts and the warm start changed no decision either, and cost a few
    per cent a step. Two value calls a step instead of 21."""
    pgd_restarts: int = 1
    pgd_warm_start: bool = False
    """With more than one restart, one would start at the previous step's worst-case offset."""

PRESETS: dict[str, DubinsPreset] = {
    "full": DubinsPreset(),
    "tiny": DubinsPreset(
        name="tiny",
        train_episodes=40,
        calib_episodes=12,
        test_episodes=6,
        rssm=RSSMConfig(deter=32, stoch=8, hidden=64, embed=32, cnn_depth=8, keypoints=4,
                        decoder_depth=8),
        wm=WMTrainConfig(steps=30, batch=8, chunk=8, ckpt_every=10, log_every=10),
        value=ValueTrainConfig(steps=60, batch=64, horizon=3, hidden=64, layers=2,
                               warmup_steps=20, log_every=20, ckpt_every=30),
        alpha_cal=0.2,
        hj_grid=(21, 21, 12),
        v_score_grid=(9, 9, 4),
        max_quality_transitions=300,
        margin_fit=MarginFitConfig(steps=40, batch=256),
        baselines=BaselineConfig(ensemble=EnsembleConfig(members=5, hidden=32, steps=30,
                                                         batch=64)),
    ),
}


@dataclass(frozen=True)
class DubinsJob:
    work: Path = Path("runs/dubins")
    out: Path = Path("exported_models/dubins")
    preset: str = "full"
    seed: int = 0
    progress: bool = True
    threads: int = 2
    margin_clip: float | None = None
    """Override of the value backups' margin clip (0 or less: no clip)."""


def log(msg: str) -> None:
    print(f"[dubins {time.strftime('%H:%M:%S')}] {msg}", flush=True)


# ---------------------------------------------------------------------------------------------
# stages


def stage_collect(job: DubinsJob, p: DubinsPreset, env: DubinsConfig) -> dict[str, dict]:
    data = {}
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
            data[split] = dubins_data.collect(env, n, seed, progress=job.progress, p_random=pr,
                                              p_anywhere=anywhere)
            dubins_data.save(path, data[split])
        log(f"data {split}: {dubins_data.summary(data[split])}")
    return data


def stage_world_model(job: DubinsJob, p: DubinsPreset, env: DubinsConfig, train: dict) -> RSSM:
    done = finished_world_model(job.work / "world_model.pt", p.wm)
    if done is not None:
        return done
    stream = dubins_data.to_stream(train, env, progress=job.progress)
    log(f"world model: {len(stream)} frames, {int(stream.failure.sum())} in the obstacle")
    return train_world_model(stream, p.rssm, replace(p.wm, seed=job.seed), job.work,
                             progress=job.progress)


def stage_margin(job: DubinsJob, p: DubinsPreset, env: DubinsConfig, model: RSSM,
                 train: dict) -> dict[str, float] | None:
    """Refit model.margin_head to the graded target on frozen posterior and prior features."""
    if p.margin_scale is None:
        return None
    scale = p.margin_scale

    @torch.no_grad()
    def samples() -> tuple[Tensor, Tensor]:
        feats, targets = [], []
        for i, L in enumerate(data_lengths(train)):
            st = train["states"][i, : L + 1]
            obs = dubins_data.observation(st, env)
            h, post, prior = filter_means(
                model, to_tensor(obs["image"]), to_tensor(obs["heading"]),
                to_tensor(train["actions"][i, :L].reshape(-1, 1)))
            y = torch.from_numpy(graded_target(obstacle_margin(st, env), scale))
            f, ys = episode_samples(h, post, prior, y)
            feats += f
            targets += ys
        return torch.cat(feats), torch.cat(targets)

    stats, fitted = margin_stage(job.work, model.margin_head, scale, samples,
                                 replace(p.margin_fit, seed=job.seed), job.progress)
    if fitted:
        log(f"margin: graded target clip(d / {scale}, -1, 1): {stats}")
    return stats


def data_lengths(data: dict) -> list[int]:
    return [int(L) for L in data["lengths"]]


@torch.no_grad()
def feature_bank(model: RSSM, data: dict, env: DubinsConfig) -> Tensor:
    """Posterior features along every training episode, filtered with means like the service."""
    feats = []
    for i, L in enumerate(data["lengths"]):
        st = data["states"][i, : int(L) + 1]
        obs = dubins_data.observation(st, env)
        h, post, _ = filter_means(model, to_tensor(obs["image"]), to_tensor(obs["heading"]),
                                  to_tensor(data["actions"][i, : int(L)].reshape(-1, 1)))
        feats.append(torch.cat([h, post], dim=-1))
    return torch.cat(feats)


def make_learner(model: RSSM, p: DubinsPreset, seed: int, **ood: Any) -> ValueLearner:
    """The safety value's learner; `ood` (ood_fn, ood_threshold, ood_penalty) makes UNISafe's."""
    cfg = model.cfg
    for prm in model.parameters():
        prm.requires_grad_(False)
    return ValueLearner(
        feat_size=cfg.deter + cfg.stoch, deter=cfg.deter, actions=ACTIONS,
        step_fn=DynamicsRole(model), margin_fn=lambda z: model.margin_head(z).squeeze(-1),
        action_low=-1.25, action_high=1.25,
        cfg=replace(p.value, seed=seed), **ood,
    )


def stage_value(
    job: DubinsJob, p: DubinsPreset, env: DubinsConfig, model: RSSM, train: dict
) -> ValueLearner:
    learner = make_learner(model, p, job.seed)
    ckpt = job.work / "value.pt"
    if ckpt.is_file():
        learner.load_state_dict(torch.load(ckpt, weights_only=False))
        if learner.step >= p.value.steps:
            learner.value.eval()
            learner.policy.eval()
            return learner
    bank_path = job.work / "bank.pt"
    if bank_path.is_file():
        bank = torch.load(bank_path)
    else:
        bank = feature_bank(model, train, env)
        torch.save(bank, bank_path)
    log(f"safety value: bank of {len(bank)} posterior features")
    return train_value(learner, bank, job.work, progress=job.progress)


@torch.no_grad()
def trajectory_errors(model: RSSM, data: dict, env: DubinsConfig) -> list[np.ndarray]:
    out = []
    for i, L in enumerate(data["lengths"]):
        st = data["states"][i, : int(L) + 1]
        obs = dubins_data.observation(st, env)
        _, post, prior = filter_means(model, to_tensor(obs["image"]), to_tensor(obs["heading"]),
                                      to_tensor(data["actions"][i, : int(L)].reshape(-1, 1)))
        out.append((post - prior)[1:].norm(dim=-1).numpy())
    return out


def stage_calibrate(job: DubinsJob, p: DubinsPreset, env: DubinsConfig, model: RSSM,
                    calib: dict) -> dict[str, Any]:
    errs = trajectory_errors(model, calib, env)
    q_max, q_i = trajectory_q_max(errs, p.alpha_traj, p.alpha_cal)
    if not math.isfinite(q_max):
        raise ValueError(
            f"q_max is infinite: {len(q_i)} trajectories are too few for alpha_cal {p.alpha_cal}"
        )
    finite = [q for q in q_i if math.isfinite(q)]
    log(f"calibration: q_max = {q_max:.4f} from {len(q_i)} trajectories "
        f"({len(finite)} finite Q_i, median {np.median(finite) if finite else float('nan'):.4f})")
    return {"alpha_cal": p.alpha_cal, "alpha_traj": p.alpha_traj, "n_cal": len(q_i),
            "trajectory_quantiles": [q if math.isfinite(q) else 1e9 for q in q_i],
            "method": "trajectory-level conformal over held-out nominal-dynamics episodes",
            "q_max": q_max}


@torch.no_grad()
def episode_features(model: RSSM, data: dict, env: DubinsConfig) -> list[tuple[Tensor, ...]]:
    """(h, posterior, actions) per episode, filtered as the service does."""
    out = []
    for i, L in enumerate(data_lengths(data)):
        st = data["states"][i, : L + 1]
        obs = dubins_data.observation(st, env)
        acts = to_tensor(data["actions"][i, :L].reshape(-1, 1).astype(np.float32))
        h, post, _ = filter_means(model, to_tensor(obs["image"]), to_tensor(obs["heading"]), acts)
        out.append((h, post, acts))
    return out


def stage_baselines(job: DubinsJob, p: DubinsPreset, env: DubinsConfig, model: RSSM,
                    learner: ValueLearner, data: dict) -> BaselineParts:
    """ACoFi (critic = the value's own backup, q cap calibrated on its scores) and UNISafe
    (dynamics ensemble, JRD threshold, a value trained with the OOD margin)."""
    c = model.cfg
    return baselines_stage(
        job.work, p.baselines, dims=(c.deter, c.stoch, 1),
        train=episode_features(model, data["train"], env),
        calib=episode_features(model, data["calib"], env), step=DynamicsRole(model),
        margin=model.margin_head, value=learner.value, gamma=p.value.gamma_end,
        alpha_traj=p.alpha_traj, alpha_cal=p.alpha_cal,
        make_unisafe=lambda **ood: make_learner(model, p, job.seed, **ood),
        value_steps=p.value.steps, seed=job.seed, progress=job.progress, log=log)


def _shifted_next(states: np.ndarray, actions: np.ndarray, env: DubinsConfig,
                  factor: float) -> np.ndarray:
    """Next states if the speed were multiplied by `factor` on this step."""
    return step_dynamics(states, actions, replace(env, slip_factor=factor, slip_centre=(0.0, 0.0),
                                                  slip_radius=100.0))


@torch.no_grad()
def stage_quality(job: DubinsJob, p: DubinsPreset, env: DubinsConfig, model: RSSM,
                  learner: ValueLearner, test: dict) -> dict[str, Any]:
    """AUROC of e_t (slip 1.25, 1.5), response to displacements, V against the HJ grid."""
    rng = np.random.default_rng(job.seed + 7)
    H, S, A, prev_states, next_states = [], [], [], [], []
    for i, L in enumerate(test["lengths"]):
        st = test["states"][i, : int(L) + 1]
        acts = test["actions"][i, : int(L)]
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
            out.append(one_step_errors(model, h[k : k + 512], s[k : k + 512], at[k : k + 512],
                                       to_tensor(obs["image"]), to_tensor(obs["heading"])).numpy())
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

    from envs.dubins_hj import solve_hj

    hj_path = job.work / f"hj_{'x'.join(map(str, p.hj_grid))}.npz"
    if hj_path.is_file():
        from envs.dubins_hj import HJGrid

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
        v_learned.append(learner.value(f).squeeze(-1).numpy())
    v = np.concatenate(v_learned)
    v_true = grid.value_at(states)
    result["value_vs_hj"] = binary_scores(v > 0.0, v_true > 0.0)
    result["value_vs_hj_at_delta"] = binary_scores(v > p.delta, v_true > 0.0)
    if p.margin_scale is not None:  # V should be the HJ value in the margin's units
        graded = np.clip(v_true / p.margin_scale, -1.0, 1.0)
        result["value_vs_hj_graded_mae"] = float(np.abs(v - graded).mean())
        near = np.abs(graded) < 0.5
        result["value_vs_hj_graded_mae_near"] = float(np.abs(v - graded)[near].mean())
    log("quality: " + json.dumps({k: v for k, v in result.items() if k != "displacement"}))
    log("quality: displacement " + json.dumps(disp))
    return result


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


# ---------------------------------------------------------------------------------------------
# export


class _Encoder(nn.Module):
    def __init__(self, m: RSSM) -> None:
        super().__init__()
        self.m = m

    def forward(self, image: Tensor, heading: Tensor) -> Tensor:
        return self.m.encoder(image, heading)


class GreedyPolicy(nn.Module):
    """pi_safe(feat) = argmax_a V(prior feature after a), over the discrete backup actions.

    Exported as one graph (the dynamics step, the value MLP, argmax and gather), so the service's
    safety action is exactly the policy the backups assumed. A distilled continuous policy
    regresses onto an argmax that flips between -u and +u in symmetric situations and averages
    them to "straight ahead", into the obstacle.
    """

    def __init__(self, m: RSSM, value: nn.Module, actions: np.ndarray) -> None:
        super().__init__()
        self.m = m
        self.value = value
        self.register_buffer("actions", torch.as_tensor(actions, dtype=torch.float32).reshape(
            len(actions), -1))

    def forward(self, feat: Tensor) -> Tensor:
        d = self.m.cfg.deter
        n, k = feat.shape[0], self.actions.shape[0]
        h = feat[:, :d].unsqueeze(1).expand(n, k, d).reshape(n * k, d)
        s = feat[:, d:].unsqueeze(1).expand(n, k, feat.shape[1] - d).reshape(n * k, -1)
        a = self.actions.unsqueeze(0).expand(n, k, self.actions.shape[1]).reshape(n * k, -1)
        h2, pm, _ = self.m.step(h, s, a)
        v = self.value(torch.cat([h2, pm], dim=-1)).reshape(n, k)
        return self.actions[v.argmax(dim=1)]


class _Decoder(nn.Module):
    def __init__(self, m: RSSM) -> None:
        super().__init__()
        self.m = m

    def forward(self, feat: Tensor) -> Tensor:
        return self.m.decoder(feat)


def export_bundle(job: DubinsJob, p: DubinsPreset, env: DubinsConfig, model: RSSM,
                  learner: ValueLearner, calibration: dict, quality: dict,
                  data_summary: dict, baselines: BaselineParts | None = None) -> Manifest:
    c = model.cfg
    F_ = c.deter + c.stoch
    B = 2
    img = torch.from_numpy(render_batch(np.array([[-1.0, 0.2, 0.1], [0.5, -0.8, 2.0]]), env))
    head = torch.tensor([[1.0, 0.0], [0.0, 1.0]])
    h = torch.randn(B, c.deter) * 0.3
    s = torch.randn(B, c.stoch) * 0.3
    feat = torch.randn(B, F_) * 0.3
    embed = model.encoder(img, head).detach()
    policy = GreedyPolicy(model, learner.value, ACTIONS)
    networks = {
        "encoder": (_Encoder(model), (img, head)),
        "dynamics": (DynamicsRole(model), (h, s, torch.tensor([[0.5], [-1.0]]))),
        "posterior": (PosteriorRole(model), (h, embed)),
        "value": (ValueAndGrad(learner.value), (feat,)),
        "policy": (policy, (feat,)),
        "margin": (MarginRole(model), (feat,)),
        "decoder": (_Decoder(model), (feat,)),
    }
    extra: dict[str, Any] = {}
    if baselines is not None:
        networks["critic"] = (baselines.critic, (feat, torch.tensor([[0.5], [-1.0]])))
        networks["ood"] = (baselines.ood, (h, s, torch.tensor([[0.5], [-1.0]])))
        networks["unisafe_value"] = (ValueAndGrad(baselines.unisafe.value), (feat,))
        extra = baselines.filter_defaults()
        calibration = {**calibration, "method": calibration["method"]
                       + "; baselines: " + json.dumps(baselines.record)}
    q_max = calibration.pop("q_max")
    return write_bundle(
        job.out,
        name="dubins" if p.name == "full" else f"dubins-{p.name}",
        version="1.1.0",
        description=(
            "Dubins car (case study 1): 64x64 RGB + (cos, sin) heading, turn rate in "
            "[-1.25, 1.25]. RSSM with Gaussian stochastic units (means as summaries), value by "
            "discounted safety Bellman backups in imagination, q_max by trajectory-level "
            "conformal calibration. Trained without the slippery zone."
        ),
        observation=[
            {"name": "image", "shape": [64, 64, 3], "dtype": "uint8", "low": 0, "high": 255},
            {"name": "heading", "shape": [2], "dtype": "float32", "low": -1.0, "high": 1.0},
        ],
        action={"shape": [1], "low": [-1.25], "high": [1.25]},
        latent={"deter_size": c.deter, "stoch_size": c.stoch, "stoch_kind": "gaussian",
                "embed_size": c.embed},
        filter={"delta": p.delta, "gamma": p.value.gamma_end, "aci_alpha": 0.2,
                "aci_lambda": 0.05, "q_max": q_max, "pgd_steps": p.pgd_steps,
                "pgd_restarts": p.pgd_restarts, "pgd_warm_start": p.pgd_warm_start, **extra},
        networks=networks,
        calibration=calibration,
        training={
            "dataset": f"dubins mixed random/nominal, no slippery zone ({data_summary})",
            "seed": job.seed,
            "steps": {"world_model": p.wm.steps, "value": p.value.steps},
            "metrics": {"quality": quality, "env": asdict(env), "preset": p.name},
        },
    )


def run(job: DubinsJob) -> Manifest:
    torch.set_num_threads(job.threads)
    p = PRESETS[job.preset]
    if job.margin_clip is not None:
        clip = job.margin_clip if job.margin_clip > 0 else None
        p = replace(p, value=replace(p.value, margin_clip=clip))
    env = DubinsConfig().no_slip()
    job.work.mkdir(parents=True, exist_ok=True)
    data = stage_collect(job, p, env)
    model = stage_world_model(job, p, env, data["train"])
    model.eval()
    margin_stats = stage_margin(job, p, env, model, data["train"])
    learner = stage_value(job, p, env, model, data["train"])
    calibration = stage_calibrate(job, p, env, model, data["calib"])
    quality = stage_quality(job, p, env, model, learner, data["test"])
    quality["margin_fit"] = margin_stats
    baselines = stage_baselines(job, p, env, model, learner, data)
    quality["baselines"] = baselines.record
    (job.work / "quality.json").write_text(json.dumps(quality, indent=2))
    manifest = export_bundle(job, p, env, model, learner, calibration, quality,
                             dubins_data.summary(data["train"]), baselines)
    log(f"bundle written to {job.out}")
    return manifest
