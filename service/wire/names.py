"""The wire's names, defined once: HTTP routes, zenoh key expressions, media types, id patterns.

The service and the clients both import this module (it imports nothing, not even numpy), so a
route or a key renamed here is renamed on both sides of the wire.
"""

from __future__ import annotations

import hashlib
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
EPISODE_HEADER = "X-Episode-Id"
"""Set by HTTP clients on every request about one episode (POST /step, /episodes/{id}/...), to
the episode id: a proxy routes on it by consistent hashing without parsing the body (docker/nginx/).
The service answers from the body alone; the header is only the proxy's."""
UPSTREAM_HEADER = "X-Skeptic-Upstream"
"""Added by the proxy to each answer: the worker (address) that served it, for operators."""
HEALTH_PREFIX = "/health/"
"""Routes under this prefix never need a token (load balancers probe them)."""

KEY_ROOT = "skeptic"
ANY_ROBOT = "*"
"""A service's key space for every robot: skeptic/*/... (one zenoh chunk wildcard)."""
FLEET_ROOT = f"{KEY_ROOT}/fleet"
NUM_SHARDS = 64
"""Robots of a fleet map to this many shards (`shard_of`); workers own shards, not robots. Fixed
for the life of a fleet: clients and workers must agree on it, and changing it moves every robot.
64 spreads a fleet evenly over up to ~16 workers and keeps a worker's declarations few."""
FLEET_PATTERN = ROBOT_PATTERN
"""A fleet's name is one key chunk, like a robot's."""


def shard_of(robot: str, shards: int = NUM_SHARDS) -> int:
    """The shard of a robot: a stable hash of its name (blake2b, not Python's salted hash()),
    the same in every process, on every machine, in every version."""
    digest = hashlib.blake2b(robot.encode(), digest_size=8).digest()
    return int.from_bytes(digest, "big") % shards


def fleet_prefix(fleet: str) -> str:
    """skeptic/fleet/<fleet>: the root of one fleet's data keys and liveliness tokens."""
    if not re.fullmatch(FLEET_PATTERN, fleet):
        raise ValueError(f"fleet name {fleet!r} is not 1 to 64 of [A-Za-z0-9_.-]")
    return f"{FLEET_ROOT}/{fleet}"


def shard_base(fleet: str, shard: int | str) -> str:
    """skeptic/fleet/<fleet>/shard/<k>: the keys of every robot of shard k live below it."""
    return f"{fleet_prefix(fleet)}/shard/{shard}"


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

    @classmethod
    def in_fleet(cls, fleet: str, robot: str, shards: int = NUM_SHARDS) -> Keys:
        """One robot's keys in a sharded fleet: skeptic/fleet/<fleet>/shard/<k>/<robot>/...,
        k = shard_of(robot). The client computes k itself, so zenoh routes each request to the
        one worker that declared shard k (docs/deploy.md)."""
        if not re.fullmatch(ROBOT_PATTERN, robot):
            raise ValueError(f"robot name {robot!r} is not 1 to 64 of [A-Za-z0-9_.-]")
        return cls._at(f"{shard_base(fleet, shard_of(robot, shards))}/{robot}", robot)

    @classmethod
    def for_shard(cls, fleet: str, shard: int) -> Keys:
        """The wildcard keys of every robot of one shard (what its owner declares)."""
        return cls._at(f"{shard_base(fleet, shard)}/{ANY_ROBOT}", ANY_ROBOT)

    @classmethod
    def _at(cls, base: str, robot: str) -> Keys:
        return cls(robot=robot, step=f"{base}/step", request=f"{base}/request",
                   action=f"{base}/action", diagnostics=f"{base}/diagnostics",
                   model=f"{base}/model", health=f"{base}/health", episodes=f"{base}/episodes")

    @property
    def base(self) -> str:
        """The key space's root (the step key without its last chunk)."""
        return self.step.rsplit("/", 1)[0]

    @property
    def wildcard(self) -> bool:
        return self.robot == ANY_ROBOT


def _robot_index(parts: list[str]) -> int:
    if len(parts) >= 7 and f"{parts[0]}/{parts[1]}" == FLEET_ROOT and parts[3] == "shard":
        return 5
    if len(parts) >= 3 and parts[0] == KEY_ROOT:
        return 1
    raise ValueError(f"{'/'.join(parts)!r} is not a key of skeptic/<robot>/... nor of "
                     f"{FLEET_ROOT}/<fleet>/shard/<k>/<robot>/...")


def robot_of(key: str) -> str:
    """The robot chunk of a concrete key skeptic/<robot>/... or of a fleet's key."""
    parts = key.split("/")
    return parts[_robot_index(parts)]


def base_of(key: str) -> str:
    """The robot's key space root of a concrete key: skeptic/<robot>, or the fleet's
    skeptic/fleet/<fleet>/shard/<k>/<robot>."""
    parts = key.split("/")
    return "/".join(parts[:_robot_index(parts) + 1])


def shard_in(key: str) -> int | None:
    """The shard chunk of a fleet key (None for a key of skeptic/<robot>/...)."""
    parts = key.split("/")
    if _robot_index(parts) != 5 or not parts[4].isdigit():
        return None
    return int(parts[4])
