"""What admission predicts with: a batch's cost, learnt as the engine runs, and the margin that
holds the share of late answers at a target.

Both only learn from what ran (batches measured, answers sent): a refused step never runs and
never answers, so refusing cannot feed its own cause. Both are bounded (`CostModel.high` is never
below the mean, `LateGuard.margin` never above its cap), so a stall cannot make admission refuse
forever.
"""

from __future__ import annotations

import collections
import math


class CostModel:
    """A batch of n steps takes fixed + per_row * n seconds: a least-squares fit over the recent
    batches (exponentially forgotten), so the prediction follows the machine's load.

    The fit is a mean; admission needs a bound. On a saturated host the engine gets whatever CPU
    the event loops, the proxy and the other workers leave, batch times spread far above their
    median, and steps admitted on the mean were answered well after their prediction. `high(n)`
    scales the fit by the `quantile` of the
    recent batches' ratios of measured to predicted time (never below 1), so the bound widens as the
    host gets noisier and narrows again as it calms: every batch updates it, refusals or not, so it
    cannot stay high after the load that raised it."""

    MIN_SAMPLES = 32
    """Batches measured before the bound departs from the mean: a quantile of a handful of
    ratios is their maximum, so one slow batch after start-up (the warm-up fits the mean on the
    bare network calls, without the audit log and the answers) would set it."""

    def __init__(self, fixed: float = 0.002, per_row: float = 0.001, memory: float = 0.98,
                 quantile: float = 0.9, window: int = 200):
        self.fixed = fixed
        self.per_row = per_row
        self.memory = memory
        self.quantile = quantile
        self.spread = 1.0
        """The quantile of measured / predicted batch time (at least 1)."""
        self._ratios: collections.deque[float] = collections.deque(maxlen=window)
        self._since = 0
        self._s = [0.0] * 5  # weights, n, n^2, T, nT

    def observe(self, n: int, seconds: float) -> None:
        if self.quantile > 0:
            self._ratios.append(seconds / max(self.predict(n), 1e-9))
            self._since += 1
            if self._since >= 8 and len(self._ratios) >= self.MIN_SAMPLES:
                self._since = 0  # a sort of 200 floats every 8 batches
                ranked = sorted(self._ratios)
                k = min(int(self.quantile * len(ranked)), len(ranked) - 1)
                self.spread = max(ranked[k], 1.0)
        m = self.memory
        for i, x in enumerate((1.0, n, n * n, seconds, n * seconds)):
            self._s[i] = m * self._s[i] + x
        w, sn, snn, st, snt = self._s
        det = w * snn - sn * sn
        if det > 1e-9 * max(w * snn, 1e-30):
            self.per_row = max((w * snt - sn * st) / det, 0.0)
            self.fixed = max((st - self.per_row * sn) / w, 0.0)
        else:  # every batch the same size so far: keep the split, scale it to the mean
            mean_n, mean_t = sn / w, st / w
            scale = mean_t / max(self.fixed + self.per_row * mean_n, 1e-12)
            self.fixed *= scale
            self.per_row *= scale

    def forget_spread(self) -> None:
        """Start the bound afresh (after a warm-up whose batches fitted the mean)."""
        self._ratios.clear()
        self._since = 0
        self.spread = 1.0

    def predict(self, n: float) -> float:
        """The mean time of a batch of n."""
        return self.fixed + self.per_row * n

    def high(self, n: float) -> float:
        """What a batch of n takes at the `quantile` of recent batches: admission's bound."""
        return self.predict(n) * self.spread


class LateGuard:
    """Admission's margin, learnt from the steps it admitted: integral control that holds the
    share of them answered late at `target`.

    The batch-time bound (`CostModel.high`) is a quantile of batch times; a step's wait is a
    sum of them, and on a saturated host the answers admitted at the edge of the budget still
    came late at a few in a hundred, and a batch's last answers waited longer still for the
    event loop to write them. Every answer
    sent (`StepEngine.delivered`) moves the margin up by `gain` if it was late and down by
    `gain * target` if not, so it settles where the late share is the target, and is 0 while
    nothing is late (an unsaturated service never refuses for it). Refused steps never answer,
    so they cannot hold it up; `cap` bounds it, so that a stalled host cannot make admission
    refuse all but an idle engine's steps. A stall makes a whole batch late at once and raises
    the margin to its cap in one go; per answer alone it then fell so slowly that admission
    went on refusing, for seconds, what was no longer late. So after `quiet` seconds with no
    late answer it also halves every `quiet` seconds (the runs that chose the cap and `quiet`:
    docs/results/fleet_runs/2026-12-23/loop/)."""

    def __init__(self, target: float = 0.005, gain: float = 0.0005, cap: float = 0.03,
                 quiet: float | None = 1.0) -> None:
        self.target = target
        self.gain = gain
        self.cap = cap
        self.quiet = quiet
        """With no late answer for this long, the margin also halves every `quiet` seconds:
        a stall's burst of late answers raises it at once, and per answer alone it took
        thousands of answers in time to fall back."""
        self.margin = 0.0
        """Seconds taken off every step's budget."""
        self._late_at = self._at = -math.inf

    def observe(self, late: int, answered: int, now: float | None = None) -> None:
        if not (self.target > 0 and answered):
            return
        margin = self.margin
        if now is not None and self.quiet is not None:
            if late:
                self._late_at = now
            elif margin > 0 and now - self._late_at > self.quiet:
                dt = now - max(self._at, self._late_at + self.quiet)
                margin *= 0.5 ** (max(dt, 0.0) / self.quiet)
            self._at = now
        step = self.gain * (late - self.target * answered)
        self.margin = min(max(margin + step, 0.0), self.cap)
