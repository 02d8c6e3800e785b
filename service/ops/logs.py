"""Logging that a flood cannot turn into a full disk."""

from __future__ import annotations

import logging
import time


class RateLimitedLog:
    """At most one line per `period` seconds per kind, with a count of what was held back, so a
    flood of bad requests (or accept() errors when file descriptors run out) cannot fill a disk."""

    def __init__(self, logger: logging.Logger, period: float = 10.0) -> None:
        self.logger = logger
        self.period = period
        self._last: dict[str, tuple[float, int]] = {}

    def __call__(self, kind: str, message: str, *args: object,
                 exc_info: bool | BaseException = False) -> None:
        now = time.monotonic()
        last, held = self._last.get(kind, (-1e18, 0))
        if now - last < self.period:
            self._last[kind] = (last, held + 1)
            return
        self._last[kind] = (now, 0)
        suffix = f" ({held} more like it in the last {self.period:.0f} s)" if held else ""
        self.logger.error(message + suffix, *args, exc_info=exc_info)
