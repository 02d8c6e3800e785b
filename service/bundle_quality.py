"""The manifest's quality block: what a bundle's two learned signals scored on held-out episodes,
the thresholds they were judged against, and the verdict that follows.

The method stands on two signals a fit can get wrong without its loss showing it: the one-step
prediction error e_t must rise when the world is not what the model imagined, and V must fall
before a failure. `training` measures both on episodes the fit never trained on and writes this
block; the checker (service/bundle_check.py) and the service (service/runtime.py) read it. A
weak bundle is refused unless the operator allows it, and then every surface says so. A bundle
written before the block existed has no verdict: it is *unknown*, never taken as good.
"""

from __future__ import annotations

import math
from typing import Literal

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
