"""The filter units, registered once in `UNITS`: each turns the batch's nominal prediction feat'
into a value and an intervention decision, for the rows of the batch that run its filter.

`SafetyFilter.available()`, the wire's filter names (`service.wire.schema.FILTERS`, checked
against the registry at import) and the batched step all read the registry. A unit decides all
its rows in the same network calls; a row whose networks produce NaN or infinity is left out
(`Observed.failed` says why), so it fails alone and the others are answered.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from service.core.aci import AdaptiveConformal
from service.core.latent import LatentModel
from service.core.pgd import PessimisticValue
from service.core.settings import FilterSettings
from service.core.state import FilterState, Observed, Verdict, finite_rows
from service.wire.schema import FILTERS


class FilterContext(Protocol):
    """What a unit reads of the filter that runs it (a `SafetyFilter`)."""

    model: LatentModel
    settings: FilterSettings
    pgd: PessimisticValue


Unit = Callable[[FilterContext, Observed, np.ndarray], dict[int, Verdict]]
"""A filter unit: for the batch rows `rows` that run this filter, one verdict per row (a row
left out has failed: the unit records why in `Observed.failed`)."""



def _plain(f: FilterContext, obs: Observed, rows: np.ndarray, *,
           decide: bool) -> dict[int, Verdict]:
    v = f.model.value(obs.feat_pred[rows])
    ok = finite_rows(obs, rows, v, "value")
    delta = f.settings.delta
    return {int(i): Verdict(value=float(v[j]), intervene=decide and float(v[j]) <= delta,
                            threshold=delta)
            for j, i in enumerate(rows) if ok[j]}


def _none(f: FilterContext, obs: Observed, rows: np.ndarray) -> dict[int, Verdict]:
    """No filter: V is still reported, the nominal action always passes."""
    return _plain(f, obs, rows, decide=False)


def _latentsafe(f: FilterContext, obs: Observed, rows: np.ndarray) -> dict[int, Verdict]:
    """LatentSafe: intervene iff V(feat') <= delta."""
    return _plain(f, obs, rows, decide=True)


def _pessimistic(f: FilterContext, obs: Observed, rows: np.ndarray) -> dict[int, Verdict]:
    """The paper's filter: intervene iff min of V over the ACI ball around feat' <= delta (PGD,
    every pessimistic row of the batch in the same value calls)."""
    warm = [None if obs.inputs[i].state is None else obs.inputs[i].state.warm_offset
            for i in rows]
    res = f.pgd.solve(obs.feat_pred[rows], obs.radius[rows], warm)
    ok = finite_rows(obs, rows, np.stack([res.value, res.pessimistic], axis=1),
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


def _acofi(f: FilterContext, obs: Observed, rows: np.ndarray) -> dict[int, Verdict]:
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
    ok = finite_rows(obs, rows, np.stack([margin_t, q_nom, sc], axis=1), "ACoFi critic")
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


def _unisafe(f: FilterContext, obs: Observed, rows: np.ndarray) -> dict[int, Verdict]:
    """UNISafe: past the calibrated ensemble-divergence threshold the value is an OOD penalty,
    else UNISafe's own value of feat'."""
    m, st = f.model, f.settings
    assert st.ood_threshold is not None
    ood = m.ood(obs.h[rows], obs.s[rows], obs.nominal[rows])
    v = m.unisafe_value(obs.feat_pred[rows])
    ok = finite_rows(obs, rows, np.stack([ood, v], axis=1), "ensemble divergence")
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
