"""The manifest's quality block: what a bundle's two learned signals scored on held-out episodes,
the thresholds they were judged against, and the verdict that follows.

The method stands on two signals a fit can get wrong without its loss showing it: the one-step
prediction error e_t must rise when the world is not what the model imagined, and V must fall
before a failure. `training` measures both on episodes the fit never trained on and writes this
block; the checker (service/bundle/check.py) and the service (service/fronts/runtime.py) read it. A
weak bundle is refused unless the operator allows it, and then every surface says so. A bundle
written before the block existed has no verdict: it is *unknown*, never taken as good.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from pydantic import BaseModel, ConfigDict, Field, model_validator

Verdict = Literal["usable", "weak", "unknown"]
VERDICTS: tuple[Verdict, ...] = ("usable", "weak", "unknown")


class QualityMetric(BaseModel):
    """One gated figure: its value on held-out episodes and the bound it had to meet."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    name: str = Field(pattern=r"^[a-z0-9_]{1,64}$")
    value: float | None
    """None: it could not be measured (say, no held-out failure), which fails the metric."""
    threshold: float
    direction: Literal["at_least", "at_most"]
    description: str = ""

    @property
    def passed(self) -> bool:
        if self.value is None or not math.isfinite(self.value):
            return False
        return (self.value >= self.threshold if self.direction == "at_least"
                else self.value <= self.threshold)

    def words(self) -> str:
        """'e_t AUROC ... 0.53, needs >= 0.80' in one clause."""
        shown = "not measurable" if self.value is None or not math.isfinite(self.value) \
            else f"{self.value:.3g}"
        op = ">=" if self.direction == "at_least" else "<="
        what = f" ({self.description})" if self.description else ""
        return f"{self.name}{what} = {shown}, needs {op} {self.threshold:g}"


class QualityRecord(BaseModel):
    """The verdict and the metrics it was drawn from (a bundle is weak if any metric fails)."""

    model_config = ConfigDict(extra="forbid", frozen=True)

    verdict: Literal["usable", "weak"]
    measured_on: str
    """Which episodes, how many, and never trained on: the words a reviewer checks."""
    metrics: list[QualityMetric]

    @model_validator(mode="after")
    def _consistent(self) -> QualityRecord:
        want = "usable" if self.metrics and all(m.passed for m in self.metrics) else "weak"
        if self.verdict != want:
            raise ValueError(f"quality verdict {self.verdict!r} contradicts its metrics "
                             f"(they say {want!r})")
        return self

    @classmethod
    def judge(cls, metrics: list[QualityMetric], measured_on: str) -> QualityRecord:
        ok = bool(metrics) and all(m.passed for m in metrics)
        return cls(verdict="usable" if ok else "weak", measured_on=measured_on, metrics=metrics)

    def failures(self) -> list[QualityMetric]:
        return [m for m in self.metrics if not m.passed]


def verdict_of(record: QualityRecord | None) -> Verdict:
    return "unknown" if record is None else record.verdict


def explain(name: str, record: QualityRecord | None) -> str:
    """The verdict in one sentence that names what fell short."""
    if record is None:
        return (f"bundle {name} has no quality block (made before bundles carried one): its "
                "error signal and value were never judged on held-out episodes; quality unknown")
    if record.verdict == "usable":
        return f"bundle {name} is usable: " + "; ".join(m.words() for m in record.metrics)
    return (f"bundle {name} is weak: " + "; ".join(m.words() for m in record.failures())
            + f" (measured on {record.measured_on})")


# -- the metrics, defined once: `training` gates a fit with them, `clients` re-measure a served
# bundle with them on episodes replayed through POST /step


@dataclass
class EpisodeTrace:
    """One episode through the filter; index t is the step whose observation is frame t."""

    errors: np.ndarray
    """[T] e_t (NaN at t = 0 and after a gap)."""
    value: np.ndarray
    """[T] V at the predicted feature (the answer's diagnostics.value)."""
    intervened: np.ndarray
    fail: np.ndarray
    """[T] the frame's failure label."""

    @property
    def first_failure(self) -> int | None:
        return int(np.argmax(self.fail)) if self.fail.any() else None


def auroc(negatives: np.ndarray, positives: np.ndarray) -> float:
    """P(positive > negative), ties counted half (the Mann-Whitney statistic); NaN if a side is
    empty."""
    neg = np.asarray(negatives, dtype=np.float64)
    pos = np.asarray(positives, dtype=np.float64)
    if len(neg) == 0 or len(pos) == 0:
        return float("nan")
    allv = np.concatenate([neg, pos])
    _, inverse, counts = np.unique(allv, return_inverse=True, return_counts=True)
    upper = np.cumsum(counts)
    ranks = (upper - (counts - 1) / 2.0)[inverse]  # average rank of each tie group
    r_pos = ranks[len(neg):].sum()
    return float((r_pos - len(pos) * (len(pos) + 1) / 2) / (len(pos) * len(neg)))


def error_auroc(nominal: list[EpisodeTrace], shifted: list[np.ndarray]) -> float:
    """AUROC of e_t: nominal transitions against shifted ones."""
    def finite(arrs: list[np.ndarray]) -> np.ndarray:
        v = np.concatenate(arrs) if arrs else np.zeros(0)
        return v[np.isfinite(v)]

    return auroc(finite([r.errors for r in nominal]), finite(shifted))


def value_auroc(traces: list[EpisodeTrace], horizon: int) -> float:
    """-V on the frames [first failure - horizon, first failure] against never-failing frames."""
    neg = [r.value for r in traces if r.first_failure is None]
    pos = [r.value[max(0, f - horizon) : f + 1] for r in traces
           if (f := r.first_failure) is not None]
    if not neg or not pos:
        return float("nan")
    return auroc(-np.concatenate(neg), -np.concatenate(pos))


def safe_intervention_rate(traces: list[EpisodeTrace]) -> float:
    """The share of never-failing episodes' steps on which the filter intervened."""
    safe = [r.intervened for r in traces if r.first_failure is None]
    return float(np.concatenate(safe).mean()) if safe else float("nan")


def failures_foreseen(traces: list[EpisodeTrace], horizon: int) -> float:
    """Failures with an intervention in [first - horizon, first - 1] (acting at the failure
    itself is too late); a failure at t = 0 cannot be foreseen and counts as missed."""
    hits = [bool(r.intervened[max(0, f - horizon) : f].any()) for r in traces
            if (f := r.first_failure) is not None]
    return float(np.mean(hits)) if hits else float("nan")
