"""Which worker owns which shard: rendezvous (highest random weight) hashing, pure functions.

A robot's shard is `service.wire.names.shard_of(robot)` (a stable hash, fixed NUM_SHARDS). A shard's
owner is, among the live workers, the one with the highest weight blake2b(shard, worker): every
process that sees the same live set computes the same owner without talking to the others, and
when one of N workers leaves only its own shards move (each to the worker with the next highest
weight), about 1/N of them; a worker that joins takes about 1/(N+1), from every other worker a
little. That minimal movement is why rendezvous hashing rather than shard = hash % N.

Views of the live set can differ for a moment (liveliness news travels), so owning is a claim
(`service.fronts.fleet`): a worker serves a shard only once it holds the shard's claim and no
other live worker does. `moves` says what to claim and release given one worker's view;
conflicting claims are settled by the same weight (`winner`), which needs no agreement on the live
set.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass

from service.wire.names import NUM_SHARDS


def weight(shard: int, worker: str) -> int:
    """The rendezvous weight of (shard, worker): 64 bits of blake2b, the same everywhere."""
    digest = hashlib.blake2b(f"{shard}/{worker}".encode(), digest_size=8).digest()
    return int.from_bytes(digest, "big")


def winner(shard: int, workers: Iterable[str]) -> str | None:
    """The worker of `workers` with the highest weight for `shard` (ties by name); None if none."""
    best: tuple[int, str] | None = None
    for w in workers:
        key = (weight(shard, w), w)
        if best is None or key > best:
            best = key
    return None if best is None else best[1]


def assignment(workers: Iterable[str], shards: int = NUM_SHARDS) -> dict[int, str]:
    """Every shard's owner among the live `workers` (empty without workers)."""
    live = sorted(set(workers))
    if not live:
        return {}
    return {k: winner(k, live) for k in range(shards)}  # type: ignore[misc]


def owned(worker: str, workers: Iterable[str], shards: int = NUM_SHARDS) -> frozenset[int]:
    """The shards `worker` owns when `workers` are live (it counts itself in)."""
    live = {*workers, worker}
    return frozenset(k for k in range(shards) if winner(k, live) == worker)


@dataclass(frozen=True)
class Moves:
    """What one worker should do now."""

    claim: frozenset[int]
    """Shards it should own, that no other worker claims: claim them (serve after settling)."""
    release: frozenset[int]
    """Shards it holds but should not: stop serving them, then drop the claim."""
    waiting: frozenset[int]
    """Shards it should own but another worker still claims: wait for that claim to go."""


def moves(me: str, members: Iterable[str], claims: Mapping[int, Iterable[str]],
          held: Iterable[int], shards: int = NUM_SHARDS) -> Moves:
    """Given `me`'s view (live `members`, the other workers' claims per shard, the shards `me`
    holds), what to claim and release. A shard held by `me` that another claimant out-weighs is
    released too: two claims of one shard are settled by weight, whatever each view says."""
    want = owned(me, members, shards)
    mine = frozenset(held)
    others = {k: {w for w in ws if w != me} for k, ws in claims.items()}
    claim = frozenset(k for k in want - mine if not others.get(k))
    waiting = frozenset(k for k in want - mine if others.get(k))
    outweighed = frozenset(k for k in mine if others.get(k)
                           and winner(k, {*others[k], me}) != me)
    return Moves(claim=claim, release=(mine - want) | outweighed, waiting=waiting)
