"""The wire's names, defined once: HTTP routes, zenoh key expressions, media types, id patterns.

The service and the clients both import this module (it imports nothing, not even numpy), so a
route or a key renamed here is renamed on both sides of the wire.
"""

from __future__ import annotations

import re
from dataclasses import dataclass

JSON_TYPE = "application/json"
MSGPACK_TYPE = "application/msgpack"

EPISODE_ID_PATTERN = r"^[A-Za-z0-9_.-]{1,64}$"
"""Client-chosen episode ids: 1 to 64 of [A-Za-z0-9_.-]."""
ROBOT_PATTERN = r"^[A-Za-z0-9_.-]{1,64}$"
"""One zenoh key-expression chunk: no '/', and none of zenoh's wildcard or verbatim characters."""

ROUTE_STEP = "/step"
ROUTE_MODEL = "/model"
ROUTE_LIVE = "/health/live"
ROUTE_READY = "/health/ready"
ROUTE_METRICS = "/metrics"
ROUTE_EPISODE = "/episodes/{episode_id}"
ROUTE_EPISODE_END = "/episodes/{episode_id}/end"
ROUTE_IMAGINATION = "/episodes/{episode_id}/imagination"
SECRET_HEADER = "X-Episode-Secret"
"""Carries an episode's secret on GET /episodes/{id}, its imagination and its end."""
HEALTH_PREFIX = "/health/"
"""Routes under this prefix never need a token (load balancers probe them)."""

KEY_ROOT = "skeptic"
ANY_ROBOT = "*"
"""A service's key space for every robot: skeptic/*/... (one zenoh chunk wildcard)."""


def episode_route(episode_id: str, end: bool = False) -> str:
    """`/episodes/<id>` or `/episodes/<id>/end` for one episode."""
    return (ROUTE_EPISODE_END if end else ROUTE_EPISODE).format(episode_id=episode_id)


@dataclass(frozen=True)
class Keys:
    """The zenoh key expressions of one robot's key space, skeptic/<robot>/... (no leading slash).

    step:        queryable, a StepRequest in and the StepResponse (or an error reply) out
    request:     subscribed by the service, a StepRequest (the 15 Hz pub/sub path)
    action:      published by the service, the answer (or error body) of each request
    diagnostics: published by the service, every answer's diagnostics (JSON)
    model:       queryable, what GET /model answers
    health:      queryable, what GET /health/ready answers
    episodes:    prefix of the queryables <episodes>/<id> and <episodes>/<id>/end
    """

    robot: str
    step: str
    request: str
    action: str
    diagnostics: str
    model: str
    health: str
    episodes: str

    @classmethod
    def for_robot(cls, robot: str) -> Keys:
        """One robot's keys, or with `ANY_ROBOT` the wildcard keys a fleet service declares."""
        if robot != ANY_ROBOT and not re.fullmatch(ROBOT_PATTERN, robot):
            raise ValueError(f"robot name {robot!r} is not 1 to 64 of [A-Za-z0-9_.-] (or '*')")
        base = f"{KEY_ROOT}/{robot}"
        return cls(robot=robot, step=f"{base}/step", request=f"{base}/request",
                   action=f"{base}/action", diagnostics=f"{base}/diagnostics",
                   model=f"{base}/model", health=f"{base}/health", episodes=f"{base}/episodes")

    def episode(self, episode_id: str, end: bool = False) -> str:
        return f"{self.episodes}/{episode_id}" + ("/end" if end else "")

    @property
    def wildcard(self) -> bool:
        return self.robot == ANY_ROBOT


def robot_of(key: str) -> str:
    """The robot chunk of a concrete key skeptic/<robot>/..."""
    parts = key.split("/")
    if len(parts) < 3 or parts[0] != KEY_ROOT:
        raise ValueError(f"{key!r} is not a key of the skeptic/<robot>/... space")
    return parts[1]
