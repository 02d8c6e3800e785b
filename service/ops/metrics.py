"""Prometheus metrics of the filter. Never labelled by episode: ids are unbounded.

Latency is measured from a step's arrival (its body read) to its answer being ready, queue
included, because that is what a robot waits for; the batch's compute time is a metric of its own.
"""

from __future__ import annotations

from collections.abc import Callable, Collection, Iterator
from dataclasses import dataclass
from typing import Any

from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram, generate_latest
from prometheus_client.core import GaugeMetricFamily
from prometheus_client.registry import Collector

_LATENCY_BUCKETS = (0.0005, 0.001, 0.002, 0.004, 0.006, 0.008, 0.01, 0.015, 0.02, 0.03, 0.05,
                    0.0667, 0.1, 0.25, 1.0)
_RADIUS_BUCKETS = (0.0, 0.01, 0.05, 0.1, 0.25, 0.5, 1.0, 2.0, 4.0, 8.0)
_BATCH_BUCKETS = (1, 2, 4, 8, 16, 32, 64, 128, 256)
_GC_BUCKETS = (0.0001, 0.0005, 0.001, 0.002, 0.005, 0.01, 0.02, 0.05, 0.1, 0.25)


SHARD_OWNED_HELP = ("1 for each shard this fleet worker serves, 0 for the others: summed over "
                    "the workers, every shard should count 1 (0: orphaned, 2: served twice)")


class _ShardOwners(Collector):
    """skeptic_fleet_shard_owned{shard}, read at scrape time from the fleet controller: set on
    every move instead, it would go stale wherever ownership changes outside a tick (a
    watchdog's withdrawal runs while the worker thread that ticks is stuck)."""

    def __init__(self, owned: Callable[[], Collection[int]], shards: int) -> None:
        self.owned, self.shards = owned, shards

    def describe(self) -> Iterator[GaugeMetricFamily]:
        yield GaugeMetricFamily("skeptic_fleet_shard_owned", SHARD_OWNED_HELP, labels=["shard"])

    def collect(self) -> Iterator[GaugeMetricFamily]:
        mine = frozenset(self.owned())
        g = GaugeMetricFamily("skeptic_fleet_shard_owned", SHARD_OWNED_HELP, labels=["shard"])
        for k in range(self.shards):
            g.add_metric([str(k)], 1.0 if k in mine else 0.0)
        yield g


@dataclass(frozen=True)
class _FilterChildren:
    latency: Any
    radius: Any


class Metrics:
    def __init__(self, registry: CollectorRegistry | None = None) -> None:
        self.registry = registry or CollectorRegistry()
        self._children: dict[str, _FilterChildren] = {}
        self._labelled: dict[tuple[str, str], Any] = {}
        r = self.registry
        self.step_latency = Histogram(
            "skeptic_step_latency_seconds",
            "Time from a step's arrival to its answer, queue included", ["filter"],
            buckets=_LATENCY_BUCKETS, registry=r,
        )
        self.queue_wait = Histogram(
            "skeptic_queue_wait_seconds", "Time a step waited before its batch started",
            buckets=_LATENCY_BUCKETS, registry=r,
        )
        self.batch_seconds = Histogram(
            "skeptic_batch_seconds", "Compute time of one batch (all stages, audit write)",
            buckets=_LATENCY_BUCKETS, registry=r,
        )
        self.batch_size = Histogram(
            "skeptic_batch_size", "Steps per batch", buckets=_BATCH_BUCKETS, registry=r,
        )
        self.queue_depth = Gauge(
            "skeptic_queue_depth", "Steps admitted and not yet answered", registry=r,
        )
        self.admission_margin = Gauge(
            "skeptic_admission_margin_seconds",
            "Taken off every step's budget by admission, learnt from late answers (LateGuard)",
            registry=r,
        )
        self.batch_spread = Gauge(
            "skeptic_batch_time_spread",
            "Admission's bound on batch times over their mean fit (a quantile of the recent "
            "measured / predicted ratios, at least 1): how noisy the host is",
            registry=r,
        )
        self.refusals = Counter(
            "skeptic_refusals_total", "Steps refused before any work, by cause", ["cause"],
            registry=r,
        )
        self.steps = Counter(
            "skeptic_steps_total", "Answered steps", ["filter", "kind"], registry=r
        )
        self.interventions = Counter(
            "skeptic_interventions_total", "Steps that returned the safety action", ["filter"],
            registry=r,
        )
        self.radius = Histogram(
            "skeptic_radius", "ACI uncertainty radius used by a decision", ["filter"],
            buckets=_RADIUS_BUCKETS, registry=r,
        )
        self.errors = Counter(
            "skeptic_request_errors_total", "Refused requests", ["code"], registry=r
        )
        self.http_steps = Counter(
            "skeptic_http_steps_total", "POST /step requests by the way HTTP answered them "
            "(fast: from the parser's callbacks; asgi: uvicorn's ASGI path)", ["path"],
            registry=r)
        self.http_fast = self.http_steps.labels("fast")
        self.http_asgi = self.http_steps.labels("asgi")
        self.gc_pause = Histogram(
            "skeptic_gc_pause_seconds", "Cyclic garbage collections (every thread waits for "
            "one), by generation", ["generation"], buckets=_GC_BUCKETS, registry=r)
        self.episodes_live = Gauge("skeptic_episodes_live", "Episodes held in memory", registry=r)
        self.evictions = Counter(
            "skeptic_episodes_evicted_total", "Episodes evicted after their TTL", registry=r
        )
        self.fleet_shards = Gauge(
            "skeptic_fleet_shards", "Shards this fleet worker serves", registry=r)
        self.fleet_members = Gauge(
            "skeptic_fleet_members", "Live workers this fleet worker sees, itself included",
            registry=r)
        self.fleet_moves = Counter(
            "skeptic_fleet_shard_moves_total", "Shards this worker started (in) or stopped "
            "(out) serving", ["direction"], registry=r)

    def watch_shards(self, owned: Callable[[], Collection[int]], shards: int) -> None:
        """Export which of the fleet's `shards` this worker owns, as `owned()` says at each
        scrape: one series per shard, bounded by the fleet's fixed shard count."""
        self.registry.register(_ShardOwners(owned, shards))

    def bundle(self, name: str, version: str, quality: str) -> None:
        """The loaded bundle and its held-out quality verdict (usable, weak or unknown), as an
        info-style gauge: a dashboard shows a weak bundle in red without parsing /model."""
        Gauge("skeptic_bundle_info", "The bundle served (value 1) and its quality verdict",
              ["name", "version", "quality"], registry=self.registry).labels(
                  name, version, quality).set(1)
        Gauge("skeptic_bundle_weak", "1 when the served bundle's quality verdict is weak",
              registry=self.registry).set(1.0 if quality == "weak" else 0.0)

    def filter_children(self, name: str) -> _FilterChildren:
        """A filter's labelled histograms, looked up once (a `labels()` call per step was a
        measurable share of a batch's Python)."""
        c = self._children.get(name)
        if c is None:
            c = self._children[name] = _FilterChildren(self.step_latency.labels(name),
                                                       self.radius.labels(name))
        return c

    def error(self, code: str) -> None:
        """One refused request, by its wire code."""
        self._child("errors", code).inc()

    def refused(self, cause: str) -> None:
        """One step refused by admission (or a transport's queue), by cause."""
        self._child("refusals", cause).inc()

    def _child(self, counter: str, label: str) -> Any:
        """A counter's child, looked up once: at overload every other step is refused, and
        `labels()` costs a few microseconds of the event loop's time each."""
        c = self._labelled.get((counter, label))
        if c is None:
            c = self._labelled[(counter, label)] = getattr(self, counter).labels(label)
        return c

    def render(self) -> bytes:
        return generate_latest(self.registry)
