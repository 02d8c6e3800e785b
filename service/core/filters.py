"""The per-step filter of docs/design.md ("The algorithm"), batched across episodes.

A step is one shared first half (embed, roll the belief forward, prediction error, ACI, the
nominal prediction feat') and one small unit per filter (service/core/units.py) that turns feat'
into a value and an intervention decision. Every stage runs as one onnxruntime call for all the
episodes of a batch, so many robots cost little more than one; one episode is a batch of one,
and a batched answer equals the one-at-a-time answer.

`SafetyFilter.step_batch` is a pure function of the episodes' filter states: it returns a
decision and a new state for every row and never mutates its input, so a step that fails
half-way (or a request that is refused later) leaves its episode exactly as it was. A row whose
networks produce NaN or infinity fails alone (`NonFiniteOutputError` in its place); the other
rows of the batch are answered.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import numpy as np

from service.core.aci import AdaptiveConformal
from service.core.belief import belief_plan, imagined_prior, k_back, next_past, roll
from service.core.latent import LatentModel
from service.core.pgd import PessimisticValue
from service.core.settings import FilterSettings
from service.core.state import (
    Decision,
    FilterState,
    NonFiniteOutputError,
    Observed,
    StepInput,
    Verdict,
    finite_rows,
)
from service.core.units import UNITS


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
            ok = finite_rows(obs, safe_rows, a, "safety action")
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
        plan = [belief_plan(inp) for inp in inputs]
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
            elif (split := imagined_prior(inp, p, m.deter_size)) is not None:
                h[i], s[i] = split
                todo.append(None)
            else:
                todo.append(p.actions[:p.split])
        h, s = roll(m, h, s, todo)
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
            h, s = roll(m, h, s, later)
        nominal = np.stack([inp.nominal for inp in inputs]).astype(np.float32, copy=False)
        h_pred, s_pred = m.dynamics(h, s, nominal)
        feat_t = m.feat(h, s)
        feat_pred = m.feat(h_pred, s_pred)
        obs = Observed(inputs=inputs, h=h, s=s, feat_t=feat_t, h_pred=h_pred, s_pred=s_pred,
                       feat_pred=feat_pred, nominal=nominal, errors=[None] * B, errs=[None] * B,
                       aci=[], radius=np.zeros(B), a_prev=a_prev, post_h=post_h,
                       post_s=post_s, pending=later, rolled=rolled)
        rows = np.arange(B)
        finite_rows(obs, rows, feat_pred, "predicted latent")
        k = self.settings.error_steps
        if k > 1:
            obs.past = [next_past(inp, p, k) for inp, p in zip(inputs, plan, strict=True)]
        if cont:
            c = m.compared
            hp = h if post_h is None else post_h
            sp = s if post_s is None else post_s
            if k > 1:  # the k-step prior replaces the one-step prior where k steps are held
                held = [(i, st) for i in cont
                        if (st := k_back(inputs[i], plan[i], k)) is not None]
                cont = [i for i, _ in held]
                prior = self._k_step_prior([st for _, st in held])
            if cont:
                e = np.linalg.norm(m.feat(hp[cont], sp[cont])[:, c]
                                   - m.feat(hp[cont], prior)[:, c], axis=1)
                ok = finite_rows(obs, np.array(cont), e, "prediction error")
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
        _, s = roll(self.model, h, s, [g[2] for g in starts])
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
