"""Air supply subsystem: eqs 3-12 from the physical parameters of Table 3.

    I = K_s1 u_s                                                           (eq 3, servo amplifier)
    x_v / I = K_s2 / (T_v s + 1)                                           (eq 4, servo valve)
    x_p / x_v = (K_sq / A_p) / (s (s^2/w_h^2 + 2 zeta_h s / w_h + 1))      (eq 8, valve-controlled cylinder)
        w_h = sqrt(4 beta_e A_p^2 / (M_t V_t)),  zeta_h = (K_ce / A_p) sqrt(beta_e M_t / V_t)
    q_a = C_d1 w x_p sqrt(2/(R T)) p_s f(p / p_s)                          (eq 9, Sanville valve flow)
        f(r) = sqrt(k/(k-1) (r^(2/k) - r^((k+1)/k)))      r_crit <= r <= 1   (subsonic)
        f(r) = (2/(k+1))^(1/(k-1)) sqrt(k/(k+1))          0 <= r <= r_crit   (choked)
    q_2 = K_s3 x_p                                                         (eq 10, linear design model)
    G_a(s) = K_s1 K_s2 K_s3 (K_sq/A_p) / ((T_v s + 1) s (s^2/w_h^2 + 2 zeta_h s/w_h + 1)) e^{-tau_1 s}
                                                                          (eqs 11-12)

Decisions where the paper is vague or wrong (also in config/plant.yaml and docs/emulator.md):

* Eq 10 prints K_s3 = sqrt(2/(RT)) * k/(k+1) * (2/(k+1))^(1/(k-1)) C_d1 w p_s (= 83.9 kg/(s m)), but
  eq 10 is eq 9 in the choked branch, whose factor is sqrt(k/(k+1)); with it K_s3 = 109.9 kg/(s m).
  Default ``eq10_gain: choked`` (consistent with eq 9); ``printed`` reproduces the paper's formula.
* r_crit: the paper rounds it to 0.528; we use the exact (2/(k+1))^(k/(k-1)) = 0.5283 so that f(r) is
  continuous (the two branches meet there exactly).
* Combustor back-pressure p (not given): the combustor exhausts through a choked nozzle, so its pressure
  grows with the mass flow through it; modelled as p = max(ambient, combustor_pa_per_kg_s * q_a). The
  default 0.4 MPa per kg/s keeps the valve choked over the paper's 0.8-1.0 kg/s ("the pressure of the
  gas in the combustor is much less than the pressure of the air source") and subsonic above 1.32 kg/s.
  Eq 9 then is implicit in q_a; it is solved once into a monotone table x_p -> q_a (see ValveFlow).
"""

from __future__ import annotations

import bisect
import math
from dataclasses import dataclass

from .config import AirConfig


def critical_ratio(k: float) -> float:
    """Critical pressure ratio (2/(k+1))^(k/(k-1)): 0.5283 for k = 1.4 (the paper's 0.528)."""
    return (2.0 / (k + 1.0)) ** (k / (k - 1.0))


def flow_function(r: float, k: float) -> float:
    """f(p/p_s) of eq 9 (dimensionless); r clipped to [0, 1]."""
    r = min(max(r, 0.0), 1.0)
    if r <= critical_ratio(k):
        return (2.0 / (k + 1.0)) ** (1.0 / (k - 1.0)) * math.sqrt(k / (k + 1.0))
    return math.sqrt(k / (k - 1.0) * (r ** (2.0 / k) - r ** ((k + 1.0) / k)))


def eq9_gain(cfg: AirConfig) -> float:
    """C_d1 w sqrt(2/(R T)) p_s, kg/(s m) per unit f: q_a = eq9_gain * x_p * f(p/p_s)."""
    return cfg.C_d1 * cfg.w_m * math.sqrt(2.0 / (cfg.R_j_per_kg_k * cfg.T_k)) * cfg.p_s_pa


def k_s3(cfg: AirConfig) -> float:
    """Eq 10 flow gain K_s3, kg/(s m): choked form (109.9) or as printed (83.9)."""
    k = cfg.k
    choke = (2.0 / (k + 1.0)) ** (1.0 / (k - 1.0))
    factor = math.sqrt(k / (k + 1.0)) if cfg.eq10_gain == "choked" else k / (k + 1.0)
    return cfg.C_d1 * cfg.w_m * math.sqrt(2.0 / (cfg.R_j_per_kg_k * cfg.T_k)) * cfg.p_s_pa * choke * factor


@dataclass(frozen=True)
class HydraulicParams:
    omega_h: float  # rad/s
    zeta_h: float  # 1
    K_v: float  # K_sq / A_p, 1/s: piston speed per unit servo-valve displacement
    x_v_per_v: float  # K_s1 K_s2, m of servo-valve spool per volt


def hydraulic_params(cfg: AirConfig) -> HydraulicParams:
    """w_h and zeta_h of eq 8 from beta_e, A_p, M_t, V_t, K_ce; 812 rad/s and 0.349 for Table 3."""
    omega_h = math.sqrt(4 * cfg.beta_e_pa * cfg.A_p_m2**2 / (cfg.M_t_kg * cfg.V_t_m3))
    zeta_h = cfg.K_ce_m3_per_pa_s / cfg.A_p_m2 * math.sqrt(cfg.beta_e_pa * cfg.M_t_kg / cfg.V_t_m3)
    K_v = cfg.K_sq_m2_per_s / cfg.A_p_m2
    return HydraulicParams(omega_h, zeta_h, K_v, cfg.K_s1_a_per_v * cfg.K_s2_m_per_a)


def integrator_gain(cfg: AirConfig) -> float:
    """k' = K_s1 K_s2 K_s3 K_sq / A_p (x gain_scale): d q_a/dt per volt at steady spool, kg/s^2/V.

    0.261 with the choked K_s3, 0.199 with the printed one. With the nonlinear valve this is the slope in
    the choked region (small x_p); above it the slope falls with f(p/p_s)."""
    h = hydraulic_params(cfg)
    return h.x_v_per_v * h.K_v * k_s3(cfg) * cfg.gain_scale


def state_space(cfg: AirConfig) -> tuple[list[list[float]], list[float]]:
    """Continuous (A, B) with x = [x_v, x_p, x_p', x_p''] (m, m, m/s, m/s^2) and input u_s in V.

    x_v' = (K_s1 K_s2 u_s - x_v) / T_v                                      (eqs 3-4)
    x_p''' = w_h^2 (K_v x_v - x_p') - 2 zeta_h w_h x_p''                    (eq 8 as an ODE)
    """
    h = hydraulic_params(cfg)
    w2 = h.omega_h**2
    A = [
        [-1.0 / cfg.T_v_s, 0.0, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
        [w2 * h.K_v, 0.0, -w2, -2.0 * h.zeta_h * h.omega_h],
    ]
    B = [h.x_v_per_v / cfg.T_v_s, 0.0, 0.0, 0.0]
    return A, B


def tf_linear(cfg: AirConfig) -> tuple[list[float], list[float]]:
    """(num, den) of eq 11 (without the delay) with eq 10's K_s3 and gain_scale, q_a in kg/s."""
    h = hydraulic_params(cfg)
    num = [h.x_v_per_v * k_s3(cfg) * h.K_v * cfg.gain_scale]
    # (T_v s + 1) * s * (s^2/w^2 + 2 zeta s / w + 1)
    cyl = [1.0 / h.omega_h**2, 2.0 * h.zeta_h / h.omega_h, 1.0, 0.0]
    lag = [cfg.T_v_s, 1.0]
    den = [0.0] * (len(cyl) + 1)
    for i, a in enumerate(lag):
        for j, b in enumerate(cyl):
            den[i + j] += a * b
    return num, den


class ValveFlow:
    """Air-valve mass flow q_a(x_p), kg/s: eq 9 with the combustor back-pressure, or eq 10.

    Eq 9 with p = p(q_a) is implicit in q_a, but its inverse is explicit:
    x_p(q) = q / (eq9_gain * f(p(q)/p_s)), monotone increasing in q (f falls as p rises). The table of
    (x_p, q) pairs on a fine q grid is inverted by linear interpolation; 4001 points keep the
    interpolation error below 1e-6 kg/s (the flow function is smooth between the branch joint).
    """

    N = 4001

    def __init__(self, cfg: AirConfig) -> None:
        self.cfg = cfg
        self.linear = cfg.valve_model == "linear"
        self.gain = cfg.gain_scale
        self.k_s3 = k_s3(cfg)
        g = eq9_gain(cfg)
        # the largest flow the valve can pass at full stroke bounds the table (plus margin)
        q_hi = g * cfg.x_max_m * flow_function(0.0, cfg.k) * self.gain * 1.01
        xs: list[float] = []
        qs: list[float] = []
        for i in range(self.N):
            q = q_hi * i / (self.N - 1)
            p = self.back_pressure(q)
            if p >= cfg.p_s_pa * 0.999:  # no flow against the source pressure
                break
            f = flow_function(p / cfg.p_s_pa, cfg.k)
            xs.append(q / (g * f))
            qs.append(q)
        self._xs = xs
        self._qs = qs
        self._g = g

    def back_pressure(self, q_kg_s: float) -> float:
        """Combustor pressure p at mass flow q, Pa (choked exhaust nozzle: p proportional to q)."""
        return max(self.cfg.ambient_pa, self.cfg.combustor_pa_per_kg_s * q_kg_s)

    def __call__(self, x_p: float) -> float:
        if self.linear:
            return self.gain * self.k_s3 * x_p  # eq 10
        x = self.gain * x_p  # gain_scale scales the effective opening (C_d1 w)
        xs = self._xs
        if x <= 0.0:
            return 0.0
        if x >= xs[-1]:
            return self._qs[-1]
        i = bisect.bisect_right(xs, x)
        x0, x1 = xs[i - 1], xs[i]
        q0, q1 = self._qs[i - 1], self._qs[i]
        return q0 + (q1 - q0) * (x - x0) / (x1 - x0)

    def inverse(self, q_kg_s: float) -> float:
        """Stroke x_p that passes q (the inverse of __call__)."""
        if self.linear:
            return q_kg_s / (self.gain * self.k_s3)
        if q_kg_s <= 0:
            return 0.0
        qs = self._qs
        if q_kg_s >= qs[-1]:
            return self._xs[-1] / self.gain
        i = bisect.bisect_right(qs, q_kg_s)
        q0, q1 = qs[i - 1], qs[i]
        x0, x1 = self._xs[i - 1], self._xs[i]
        return (x0 + (x1 - x0) * (q_kg_s - q0) / (q1 - q0)) / self.gain

    def exact(self, x_p: float, iterations: int = 200) -> float:
        """Eq 9 solved by bisection on q (slow; the independent check for the table in tests)."""
        if self.linear:
            return self(x_p)
        x = self.gain * x_p
        lo, hi = 0.0, self._qs[-1]
        for _ in range(iterations):
            mid = 0.5 * (lo + hi)
            f = flow_function(self.back_pressure(mid) / self.cfg.p_s_pa, self.cfg.k)
            if self._g * x * f > mid:
                lo = mid
            else:
                hi = mid
        return 0.5 * (lo + hi)

    @property
    def q_max(self) -> float:
        """Flow at full stroke x_max, kg/s."""
        return self(self.cfg.x_max_m)
