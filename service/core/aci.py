"""Adaptive Conformal Inference (Gibbs and Candes, 2021) for the filter's pessimism radius.

The filter inflates a learned safety value by a radius ``r_t``. A fixed calibrated radius loses its
guarantee as soon as the world drifts away from the calibration data, so the radius is instead
driven online by ACI: after every observed nonconformity score ``e_t`` the working level
``alpha_t`` moves by ``lam * (alpha - err_t)``. Whatever the score sequence (even adversarial),

    |mean(err_1..T) - alpha| <= (max(alpha, 1 - alpha) + lam) / (T * lam),

which holds only because ``alpha_t`` is never clipped and ``err_t`` is judged against the
*uncapped* quantile (``+inf`` when ``alpha_t <= 0``, ``-inf`` when ``alpha_t >= 1``). The cap
``q_max`` only limits the radius handed to the filter; it never feeds back into ``err_t``.
"""

from __future__ import annotations

import bisect
import math
from array import array
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any, TypeGuard

__all__ = [
    "ACIConfig",
    "ACIUpdate",
    "AdaptiveConformal",
    "conformal_quantile",
    "coverage_bound",
]

STATE_VERSION = 1


def _is_real(x: object) -> TypeGuard[float]:
    """Plain numbers only: a bool or a string slipping into a config is a bug, not a number."""
    return isinstance(x, int | float) and not isinstance(x, bool)


@dataclass(frozen=True)
class ACIConfig:
    """Target miscoverage, ACI step size, optional score window, and the radius cap."""

    alpha: float = 0.2
    lam: float = 0.05
    window: int | None = None
    q_max: float = math.inf

    def __post_init__(self) -> None:
        """Reject bad settings up front: a bad alpha or lam silently voids the coverage bound."""
        if not _is_real(self.alpha) or not 0.0 < self.alpha < 1.0:
            raise ValueError(f"alpha must be a float in (0, 1), got {self.alpha!r}")
        if not _is_real(self.lam) or not 0.0 < self.lam < math.inf:
            raise ValueError(f"lam must be a finite float > 0, got {self.lam!r}")
        if self.window is not None and (
            not isinstance(self.window, int) or isinstance(self.window, bool) or self.window < 1
        ):
            raise ValueError(f"window must be None or an int >= 1, got {self.window!r}")
        if not _is_real(self.q_max) or math.isnan(self.q_max) or self.q_max < 0.0:
            raise ValueError(f"q_max must be a float >= 0 (inf allowed), got {self.q_max!r}")
        # Store floats so arithmetic and snapshots do not depend on how the caller spelled them.
        object.__setattr__(self, "alpha", float(self.alpha))
        object.__setattr__(self, "lam", float(self.lam))
        object.__setattr__(self, "q_max", float(self.q_max))


@dataclass(frozen=True)
class ACIUpdate:
    """What one score did: its error and the state the *next* score will be judged against."""

    err: int
    alpha: float
    quantile: float
    radius: float


def _order_statistic(sorted_scores: Sequence[float], alpha: float) -> float:
    """The k-th smallest with k = ceil((n+1)(1-alpha)); +-inf outside 1..n keeps ACI unclipped."""
    n = len(sorted_scores)
    k = math.ceil((n + 1) * (1.0 - alpha))
    if k > n:
        return math.inf
    if k <= 0:
        return -math.inf
    return sorted_scores[k - 1]


def conformal_quantile(scores: Sequence[float], alpha: float) -> float:
    """Split-conformal order statistic, shared by online ACI and offline calibration.

    Empty scores give ``+inf``: with no evidence there is no finite bound. Scores may contain
    ``+inf`` (a trajectory quantile can be infinite) but not NaN, which has no order.
    """
    if not _is_real(alpha) or not math.isfinite(alpha):
        raise ValueError(f"alpha must be a finite float, got {alpha!r}")
    values = [float(s) for s in scores]
    if any(math.isnan(s) for s in values):
        raise ValueError("scores must not contain NaN")
    if not values:
        return math.inf
    return _order_statistic(sorted(values), alpha)


def coverage_bound(alpha: float, lam: float, steps: int) -> float:
    """Gibbs-Candes bound on |mean(err_1..T) - alpha| after T steps, for monitoring and tests."""
    if not _is_real(alpha) or not 0.0 < alpha < 1.0:
        raise ValueError(f"alpha must be a float in (0, 1), got {alpha!r}")
    if not _is_real(lam) or not 0.0 < lam < math.inf:
        raise ValueError(f"lam must be a finite float > 0, got {lam!r}")
    if not isinstance(steps, int) or isinstance(steps, bool) or steps < 1:
        raise ValueError(f"steps must be an int >= 1, got {steps!r}")
    return (max(alpha, 1.0 - alpha) + lam) / (steps * lam)


def episode_radii(scores: Sequence[float], config: ACIConfig) -> list[float]:
    """The radius the filter holds at each step of one episode, replayed offline: step 0 is the
    anchor (no score, radius q_max), step t > 0 updates ACI with scores[t] first. The first
    score is never read."""
    aci = AdaptiveConformal(config)
    out = []
    for t, score in enumerate(scores):
        if t > 0:
            aci.update(float(score))
        out.append(aci.radius)
    return out


def _encode(x: float) -> float | str:
    """Strict JSON has no infinities, so +-inf travel as the strings "inf" / "-inf"."""
    if x == math.inf:
        return "inf"
    if x == -math.inf:
        return "-inf"
    return x


def _decode(x: object, field: str) -> float:
    """Inverse of `_encode`; anything else is a corrupt snapshot, named by its field."""
    if x == "inf":
        return math.inf
    if x == "-inf":
        return -math.inf
    if not _is_real(x) or not math.isfinite(float(x)):
        raise ValueError(f"{field}: expected a finite number, 'inf' or '-inf', got {x!r}")
    return float(x)


def _check_score(score: object) -> float:
    """Scores are distances/violations: NaN, inf or negative means an upstream bug, so refuse."""
    if not _is_real(score):
        raise ValueError(f"score must be a real number, got {score!r}")
    value = float(score)
    if not math.isfinite(value) or value < 0.0:
        raise ValueError(f"score must be finite and >= 0, got {score!r}")
    return value


class AdaptiveConformal:
    """Online ACI state for one episode: working alpha, kept scores, and the error tally."""

    def __init__(self, config: ACIConfig) -> None:
        """Start as the paper does: alpha_1 = alpha and q_1 = +inf, so the first err is 0."""
        if not isinstance(config, ACIConfig):
            raise TypeError(f"config must be an ACIConfig, got {type(config).__name__}")
        self._config = config
        self._alpha = config.alpha
        self._quantile = math.inf
        self._steps = 0
        self._errors = 0
        # Arrival order (for window eviction and snapshots) and a sorted copy (for the quantile),
        # as float64 arrays, which hold no Python objects for the garbage collector to walk: a
        # deque and a list of a window of floats per episode (copied every step) were most of
        # what each young-generation collection walked, a pause of every thread.
        self._arrivals = array("d")
        self._sorted = array("d")

    @property
    def config(self) -> ACIConfig:
        """The immutable settings this state was built with."""
        return self._config

    @property
    def alpha(self) -> float:
        """Current alpha_t: the level the quantile in force was computed at (may leave [0, 1])."""
        return self._alpha

    @property
    def quantile(self) -> float:
        """Current uncapped q_t, the threshold the next score's err is judged against."""
        return self._quantile

    @property
    def radius(self) -> float:
        """Radius for the filter: q_t clamped to [0, q_max]; -inf means no inflation at all."""
        return max(0.0, min(self._quantile, self._config.q_max))

    @property
    def steps(self) -> int:
        """Number of updates T so far."""
        return self._steps

    @property
    def errors(self) -> int:
        """Sum of err_1..T."""
        return self._errors

    @property
    def miscoverage(self) -> float | None:
        """Empirical mean(err_1..T), the quantity the coverage bound is about; None before T=1."""
        if self._steps == 0:
            return None
        return self._errors / self._steps

    @property
    def scores(self) -> tuple[float, ...]:
        """The kept scores in arrival order (the last `window` of them if a window is set)."""
        return tuple(self._arrivals.tolist())

    def update(self, score: float) -> ACIUpdate:
        """Score e_t against q_t, step alpha, then recompute q_{t+1} from the kept scores."""
        value = _check_score(score)
        cfg = self._config
        err = 1 if value > self._quantile else 0
        self._alpha = self._alpha + cfg.lam * (cfg.alpha - err)
        self._arrivals.append(value)
        bisect.insort(self._sorted, value)
        if cfg.window is not None and len(self._arrivals) > cfg.window:
            old = self._arrivals.pop(0)
            # Equal floats are interchangeable in the sorted list, so any matching index will do.
            del self._sorted[bisect.bisect_left(self._sorted, old)]
        self._quantile = _order_statistic(self._sorted, self._alpha)
        self._steps += 1
        self._errors += err
        return ACIUpdate(err=err, alpha=self._alpha, quantile=self._quantile, radius=self.radius)

    def copy(self) -> AdaptiveConformal:
        """An independent copy (the filter updates a copy and commits it only on success).

        Copies the two score arrays directly (a memcpy each): ``copy.deepcopy`` walked every
        float, a cost that grew with the episode's length.
        """
        new = AdaptiveConformal.__new__(AdaptiveConformal)
        new.__dict__.update(self.__dict__)
        new._arrivals = self._arrivals[:]
        new._sorted = self._sorted[:]
        return new

    def to_dict(self) -> dict[str, Any]:
        """Strict-JSON snapshot (floats exact via repr, +-inf as strings) for audit and restore."""
        cfg = self._config
        return {
            "version": STATE_VERSION,
            "config": {
                "alpha": cfg.alpha,
                "lam": cfg.lam,
                "window": cfg.window,
                "q_max": _encode(cfg.q_max),
            },
            "alpha": _encode(self._alpha),
            "quantile": _encode(self._quantile),
            "steps": self._steps,
            "errors": self._errors,
            "scores": self._arrivals.tolist(),
        }

    @classmethod
    def from_dict(cls, d: Mapping[str, Any]) -> AdaptiveConformal:
        """Restore a snapshot exactly, refusing any that could not have come from `update`."""
        if not isinstance(d, Mapping):
            raise ValueError(f"state must be a mapping, got {type(d).__name__}")
        expected = {"version", "config", "alpha", "quantile", "steps", "errors", "scores"}
        if set(d) != expected:
            raise ValueError(f"state keys must be {sorted(expected)}, got {sorted(d)}")
        if d["version"] != STATE_VERSION:
            raise ValueError(f"version: unsupported state version {d['version']!r}")
        raw_cfg = d["config"]
        if not isinstance(raw_cfg, Mapping) or set(raw_cfg) != {"alpha", "lam", "window", "q_max"}:
            raise ValueError(f"config: expected alpha, lam, window, q_max, got {raw_cfg!r}")
        config = ACIConfig(
            alpha=raw_cfg["alpha"],
            lam=raw_cfg["lam"],
            window=raw_cfg["window"],
            q_max=_decode(raw_cfg["q_max"], "config.q_max"),
        )
        alpha = _decode(d["alpha"], "alpha")
        if not math.isfinite(alpha):
            raise ValueError(f"alpha: must be finite, got {d['alpha']!r}")
        quantile = _decode(d["quantile"], "quantile")
        steps, errors = d["steps"], d["errors"]
        for name, v in (("steps", steps), ("errors", errors)):
            if not isinstance(v, int) or isinstance(v, bool) or v < 0:
                raise ValueError(f"{name}: must be an int >= 0, got {v!r}")
        if errors > steps:
            raise ValueError(f"errors: {errors} exceeds steps {steps}")
        raw_scores = d["scores"]
        if not isinstance(raw_scores, list):
            raise ValueError(f"scores: must be a list, got {type(raw_scores).__name__}")
        scores = [_check_score(s) for s in raw_scores]
        kept = steps if config.window is None else min(steps, config.window)
        if len(scores) != kept:
            raise ValueError(f"scores: expected {kept} kept scores after {steps} steps")
        if steps == 0 and alpha != config.alpha:
            raise ValueError("alpha: must equal config.alpha before any update")
        if quantile != conformal_quantile(scores, alpha):
            raise ValueError("quantile: does not match the kept scores at this alpha")
        obj = cls(config)
        obj._alpha = alpha
        obj._quantile = quantile
        obj._steps = steps
        obj._errors = errors
        obj._arrivals = array("d", scores)
        obj._sorted = array("d", sorted(scores))
        return obj
