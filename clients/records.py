"""What a driven episode leaves behind: the simulator's step, the answered-step records, the
episode and run results, and their terminal tables and JSON.

Plain data, numpy and the transport's latency summary only, so that plots, replays and tables read
records without importing the loop that makes them.
"""

from __future__ import annotations

import json
import math
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from clients.transport.base import latency_summary

OUTCOMES: tuple[str, ...] = ("success", "failure", "incompletion")


@dataclass
class EnvStep:
    """What the simulator says after a reset or a step (privileged parts included)."""

    obs: dict[str, np.ndarray]
    state: np.ndarray
    outcome: str | None
    margin: float
    in_zone: bool



@dataclass
class StepRecord:
    """One answered step, kept in memory for plots (the image is not kept)."""

    t: int
    state: list[float]
    next_state: list[float]
    nominal: list[float]
    action: list[float]
    intervened: bool
    source: str
    diagnostics: dict[str, Any]
    in_zone: bool
    margin: float
    latency_ms: float
    """The service's own time for the step (NaN on a missed deadline)."""
    rtt_ms: float = math.nan
    """The client's round trip (NaN on a missed deadline)."""
    missed: bool = False
    """The answer missed its deadline: `action` is the client's fallback."""


@dataclass
class EpisodeResult:
    seed: int
    episode_id: str
    outcome: str
    steps: int
    interventions: int
    first_intervention: int | None
    min_margin: float
    start: list[float]
    records: list[StepRecord]
    summary: dict[str, Any] = field(default_factory=dict)
    """The service's POST /episodes/{id}/end answer."""
    deadline_misses: int = 0

    def to_json(self) -> dict[str, Any]:
        return {
            "seed": self.seed,
            "episode_id": self.episode_id,
            "outcome": self.outcome,
            "steps": self.steps,
            "interventions": self.interventions,
            "first_intervention": self.first_intervention,
            "min_margin": self.min_margin,
            "start": self.start,
            "miscoverage": self.summary.get("miscoverage"),
            "deadline_misses": self.deadline_misses,
        }



@dataclass
class RunResult:
    """Every episode of one filter under one condition."""

    env: str
    filter: str
    condition: str
    seed: int
    slip: dict[str, Any]
    bundle: dict[str, Any]
    episodes: list[EpisodeResult]
    max_steps: int | None = None
    transport: str = "http"
    loop: dict[str, Any] = field(default_factory=dict)
    """The control loop's statistics (RateLoop.stats.to_json())."""

    def counts(self) -> dict[str, int]:
        return {o: sum(e.outcome == o for e in self.episodes) for o in OUTCOMES}

    def first_interventions(self) -> list[int]:
        return [e.first_intervention for e in self.episodes if e.first_intervention is not None]

    def mean_steps(self) -> float:
        return float(np.mean([e.steps for e in self.episodes])) if self.episodes else math.nan

    def mean_interventions(self) -> float:
        return (float(np.mean([e.interventions for e in self.episodes]))
                if self.episodes else math.nan)

    def to_json(self) -> dict[str, Any]:
        return {
            "env": self.env,
            "filter": self.filter,
            "condition": self.condition,
            "episodes": len(self.episodes),
            **self.counts(),
            "steps": sum(e.steps for e in self.episodes),
            "interventions": sum(e.interventions for e in self.episodes),
            "slip": self.slip,
            "seed": self.seed,
            "max_steps": self.max_steps,
            "bundle": self.bundle,
            "transport": self.transport,
            "rate_hz": self.loop.get("rate_hz"),
            "deadline_misses": self.loop.get("deadline_misses", 0),
            "latency_ms": self.loop.get("latency_ms", latency_summary([])),
            "loop": self.loop,
            "per_episode": [e.to_json() for e in self.episodes],
        }

    def plot_episode(self) -> EpisodeResult | None:
        """The first episode with an intervention, else the first: the one worth a picture."""
        return next((e for e in self.episodes if e.interventions), None) or (
            self.episodes[0] if self.episodes else None)



def format_loop(results: Sequence[RunResult]) -> str:
    """One line per run: the transport, the rate, missed deadlines and round-trip latency."""
    lines = []
    for r in results:
        lp = r.loop
        lat = lp.get("latency_ms") or {}
        rate = f"{lp['rate_hz']:g} Hz" if lp.get("rate_hz") else "no rate limit"
        cells = ", ".join(f"{k} {v:.2f}" for k, v in lat.items() if v is not None)
        lines.append(f"{r.filter} {r.condition}: {r.transport}, {rate}, "
                     f"{lp.get('deadline_misses', 0)}/{lp.get('steps', 0)} deadlines missed; "
                     f"round trip ms {cells or '-'}")
    return "\n".join(lines)



def _first_stats(xs: list[int], n: int) -> str:
    if not xs:
        return f"0/{n}"
    return f"{len(xs)}/{n}, mean {np.mean(xs):.1f}, {min(xs)}-{max(xs)}"


def format_table(results: Sequence[RunResult]) -> str:
    """A fixed-width table for the terminal: one row per (filter, condition)."""
    head = (f"{'filter':<12} {'zone':<9} {'episodes':>8} {'success':>8} {'failure':>8} "
            f"{'incompl.':>8} {'steps':>7} {'interv.':>8}  first intervention (n, mean t, range)")
    lines = [head, "-" * len(head)]
    for r in results:
        c = r.counts()
        n = len(r.episodes)
        lines.append(
            f"{r.filter:<12} {r.condition:<9} {n:>8} {c['success']:>8} {c['failure']:>8} "
            f"{c['incompletion']:>8} {r.mean_steps():>7.1f} {r.mean_interventions():>8.2f}  "
            f"{_first_stats(r.first_interventions(), n)}")
    return "\n".join(lines)



def write_json(path: Path, data: Any) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(data, indent=2, allow_nan=False) + "\n")
