"""The step engine: one scheduler for every transport, continuous batching, admission by wait.

HTTP and zenoh hand parsed, validated steps to `StepEngine.submit`, which answers with a future.
An inference worker thread takes everything pending (at most one step per episode: a later t of
the same episode waits behind its predecessor) and runs it as one batch: the filter's stages are
one onnxruntime call each for the whole batch (`SafetyFilter.step_batch`), then the answers are
encoded, the audit lines written in one write, the states committed, the batch taken off the
queue's count, and the futures resolved, in that order, so nothing after the commit can fail, no
acknowledged step is missing from the log, and no answered step still counts against admission.
There is no fixed wait when idle: a step that arrives to an idle engine starts at once, and what
arrives during a batch forms the next one. onnxruntime releases the GIL, so parsing and answering
on the event loop overlap the compute.

Overload is explicit: `submit` predicts how long the step would wait and take (the queue ahead of
it, at the batch cost the engine measures as it runs, bounded at a quantile of the recent batches'
times rather than their mean: `CostModel`) and refuses a step that would miss its deadline at once,
with 503 `overloaded` and no state touched, so the steps it admits keep theirs. The deadline is the
request's `deadline_ms`, else the service's default (the 15 Hz period), counted from the step's
admission: the queue is what admission controls. Time spent before it (reading and parsing the body)
is in the latency a robot sees and in the metrics, but a machine slowed by other work does not make
a lone robot's steps refusals.
"""

from __future__ import annotations

import collections
import itertools
import logging
import math
import threading
import time
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any

from service.audit import AuditLog
from service.core.filters import SafetyFilter
from service.core.state import NonFiniteOutputError, StepInput
from service.episodes import EpisodeStore, Plan
from service.ops.logs import RateLimitedLog
from service.ops.metrics import Metrics
from service.wire.codec import encode_body
from service.wire.errors import ProtocolError
from service.wire.names import JSON_TYPE
from service.wire.schema import StepRequest
from service.wire.validation import CheckedStep

log = logging.getLogger("skeptic.engine")

RATE_MEMORY = 0.5
"""Seconds over which the arrival rate is averaged (a few 15 Hz periods)."""

ACTIVE_MEMORY = 1.0
"""An episode that stepped within this many seconds may send another step into a lingering
batch; only such episodes, and none with a step already queued or in flight, are waited for."""


@dataclass(frozen=True)
class EngineConfig:
    max_batch: int = 64
    """Steps per batch at most: beyond it a batch's latency grows past what it saves."""
    deadline_ms: float = 1000.0 / 15.0
    """A step's deadline when its request names none: the 15 Hz control period."""
    slack_ms: float = 3.0
    """Kept free of a deadline for what follows the batch: sending the answer, the network."""
    max_queue: int = 4096
    """Steps admitted and unanswered at most, whatever the prediction says."""
    cost_quantile: float = 0.9
    """Admission predicts batch times at this quantile of the recent ones (`CostModel.high`);
    0 predicts their mean."""
    late_target: float = 0.005
    """Admission keeps this share of the steps it admits from being answered late
    (`LateGuard`); 0 turns the guard off."""
    late_cap_ms: float = 30.0
    """The guard's margin at most."""
    late_quiet_s: float = 1.0
    """After this long with no late answer the margin also halves every as long
    (`LateGuard`); 0: it falls only per answer in time."""
    saturation_seconds: float = 2.0
    """Refusing for this long without a break turns /health/ready false."""
    linger_ms: float = 12.0
    """Under load, how long the first step of a batch may wait for others to join it. A batch
    has a fixed cost (the network calls, the Python around them: 2 to 5 ms on the shipped
    bundles) whatever its size, so batches taken as soon as anything is pending (two steps at a
    time, at 24 Dubins robots) spent most of a core on that cost. The wait is taken only while
    the arrival rate says another step will come within it, never past a step's deadline, and
    never by a lone robot (15 Hz x 12 ms = 0.18 expected arrivals): an idle engine starts at
    once."""

    def __post_init__(self) -> None:
        if self.max_batch < 1:
            raise ValueError(f"max_batch must be >= 1, got {self.max_batch}")
        if not self.deadline_ms > 0:
            raise ValueError(f"deadline_ms must be > 0, got {self.deadline_ms}")
        if self.slack_ms < 0:
            raise ValueError(f"slack_ms must be >= 0, got {self.slack_ms}")
        if self.linger_ms < 0:
            raise ValueError(f"linger_ms must be >= 0, got {self.linger_ms}")
        if not 0 <= self.cost_quantile < 1:
            raise ValueError(f"cost_quantile must be in [0, 1), got {self.cost_quantile}")
        if self.max_queue < 1:
            raise ValueError(f"max_queue must be >= 1, got {self.max_queue}")
        if not 0 <= self.late_target < 1:
            raise ValueError(f"late_target must be in [0, 1), got {self.late_target}")
        if not self.late_cap_ms >= 0:
            raise ValueError(f"late_cap_ms must be >= 0, got {self.late_cap_ms}")
        if not self.late_quiet_s >= 0:
            raise ValueError(f"late_quiet_s must be >= 0, got {self.late_quiet_s}")


@dataclass(frozen=True)
class Answer:
    """An answered step: the response and its encoded body, ready to send."""

    response: dict[str, Any]
    body: bytes
    content_type: str
    deadline: float = math.inf
    """When it was due (the engine's clock); inf for a retry's stored answer."""


class OverloadedError(ProtocolError):
    """503 `overloaded`: refused before any work, with when to try again."""

    def __init__(self, message: str, retry_after: float) -> None:
        super().__init__(503, "overloaded", message)
        self.retry_after = retry_after


class CostModel:
    """A batch of n steps takes fixed + per_row * n seconds: a least-squares fit over the recent
    batches (exponentially forgotten), so the prediction follows the machine's load.

    The fit is a mean; admission needs a bound. On a saturated 2-core host the engine gets whatever
    CPU the event loops, the proxy and the other worker leave: batches of about 25 steps took 25 to
    38 ms at the median and 50 to 68 ms at the 99th percentile, and steps admitted on the mean were
    answered up to 49 ms after their prediction. `high(n)` scales the fit by the `quantile` of the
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
    sum of them, and on a saturated 2-core host the answers admitted at the edge of the budget
    still came late at a few in a hundred (1.8 to 2.3 % by the service's own clock), and a
    batch's last answers waited up to 10 ms more for the event loop to write them. Every answer
    sent (`StepEngine.delivered`) moves the margin up by `gain` if it was late and down by
    `gain * target` if not, so it settles where the late share is the target, and is 0 while
    nothing is late (an unsaturated service never refuses for it). Refused steps never answer,
    so they cannot hold it up; `cap` bounds it, so that a stalled host cannot make admission
    refuse all but an idle engine's steps. A stall makes a whole batch late at once and raises
    the margin to its cap in one go; per answer alone it then fell 2.5 us an answer, some 8 s
    at 64 robots of refusing what was no longer late. So after `quiet` seconds with no late
    answer it also halves every `quiet` seconds (measured at 128 robots: both overload targets
    in 5 of 6 runs at cap 30 ms with quiet 1 s, 3 of 6 at cap 20 without)."""

    def __init__(self, target: float = 0.005, gain: float = 0.0005, cap: float = 0.03,
                 quiet: float | None = 1.0) -> None:
        self.target = target
        self.gain = gain
        self.cap = cap
        self.quiet = quiet
        """With no late answer for this long, the margin also halves every `quiet` seconds:
        a stall's burst of late answers raises it at once, and per answer alone it took some
        8,000 answers in time to fall back."""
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


class _Job:
    __slots__ = ("arrival", "checked", "client", "deadline", "future", "reply_type", "req",
                 "started")

    def __init__(self, req: StepRequest, checked: CheckedStep, arrival: float,
                 reply_type: str, client: str | None, deadline: float = math.inf) -> None:
        self.client = client
        self.deadline = deadline
        """When the answer is due (the clock's time; admission's deadline)."""
        self.req = req
        self.checked = checked
        self.arrival = arrival
        self.reply_type = reply_type
        self.future: Future[Answer] = Future()
        self.started = 0.0


class StepEngine:
    def __init__(
        self,
        safety: SafetyFilter,
        store: EpisodeStore,
        *,
        bundle_name: str,
        bundle_version: str,
        bundle_digest: str = "",
        bundle_quality: str = "unknown",
        config: EngineConfig | None = None,
        audit: AuditLog | None = None,
        metrics: Metrics | None = None,
        clock: Callable[[], float] = time.perf_counter,
    ) -> None:
        self.safety = safety
        self.store = store
        self.bundle_name = bundle_name
        self.bundle_version = bundle_version
        self.bundle_digest = bundle_digest
        self.bundle_quality = bundle_quality
        """Every answer's diagnostics carry it, so a weak bundle is visible on the robot."""
        self.config = config or EngineConfig()
        self.worker: str | None = None
        """This worker's name in answers and audit lines (`owner`), beside each episode's
        epoch: so that of two workers' records of one step, the audit says which counts."""
        self.audit = audit
        self.metrics = metrics or Metrics()
        self.clock = clock
        self.cost = CostModel(quantile=self.config.cost_quantile)
        self.late = LateGuard(self.config.late_target, cap=self.config.late_cap_ms / 1e3,
                              quiet=self.config.late_quiet_s or None)
        self._log = RateLimitedLog(log)
        self._cv = threading.Condition()
        self._ready: collections.deque[_Job] = collections.deque()
        self._busy: dict[str, collections.deque[_Job]] = {}
        """Episodes with a step queued or in flight, and the later steps waiting behind it."""
        self._queued = 0
        self._screened = 0
        """Steps a front passed with `precheck(hold=True)` and has not submitted yet: they
        count as queued, or a burst screened before its parses would all pass the screen."""
        self._batch_end = 0.0
        self._last_unsaturated = clock()
        self.front_lag = 0.0
        """Seconds a request waits in front of the engine before it is submitted (the HTTP
        event loop's lag, measured by the app): admission counts it too."""
        self._worker: threading.Thread | None = None
        self.progressed_at = clock()
        """When the worker last finished a batch or found nothing to do (service.ops.watchdog)."""
        self._stopping = False
        self._idle = False
        """The worker waits for work (only then does a submit need to wake it)."""
        self._linger_until = 0.0
        """While the worker lets a batch gather (linger_ms), when it will start at the latest."""
        self._rate = 0.0
        self._rate_at = clock()
        """Steps arriving per second (exponentially forgotten over RATE_MEMORY seconds)."""
        self._seen: dict[str, float] = {}
        """Episode id -> its last admitted arrival, oldest first (ACTIVE_MEMORY)."""
        self._overlap_at = -math.inf
        """When a step last arrived while another was unanswered: clients that step
        concurrently. Without it within ACTIVE_MEMORY a batch never lingers: a client that
        steps its episodes one after another, each as soon as the last is answered, brings the
        rate and the active episodes of a fleet but never a step into a waiting batch."""

    # -- lifecycle -----------------------------------------------------------------------------

    def start(self) -> StepEngine:
        if self._worker is None:
            self._stopping = False
            self._worker = threading.Thread(target=self._run, name="skeptic-engine", daemon=True)
            self._worker.start()
        return self

    def stop(self, timeout: float = 10.0) -> None:
        """Answer what was admitted, then stop the worker."""
        with self._cv:
            self._stopping = True
            self._cv.notify_all()
        if self._worker is not None:
            self._worker.join(timeout)
            self._worker = None

    @property
    def running(self) -> bool:
        return self._worker is not None and self._worker.is_alive()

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
        job = _Job(req, checked, arrival, reply_type, client,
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
                    job.future.set_result(self._encode(stored, reply_type))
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

    # -- the worker ----------------------------------------------------------------------------

    def _linger(self, now: float) -> float:
        """Seconds the next batch should wait for more steps (under the lock; 0: start now).
        Only while another step is expected within the wait (the admitted rate, and no more
        than the episodes that could send one; steps seen overlapping lately), and never past
        what the batch's earliest deadline leaves after its own predicted cost."""
        cfg = self.config
        ready = self._ready
        if cfg.linger_ms <= 0 or not ready or len(ready) >= cfg.max_batch or self._stopping:
            return 0.0
        if now - self._overlap_at > ACTIVE_MEMORY:
            return 0.0
        rate = self._rate * math.exp(-max(now - self._rate_at, 0.0) / RATE_MEMORY)
        until = ready[0].arrival + cfg.linger_ms / 1e3
        expected = min(rate * (until - now), self._joinable(now))
        if expected < 1.0:
            return 0.0
        n = min(len(ready) + expected, cfg.max_batch)
        due = min(job.deadline for job in itertools.islice(ready, cfg.max_batch))
        until = min(until, due - self.cost.predict(n) - cfg.slack_ms / 1e3)
        return max(until - now, 0.0)

    def _run(self) -> None:
        while True:
            with self._cv:
                while True:
                    now = self.clock()
                    wait = self._linger(now)
                    if wait > 0:
                        self._linger_until = now + wait
                        self._idle = True
                        self._cv.wait(wait)
                        self._idle = False
                        self._linger_until = 0.0
                        continue
                    n = min(len(self._ready), self.config.max_batch)
                    batch = [self._ready.popleft() for _ in range(n)]
                    if batch or (self._stopping and not self._ready):
                        break
                    self._idle = True
                    self.progressed_at = self.clock()
                    self._cv.wait()
                    self._idle = False
                if not batch:
                    return
                n = len(batch)
                now = self.clock()
                self._batch_end = now + self.cost.high(n)
                if not self._ready:
                    self._mark_unsaturated(now)
            started = self.clock()
            outcomes: list[tuple[Future[Answer], Answer | ProtocolError]] = []
            try:
                outcomes = self._process(batch, started)
            except Exception:  # the worker never dies on a batch
                self._log("batch", "batch of %d steps failed", len(batch), exc_info=True)
                err = ProtocolError(500, "internal", "internal error; the episode was not changed")
                outcomes = [(job.future, err) for job in batch if not job.future.done()]
            finally:
                elapsed = self.clock() - started
                self.cost.observe(len(batch), elapsed)
                self.metrics.batch_spread.set(self.cost.spread)
                self.metrics.batch_seconds.observe(elapsed)
                self.metrics.batch_size.observe(len(batch))
                with self._cv:
                    for job in batch:
                        eid = job.req.episode_id
                        waiting = self._busy.get(eid)
                        if waiting:
                            self._ready.append(waiting.popleft())
                        else:
                            self._busy.pop(eid, None)
                    self._queued -= len(batch)
                    self.progressed_at = self.clock()
                    self._batch_end = 0.0
                    self.metrics.queue_depth.set(self._queued)
            # answered only once the batch has left the queue: a robot that steps as soon as it
            # is answered must not find its last step still counted ahead of its next one
            for fut, outcome in outcomes:
                if isinstance(outcome, Answer):
                    fut.set_result(outcome)
                else:
                    fut.set_exception(outcome)

    def _process(self, batch: list[_Job],
                 started: float) -> list[tuple[Future[Answer], Answer | ProtocolError]]:
        """Plan, step, log and commit one batch; returns each step's answer or refusal, which
        the worker hands out once the batch has left the queue."""
        store, m = self.store, self.metrics
        plans: list[Plan | ProtocolError] = []
        with store.lock:
            new = 0
            new_by_client: collections.Counter[str | None] = collections.Counter()
            for job in batch:
                job.started = started
                m.queue_wait.observe(started - job.arrival)
                try:
                    p = store.plan(job.req, pending_new=new, client=job.client,
                                   client_new=new_by_client[job.client])
                    new += int(p.is_new)
                    new_by_client[job.client] += int(p.is_new)
                    plans.append(p)
                except ProtocolError as e:
                    # kept without its traceback, whose frames (this one: the batch, its
                    # bodies) would make a cycle with the error that only the collector frees
                    plans.append(e.with_traceback(None))
            m.episodes_live.set(len(store))
        rows = [i for i, p in enumerate(plans) if isinstance(p, Plan) and p.retry is None]
        inputs = []
        for i in rows:
            p, c = plans[i], batch[i].checked
            assert isinstance(p, Plan)
            inputs.append(StepInput(p.episode.state, c.observation, c.nominal, p.episode.filter,
                                    anchor=p.anchor, executed=None if p.anchor else c.executed,
                                    age=p.age))
        results = self.safety.step_batch(inputs)

        answers: dict[int, Answer] = {}
        failures: dict[int, ProtocolError] = {}
        records: list[tuple[str, dict[str, Any]]] = []
        kept: list[tuple[int, Any]] = []
        for i, res in zip(rows, results, strict=True):
            job, p = batch[i], plans[i]
            assert isinstance(p, Plan)
            if isinstance(res, NonFiniteOutputError):
                failures[i] = ProtocolError(422, "non_finite_model_output", str(res),
                                            "observation")
                continue
            decision, state = res
            diagnostics = decision.diagnostics()
            diagnostics["bundle_quality"] = self.bundle_quality
            response = {
                "episode_id": job.req.episode_id,
                "t": job.req.t,
                "action": [float(x) for x in decision.action.reshape(-1)],
                "intervened": decision.intervened,
                "source": "safety" if decision.intervened else "nominal",
                "diagnostics": diagnostics,
                "restarted": p.restarted,
                "gap": p.gap,
                "latency_ms": (self.clock() - job.arrival) * 1e3,
                "bundle": self.bundle_name,
                "bundle_version": self.bundle_version,
                "bundle_digest": self.bundle_digest,
                "owner": self.worker,
                "epoch": p.episode.epoch,
            }
            try:
                answers[i] = self._encode(response, job.reply_type, job.deadline)
            except (ValueError, TypeError) as e:  # a number JSON cannot carry
                failures[i] = ProtocolError(422, "non_finite_model_output", str(e), None)
                continue
            c = job.checked
            if self.audit is not None:  # the audit line, only when there is a log to write
                fence = job.req.fence
                records.append((job.req.episode_id, {
                    "t": job.req.t,
                    "owner": self.worker,
                    "epoch": p.episode.epoch,
                    "fence": None if fence is None else [fence.owner, fence.epoch],
                    "nominal_action": [float(x) for x in c.nominal.reshape(-1)],
                    "executed_action": None if c.executed is None
                    else [float(x) for x in c.executed.reshape(-1)],
                    "obs_age": job.req.obs_age,
                    "err": decision.err,
                    "response": response,
                }))
            kept.append((i, (state, response, decision)))
        if self.audit is not None and records:
            try:
                self.audit.append_many(records)
            except OSError as e:
                self._log("audit", "audit log write failed: %s", e)
                for i, _ in kept:
                    answers.pop(i, None)
                    failures[i] = ProtocolError(503, "audit_unavailable",
                                                "the audit log cannot be written; not answered")
                kept = []
        with store.lock:  # commit: nothing below can fail
            for i, (state, response, decision) in kept:
                p = plans[i]
                assert isinstance(p, Plan)
                store.commit(p, batch[i].req.t, state, response, decision.intervened)
            m.episodes_live.set(len(store))
        counts: collections.Counter[tuple[str, str]] = collections.Counter()
        interventions: collections.Counter[str] = collections.Counter()
        for i, (_, response, decision) in kept:  # counters once per batch, not per step
            p = plans[i]
            assert isinstance(p, Plan)
            f = p.episode.filter
            counts[f, "restart" if p.restarted else "gap" if p.gap else "step"] += 1
            interventions[f] += int(decision.intervened)
            m.filter_children(f).radius.observe(response["diagnostics"]["radius"])
        for (f, kind), c in counts.items():
            m.steps.labels(f, kind).inc(c)
        for f, c in interventions.items():
            m.interventions.labels(f).inc(c)
        done = self.clock()
        outcomes: list[tuple[Future[Answer], Answer | ProtocolError]] = []
        for i, job in enumerate(batch):
            p = plans[i]
            if isinstance(p, ProtocolError):
                outcomes.append((job.future, p))
            elif i in failures:
                outcomes.append((job.future, failures[i]))
            elif p.retry is not None:
                outcomes.append((job.future, self._encode(p.retry, job.reply_type)))
            else:
                m.filter_children(p.episode.filter).latency.observe(done - job.arrival)
                outcomes.append((job.future, answers[i]))
        return outcomes

    @staticmethod
    def _encode(response: dict[str, Any], reply_type: str, deadline: float = math.inf) -> Answer:
        return Answer(response, encode_body(response, reply_type), reply_type, deadline)
