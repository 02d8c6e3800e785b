"""The audit log: every answered step, one JSON line each, written before the answer leaves.

One log per service process, in segments that rotate by size: a fleet of robots costs one open
file, not one per episode, and a batch of steps costs one write. Each line names its episode, so
`read_episode` gathers an episode's steps from every segment in order. A line is written and
flushed to the OS before the batch's answers are sent, so killing the process (SIGKILL) loses no
acknowledged step; `fsync=True` also survives a power cut, at a cost per batch. Rotation never
deletes a segment: retention is the operator's (logrotate, a sidecar shipping old segments).
"""

from __future__ import annotations

import itertools
import os
import time
from collections.abc import Iterable, Iterator
from pathlib import Path
from typing import IO, Any

import orjson

SEGMENT_GLOB = "audit-*.jsonl"
DEFAULT_SEGMENT_BYTES = 64 * 1024 * 1024


class AuditLog:
    def __init__(
        self,
        directory: Path | str,
        fsync: bool = False,
        segment_bytes: int = DEFAULT_SEGMENT_BYTES,
    ) -> None:
        if segment_bytes < 1024:
            raise ValueError(f"segment_bytes must be >= 1024, got {segment_bytes}")
        self.directory = Path(directory)
        self.directory.mkdir(parents=True, exist_ok=True)
        self.fsync = fsync
        self.segment_bytes = segment_bytes
        self._stamp = time.time_ns()  # segment names sort by process start, then sequence
        self._seq = itertools.count()
        self._file: IO[bytes] | None = None
        self._size = 0
        self.path: Path | None = None
        """The segment being written."""

    def _open(self) -> IO[bytes]:
        if self._file is not None:
            self._file.close()
        while True:  # a name no other process took
            name = f"audit-{self._stamp:020d}-{next(self._seq):06d}-{os.getpid()}.jsonl"
            p = self.directory / name
            if not p.exists():
                break
        self.path = p
        self._file = p.open("ab")
        self._size = 0
        return self._file

    def append(self, episode_id: str, record: dict[str, Any]) -> None:
        self.append_many([(episode_id, record)])

    def append_many(self, records: Iterable[tuple[str, dict[str, Any]]]) -> None:
        """All lines in one write and one flush (raises, writing nothing new, if they cannot be
        encoded; an OSError from the disk propagates and the caller answers nothing)."""
        now = time.time()
        data = b"".join(
            orjson.dumps({"logged_at": now, "episode_id": eid, **rec}) + b"\n"
            for eid, rec in records
        )
        if not data:
            return
        f = self._file
        if f is None or (self._size and self._size + len(data) > self.segment_bytes):
            f = self._open()
        f.write(data)
        f.flush()
        if self.fsync:
            os.fsync(f.fileno())
        self._size += len(data)

    def close(self) -> None:
        if self._file is not None:
            self._file.close()
            self._file = None

    def open_files(self) -> int:
        return int(self._file is not None)


def segments(directory: Path | str) -> list[Path]:
    """Every segment in the order written (names sort by start time, pid and sequence)."""
    return sorted(Path(directory).glob(SEGMENT_GLOB), key=_segment_key)


def _segment_key(p: Path) -> tuple[int, int]:
    _, stamp, seq, _pid = p.stem.split("-")
    return int(stamp), int(seq)


def read_audit(path: Path | str) -> list[dict[str, Any]]:
    """All complete lines of one segment (a torn last line from a crash is skipped)."""
    return list(_lines(Path(path)))


def _lines(path: Path) -> Iterator[dict[str, Any]]:
    for line in path.read_bytes().splitlines():
        try:
            yield orjson.loads(line)
        except orjson.JSONDecodeError:
            continue


def read_episode(directory: Path | str, episode_id: str) -> list[dict[str, Any]]:
    """One episode's lines from every segment of a log folder, in the order they were written."""
    return [r for p in segments(directory) for r in _lines(p)
            if r.get("episode_id") == episode_id]


def counted(records: Iterable[dict[str, Any]]) -> dict[int, dict[str, Any]]:
    """For each t of one episode, the record that counts among every worker's lines of it.

    When an episode moves, its new owner starts it at a higher epoch than any the robot
    accepted (service.engine.episodes.new_epoch), and the robot never executes an answer whose epoch
    is below the last one it executed. So of two records of one (episode_id, t), written by
    two workers (a step committed by a worker whose answer never left, then retried elsewhere;
    a worker that woke from a pause and answered a step it no longer owned), the one of the
    higher epoch counts. Lines without an epoch (an older service) rank below every epoch."""
    best: dict[int, dict[str, Any]] = {}
    for r in records:
        t = int(r["t"])
        old = best.get(t)
        if old is None or _rank(r) > _rank(old):
            best[t] = r
    return best


def double_writes(records: Iterable[dict[str, Any]]) -> dict[int, list[dict[str, Any]]]:
    """The t written by more than one (owner, epoch), with all their records, counted first."""
    by_t: dict[int, list[dict[str, Any]]] = {}
    for r in records:
        by_t.setdefault(int(r["t"]), []).append(r)
    out = {}
    for t, rs in by_t.items():
        if len({(r.get("owner"), r.get("epoch")) for r in rs}) > 1:
            out[t] = sorted(rs, key=_rank, reverse=True)
    return out


def _rank(r: dict[str, Any]) -> tuple[int, float]:
    epoch = r.get("epoch")
    return (-1 if epoch is None else int(epoch), float(r.get("logged_at", 0.0)))
