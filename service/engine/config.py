"""The step engine's settings, checked once at construction, and the memories its estimates use.

Every setting is validated here, so the engine's admission and scheduling never meet a batch
size below one, a deadline that is not positive or a quantile outside [0, 1).
"""

from __future__ import annotations

from dataclasses import dataclass

RATE_MEMORY = 0.5
"""Seconds over which the arrival rate is averaged (a few 15 Hz periods)."""

ACTIVE_MEMORY = 1.0
"""An episode that stepped within this many seconds may send another step into a lingering
batch; only such episodes, and none with a step already queued or in flight, are waited for."""


@dataclass(frozen=True)
class EngineConfig:
    max_batch: int = 64
    """Steps per batch at most: beyond it a batch's latency grows past what it saves."""
    deadline_ms: float = 1000.0 / 15.0
    """A step's deadline when its request names none: the 15 Hz control period."""
    slack_ms: float = 3.0
    """Kept free of a deadline for what follows the batch: sending the answer, the network."""
    max_queue: int = 4096
    """Steps admitted and unanswered at most, whatever the prediction says."""
    cost_quantile: float = 0.9
    """Admission predicts batch times at this quantile of the recent ones (`CostModel.high`);
    0 predicts their mean."""
    late_target: float = 0.005
    """Admission keeps this share of the steps it admits from being answered late
    (`LateGuard`); 0 turns the guard off."""
    late_cap_ms: float = 30.0
    """The guard's margin at most."""
    late_quiet_s: float = 1.0
    """After this long with no late answer the margin also halves every as long
    (`LateGuard`); 0: it falls only per answer in time."""
    saturation_seconds: float = 2.0
    """Refusing for this long without a break turns /health/ready false."""
    linger_ms: float = 12.0
    """Under load, how long the first step of a batch may wait for others to join it. A batch
    has a fixed cost (the network calls, the Python around them) whatever its size, so batches
    taken as soon as anything is pending (a couple of steps at a time under a fleet's load)
    spent most of a core on that cost. The wait is taken only while the arrival rate says
    another step will come within it, never past a step's deadline, and never by a lone robot
    (15 Hz x 12 ms = 0.18 expected arrivals): an idle engine starts at once."""

    def __post_init__(self) -> None:
        if self.max_batch < 1:
            raise ValueError(f"max_batch must be >= 1, got {self.max_batch}")
        if not self.deadline_ms > 0:
            raise ValueError(f"deadline_ms must be > 0, got {self.deadline_ms}")
        if self.slack_ms < 0:
            raise ValueError(f"slack_ms must be >= 0, got {self.slack_ms}")
        if self.linger_ms < 0:
            raise ValueError(f"linger_ms must be >= 0, got {self.linger_ms}")
        if not 0 <= self.cost_quantile < 1:
            raise ValueError(f"cost_quantile must be in [0, 1), got {self.cost_quantile}")
        if self.max_queue < 1:
            raise ValueError(f"max_queue must be >= 1, got {self.max_queue}")
        if not 0 <= self.late_target < 1:
            raise ValueError(f"late_target must be in [0, 1), got {self.late_target}")
        if not self.late_cap_ms >= 0:
            raise ValueError(f"late_cap_ms must be >= 0, got {self.late_cap_ms}")
        if not self.late_quiet_s >= 0:
            raise ValueError(f"late_quiet_s must be >= 0, got {self.late_quiet_s}")
