"""Historian: one SQLite row per tick (WAL journal), committed each tick, so a SIGKILL loses no completed
tick; ``shsts-rt export`` writes it as CSV.

Table ``ticks``: ``id`` (rowid) plus one column per key of the tick record (``loop.ControlLoop.tick``):
time (unix s), t (monotonic s), k, setpoints, measurements, predictions, commands, controller components,
quality flags, alarms, mode, timing. Columns are added when a record brings a new key (a different
controller exposes different components), so rows from before carry NULL there.

Durability: every INSERT is its own transaction (autocommit) in WAL mode. ``synchronous=NORMAL`` (the
default) survives a crash or SIGKILL of the process (the WAL is in the OS page cache); ``FULL`` also
survives a power cut at the price of an fsync per tick.
"""

from __future__ import annotations

import argparse
import contextlib
import csv
import math
import os
import sqlite3
import stat
import sys
from collections import deque
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from .config import HISTORIAN_NAME, resolve_state_dir

FILE_MODE = 0o640  # owner read/write, the operators' group read, nothing for others


def _sql_type(v: Any) -> str:
    if isinstance(v, bool | int):
        return "INTEGER"
    if isinstance(v, float):
        return "REAL"
    return "TEXT"


def _value(v: Any) -> Any:
    if isinstance(v, bool):
        return int(v)
    if isinstance(v, float) and not math.isfinite(v):
        return repr(v)  # SQLite has no NaN: keep it visible as text ('nan', 'inf')
    if v is None or isinstance(v, int | float | str):
        return v
    return str(v)


class Historian:
    """One row per tick. A failed write (disk full, a size cap reached, the database locked by a pruner)
    never raises into the loop: the row is queued (bounded: ``queue_max`` rows, oldest dropped and counted
    in ``dropped``), ``fault`` holds the reason (the loop raises one ``historian`` alarm while it is set),
    and the write is retried with a back-off of 1, 2, 4 ... up to ``backoff_max`` ticks. The first write
    that succeeds flushes the queue in one transaction, clears ``fault`` and checkpoints the WAL with
    TRUNCATE, so the database does not keep the disk full. ``max_size_mb`` caps the database
    (``PRAGMA max_page_count``; 0: no cap); ``prune`` (retention) runs on its own connection, outside the
    tick."""

    def __init__(
        self,
        path: str | Path,
        synchronous: str = "NORMAL",
        *,
        max_size_mb: float = 0.0,
        queue_max: int = 3600,
        backoff_max: int = 60,
    ) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if not self.path.exists():  # created 0640 whatever the umask, never through a planted symlink
            os.close(os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, FILE_MODE))
        # a short busy timeout: a tick never waits long on the pruner's lock (the row is queued instead)
        self.db = sqlite3.connect(str(self.path), isolation_level=None, check_same_thread=False, timeout=0.05)
        self.db.execute("PRAGMA journal_mode=WAL")
        self._restrict()
        self.db.execute(f"PRAGMA synchronous={'FULL' if synchronous == 'FULL' else 'NORMAL'}")
        self.db.execute(f"PRAGMA journal_size_limit={4 << 20}")  # the WAL shrinks back after checkpoints
        self.db.execute("CREATE TABLE IF NOT EXISTS ticks (id INTEGER PRIMARY KEY AUTOINCREMENT)")
        self.max_size_mb = max_size_mb
        if max_size_mb > 0:
            self.set_max_size_mb(max_size_mb)
        self._columns = self._existing_columns()
        self.rows = 0
        self.fault: str | None = None
        self.failures = 0  # failed write attempts
        self.dropped = 0  # rows lost because the queue was full
        self.recoveries = 0  # times a fault cleared (queue flushed, WAL truncated)
        self.pruned = 0  # rows removed by retention
        self.queue_max = queue_max
        self.backoff_max = backoff_max
        self._queue: deque[dict[str, Any]] = deque()
        self._wait = 0  # record calls to skip before the next attempt
        self._backoff = 1

    def set_max_size_mb(self, mb: float) -> None:
        page = int(self.db.execute("PRAGMA page_size").fetchone()[0])
        pages = max(8, int(mb * (1 << 20) / page)) if mb > 0 else 1073741823
        self.db.execute(f"PRAGMA max_page_count={pages}")
        self.max_size_mb = mb

    def _restrict(self) -> None:
        """The database and its WAL / shared-memory files: 0640 (SQLite copies the mode; older files may
        be wider)."""
        for p in (self.path, Path(f"{self.path}-wal"), Path(f"{self.path}-shm")):
            with contextlib.suppress(OSError):
                if stat.S_IMODE(p.stat().st_mode) != FILE_MODE:
                    os.chmod(p, FILE_MODE)

    def _existing_columns(self) -> set[str]:
        return {r[1] for r in self.db.execute("PRAGMA table_info(ticks)")}

    @property
    def pending(self) -> int:
        return len(self._queue)

    def record(self, row: dict[str, Any]) -> None:
        """Insert one tick (its own committed transaction), or queue it while the database cannot take it."""
        if self._queue or self._wait:
            self._enqueue(row)
            if self._wait:
                self._wait -= 1
                return
            self._try_flush()
            return
        try:
            self._insert(row)
        except (sqlite3.Error, OSError) as exc:
            self._enqueue(row)
            self._failed(exc)
            return
        self.rows += 1
        if self.rows == 1:
            self._restrict()  # the WAL file exists from the first write on

    def _insert(self, row: dict[str, Any]) -> None:
        for key, v in row.items():
            if key not in self._columns:
                self.db.execute(f'ALTER TABLE ticks ADD COLUMN "{key}" {_sql_type(v)}')
                self._columns.add(key)
        keys = list(row)
        cols = ", ".join(f'"{k}"' for k in keys)
        marks = ", ".join("?" for _ in keys)
        self.db.execute(f"INSERT INTO ticks ({cols}) VALUES ({marks})", [_value(row[k]) for k in keys])

    def _enqueue(self, row: dict[str, Any]) -> None:
        self._queue.append(row)
        while len(self._queue) > self.queue_max:
            self._queue.popleft()
            self.dropped += 1

    def _failed(self, exc: BaseException) -> None:
        self.failures += 1
        self.fault = f"historian write failed ({exc}); {len(self._queue)} rows queued, retrying"
        self._wait = self._backoff - 1
        self._backoff = min(self._backoff * 2, self.backoff_max)
        with contextlib.suppress(sqlite3.Error):
            self.db.execute("ROLLBACK")

    def _try_flush(self) -> None:
        try:
            self.db.execute("BEGIN")
            for row in self._queue:
                self._insert(row)
            self.db.execute("COMMIT")
        except (sqlite3.Error, OSError) as exc:
            self._columns = self._existing_columns()  # an ALTER may have been rolled back
            self._failed(exc)
            return
        self.rows += len(self._queue)
        self._queue.clear()
        self._wait, self._backoff = 0, 1
        self.fault = None
        self.recoveries += 1
        with contextlib.suppress(sqlite3.Error):  # give the space back: the WAL must not refill the disk
            self.db.execute("PRAGMA wal_checkpoint(TRUNCATE)")

    def prune(self, older_than: float, batch: int = 2000) -> int:
        """Retention: delete rows with ``time`` before ``older_than`` (unix s), in small batches on a
        connection of its own (run it in a thread: ``asyncio.to_thread``), then checkpoint. Returns the
        number of rows removed."""
        removed = 0
        db = sqlite3.connect(str(self.path), isolation_level=None, timeout=1.0)
        try:
            while True:
                cur = db.execute(
                    "DELETE FROM ticks WHERE id IN (SELECT id FROM ticks WHERE time < ? ORDER BY id LIMIT ?)",
                    (older_than, batch),
                )
                removed += cur.rowcount
                if cur.rowcount < batch:
                    break
            if removed:
                db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        finally:
            db.close()
        self.pruned += removed
        return removed

    def close(self) -> None:
        if self._queue:
            self._wait = 0
            self._try_flush()  # last chance for the queued rows
        self.db.close()


def read_rows(path: str | Path, since: float | None = None) -> tuple[list[str], Iterator[tuple]]:
    """(column names, row iterator) of a historian file, oldest first; read-only."""
    db = sqlite3.connect(f"file:{Path(path)}?mode=ro", uri=True)
    cols = [r[1] for r in db.execute("PRAGMA table_info(ticks)")]
    if since is not None and "time" in cols:
        cur = db.execute("SELECT * FROM ticks WHERE time >= ? ORDER BY id", (since,))
    else:
        cur = db.execute("SELECT * FROM ticks ORDER BY id")
    return cols, iter(cur)


def export_csv(path: str | Path, out, since: float | None = None) -> int:  # type: ignore[no-untyped-def]
    cols, rows = read_rows(path, since)
    w = csv.writer(out)
    w.writerow(cols)
    n = 0
    for r in rows:
        w.writerow(r)
        n += 1
    return n


def export_cli(ns: argparse.Namespace) -> int:
    """``shsts-rt export [--state-dir D] [--out FILE] [--since T]``."""
    path = resolve_state_dir(ns.state_dir) / HISTORIAN_NAME
    if not path.exists():
        print(f"shsts-rt export: no historian at {path}", file=sys.stderr)
        return 2
    try:
        if ns.out in (None, "-"):
            n = export_csv(path, sys.stdout, ns.since)
        else:
            with open(ns.out, "w", newline="", encoding="utf-8") as f:
                n = export_csv(path, f, ns.since)
    except sqlite3.Error as exc:
        print(f"shsts-rt export: cannot read {path}: {exc}", file=sys.stderr)
        return 1
    print(f"exported {n} rows from {path}", file=sys.stderr)
    return 0
