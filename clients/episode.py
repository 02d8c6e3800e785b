"""The episode loop: drive an adapter's episodes through any Transport, one RateLoop tick a step.

The simulator side (privileged state, nominal controller, outcome labels) stays with the adapter;
the service only ever sees what a real robot would send: the observation, the nominal action and
the step index.
"""

from __future__ import annotations

import math
import sys
import uuid
from collections.abc import Callable, Mapping
from typing import Any, Protocol, TextIO

import numpy as np

from clients.adapters import EnvAdapter
from clients.http import HttpClient
from clients.records import EpisodeResult, RunResult, StepRecord
from clients.transport import HttpTransport, RateLoop, Transport


def episode_id(env: str, filter: str, seed: int) -> str:
    """Unique per run, so that a rerun against a live service never collides with old state."""
    return f"{env}-{filter}-s{seed}-{uuid.uuid4().hex[:6]}"


Client = HttpClient | Transport


class StepObserver(Protocol):
    """Sees each step of a driven episode as it happens (clients/rerun_view.py records them)."""

    def begin_episode(self, episode_id: str, seed: int) -> None: ...

    def step(self, request: Mapping[str, Any], response: Mapping[str, Any] | None,
             record: StepRecord, transport: Transport | None = None) -> None: ...

    def end_episode(self, result: EpisodeResult) -> None: ...


class Observers:
    """Several StepObservers as one (the Rerun view and the robot's own metrics)."""

    def __init__(self, *observers: StepObserver) -> None:
        self.observers = observers

    def begin_episode(self, episode_id: str, seed: int) -> None:
        for o in self.observers:
            o.begin_episode(episode_id, seed)

    def step(self, request: Mapping[str, Any], response: Mapping[str, Any] | None,
             record: StepRecord, transport: Transport | None = None) -> None:
        for o in self.observers:
            o.step(request, response, record, transport)

    def end_episode(self, result: EpisodeResult) -> None:
        for o in self.observers:
            o.end_episode(result)


def as_transport(client: Client) -> Transport:
    """The Transport interface over a bare HttpClient (what older callers pass)."""
    return client if isinstance(client, Transport) else HttpTransport(client)


def run_episode(
    client: Client, adapter: EnvAdapter, filter: str, seed: int,
    warn: Callable[[str], None] | None = None, *, loop: RateLoop | None = None,
    observer: StepObserver | None = None,
) -> EpisodeResult:
    """Drive one episode to its outcome: nominal from the privileged state, action from the
    service (or the loop's fallback on a missed deadline), applied to the simulator; then end
    the episode on the service. Without a loop: as fast as the service answers."""
    own = loop is None
    if loop is None:
        loop = RateLoop(as_transport(client), rate_hz=None)
    eid = episode_id(adapter.name, filter, seed)
    cur = adapter.reset(seed)
    start = cur.state.tolist()
    records: list[StepRecord] = []
    min_margin = cur.margin
    misses0 = loop.stats.deadline_misses
    loop.begin_episode()
    if observer is not None:
        observer.begin_episode(eid, seed)
    t = 0
    while cur.outcome is None:
        nominal = adapter.nominal(cur.state)
        request = {"episode_id": eid, "t": t, "observation": adapter.observation(cur.obs),
                   "nominal_action": nominal, "filter": filter}
        age = adapter.observation_age()
        if age is not None:
            request["obs_age"] = age
        tick = loop.step(request)
        r = tick.response
        if warn is not None and r is not None:
            _check_response(r, eid, t, filter, warn)
        action = np.asarray(tick.action, dtype=np.float64)
        nxt = adapter.step(action)
        records.append(StepRecord(
            t=t, state=cur.state.tolist(), next_state=nxt.state.tolist(),
            nominal=nominal.tolist(), action=action.tolist(),
            intervened=bool(r["intervened"]) if r else False,
            source=str(r["source"]) if r else "fallback",
            diagnostics=dict(r["diagnostics"]) if r else {}, in_zone=cur.in_zone,
            margin=cur.margin, latency_ms=float(r.get("latency_ms", math.nan)) if r else math.nan,
            rtt_ms=math.nan if tick.latency_ms is None else tick.latency_ms, missed=tick.missed,
        ))
        if observer is not None:
            observer.step(request, r, records[-1], loop.transport)
        min_margin = min(min_margin, nxt.margin)
        cur = nxt
        t += 1
    summary = loop.end_episode(eid)
    if own:
        _close_wrapper(loop.transport, client)
    misses = loop.stats.deadline_misses - misses0
    interventions = sum(r.intervened for r in records)
    if warn is not None and not misses and summary.get("interventions") != interventions:
        warn(f"{eid}: service counts {summary.get('interventions')} interventions, "
             f"the client saw {interventions}")
    first = next((r.t for r in records if r.intervened), None)
    assert cur.outcome is not None
    result = EpisodeResult(seed=seed, episode_id=eid, outcome=cur.outcome, steps=len(records),
                           interventions=interventions, first_intervention=first,
                           min_margin=min_margin, start=start, records=records, summary=summary,
                           deadline_misses=misses)
    if observer is not None:
        observer.end_episode(result)
    return result


def _close_wrapper(transport: Transport, client: Client) -> None:
    """Close a wrapper made here around the caller's client (not the client itself)."""
    if transport is not client:
        transport.close()


def _check_response(r: dict[str, Any], eid: str, t: int, filter: str,
                    warn: Callable[[str], None]) -> None:
    """Flag answers that contradict the request (the runner still follows the service)."""
    d = r["diagnostics"]
    if r["episode_id"] != eid or r["t"] != t:
        warn(f"{eid} t={t}: answer is for {r['episode_id']} t={r['t']}")
    if d["filter"] != filter:
        warn(f"{eid} t={t}: asked for filter {filter}, service ran {d['filter']}")
    if r.get("restarted") or r.get("gap"):
        warn(f"{eid} t={t}: restarted={r.get('restarted')} gap={r.get('gap')}")
    if (r["source"] == "safety") != bool(r["intervened"]):
        warn(f"{eid} t={t}: source {r['source']} but intervened={r['intervened']}")



def run_filter(
    client: Client, adapter: EnvAdapter, filter: str, episodes: int, seed: int,
    bundle: dict[str, Any], out: TextIO | None = None, max_steps: int | None = None,
    *, rate: float | None = None, fallback: str = "hold", observer: StepObserver | None = None,
) -> RunResult:
    """Episodes seed, seed+1, ...: every filter meets the same starts. With `rate`, a
    RateLoop keeps the control rate and applies `fallback` on missed deadlines."""
    transport = as_transport(client)
    loop = RateLoop(transport, rate_hz=rate, fallback=fallback)
    result = RunResult(env=adapter.name, filter=filter, condition=adapter.condition(), seed=seed,
                       slip=adapter.shift(), bundle=bundle, episodes=[], max_steps=max_steps,
                       transport=transport.name)

    def warn(msg: str) -> None:
        print(f"warning: {msg}", file=sys.stderr)

    try:
        for i in range(episodes):
            ep = run_episode(transport, adapter, filter, seed + i, warn=warn, loop=loop,
                             observer=observer)
            result.episodes.append(ep)
            if out is not None:
                fi = ep.first_intervention
                first = "" if fi is None else f" (first at t={fi})"
                missed = f", {ep.deadline_misses} missed deadlines" if rate else ""
                print(f"[{filter} {result.condition}] episode {i + 1}/{episodes} seed {ep.seed}: "
                      f"{ep.outcome:<12} {ep.steps:>4} steps, {ep.interventions:>3} interventions"
                      f"{first}, min margin {ep.min_margin:+.3f}{missed}", file=out, flush=True)
    finally:
        result.loop = loop.stats.to_json()
        _close_wrapper(transport, client)
    return result
