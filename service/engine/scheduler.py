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

Overload is explicit (service/engine/admission.py): a step that would miss its deadline is
refused at once, with 503 `overloaded` and no state touched. The batch itself is run by
service/engine/runner.py; this module is the worker that takes the batches (`StepEngine._run`)
and the engine's state, which its admission and its runner share under one lock.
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

from service.core.filters import SafetyFilter
from service.engine.admission import Admission
from service.engine.audit import AuditLog
from service.engine.config import ACTIVE_MEMORY, RATE_MEMORY, EngineConfig
from service.engine.cost import CostModel, LateGuard
from service.engine.episodes import EpisodeStore
from service.engine.runner import Answer, Job, Runner
from service.ops.logs import RateLimitedLog
from service.ops.metrics import Metrics
from service.wire.errors import ProtocolError

log = logging.getLogger("skeptic.engine")


class StepEngine(Admission, Runner):
    """The engine: its admission (service/engine/admission.py), its runner
    (service/engine/runner.py) and the worker thread that schedules batches, here."""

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
        self._ready: collections.deque[Job] = collections.deque()
        self._busy: dict[str, collections.deque[Job]] = {}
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
