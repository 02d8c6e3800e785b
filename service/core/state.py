"""The filter's values: an episode's state between steps, a step's input and its decision, and
what a batch's shared first half computed for every row.

All of them are built anew each step and never mutated once handed on (`SafetyFilter.step_batch`
returns new states and leaves its inputs as they were), so a step that fails half-way, or a
request refused later, leaves its episode exactly as it was.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from service.core.aci import AdaptiveConformal


@dataclass(frozen=True)
class FilterState:
    """One episode's model state between steps."""

    h: np.ndarray
    s: np.ndarray
    """The posterior at the step of the last observation assimilated (with no declared delay:
    the last step's)."""
    executed: np.ndarray
    """The action taken at the last step (rolls h forward at the next one)."""
    aci: AdaptiveConformal
    warm_offset: np.ndarray | None = None
    imagined: np.ndarray | None = None
    """feat' of the last step: the nominal imagination V was evaluated at."""
    imagined_action: np.ndarray | None = None
    """The action `imagined` was rolled with, when it was rolled from (h, s) itself (no pending
    actions): the next step's prior is then `imagined` whenever that action is the one executed."""
    worst: np.ndarray | None = None
    """The point of the ball where PGD found V_bar (pessimistic only): the worst imagination."""
    acofi: AdaptiveConformal | None = None
    """ACoFi: ACI over the critic's Bellman residuals."""
    margin: float | None = None
    """ACoFi: l(z_t) of this step, for the next step's realised backup R_t."""
    pending: np.ndarray | None = None
    """[n, A] the actions executed between the posterior (h, s) and `executed`, oldest first
    (None: none; so h, s are the last step's). At most `max_obs_age` rows."""
    belief: np.ndarray | None = None
    """feat_t of the last step when it was rolled forward past (h, s) (a declared delay); None:
    feat(h, s)."""
    past: tuple[tuple[np.ndarray, np.ndarray, np.ndarray], ...] = ()
    """k-step error only: the posteriors before (h, s), newest last, each as (h, s, the actions
    executed from its step to the next posterior's), at most k - 1 of them: the k-step prior
    rolls from the one exactly k steps before the new observation."""


@dataclass(frozen=True)
class Decision:
    action: np.ndarray
    intervened: bool
    prediction_error: float | None
    err: int | None
    alpha: float
    quantile: float
    radius: float
    value: float
    pessimistic_value: float | None
    threshold: float
    filter: str
    pgd_iterations: int
    acofi_score: float | None = None
    ood_score: float | None = None

    def diagnostics(self) -> dict[str, object]:
        return {
            "prediction_error": self.prediction_error,
            "alpha": self.alpha,
            "quantile": self.quantile if math.isfinite(self.quantile) else None,
            "radius": self.radius,
            "value": self.value,
            "pessimistic_value": self.pessimistic_value,
            "threshold": self.threshold,
            "filter": self.filter,
            "pgd_iterations": self.pgd_iterations,
            "acofi_score": self.acofi_score,
            "ood_score": self.ood_score,
        }


class NonFiniteOutputError(RuntimeError):
    """A network produced NaN or inf: the step is refused rather than acted on."""


@dataclass(frozen=True)
class StepInput:
    """One episode's step as the filter takes it (already validated against the manifest)."""

    state: FilterState | None
    observation: Mapping[str, np.ndarray]
    nominal: np.ndarray
    mode: str
    anchor: bool
    """Start from the initial state (t = 0, a gap, a restart)."""
    executed: np.ndarray | None = None
    """What the robot really did at t - 1 (default: what this service returned)."""
    age: int = 0
    """How many steps old the observation is (the request's `obs_age`; ignored at an anchor)."""


@dataclass
class Observed:
    """The shared first half for a batch of B steps: belief, error, ACI, nominal prediction."""

    inputs: Sequence[StepInput]
    h: np.ndarray
    s: np.ndarray
    feat_t: np.ndarray
    """[B, F] the current belief's features (the safety policy acts on these): the posterior,
    rolled forward through the actions executed since its observation when that is stale."""
    h_pred: np.ndarray
    s_pred: np.ndarray
    feat_pred: np.ndarray
    """[B, F] feat' = the prior one step ahead under the nominal action."""
    nominal: np.ndarray
    errors: list[float | None]
    errs: list[int | None]
    aci: list[AdaptiveConformal]
    radius: np.ndarray
    """[B] the radius each row decides with (ACI's, or the start radius while q is infinite)."""
    a_prev: list[np.ndarray | None]
    post_h: np.ndarray | None = None
    post_s: np.ndarray | None = None
    """[B, ...] the posterior at the observed step, kept as the episode's state (None: h, s)."""
    pending: list[np.ndarray | None] = field(default_factory=list)
    """Per row, the executed actions between the posterior and the current step."""
    rolled: np.ndarray | None = None
    """[B] bool, rows whose belief was rolled forward past their posterior."""
    failed: dict[int, str] = field(default_factory=dict)
    """Rows whose networks produced non-finite numbers, and what was non-finite."""
    past: list[tuple[tuple[np.ndarray, np.ndarray, np.ndarray], ...]] = field(
        default_factory=list)
    """Per row, the episode's next `FilterState.past` (k-step error only; else empty)."""


@dataclass
class Verdict:
    """What a filter unit decided for one row."""

    value: float
    intervene: bool
    threshold: float
    pessimistic: float | None = None
    iterations: int = 0
    offset: np.ndarray | None = None
    worst: np.ndarray | None = None
    acofi: AdaptiveConformal | None = None
    acofi_score: float | None = None
    margin: float | None = None
    ood: float | None = None


def finite_rows(obs: Observed, rows: np.ndarray, x: np.ndarray, what: str) -> np.ndarray:
    """Mask of rows whose x is finite; the others are marked failed."""
    ok = np.isfinite(x.reshape(len(rows), -1)).all(axis=1)
    for i in rows[~ok]:
        obs.failed.setdefault(int(i), what)
    return ok
