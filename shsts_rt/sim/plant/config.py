"""Plant configuration: the physical parameters of Tables 2 and 3 plus the choices the paper leaves open.

Everything here is a frozen dataclass built by :mod:`shsts_rt.configutil` from ``config/plant.yaml``, so a
scenario can vary one parameter with ``configutil.replace_path(cfg, "fuel.a1_scale", 1.2)`` and get the
same key-path errors as the file. The transfer-function coefficients are *computed* from these physical
values (``shsts_rt.sim.plant.fuel`` / ``shsts_rt.sim.plant.air``), never typed in.

Symbols follow the paper (nomenclature and Tables 2-3); units are SI unless the field name says otherwise.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from typing import Any, Literal

from ... import configutil
from ...configutil import rng
from ...registers import DEFAULT_PLC_MAP

# config/plant.yaml sits beside config/plc.yaml (taken from registers so that plant/ needs no pathlib:
# tests/test_architecture.py keeps plant/ to numpy, scipy and a few stdlib modules)
DEFAULT_PLANT_CONFIG = DEFAULT_PLC_MAP.with_name("plant.yaml")


@dataclass(frozen=True)
class Disturbance:
    """An additive input-voltage offset (paper Fig. 5/7/8: +-0.1 V from t = 50 s).

    Active for ``t_s <= t < until_s`` (``until_s`` None: for ever). The offset is added to the command
    *before* the actuator range clamp, i.e. it models an offset in the inverter / servo-amplifier input.
    """

    channel: Literal["fuel", "air"]
    t_s: float = field(metadata=rng(ge=0))
    offset_v: float = field(metadata=rng(ge=-10, le=10))
    until_s: float | None = None

    def check(self) -> list[tuple[str, str]]:
        if self.until_s is not None and not self.until_s > self.t_s:
            return [("until_s", f"must be after t_s ({self.until_s} <= {self.t_s})")]
        return []

    def active(self, t: float) -> bool:
        return self.t_s <= t and (self.until_s is None or t < self.until_s)


@dataclass(frozen=True)
class FuelConfig:
    """Fuel supply subsystem, eq 1-2 and Table 2 (frequency-converter pump mode)."""

    R_re_ohm: float = field(default=7.56, metadata=rng(gt=0))  # rotor equivalent resistance (Table 2 R'_2)
    J_T_kg_m2: float = field(default=0.054, metadata=rng(gt=0))  # shaft inertia
    B_T_nms_per_rad: float = field(default=0.045, metadata=rng(ge=0))  # shaft damping
    C_p_m3_per_pa_s: float = field(default=9.25e-11, metadata=rng(ge=0))  # whole leakage coefficient
    mu_pa_s: float = field(default=2.34e-3, metadata=rng(gt=0))  # kerosene dynamic viscosity
    D_p_m3_per_rev: float = field(default=20e-6, metadata=rng(gt=0))  # pump displacement
    rho_kg_m3: float = field(default=780.0, metadata=rng(gt=0))  # kerosene density
    A0_m2: float = field(default=8.478e-6, metadata=rng(gt=0))  # nozzle cross-section
    l_m: float = field(default=12.0, metadata=rng(gt=0))  # pipeline length
    d_m: float = field(default=0.01, metadata=rng(gt=0))  # pipeline diameter
    C_d: float = field(default=0.6, metadata=rng(gt=0, le=1))  # nozzle flow coefficient
    eta_m: float = field(default=0.87, metadata=rng(gt=0, le=1))  # pump mechanical efficiency
    m_p: int = field(default=3, metadata=rng(ge=1))  # motor pole pairs
    # --- not given by the paper (see config/plant.yaml for the reasoning) ---
    p2_pa: float = field(default=1.34e6, metadata=rng(gt=0))  # operating spout pressure p2*
    K_f_hz_per_v: float = field(default=5.0, metadata=rng(gt=0))  # inverter: 0-10 V -> 0-50 Hz
    K_int: float = field(default=0.2995, metadata=rng(gt=0))  # voltage-frequency ratio
    delay_s: float = field(default=3.0, metadata=rng(ge=0, le=60))  # gear flowmeter dead time tau
    u_min_v: float = 0.0  # frequency-inverter input range
    u_max_v: float = 10.0
    # --- robustness-test variation (Fig. 4) ---
    a1_scale: float = field(default=1.0, metadata=rng(gt=0, le=10))  # a1 -> a1 * a1_scale
    gain_scale: float = field(default=1.0, metadata=rng(gt=0, le=10))  # b0 -> b0 * gain_scale

    def check(self) -> list[tuple[str, str]]:
        if not self.u_min_v < self.u_max_v:
            return [("u_max_v", f"must be above u_min_v ({self.u_max_v} <= {self.u_min_v})")]
        return []


@dataclass(frozen=True)
class AirConfig:
    """Air supply subsystem, eqs 3-12 and Table 3 (servo valve + valve-controlled cylinder + air valve)."""

    K_s1_a_per_v: float = field(default=0.3, metadata=rng(gt=0))  # servo amplifier gain, eq 3
    K_s2_m_per_a: float = field(default=0.00033, metadata=rng(gt=0))  # servo valve gain, eq 4
    T_v_s: float = field(default=0.5, metadata=rng(gt=0))  # servo valve time constant, eq 4
    K_sq_m2_per_s: float = field(default=0.048, metadata=rng(gt=0))  # valve flow gain, eq 5
    A_p_m2: float = field(default=0.002, metadata=rng(gt=0))  # cylinder area
    M_t_kg: float = field(default=5.5, metadata=rng(gt=0))  # moving mass
    V_t_m3: float = field(default=0.003, metadata=rng(gt=0))  # total cylinder volume
    beta_e_pa: float = field(default=680e6, metadata=rng(gt=0))  # bulk modulus
    K_ce_m3_per_pa_s: float = field(default=6.25e-10, metadata=rng(gt=0))  # total flow-pressure coeff.
    R_j_per_kg_k: float = field(default=287.0, metadata=rng(gt=0))  # gas constant of air
    T_k: float = field(default=300.0, metadata=rng(gt=0))  # throttled-gas temperature
    k: float = field(default=1.4, metadata=rng(gt=1, le=2))  # isentropic index
    C_d1: float = field(default=0.6, metadata=rng(gt=0, le=1))  # air valve flow coefficient
    w_m: float = field(default=0.0785, metadata=rng(gt=0))  # area gradient of the valve opening
    p_s_pa: float = field(default=1.0e6, metadata=rng(gt=0))  # air source pressure
    delay_s: float = field(default=1.0, metadata=rng(ge=0, le=60))  # tau_1, on the measurement
    # --- not given by the paper (see config/plant.yaml) ---
    x_max_m: float = field(default=0.02, metadata=rng(gt=0, le=1))  # valve stroke: x_p in [0, x_max]
    valve_model: Literal["nonlinear", "linear"] = "nonlinear"  # eq 9 with back-pressure | eq 10
    eq10_gain: Literal["choked", "printed"] = "choked"  # K_s3 with sqrt(k/(k+1)) | as printed k/(k+1)
    combustor_pa_per_kg_s: float = field(default=4.0e5, metadata=rng(ge=0))  # back-pressure slope
    ambient_pa: float = field(default=101325.0, metadata=rng(ge=0))  # back-pressure floor
    u_min_v: float = -10.0  # servo-amplifier input range
    u_max_v: float = 10.0
    # --- robustness-test variation ---
    gain_scale: float = field(default=1.0, metadata=rng(gt=0, le=10))  # valve mass-flow gain

    def check(self) -> list[tuple[str, str]]:
        out = []
        if not self.u_min_v < self.u_max_v:
            out.append(("u_max_v", f"must be above u_min_v ({self.u_max_v} <= {self.u_min_v})"))
        if self.ambient_pa >= self.p_s_pa:
            out.append(("ambient_pa", f"must be below the source pressure p_s_pa ({self.p_s_pa})"))
        return out


@dataclass(frozen=True)
class SensorConfig:
    """Flowmeter noise (Gaussian, seeded) and quantisation; paper Sec. 5.2: +-0.01 L/min, +-2.5 g/s."""

    noise: bool = True
    fuel_sigma_lpm: float = field(default=0.003, metadata=rng(ge=0))
    air_sigma_kg_s: float = field(default=0.0008, metadata=rng(ge=0))
    fuel_quantum_lpm: float = field(default=0.001, metadata=rng(ge=0))  # 0: no quantisation
    air_quantum_kg_s: float = field(default=0.0001, metadata=rng(ge=0))


@dataclass(frozen=True)
class PlantConfig:
    fuel: FuelConfig = field(default_factory=FuelConfig)
    air: AirConfig = field(default_factory=AirConfig)
    sensors: SensorConfig = field(default_factory=SensorConfig)
    disturbances: tuple[Disturbance, ...] = ()

    def with_disturbances(self, extra: list[Disturbance] | tuple[Disturbance, ...]) -> PlantConfig:
        """A copy with ``extra`` disturbances appended (the in-code way; scenarios may also use
        ``replace_path(cfg, "disturbances", [...])``)."""
        return dataclasses.replace(self, disturbances=tuple(self.disturbances) + tuple(extra))

    def without_noise(self) -> PlantConfig:
        """A copy with sensor noise and quantisation off (exact, deterministic readings)."""
        sensors = dataclasses.replace(self.sensors, noise=False, fuel_quantum_lpm=0.0, air_quantum_kg_s=0.0)
        return dataclasses.replace(self, sensors=sensors)


def load_plant_config(path: Any = None) -> PlantConfig:
    """Load ``config/plant.yaml`` (or ``path``: a str or path-like); raises ConfigError listing every
    problem with its key path."""
    return configutil.load(PlantConfig, DEFAULT_PLANT_CONFIG if path is None else path)
