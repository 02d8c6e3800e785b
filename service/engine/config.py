"""The step engine's settings, checked once at construction, and the memories its estimates use.

Every setting is validated here, so the engine's admission and scheduling never meet a batch
size below one, a deadline that is not positive or a quantile outside [0, 1).
"""

from __future__ import annotations

from dataclasses import dataclass, field

RATE_MEMORY = 0.5
"""Seconds over which the arrival rate is averaged (a few 15 Hz periods)."""

ACTIVE_MEMORY = 1.0
"""An episode that stepped within this many seconds may send another step into a lingering
batch; only such episodes, and none with a step already queued or in flight, are waited for."""


@dataclass(frozen=True)
class EngineConfig:
    max_batch: int = field(default=64, metadata={
        "help": "steps of different episodes answered in one batch at most"})
    """Steps per batch at most: beyond it a batch's latency grows past what it saves."""
    deadline_ms: float = field(default=1000.0 / 15.0, metadata={
        "help": "a step's deadline when its request sets no deadline_ms; steps that would "
                "miss it are refused at once (503 overloaded)"})
    """A step's deadline when its request names none: the 15 Hz control period."""
    slack_ms: float = field(default=3.0, metadata={
        "help": "of each step's deadline, what admission keeps free for what its prediction of the "
                "wait misses"})
    """Kept free of a deadline for what follows the batch: sending the answer, the network."""
    max_queue: int = field(default=4096, metadata={
        "help": "steps admitted and unanswered at most"})
    """Steps admitted and unanswered at most, whatever the prediction says."""
    cost_quantile: float = field(default=0.9, metadata={
        "help": "admission predicts each batch's time at this quantile of the recent batches' "
                "measured / predicted times; 0: at their mean",
        "metavar": "Q"})
    """Admission predicts batch times at this quantile of the recent ones (`CostModel.high`);
    0 predicts their mean."""
    late_target: float = field(default=0.005, metadata={
        "help": "share of admitted steps admission lets be answered late (the margin it "
                "learns); 0: no margin",
        "metavar": "P"})
    """Admission keeps this share of the steps it admits from being answered late
    (`LateGuard`); 0 turns the guard off."""
    late_cap_ms: float = field(default=30.0, metadata={
        "help": "that margin at most"})
    """The guard's margin at most."""
    late_quiet_s: float = field(default=1.0, metadata={
        "help": "after S seconds with no late answer the margin also halves every S seconds; 0: it "
                "falls only per answer in time",
        "metavar": "S"})
    """After this long with no late answer the margin also halves every as long
    (`LateGuard`); 0: it falls only per answer in time."""
    saturation_seconds: float = field(default=2.0, metadata={
        "help": "refusing for this long without a break turns /health/ready false",
        "metavar": "S"})
    """Refusing for this long without a break turns /health/ready false."""
    linger_ms: float = field(default=12.0, metadata={
        "help": "under load, how long a batch may wait for more steps to join it (never past a "
                "deadline)"})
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
        if not self.saturation_seconds > 0:
            raise ValueError(f"saturation_seconds must be > 0, got {self.saturation_seconds}")
