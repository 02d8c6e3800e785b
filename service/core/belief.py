"""An episode's belief rolled to the step its observation shows and on to the current step (a
declared delay), and the posteriors a k-step prediction error keeps.

Pure functions of an episode's `FilterState` and the step's input. `roll` batches rows of
different delays into shared dynamics calls, so a batched row equals the row stepped alone.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from service.core.latent import LatentModel
from service.core.state import StepInput


@dataclass(frozen=True)
class BeliefPlan:
    """A continuing row's actions since its posterior, and where its new observation falls."""

    actions: np.ndarray
    """[n, A] the executed actions since the stored posterior, oldest first; the last is
    a_{t-1} (the request's `executed_action`, else the service's answer)."""
    split: int
    """The observation is of the step after actions[:split]: 0 means it is no newer than the
    posterior already held (no error, nothing assimilated); with no delay, split = n = 1."""


def belief_plan(inp: StepInput) -> BeliefPlan | None:
    """None for an anchor (the observation starts the belief; a declared age is ignored, since
    the actions before it are unknown)."""
    st = inp.state
    if inp.anchor or st is None:
        return None
    last = (st.executed if inp.executed is None else inp.executed).astype(np.float32, copy=False)
    acts = (last[None] if st.pending is None
            else np.concatenate([st.pending, last[None]]).astype(np.float32, copy=False))
    return BeliefPlan(acts, max(len(acts) - inp.age, 0))


def imagined_prior(inp: StepInput, p: BeliefPlan, deter: int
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


def k_back(inp: StepInput, p: BeliefPlan | None, k: int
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


def next_past(inp: StepInput, p: BeliefPlan | None, k: int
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


def roll(m: LatentModel, h: np.ndarray, s: np.ndarray,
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
