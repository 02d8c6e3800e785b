"""One training pipeline for every bundle, over a small task interface.

collect -> world model -> margin -> safety value -> calibrate -> [robust actor] -> quality ->
[baselines] -> export. Every stage writes its result under the work folder (not committed) and is
skipped when that result exists, so an interrupted run picks up where it stopped. What differs
between robots is a `Task` (training/tasks/): what the observations are, how episodes are read,
the privileged targets and graded-margin distance if it has them, and the quality gate's shifts.
Presets are data: a task's defaults plus an overlay (`TINY`, shared, and the task's own), applied
by `overlay`.
"""

from __future__ import annotations

import json
import math
import time
from abc import ABC, abstractmethod
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field, fields, is_dataclass, replace
from pathlib import Path
from typing import Any, TypeVar

import numpy as np
import torch
from torch import Tensor, nn

from service.bundle.manifest import Manifest
from service.bundle.quality import QualityRecord
from training.baselines import BaselineConfig, BaselineParts, baselines_stage
from training.export import ValueAndGrad, write_bundle
from training.latent_norm import NormKind, fold, residual_whitening
from training.margin import (
    MarginFitConfig,
    band_weights,
    episode_samples,
    graded_target,
    margin_stage,
)
from training.quality import auroc, filter_means, trajectory_q_max
from training.robust_actor import RobustActorConfig, train_robust_actor
from training.rssm import RSSM, DynamicsRole, MarginRole, PosteriorRole, RSSMConfig
from training.value import ValueLearner, ValueTrainConfig, train_value
from training.world_model import Stream, WMTrainConfig, finished_world_model, train_world_model

POLICIES = ("greedy", "actor")


@dataclass(frozen=True)
class Preset:
    """The pipeline's knobs; a task's preset subclasses this with its own (collection, shifts)."""

    name: str = "full"
    rssm: RSSMConfig = field(default_factory=RSSMConfig)
    wm: WMTrainConfig = field(default_factory=WMTrainConfig)
    value: ValueTrainConfig = field(default_factory=ValueTrainConfig)
    alpha_cal: float = 0.05
    alpha_traj: float = 0.1
    delta: float = 0.15
    margin_scale: float | None = None
    """Graded margin l* = clip(d / scale, -1, 1) of the task's signed distance d
    (training/margin.py); None keeps the world model's co-trained hinge head."""
    margin_fit: MarginFitConfig = field(default_factory=MarginFitConfig)
    baselines: BaselineConfig | None = field(default_factory=BaselineConfig)
    """ACoFi's and UNISafe's networks (None: the bundle ships the paper's method only)."""
    robust_actor: RobustActorConfig | None = None
    """Fine-tune the safety policy against the pessimistic successor value at q_max-scale radii
    (training/robust_actor.py); None exports the policy as trained."""
    policy: str = "actor"
    """"greedy": argmax of V over the candidate actions, exported as one graph (discrete backups,
    Dubins); "actor": the learned policy MLP (value.actor "ddpg" for many-dimensional actions)."""
    pgd_steps: int = 1
    pgd_restarts: int = 1
    pgd_warm_start: bool = False
    export_before_baselines: bool = False
    """Write the method's bundle before the baselines train (usable during a long run), then
    again with them."""
    latent_norm: NormKind = "none"
    """Whiten the stochastic latent by its nominal one-step residuals after the world model
    trains ("diag" or "full", training/latent_norm.py): e_t becomes a Mahalanobis distance."""
    k_steps: tuple[int, ...] = (2, 4, 8)
    """k of the k-step prediction errors whose caps are calibrated beside q_max (the manifest's
    `filter.k_step_q_max`, for a service run with `--error-steps K`)."""

    def __post_init__(self) -> None:
        if self.policy not in POLICIES:
            raise ValueError(f"policy must be one of {POLICIES}, got {self.policy!r}")


P = TypeVar("P")

TINY: dict[str, Any] = {
    "name": "tiny",
    "rssm": {"deter": 32, "stoch": 8, "hidden": 64, "embed": 32, "cnn_depth": 8, "keypoints": 4,
             "decoder_depth": 8},
    "wm": {"ckpt_every": 10, "log_every": 10},
    "value": {"batch": 64, "horizon": 3, "hidden": 64, "layers": 2, "log_every": 20,
              "tau": 0.01},
    "baselines": {"ensemble": {"members": 5, "hidden": 32, "batch": 64}},
}
"""What every task's `tiny` preset shares (minutes, for tests); tasks overlay their own on it."""


def overlay(base: P, changes: Mapping[str, Any]) -> P:
    """`base` with `changes` applied: a nested mapping updates a nested dataclass field by field
    (so an overlay names only what it changes); anything else replaces the field."""
    if not is_dataclass(base):
        raise TypeError(f"overlay needs a dataclass, got {type(base).__name__}")
    known = {f.name for f in fields(base)}
    unknown = sorted(set(changes) - known)
    if unknown:
        raise ValueError(f"{type(base).__name__} has no field(s) {unknown}")
    new: dict[str, Any] = {}
    for k, v in changes.items():
        cur = getattr(base, k)
        new[k] = overlay(cur, v) if isinstance(v, Mapping) and is_dataclass(cur) else v
    return replace(base, **new)  # type: ignore[type-var]


def merge(*overlays: Mapping[str, Any]) -> dict[str, Any]:
    """Deep merge of overlays, later ones winning."""
    out: dict[str, Any] = {}
    for o in overlays:
        for k, v in o.items():
            if isinstance(v, Mapping) and isinstance(out.get(k), Mapping):
                out[k] = merge(out[k], v)
            else:
                out[k] = v
    return out


@dataclass(frozen=True)
class Job:
    """Where and how one pipeline runs (the task and its preset are separate)."""

    work: Path
    out: Path
    seed: int = 0
    progress: bool = True
    threads: int = 2
    device: str = "cpu"
    """Where the world model trains ("cpu" or "cuda"); the later stages run on the CPU."""


EpisodeInputs = tuple[Tensor, Tensor, Tensor]
"""One episode as the encoder and the recurrent step take it: image uint8 [T, H, W, C] (cameras
stacked on the channel axis), proprio float32 [T, P], actions float32 [>= T - 1, A]."""


class Task(ABC):
    """What the pipeline needs to know about a robot and its data."""

    name: str
    """Bundle name of the full preset (other presets: NAME-PRESET) and the log prefix."""
    version: str
    cameras: tuple[str, ...]
    """Observation names of the RGB cameras, in the order stacked on the channel axis."""
    calibration_source: str = "held-out nominal episodes"

    def __init__(self, preset: Preset) -> None:
        self.preset = preset

    @property
    def bundle_name(self) -> str:
        return self.name if self.preset.name == "full" else f"{self.name}-{self.preset.name}"

    def log(self, msg: str) -> None:
        print(f"[{self.name} {time.strftime('%H:%M:%S')}] {msg}", flush=True)

    # -- data
    @abstractmethod
    def collect(self, job: Job) -> dict[str, Any]:
        """The splits: at least "train" (world model, value) and "calib" (q_max); resumable."""

    @abstractmethod
    def stream(self, train: Any, job: Job) -> Stream:
        """The training split as the world model's replay stream."""

    @abstractmethod
    def episode_inputs(self, split: Any, staleness: int = 0) -> Iterator[EpisodeInputs]:
        """Each episode's inputs; with staleness L the model sees o_{max(t - L, 0)} at step t
        while the actions are the ones really taken."""

    def margin_distance(self, split: Any) -> list[np.ndarray]:
        """Per episode, a signed distance to failure per frame (negative exactly on failed
        frames), graded into the margin when the preset sets margin_scale."""
        raise ValueError(f"task {self.name} has no graded-margin distance: its preset must not "
                         "set margin_scale")

    def failures(self, split: Any) -> list[np.ndarray]:
        """Per episode, the failure label of every frame (bool)."""
        raise ValueError(f"task {self.name} has no per-frame failure labels (an optional part of "
                         "a task: the quality gate needs them)")

    @abstractmethod
    def candidate_actions(self) -> np.ndarray:
        """The backups' discrete action set [K, A]."""

    action_low: float = -1.0
    action_high: float = 1.0

    # -- quality gate
    @abstractmethod
    def quality(self, run: Run) -> dict[str, Any]:
        """The gate's metrics (AUROC of e_t under the task's shifts, V against what is known)."""

    # -- export
    @abstractmethod
    def observation(self) -> list[dict[str, Any]]:
        """The manifest's observation inputs (cameras first, then the proprioceptive vector)."""

    @abstractmethod
    def encoder_examples(self, data: dict[str, Any]) -> tuple[Tensor, ...]:
        """Example encoder inputs (batch 2), in the manifest's observation order."""

    @abstractmethod
    def example_actions(self) -> Tensor:
        """Two example actions [2, A] for tracing."""

    @abstractmethod
    def description(self) -> str: ...

    @abstractmethod
    def dataset(self, data: dict[str, Any]) -> str:
        """The training record's dataset line."""

    def metrics(self, quality: dict[str, Any], model: RSSM) -> dict[str, Any]:
        return {"quality": quality, "preset": self.preset.name}

    def action_spec(self) -> dict[str, Any]:
        a = self.candidate_actions().reshape(len(self.candidate_actions()), -1).shape[1]
        return {"shape": [a], "low": [self.action_low] * a, "high": [self.action_high] * a}


@dataclass
class Run:
    """What the stages have produced so far (the quality gate reads it)."""

    task: Task
    job: Job
    data: dict[str, Any]
    model: RSSM
    learner: ValueLearner | None = None
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def preset(self) -> Preset:
        return self.task.preset


# ---------------------------------------------------------------------------------------------
# shared computations


@torch.no_grad()
def filtered_episodes(model: RSSM, task: Task, split: Any,
                      staleness: int = 0) -> Iterator[tuple[Tensor, Tensor, Tensor]]:
    """(h, posterior means, prior means) along each episode, filtered as the service does."""
    for image, proprio, action in task.episode_inputs(split, staleness):
        yield filter_means(model, image, proprio, action)


def episode_errors(model: RSSM, task: Task, split: Any, staleness: int = 0) -> list[np.ndarray]:
    """e_t along each episode (from step 1)."""
    return [(post - prior)[1:].norm(dim=-1).numpy()
            for _, post, prior in filtered_episodes(model, task, split, staleness)]


@torch.no_grad()
def episode_k_step_errors(model: RSSM, task: Task, split: Any,
                          ks: tuple[int, ...]) -> dict[int, list[np.ndarray]]:
    """Per k, each episode's k-step errors at steps k..T-1: the posterior against the prior
    rolled open loop k steps from the posterior k steps before, through the executed actions
    (docs/design.md, "An undeclared delay"; k = 1 is e_t)."""
    out: dict[int, list[np.ndarray]] = {k: [] for k in ks}
    for image, proprio, action in task.episode_inputs(split):
        h, post, _ = filter_means(model, image, proprio, action)
        T = len(h)
        for k in ks:
            if k >= T:
                out[k].append(np.zeros(0, dtype=np.float32))
                continue
            t = torch.arange(k, T)
            hk, sk = h[t - k], post[t - k]
            for j in range(k):
                hk, sk, _ = model.step(hk, sk, action[t - k + j])
            out[k].append((post[t] - sk).norm(dim=-1).numpy())
    return out


def feature_bank(model: RSSM, task: Task, split: Any) -> Tensor:
    """Posterior features along every episode of a split."""
    return torch.cat([torch.cat([h, post], -1)
                      for h, post, _ in filtered_episodes(model, task, split)])


def episode_features(model: RSSM, task: Task, split: Any) -> list[tuple[Tensor, Tensor, Tensor]]:
    """(h, posterior, executed actions [T - 1, A]) per episode: what the baselines fit on."""
    out = []
    for (image, proprio, action) in task.episode_inputs(split):
        h, post, _ = filter_means(model, image, proprio, action)
        out.append((h, post, action[: len(h) - 1]))
    return out


@torch.no_grad()
def imminent_failure_scores(model: RSSM, value: nn.Module, task: Task, splits: list[Any],
                            horizon: int) -> dict[str, float]:
    """How well -V flags the frames within `horizon` steps of an episode's first failure (AUROC),
    and the fraction of frames V calls unsafe."""
    scores, labels = [], []
    for d in splits:
        for f, (h, post, _) in zip(task.failures(d), filtered_episodes(model, task, d),
                                   strict=True):
            v = value(torch.cat([h, post], -1)).squeeze(-1).numpy()
            first = int(np.argmax(f)) if f.any() else None
            t = np.arange(len(v))
            lab = np.zeros(len(v), dtype=bool) if first is None else t >= first - horizon
            scores.append(-v)
            labels.append(lab)
    s, lab = np.concatenate(scores), np.concatenate(labels)
    return {"value_auroc_imminent_failure": auroc(s[~lab], s[lab]) if lab.any() else float("nan"),
            "value_unsafe_frac": float((s > 0).mean())}


# ---------------------------------------------------------------------------------------------
# stages


def stage_world_model(task: Task, job: Job, train: Any) -> RSSM:
    p = task.preset
    done = finished_world_model(job.work / "world_model.pt", p.wm)
    if done is not None:
        return done
    stream = task.stream(train, job)
    task.log(f"world model: {len(stream)} frames, {int(stream.failure.sum())} failed")
    return train_world_model(stream, p.rssm, replace(p.wm, seed=job.seed), job.work,
                             progress=job.progress, device=job.device)


def stage_latent_norm(run: Run) -> dict[str, object] | None:
    """Fold the residual whitening into the model (computed once, kept in the work folder: the
    margin and value checkpoints after it were trained in its coordinates)."""
    kind = run.preset.latent_norm
    if kind == "none":
        return None
    path = run.job.work / "latent_norm.pt"
    if path.is_file():
        saved = torch.load(path, weights_only=False)
        if saved["kind"] != kind:
            raise ValueError(f"{path} whitens {saved['kind']!r}, this run asks for {kind!r}: "
                             "give this run its own work folder")
        w = saved["whitening"]
    else:
        res = [(post - prior)[1:] for _, post, prior in
               filtered_episodes(run.model, run.task, run.data["train"])]
        w = residual_whitening(torch.cat(res), kind)
        torch.save({"kind": kind, "whitening": w}, path)
    fold(run.model, w)
    run.task.log(f"latent: whitened by the nominal residuals ({json.dumps(w.record())})")
    return w.record()


@torch.no_grad()
def margin_samples(model: RSSM, task: Task, split: Any,
                   scale: float) -> tuple[Tensor, Tensor, Tensor]:
    """The margin fit's samples of a split: features, graded targets, and each one's episode."""
    feats, targets, groups = [], [], []
    dists = task.margin_distance(split)
    for k, ((h, post, prior), d) in enumerate(zip(filtered_episodes(model, task, split), dists,
                                                  strict=True)):
        f, ys = episode_samples(h, post, prior, torch.from_numpy(graded_target(d, scale)))
        feats += f
        targets += ys
        groups += [torch.full((len(v),), k) for v in ys]
    return torch.cat(feats), torch.cat(targets), torch.cat(groups)


def stage_margin(run: Run) -> dict[str, float] | None:
    """Refit model.margin_head to the graded target on frozen posterior and prior features."""
    p, task, model, train = run.preset, run.task, run.model, run.data["train"]
    if p.margin_scale is None:
        return None
    scale = p.margin_scale

    if p.margin_fit.head == "linear" and not isinstance(model.margin_head, nn.Linear):
        model.margin_head = nn.Linear(model.cfg.deter + model.cfg.stoch, 1)
    stats, fitted = margin_stage(run.job.work, model.margin_head, scale,
                                 lambda: margin_samples(model, task, train, scale),
                                 replace(p.margin_fit, seed=run.job.seed), run.job.progress)
    if fitted:
        task.log(f"margin: graded target clip(d / {scale}, -1, 1): {stats}")
    return stats


def make_learner(run: Run, **ood: Any) -> ValueLearner:
    """The safety value's learner; `ood` (ood_fn, ood_threshold, ood_penalty) makes UNISafe's."""
    model, task = run.model, run.task
    cfg = model.cfg
    for prm in model.parameters():
        prm.requires_grad_(False)
    return ValueLearner(
        feat_size=cfg.deter + cfg.stoch, deter=cfg.deter, actions=task.candidate_actions(),
        step_fn=DynamicsRole(model), margin_fn=lambda z: model.margin_head(z).squeeze(-1),
        action_low=task.action_low, action_high=task.action_high,
        cfg=replace(run.preset.value, seed=run.job.seed), **ood)


def load_bank(run: Run) -> Tensor:
    """The training episodes' posterior features, cached in the work folder."""
    path = run.job.work / "bank.pt"
    if path.is_file():
        return torch.load(path)
    bank = feature_bank(run.model, run.task, run.data["train"])
    torch.save(bank, path)
    return bank


def stage_value(run: Run) -> ValueLearner:
    learner = make_learner(run)
    ckpt = run.job.work / "value.pt"
    if ckpt.is_file():
        learner.load_state_dict(torch.load(ckpt, weights_only=False))
        if learner.step >= run.preset.value.steps:
            learner.value.eval()
            learner.policy.eval()
            return learner
    bank = load_bank(run)
    weights = None
    p = run.preset
    if p.margin_scale is not None and p.value.band_fraction > 0:
        targets = torch.from_numpy(np.concatenate([
            graded_target(d, p.margin_scale) for d in run.task.margin_distance(run.data["train"])]))
        weights = band_weights(targets, p.value.band_fraction)
    run.task.log(f"safety value: bank of {len(bank)} posterior features"
                 + ("" if weights is None else f", {p.value.band_fraction:.0%} of the rollouts "
                    "started before or at failures"))
    return train_value(learner, bank, run.job.work, progress=run.job.progress, weights=weights)


def stage_calibrate(run: Run) -> dict[str, Any]:
    p = run.preset
    errs = episode_errors(run.model, run.task, run.data["calib"])
    q_max, q_i = trajectory_q_max(errs, p.alpha_traj, p.alpha_cal)
    if not math.isfinite(q_max):
        raise ValueError(
            f"q_max is infinite: {len(q_i)} trajectories are too few for alpha_cal {p.alpha_cal}"
        )
    finite = [q for q in q_i if math.isfinite(q)]
    run.task.log(f"calibration: q_max = {q_max:.4f} from {len(q_i)} trajectories "
                 f"({len(finite)} finite Q_i, median "
                 f"{np.median(finite) if finite else float('nan'):.4f})")
    k_caps: dict[int, float] = {}
    if p.k_steps:
        for k, ek in episode_k_step_errors(run.model, run.task, run.data["calib"],
                                           p.k_steps).items():
            cap, _ = trajectory_q_max(ek, p.alpha_traj, p.alpha_cal)
            if math.isfinite(cap):  # too few long-enough trajectories: no cap for this k
                k_caps[k] = cap
        run.task.log("calibration: k-step caps " + ", ".join(
            f"k={k}: {q:.4f}" for k, q in k_caps.items()))
    return {"alpha_cal": p.alpha_cal, "alpha_traj": p.alpha_traj, "n_cal": len(q_i),
            "trajectory_quantiles": [q if math.isfinite(q) else 1e9 for q in q_i],
            "method": f"trajectory-level conformal over {run.task.calibration_source}",
            "q_max": q_max, "k_step_q_max": k_caps}


def stage_robust_actor(run: Run, q_max: float) -> dict[str, Any] | None:
    p = run.preset
    if p.robust_actor is None:
        return None
    assert run.learner is not None
    stats = train_robust_actor(run.learner, load_bank(run), q_max,
                               replace(p.robust_actor, seed=run.job.seed), run.job.work,
                               progress=run.job.progress)
    run.task.log("robust safety policy (before -> after): " + json.dumps(stats))
    return stats


def stage_baselines(run: Run) -> BaselineParts:
    """ACoFi (the value's own backup as critic, its q cap calibrated) and UNISafe (dynamics
    ensemble, JRD threshold, its own value and policy trained with the OOD margin)."""
    p, model, task = run.preset, run.model, run.task
    assert p.baselines is not None and run.learner is not None
    c = model.cfg
    a = task.candidate_actions().reshape(len(task.candidate_actions()), -1).shape[1]
    return baselines_stage(
        run.job.work, p.baselines, dims=(c.deter, c.stoch, a),
        train=episode_features(model, task, run.data["train"]),
        calib=episode_features(model, task, run.data["calib"]), step=DynamicsRole(model),
        margin=model.margin_head, value=run.learner.value, gamma=p.value.gamma_end,
        alpha_traj=p.alpha_traj, alpha_cal=p.alpha_cal,
        make_unisafe=lambda **ood: make_learner(run, **ood),
        value_steps=p.value.steps, seed=run.job.seed, progress=run.job.progress, log=task.log)


# ---------------------------------------------------------------------------------------------
# export


class CameraEncoder(nn.Module):
    """(camera_1, ..., camera_n, proprio) -> embed: the cameras stacked on the channel axis, so
    one encoder sees every view (one camera goes in as it is)."""

    def __init__(self, m: RSSM) -> None:
        super().__init__()
        self.m = m

    def forward(self, *inputs: Tensor) -> Tensor:
        cams, proprio = inputs[:-1], inputs[-1]
        image = cams[0] if len(cams) == 1 else torch.cat(list(cams), dim=-1)
        return self.m.encoder(image, proprio)


class CameraDecoder(nn.Module):
    """feat -> one image in [0, 1] per camera (the decoder's channels split back, 3 each)."""

    def __init__(self, m: RSSM, cameras: int) -> None:
        super().__init__()
        self.m = m
        self.cameras = cameras

    def forward(self, feat: Tensor) -> Tensor | tuple[Tensor, ...]:
        x = self.m.decoder(feat)
        if self.cameras == 1:
            return x
        return tuple(x[..., 3 * i : 3 * i + 3] if i < self.cameras - 1 else x[..., 3 * i :]
                     for i in range(self.cameras))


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


class ActorPolicy(nn.Module):
    """feat -> the learned policy's action, scaled to the bounds, pinned dimensions set."""

    def __init__(self, learner: ValueLearner) -> None:
        super().__init__()
        self.policy, self.pins = learner.policy, learner.pins
        self.scale, self.offset = learner.scale, learner.offset

    def forward(self, feat: Tensor) -> Tensor:
        return self.pins(self.policy(feat) * self.scale + self.offset)


def export_bundle(run: Run, calibration: dict[str, Any], quality: dict[str, Any],
                  baselines: BaselineParts | None = None,
                  quality_record: QualityRecord | None = None) -> Manifest:
    task, p, model, learner = run.task, run.preset, run.model, run.learner
    assert learner is not None
    c = model.cfg
    F_ = c.deter + c.stoch
    B = 2
    examples = task.encoder_examples(run.data)
    h = torch.randn(B, c.deter) * 0.3
    s = torch.randn(B, c.stoch) * 0.3
    feat = torch.randn(B, F_) * 0.3
    encoder = CameraEncoder(model)
    embed = encoder(*examples).detach()
    act = task.example_actions()
    policy: nn.Module = (GreedyPolicy(model, learner.value, task.candidate_actions())
                         if p.policy == "greedy" else ActorPolicy(learner))
    networks: dict[str, tuple[nn.Module, tuple[Tensor, ...]]] = {
        "encoder": (encoder, examples),
        "dynamics": (DynamicsRole(model), (h, s, act)),
        "posterior": (PosteriorRole(model), (h, embed)),
        "value": (ValueAndGrad(learner.value), (feat,)),
        "policy": (policy, (feat,)),
        "margin": (MarginRole(model), (feat,)),
        "decoder": (CameraDecoder(model, len(task.cameras)), (feat,)),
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
    k_caps = calibration.pop("k_step_q_max", None) or {}
    if k_caps:
        extra = {**extra, "k_step_q_max": {str(k): q for k, q in sorted(k_caps.items())}}
    return write_bundle(
        run.job.out,
        name=task.bundle_name,
        version=task.version,
        description=task.description(),
        observation=task.observation(),
        action=task.action_spec(),
        latent={"deter_size": c.deter, "stoch_size": c.stoch, "stoch_kind": "gaussian",
                "embed_size": c.embed},
        filter={"delta": run.extra.get("delta", p.delta), "gamma": p.value.gamma_end,
                "aci_alpha": 0.2, "aci_lambda": 0.05, "q_max": q_max, "pgd_steps": p.pgd_steps,
                "pgd_restarts": p.pgd_restarts, "pgd_warm_start": p.pgd_warm_start, **extra},
        networks=networks,
        calibration=calibration,
        training={
            "dataset": task.dataset(run.data),
            "seed": run.job.seed,
            "steps": {"world_model": p.wm.steps, "value": p.value.steps},
            "metrics": task.metrics(quality, model),
        },
        quality=quality_record,
    )


class StageClock:
    """Which stage runs, how long each took (logged, and kept in the manifest): a lab needs to
    know where its two cores' hour goes. Each stage's own bar shows its time left."""

    def __init__(self, task: Task, names: list[str]) -> None:
        self.task, self.names = task, names
        self.seconds: dict[str, float] = {}
        self._t0 = time.time()
        self._start = self._t0
        self._current: str | None = None

    def start(self, name: str) -> None:
        self.stop()
        self._current, self._start = name, time.time()
        k = self.names.index(name) + 1 if name in self.names else len(self.seconds) + 1
        self.task.log(f"stage {k}/{len(self.names)}: {name} "
                      f"({(self._start - self._t0) / 60:.1f} min so far)")

    def stop(self) -> None:
        if self._current is not None:
            self.seconds[self._current] = round(time.time() - self._start, 1)
            self.task.log(f"stage {self._current}: {self.seconds[self._current] / 60:.1f} min")
            self._current = None

    def record(self) -> dict[str, float]:
        self.stop()
        return {**self.seconds, "total": round(sum(self.seconds.values()), 1)}


def run(task: Task, job: Job) -> Manifest:
    """Every stage in order (each resumable); returns the written bundle's manifest."""
    if job.device not in ("cpu", "cuda"):
        raise ValueError(f"device must be 'cpu' or 'cuda', got {job.device!r}")
    if job.device == "cuda" and not torch.cuda.is_available():
        raise ValueError("device 'cuda' asked for, but torch sees no CUDA device")
    torch.set_num_threads(job.threads)
    p = task.preset
    job.work.mkdir(parents=True, exist_ok=True)
    names = ["data", "world model", "latent", "margin", "safety value", "calibration",
             "robust policy", "quality", "export"] + (["baselines"] if p.baselines else [])
    clock = StageClock(task, names)
    clock.start("data")
    data = task.collect(job)
    clock.start("world model")
    r = Run(task=task, job=job, data=data, model=stage_world_model(task, job, data["train"]))
    r.model.eval()
    clock.start("latent")
    latent = stage_latent_norm(r)
    clock.start("margin")
    margin_stats = stage_margin(r)
    clock.start("safety value")
    r.learner = stage_value(r)
    clock.start("calibration")
    calibration = stage_calibrate(r)
    r.extra["calibration"] = calibration
    clock.start("robust policy")
    robust = stage_robust_actor(r, calibration["q_max"])
    clock.start("quality")
    quality = task.quality(r)
    quality["margin_fit"] = margin_stats
    quality["latent_norm"] = latent
    if p.robust_actor is not None:
        quality["robust_actor"] = robust
    quality_path = job.work / "quality.json"
    quality_path.write_text(json.dumps(quality, indent=2, default=float))
    record = r.extra.get("quality_record")
    baselines = None
    if p.baselines is None or p.export_before_baselines:
        clock.start("export")
        quality["stage_seconds"] = clock.seconds | {"export": 0.0}
        manifest = export_bundle(r, calibration, quality, quality_record=record)
        task.log(f"bundle written to {job.out}")
    if p.baselines is not None:
        clock.start("baselines")
        baselines = stage_baselines(r)
        quality["baselines"] = baselines.record
        quality["stage_seconds"] = clock.record()
        quality_path.write_text(json.dumps(quality, indent=2, default=float))
        manifest = export_bundle(r, calibration, quality, baselines, quality_record=record)
        task.log(f"bundle with the baselines written to {job.out}")
    seconds = clock.record()
    task.log("stage times (min): " + ", ".join(f"{k} {v / 60:.1f}" for k, v in seconds.items()))
    (job.work / "stages.json").write_text(json.dumps(seconds, indent=2))
    return manifest
