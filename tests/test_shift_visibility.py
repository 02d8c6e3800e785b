"""training.analysis.shift_visibility: a shift that changes what a step does is seen in the true
state's one-step transitions, one that does not change it is not."""

from __future__ import annotations

import numpy as np

from training.analysis.shift_visibility import transitions, visibility
from training.recordings import Recording


def _recording(rng: np.random.Generator, episodes: int, gain: float) -> Recording:
    """A point moved by its actions: s' = s + gain * a (gain 2: the step lasts twice as long)."""
    states, actions, frames = [], [], []
    for _ in range(episodes):
        T = int(rng.integers(12, 20))
        a = rng.normal(0.0, 0.1, (T, 2)).astype(np.float32)
        s = np.zeros((T, 2), dtype=np.float32)
        s[0] = rng.uniform(-1, 1, 2)
        for k in range(1, T):
            s[k] = s[k - 1] + gain * a[k - 1] + rng.normal(0.0, 0.01, 2)
        states.append(s), actions.append(a), frames.append(T)
    M = sum(frames)
    return Recording(cameras={}, state=np.concatenate(states), action=np.concatenate(actions),
                     fail=np.zeros(M, dtype=bool), episode_frames=np.array(frames),
                     episode_ids=[str(i) for i in range(episodes)])


def test_transitions_pair_each_frame_with_its_action_and_the_next_frame() -> None:
    rec = _recording(np.random.default_rng(0), 3, 1.0)
    x, y = transitions(rec)
    assert len(x) == len(y) == rec.episode_frames.sum() - 3  # one fewer a episode
    sl = rec.slices()[0]
    np.testing.assert_allclose(x[0], np.concatenate([rec.state[sl.start], rec.action[sl.start]]))
    np.testing.assert_allclose(y[0], rec.state[sl.start + 1] - rec.state[sl.start], atol=1e-6)


def test_a_longer_step_is_visible_and_the_same_dynamics_are_not() -> None:
    rng = np.random.default_rng(1)
    nominal = _recording(rng, 40, 1.0)
    lin, quad, n_fit, n_ev, n_sh = visibility(nominal, _recording(rng, 20, 2.0))
    assert lin > 0.9 and quad > 0.9
    assert n_fit == 20 and n_ev > 0 and n_sh > 0
    same_lin, same_quad, *_ = visibility(nominal, _recording(rng, 20, 1.0))
    assert 0.35 < same_lin < 0.65 and 0.35 < same_quad < 0.65
