"""service.collector: start-up's objects frozen out of the collector, later cycles still freed."""

from __future__ import annotations

import gc
import weakref
from collections.abc import Iterator

import pytest

from service.__main__ import parse_args
from service.collector import freeze_startup

TOY = "exported_models/toy"


@pytest.fixture
def unfrozen() -> Iterator[None]:
    gc.unfreeze()
    yield
    gc.unfreeze()


class _Node:
    def __init__(self) -> None:
        self.other: _Node | None = None


def test_freezing_moves_what_is_alive_out_of_the_scans(unfrozen: None) -> None:
    kept = [_Node() for _ in range(100)]
    n = freeze_startup()
    assert n >= len(kept) and gc.get_freeze_count() == n
    # a full collection no longer walks the frozen objects...
    assert not any(o is kept[0] for o in gc.get_objects())
    # ...but a cycle made afterwards is still found and freed
    a, b = _Node(), _Node()
    a.other, b.other = b, a
    gone = weakref.ref(a)
    del a, b
    assert gone() is not None  # only the collector can free a cycle
    gc.collect()
    assert gone() is None


def test_the_service_freezes_by_default_and_can_be_told_not_to() -> None:
    assert parse_args(["--bundle", TOY]).gc_freeze is True
    assert parse_args(["--bundle", TOY, "--no-gc-freeze"]).gc_freeze is False


def test_every_collection_is_timed_by_generation() -> None:
    from service.collector import watch_pauses
    from service.metrics import Metrics

    m = Metrics()
    cb = watch_pauses(m.gc_pause)
    try:
        gc.collect(0)
        gc.collect(2)
        gc.collect(2)
    finally:
        gc.callbacks.remove(cb)
    text = m.render().decode()
    count = {g: float(line.rsplit(" ", 1)[1]) for g in "02" for line in text.splitlines()
             if line.startswith(f'skeptic_gc_pause_seconds_count{{generation="{g}"}}')}
    assert count["0"] >= 1 and count["2"] >= 2
    assert 'skeptic_gc_pause_seconds_sum{generation="2"}' in text
