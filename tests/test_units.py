"""shsts_rt.units: the one home of the L/min <-> kg/s conversions and the AFR; the operation order is
pinned (the callers' results must stay bit-identical to the expressions the module replaced)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shsts_rt.control import limits
from shsts_rt.daemon import config
from shsts_rt.units import afr_of, kg_s_to_lpm, lpm_to_kg_s

FLOWS = [0.0, 1e-9, 0.1, 5.2308, 1.0 / 3.0, 17.9, 40.0]
DENSITIES = [0.78, 0.8, 0.7123]


@pytest.mark.parametrize("rho", DENSITIES)
@pytest.mark.parametrize("x", FLOWS)
def test_the_conversions_are_the_replaced_expressions_to_the_bit(x, rho):
    assert lpm_to_kg_s(x, rho) == x * rho / 60.0
    assert kg_s_to_lpm(x, rho) == x * 60.0 / rho
    assert lpm_to_kg_s(0.068 * 60 / 0.78, 0.78) == pytest.approx(0.068, rel=1e-15)


def test_the_conversions_work_on_arrays():
    a = np.array(FLOWS)
    assert np.array_equal(lpm_to_kg_s(a, 0.78), a * 0.78 / 60.0)
    assert np.array_equal(kg_s_to_lpm(a, 0.78), a * 60.0 / 0.78)


def test_afr_of():
    assert afr_of(5.0, 1.0, 0.78) == 1.0 / (5.0 * 0.78 / 60.0)
    assert afr_of(0.0, 1.0, 0.78) == math.inf
    assert afr_of(-1.0, 1.0, 0.78) == math.inf
    assert math.isnan(afr_of(math.nan, 1.0, 0.78))
    assert math.isnan(afr_of(5.0, math.nan, 0.78))


def test_the_old_names_still_import():
    assert config.afr_of is afr_of
    assert limits.lpm_to_kg_s is lpm_to_kg_s and limits.kg_s_to_lpm is kg_s_to_lpm
