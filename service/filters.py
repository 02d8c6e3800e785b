"""The per-step filter of docs/design.md (The algorithm): observe, ACI, predict, value, decide.

`SafetyFilter.step` is a pure function of the episode's filter state: it returns the decision and a
new state and never mutates its input, so a step that fails half-way (or a request that is
refused later) leaves the episode exactly as it was.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from service.aci import ACIConfig, AdaptiveConformal
from service.bundle import FilterDefaults
from service.latent import LatentModel
from service.pgd import PessimisticValue, PGDConfig
from service.protocol import FILTERS


@dataclass(frozen=True)
class FilterSettings:
    """What a step decides with: the bundle's defaults, optionally overridden by the operator."""

    delta: float
    aci: ACIConfig
    pgd: PGDConfig
    gamma: float = 0.9999
    acofi_aci: ACIConfig | None = None
    """ACoFi's own ACI on its Bellman-residual scores (None: the bundle has no ACoFi cap)."""
    ood_threshold: float | None = None
    ood_penalty: float = 1.0
    start_radius: float | None = None
    """Radius while ACI's quantile is still +inf (an episode's first steps): None is the design's
    q_max. An operator override, for measuring the conservative start."""

    @classmethod
    def from_defaults(
        cls,
        d: FilterDefaults,
        *,
        delta: float | None = None,
        pgd_steps: int | None = None,
        pgd_restarts: int | None = None,
        warm_start: bool | None = None,
        seed: int = 0,
        start_radius: float | None = None,
    ) -> FilterSettings:
        if start_radius is not None and not (math.isfinite(start_radius) and start_radius >= 0):
            raise ValueError(f"start_radius must be a finite number >= 0, got {start_radius!r}")
        acofi = None if d.acofi_q_max is None else d.aci(d.acofi_q_max)
        return cls(
            delta=d.delta if delta is None else delta,
            aci=d.aci(),
            gamma=d.gamma,
            acofi_aci=acofi,
            ood_threshold=d.ood_threshold,
            ood_penalty=d.ood_penalty,
            start_radius=start_radius,
            pgd=PGDConfig(
                steps=d.pgd_steps if pgd_steps is None else pgd_steps,
                restarts=d.pgd_restarts if pgd_restarts is None else pgd_restarts,
                step_scale=d.pgd_step_scale,
                seed=seed,
                warm_start=d.pgd_warm_start if warm_start is None else warm_start,
            ),
        )


@dataclass(frozen=True)
class FilterState:
    """One episode's model state between steps."""

    h: np.ndarray
    s: np.ndarray
    executed: np.ndarray
    """The action taken at the last step (rolls h forward at the next one)."""
    aci: AdaptiveConformal
    warm_offset: np.ndarray | None = None
    imagined: np.ndarray | None = None
    """feat' of the last step: the nominal imagination V was evaluated at."""
    worst: np.ndarray | None = None
    """The point of the ball where PGD found V_bar (pessimistic only): the worst imagination."""
    acofi: AdaptiveConformal | None = None
    """ACoFi: ACI over the critic's Bellman residuals."""
    margin: float | None = None
    """ACoFi: l(z_t) of this step, for the next step's realised backup R_t."""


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


class SafetyFilter:
    def __init__(self, model: LatentModel, settings: FilterSettings) -> None:
        self.model = model
        self.settings = settings
        self.pgd = PessimisticValue(
            model.value_and_grad, model.feat_size, model.perturbed, settings.pgd
        )

    def new_aci(self) -> AdaptiveConformal:
        return AdaptiveConformal(self.settings.aci)

    def available(self) -> tuple[str, ...]:
        """The filters this bundle can run: the baselines need their networks and settings."""
        m, st = self.model, self.settings
        out = ["none", "latentsafe", "pessimistic"]
        if m.has("critic") and m.has("margin") and st.acofi_aci is not None:
            out.append("acofi")
        if m.has("ood") and m.has("unisafe_value") and st.ood_threshold is not None:
            out.append("unisafe")
        return tuple(out)

    def step(
        self,
        state: FilterState | None,
        obs: Mapping[str, np.ndarray],
        nominal: np.ndarray,
        mode: str,
        *,
        anchor: bool,
        executed: np.ndarray | None = None,
    ) -> tuple[Decision, FilterState]:
        """One control step. `anchor` starts from the initial state (t = 0, gap, restart)."""
        if mode not in FILTERS:
            raise ValueError(f"unknown filter {mode!r}")
        if mode in ("acofi", "unisafe") and mode not in self.available():
            raise ValueError(f"filter {mode!r} needs networks this bundle does not have")
        m = self.model
        embed = m.embed(obs)
        aci = state.aci.copy() if state is not None else self.new_aci()
        e: float | None = None
        err: int | None = None
        a_prev: np.ndarray | None = None
        if anchor or state is None:
            h = m.initial()
            s = m.posterior(h, embed)
        else:
            a_prev = state.executed if executed is None else executed
            h, prior = m.dynamics(state.h, state.s, a_prev)
            s = m.posterior(h, embed)
            c = m.compared
            e = float(np.linalg.norm(m.feat(h, s)[c] - m.feat(h, prior)[c]))
            _check_finite(e, "prediction error")
        feat_t = m.feat(h, s)
        h_next, s_pred = m.dynamics(h, s, nominal)
        feat_pred = m.feat(h_next, s_pred)
        _check_finite(feat_pred, "predicted latent")
        if e is not None:
            err = aci.update(e).err
        radius = aci.radius
        if self.settings.start_radius is not None and aci.quantile == math.inf:
            radius = min(radius, self.settings.start_radius)
        warm = state.warm_offset if state is not None else None

        v_bar: float | None = None
        iters = 0
        offset = None
        worst = None
        threshold = self.settings.delta
        acofi_aci: AdaptiveConformal | None = None
        acofi_score: float | None = None
        margin_t: float | None = None
        ood: float | None = None
        if mode == "pessimistic":
            res = self.pgd(feat_pred, radius, warm_offset=warm)
            v, v_bar, iters, offset = res.value, res.pessimistic, res.iterations, res.offset
            worst = res.worst
            _check_finite(v_bar, "pessimistic value")
            intervene = v_bar <= self.settings.delta
        elif mode == "acofi":
            acofi_aci, acofi_score, margin_t, threshold, v = self._acofi(
                state, anchor, a_prev, feat_t, nominal)
            intervene = v <= threshold
        elif mode == "unisafe":
            ood = m.ood(h, s, nominal)
            _check_finite(ood, "ensemble divergence")
            assert self.settings.ood_threshold is not None
            v = (m.unisafe_value(feat_pred) if ood <= self.settings.ood_threshold
                 else -self.settings.ood_penalty)
            intervene = v <= self.settings.delta
        else:
            v = self.pgd.value(feat_pred)
            intervene = mode == "latentsafe" and v <= self.settings.delta
        _check_finite(v, "value")
        if intervene:
            action = m.policy(feat_t)
            _check_finite(action, "safety action")
        else:
            action = nominal.astype(np.float32)
        shown = acofi_aci if acofi_aci is not None else aci
        decision = Decision(
            action=action,
            intervened=bool(intervene),
            prediction_error=e,
            err=err,
            alpha=shown.alpha,
            quantile=shown.quantile,
            radius=shown.radius if acofi_aci is not None else radius,
            value=v,
            pessimistic_value=v_bar,
            threshold=threshold,
            filter=mode,
            pgd_iterations=iters,
            acofi_score=acofi_score,
            ood_score=ood,
        )
        new_state = FilterState(h=h, s=s, executed=action, aci=aci, warm_offset=offset,
                                imagined=feat_pred, worst=worst, acofi=acofi_aci,
                                margin=margin_t)
        return decision, new_state

    def _acofi(
        self, state: FilterState | None, anchor: bool, a_prev: np.ndarray | None,
        feat_t: np.ndarray, nominal: np.ndarray,
    ) -> tuple[AdaptiveConformal, float | None, float, float, float]:
        """ACoFi: ACI on s_t = max(Q(z_{t-1}, a_{t-1}) - R_{t-1}, 0) with the realised backup
        R_{t-1} = (1 - gamma) l(z_{t-1}) + gamma min(l(z_{t-1}), V(z_t)); the threshold on
        Q(z_t, a_nom) is q_t + gamma delta + (1 - gamma) l(z_t), q_t capped at acofi_q_max.

        Returns the new ACI state, the score, l(z_t), the threshold and Q(z_t, a_nom)."""
        m, st = self.model, self.settings
        assert st.acofi_aci is not None
        g = st.gamma
        prev = None if anchor or state is None else state
        aci = (prev.acofi.copy() if prev is not None and prev.acofi is not None
               else AdaptiveConformal(st.acofi_aci))
        score = None
        if prev is not None and prev.margin is not None and a_prev is not None:
            q_prev = m.critic(m.feat(prev.h, prev.s), a_prev)
            realised = (1 - g) * prev.margin + g * min(prev.margin, self.pgd.value(feat_t))
            score = max(q_prev - realised, 0.0)
            _check_finite(score, "ACoFi score")
            aci.update(score)
        margin_t = m.margin(feat_t)
        threshold = aci.radius + g * st.delta + (1 - g) * margin_t
        q_nom = m.critic(feat_t, nominal)
        _check_finite(q_nom, "critic")
        return aci, score, margin_t, threshold, q_nom


def _check_finite(x: float | np.ndarray, what: str) -> None:
    if not np.all(np.isfinite(x)):
        raise NonFiniteOutputError(f"the bundle produced a non-finite {what}")
