"""What `fit` can know from the files before an hour of training, said with what to change.

The held-out splits are drawn first, stratified by whether an episode fails, so that each of
them has failures and safe episodes in the data's proportion. Then, before any training:

- calibration: a trajectory's quantile at alpha_traj needs at least ceil((1 - a) / a) scores
  (an episode of n frames gives n - 1), or its Q_i is infinite; q_max at alpha_cal needs at least
  ceil((1 - a) / a) finite Q_i. Episodes too short for the quantile are left out of the
  calibration (their Q_i would be infinite, and one infinite Q_i in a small set makes q_max
  infinite) and counted; too few long enough ones stop the fit here.
- validation: the gate's value and intervention metrics need failing and never-failing held-out
  episodes (`min_failing`, `min_safe`).
- training: the value needs failures to learn from (`min_failing` failing episodes).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from service.core.aci import conformal_quantile
from training.recordings import Recording, RecordingError


def scores_needed(alpha: float) -> int:
    """The fewest scores whose (1 - alpha) order statistic is finite: k = ceil((n + 1)(1 - a))
    <= n, i.e. n >= (1 - a) / a."""
    if not 0 < alpha < 1:
        raise ValueError(f"alpha must be in (0, 1), got {alpha}")
    n = 1  # the service's own order statistic decides (float rounding included)
    while not math.isfinite(conformal_quantile([0.0] * n, alpha)):
        n += 1
    return n


def stratified_split(rec: Recording, fractions: tuple[float, ...], seed: int = 0,
                     safe_only: tuple[int, ...] = ()) -> list[list[int]]:
    """Episode indices of len(fractions) held-out parts and the rest (last), failing and safe
    episodes apportioned separately so every part has both in the data's proportion. The parts
    listed in `safe_only` take never-failing episodes only (their fraction of all episodes):
    calibration measures the nominal error, and failing episodes, the scarce ones, are worth more
    to the value than to the quantile."""
    rng = np.random.default_rng(seed)
    failing = [i for i, sl in enumerate(rec.slices()) if rec.fail[sl].any()]
    safe = [i for i in range(len(rec.episode_frames)) if i not in set(failing)]
    order_f, order_s = rng.permutation(failing).tolist(), rng.permutation(safe).tolist()
    parts: list[list[int]] = [[] for _ in range(len(fractions) + 1)]
    for k, f in enumerate(fractions):
        n_f, n_s = ((0, round(f * len(rec.episode_frames))) if k in safe_only
                    else (round(f * len(failing)), round(f * len(safe))))
        parts[k] += order_f[:n_f] + order_s[:n_s]
        order_f, order_s = order_f[n_f:], order_s[n_s:]
    parts[-1] += order_f + order_s
    return [sorted(p) for p in parts]


@dataclass
class Preflight:
    """The checks' findings: notes to print, and problems that stop the fit."""

    notes: list[str] = field(default_factory=list)
    problems: list[str] = field(default_factory=list)
    calib_episodes: list[int] = field(default_factory=list)
    """Indices of the calibration episodes long enough for the trajectory quantile."""

    def raise_if_failed(self) -> None:
        if self.problems:
            raise RecordingError("the data cannot make a bundle worth serving, found before "
                                 "training:\n  - " + "\n  - ".join(self.problems))


def preflight(train: Recording, calib: Recording, validation: Recording, alpha_cal: float,
              alpha_traj: float, min_failing: int = 3, min_safe: int = 3) -> Preflight:
    out = Preflight()
    per_traj = scores_needed(alpha_traj)
    n_cal = scores_needed(alpha_cal)
    lengths = calib.episode_frames
    long_enough = [i for i, n in enumerate(lengths) if n - 1 >= per_traj]
    out.calib_episodes = long_enough
    short = len(lengths) - len(long_enough)
    for name, rec in (("train", train), ("calibration", calib), ("validation", validation)):
        out.notes.append(f"{name}: {len(rec.episode_frames)} episodes, {len(rec)} frames, "
                         f"{rec.failed_episodes()} failing, episode length "
                         f"{int(rec.episode_frames.min())} to {int(rec.episode_frames.max())}")
    if short:
        out.notes.append(f"calibration: {short} of {len(lengths)} episodes have fewer than "
                         f"{per_traj + 1} frames (the {1 - alpha_traj:g} quantile of an "
                         f"episode's errors needs {per_traj} scores) and are left out of q_max")
    if len(long_enough) < n_cal:
        out.problems.append(
            f"calibration: {len(long_enough)} episodes of at least {per_traj + 1} frames, but "
            f"q_max at alpha_cal {alpha_cal:g} needs {n_cal}. Record more episodes or give more "
            f"with --calib, raise --calib-fraction (now {len(lengths)} calibration episodes), or "
            f"loosen --alpha-cal (with {len(long_enough)} episodes it can be as low as "
            f"{_loosest(len(long_enough))}) or --alpha-traj (episodes of n frames need "
            f"alpha_traj >= 1/n)")
    for what, count, need in (
            ("failing", validation.failed_episodes(), min_failing),
            ("never-failing", len(validation.episode_frames) - validation.failed_episodes(),
             min_safe)):
        if count < need:
            out.problems.append(
                f"validation: {count} {what} held-out episodes; the quality gate needs at least "
                f"{need} to judge V and the interventions. Record more episodes (or more "
                f"{what} ones), or raise --holdout")
    if train.failed_episodes() < min_failing:
        out.problems.append(f"train: {train.failed_episodes()} failing episodes; the safety value "
                            f"needs at least {min_failing} failures to learn from")
    frac = train.fail.mean() if len(train) else 0.0
    if 0 < frac < 0.02:
        out.notes.append(f"train: only {int(train.fail.sum())} of {len(train)} frames are "
                         "failures; the margin fit and the value's starts draw the frames "
                         "before failures more often")
    return out


def _loosest(n: int) -> str:
    """The smallest alpha whose quantile over n scores is finite, to two digits."""
    if n < 1:
        return "no alpha (no episode)"
    a = 1.0 / (n + 1)
    return f"{math.ceil(a * 100) / 100:.2f}"
