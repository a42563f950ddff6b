"""Records for the fit: the daemon's historian (SQLite) and a HIL ``trend.csv``.

Both hold one row per tick (``k``) with the reading the tick read (``fuel_lpm``, ``air_kg_s``) and the
command it wrote (``fuel_cmd_v``, ``air_cmd_v``). A row is usable for a channel when its reading and
command are finite, the reading was GOOD (``q_<channel>``), the link was up and the write reached the PLC
(``written``); the fit takes the longest run of consecutive usable ticks (a gap would break the model's
state), optionally restricted to ``since`` (unix time) or the last ``last_ticks`` ticks.
"""

from __future__ import annotations

import csv
import math
import sqlite3
from collections.abc import Iterable, Mapping
from pathlib import Path
from typing import Any

import numpy as np

from ..daemon.config import HISTORIAN_NAME
from .fit import Record

READING = {"fuel": "fuel_lpm", "air": "air_kg_s"}
COMMAND = {"fuel": "fuel_cmd_v", "air": "air_cmd_v"}


class RecordError(ValueError):
    """The input cannot be read or holds no usable record; one sentence naming what is wrong."""


def _float(v: Any) -> float:
    if v is None or v == "":
        return math.nan
    try:
        return float(v)
    except (TypeError, ValueError):
        return math.nan


def _truthy(v: Any, default: bool = True) -> bool:
    if v is None or v == "":
        return default
    if isinstance(v, str):
        return v.strip().lower() not in ("0", "false", "no")
    return bool(v)


def _usable(row: Mapping[str, Any], channel: str) -> bool:
    y, u = _float(row.get(READING[channel])), _float(row.get(COMMAND[channel]))
    if not (math.isfinite(y) and math.isfinite(u)):
        return False
    q = row.get(f"q_{channel}")
    if q not in (None, "") and str(q) != "GOOD":
        return False
    return _truthy(row.get("written")) and _truthy(row.get("link"))


def _consecutive(k_prev: Any, k_now: Any) -> bool:
    a, b = _float(k_prev), _float(k_now)
    return not (math.isfinite(a) and math.isfinite(b)) or int(b) == int(a) + 1


def records_from_rows(
    rows: Iterable[Mapping[str, Any]],
    channels: Iterable[str] = ("fuel", "air"),
    *,
    source: str = "",
    time_key: str = "t",
    period_s: float | None = None,
    since: float | None = None,
    last_ticks: int | None = None,
) -> dict[str, Record]:
    """{channel: Record} from tick rows (oldest first); RecordError when a channel has no usable run.
    ``period_s``: the control period (the historian: the daemon configuration's loop.period_s); None:
    the median step of ``time_key``."""
    rows = list(rows)
    if since is not None:
        rows = [r for r in rows if _float(r.get("time", r.get(time_key))) >= since]
    if last_ticks is not None:
        rows = rows[-last_ticks:]
    if not rows:
        raise RecordError(
            f"{source or 'the input'} holds no tick rows" + (" in the range asked" if since else "")
        )
    ts = np.array([_float(r.get(time_key)) for r in rows])
    ks = [r.get("k") for r in rows]
    if period_s is None:
        d = np.diff(ts[np.isfinite(ts)])
        period_s = float(np.median(d)) if len(d) and np.median(d) > 0 else 1.0
    out: dict[str, Record] = {}
    for ch in channels:
        if ch not in READING:
            raise RecordError(f"unknown channel {ch!r} (fuel or air)")
        if READING[ch] not in rows[0] or COMMAND[ch] not in rows[0]:
            raise RecordError(f"{source or 'the input'} has no {READING[ch]} / {COMMAND[ch]} columns")
        best: tuple[int, int] = (0, 0)
        start: int | None = None
        for i in range(len(rows) + 1):
            ok = i < len(rows) and _usable(rows[i], ch)
            if ok and start is not None and not _consecutive(ks[i - 1], ks[i]):
                if i - start > best[1] - best[0]:
                    best = (start, i)
                start = i
            elif ok and start is None:
                start = i
            elif not ok and start is not None:
                if i - start > best[1] - best[0]:
                    best = (start, i)
                start = None
        a, b = best
        if b - a < 2:
            raise RecordError(
                f"{source or 'the input'} holds no usable {ch} ticks (GOOD reading, written command)"
            )
        seg = rows[a:b]
        kk = np.array([_float(r.get("k")) for r in seg])
        # the time axis: tick numbers x the control period when the rows carry them (the historian's t is
        # the monotonic clock, which a lockstep run with --wall-period paces differently)
        t = kk * period_s if np.all(np.isfinite(kk)) else np.array([_float(r.get(time_key)) for r in seg])
        out[ch] = Record(
            ch,
            t=t,
            u=np.array([_float(r[COMMAND[ch]]) for r in seg]),
            y=np.array([_float(r[READING[ch]]) for r in seg]),
            period_s=period_s,
            source=f"{source} ticks {a}..{b - 1}" if source else f"ticks {a}..{b - 1}",
        )
    return out


def historian_path(arg: str | Path) -> Path:
    """A ``.sqlite`` file, or a state directory holding ``historian.sqlite``."""
    p = Path(arg)
    if p.is_dir():
        p = p / HISTORIAN_NAME
    if not p.exists():
        raise RecordError(f"no historian at {p}")
    return p


def load_historian(
    path: str | Path, channels: Iterable[str] = ("fuel", "air"), **kw: Any
) -> dict[str, Record]:
    p = historian_path(path)
    try:
        db = sqlite3.connect(f"file:{p}?mode=ro", uri=True)
        try:
            cols = [r[1] for r in db.execute("PRAGMA table_info(ticks)")]
            if not cols:
                raise RecordError(f"{p} is not a shsts-rt historian (no ticks table)")
            rows = [dict(zip(cols, r, strict=True)) for r in db.execute("SELECT * FROM ticks ORDER BY id")]
        finally:
            db.close()
    except sqlite3.Error as exc:
        raise RecordError(f"cannot read the historian {p}: {exc}") from None
    return records_from_rows(rows, channels, source=str(p), time_key="t", **kw)


def load_trend_csv(
    path: str | Path, channels: Iterable[str] = ("fuel", "air"), **kw: Any
) -> dict[str, Record]:
    p = Path(path)
    try:
        with open(p, newline="", encoding="utf-8") as fh:
            rows = list(csv.DictReader(fh))
    except (OSError, UnicodeDecodeError, csv.Error) as exc:
        raise RecordError(f"cannot read {p}: {getattr(exc, 'strerror', None) or exc}") from None
    if rows and "t_s" not in rows[0]:
        raise RecordError(f"{p} is not a HIL trend.csv (no t_s column)")
    kw.pop("since", None)
    return records_from_rows(rows, channels, source=str(p), time_key="t_s", **kw)


def load_input(path: str | Path, channels: Iterable[str] = ("fuel", "air"), **kw: Any) -> dict[str, Record]:
    """Dispatch on the input: a directory or ``.sqlite``/``.db`` -> historian; ``.csv`` -> trend.csv."""
    p = Path(path)
    if p.suffix.lower() == ".csv":
        kw.pop("period_s", None)  # a trend.csv carries its scenario's period in t_s
        return load_trend_csv(p, channels, **kw)
    if p.is_dir() or p.suffix.lower() in (".sqlite", ".sqlite3", ".db"):
        return load_historian(p, channels, **kw)
    if not p.exists():
        raise RecordError(f"no such file or directory: {p}")
    raise RecordError(f"{p}: expected a historian (.sqlite or a state directory) or a HIL trend.csv")
