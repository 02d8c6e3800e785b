"""What a step decides with: the bundle's filter defaults, with the operator's overrides.

`FilterSettings.from_defaults` is the one place where a bundle's `filter` block
(service/bundle/manifest.py) becomes the filter's settings, ACI's configuration included
(`aci_config`): the bundle contract stays free of the algorithm's types, and a setting the
operator overrides is checked here, before any step.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from service.bundle.manifest import FilterDefaults
from service.core.aci import ACIConfig
from service.core.pgd import PGDConfig
from service.wire.schema import FILTERS, MAX_OBS_AGE

MAX_ERROR_STEPS = 16
"""The longest k-step error a service computes (each step keeps k posteriors)."""

DEFAULT_ACI_WINDOW = 1024
"""Scores ACI keeps per episode when the bundle keeps all (`window: null`). Any window keeps the
coverage bound (it holds for any sequence of quantiles); 1,024 is 68 s at 15 Hz, longer than every
recorded and simulated episode of the shipped bundles (at most a few hundred steps), so their
decisions are those of the unbounded window, while a robot stepping for hours costs a fixed
~40 KB and a fixed step time."""


@dataclass(frozen=True)
class FilterOverrides:
    """The operator's overrides of the bundle's filter block (None: the bundle's), checked here
    once: the `[filter]` section of the service's settings (service/fronts/settings.py)."""

    default: str | None = field(default=None, metadata={
        "flag": "filter", "choices": FILTERS,
        "help": "default filter for new episodes (default: the bundle's)"})
    delta: float | None = field(default=None, metadata={
        "help": "override the bundle's safety threshold"})
    pgd_steps: int | None = field(default=None, metadata={"help": "PGD steps (default: the "
                                                                  "bundle's)"})
    pgd_restarts: int | None = field(default=None, metadata={
        "help": "PGD restarts (default: the bundle's)"})
    warm_start: bool | None = field(default=None, metadata={
        "help": "start one PGD restart at the previous step's worst-case offset (default: the "
                "bundle's)"})
    seed: int = field(default=0, metadata={"help": "seed of the PGD random starts"})
    start_radius: float | None = field(default=None, metadata={
        "metavar": "R", "help": "radius while ACI has no finite quantile yet (an episode's first "
                                "steps; default: the bundle's q_max, as docs/design.md says)"})
    aci_window: int | None = field(default=DEFAULT_ACI_WINDOW, metadata={
        "help": "scores ACI keeps per episode at most, whatever the bundle says (bounds memory "
                "and step time)"})
    max_obs_age: int = field(default=MAX_OBS_AGE, metadata={
        "metavar": "STEPS", "help": "the oldest observation a step may declare with obs_age (the "
                                    f"belief is rolled forward; at most {MAX_OBS_AGE})"})
    error_steps: int = field(default=1, metadata={
        "metavar": "K", "help": "prediction error fed to ACI: 1 is the one-step e_t; K >= 2 the "
                                "K-step error, which sees an undeclared delay (needs the bundle's "
                                "filter.k_step_q_max[K])"})

    def __post_init__(self) -> None:
        if self.default is not None and self.default not in FILTERS:
            raise ValueError(f"default {self.default!r} is not one of {', '.join(FILTERS)}")
        if self.start_radius is not None and not (math.isfinite(self.start_radius)
                                                  and self.start_radius >= 0):
            raise ValueError(f"start_radius must be a finite number >= 0, got "
                             f"{self.start_radius!r}")
        if self.aci_window is not None and self.aci_window < 1:
            raise ValueError(f"aci_window must be >= 1, got {self.aci_window!r}")
        if not 0 <= self.max_obs_age <= MAX_OBS_AGE:
            raise ValueError(f"max_obs_age must be in [0, {MAX_OBS_AGE}], got "
                             f"{self.max_obs_age!r}")
        if not 1 <= self.error_steps <= MAX_ERROR_STEPS:
            raise ValueError(f"error_steps must be in [1, {MAX_ERROR_STEPS}], got "
                             f"{self.error_steps!r}")
        for name in ("pgd_steps", "pgd_restarts"):
            n = getattr(self, name)
            if n is not None and n < (0 if name == "pgd_steps" else 1):
                raise ValueError(f"{name} must be >= {0 if name == 'pgd_steps' else 1}, got {n}")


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
        """The bundle's defaults with these overrides (`FilterOverrides` checks them);
        `max_window` None keeps a bundle's `window: null` unbounded here, unlike the service."""
        return cls.from_overrides(d, FilterOverrides(
            delta=delta, pgd_steps=pgd_steps, pgd_restarts=pgd_restarts, warm_start=warm_start,
            seed=seed, start_radius=start_radius, aci_window=max_window,
            max_obs_age=MAX_OBS_AGE if max_obs_age is None else max_obs_age,
            error_steps=error_steps))

    @classmethod
    def from_overrides(cls, d: FilterDefaults, o: FilterOverrides) -> FilterSettings:
        """`aci_window` bounds ACI's score window (a bundle's `window: null` keeps every score):
        the service's state and step cost then stay flat in the episode's length. `error_steps`
        k >= 2 needs the bundle's calibrated `k_step_q_max[k]`."""
        error_steps, start_radius, max_window = o.error_steps, o.start_radius, o.aci_window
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
        acofi = (None if d.acofi_q_max is None
                 else _bounded(aci_config(d, d.acofi_q_max), max_window))
        return cls(
            delta=d.delta if o.delta is None else o.delta,
            aci=_bounded(aci_config(d, q_max), max_window),
            error_steps=error_steps,
            gamma=d.gamma,
            acofi_aci=acofi,
            ood_threshold=d.ood_threshold,
            ood_penalty=d.ood_penalty,
            start_radius=start_radius,
            max_obs_age=o.max_obs_age,
            pgd=PGDConfig(
                steps=d.pgd_steps if o.pgd_steps is None else o.pgd_steps,
                restarts=d.pgd_restarts if o.pgd_restarts is None else o.pgd_restarts,
                step_scale=d.pgd_step_scale,
                seed=o.seed,
                warm_start=d.pgd_warm_start if o.warm_start is None else o.warm_start,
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
