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
    def __init__(self, path: str | Path, synchronous: str = "NORMAL") -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if not self.path.exists():  # created 0640 whatever the umask, never through a planted symlink
            os.close(os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, FILE_MODE))
        self.db = sqlite3.connect(str(self.path), isolation_level=None, check_same_thread=False)
        self.db.execute("PRAGMA journal_mode=WAL")
        self._restrict()
        self.db.execute(f"PRAGMA synchronous={'FULL' if synchronous == 'FULL' else 'NORMAL'}")
        self.db.execute("CREATE TABLE IF NOT EXISTS ticks (id INTEGER PRIMARY KEY AUTOINCREMENT)")
        self._columns = self._existing_columns()
        self.rows = 0

    def _restrict(self) -> None:
        """The database and its WAL / shared-memory files: 0640 (SQLite copies the mode; older files may
        be wider)."""
        for p in (self.path, Path(f"{self.path}-wal"), Path(f"{self.path}-shm")):
            with contextlib.suppress(OSError):
                if stat.S_IMODE(p.stat().st_mode) != FILE_MODE:
                    os.chmod(p, FILE_MODE)

    def _existing_columns(self) -> set[str]:
        return {r[1] for r in self.db.execute("PRAGMA table_info(ticks)")}

    def record(self, row: dict[str, Any]) -> None:
        """Insert one tick (its own committed transaction)."""
        for key, v in row.items():
            if key not in self._columns:
                self.db.execute(f'ALTER TABLE ticks ADD COLUMN "{key}" {_sql_type(v)}')
                self._columns.add(key)
        keys = list(row)
        cols = ", ".join(f'"{k}"' for k in keys)
        marks = ", ".join("?" for _ in keys)
        self.db.execute(f"INSERT INTO ticks ({cols}) VALUES ({marks})", [_value(row[k]) for k in keys])
        self.rows += 1
        if self.rows == 1:
            self._restrict()  # the WAL file exists from the first write on

    def close(self) -> None:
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
