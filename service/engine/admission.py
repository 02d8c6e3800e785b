"""Admission by wait: a step is admitted only if it is predicted to be answered by its deadline.

`submit` predicts how long the step would wait and take (the queue ahead of it, at the batch cost
the engine measures as it runs, bounded at a quantile of the recent batches' times rather than
their mean: service/engine/cost.py) and refuses a step that would miss its deadline at once, with
503 `overloaded` and no state touched, so the steps it admits keep theirs. The deadline is the
request's `deadline_ms`, else the service's default (the 15 Hz period), counted from the step's
arrival at the front; the queue is what admission controls. An idle engine takes any step.
"""

from __future__ import annotations

import collections
import math
import threading
from collections.abc import Callable
from concurrent.futures import Future

from service.engine.config import ACTIVE_MEMORY, RATE_MEMORY, EngineConfig
from service.engine.cost import CostModel, LateGuard
from service.engine.episodes import EpisodeStore
from service.engine.runner import Answer, Job, encode_answer
from service.ops.metrics import Metrics
from service.wire.errors import ProtocolError
from service.wire.names import JSON_TYPE
from service.wire.step_codec import StepRequest
from service.wire.validation import CheckedStep


class OverloadedError(ProtocolError):
    """503 `overloaded`: refused before any work, with when to try again."""

    def __init__(self, message: str, retry_after: float) -> None:
        super().__init__(503, "overloaded", message)
        self.retry_after = retry_after


class Admission:
    """The step engine's admission (a part of `StepEngine`, which holds the state below): the
    screen before a parse (`precheck`), the admission itself (`submit`), and what it learns
    from each answer sent (`delivered`)."""

    config: EngineConfig
    store: EpisodeStore
    metrics: Metrics
    clock: Callable[[], float]
    cost: CostModel
    late: LateGuard
    front_lag: float
    progressed_at: float
    _cv: threading.Condition
    _ready: collections.deque[Job]
    _busy: dict[str, collections.deque[Job]]
    _queued: int
    _screened: int
    _batch_end: float
    _last_unsaturated: float
    _worker: threading.Thread | None
    _stopping: bool
    _idle: bool
    _linger_until: float
    _rate: float
    _rate_at: float
    _seen: dict[str, float]
    _overlap_at: float

    # -- admission -----------------------------------------------------------------------------

    def precheck(self, hold: bool = False, count: bool = True) -> OverloadedError | None:
        """The refusal a step with the default deadline would get now, before its body is even
        parsed (None: it may be admitted), so that refusing under overload costs almost
        nothing. `hold`: a step that passes counts as queued until it is submitted
        (`submit(screened=True)`, which then admits it, or checks it afresh if it names a
        deadline of its own) or `release`d. `count=False`: the caller counts the refusal
        (`metrics.refused("deadline")`) if it answers with it."""
        cfg = self.config
        with self._cv:
            now = self.clock()
            queued = self._queued + self._screened
            wait = self._expected_finish(now, behind=False) - now + self._lag()
            budget = (cfg.deadline_ms - cfg.slack_ms) / 1e3 - self.late.margin
            if not queued or (wait <= budget and queued < cfg.max_queue):
                self._screened += hold
                return None
            if count:
                self.metrics.refused("deadline")
        return OverloadedError(
            f"the service is at capacity: a step would be answered in about {wait * 1e3:.0f} "
            f"ms, past the default deadline of {cfg.deadline_ms:.0f} ms", retry_after=wait)

    def delivered(self, answer: Answer) -> None:
        """A front has just sent `answer`: whether it was late, as its robot sees it (the event
        loop's lag before the step's arrival was stamped, the slack for the way back), is what
        admission's margin learns from (`LateGuard`). Called by the front that writes it, so
        the time a batch's answers wait for the event loop counts. From any front's thread:
        a lost update of the margin between two threads costs one answer's evidence."""
        if answer.deadline == math.inf:
            return
        now = self.clock()
        due = now + self.config.slack_ms / 1e3 + self.front_lag
        self.late.observe(int(answer.deadline < due), 1, now)
        self.metrics.admission_margin.set(self.late.margin)

    def release(self) -> None:
        """A step held by `precheck(hold=True)` will not be submitted (refused, or invalid)."""
        with self._cv:
            self._screened = max(self._screened - 1, 0)

    def submit(self, req: StepRequest, checked: CheckedStep, *, arrival: float | None = None,
               reply_type: str = JSON_TYPE, client: str | None = None,
               screened: bool = False) -> Future[Answer]:
        """Queue one step; the future holds its Answer or the ProtocolError refusing it.

        Raises `OverloadedError` at once (nothing queued, nothing changed) when the step could
        not be answered by its deadline, which runs from `arrival` (the front may have held the
        step a while: the HTTP event loop parses a few a turn)."""
        now = self.clock()
        arrival = now if arrival is None else arrival
        waited = max(now - arrival, 0.0)
        cfg = self.config
        deadline_ms = cfg.deadline_ms if req.deadline_ms is None else req.deadline_ms
        job = Job(req, checked, arrival, reply_type, client,
                   deadline=now - waited + deadline_ms / 1e3)
        eid = req.episode_id
        with self._cv:
            if screened:
                self._screened = max(self._screened - 1, 0)
                # screened on the default deadline; a deadline of its own is checked afresh
                screened = req.deadline_ms is None
            if self._stopping or self._worker is None:
                raise ProtocolError(503, "not_ready", "the step engine is not running")
            waiting = self._busy.get(eid)
            if waiting is None:
                stored = self.store.retry_answer(req, client)
                if stored is not None:
                    job.future.set_result(encode_answer(stored, reply_type))
                    return job.future
            expected = self._expected_finish(now, behind=waiting is not None) + self._lag()
            budget = (deadline_ms - cfg.slack_ms) / 1e3 - self.late.margin - waited
            # an idle engine takes any step: refusing then helps nobody, and only a batch run
            # corrects a cost model that a stall left too pessimistic (else it never would)
            queued = self._queued + self._screened
            # a screened step was admitted by its precheck (its place held since): refused now,
            # it would be refused late, after its parse
            if queued and not screened and (expected - now > budget or queued >= cfg.max_queue):
                cause = "queue_full" if queued >= cfg.max_queue else "deadline"
                self.metrics.refused(cause)
                wait_ms = (expected - now + waited) * 1e3
                raise OverloadedError(
                    f"the service is at capacity: this step would be answered in about "
                    f"{wait_ms:.0f} ms, past its deadline of {deadline_ms:.0f} ms",
                    retry_after=max(expected - now, 0.001))
            self._mark_unsaturated(now)
            self._arrived(now, eid)  # admitted steps only: refused ones join no batch
            if self._queued:
                self._overlap_at = now
            if waiting is None:
                self._busy[eid] = collections.deque()
                self._ready.append(job)
            else:
                waiting.append(job)
            if waiting is None and self._idle and (
                    not self._linger_until or len(self._ready) >= cfg.max_batch):
                self._cv.notify()
            if not self._queued:
                self.progressed_at = now  # work waits from now on, not since the last batch
            self._queued += 1
            self.metrics.queue_depth.set(self._queued)
        return job.future

    def _arrived(self, now: float, episode_id: str) -> None:
        """One more step admitted: the rate decays by exp(-dt / RATE_MEMORY) and gains one.
        Counting refused steps too would predict batches they never join, and refuse more."""
        dt = max(now - self._rate_at, 0.0)
        self._rate = self._rate * math.exp(-dt / RATE_MEMORY) + 1.0 / RATE_MEMORY
        self._rate_at = now
        self._seen.pop(episode_id, None)
        self._seen[episode_id] = now

    def _joinable(self, now: float) -> int:
        """Episodes that could still send a step into the next batch: those active within
        ACTIVE_MEMORY without a step queued or in flight (one step per episode at a time, so a
        lone client stepping as fast as it is answered is never waited for: its next step
        cannot come before this one's answer)."""
        seen, cutoff = self._seen, now - ACTIVE_MEMORY
        while seen:
            oldest = next(iter(seen))
            if seen[oldest] >= cutoff:
                break
            del seen[oldest]
        return max(len(seen) - len(self._busy), 0)

    def _expected_finish(self, now: float, behind: bool) -> float:
        """When a step admitted now would be answered: after the batch in flight, the full
        batches ahead of it, and its own (one more if it waits behind its episode's step).

        Its own batch also holds the steps that arrive until that batch starts (continuous
        batching takes everything pending): without them, a busy service predicted the wait of
        a batch it would not run and admitted steps it then answered late."""
        mb = self.config.max_batch
        start = max(now, self._batch_end, self._linger_until)
        full, rest = divmod(len(self._ready) + self._screened, mb)
        joining = min(self._rate * (start - now), self._joinable(now))
        own = min(rest + 1 + joining, mb)
        t = start + full * self.cost.high(mb) + self.cost.high(own)
        if behind:
            t += self.cost.high(1)
        return t

    def _lag(self) -> float:
        """The front's lag counts only while steps are queued: an idle engine answers a new
        step at once, whatever one slow body did to the event loop a moment ago."""
        return self.front_lag if self._queued or self._screened else 0.0

    def _mark_unsaturated(self, now: float) -> None:
        """A moment when a new step could be admitted (or nothing waited)."""
        self._last_unsaturated = now

    def saturated(self) -> bool:
        """Refusing without a break for `saturation_seconds`: a load balancer should look
        elsewhere (GET /health/ready turns false)."""
        with self._cv:
            idle = not self._ready and not self._queued
            if idle:
                return False
            return self.clock() - self._last_unsaturated > self.config.saturation_seconds

    def queue_depth(self) -> int:
        return self._queued
