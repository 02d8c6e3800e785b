"""Shard ownership is a pure function of the live set, and moves little when the set changes."""

from __future__ import annotations

import random

import pytest

from service.fronts.shards import assignment, moves, owned, weight, winner
from service.wire.names import NUM_SHARDS, Keys, base_of, robot_of, shard_in, shard_of

WORKERS = [f"w{i}" for i in range(5)]


def test_a_robot_s_shard_is_a_stable_hash_of_its_name() -> None:
    # blake2b, not Python's salted hash(): the same value in every process and version
    got = {shard_of(f"r{i}") for i in range(2000)}
    assert got == set(range(NUM_SHARDS))  # every shard is used
    import hashlib

    want = int.from_bytes(hashlib.blake2b(b"r0", digest_size=8).digest(), "big") % NUM_SHARDS
    assert shard_of("r0") == want


def test_the_same_live_set_gives_the_same_owner_whatever_the_order() -> None:
    a = assignment(WORKERS)
    shuffled = WORKERS[:]
    random.Random(0).shuffle(shuffled)
    assert assignment(shuffled) == a
    assert assignment([*WORKERS, "w0"]) == a
    assert set(a) == set(range(NUM_SHARDS))
    for w in WORKERS:
        assert owned(w, WORKERS) == frozenset(k for k, o in a.items() if o == w)
    assert assignment([]) == {}


def test_every_worker_gets_a_fair_part() -> None:
    counts = {w: len(owned(w, WORKERS, 4096)) for w in WORKERS}
    assert all(abs(c - 4096 / 5) < 0.15 * 4096 / 5 for c in counts.values()), counts


@pytest.mark.parametrize("n", [2, 3, 5, 8])
def test_when_a_worker_leaves_only_its_shards_move(n: int) -> None:
    shards = 4096
    live = [f"w{i}" for i in range(n)]
    before = assignment(live, shards)
    gone = live[n // 2]
    after = assignment([w for w in live if w != gone], shards)
    moved = {k for k in before if before[k] != after[k]}
    assert moved == {k for k, o in before.items() if o == gone}
    assert abs(len(moved) / shards - 1 / n) < 0.25 / n


@pytest.mark.parametrize("n", [1, 2, 4, 7])
def test_a_joining_worker_takes_about_one_in_n_plus_one_from_the_others(n: int) -> None:
    shards = 4096
    live = [f"w{i}" for i in range(n)]
    before = assignment(live, shards)
    after = assignment([*live, "new"], shards)
    moved = {k for k in before if before[k] != after[k]}
    assert all(after[k] == "new" for k in moved)  # nothing moves between the old workers
    assert abs(len(moved) / shards - 1 / (n + 1)) < 0.25 / (n + 1)


def test_a_claim_waits_for_the_previous_owner_and_conflicts_settle_by_weight() -> None:
    live = ["a", "b"]
    k = min(owned("b", live))
    # b should own k, but a still claims it: b waits; a, seeing b, releases it
    m = moves("b", live, {k: {"a"}}, held=set())
    assert k in m.waiting and k not in m.claim
    assert k in moves("a", live, {k: {"a"}}, held={k}).release
    # once a's claim is gone, b claims
    assert k in moves("b", live, {}, held=set()).claim
    # two claims at once (views differed): the lower weight gives way, whatever its view says
    hi = winner(k, ["a", "b"])
    lo = "a" if hi == "b" else "b"
    assert weight(k, hi) > weight(k, lo)
    assert k in moves(lo, [lo], {k: {hi, lo}}, held={k}).release
    assert k not in moves(hi, [hi], {k: {hi, lo}}, held={k}).release


def test_fleet_keys_carry_the_shard_and_the_robot() -> None:
    k = Keys.in_fleet("site1", "r7")
    assert k.step == f"skeptic/fleet/site1/shard/{shard_of('r7')}/r7/step"
    assert robot_of(k.step) == "r7" and shard_in(k.action) == shard_of("r7")
    assert base_of(k.episode("e1", end=True)) == k.base
    assert Keys.for_shard("site1", 3).step == "skeptic/fleet/site1/shard/3/*/step"
    assert shard_in(Keys.for_robot("r7").step) is None and robot_of("skeptic/r7/step") == "r7"
    with pytest.raises(ValueError):
        Keys.in_fleet("bad/name", "r7")
