"""service.ops.collector: start-up's objects frozen out of the collector, later cycles freed."""

from __future__ import annotations

import gc
import weakref
from collections.abc import Iterator

import pytest

from service.__main__ import parse_args
from service.ops.collector import YOUNG_THRESHOLD, freeze_startup, settle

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
    d = parse_args(["--bundle", TOY])
    assert d.process.gc_freeze is True and d.process.gc_young_threshold == YOUNG_THRESHOLD > 700
    c = parse_args(["--bundle", TOY, "--no-gc-freeze", "--gc-young-threshold", "0"])
    assert c.process.gc_freeze is False and c.process.gc_young_threshold == 0
    with pytest.raises(SystemExit):
        parse_args(["--bundle", TOY, "--gc-young-threshold", "-1"])


def test_settling_freezes_raises_the_young_threshold_and_times_only_what_follows(
        unfrozen: None) -> None:
    from service.ops.metrics import Metrics

    before = gc.get_threshold()
    callbacks = list(gc.callbacks)
    m = Metrics()
    try:
        settle(m.gc_pause, young_threshold=5000)
        assert gc.get_freeze_count() > 0
        assert gc.get_threshold() == (5000, *before[1:])
        # the freeze's own full collection is not counted as a pause of the running service
        assert 'skeptic_gc_pause_seconds_count{generation="2"} 0.0' in m.render().decode()
        gc.collect(2)
        assert 'skeptic_gc_pause_seconds_count{generation="2"} 1.0' in m.render().decode()
        settle(Metrics().gc_pause, freeze=False, young_threshold=0)  # 0 leaves it as it is
        assert gc.get_threshold()[0] == 5000
    finally:
        gc.set_threshold(*before)
        gc.callbacks[:] = callbacks


def test_every_collection_is_timed_by_generation() -> None:
    from service.ops.collector import watch_pauses
    from service.ops.metrics import Metrics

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
