"""What a step decides with: the bundle's filter defaults, with the operator's overrides.

`FilterSettings.from_defaults` is the one place where a bundle's `filter` block
(service/bundle/manifest.py) becomes the filter's settings, ACI's configuration included
(`aci_config`): the bundle contract stays free of the algorithm's types, and a setting the
operator overrides is checked here, before any step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from service.bundle.manifest import FilterDefaults
from service.core.aci import ACIConfig
from service.core.pgd import PGDConfig
from service.wire.schema import MAX_OBS_AGE

MAX_ERROR_STEPS = 16
"""The longest k-step error a service computes (each step keeps k posteriors)."""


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
    q_max. An operator override, for measuring the conservative start (docs/results/franka.md)."""
    max_obs_age: int = MAX_OBS_AGE
    """The oldest observation a step may declare (`obs_age`): it bounds the actions an episode
    keeps to roll its belief forward."""
    error_steps: int = 1
    """k of the prediction error ACI is fed: 1 is the paper's one-step e_t; k >= 2 compares the
    posterior with the prior rolled k steps open loop from the posterior k steps back, which
    accumulates the lag of an undeclared delay (docs/design.md, "An undeclared delay"). ACI's
    cap is then the bundle's `k_step_q_max[k]`, and the start radius (while ACI's quantile is
    infinite) the one-step q_max unless `start_radius` says otherwise."""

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
        max_window: int | None = None,
        max_obs_age: int | None = None,
        error_steps: int = 1,
    ) -> FilterSettings:
        """`max_window` bounds ACI's score window (a bundle's `window: null` keeps every score):
        the service's state and step cost then stay flat in the episode's length. `error_steps`
        k >= 2 needs the bundle's calibrated `k_step_q_max[k]`."""
        if not 1 <= error_steps <= MAX_ERROR_STEPS:
            raise ValueError(f"error_steps must be in [1, {MAX_ERROR_STEPS}], got {error_steps!r}")
        q_max = d.q_max
        if error_steps > 1:
            if error_steps not in d.k_step_q_max:
                have = ", ".join(str(k) for k in sorted(d.k_step_q_max)) or "none"
                raise ValueError(
                    f"the bundle has no q_max calibrated for a {error_steps}-step error "
                    f"(filter.k_step_q_max has: {have}); calibrate one with python -m "
                    f"training.calibrate_score --bundle DIR --k {error_steps} --data CALIB...")
            q_max = d.k_step_q_max[error_steps]
            if start_radius is None:
                # before ACI's quantile is finite the ball surrounds the one-step prediction
                # with nothing observed yet: the one-step cap, not k steps of drift (at the
                # k-step cap the filter alarmed on every recorded episode, docs/results)
                start_radius = d.q_max
        if start_radius is not None and not (math.isfinite(start_radius) and start_radius >= 0):
            raise ValueError(f"start_radius must be a finite number >= 0, got {start_radius!r}")
        if max_window is not None and max_window < 1:
            raise ValueError(f"max_window must be >= 1, got {max_window!r}")
        if max_obs_age is not None and not 0 <= max_obs_age <= MAX_OBS_AGE:
            raise ValueError(f"max_obs_age must be in [0, {MAX_OBS_AGE}], got {max_obs_age!r}")
        acofi = (None if d.acofi_q_max is None
                 else _bounded(aci_config(d, d.acofi_q_max), max_window))
        return cls(
            delta=d.delta if delta is None else delta,
            aci=_bounded(aci_config(d, q_max), max_window),
            error_steps=error_steps,
            gamma=d.gamma,
            acofi_aci=acofi,
            ood_threshold=d.ood_threshold,
            ood_penalty=d.ood_penalty,
            start_radius=start_radius,
            max_obs_age=MAX_OBS_AGE if max_obs_age is None else max_obs_age,
            pgd=PGDConfig(
                steps=d.pgd_steps if pgd_steps is None else pgd_steps,
                restarts=d.pgd_restarts if pgd_restarts is None else pgd_restarts,
                step_scale=d.pgd_step_scale,
                seed=seed,
                warm_start=d.pgd_warm_start if warm_start is None else warm_start,
            ),
        )


def _bounded(c: ACIConfig, max_window: int | None) -> ACIConfig:
    if max_window is None or (c.window is not None and c.window <= max_window):
        return c
    return ACIConfig(alpha=c.alpha, lam=c.lam, window=max_window, q_max=c.q_max)


def aci_config(d: FilterDefaults, q_max: float | None = None) -> ACIConfig:
    """ACI as the bundle sets it, capped at the filter's q_max or another cap (ACoFi's)."""
    return ACIConfig(alpha=d.aci_alpha, lam=d.aci_lambda, window=d.window,
                     q_max=d.q_max if q_max is None else q_max)
