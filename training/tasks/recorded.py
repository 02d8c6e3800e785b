"""A lab's recorded trajectories as a pipeline task: `python -m training fit --data PATH`.

No simulator and no code of the lab's: the data come from a ManiSkill trajectory file or a LeRobot
dataset (training/recordings.py) with a per-frame failure label. What the task decides:

- Observations: every camera (stacked on the channel axis inside the model, one bundle input
  each) and one state vector (`state`).
- Privileged targets: the file's own (`--privileged KEY`) if it has them, else the standardised
  state, so the stochastic latent stays tied to something measured (training/rssm.py).
- Margin: graded without privileged data, from the number of steps to the next failed frame:
  d = steps to the next failure (a large number in an episode without one), -scale on failed
  frames, so l* = clip(d / scale, -1, 1) is -1 exactly on failed frames and rises over the
  `margin_scale` steps before a failure. A privileged signed distance (`--distance KEY`) replaces
  it where the file has one.
- Splits (training/fit_checks.py): whole episodes held out: a validation fraction, stratified by
  failure, that the quality gate is measured on, and a calibration fraction of never-failing
  episodes (or `--calib PATH`) for q_max, so that training keeps the other failing episodes;
  every size that matters is checked before training starts.
- Latent: the stochastic coordinates whitened by the nominal one-step residuals after the world
  model trains (training/latent_norm.py), so e_t is a Mahalanobis distance.
- Quality gate (training/fit_quality.py): the validation episodes replayed through the filter as
  the service would; e_t's AUROC against the recorded shift (`--shift PATH`) or a synthetic
  control-rate shift (frames skipped), V's AUROC before failures, and the pessimistic filter's
  interventions; the verdict goes into the manifest's quality block, and `fit` exits non-zero
  when the bundle is weak.
"""

from __future__ import annotations

import json
import re
from collections.abc import Iterator
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from training.fit_checks import preflight, stratified_split
from training.fit_quality import (
    FilterParams,
    GateThresholds,
    calibrated_delta,
    gate,
    margin_auroc,
    replay,
    skip_frame_errors,
)
from training.margin import MarginFitConfig
from training.pipeline import (
    TINY,
    EpisodeInputs,
    Job,
    Preset,
    Run,
    Task,
    episode_errors,
    merge,
    overlay,
)
from training.quality import to_tensor
from training.recordings import ReadOptions, Recording, RecordingError, concat, read
from training.robust_actor import RobustActorConfig
from training.rssm import RSSM, RSSMConfig
from training.value import ValueTrainConfig
from training.world_model import Stream, WMTrainConfig

NO_FAILURE = 1e3
"""Steps to failure recorded for frames of episodes that never fail (beyond any scale)."""


@dataclass(frozen=True)
class RecordedPreset(Preset):
    calib_fraction: float = 0.2
    """Episodes held out for calibration when no --calib file is given."""
    validation_fraction: float = 0.2
    """Episodes held out for the quality gate (never trained on, never calibrated on)."""
    staleness: tuple[int, ...] = (2, 4)
    gate: GateThresholds = field(default_factory=GateThresholds)
    synthetic_skip: int = 2
    """The synthetic control-rate shift: every k-th frame (the model told one step passed)."""
    min_held_out: int = 3
    """Failing and never-failing episodes each held-out split needs (training/fit_checks.py)."""
    delta_rate: float | None = 0.2
    """delta is set where the pessimistic filter would act on this share of the calibration
    episodes' steps (at least `delta`; training/fit_quality.calibrated_delta); None keeps
    `delta`. Four fifths of the gate's budget for safe episodes: most of the budget goes to
    foreseeing failures, the rest is margin for episodes unlike the calibration ones."""


DEFAULTS = RecordedPreset(
    rssm=RSSMConfig(deter=128, stoch=32, hidden=256, embed=128, cnn_depth=16, keypoints=12,
                    decoder_depth=16),
    wm=WMTrainConfig(steps=4000, chunk=16),
    value=ValueTrainConfig(steps=5000, tau=0.02, actor="ddpg", band_fraction=0.5),
    margin_scale=10.0,  # steps before a failure over which the margin grades
    margin_fit=MarginFitConfig(band_fraction=0.2, head="linear"),
    latent_norm="full",
    robust_actor=RobustActorConfig(),
    policy="actor",
    pgd_steps=2,
    pgd_restarts=4,
    pgd_warm_start=True,
    export_before_baselines=True,
)

TINY_RECORDED: dict[str, Any] = {
    "wm": {"steps": 20, "batch": 4, "chunk": 6},
    "value": {"steps": 40, "warmup_steps": 10, "ckpt_every": 20},
    "alpha_cal": 0.5, "alpha_traj": 0.5, "min_held_out": 1,
    "margin_fit": {"steps": 30, "batch": 64},
    "baselines": {"ensemble": {"steps": 20}},
    "robust_actor": {"steps": 10, "batch": 64, "pgd_steps": 2, "log_every": 5, "ckpt_every": 5},
}

SMALL: dict[str, Any] = {
    "name": "small",
    "rssm": {"deter": 64, "stoch": 16, "hidden": 128, "embed": 64, "cnn_depth": 16,
             "keypoints": 8, "decoder_depth": 16},
    "wm": {"steps": 800, "batch": 8, "chunk": 8, "ckpt_every": 100},
    "value": {"steps": 1500, "hidden": 128, "warmup_steps": 200, "ckpt_every": 250},
    "margin_fit": {"steps": 800},
    "baselines": {"ensemble": {"steps": 500, "hidden": 128}},
    "robust_actor": {"steps": 300},
}
"""A modest run for a first look (minutes on a loaded two-core machine): half-width networks, a
tenth of the full preset's world-model updates on an eighth of its batch, a fifth of the value's.
A bundle to see whether the data carry a signal, not one to deploy."""

PRESETS: dict[str, RecordedPreset] = {
    "full": DEFAULTS,
    "small": overlay(DEFAULTS, SMALL),
    "tiny": overlay(DEFAULTS, merge(TINY, TINY_RECORDED)),
}


@dataclass(frozen=True)
class FitData:
    """Where the episodes come from and how to read them."""

    data: tuple[Path, ...]
    read: ReadOptions = field(default_factory=ReadOptions)
    calib: tuple[Path, ...] = ()
    shift: tuple[Path, ...] = ()
    name: str | None = None
    action_low: float | None = None
    action_high: float | None = None


def bundle_stem(paths: tuple[Path, ...]) -> str:
    stem = re.sub(r"[^A-Za-z0-9_.-]", "-", paths[0].stem if paths[0].is_file()
                  else paths[0].name).strip("-.") or "recorded"
    return stem[:48]


class RecordedTask(Task):
    version = "1.0.0"
    calibration_source = "held-out recorded episodes"

    def __init__(self, preset: RecordedPreset, spec: FitData) -> None:
        self.spec = spec
        self.name = spec.name or bundle_stem(spec.data)
        self.p = preset
        self.recordings = self._read()
        train = self.recordings["train"]
        cams = list(train.cameras.values())
        sizes = {tuple(c.shape[1:3]) for c in cams}
        if len(sizes) != 1:
            raise RecordingError(f"cameras differ in size: {sorted(sizes)}; record them at one "
                                 "size")
        (h, w), = sizes
        if h != w or h % 16:
            raise RecordingError(f"cameras are {h}x{w}; the world model takes square images with "
                                 "a side divisible by 16 (record at 64x64, e.g. ManiSkill's "
                                 "sensor_configs=dict(width=64, height=64))")
        self.cameras = tuple(train.cameras)
        self._priv_mean, self._priv_std = self._privileged_stats(train)
        preset = overlay(preset, {"rssm": {
            "image_size": h, "image_channels": 3 * len(cams), "proprio_size": train.state.shape[1],
            "action_size": train.action.shape[1],
            "privileged_size": len(self._priv_mean)}})
        super().__init__(preset)
        self.p = preset
        act = np.concatenate([r.action for r in self.recordings.values()])
        self.action_low = spec.action_low if spec.action_low is not None else float(
            min(-1.0, np.floor(act.min())))
        self.action_high = spec.action_high if spec.action_high is not None else float(
            max(1.0, np.ceil(act.max())))
        if not self.action_low < self.action_high:
            raise RecordingError(f"action bounds [{self.action_low}, {self.action_high}] are empty")
        states = np.concatenate([r.state for r in self.recordings.values()])
        span = float(states.max() - states.min())
        self.state_low = float(np.floor(states.min() - span - 1.0))
        self.state_high = float(np.ceil(states.max() + span + 1.0))

    @property
    def bundle_name(self) -> str:
        """--name as given; else the data's name, with the preset unless it is the full one."""
        return self.spec.name or super().bundle_name

    # -- data
    def _read(self) -> dict[str, Recording]:
        """train / calib / validation (+ shift), checked before anything trains."""
        spec, opts, p = self.spec, self.spec.read, self.p
        data = concat([read(path, opts) for path in spec.data])
        short = [i for i, n in enumerate(data.episode_frames) if n < 2]
        if short:
            raise RecordingError(f"episodes {[data.episode_ids[i] for i in short[:5]]} have "
                                 "fewer than 2 frames")
        fractions = (p.validation_fraction,) if spec.calib else (p.validation_fraction,
                                                                 p.calib_fraction)
        parts = stratified_split(data, fractions, seed=0, safe_only=() if spec.calib else (1,))
        validation, train = data.select(parts[0]), data.select(parts[-1])
        calib = (concat([read(path, opts) for path in spec.calib]) if spec.calib
                 else data.select(parts[1]))
        if len(train.episode_frames) < 1:
            raise RecordingError(f"{len(data.episode_frames)} episode(s): too few to hold out "
                                 "calibration and validation episodes; record more")
        out = {"train": train, "calib": calib, "validation": validation}
        if spec.shift:
            out["shift"] = concat([read(path, opts) for path in spec.shift])
        for split, rec in out.items():
            if list(rec.cameras) != list(train.cameras) or rec.state.shape[1] != \
                    train.state.shape[1] or rec.action.shape[1] != train.action.shape[1]:
                raise RecordingError(f"the {split} episodes have other observations or actions "
                                     f"than the training ones: {rec.summary()} vs "
                                     f"{train.summary()}")
        if not train.fail.any():
            raise RecordingError(f"no failed frame in the training episodes (label "
                                 f"{spec.read.failure!r}): a safety value needs failures to learn "
                                 "from")
        checks = preflight(train, calib, validation, p.alpha_cal, p.alpha_traj,
                           min_failing=p.min_held_out, min_safe=p.min_held_out)
        for note in checks.notes:
            self.log("data check: " + note)
        checks.raise_if_failed()
        out["calib"] = calib.select(checks.calib_episodes)
        return out

    def _privileged_stats(self, train: Recording) -> tuple[np.ndarray, np.ndarray]:
        x = train.privileged if train.privileged is not None else train.state
        return x.mean(0), np.maximum(x.std(0), 1e-3)

    def privileged(self, rec: Recording) -> np.ndarray:
        x = rec.privileged if rec.privileged is not None else rec.state
        return ((x - self._priv_mean) / self._priv_std).astype(np.float32)

    def collect(self, job: Job) -> dict[str, Recording]:
        record = job.work / "data.json"
        summary = {k: v.summary() for k, v in self.recordings.items()}
        if record.is_file() and json.loads(record.read_text()) != json.loads(json.dumps(summary)):
            raise RecordingError(f"{job.work} was trained on other data "
                                 f"({json.loads(record.read_text())}); give this data its own "
                                 "--work folder")
        record.write_text(json.dumps(summary, indent=2))
        for k, v in summary.items():
            self.log(f"data {k}: {v}")
        return dict(self.recordings)

    def stream(self, train: Recording, job: Job) -> Stream:
        return Stream(image=self.images(train), proprio=train.state.astype(np.float32),
                      action=train.action.astype(np.float32), privileged=self.privileged(train),
                      failure=train.fail.astype(bool), first=train.first)

    def images(self, rec: Recording, idx: np.ndarray | slice | None = None) -> np.ndarray:
        sel = slice(None) if idx is None else idx
        cams = [rec.cameras[c][sel] for c in self.cameras]
        return cams[0] if len(cams) == 1 else np.concatenate(cams, axis=-1)

    def episode_inputs(self, split: Recording, staleness: int = 0) -> Iterator[EpisodeInputs]:
        for sl in split.slices():
            idx = np.arange(sl.start, sl.stop)
            obs = np.maximum(idx - staleness, sl.start)
            yield (to_tensor(self.images(split, obs)), to_tensor(split.state[obs]),
                   to_tensor(split.action[idx]))

    def margin_distance(self, split: Recording) -> list[np.ndarray]:
        if split.distance is not None:
            return [split.distance[sl] for sl in split.slices()]
        assert self.p.margin_scale is not None
        return [steps_to_failure(split.fail[sl], self.p.margin_scale) for sl in split.slices()]

    def failures(self, split: Recording) -> list[np.ndarray]:
        return [split.fail[sl].astype(bool) for sl in split.slices()]

    def candidate_actions(self) -> np.ndarray:
        """The middle of the action box and a half-range move along each axis either way."""
        a = self.recordings["train"].action.shape[1]
        mid, half = (self.action_low + self.action_high) / 2, (self.action_high - self.action_low)
        acts = [np.full(a, mid, dtype=np.float32)]
        for k in range(a):
            for sign in (1.0, -1.0):
                v = np.full(a, mid, dtype=np.float32)
                v[k] += sign * 0.25 * half
                acts.append(v)
        return np.stack(acts)

    # -- quality
    def quality(self, run: Run) -> dict[str, Any]:
        """The held-out gate (training/fit_quality.py) on the validation episodes."""
        p, model, data = self.p, run.model, run.data
        assert run.learner is not None
        cal = run.extra["calibration"]
        params = FilterParams(q_max=cal["q_max"], delta=p.delta, pgd_steps=p.pgd_steps,
                              pgd_restarts=p.pgd_restarts, pgd_warm_start=p.pgd_warm_start,
                              seed=run.job.seed)
        val = data["validation"]
        value = run.learner.value
        delta_record: dict[str, Any] = {"delta": p.delta, "source": "preset"}
        if p.delta_rate is not None:
            calib = data["calib"]
            on_calib = [replay(model, value, ep, f, params) for ep, f in
                        zip(self.episode_inputs(calib), self.failures(calib), strict=True)]
            safe = [r for r in on_calib if r.first_failure is None]
            delta = calibrated_delta(safe, p.delta_rate, p.delta)
            params = replace(params, delta=delta)
            run.extra["delta"] = delta
            delta_record = {"delta": delta, "source": f"{p.delta_rate:.0%} of the steps of "
                            f"{len(safe)} never-failing calibration episodes (at least "
                            f"{p.delta})"}
            self.log(f"intervention threshold: delta = {delta:.4f} ({delta_record['source']})")
        replays = [replay(model, value, ep, f, params) for ep, f in
                   zip(self.episode_inputs(val), self.failures(val), strict=True)]
        shifts: dict[str, list[np.ndarray]] = {}
        if "shift" in data:
            shifts["recorded shift"] = episode_errors(model, self, data["shift"])
        shifts[f"frames skipped x{p.synthetic_skip}"] = skip_frame_errors(
            model, self.episode_inputs(val), p.synthetic_skip)
        for L in p.staleness:
            shifts[f"staleness {L}"] = episode_errors(model, self, val, staleness=L)
        gated = "recorded shift" if "shift" in data else f"frames skipped x{p.synthetic_skip}"
        n_fail = sum(r.first_failure is not None for r in replays)
        record, figures = gate(replays, shifts, gated, p.gate,
                               f"{len(replays)} held-out validation episodes ({n_fail} failing, "
                               f"{len(replays) - n_fail} never failing) replayed through the "
                               f"filter; e_t against {gated}"
                               + (f" ({len(data['shift'].episode_frames)} episodes)"
                                  if "shift" in data else ""))
        run.extra["quality_record"] = record
        e_nom = np.concatenate([r.errors[1:] for r in replays])
        res: dict[str, Any] = {"transitions": len(e_nom), "e_nominal_mean": float(e_nom.mean()),
                               "e_nominal_p90": float(np.quantile(e_nom, 0.9)), **figures,
                               "intervention_threshold": delta_record,
                               "margin_auroc": margin_auroc(model, self.episode_inputs(val),
                                                            self.failures(val),
                                                            p.gate.horizon),
                               "verdict": record.verdict}
        self.log("quality: " + json.dumps(res, default=float))
        return res

    # -- export
    def observation(self) -> list[dict[str, Any]]:
        size = self.p.rssm.image_size
        cams = [{"name": c, "shape": [size, size, 3], "dtype": "uint8", "low": 0, "high": 255}
                for c in self.cameras]
        state = {"name": "state", "shape": [self.p.rssm.proprio_size], "dtype": "float32",
                 "low": self.state_low, "high": self.state_high}
        return [*cams, state]

    def encoder_examples(self, data: dict[str, Any]) -> tuple[Tensor, ...]:
        d: Recording = data["calib"]
        return (*(to_tensor(np.ascontiguousarray(d.cameras[c][:2])) for c in self.cameras),
                to_tensor(d.state[:2].astype(np.float32)))

    def example_actions(self) -> Tensor:
        return torch.from_numpy(self.candidate_actions()[1:3].copy())

    def description(self) -> str:
        train = self.recordings["train"]
        return (f"Fitted from recorded trajectories ({train.source}): cameras "
                f"{list(self.cameras)} at {self.p.rssm.image_size}x{self.p.rssm.image_size}, "
                f"{train.state.shape[1]}-D state, {train.action.shape[1]}-D actions, failure "
                f"label {self.spec.read.failure!r}. RSSM with Gaussian stochastic units, margin "
                f"graded by {'the recorded distance' if train.distance is not None else 'steps to the next failure'}, "  # noqa: E501
                "value and safety policy by actor-critic in imagination, q_max by "
                "trajectory-level conformal calibration.")

    def dataset(self, data: dict[str, Any]) -> str:
        return f"{self.recordings['train'].source}: " + json.dumps(
            {k: v.summary() for k, v in self.recordings.items()})

    def metrics(self, quality: dict[str, Any], model: RSSM) -> dict[str, Any]:
        read_record = {k: (list(v) if isinstance(v, tuple) else v)
                       for k, v in asdict(self.spec.read).items() if k != "progress"}
        keys = self.recordings["train"].state_keys
        if keys:  # the keys the defaults resolved to, so a replay sends the same state
            read_record["state"] = list(keys)
        return {"quality": quality, "preset": self.preset.name, "rssm": asdict(model.cfg),
                "read": read_record}


def steps_to_failure(fail: np.ndarray, scale: float) -> np.ndarray:
    """Per frame: the number of steps to the next failed frame (NO_FAILURE when none follows),
    -scale on failed frames (so the graded margin is -1 there)."""
    fail = np.asarray(fail, dtype=bool)
    out = np.full(len(fail), NO_FAILURE, dtype=np.float32)
    nxt = None
    for k in range(len(fail) - 1, -1, -1):
        if fail[k]:
            nxt = k
            out[k] = -scale
        elif nxt is not None:
            out[k] = nxt - k
    return out


def task(spec: FitData, preset: str = "full", baselines: bool = False,
         **changes: Any) -> RecordedTask:
    """The task of a preset with overrides; ACoFi's and UNISafe's networks only when asked
    (a study needs them, a deployed filter does not, and they double the fit's time)."""
    if preset not in PRESETS:
        raise ValueError(f"unknown preset {preset!r}; known: {sorted(PRESETS)}")
    base = overlay(PRESETS[preset], changes) if changes else PRESETS[preset]
    if not baselines:
        base = replace(base, baselines=None)
    return RecordedTask(base, spec)

