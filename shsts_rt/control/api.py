"""The contract between the control algorithms and the loop that runs them (daemon, HIL, benchmarks).

Everything in ``shsts_rt.control`` is pure computation: no I/O, no asyncio, no clock; ``dt`` is passed in.
A *rig controller* owns both channels (fuel, air), their coordinator and the safety envelope, so the loop
calls one object per tick.

Units: fuel in L/min (what the gear flowmeter reads), air in kg/s, commands in volts
(fuel: frequency-inverter input 0..10 V; air: servo-amplifier input -10..+10 V).

Call sequence per tick (the daemon's quality checks decide which):

* ``initialise(sp, meas, fuel_cmd_v, air_cmd_v)``: bumpless (re)start. Internal state is reset so that the
  next ``step`` output equals the given commands (what the actuators already have) when nothing changed.
  Called at start-up and when leaving a hold/fallback period.
* ``step(sp, meas, dt, manual=None) -> ControlOutput``: one control period with GOOD measurements.
  Channels named in ``manual`` (``{"fuel": 2.1}``) output exactly that voltage; the controller tracks it
  (no adaptation on that channel) so that leaving manual is bumpless.
* ``track(fuel_cmd_v, air_cmd_v)``: what was actually written after the loop's own clamps/fallback, for
  anti-windup; a no-op when it equals the last output.

While a measurement is BAD the loop does not call ``step`` at all: adaptation and predictor history stay
frozen, which is how a bad sample is kept from poisoning the weights.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Protocol

CHANNELS = ("fuel", "air")


class InputError(ValueError):
    """A non-finite or otherwise unusable input reached a controller."""


@dataclass(frozen=True)
class Setpoints:
    fuel_lpm: float
    air_kg_s: float
    afr: float = 14.7  # target air/fuel mass ratio


@dataclass(frozen=True)
class Measurements:
    fuel_lpm: float  # gear flowmeter reading (3 s dead time)
    air_kg_s: float  # air mass flow reading (1 s dead time)


@dataclass
class ControlOutput:
    fuel_cmd_v: float
    air_cmd_v: float
    components: dict[str, float] = field(default_factory=dict)  # internals for the historian / trend.csv
    limited: tuple[str, ...] = ()  # which limits / envelope selects acted this tick (empty: none)

    def __post_init__(self) -> None:
        # plain floats, whatever the law computed them with: a numpy scalar is a float whose repr is
        # "np.float64(...)", which reached trend.csv as text (c_env.fuel_hi, c_env.air_lo, lmpc's)
        self.components = {k: float(v) for k, v in self.components.items()}
        self.fuel_cmd_v = float(self.fuel_cmd_v)
        self.air_cmd_v = float(self.air_cmd_v)


class RigController(Protocol):
    name: str

    def initialise(self, sp: Setpoints, meas: Measurements, fuel_cmd_v: float, air_cmd_v: float) -> None: ...

    def step(
        self, sp: Setpoints, meas: Measurements, dt: float, manual: dict[str, float] | None = None
    ) -> ControlOutput: ...

    def track(self, fuel_cmd_v: float, air_cmd_v: float) -> None: ...


def require_finite(**values: float) -> None:
    """Raise InputError naming the first non-finite value (the NaN/inf guard before any computation)."""
    for name, v in values.items():
        if not isinstance(v, int | float) or not math.isfinite(v):
            raise InputError(f"{name} must be a finite number, got {v!r}")


def check_step_inputs(
    sp: Setpoints, meas: Measurements, dt: float, manual: dict[str, float] | None = None
) -> dict[str, float]:
    """The input guard every RigController runs before a step (one copy: TwoChannelController, lmpc): every
    value finite, setpoints >= 0, AFR > 0, dt > 0, manual channels 'fuel' / 'air' with finite voltages;
    InputError naming what is wrong otherwise. Returns the manual voltages as a new dict."""
    require_finite(
        fuel_lpm_setpoint=sp.fuel_lpm,
        air_kg_s_setpoint=sp.air_kg_s,
        afr=sp.afr,
        fuel_lpm_measured=meas.fuel_lpm,
        air_kg_s_measured=meas.air_kg_s,
        dt=dt,
    )
    if sp.fuel_lpm < 0 or sp.air_kg_s < 0:
        raise InputError(f"setpoints must be >= 0, got fuel {sp.fuel_lpm} L/min, air {sp.air_kg_s} kg/s")
    if sp.afr <= 0:
        raise InputError(f"afr must be > 0, got {sp.afr}")
    if dt <= 0:
        raise InputError(f"dt must be > 0 s, got {dt}")
    manual = dict(manual or {})
    for ch, v in manual.items():
        if ch not in ("fuel", "air"):
            raise InputError(f"manual channel must be 'fuel' or 'air', got {ch!r}")
        require_finite(**{f"manual_{ch}_v": v})
    return manual
