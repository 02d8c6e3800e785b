"""The per-step filter of docs/design.md ("The algorithm"), batched across episodes.

A step is one shared first half (embed, roll the belief forward, prediction error, ACI, the
nominal prediction feat') and one small unit per filter that turns feat' into a value and an
intervention decision. Every stage runs as one onnxruntime call for all the episodes of a batch,
so many robots cost little more than one; one episode is a batch of one, and a batched answer
equals the one-at-a-time answer.

`SafetyFilter.step_batch` is a pure function of the episodes' filter states: it returns a
decision and a new state for every row and never mutates its input, so a step that fails
half-way (or a request that is refused later) leaves its episode exactly as it was. A row whose
networks produce NaN or infinity fails alone (`NonFiniteOutputError` in its place); the other rows
of the batch are answered.

The units are registered once, in `UNITS`: `SafetyFilter.available()`, the wire's filter names
(`service.wire.schema.FILTERS`, checked against the registry at import) and the batched step all
read it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

import numpy as np

from service.aci import ACIConfig, AdaptiveConformal
from service.bundle.manifest import FilterDefaults
from service.latent import LatentModel
from service.pgd import PessimisticValue, PGDConfig
from service.wire.schema import FILTERS, MAX_OBS_AGE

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
        acofi = None if d.acofi_q_max is None else _bounded(d.aci(d.acofi_q_max), max_window)
        return cls(
            delta=d.delta if delta is None else delta,
            aci=_bounded(d.aci(q_max), max_window),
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


Unit = Callable[["SafetyFilter", Observed, np.ndarray], dict[int, Verdict]]
"""A filter unit: for the batch rows `rows` that run this filter, one verdict per row (a row
left out has failed: the unit records why in `Observed.failed`)."""


def _finite_rows(obs: Observed, rows: np.ndarray, x: np.ndarray, what: str) -> np.ndarray:
    """Mask of rows whose x is finite; the others are marked failed."""
    ok = np.isfinite(x.reshape(len(rows), -1)).all(axis=1)
    for i in rows[~ok]:
        obs.failed.setdefault(int(i), what)
    return ok


def _plain(f: SafetyFilter, obs: Observed, rows: np.ndarray, *, decide: bool) -> dict[int, Verdict]:
    v = f.model.value(obs.feat_pred[rows])
    ok = _finite_rows(obs, rows, v, "value")
    delta = f.settings.delta
    return {int(i): Verdict(value=float(v[j]), intervene=decide and float(v[j]) <= delta,
                            threshold=delta)
            for j, i in enumerate(rows) if ok[j]}


def _none(f: SafetyFilter, obs: Observed, rows: np.ndarray) -> dict[int, Verdict]:
    """No filter: V is still reported, the nominal action always passes."""
    return _plain(f, obs, rows, decide=False)


def _latentsafe(f: SafetyFilter, obs: Observed, rows: np.ndarray) -> dict[int, Verdict]:
    """LatentSafe: intervene iff V(feat') <= delta."""
    return _plain(f, obs, rows, decide=True)


def _pessimistic(f: SafetyFilter, obs: Observed, rows: np.ndarray) -> dict[int, Verdict]:
    """The paper's filter: intervene iff min of V over the ACI ball around feat' <= delta (PGD,
    every pessimistic row of the batch in the same value calls)."""
    warm = [None if obs.inputs[i].state is None else obs.inputs[i].state.warm_offset
            for i in rows]
    res = f.pgd.solve(obs.feat_pred[rows], obs.radius[rows], warm)
    ok = _finite_rows(obs, rows, np.stack([res.value, res.pessimistic], axis=1),
                      "pessimistic value")
    delta = f.settings.delta
    out = {}
    for j, i in enumerate(rows):
        if ok[j]:
            out[int(i)] = Verdict(
                value=float(res.value[j]), intervene=float(res.pessimistic[j]) <= delta,
                threshold=delta, pessimistic=float(res.pessimistic[j]),
                iterations=int(res.iterations[j]), offset=res.offsets[j],
                worst=res.worst[j].copy())
    return out


def _acofi(f: SafetyFilter, obs: Observed, rows: np.ndarray) -> dict[int, Verdict]:
    """ACoFi: ACI on s_t = max(Q(z_{t-1}, a_{t-1}) - R_{t-1}, 0) with the realised backup
    R_{t-1} = (1 - gamma) l(z_{t-1}) + gamma min(l(z_{t-1}), V(z_t)); the threshold on
    Q(z_t, a_nom) is q_t + gamma delta + (1 - gamma) l(z_t), q_t capped at acofi_q_max."""
    m, st = f.model, f.settings
    assert st.acofi_aci is not None
    g = st.gamma
    prev: dict[int, FilterState] = {}
    for i in rows:
        inp = obs.inputs[i]
        if (not inp.anchor and inp.state is not None and inp.state.margin is not None
                and obs.a_prev[i] is not None):
            prev[int(i)] = inp.state
    scored = np.array(sorted(prev), dtype=np.int64)
    scores: dict[int, float] = {}
    if len(scored):
        feats_prev = np.stack([m.feat(prev[i].h, prev[i].s) if prev[i].belief is None
                               else prev[i].belief for i in scored])
        a_prev = np.stack([obs.a_prev[i] for i in scored])  # type: ignore[misc]
        q_prev = m.critic(feats_prev, a_prev)
        v_t = m.value(obs.feat_t[scored])
        for j, i in enumerate(scored):
            lp = prev[int(i)].margin
            assert lp is not None
            realised = (1 - g) * lp + g * min(lp, float(v_t[j]))
            scores[int(i)] = max(float(q_prev[j]) - realised, 0.0)
    margin_t = m.margin(obs.feat_t[rows])
    q_nom = m.critic(obs.feat_t[rows], obs.nominal[rows])
    sc = np.array([scores.get(int(i), 0.0) for i in rows])
    ok = _finite_rows(obs, rows, np.stack([margin_t, q_nom, sc], axis=1), "ACoFi critic")
    out = {}
    for j, i in enumerate(rows):
        if not ok[j]:
            continue
        state = obs.inputs[i].state
        base = None if obs.inputs[i].anchor or state is None else state.acofi
        aci = base.copy() if base is not None else AdaptiveConformal(st.acofi_aci)
        score = scores.get(int(i))
        if score is not None:
            aci.update(score)
        threshold = aci.radius + g * st.delta + (1 - g) * float(margin_t[j])
        out[int(i)] = Verdict(value=float(q_nom[j]), intervene=float(q_nom[j]) <= threshold,
                              threshold=threshold, acofi=aci, acofi_score=score,
                              margin=float(margin_t[j]))
    return out


def _unisafe(f: SafetyFilter, obs: Observed, rows: np.ndarray) -> dict[int, Verdict]:
    """UNISafe: past the calibrated ensemble-divergence threshold the value is an OOD penalty,
    else UNISafe's own value of feat'."""
    m, st = f.model, f.settings
    assert st.ood_threshold is not None
    ood = m.ood(obs.h[rows], obs.s[rows], obs.nominal[rows])
    v = m.unisafe_value(obs.feat_pred[rows])
    ok = _finite_rows(obs, rows, np.stack([ood, v], axis=1), "ensemble divergence")
    out = {}
    for j, i in enumerate(rows):
        if ok[j]:
            val = float(v[j]) if float(ood[j]) <= st.ood_threshold else -st.ood_penalty
            out[int(i)] = Verdict(value=val, intervene=val <= st.delta, threshold=st.delta,
                                  ood=float(ood[j]))
    return out


def _has_acofi(m: LatentModel, st: FilterSettings) -> bool:
    return m.has("critic") and m.has("margin") and st.acofi_aci is not None


def _has_unisafe(m: LatentModel, st: FilterSettings) -> bool:
    return m.has("ood") and m.has("unisafe_value") and st.ood_threshold is not None


def _always(m: LatentModel, st: FilterSettings) -> bool:
    return True


@dataclass(frozen=True)
class FilterUnit:
    name: str
    decide: Unit
    runs_on: Callable[[LatentModel, FilterSettings], bool]
    """Whether a bundle (and its settings) can run this filter: the baselines need networks."""


UNITS: dict[str, FilterUnit] = {
    u.name: u for u in (
        FilterUnit("none", _none, _always),
        FilterUnit("latentsafe", _latentsafe, _always),
        FilterUnit("pessimistic", _pessimistic, _always),
        FilterUnit("acofi", _acofi, _has_acofi),
        FilterUnit("unisafe", _unisafe, _has_unisafe),
    )
}
if tuple(UNITS) != FILTERS:  # the wire's names and the registry are one list
    raise ImportError(f"filter registry {tuple(UNITS)} differs from the wire's {FILTERS}")


class SafetyFilter:
    def __init__(self, model: LatentModel, settings: FilterSettings) -> None:
        self.model = model
        self.settings = settings
        self.pgd = PessimisticValue(
            model.value_and_grad, model.feat_size, model.perturbed, settings.pgd
        )
        self._available = tuple(n for n, u in UNITS.items() if u.runs_on(model, settings))

    def new_aci(self) -> AdaptiveConformal:
        return AdaptiveConformal(self.settings.aci)

    def available(self) -> tuple[str, ...]:
        """The filters this bundle can run: the baselines need their networks and settings."""
        return self._available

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
        """One episode's control step: `step_batch` on a batch of one."""
        out = self.step_batch([StepInput(state, obs, nominal, mode, anchor, executed)])[0]
        if isinstance(out, NonFiniteOutputError):
            try:
                raise out
            finally:
                del out  # else a cycle: the traceback keeps this frame, the frame the error
        return out

    def step_batch(
        self, inputs: Sequence[StepInput]
    ) -> list[tuple[Decision, FilterState] | NonFiniteOutputError]:
        """B steps of B different episodes; each row's answer as if it were stepped alone."""
        for inp in inputs:
            if not 0 <= inp.age <= self.settings.max_obs_age:
                raise ValueError(f"observation age {inp.age} outside [0, "
                                 f"{self.settings.max_obs_age}]")
            if inp.mode not in UNITS:
                raise ValueError(f"unknown filter {inp.mode!r}")
            if inp.mode not in self._available:
                raise ValueError(f"filter {inp.mode!r} needs networks this bundle does not have")
        if not inputs:
            return []
        obs = self.observe(inputs)
        verdicts: dict[int, Verdict] = {}
        modes = np.array([inp.mode for inp in inputs])
        live = np.array([i not in obs.failed for i in range(len(inputs))])
        for name, unit in UNITS.items():
            rows = np.flatnonzero((modes == name) & live)
            if len(rows):
                verdicts.update(unit.decide(self, obs, rows))
        safe_rows = np.array(sorted(i for i, v in verdicts.items() if v.intervene),
                             dtype=np.int64)
        actions: dict[int, np.ndarray] = {}
        if len(safe_rows):
            a = self.model.policy(obs.feat_t[safe_rows])
            ok = _finite_rows(obs, safe_rows, a, "safety action")
            actions = {int(i): a[j] for j, i in enumerate(safe_rows) if ok[j]}
        out: list[tuple[Decision, FilterState] | NonFiniteOutputError] = []
        for i, inp in enumerate(inputs):
            v = verdicts.get(i)
            if i in obs.failed or v is None or (v.intervene and i not in actions):
                what = obs.failed.get(i, "output")
                out.append(NonFiniteOutputError(f"the bundle produced a non-finite {what}"))
                continue
            out.append(self._finish(obs, i, inp, v, actions.get(i)))
        return out

    def observe(self, inputs: Sequence[StepInput]) -> Observed:
        """The shared first half: embed every new observation, roll each belief to the observed
        step through the executed actions, the prediction error e_t there, ACI, the roll on to
        the current step (a declared delay) and the nominal prediction feat'."""
        m = self.model
        B = len(inputs)
        plan = [_belief_plan(inp) for inp in inputs]
        h = m.initial(B)
        s = np.zeros((B, m.stoch_size), dtype=np.float32)
        a_prev: list[np.ndarray | None] = [None] * B
        for i, (inp, p) in enumerate(zip(inputs, plan, strict=True)):
            if p is not None:
                assert inp.state is not None
                h[i], s[i] = inp.state.h, inp.state.s
                a_prev[i] = p.actions[-1]
        # to the observed step: one dynamics call per step of the longest roll, every row
        # that still has an action to apply in it (with no delay: one call, as the design says),
        # but a row whose last step already imagined this very transition takes that prior
        todo: list[np.ndarray | None] = []
        for i, (inp, p) in enumerate(zip(inputs, plan, strict=True)):
            if p is None:
                todo.append(None)
            elif (split := _imagined_prior(inp, p, m.deter_size)) is not None:
                h[i], s[i] = split
                todo.append(None)
            else:
                todo.append(p.actions[:p.split])
        h, s = _roll(m, h, s, todo)
        fresh = [i for i, p in enumerate(plan) if p is None or p.split > 0]
        cont = [i for i in fresh if plan[i] is not None]
        prior = s[cont].copy()
        if len(fresh) == B:
            embed = m.embed({k: np.stack([inp.observation[k] for inp in inputs])
                             for k in inputs[0].observation})
            s = m.posterior(h, embed)
        elif fresh:  # rows whose observation is no newer than their posterior skip the encoder
            embed = m.embed({k: np.stack([inputs[i].observation[k] for i in fresh])
                             for k in inputs[0].observation})
            s[fresh] = m.posterior(h[fresh], embed)
        # on to the current step, open loop through the actions executed since the observation
        later = [None if p is None or p.split == len(p.actions) else p.actions[p.split:]
                 for p in plan]
        rolled = np.array([x is not None for x in later])
        post_h = post_s = None
        if rolled.any():
            post_h, post_s = h.copy(), s.copy()
            h, s = _roll(m, h, s, later)
        nominal = np.stack([inp.nominal for inp in inputs]).astype(np.float32, copy=False)
        h_pred, s_pred = m.dynamics(h, s, nominal)
        feat_t = m.feat(h, s)
        feat_pred = m.feat(h_pred, s_pred)
        obs = Observed(inputs=inputs, h=h, s=s, feat_t=feat_t, h_pred=h_pred, s_pred=s_pred,
                       feat_pred=feat_pred, nominal=nominal, errors=[None] * B, errs=[None] * B,
                       aci=[], radius=np.zeros(B), a_prev=a_prev, post_h=post_h,
                       post_s=post_s, pending=later, rolled=rolled)
        rows = np.arange(B)
        _finite_rows(obs, rows, feat_pred, "predicted latent")
        k = self.settings.error_steps
        if k > 1:
            obs.past = [_next_past(inp, p, k) for inp, p in zip(inputs, plan, strict=True)]
        if cont:
            c = m.compared
            hp = h if post_h is None else post_h
            sp = s if post_s is None else post_s
            if k > 1:  # the k-step prior replaces the one-step prior where k steps are held
                held = [(i, st) for i in cont
                        if (st := _k_back(inputs[i], plan[i], k)) is not None]
                cont = [i for i, _ in held]
                prior = self._k_step_prior([st for _, st in held])
            if cont:
                e = np.linalg.norm(m.feat(hp[cont], sp[cont])[:, c]
                                   - m.feat(hp[cont], prior)[:, c], axis=1)
                ok = _finite_rows(obs, np.array(cont), e, "prediction error")
                for j, i in enumerate(cont):
                    if ok[j]:
                        obs.errors[i] = float(e[j])
        start = self.settings.start_radius
        for i, inp in enumerate(inputs):
            aci = inp.state.aci.copy() if inp.state is not None else self.new_aci()
            e_i = obs.errors[i]
            if e_i is not None and i not in obs.failed:
                obs.errs[i] = aci.update(e_i).err
            r = aci.radius
            if start is not None and aci.quantile == math.inf:
                r = min(r, start)
            obs.aci.append(aci)
            obs.radius[i] = r
        return obs

    def _k_step_prior(self, starts: Sequence[tuple[np.ndarray, np.ndarray, np.ndarray]]
                      ) -> np.ndarray:
        """[len(starts), S] the prior summary after rolling each row's posterior of k steps
        before through the k actions executed since (one dynamics call a step for all rows)."""
        if not starts:
            return np.zeros((0, self.model.stoch_size), dtype=np.float32)
        h = np.stack([g[0] for g in starts])
        s = np.stack([g[1] for g in starts])
        _, s = _roll(self.model, h, s, [g[2] for g in starts])
        return s

    def _finish(self, obs: Observed, i: int, inp: StepInput, v: Verdict,
                safe: np.ndarray | None) -> tuple[Decision, FilterState]:
        aci = obs.aci[i]
        action = safe.copy() if safe is not None else inp.nominal.astype(np.float32)
        shown = v.acofi if v.acofi is not None else aci
        decision = Decision(
            action=action,
            intervened=bool(v.intervene),
            prediction_error=obs.errors[i],
            err=obs.errs[i],
            alpha=shown.alpha,
            quantile=shown.quantile,
            radius=shown.radius if v.acofi is not None else float(obs.radius[i]),
            value=v.value,
            pessimistic_value=v.pessimistic,
            threshold=v.threshold,
            filter=inp.mode,
            pgd_iterations=v.iterations,
            acofi_score=v.acofi_score,
            ood_score=v.ood,
        )
        post_h = obs.h if obs.post_h is None else obs.post_h
        post_s = obs.s if obs.post_s is None else obs.post_s
        rolled = obs.rolled is not None and bool(obs.rolled[i])
        state = FilterState(h=post_h[i].copy(), s=post_s[i].copy(), executed=action, aci=aci,
                            pending=obs.pending[i] if obs.pending else None,
                            belief=obs.feat_t[i].copy() if rolled else None,
                            warm_offset=v.offset, imagined=obs.feat_pred[i].copy(),
                            imagined_action=None if rolled else obs.nominal[i].copy(),
                            worst=v.worst, acofi=v.acofi, margin=v.margin,
                            past=obs.past[i] if obs.past else ())
        return decision, state


@dataclass(frozen=True)
class _BeliefPlan:
    """A continuing row's actions since its posterior, and where its new observation falls."""

    actions: np.ndarray
    """[n, A] the executed actions since the stored posterior, oldest first; the last is
    a_{t-1} (the request's `executed_action`, else the service's answer)."""
    split: int
    """The observation is of the step after actions[:split]: 0 means it is no newer than the
    posterior already held (no error, nothing assimilated); with no delay, split = n = 1."""


def _belief_plan(inp: StepInput) -> _BeliefPlan | None:
    """None for an anchor (the observation starts the belief; a declared age is ignored, since
    the actions before it are unknown)."""
    st = inp.state
    if inp.anchor or st is None:
        return None
    last = (st.executed if inp.executed is None else inp.executed).astype(np.float32, copy=False)
    acts = (last[None] if st.pending is None
            else np.concatenate([st.pending, last[None]]).astype(np.float32, copy=False))
    return _BeliefPlan(acts, max(len(acts) - inp.age, 0))


def _imagined_prior(inp: StepInput, p: _BeliefPlan, deter: int
                    ) -> tuple[np.ndarray, np.ndarray] | None:
    """(h, prior s) of this step from the last step's nominal imagination, when that is the
    transition to roll: one action from the stored posterior, the very action imagined with (the
    nominal one, executed as answered). The dynamics call would give the same rows; a step
    without an intervention, the common case, skips it. None: roll."""
    st = inp.state
    if (st is None or st.pending is not None or st.imagined is None
            or st.imagined_action is None or p.split != 1 or len(p.actions) != 1
            or not np.array_equal(p.actions[0], st.imagined_action)):
        return None
    return st.imagined[:deter], st.imagined[deter:]


def _k_back(inp: StepInput, p: _BeliefPlan | None, k: int
            ) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """(h, s) of the posterior exactly k steps before the new observation and the k actions
    executed since it, oldest first; None while the episode holds no posterior exactly k steps
    back (its first k - 1 steps, or observations that skipped that step)."""
    st = inp.state
    if p is None or st is None or p.split == 0:
        return None
    chain = [*st.past, (st.h, st.s, p.actions[:p.split])]
    acts: list[np.ndarray] = []
    dist = 0
    for h, s, a in reversed(chain):
        acts.insert(0, a)
        dist += len(a)
        if dist == k:
            return h, s, np.concatenate(acts).astype(np.float32, copy=False)
        if dist > k:
            return None
    return None


def _next_past(inp: StepInput, p: _BeliefPlan | None, k: int
               ) -> tuple[tuple[np.ndarray, np.ndarray, np.ndarray], ...]:
    """The posteriors the next steps may need: those at most k - 1 steps before the posterior
    this step keeps (a new observation is at least one step later), newest last."""
    st = inp.state
    if p is None or st is None:
        return ()
    if p.split == 0:
        return st.past
    chain = [*st.past, (st.h, st.s, p.actions[:p.split].copy())]
    kept: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    dist = 0
    for entry in reversed(chain):
        dist += len(entry[2])
        if dist > k - 1:
            break
        kept.insert(0, entry)
    return tuple(kept)


def _roll(m: LatentModel, h: np.ndarray, s: np.ndarray,
          actions: Sequence[np.ndarray | None]) -> tuple[np.ndarray, np.ndarray]:
    """Each row's (h, s) open loop through its actions, s the prior summary after each: the k-th
    dynamics call takes every row with more than k actions, so rows of different delays share
    calls and a batched row equals the row stepped alone."""
    counts = np.array([0 if a is None else len(a) for a in actions])
    for k in range(int(counts.max(initial=0))):
        rows = np.flatnonzero(counts > k)
        a = np.stack([actions[i][k] for i in rows])  # type: ignore[index]
        if len(rows) == len(counts):
            h, s = m.dynamics(h, s, a)
        else:  # h and s are the caller's own arrays: written in place
            h[rows], s[rows] = m.dynamics(h[rows], s[rows], a)
    return h, s
