"""One tick's record: :class:`TickRecord`, whose :meth:`TickRecord.row` is the historian's row.

The row's keys, their order and their values are the historian columns (daemon/historian.py), what
``run`` prints per tick (``on_tick``), ``ControlLoop.last_record`` and what ``status`` and ``identify``
read from it (``hil`` trend files and ``export --all`` take their columns from it). The dynamic columns
come where they always came: the residual monitor's (``resid_*``) after ``reconnects``, then the controller's
components (``c_<name>``, in the controller's order), then the fallback counters and the fuel reference
(appended later in the project's history, so the columns before them never moved).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any


@dataclass
class TickRecord:
    time: float  # wall clock (time.time()) at the tick's start
    t: float  # the loop clock at the tick's start
    k: int
    state: str
    mode_fuel: str
    mode_air: str
    sp_fuel_lpm: float
    sp_air_kg_s: float
    sp_afr: float
    fuel_lpm: float
    air_kg_s: float
    q_fuel: str
    q_air: str
    plc_status: int
    plc_cycle: float
    heartbeat_echo: float
    heartbeat: int
    link: bool
    written: bool
    fuel_cmd_v: float
    air_cmd_v: float
    ctrl_fuel_cmd_v: float
    ctrl_air_cmd_v: float
    limited: str  # comma-separated: the last line's tags, then the controller's (daemon/lastline.py)
    alarms: str  # comma-separated, sorted
    lateness_s: float
    duration_s: float
    overruns: int
    skipped: int
    reconnects: int
    trips: int
    lockouts: int
    resumes: int
    auto_recoveries: int
    fuel_ref_lpm: float
    residuals: dict[str, float] = field(default_factory=dict)  # quality.residuals(), in its order
    components: dict[str, float] = field(default_factory=dict)  # ControlOutput.components, in its order

    def row(self) -> dict[str, Any]:
        """The historian row: the fixed columns, ``resid_*``, ``c_*``, the fallback counters."""
        row: dict[str, Any] = {name: getattr(self, name) for name in _HEAD}
        row.update(self.residuals)
        for key, v in self.components.items():
            row[f"c_{key}"] = v
        for name in _TAIL:
            row[name] = getattr(self, name)
        return row


_HEAD = (
    "time",
    "t",
    "k",
    "state",
    "mode_fuel",
    "mode_air",
    "sp_fuel_lpm",
    "sp_air_kg_s",
    "sp_afr",
    "fuel_lpm",
    "air_kg_s",
    "q_fuel",
    "q_air",
    "plc_status",
    "plc_cycle",
    "heartbeat_echo",
    "heartbeat",
    "link",
    "written",
    "fuel_cmd_v",
    "air_cmd_v",
    "ctrl_fuel_cmd_v",
    "ctrl_air_cmd_v",
    "limited",
    "alarms",
    "lateness_s",
    "duration_s",
    "overruns",
    "skipped",
    "reconnects",
)
_TAIL = ("trips", "lockouts", "resumes", "auto_recoveries", "fuel_ref_lpm")
