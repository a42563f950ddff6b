"""HIL output files (interfaces.md §4): ``metrics.json`` and ``trend.csv``.

Both are written atomically (temporary file + rename) so an interrupted run never leaves half a file
that a later tool might read as complete. Non-finite numbers (an undefined settling time, a ratio with no
fuel flowing) are written as JSON ``null`` / an empty CSV cell, never as ``NaN``, which JSON does not have.
"""

from __future__ import annotations

import csv
import json
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from pathlib import Path
from typing import Any


def clean(obj: Any) -> Any:
    """JSON-safe copy: non-finite floats -> None, numpy scalars -> Python, tuples -> lists."""
    if isinstance(obj, Mapping):
        return {str(k): clean(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [clean(v) for v in obj]
    if isinstance(obj, bool) or obj is None or isinstance(obj, str):
        return obj
    if isinstance(obj, int):
        return obj
    try:
        f = float(obj)
    except (TypeError, ValueError):
        return str(obj)
    if float(f).is_integer() and hasattr(obj, "dtype") and "int" in str(obj.dtype):
        return int(f)
    return f if math.isfinite(f) else None


def _atomic_write(path: Path, text: str) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp")
    with open(tmp, "w", encoding="utf-8", newline="") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, path)


def write_json(path: str | Path, obj: Any) -> Path:
    p = Path(path)
    _atomic_write(p, json.dumps(clean(obj), indent=2, allow_nan=False) + "\n")
    return p


def _cell(v: Any) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return "1" if v else "0"
    if isinstance(v, int):
        return str(v)
    if isinstance(v, float):
        # repr() is the shortest string that round-trips: the CSV carries every digit of the run. Of a
        # plain float: numpy's float64 is a float whose repr is "np.float64(...)" (numpy >= 2), which
        # wrote such text into trend.csv's c_env.fuel_hi / c_env.air_lo columns (read back as strings)
        return repr(float(v)) if math.isfinite(v) else ""
    try:
        f = float(v)
    except (TypeError, ValueError):
        return str(v)
    return repr(f) if math.isfinite(f) else ""


def write_trend_csv(
    path: str | Path, rows: Sequence[Mapping[str, Any]], columns: Iterable[str] | None = None
) -> Path:
    """One row per tick; columns in first-seen order unless given."""
    if columns is None:
        cols: list[str] = []
        seen: set[str] = set()
        for r in rows:
            for k in r:
                if k not in seen:
                    seen.add(k)
                    cols.append(k)
    else:
        cols = list(columns)
    p = Path(path)
    import io

    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(cols)
    for r in rows:
        w.writerow([_cell(r.get(c)) for c in cols])
    _atomic_write(p, buf.getvalue())
    return p


def read_trend_csv(path: str | Path) -> list[dict[str, float | str | None]]:
    """Read a trend.csv back: numbers as float, empty cells as None, text (state, quality) as str."""

    def value(v: str | None) -> float | str | None:
        if v in ("", None):
            return None
        try:
            return float(v)
        except ValueError:
            return v

    with open(path, encoding="utf-8", newline="") as fh:
        return [{k: value(v) for k, v in row.items()} for row in csv.DictReader(fh)]
