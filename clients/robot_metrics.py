"""A robot's own Prometheus metrics: what the service cannot label per robot, seen from the robot.

The service's metrics are never labelled by episode (ids are unbounded) and, in a fleet, a worker
serves whichever robots its shards hold, so "interventions and e_t of robot dubins-1" has no
bounded series there. Each robot process knows its own name, which is bounded by the fleet's
size and fixed for the process's life, and it alone sees its deadline misses (the answer came too
late and its fallback ran). So every driven robot exports `skeptic_robot_*{robot="NAME"}` on its
own port (`python -m clients.drive --metrics-port 9100`) and Prometheus scrapes each of them.
"""

from __future__ import annotations

import math
from collections.abc import Mapping
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from clients.records import EpisodeResult, StepRecord
    from clients.transport import Transport

_RTT_BUCKETS = (0.001, 0.002, 0.005, 0.01, 0.015, 0.02, 0.03, 0.05, 0.0667, 0.1, 0.25, 1.0)


class RobotMetrics:
    """A StepObserver (clients/episode.py) that counts one robot's steps for Prometheus."""

    def __init__(self, robot: str, port: int | None = None, bind: str = "127.0.0.1",
                 registry: Any | None = None) -> None:
        from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

        self.robot = robot
        self.registry = registry if registry is not None else CollectorRegistry()
        r, lab = self.registry, ["robot"]
        self.steps = Counter("skeptic_robot_steps_total", "Steps this robot sent", lab,
                             registry=r).labels(robot)
        self.interventions = Counter(
            "skeptic_robot_interventions_total", "Steps answered with the safety action", lab,
            registry=r).labels(robot)
        self.misses = Counter(
            "skeptic_robot_deadline_misses_total", "Answers later than the control period "
            "(the robot's fallback ran instead)", lab, registry=r).labels(robot)
        self.prediction_error = Gauge(
            "skeptic_robot_prediction_error", "The last step's e_t", lab, registry=r
        ).labels(robot)
        self.radius = Gauge("skeptic_robot_radius", "The last step's ACI radius", lab,
                            registry=r).labels(robot)
        self.value = Gauge("skeptic_robot_value", "The last step's V", lab,
                           registry=r).labels(robot)
        self.pessimistic = Gauge(
            "skeptic_robot_pessimistic_value", "The last step's V_bar (pessimistic filter)", lab,
            registry=r).labels(robot)
        self.rtt = Histogram("skeptic_robot_round_trip_seconds",
                             "Request to answer, as the robot measured it", lab,
                             buckets=_RTT_BUCKETS, registry=r).labels(robot)
        self.episodes = Counter("skeptic_robot_episodes_total", "Finished episodes by outcome",
                                ["robot", "outcome"], registry=r)
        self.url: str | None = None
        if port is not None:
            from prometheus_client import start_http_server

            start_http_server(port, addr=bind, registry=r)
            self.url = f"http://{bind}:{port}/metrics"

    def begin_episode(self, episode_id: str, seed: int) -> None:
        pass

    def step(self, request: Mapping[str, Any], response: Mapping[str, Any] | None,
             record: StepRecord, transport: Transport | None = None) -> None:
        self.steps.inc()
        if record.missed:
            self.misses.inc()
            return
        if record.intervened:
            self.interventions.inc()
        d = record.diagnostics
        for gauge, key in ((self.prediction_error, "prediction_error"), (self.radius, "radius"),
                           (self.value, "value"), (self.pessimistic, "pessimistic_value")):
            v = d.get(key)
            if v is not None:
                gauge.set(float(v))
        if not math.isnan(record.rtt_ms):
            self.rtt.observe(record.rtt_ms / 1000.0)

    def end_episode(self, result: EpisodeResult) -> None:
        self.episodes.labels(self.robot, result.outcome).inc()
