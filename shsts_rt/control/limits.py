"""The controller's limits: clamp and the combustion cross-limiting safety envelope.

These act inside the controller (tags ``env.*`` in the historian's ``limited`` column). The daemon's own
last line after the controller (register range, per-tick slew, the measured-AFR guard and the hold
commands; undotted tags) is :mod:`shsts_rt.daemon.lastline`, which uses :func:`clamp` and
:func:`fuel_limit_lpm` from here. The controllers' per-channel rate limits are their own
(``control.<ch>.rate_v_per_s``, tag ``<ch>.rate``).

Cross-limiting (reliability-and-safety.md sec. 4; "air leads on increase, fuel leads on decrease"):

    fuel_ref = min(D_fuel, A / R_min)          low select: fuel never above what the measured air burns
    air_ref  = max(D_air,  F * R_min)          high select: air never below what the measured fuel needs
    optional lean limits (double cross-limiting): fuel_ref >= A / R_max, air_ref <= F * R_max; the rich
    limit wins when the two conflict (it is applied last)

with F, A the *measured* fuel (converted to kg/s with the density) and air mass flows and R_min the
minimum allowed AFR. On a load increase the air demand rises at once while the fuel reference waits for
the measured air; on a decrease the fuel follows at once and the air waits for the measured fuel.

The fuel *command* guard (``rich_cmd_guard``): the selects bound references, not the loop's own
transients, so the fuel command is also capped where the fuel flow one period ahead could exceed
A_lo / R_min for any plant within the envelope's ranges (gain factors, dead-time margin): the rig loop
keeps an upper bound of the actual fuel flow and a lower bound of the actual air flow
(``predictor.FlowBounds``) for the guard alone, so a controller without a predictor does not weaken it,
and a rig whose pump gain or dead time differs from the model's does not either. Every select that acts
is reported by name in ``limited``.
"""

from __future__ import annotations

from ..units import kg_s_to_lpm, lpm_to_kg_s
from .config import EnvelopeConfig

__all__ = ["kg_s_to_lpm", "lpm_to_kg_s"]  # re-exported: the conversions live in shsts_rt.units


def clamp(u: float, lo: float, hi: float) -> float:
    return lo if u < lo else hi if u > hi else u


def cross_limit(
    cfg: EnvelopeConfig,
    fuel_demand_lpm: float,
    air_demand_kg_s: float,
    fuel_meas_lpm: float,
    air_meas_kg_s: float,
    *,
    afr_min: float | None = None,
) -> tuple[float, float, list[str]]:
    """(fuel_ref L/min, air_ref kg/s, names of the selects that acted).

    ``afr_min``: the R_min of this tick when the rig loop tightens it (a setpoint transient, see
    TwoChannelController); never below ``cfg.afr_min`` (only ever leaner)."""
    r_min = cfg.afr_min if afr_min is None else max(cfg.afr_min, afr_min)
    rho = cfg.fuel_density_kg_per_l
    acted: list[str] = []
    fuel = fuel_demand_lpm
    air = air_demand_kg_s
    f_kg = lpm_to_kg_s(max(fuel_meas_lpm, 0.0), rho)
    a = max(air_meas_kg_s, 0.0)
    if cfg.afr_max is not None:  # lean limits first; the rich limits below win a conflict
        fuel_lo = kg_s_to_lpm(a / cfg.afr_max, rho)
        if fuel < fuel_lo:
            fuel = fuel_lo
            acted.append("env.fuel_lean")
        air_hi = f_kg * cfg.afr_max
        if air > air_hi:
            air = air_hi
            acted.append("env.air_lean")
    fuel_hi = kg_s_to_lpm(a / r_min, rho)
    if fuel > fuel_hi:
        fuel = fuel_hi
        acted.append("env.fuel_rich")
    air_lo = f_kg * r_min
    if air < air_lo:
        air = air_lo
        acted.append("env.air_rich")
    return fuel, air, acted


def fuel_limit_lpm(cfg: EnvelopeConfig, air_kg_s: float, *, afr_min: float | None = None) -> float:
    """The most fuel (L/min) an air flow burns at R_min (``afr_min`` as in :func:`cross_limit`: a tighter
    R_min of this tick, never below ``cfg.afr_min``)."""
    r_min = cfg.afr_min if afr_min is None else max(cfg.afr_min, afr_min)
    return kg_s_to_lpm(max(air_kg_s, 0.0) / r_min, cfg.fuel_density_kg_per_l)
