"""The batch runner: plan, step, log and commit one batch of admitted steps.

Each batch goes through the filter's stages as one onnxruntime call each for the whole batch
(`SafetyFilter.step_batch`), then its answers are encoded, its audit lines written in one write
and its episodes' states committed, in that order: nothing after the commit can fail, and no
acknowledged step is missing from the audit log (a batch whose lines cannot be written is refused
with 503 `audit_unavailable`, its episodes unchanged). A step the store refuses, or whose row of
the batch fails, is refused alone.
"""

from __future__ import annotations

import collections
import math
from collections.abc import Callable
from concurrent.futures import Future
from dataclasses import dataclass
from typing import Any

from service.core.filters import SafetyFilter
from service.core.state import NonFiniteOutputError, StepInput
from service.engine.audit import AuditLog
from service.engine.episodes import EpisodeStore, Plan
from service.ops.metrics import Metrics
from service.wire.codec import encode_body
from service.wire.errors import ProtocolError
from service.wire.step_codec import StepRequest
from service.wire.validation import CheckedStep


@dataclass(frozen=True)
class Answer:
    """An answered step: the response and its encoded body, ready to send."""

    response: dict[str, Any]
    body: bytes
    content_type: str
    deadline: float = math.inf
    """When it was due (the engine's clock); inf for a retry's stored answer."""


class Job:
    """One admitted step, from its submit to its answer (the future)."""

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


def encode_answer(response: dict[str, Any], reply_type: str,
                  deadline: float = math.inf) -> Answer:
    return Answer(response, encode_body(response, reply_type), reply_type, deadline)


class Runner:
    """The step engine's batch runner (a part of `StepEngine`, which holds the state below)."""

    safety: SafetyFilter
    store: EpisodeStore
    audit: AuditLog | None
    metrics: Metrics
    clock: Callable[[], float]
    bundle_name: str
    bundle_version: str
    bundle_digest: str
    bundle_quality: str
    worker: str | None
    _log: Callable[..., None]

    def _process(self, batch: list[Job],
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
                answers[i] = encode_answer(response, job.reply_type, job.deadline)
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
                outcomes.append((job.future, encode_answer(p.retry, job.reply_type)))
            else:
                m.filter_children(p.episode.filter).latency.observe(done - job.arrival)
                outcomes.append((job.future, answers[i]))
        return outcomes
