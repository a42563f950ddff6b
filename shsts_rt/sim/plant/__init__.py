"""The SHSTS plant model (eqs 1-12, Tables 2-3): pure, no I/O.

Public API::

    PlantConfig, load_plant_config(path=None), Disturbance
    Plant(cfg, seed=0): t, fuel_density_kg_per_l, step(fuel_cmd_v, air_cmd_v, dt), measured(), actual(),
                        settle(fuel_lpm, air_kg_s), snapshot(), restore(snap)

Disturbances in code: ``Plant(cfg.with_disturbances([Disturbance("fuel", 50.0, 0.1)]))``; in a scenario
or with ``configutil.replace_path(cfg, "disturbances", [{"channel": "air", "t_s": 50.0, "offset_v": 0.1}])``.
"""

from .air import ValveFlow, critical_ratio, flow_function, integrator_gain, k_s3
from .config import (
    DEFAULT_PLANT_CONFIG,
    AirConfig,
    Disturbance,
    FuelConfig,
    PlantConfig,
    SensorConfig,
    load_plant_config,
)
from .fuel import FuelCoefficients, fuel_coefficients
from .model import Plant, PlantSnapshot, plant_summary

__all__ = [
    "DEFAULT_PLANT_CONFIG",
    "AirConfig",
    "Disturbance",
    "FuelCoefficients",
    "FuelConfig",
    "Plant",
    "PlantConfig",
    "PlantSnapshot",
    "SensorConfig",
    "ValveFlow",
    "critical_ratio",
    "flow_function",
    "fuel_coefficients",
    "integrator_gain",
    "k_s3",
    "load_plant_config",
    "plant_summary",
]
