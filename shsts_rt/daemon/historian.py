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
from datetime import UTC, datetime
from pathlib import Path
from typing import Any

from ..units import lpm_to_kg_s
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
            # a new file has no ``time`` column until its first row (columns come with the rows): nothing to
            # prune then (the daemon's start-up pruning logged "no such column: time" on a new file)
            if "time" not in {r[1] for r in db.execute("PRAGMA table_info(ticks)")}:
                return 0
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


#: ``export``'s default columns: what an operator reads (docs/daemon.md has the legend); ``--all`` adds the
#: rest (controller internals ``c_*``, residuals, heartbeat, ...). ``time_iso`` and ``afr`` are computed.
OPERATOR_COLUMNS = (
    "time_iso",
    "time",
    "k",
    "state",
    "sp_fuel_lpm",
    "fuel_lpm",
    "q_fuel",
    "fuel_cmd_v",
    "mode_fuel",
    "sp_air_kg_s",
    "air_kg_s",
    "q_air",
    "air_cmd_v",
    "mode_air",
    "sp_afr",
    "afr",
    "link",
    "alarms",
    "lateness_s",
)


def read_rows(
    path: str | Path, since: float | None = None, until: float | None = None
) -> tuple[list[str], Iterator[tuple]]:
    """(column names, row iterator) of a historian file, oldest first; read-only. ``since`` <= time <
    ``until`` (Unix seconds) when given."""
    db = sqlite3.connect(f"file:{Path(path)}?mode=ro", uri=True)
    cols = [r[1] for r in db.execute("PRAGMA table_info(ticks)")]
    where, args = [], []
    if since is not None and "time" in cols:
        where.append("time >= ?")
        args.append(since)
    if until is not None and "time" in cols:
        where.append("time < ?")
        args.append(until)
    sql = "SELECT * FROM ticks" + (" WHERE " + " AND ".join(where) if where else "") + " ORDER BY id"
    return cols, iter(db.execute(sql, args))


def _iso(t: Any) -> str:
    try:
        return (
            datetime.fromtimestamp(float(t), tz=UTC).isoformat(timespec="milliseconds").replace("+00:00", "Z")
        )
    except (TypeError, ValueError, OverflowError, OSError):
        return ""


def _afr(fuel: Any, air: Any, density: float) -> str:
    try:
        fuel_kg_s = lpm_to_kg_s(float(fuel), density)
        return "" if fuel_kg_s <= 1e-4 else f"{float(air) / fuel_kg_s:.3f}"
    except (TypeError, ValueError):
        return ""


def export_csv(  # type: ignore[no-untyped-def]
    path: str | Path,
    out,
    since: float | None = None,
    until: float | None = None,
    *,
    all_columns: bool = True,
    density_kg_l: float = 0.78,
) -> int:
    """Write the rows as CSV; ``all_columns`` False: the operator columns only (OPERATOR_COLUMNS). Always
    adds ``time_iso`` (UTC) and ``afr`` (measured, from fuel_lpm and air_kg_s)."""
    cols, rows = read_rows(path, since, until)
    idx = {c: i for i, c in enumerate(cols)}
    extra = ("time_iso", "afr")
    if all_columns:
        header = ["time_iso", *cols, "afr"]
    else:
        header = [c for c in OPERATOR_COLUMNS if c in idx or c in extra]
    w = csv.writer(out)
    w.writerow(header)
    n = 0
    for r in rows:
        computed = {
            "time_iso": _iso(r[idx["time"]]) if "time" in idx else "",
            "afr": _afr(r[idx["fuel_lpm"]], r[idx["air_kg_s"]], density_kg_l)
            if "fuel_lpm" in idx and "air_kg_s" in idx
            else "",
        }
        w.writerow([computed[c] if c in computed else r[idx[c]] for c in header])
        n += 1
    return n


def parse_time(text: str, option: str) -> float:
    """``--since/--until``: Unix seconds, or ISO 8601 (``2026-12-15T18:00``, ``2026-12-15 18:00:00Z``,
    ``+01:00``...; without a zone: this machine's local time). ValueError with one sentence."""
    try:
        return float(text)
    except ValueError:
        pass
    try:
        dt = datetime.fromisoformat(text.strip().replace("Z", "+00:00").replace("z", "+00:00"))
    except ValueError:
        raise ValueError(
            f"{option} {text!r} is neither ISO 8601 (e.g. 2026-12-15T18:00:00Z) nor Unix seconds"
        ) from None
    if dt.tzinfo is None:
        dt = dt.astimezone()  # local time
    return dt.timestamp()


def find_historian(explicit: str | None, cfg: Any) -> tuple[Path | None, list[Path]]:
    """The historian file export reads, found as ``status`` finds the socket: ``--state-dir``, else
    ``$STATE_DIRECTORY``, the configuration's ``state_dir``, ``./state``, ``/var/lib/shsts-rt``; the first
    that holds one. (path or None, the places looked at)."""
    from ..paths import SERVICE_STATE_DIR

    name = getattr(getattr(cfg, "historian", None), "file", HISTORIAN_NAME) or HISTORIAN_NAME
    if explicit:
        return Path(explicit) / name, [Path(explicit) / name]
    dirs: list[Path] = []
    env = os.environ.get("STATE_DIRECTORY")
    if env:
        dirs.append(Path(env.split(":")[0]))
    if getattr(cfg, "state_dir", ""):
        dirs.append(Path(cfg.state_dir))
    dirs += [resolve_state_dir(None), SERVICE_STATE_DIR]
    looked = []
    for d in dirs:
        p = d / name
        if p not in looked:
            looked.append(p)
        if p.is_file():
            return p, looked
    return None, looked


def export_cli(ns: argparse.Namespace) -> int:
    """``shsts-rt export [--state-dir D] [--config F] [--out FILE] [--since T] [--until T] [--all]``."""
    from ..configutil import ConfigError
    from ..paths import find_config
    from .config import DaemonConfig, envelope, load_daemon_config

    try:
        since = None if ns.since is None else parse_time(str(ns.since), "--since")
        until = None if getattr(ns, "until", None) is None else parse_time(str(ns.until), "--until")
    except ValueError as exc:
        print(f"shsts-rt export: {exc}", file=sys.stderr)
        return 2
    cfg: Any = DaemonConfig()
    config_path, _ = find_config(getattr(ns, "config", None))
    try:
        cfg = load_daemon_config(config_path)
    except ConfigError as exc:
        if getattr(ns, "config", None):  # asked for explicitly: its problems matter
            return exc.report("shsts-rt export: ")
    path, looked = find_historian(ns.state_dir, cfg)
    if path is None or not path.exists():
        where = ", ".join(str(p) for p in looked)
        print(f"shsts-rt export: no historian found (looked at {where}); give --state-dir", file=sys.stderr)
        return 2
    _, density = envelope(cfg)
    kw: dict[str, Any] = {"all_columns": bool(getattr(ns, "all", False)), "density_kg_l": density}
    try:
        if ns.out in (None, "-"):
            n = export_csv(path, sys.stdout, since, until, **kw)
            sys.stdout.flush()
        else:
            try:
                f = open(ns.out, "w", newline="", encoding="utf-8")  # noqa: SIM115 - closed below
            except OSError as exc:
                print(f"shsts-rt export: cannot write {ns.out}: {exc.strerror or exc}", file=sys.stderr)
                return 1
            with f:
                n = export_csv(path, f, since, until, **kw)
    except sqlite3.Error as exc:
        print(f"shsts-rt export: cannot read {path}: {exc}", file=sys.stderr)
        return 1
    except BrokenPipeError:
        # the reader stopped early (`| head`): what it read is complete rows; say so once, quietly exit
        with contextlib.suppress(OSError, ValueError):
            os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        print("shsts-rt export: output closed by the reader before the end", file=sys.stderr)
        return 0
    print(f"exported {n} rows from {path}", file=sys.stderr)
    return 0
