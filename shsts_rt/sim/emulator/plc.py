"""The field-PLC program in front of the plant: pure, synchronous, no sockets (interfaces.md §1-2).

``PlcCore`` owns the register images and the plant. The Modbus server (``server.py``) only moves words
between the wire and this object, so every PLC rule here is testable without a socket and is the same
in-process and over TCP.

PLC rules (decisions where interfaces.md leaves room are marked *):

* Range checks: a write that would put a holding value outside its [min, max] (``config/plc.yaml``), or a
  non-finite float, is rejected with Modbus exception 3 and nothing is stored, stepped or echoed; so is a
  write that covers only one word of a float32 (a PLC with typed tags refuses it). A write outside the
  holding block gets exception 2.
* Outputs to the plant, in priority order: watchdog tripped -> fuel 0 V, air 0 V (valve holds);
  *local/manual (``local_manual``, status bit 3) -> the outputs held from the moment local was selected,
  remote writes are stored but not applied; *remote not enabled (``command_word`` bit 0 clear) ->
  fuel 0 V, air 0 V: the PLC applies network commands only with the remote permissive set;
  *drive faults (``faults.fuel_drive`` / ``faults.air_servo``, status bits 1 / 2) -> that output 0 V.
  Otherwise ``fuel_cmd`` and ``air_cmd`` as written.
* Watchdog on *plant* time: when ``heartbeat`` has not changed for ``watchdog_s`` the PLC trips (status bit
  0), forces fuel 0 V / air 0 V, and latches. *It is armed by the first accepted write (as a Beckhoff
  BK9000 coupler arms on its first write telegram), so an emulator nobody has talked to yet does not sit
  tripped. Reset: the heartbeat has moved since the trip AND a write raises ``command_word`` bit 1
  (a rising edge: a reset bit held at 1 never re-arms the outputs by itself).
* lockstep: a write that changes ``heartbeat`` steps the plant exactly ``period_s`` with the outputs that
  this same write produces, then refreshes the input image (measurements at the new plant time,
  ``heartbeat_echo``, ``plc_cycle`` + 1, status). A write with an unchanged heartbeat only stores.
* realtime: :meth:`advance` (the server's timer) sub-steps the plant in fixed ``substep_s`` steps on the
  plant-time grid and refreshes the input image every ``scan_s`` (one PLC scan = ``plc_cycle`` + 1).
  Writes are applied at once (the next sub-step uses them) and echoed at the next scan.
* Sensor fault injection (``faults``): per channel None | "nan" | "inf" | "freeze" (value held at the last
  reading), an additive offset, a one-scan spike; ``faults.freeze_cycle`` stops the whole input image
  (stale PLC: ``plc_cycle`` frozen too).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

from ...registers import (
    CMD_REMOTE_ENABLE,
    CMD_WATCHDOG_RESET,
    STATUS_AIR_SERVO_FAULT,
    STATUS_FUEL_DRIVE_FAULT,
    STATUS_LOCAL_MANUAL,
    STATUS_WATCHDOG_TRIPPED,
    RegisterMap,
)
from ..plant import Plant

ILLEGAL_ADDRESS = 2
ILLEGAL_VALUE = 3
SensorFault = Literal["nan", "inf", "freeze"] | None


@dataclass
class Faults:
    """Test-only fault injection on the PLC side (the server adds the network faults)."""

    fuel: SensorFault = None
    air: SensorFault = None
    fuel_offset: float = 0.0  # L/min added to the reading
    air_offset: float = 0.0  # kg/s added to the reading
    fuel_spike: float = 0.0  # added to the next scan's reading only, then cleared
    air_spike: float = 0.0
    freeze_cycle: bool = False  # the input image stops updating (stale data, plc_cycle frozen)
    fuel_drive: bool = False  # inverter fault: fuel output 0 V, status bit 1
    air_servo: bool = False  # servo fault: air output 0 V (valve holds), status bit 2


class PlcCore:
    def __init__(
        self,
        plant: Plant,
        regmap: RegisterMap,
        mode: Literal["lockstep", "realtime"] = "lockstep",
        period_s: float = 1.0,
        watchdog_s: float = 3.0,
        substep_s: float = 0.01,
        scan_s: float = 0.1,
    ) -> None:
        if mode not in ("lockstep", "realtime"):
            raise ValueError(f"PLC mode must be 'lockstep' or 'realtime', got {mode!r}")
        for name, v in (("period_s", period_s), ("watchdog_s", watchdog_s), ("substep_s", substep_s)):
            if not (v > 0 and math.isfinite(v)):
                raise ValueError(f"{name} must be a positive number of seconds, got {v!r}")
        if not scan_s >= substep_s:
            raise ValueError(f"scan_s ({scan_s}) must be at least substep_s ({substep_s})")
        self.plant = plant
        self.regmap = regmap
        self.mode = mode
        self.period_s = period_s
        self.watchdog_s = watchdog_s
        self.substep_s = substep_s
        self.scan_s = scan_s
        self.faults = Faults()
        self.local_manual = False
        self._scan_every = max(1, round(scan_s / substep_s))
        self._reset_registers()
        self.refresh_inputs()

    # -- state -------------------------------------------------------------------------------------------
    def _reset_registers(self) -> None:
        self._hr = [0] * self.regmap.holding_count
        self._hv = self.regmap.decode_holding(self._hr)
        self._echo = 0
        self._cycle = 0
        self._armed = False
        self.tripped = False
        self._hb_moved_since_trip = False
        self._t_hb = self.plant.t  # plant time of the last heartbeat change
        self._pending = 0.0  # realtime: plant time owed to the plant (< substep_s)
        self._substeps = 0
        self._held = (0.0, 0.0)  # outputs held in local/manual
        self._last_readings = self.plant.measured()
        self._ir = [0] * self.regmap.input_count
        self.trips = 0  # how many times the watchdog tripped (diagnostics)
        self.partial_writes = 0  # writes refused for covering one word of a float32 (exception 3)

    def reboot(self) -> None:
        """PLC restart: registers read zero, watchdog disarmed, cycle counter restarts; the plant keeps
        its physics (the pump and valve do what the now-zero outputs say)."""
        self._reset_registers()
        self.refresh_inputs()

    def preset(self, fuel_cmd_v: float, air_cmd_v: float, command_word: int = CMD_REMOTE_ENABLE) -> None:
        """Load the holding image as if a client had written it (e.g. with Plant.settle's commands), so
        the plant holds its operating point from the start. Does not arm the watchdog."""
        values = dict(self._hv, fuel_cmd=fuel_cmd_v, air_cmd=air_cmd_v, command_word=command_word)
        bad = self.regmap.holding_violations(values)
        if bad:
            raise ValueError(f"preset rejected: {'; '.join(bad)}")
        self._hr = self.regmap.encode_holding(values)
        self._hv = self.regmap.decode_holding(self._hr)

    @property
    def holding_values(self) -> dict[str, float]:
        return dict(self._hv)

    @property
    def input_values(self) -> dict[str, float]:
        return self.regmap.decode_inputs(self._ir)

    @property
    def plc_cycle(self) -> int:
        return self._cycle

    # -- Modbus-facing -------------------------------------------------------------------------------------
    def read_inputs(self) -> list[int]:
        return list(self._ir)

    def read_holding(self) -> list[int]:
        return list(self._hr)

    def write_holding(self, address: int, values: list[int]) -> int | None:
        """FC16 semantics. None = accepted; 2 = outside the holding block; 3 = out of range (nothing
        stored, nothing stepped)."""
        off = address - self.regmap.holding_start
        if off < 0 or off + len(values) > self.regmap.holding_count or not values:
            return ILLEGAL_ADDRESS
        end = address + len(values)
        for spec in self.regmap.holdings.values():  # a typed PLC tag is written whole or not at all
            covered = min(end, spec.address + spec.width) - max(address, spec.address)
            if 0 < covered < spec.width:
                self.partial_writes += 1
                return ILLEGAL_VALUE
        image = list(self._hr)
        image[off : off + len(values)] = [int(v) & 0xFFFF for v in values]
        new = self.regmap.decode_holding(image)
        if self.regmap.holding_violations(new):
            return ILLEGAL_VALUE
        old = self._hv
        self._hr, self._hv = image, new
        self._armed = True
        hb_changed = new["heartbeat"] != old["heartbeat"]
        if hb_changed:
            self._t_hb = self.plant.t
            if self.tripped:
                self._hb_moved_since_trip = True
        reset_edge = bool(int(new["command_word"]) & CMD_WATCHDOG_RESET) and not (
            int(old["command_word"]) & CMD_WATCHDOG_RESET
        )
        if self.tripped and reset_edge and self._hb_moved_since_trip:
            self.tripped = False
            self._hb_moved_since_trip = False
        self._echo = int(new["heartbeat"])
        if self.mode == "lockstep" and hb_changed:
            self._step(self.period_s)
            self.refresh_inputs()
        elif self.mode == "lockstep":
            self.refresh_inputs(count_cycle=False)  # echo/status now; no PLC update of the plant
        return None

    # -- time ----------------------------------------------------------------------------------------------
    def advance(self, dt: float) -> None:
        """Let ``dt`` seconds of plant time pass with the current outputs (realtime timer; tests may call
        it in lockstep too, e.g. to let the watchdog run out). Steps on the fixed ``substep_s`` grid."""
        if not dt >= 0:
            raise ValueError(f"advance() needs dt >= 0, got {dt!r}")
        self._pending += dt
        h = self.substep_s
        while self._pending >= h - 1e-12:
            self._pending -= h
            self._step(h)
            self._substeps += 1
            if self._substeps % self._scan_every == 0:
                self.refresh_inputs()

    def _step(self, h: float) -> None:
        fuel_v, air_v = self.outputs()
        self.plant.step(fuel_v, air_v, h)
        self._check_watchdog()

    def _check_watchdog(self) -> None:
        if (
            self._armed
            and not self.tripped
            and not self.local_manual
            and self.plant.t - self._t_hb >= self.watchdog_s - 1e-9
        ):
            self.tripped = True
            self._hb_moved_since_trip = False
            self.trips += 1

    def outputs(self) -> tuple[float, float]:
        """(fuel_v, air_v) the PLC drives right now (see the module docstring for the priorities)."""
        if self.tripped:
            return 0.0, 0.0
        if self.local_manual:
            return self._held
        if not int(self._hv["command_word"]) & CMD_REMOTE_ENABLE:
            return 0.0, 0.0
        fuel_v = 0.0 if self.faults.fuel_drive else float(self._hv["fuel_cmd"])
        air_v = 0.0 if self.faults.air_servo else float(self._hv["air_cmd"])
        self._held = (fuel_v, air_v)
        return fuel_v, air_v

    def set_local_manual(self, on: bool) -> None:
        """Operator key switch at the PLC: local/manual holds the present outputs and ignores remote."""
        if on and not self.local_manual:
            self._held = self.outputs()
        self.local_manual = on
        if not on:
            self._t_hb = self.plant.t  # do not trip on the time spent in local

    def status(self) -> int:
        s = 0
        if self.tripped:
            s |= STATUS_WATCHDOG_TRIPPED
        if self.faults.fuel_drive:
            s |= STATUS_FUEL_DRIVE_FAULT
        if self.faults.air_servo:
            s |= STATUS_AIR_SERVO_FAULT
        if self.local_manual:
            s |= STATUS_LOCAL_MANUAL
        return s

    # -- input image -------------------------------------------------------------------------------------
    def _reading(self, value: float, last: float, fault: SensorFault, offset: float, spike: float) -> float:
        if fault == "nan":
            return math.nan
        if fault == "inf":
            return math.inf
        if fault == "freeze":
            return last
        return value + offset + spike

    def refresh_inputs(self, count_cycle: bool = True) -> None:
        """One PLC scan: copy the flowmeter readings, status, heartbeat echo and cycle into the IR image."""
        f = self.faults
        if f.freeze_cycle:
            return
        if count_cycle:
            self._cycle = (self._cycle + 1) & 0xFFFF
        fuel, air = self.plant.measured()
        last_f, last_a = self._last_readings
        fuel_r = self._reading(fuel, last_f, f.fuel, f.fuel_offset, f.fuel_spike)
        air_r = self._reading(air, last_a, f.air, f.air_offset, f.air_spike)
        if count_cycle:
            f.fuel_spike = f.air_spike = 0.0
        if f.fuel != "freeze":
            last_f = fuel_r
        if f.air != "freeze":
            last_a = air_r
        self._last_readings = (last_f, last_a)
        self._ir = self.regmap.encode_inputs(
            {
                "fuel_flow": fuel_r,
                "air_flow": air_r,
                "plc_status": self.status(),
                "heartbeat_echo": self._echo,
                "plc_cycle": self._cycle,
            }
        )
