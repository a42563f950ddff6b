"""Fuzzy-PI cross-coupling coordinator (paper Sec. 3.2, Fig. 2, Table 1).

Symbols (units)
---------------
delta_f, delta_a   deviations of the estimated actual fuel / air flows from their setpoints, each
                   normalised by its setpoint (1)
e_sync             synchronisation error delta_a - delta_f (1); with setpoints in the target ratio this
                   is the paper's "fuel x 14.7 against air" error, to first order the relative AFR error
E, EC              fuzzy inputs e_sync / e_range and (d e_sync / dt) / ec_range, clipped to (-1, 1)
K_p, K_I           K_p0 + Delta-K_p, K_I0 + Delta-K_I per channel (Delta-K from Table 1)
corr_f, corr_a     relative setpoint corrections (1): fuel_ref = sp_f (1 + corr_f), air_ref = sp_a (1 + corr_a)

Law: corr_f = +(K_p,f e_sync + K_I,f I), corr_a = -(K_p,a e_sync + K_I,a I), I = int e_sync dt, so each
flow moves towards the other's deviation (fuel follows an air upset, Fig. 7; air follows a fuel upset,
Fig. 8) while each channel's own loop still returns its flow to its setpoint: the common mode is the
loops' business, the differential mode the coordinator's. At rest e_sync = 0 forces I = 0 (the two
corrections have opposite signs), so the coordinator leaves no offset.

Decisions (the paper is silent): corrections act on the channel *references*, not on the raw commands, so
the channel loops do not fight them (the fuel loop also gets the static feed-forward of its correction,
see nsmpc.py); the error uses the channels' predicted (undelayed) flows, not the raw readings, because the
readings arrive 1 s (air) and 3 s (fuel) late; the integral is frozen whenever the safety envelope
limited a reference (anti-windup) and the corrections are bounded by +-max_corr of the setpoint.
"""

from __future__ import annotations

import math

from .config import CoordinatorConfig
from .fuzzy import mamdani


class FuzzyPiCoordinator:
    def __init__(self, cfg: CoordinatorConfig) -> None:
        self.cfg = cfg
        self.reset()

    def reset(self) -> None:
        self.integral = 0.0
        self.e_prev: float | None = None
        self.last: dict[str, float] = dict.fromkeys(
            ("e_sync", "ec", "kp_f", "ki_f", "kp_a", "ki_a", "fuel_corr", "air_corr"), 0.0)

    def gains(self, E: float, EC: float) -> tuple[float, float, float, float]:
        """(K_p,f, K_I,f, K_p,a, K_I,a): base gains plus the fuzzy Delta-K (Table 1, paper domains)."""
        c = self.cfg
        if not c.fuzzy:
            return c.kp0_fuel, c.ki0_fuel, c.kp0_air, c.ki0_air
        g = c.grid_points
        return (max(0.0, c.kp0_fuel + mamdani(E, EC, c.dkp_fuel, g)),
                max(0.0, c.ki0_fuel + mamdani(E, EC, c.dki_fuel, g)),
                max(0.0, c.kp0_air + mamdani(E, EC, c.dkp_air, g)),
                max(0.0, c.ki0_air + mamdani(E, EC, c.dki_air, g)))

    def step(self, fuel_hat: float, air_hat: float, fuel_sp: float, air_sp: float, dt: float,
             freeze: bool = False) -> tuple[float, float]:
        """Relative corrections (corr_f, corr_a) for this period. ``freeze`` holds the integral."""
        c = self.cfg
        if fuel_sp <= 0 or air_sp <= 0:  # no ratio to hold (light-off, purge): do nothing
            self.reset()
            return 0.0, 0.0
        e = (air_hat - air_sp) / air_sp - (fuel_hat - fuel_sp) / fuel_sp
        ec = 0.0 if self.e_prev is None else (e - self.e_prev) / dt
        self.e_prev = e
        E = max(-1.0, min(1.0, e / c.e_range))
        EC = max(-1.0, min(1.0, ec / c.ec_range))
        kp_f, ki_f, kp_a, ki_a = self.gains(E, EC)
        if not freeze:
            self.integral += e * dt
        # bound the integral so that its share alone cannot exceed the correction bound
        ki_max = max(ki_f, ki_a, 1e-12)
        lim = c.max_corr / ki_max
        self.integral = max(-lim, min(lim, self.integral))
        corr_f = max(-c.max_corr, min(c.max_corr, kp_f * e + ki_f * self.integral))
        corr_a = max(-c.max_corr, min(c.max_corr, -(kp_a * e + ki_a * self.integral)))
        assert math.isfinite(corr_f) and math.isfinite(corr_a)
        self.last = {"e_sync": e, "ec": ec, "kp_f": kp_f, "ki_f": ki_f, "kp_a": kp_a, "ki_a": ki_a,
                     "fuel_corr": corr_f, "air_corr": corr_a}
        return corr_f, corr_a
