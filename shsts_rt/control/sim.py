"""Closed loop in-process, the bare controller against a plant (pure, deterministic, no daemon).

Per tick k at t = t0 + k dt (the daemon's order): read the flowmeters -> float32 (as the register map
carries them) -> ``controller.step`` -> commands -> float32 -> ``plant.step(commands, dt)``. The record
holds, per tick, the values at the tick time: setpoints, readings, actual flows (the plant state at t,
before the step), commands and the controller's components.

This is for the controller's own contract and envelope tests (bumpless start, manual, slew and range, a
rich or out-of-range demand that the daemon's operator checks would refuse before the controller saw
it). The paper's cases are scenario files (``hil/scenarios/``) run by the HIL runner (``shsts-rt hil
run``, ``--inprocess`` for the daemon's loop without the socket) and measured by ``hil/evaluate.py``:
one harness, one results table (``shsts-rt hil bench``).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any, Protocol

import numpy as np

from .api import Measurements, RigController, Setpoints

SpSchedule = Setpoints | Sequence[tuple[float, Setpoints]]


class PlantLike(Protocol):
    @property
    def t(self) -> float: ...
    def step(self, fuel_cmd_v: float, air_cmd_v: float, dt: float) -> None: ...
    def measured(self) -> tuple[float, float]: ...
    def actual(self) -> tuple[float, float]: ...


def f32(x: float) -> float:
    """Round to IEEE-754 single precision (what a float32 register pair holds)."""
    return float(np.float32(x))


def setpoint_at(schedule: SpSchedule, t: float) -> Setpoints:
    """The setpoints in force at time t (a constant, or (t_s, Setpoints) change points)."""
    if isinstance(schedule, Setpoints):
        return schedule
    current = schedule[0][1]
    for t_s, sp in schedule:
        if t + 1e-9 >= t_s:
            current = sp
    return current


def simulate(
    plant: PlantLike,
    controller: RigController,
    sp_schedule: SpSchedule,
    duration_s: float,
    dt: float = 1.0,
    init_cmds: tuple[float, float] | None = None,
) -> dict[str, Any]:
    """Run ``duration_s / dt`` ticks; returns numpy arrays keyed t, fuel_sp, air_sp, afr, fuel_meas,
    air_meas, fuel_act, air_act, fuel_cmd, air_cmd, plus ``components`` (dict of arrays, one per key) and
    ``limited`` (list of tuples). ``init_cmds``: call ``controller.initialise`` with these commands (the
    actuators' present values, e.g. from ``plant.settle``) before the first tick."""
    n = int(round(duration_s / dt))
    keys = (
        "t",
        "fuel_sp",
        "air_sp",
        "afr",
        "fuel_meas",
        "air_meas",
        "fuel_act",
        "air_act",
        "fuel_cmd",
        "air_cmd",
    )
    rec: dict[str, list[float]] = {k: [] for k in keys}
    comps: dict[str, list[float]] = {}
    limited: list[tuple[str, ...]] = []
    t0 = plant.t
    for k in range(n):
        t = t0 + k * dt
        sp = setpoint_at(sp_schedule, t - t0)
        mf, ma = plant.measured()
        meas = Measurements(f32(mf), f32(ma))
        if k == 0 and init_cmds is not None:
            controller.initialise(sp, meas, init_cmds[0], init_cmds[1])
        out = controller.step(sp, meas, dt)
        uf, ua = f32(out.fuel_cmd_v), f32(out.air_cmd_v)
        af, aa = plant.actual()
        for key, v in zip(
            keys,
            (t, sp.fuel_lpm, sp.air_kg_s, sp.afr, meas.fuel_lpm, meas.air_kg_s, af, aa, uf, ua),
            strict=True,
        ):
            rec[key].append(v)
        for ck, cv in out.components.items():
            comps.setdefault(ck, [0.0] * k).append(cv)
        limited.append(out.limited)
        plant.step(uf, ua, dt)
    result: dict[str, Any] = {k: np.asarray(v, dtype=float) for k, v in rec.items()}
    result["components"] = {k: np.asarray(v, dtype=float) for k, v in comps.items()}
    result["limited"] = limited
    return result
