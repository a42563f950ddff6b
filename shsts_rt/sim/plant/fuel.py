"""Fuel supply subsystem: eq 1 (pump + pipeline + nozzle) from the physical parameters of Table 2.

    G_f1(s) = q_f(s) / u(s) = b0 / (a2 s^2 + a1 s + a0)                                   (eq 1)
    q_sf(t) = q_f(t - tau)                         (eq 2: the gear flowmeter's dead time)

with (paper, below eq 1)

    b0 = K1 K_f K_int D_p / 60,   K1 = 3 m_p K_f / (2 pi R_re),   K2 = m_p^2 / (40 pi R_re),
    K3 = D_p^2 / (120 pi eta_m),  L = 4 rho l / (pi d^2),  R_L = 128 mu l / (pi d^4),
    R_N = sqrt(2 rho p2*) / (6 C_d A0),  R = R_L + R_N,
    a2 = (pi/30) J_T C_p L
    a1 = (pi/30) J_T + K3 L + (pi/30) J_T C_p R + C_p L (K2 + (pi/30) B_T)
    a0 = (1 + C_p R)(K2 + (pi/30) B_T) + K3 R

In SI units q_f is in m^3/s per volt. The paper quotes the coefficients normalised by 1e5 (a1 = 680 in
the robustness test, Fig. 4): with p2* = 1.34 MPa, Table 2 gives a1 = 6.80e-3 SI exactly, so
``normalised = SI * 1e5``. The normalisation does not change the transfer function.

Symbols: u [V] inverter input, q_f [m^3/s] (reported in L/min), tau [s].
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from .config import FuelConfig

M3S_TO_LPM = 60_000.0  # 1 m^3/s = 60 000 L/min
PAPER_NORMALISATION = 1e5  # the paper's a_i are the SI values times 1e5 (a1 = 680)


@dataclass(frozen=True)
class FuelCoefficients:
    """Eq 1 coefficients in SI (q_f in m^3/s), after a1_scale and gain_scale."""

    b0: float
    a2: float
    a1: float
    a0: float
    # intermediate quantities, for the README / diagnostics
    L: float
    R_L: float
    R_N: float
    K1: float
    K2: float
    K3: float

    @property
    def static_gain_lpm_per_v(self) -> float:
        """q_f / u at DC, L/min per volt (b0 / a0)."""
        return self.b0 / self.a0 * M3S_TO_LPM

    def poles(self) -> tuple[float, float]:
        """Roots of a2 s^2 + a1 s + a0, rad/s (both real and negative for Table 2)."""
        disc = self.a1 * self.a1 - 4 * self.a2 * self.a0
        if disc >= 0:
            r = math.sqrt(disc)
            return ((-self.a1 - r) / (2 * self.a2), (-self.a1 + r) / (2 * self.a2))
        return (-self.a1 / (2 * self.a2), -self.a1 / (2 * self.a2))  # real parts only

    def normalised(self) -> tuple[float, float, float, float]:
        """(b0, a2, a1, a0) x 1e5, the scale the paper quotes (a1 = 680)."""
        n = PAPER_NORMALISATION
        return (self.b0 * n, self.a2 * n, self.a1 * n, self.a0 * n)

    def tf_lpm(self) -> tuple[list[float], list[float]]:
        """(num, den) of eq 1 with q_f in L/min, for scipy.signal comparisons."""
        return [self.b0 * M3S_TO_LPM], [self.a2, self.a1, self.a0]


def fuel_coefficients(cfg: FuelConfig) -> FuelCoefficients:
    """Eq 1 coefficients from the physical parameters (Table 2 plus the chosen p2*, K_f, K_int)."""
    c = math.pi / 30.0  # rpm <-> rad/s factor that appears in eq 1
    L = 4 * cfg.rho_kg_m3 * cfg.l_m / (math.pi * cfg.d_m**2)  # liquid inductance
    R_L = 128 * cfg.mu_pa_s * cfg.l_m / (math.pi * cfg.d_m**4)  # pipeline resistance
    R_N = math.sqrt(2 * cfg.rho_kg_m3 * cfg.p2_pa) / (6 * cfg.C_d * cfg.A0_m2)  # nozzle resistance
    R = R_L + R_N
    K1 = 3 * cfg.m_p * cfg.K_f_hz_per_v / (2 * math.pi * cfg.R_re_ohm)
    K2 = cfg.m_p**2 / (40 * math.pi * cfg.R_re_ohm)
    K3 = cfg.D_p_m3_per_rev**2 / (120 * math.pi * cfg.eta_m)
    Cp, J, B = cfg.C_p_m3_per_pa_s, cfg.J_T_kg_m2, cfg.B_T_nms_per_rad
    b0 = K1 * cfg.K_f_hz_per_v * cfg.K_int * cfg.D_p_m3_per_rev / 60.0
    a2 = c * J * Cp * L
    a1 = c * J + K3 * L + c * J * Cp * R + Cp * L * (K2 + c * B)
    a0 = (1 + Cp * R) * (K2 + c * B) + K3 * R
    return FuelCoefficients(
        b0=b0 * cfg.gain_scale, a2=a2, a1=a1 * cfg.a1_scale, a0=a0, L=L, R_L=R_L, R_N=R_N, K1=K1, K2=K2, K3=K3
    )


def fuel_state_space(co: FuelCoefficients) -> tuple[list[list[float]], list[float]]:
    """Continuous (A, B) with state x = [q_f, dq_f/dt] in L/min (and L/min/s), input u in V.

    a2 q'' + a1 q' + a0 q = b0 u   ->   q'' = (b0 u - a1 q' - a0 q) / a2.
    """
    A = [[0.0, 1.0], [-co.a0 / co.a2, -co.a1 / co.a2]]
    B = [0.0, co.b0 * M3S_TO_LPM / co.a2]
    return A, B
