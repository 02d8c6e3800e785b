"""A watchdog that notices a worker whose loops stopped making progress, on a thread of its own.

A frozen worker (a stalled inference thread, a long pause of the process, a starved core) still
holds its zenoh liveliness tokens for as long as its session lives, and still accepts HTTP
connections. Nothing that runs on the stalled thread can say so. This thread looks every
`period` seconds at a few probes, each "seconds since this loop last progressed while work
waited for it" (the step engine's worker, the zenoh endpoint's worker), and at its own sleep:
a sleep that overran by more than `stall` means the whole process was stopped (SIGSTOP, a VM
pause, swap), after which the zenoh router has likely dropped the session and another worker
took the shards. Past `stall` the worker is stalled: `on_stall` runs at once, here (the zenoh
endpoint withdraws its tokens and shard declarations; `/health/ready` answers 503 so an HTTP
proxy's active check takes the worker out). Only after `rejoin_after` seconds of progress again
does `on_recover` run: a worker that froze does not flap back in on its first good tick.
"""

from __future__ import annotations

import contextlib
import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field

log = logging.getLogger("skeptic.watchdog")

Probe = Callable[[float], float]
"""now -> seconds the probed loop has been stuck with work waiting (0: fine or idle)."""


@dataclass(frozen=True)
class WatchdogSettings:
    stall: float = field(default=0.3, metadata={
        "flag": "stall-timeout", "metavar": "S",
        "help": "withdraw this worker (zenoh tokens and shards; /health/ready 503) when its "
                "inference or zenoh loop made no progress this long with work waiting, or the "
                "process was stopped"})
    """Seconds without progress (with work waiting) after which the worker withdraws. Above
    the longest batch the engine may run and the longest collector pause, well below the
    time a robot can go without answers."""
    period: float = field(default=0.02, metadata={
        "flag": "watchdog-period", "metavar": "S", "help": "seconds between two looks"})
    """Seconds between two looks."""
    rejoin_after: float = field(default=2.0, metadata={
        "metavar": "S", "help": "seconds of progress after such a stall before the worker "
                                "serves again"})
    """Seconds of progress after a stall before the worker serves again."""

    def __post_init__(self) -> None:
        for name in ("stall", "period", "rejoin_after"):
            if not getattr(self, name) > 0:
                raise ValueError(f"{name} must be > 0, got {getattr(self, name)}")


class Watchdog:
    def __init__(self, probes: dict[str, Probe], settings: WatchdogSettings | None = None, *,
                 on_stall: Callable[[str], None] | None = None,
                 on_recover: Callable[[], None] | None = None,
                 clock: Callable[[], float] = time.monotonic) -> None:
        self.probes = dict(probes)
        self.settings = settings or WatchdogSettings()
        self.on_stall, self.on_recover = on_stall, on_recover
        self.clock = clock
        self.stalled = False
        """Withdrawn: from the first look past `stall` until `rejoin_after` of progress."""
        self.stalls = 0
        self.reason: str | None = None
        self._healthy_since: float | None = None
        self._last_look: float | None = None
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None

    def add(self, name: str, probe: Probe) -> None:
        self.probes[name] = probe

    def look(self) -> None:
        """One look (the thread's loop; tests call it with their own clock)."""
        now = self.clock()
        s = self.settings
        stuck: str | None = None
        if self._last_look is not None and now - self._last_look > s.period + s.stall:
            stuck = f"the process was stopped for {now - self._last_look:.2f} s"
        self._last_look = now
        for name, probe in self.probes.items():
            if stuck is None:
                with contextlib.suppress(Exception):
                    lag = probe(now)
                    if lag > s.stall:
                        stuck = f"{name} made no progress for {lag:.2f} s"
        if stuck is not None:
            self._healthy_since = None
            if not self.stalled:
                self.stalled, self.reason = True, stuck
                self.stalls += 1
                log.warning("watchdog: %s: withdrawing from the fleet", stuck)
                if self.on_stall is not None:
                    self.on_stall(stuck)
            return
        if not self.stalled:
            return
        if self._healthy_since is None:
            self._healthy_since = now
        elif now - self._healthy_since >= s.rejoin_after:
            self.stalled, self.reason, self._healthy_since = False, None, None
            log.warning("watchdog: progressing again: rejoining")
            if self.on_recover is not None:
                self.on_recover()

    def start(self) -> Watchdog:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="skeptic-watchdog",
                                            daemon=True)
            self._thread.start()
        return self

    def _run(self) -> None:
        while not self._stop.wait(self.settings.period):
            try:
                self.look()
            except Exception:  # the watchdog never dies
                log.exception("watchdog look failed")

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2)
            self._thread = None


def engine_probe(engine: object) -> Probe:
    """The step engine's worker: stuck while steps are queued and no batch finished."""

    def probe(now: float) -> float:
        if engine.queue_depth() == 0:  # type: ignore[attr-defined]
            return 0.0
        return max(time.perf_counter() - engine.progressed_at, 0.0)  # type: ignore[attr-defined]

    return probe
