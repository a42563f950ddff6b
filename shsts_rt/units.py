"""Units and AFR arithmetic, the one place for it: fuel volume flow (L/min) <-> mass flow (kg/s) at a fuel
density (kg/L, ``control.envelope.fuel_density_kg_per_l``), and the air/fuel mass ratio.

Pure functions on floats (numpy arrays work for the two conversions); the operation order is part of the
contract (``lpm * density / 60``, ``kg_s * 60 / density``): callers' results stay bit-identical.
"""

from __future__ import annotations

import math
from typing import TypeVar

import numpy as np

SECONDS_PER_MINUTE = 60.0
Flow = TypeVar("Flow", float, np.ndarray)


def lpm_to_kg_s(lpm: Flow, density_kg_per_l: float) -> Flow:
    """Fuel L/min -> kg/s."""
    return lpm * density_kg_per_l / SECONDS_PER_MINUTE


def kg_s_to_lpm(kg_s: Flow, density_kg_per_l: float) -> Flow:
    """Fuel kg/s -> L/min."""
    return kg_s * SECONDS_PER_MINUTE / density_kg_per_l


def afr_of(fuel_lpm: float, air_kg_s: float, density_kg_per_l: float) -> float:
    """Air/fuel mass ratio of a (fuel L/min, air kg/s) pair; inf when there is no fuel (fuel <= 0), nan
    when a NaN is involved."""
    fuel_kg_s = lpm_to_kg_s(fuel_lpm, density_kg_per_l)
    return math.inf if fuel_kg_s <= 0 else air_kg_s / fuel_kg_s
