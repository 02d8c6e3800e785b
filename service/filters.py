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
(`service.protocol.FILTERS`, checked against the registry at import) and the batched step all read
it.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field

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
    q_max. An operator override, for measuring the conservative start (docs/results/franka.md)."""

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
    ) -> FilterSettings:
        """`max_window` bounds ACI's score window (a bundle's `window: null` keeps every score):
        the service's state and step cost then stay flat in the episode's length."""
        if start_radius is not None and not (math.isfinite(start_radius) and start_radius >= 0):
            raise ValueError(f"start_radius must be a finite number >= 0, got {start_radius!r}")
        if max_window is not None and max_window < 1:
            raise ValueError(f"max_window must be >= 1, got {max_window!r}")
        acofi = None if d.acofi_q_max is None else _bounded(d.aci(d.acofi_q_max), max_window)
        return cls(
            delta=d.delta if delta is None else delta,
            aci=_bounded(d.aci(), max_window),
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


def _bounded(c: ACIConfig, max_window: int | None) -> ACIConfig:
    if max_window is None or (c.window is not None and c.window <= max_window):
        return c
    return ACIConfig(alpha=c.alpha, lam=c.lam, window=max_window, q_max=c.q_max)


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


@dataclass
class Observed:
    """The shared first half for a batch of B steps: belief, error, ACI, nominal prediction."""

    inputs: Sequence[StepInput]
    h: np.ndarray
    s: np.ndarray
    feat_t: np.ndarray
    """[B, F] the current posterior's features (the safety policy acts on these)."""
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
    failed: dict[int, str] = field(default_factory=dict)
    """Rows whose networks produced non-finite numbers, and what was non-finite."""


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
        feats_prev = np.stack([m.feat(prev[i].h, prev[i].s) for i in scored])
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
            raise out
        return out

    def step_batch(
        self, inputs: Sequence[StepInput]
    ) -> list[tuple[Decision, FilterState] | NonFiniteOutputError]:
        """B steps of B different episodes; each row's answer as if it were stepped alone."""
        for inp in inputs:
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
        """The shared first half: embed every observation, roll each belief forward through the
        executed action, the prediction error e_t, ACI, and the nominal prediction feat'."""
        m = self.model
        B = len(inputs)
        names = list(inputs[0].observation)
        embed = m.embed({k: np.stack([inp.observation[k] for inp in inputs]) for k in names})
        cont = [i for i, inp in enumerate(inputs) if not inp.anchor and inp.state is not None]
        h = m.initial(B)
        prior = None
        a_prev: list[np.ndarray | None] = [None] * B
        if cont:
            for i in cont:
                st = inputs[i].state
                assert st is not None
                a_prev[i] = st.executed if inputs[i].executed is None else inputs[i].executed
            h_c, prior = m.dynamics(
                np.stack([inputs[i].state.h for i in cont]),  # type: ignore[union-attr]
                np.stack([inputs[i].state.s for i in cont]),  # type: ignore[union-attr]
                np.stack([a_prev[i] for i in cont]),  # type: ignore[misc]
            )
            h[cont] = h_c
        s = m.posterior(h, embed)
        nominal = np.stack([inp.nominal for inp in inputs]).astype(np.float32, copy=False)
        h_pred, s_pred = m.dynamics(h, s, nominal)
        feat_t = m.feat(h, s)
        feat_pred = m.feat(h_pred, s_pred)
        obs = Observed(inputs=inputs, h=h, s=s, feat_t=feat_t, h_pred=h_pred, s_pred=s_pred,
                       feat_pred=feat_pred, nominal=nominal, errors=[None] * B, errs=[None] * B,
                       aci=[], radius=np.zeros(B), a_prev=a_prev)
        rows = np.arange(B)
        _finite_rows(obs, rows, feat_pred, "predicted latent")
        if cont and prior is not None:
            c = m.compared
            e = np.linalg.norm(
                m.feat(h[cont], s[cont])[:, c] - m.feat(h[cont], prior)[:, c], axis=1)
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
        state = FilterState(h=obs.h[i].copy(), s=obs.s[i].copy(), executed=action, aci=aci,
                            warm_offset=v.offset, imagined=obs.feat_pred[i].copy(),
                            worst=v.worst, acofi=v.acofi, margin=v.margin)
        return decision, state
