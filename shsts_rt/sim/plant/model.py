"""The SHSTS plant: fuel (eqs 1-2) and air (eqs 3-12) subsystems, integrated exactly, with dead times,
actuator ranges, valve stroke limits, sensor noise/quantisation and scheduled disturbances.

Integration: both subsystems are linear between the input and the valve stroke, so each step is the exact
zero-order-hold solution x(t+h) = Ad(h) x(t) + Bd(h) u with [Ad Bd; 0 1] = expm([A B; 0 0] h)
(scipy.linalg.expm), cached per h. A 1 s step over the 812 rad/s cylinder mode is therefore exact, not an
Euler step. Disturbance edges that fall inside a step split it, so an offset starting at t = 50.0 acts
from exactly 50.0. The only nonlinear parts are static and evaluated at the step ends: the valve flow of
eq 9 (a function of x_p alone) and the stroke clamp x_p in [0, x_max] (an end stop: position clamped,
velocity and acceleration into the stop zeroed).

Time: ``t`` is ``t_base + n*h`` for a run of equal steps h (never accumulated by repeated addition), so
sample times stay exact and the dead times are exact integer sample shifts when h divides them.

Signals (units): fuel_cmd_v / air_cmd_v [V] as written by the PLC; q_f [L/min] actual fuel flow into the
combustor; q_a [kg/s] actual air flow; readings [L/min], [kg/s] = delayed + noise + quantisation.
"""

from __future__ import annotations

import copy
import math
from dataclasses import dataclass
from typing import Any

import numpy as np
import scipy.linalg

from . import air as airmod
from . import fuel as fuelmod
from .config import Disturbance, PlantConfig
from .delay import DelayLine


def zoh(A: np.ndarray, B: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact ZOH discretisation: expm([[A, B], [0, 0]] h) -> (Ad, Bd)."""
    n = A.shape[0]
    M = np.zeros((n + 1, n + 1))
    M[:n, :n] = A
    M[:n, n] = B
    E = scipy.linalg.expm(M * h)
    return E[:n, :n].copy(), E[:n, n].copy()


@dataclass
class PlantSnapshot:
    t_base: float
    n: int
    h: float
    x_f: np.ndarray
    x_a: np.ndarray
    fuel_delay: tuple[list[float], list[float], float]
    air_delay: tuple[list[float], list[float], float]
    rng_state: dict[str, Any]
    meas: tuple[float, float]
    applied: tuple[float, float]


class Plant:
    """One SHSTS rig (both channels). See the module docstring for the maths.

    ``Plant(cfg, seed)``: ``cfg`` from :func:`load_plant_config`; ``seed`` seeds the numpy Generator used
    for sensor noise, so runs are reproducible. The plant starts at rest (no flow); call :meth:`settle`
    to start at an operating point.
    """

    def __init__(self, cfg: PlantConfig, seed: int = 0) -> None:
        self.cfg = cfg
        self.seed = seed
        self.fuel_density_kg_per_l = cfg.fuel.rho_kg_m3 / 1000.0
        self.fuel_coefficients = fuelmod.fuel_coefficients(cfg.fuel)
        self.fuel_static_gain_lpm_per_v = self.fuel_coefficients.static_gain_lpm_per_v
        self.valve = airmod.ValveFlow(cfg.air)
        self.hydraulics = airmod.hydraulic_params(cfg.air)
        self.air_integrator_gain = airmod.integrator_gain(cfg.air)
        Af, Bf = fuelmod.fuel_state_space(self.fuel_coefficients)
        Aa, Ba = airmod.state_space(cfg.air)
        self._Af, self._Bf = np.array(Af), np.array(Bf)
        self._Aa, self._Ba = np.array(Aa), np.array(Ba)
        self._cache: dict[float, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]] = {}
        self._dist_f = tuple(d for d in cfg.disturbances if d.channel == "fuel")
        self._dist_a = tuple(d for d in cfg.disturbances if d.channel == "air")
        edges = set()
        for d in cfg.disturbances:
            edges.add(d.t_s)
            if d.until_s is not None:
                edges.add(d.until_s)
        self._edges = sorted(edges)
        s = cfg.sensors
        self._noise = s.noise
        self._sig = (s.fuel_sigma_lpm if s.noise else 0.0, s.air_sigma_kg_s if s.noise else 0.0)
        self._quant = (s.fuel_quantum_lpm, s.air_quantum_kg_s)
        self._rng = np.random.default_rng(seed)
        self._t_base, self._n, self._h = 0.0, 0, 0.0
        self._x_f = np.zeros(2)  # [q_f L/min, dq_f/dt L/min/s]
        self._x_a = np.zeros(4)  # [x_v m, x_p m, x_p' m/s, x_p'' m/s^2]
        self._fuel_delay = DelayLine(cfg.fuel.delay_s, 0.0, 0.0)
        self._air_delay = DelayLine(cfg.air.delay_s, 0.0, 0.0)
        self._applied = (0.0, 0.0)
        self._meas = self._sample()

    # -- time ----------------------------------------------------------------------------------------------
    @property
    def t(self) -> float:
        """Plant time, s."""
        return self._t_base + self._n * self._h

    def _advance_time(self, h: float) -> None:
        if h != self._h:
            self._t_base, self._n, self._h = self.t, 0, h
        self._n += 1

    # -- inputs --------------------------------------------------------------------------------------------
    @staticmethod
    def _offset(dists: tuple[Disturbance, ...], t: float) -> float:
        return sum(d.offset_v for d in dists if d.active(t))

    def offsets(self, t: float | None = None) -> tuple[float, float]:
        """(fuel, air) input-voltage disturbance offsets active at time t (default: now), V."""
        t = self.t if t is None else t
        return self._offset(self._dist_f, t), self._offset(self._dist_a, t)

    def _effective(self, fuel_cmd_v: float, air_cmd_v: float, t: float) -> tuple[float, float]:
        f, a = self.cfg.fuel, self.cfg.air
        uf = min(max(fuel_cmd_v + self._offset(self._dist_f, t), f.u_min_v), f.u_max_v)
        ua = min(max(air_cmd_v + self._offset(self._dist_a, t), a.u_min_v), a.u_max_v)
        return uf, ua

    def _matrices(self, h: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        key = round(h, 12)
        m = self._cache.get(key)
        if m is None:
            if len(self._cache) > 256:  # odd segment lengths (disturbance edges, realtime jitter)
                self._cache.clear()
            Adf, Bdf = zoh(self._Af, self._Bf, h)
            Ada, Bda = zoh(self._Aa, self._Ba, h)
            m = self._cache[key] = (Adf, Bdf, Ada, Bda)
        return m

    # -- stepping ------------------------------------------------------------------------------------------
    def step(self, fuel_cmd_v: float, air_cmd_v: float, dt: float) -> None:
        """Advance the plant by dt seconds with the commands held constant (exact ZOH).

        Commands beyond the actuator ranges (inverter 0-10 V, servo amplifier +-10 V) saturate, as the
        hardware does; the PLC in front of it rejects such writes before they get here.
        """
        if not (math.isfinite(fuel_cmd_v) and math.isfinite(air_cmd_v)):
            raise ValueError(f"plant commands must be finite, got fuel={fuel_cmd_v!r} V, air={air_cmd_v!r} V")
        if not (dt > 0 and math.isfinite(dt)):
            raise ValueError(f"plant step dt must be a positive finite number of seconds, got {dt!r}")
        t0 = self.t
        t1 = t0 + dt
        cuts = [e for e in self._edges if t0 + 1e-9 < e < t1 - 1e-9] if self._edges else []
        if not cuts:
            self._segment(fuel_cmd_v, air_cmd_v, t0, dt)
        else:
            a = t0
            for b in [*cuts, t1]:
                self._segment(fuel_cmd_v, air_cmd_v, a, b - a)
                a = b
        self._advance_time(dt)
        t = self.t
        q_f, q_a = self.actual()
        self._fuel_delay.push(t, q_f)
        self._air_delay.push(t, q_a)
        self._meas = self._sample()

    def _segment(self, fuel_cmd_v: float, air_cmd_v: float, t: float, h: float) -> None:
        uf, ua = self._effective(fuel_cmd_v, air_cmd_v, t + 1e-12)
        self._applied = (uf, ua)
        Adf, Bdf, Ada, Bda = self._matrices(h)
        self._x_f = Adf @ self._x_f + Bdf * uf
        xa = Ada @ self._x_a + Bda * ua
        # valve stroke end stops: x_p in [0, x_max]; motion into a stop is absorbed by it
        x_max = self.cfg.air.x_max_m
        if xa[1] <= 0.0:
            xa[1] = 0.0
            if xa[2] < 0.0:
                xa[2] = 0.0
            if xa[3] < 0.0:
                xa[3] = 0.0
        elif xa[1] >= x_max:
            xa[1] = x_max
            if xa[2] > 0.0:
                xa[2] = 0.0
            if xa[3] > 0.0:
                xa[3] = 0.0
        self._x_a = xa

    # -- outputs -------------------------------------------------------------------------------------------
    def actual(self) -> tuple[float, float]:
        """(fuel_lpm, air_kg_s) entering the combustor now (no dead time, no noise)."""
        return max(float(self._x_f[0]), 0.0), self.valve(float(self._x_a[1]))

    def _sample(self) -> tuple[float, float]:
        t = self.t
        f = self._fuel_delay.at(t)
        a = self._air_delay.at(t)
        if self._noise:
            nf, na = self._rng.standard_normal(2)
            f += self._sig[0] * nf
            a += self._sig[1] * na
        qf, qa = self._quant
        if qf > 0:
            f = round(round(f / qf) * qf, 12)
        if qa > 0:
            a = round(round(a / qa) * qa, 12)
        # flowmeters do not read negative flow (a gear meter counts pulses); noise is clipped at zero
        return max(f, 0.0), max(a, 0.0)

    def measured(self) -> tuple[float, float]:
        """(fuel_lpm, air_kg_s) flowmeter readings at time t: delayed, noisy, quantised."""
        return self._meas

    def applied(self) -> tuple[float, float]:
        """(fuel, air) voltages the actuators saw in the last step: command + disturbance, clamped."""
        return self._applied

    @property
    def valve_stroke_m(self) -> float:
        return float(self._x_a[1])

    @property
    def spool_m(self) -> float:
        return float(self._x_a[0])

    # -- operating point -----------------------------------------------------------------------------------
    def settle(self, fuel_lpm: float, air_kg_s: float) -> tuple[float, float]:
        """Put the plant in steady state at these flows (delay lines filled) at the current time.

        Returns (fuel_cmd_v, air_cmd_v) that hold it there: fuel = q / static gain; air = 0 V (the
        cylinder integrates, so the valve holds with the spool centred); both minus any disturbance
        offset active now. Raises ValueError if a flow is outside what the actuators can reach.
        """
        q_f_max = self.fuel_static_gain_lpm_per_v * self.cfg.fuel.u_max_v
        if not (math.isfinite(fuel_lpm) and 0.0 <= fuel_lpm <= q_f_max):
            raise ValueError(
                f"fuel flow {fuel_lpm!r} L/min is outside the pump's range 0..{q_f_max:.3f} L/min"
            )
        q_a_max = self.valve.q_max
        if not (math.isfinite(air_kg_s) and 0.0 <= air_kg_s <= q_a_max):
            raise ValueError(f"air flow {air_kg_s!r} kg/s is outside the valve's range 0..{q_a_max:.4f} kg/s")
        off_f, off_a = self.offsets()
        u_f = fuel_lpm / self.fuel_static_gain_lpm_per_v
        self._x_f = np.array([fuel_lpm, 0.0])
        self._x_a = np.array([0.0, self.valve.inverse(air_kg_s), 0.0, 0.0])
        t = self.t
        q_f, q_a = self.actual()
        self._fuel_delay.reset(t, q_f)
        self._air_delay.reset(t, q_a)
        self._applied = (u_f, 0.0)
        self._meas = self._sample()
        return u_f - off_f, 0.0 - off_a

    # -- state ---------------------------------------------------------------------------------------------
    def snapshot(self) -> PlantSnapshot:
        """Everything needed to resume exactly here (physics, delay lines, noise generator)."""
        return PlantSnapshot(
            self._t_base,
            self._n,
            self._h,
            self._x_f.copy(),
            self._x_a.copy(),
            self._fuel_delay.state(),
            self._air_delay.state(),
            dict(copy.deepcopy(self._rng.bit_generator.state)),
            self._meas,
            self._applied,
        )

    def restore(self, snap: object) -> None:
        if not isinstance(snap, PlantSnapshot):
            raise TypeError(f"restore() needs a PlantSnapshot from snapshot(), got {type(snap).__name__}")
        self._t_base, self._n, self._h = snap.t_base, snap.n, snap.h
        self._x_f = snap.x_f.copy()
        self._x_a = snap.x_a.copy()
        self._fuel_delay.set_state(snap.fuel_delay)
        self._air_delay.set_state(snap.air_delay)
        self._rng.bit_generator.state = copy.deepcopy(snap.rng_state)
        self._meas = snap.meas
        self._applied = snap.applied


def plant_summary(cfg: PlantConfig) -> dict[str, Any]:
    """The derived numbers the README quotes (coefficients, poles, gains, operating points), computed
    from ``cfg``; printed by ``python -m shsts_rt.sim.emulator.bench --summary``."""
    import dataclasses

    co = fuelmod.fuel_coefficients(cfg.fuel)
    b0n, a2n, a1n, a0n = co.normalised()
    g = co.static_gain_lpm_per_v
    varied = {}
    for s in (0.8, 1.2):
        cv = fuelmod.fuel_coefficients(dataclasses.replace(cfg.fuel, a1_scale=cfg.fuel.a1_scale * s))
        varied[f"a1_x{s}"] = {"a1_normalised": cv.normalised()[2], "poles_rad_s": list(cv.poles())}
    h = airmod.hydraulic_params(cfg.air)
    valve = airmod.ValveFlow(dataclasses.replace(cfg.air, valve_model="nonlinear"))
    printed = dataclasses.replace(cfg.air, eq10_gain="printed")
    choked = dataclasses.replace(cfg.air, eq10_gain="choked")
    r_crit = airmod.critical_ratio(cfg.air.k)
    q_sub = r_crit * cfg.air.p_s_pa / cfg.air.combustor_pa_per_kg_s if cfg.air.combustor_pa_per_kg_s else None
    rho_kg_l = cfg.fuel.rho_kg_m3 / 1000.0
    return {
        "fuel": {
            "b0_a2_a1_a0_normalised": [b0n, a2n, a1n, a0n],
            "poles_rad_s": list(co.poles()),
            "static_gain_lpm_per_v": g,
            "R_L_R_N_pa_s_per_m3": [co.R_L, co.R_N],
            "volts_for_lpm": {str(q): q / g for q in (1.0, 1.5, round(0.068 / rho_kg_l * 60, 3))},
            "full_scale_lpm": g * cfg.fuel.u_max_v,
            "delay_s": cfg.fuel.delay_s,
            **varied,
        },
        "air": {
            "omega_h_rad_s": h.omega_h,
            "zeta_h": h.zeta_h,
            "K_s3_choked_printed": [airmod.k_s3(choked), airmod.k_s3(printed)],
            "k_prime_choked_printed": [airmod.integrator_gain(choked), airmod.integrator_gain(printed)],
            "stroke_mm_for_kg_s": {str(q): 1e3 * valve.inverse(q) for q in (0.8, 1.0)},
            "q_max_kg_s": valve.q_max,
            "critical_ratio": r_crit,
            "subsonic_above_kg_s": q_sub,
            "eq9_over_eq10_at_full_stroke": valve.q_max / (airmod.k_s3(choked) * cfg.air.x_max_m),
            "delay_s": cfg.air.delay_s,
        },
    }
