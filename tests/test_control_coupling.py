"""The cross-coupling law written out by hand (fuzzy off), the fuzzy gains, the dead band."""

import pytest

from shsts_rt.control.config import CoordinatorConfig
from shsts_rt.control.coupling import FuzzyPiCoordinator
from shsts_rt.control.fuzzy import mamdani


def test_fixed_gain_law_by_hand():
    cfg = CoordinatorConfig(
        fuzzy=False, kp0_fuel=1.0, ki0_fuel=0.1, kp0_air=0.5, ki0_air=0.02, self_weight=0.5
    )
    co = FuzzyPiCoordinator(cfg)
    co.begin(dev_f=0.01, dev_a=0.04, dt=1.0)  # e_sync = 0.03, I = 0.03
    cf = co.fuel_correction(dev_a=0.04, own_f=0.01)
    ca = co.air_correction(dev_f_next=0.008, own_a=0.04)
    assert cf == pytest.approx(1.0 * (0.04 - 0.5 * 0.01) + 0.1 * 0.03)
    assert ca == pytest.approx(0.5 * (0.008 - 0.5 * 0.04) - 0.02 * 0.03)
    assert co.last["e_sync"] == pytest.approx(0.03)


def test_fuzzy_gains_are_base_plus_table1_delta():
    cfg = CoordinatorConfig()
    co = FuzzyPiCoordinator(cfg)
    E, EC = 0.4, -0.2
    kp_f, ki_f, kp_a, ki_a = co.gains(E, EC)
    assert kp_f == pytest.approx(cfg.kp0_fuel + mamdani(E, EC, 0.02, cfg.grid_points))
    assert kp_a == pytest.approx(cfg.kp0_air + mamdani(E, EC, 0.05, cfg.grid_points))
    assert ki_f == pytest.approx(max(0.0, cfg.ki0_fuel + mamdani(E, EC, 0.05, cfg.grid_points)))
    assert ki_a == pytest.approx(max(0.0, cfg.ki0_air + mamdani(E, EC, 0.01, cfg.grid_points)))


def test_corrections_are_bounded_and_dead_band_ignores_noise():
    co = FuzzyPiCoordinator(CoordinatorConfig(fuzzy=False, max_corr=0.1))
    co.begin(0.0, 0.5, 1.0)
    assert co.fuel_correction(0.5, 0.0) == pytest.approx(0.1)
    db = FuzzyPiCoordinator(CoordinatorConfig(fuzzy=False, deadband=0.003, ki0_fuel=0.0))
    db.begin(0.0, 0.002, 1.0)
    assert db.fuel_correction(0.002, 0.0) == 0.0
    assert db.fuel_correction(0.013, 0.0) == pytest.approx(0.010)
