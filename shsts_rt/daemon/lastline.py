"""The last line: the daemon's own limits on what is written, after the controller. Pure: no I/O, no
clock, no loop state; one function, :func:`last_line`, from a request and what the tick knows to
(commands, tags).

Requests (what the fallback decided the outputs are, :mod:`shsts_rt.daemon.fallback`):

* a :class:`~shsts_rt.control.api.ControlOutput` (``normal``): per-tick slew limit (manual channels
  too: an operator typo cannot jump an actuator; fuel only on increases, a fuel cut is the safe direction
  and is never slowed), the measured-AFR guard (measured AFR below ``limits.afr_guard`` with more than
  ``limits.guard_min_fuel_kg_s`` of fuel: fuel may not rise, air may not fall), then the register range
  (the PLC would reject the whole FC16, heartbeat included);
* :data:`HOLD` (``hold``, gap 1 of docs/reliability.md): air the command that holds the valve *position*
  (the servo-valve cylinder integrates its input, eq 11): 0 V, the PLC's own fallback, or where the air
  observer has learnt an input disturbance that would close the valve at 0 V, the command that balances
  it (``air_balance_v``, never below 0 V: see :func:`hold_air_v`); fuel the last
  command, but never above what the last GOOD measured air burns at the envelope's afr_min, the held
  command's flow estimated with the highest static gain the envelope allows for
  (``control.fuel.model.gain`` x ``control.envelope.fuel_gain_factors[1]``), or the pump gain the
  controller has learnt when it has one; never below the safe fuel command; clamped to the register range;
* :data:`SAFE` (``safe``, ``lockout``): the configured safe commands, as they are.

Tags (the historian's ``limited`` column). Decision: **one vocabulary, two namespaces told apart by a
dot**. A dotted tag (``env.fuel_rich``, ``env.fuel_cmd``, ``fuel.rate``) is the controller's own
(control/limits.py, control/nsmpc.py, control/lmpc.py: ``<stage>.<what>``); an undotted tag is this last
line's, ``<channel>_<limit>`` or ``<limit>_<channel>`` as listed in :data:`TAGS`. The last line's tags
keep their historical values: they are documented column values (docs/daemon.md ``hold_fuel_rich``,
docs/identify.md and ``identify.live.GUARD_FLAGS`` match ``rich_guard_fuel``, ``rich_guard_air`` and
``hold_fuel_rich``; tests match ``fuel_slew``, ``fuel_range``, ``air_range``), so renaming them to a
dotted ``lastline.*`` form would change what existing evaluators and exported files mean. The record
lists this line's tags first, then the controller's.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Final, Literal

from ..control.api import ControlOutput, Measurements
from ..control.limits import clamp, fuel_limit_lpm
from ..units import lpm_to_kg_s
from .config import afr_of

# the last line's tags (historian ``limited`` column), each named once here
FUEL_SLEW: Final = "fuel_slew"
AIR_SLEW: Final = "air_slew"
RICH_GUARD_FUEL: Final = "rich_guard_fuel"
RICH_GUARD_AIR: Final = "rich_guard_air"
FUEL_RANGE: Final = "fuel_range"
AIR_RANGE: Final = "air_range"
HOLD_FUEL_RICH: Final = "hold_fuel_rich"
TAGS: Final = (FUEL_SLEW, AIR_SLEW, RICH_GUARD_FUEL, RICH_GUARD_AIR, FUEL_RANGE, AIR_RANGE, HOLD_FUEL_RICH)

Request = Literal["hold", "safe"]
HOLD: Final[Request] = "hold"
SAFE: Final[Request] = "safe"


@dataclass(frozen=True)
class LastLineConfig:
    """Everything the last line reads from the configuration and the register map."""

    fuel_range_v: tuple[float, float]
    air_range_v: tuple[float, float]
    fuel_slew_v_per_tick: float
    air_slew_v_per_tick: float
    afr_guard: float
    guard_min_fuel_kg_s: float
    density_kg_per_l: float
    safe_fuel_cmd_v: float
    safe_air_cmd_v: float
    envelope: Any = None  # control.envelope (EnvelopeConfig) or None: no hold cap without it
    fuel_model_gain: float | None = None  # control.fuel.model.gain, L/min per V

    @classmethod
    def of(cls, cfg: Any, regmap: Any, density_kg_per_l: float) -> LastLineConfig:
        """From a DaemonConfig and a RegisterMap; ``density_kg_per_l`` the loop's fuel density."""
        lim, fb = cfg.limits, cfg.fallback
        model = getattr(getattr(cfg.control, "fuel", None), "model", None)
        return cls(
            fuel_range_v=regmap.limits("fuel_cmd"),
            air_range_v=regmap.limits("air_cmd"),
            fuel_slew_v_per_tick=lim.fuel_slew_v_per_tick,
            air_slew_v_per_tick=lim.air_slew_v_per_tick,
            afr_guard=lim.afr_guard,
            guard_min_fuel_kg_s=lim.guard_min_fuel_kg_s,
            density_kg_per_l=density_kg_per_l,
            safe_fuel_cmd_v=fb.safe_fuel_cmd_v,
            safe_air_cmd_v=fb.safe_air_cmd_v,
            envelope=getattr(cfg.control, "envelope", None),
            fuel_model_gain=getattr(model, "gain", None),
        )


def last_line(
    request: ControlOutput | Request,
    previous: tuple[float, float],
    cfg: LastLineConfig,
    *,
    meas: Measurements | None = None,
    last_good_air_kg_s: float | None = None,
    fuel_gain_learnt: float | None = None,
    air_balance_v: float | None = None,
) -> tuple[tuple[float, float], list[str]]:
    """The commands to write (fuel V, air V) and the tags of the limits that acted.

    ``previous``: the commands the actuators have (last written or adopted). A controller output needs
    ``meas`` (the tick's GOOD measurements, for the AFR guard); a hold uses ``last_good_air_kg_s`` and
    ``fuel_gain_learnt`` (the controller's estimate of the pump gain, L/min per V) for its fuel cap, and
    ``air_balance_v`` (the air command that holds the valve still under the learnt input disturbance,
    quality.InputQuality.air_balance_v; None: 0 V) for its air command."""
    if isinstance(request, ControlOutput):
        if meas is None:
            raise ValueError("a controller output needs the tick's measurements for the AFR guard")
        return _limit(request, previous, meas, cfg)
    if request == HOLD:
        return _hold(previous, cfg, last_good_air_kg_s, fuel_gain_learnt, air_balance_v)
    if request == SAFE:
        return (cfg.safe_fuel_cmd_v, cfg.safe_air_cmd_v), []
    raise ValueError(f"unknown last-line request {request!r} (a ControlOutput, 'hold' or 'safe')")


def _limit(
    out: ControlOutput, previous: tuple[float, float], meas: Measurements, cfg: LastLineConfig
) -> tuple[tuple[float, float], list[str]]:
    limited: list[str] = []
    prev_f, prev_a = previous
    fuel, air = out.fuel_cmd_v, out.air_cmd_v
    # slew; fuel only on increases ("fuel leads on decrease": a cut is never slowed here)
    if fuel - prev_f > cfg.fuel_slew_v_per_tick:
        fuel = prev_f + cfg.fuel_slew_v_per_tick
        limited.append(FUEL_SLEW)
    if abs(air - prev_a) > cfg.air_slew_v_per_tick:
        air = prev_a + math.copysign(cfg.air_slew_v_per_tick, air - prev_a)
        limited.append(AIR_SLEW)
    # measured-AFR guard: while the measured mixture is rich, fuel may not rise and air may not fall
    fuel_kg_s = lpm_to_kg_s(meas.fuel_lpm, cfg.density_kg_per_l)
    if (
        fuel_kg_s > cfg.guard_min_fuel_kg_s
        and afr_of(meas.fuel_lpm, meas.air_kg_s, cfg.density_kg_per_l) < cfg.afr_guard
    ):
        if fuel > prev_f:
            fuel = prev_f
            limited.append(RICH_GUARD_FUEL)
        if air < prev_a:
            air = prev_a
            limited.append(RICH_GUARD_AIR)
    # register range
    f_lo, f_hi = cfg.fuel_range_v
    a_lo, a_hi = cfg.air_range_v
    if not f_lo <= fuel <= f_hi:
        fuel = clamp(fuel, f_lo, f_hi)
        limited.append(FUEL_RANGE)
    if not a_lo <= air <= a_hi:
        air = clamp(air, a_lo, a_hi)
        limited.append(AIR_RANGE)
    return (fuel, air), limited


def _hold(
    previous: tuple[float, float],
    cfg: LastLineConfig,
    last_good_air_kg_s: float | None,
    fuel_gain_learnt: float | None,
    air_balance_v: float | None = None,
) -> tuple[tuple[float, float], list[str]]:
    limited: list[str] = []
    fuel, _ = previous
    air = hold_air_v(air_balance_v)
    env = cfg.envelope
    if env is not None and last_good_air_kg_s is not None:
        # the fuel flow the held command gives at the highest gain the envelope allows for (not the fuel
        # reading, often the suspect input in a hold), or the gain learnt from the running rig
        if fuel_gain_learnt is not None:
            g_hi = fuel_gain_learnt
        else:
            if cfg.fuel_model_gain is None:
                raise ValueError("the hold's fuel cap needs control.fuel.model.gain")
            g_hi = cfg.fuel_model_gain * env.fuel_gain_factors[1]
        cap = fuel_limit_lpm(env, last_good_air_kg_s) / g_hi
        if fuel > cap:
            fuel = max(cap, cfg.safe_fuel_cmd_v)
            limited.append(HOLD_FUEL_RICH)
    return (clamp(fuel, *cfg.fuel_range_v), clamp(air, *cfg.air_range_v)), limited


# a learnt balance below this holds at 0 V: over a 3-tick hold it drifts the air by < 0.5 % of the flow
# (0.01 V x k' 0.148 kg/s per V s x 3 s), and it is within the observer's own wander on a quiet rig (a hold
# with the balance 0.0019 V instead of 0 V re-routed lmpc's chaotic air_delay_2s seed 7, rich ticks 4 -> 7)
HOLD_BALANCE_MIN_V: Final = 0.01


def hold_air_v(balance_v: float | None) -> float:
    """The hold's air command: the balance when it is at least HOLD_BALANCE_MIN_V, else 0 V. Decision,
    measured (tests/test_faults_sensor.py
    ``test_hold_keeps_the_air_valve_still_under_a_learnt_input_disturbance``): at 0 V a servo-amplifier
    offset of -0.1 V, which the loop had balanced with +0.1 V, closed the valve by 2.5 % of the flow per
    tick, and the held fuel ran at AFR 13.75 (below afr_min 14.0) on the third held tick; with the balance
    the air stays within 0.1 %. Never below 0 V: a balance below 0 V holds a valve that 0 V lets *open*
    (lean, the safe side), and a balance learnt wrong (a sensor fault's first ticks) can then only open
    the valve, never close it onto held fuel."""
    if balance_v is None or not math.isfinite(balance_v) or balance_v < HOLD_BALANCE_MIN_V:
        return 0.0
    return float(balance_v)
