"""identify: the pure fit (dead-time search, least squares, CIs, noise, NRMSE, Levinson AR) on records
simulated by the model itself and by the emulator's plant physics (shsts_rt.sim.plant), no I/O."""

from __future__ import annotations

import numpy as np
import pytest

from shsts_rt import configutil
from shsts_rt.control.config import PAPER_FUEL_AR, ModelConfig
from shsts_rt.identify.fit import FitError, Record, detect_quantum, fit_ar, fit_channel, model_rms, simulate
from shsts_rt.identify.live import air_pattern, fuel_pattern
from shsts_rt.sim.plant import Plant, load_plant_config

FUEL_068 = 0.068 * 60 / 0.78


def _noisy(y: np.ndarray, sigma: float, q: float, seed: int) -> np.ndarray:
    y = y + sigma * np.random.default_rng(seed).standard_normal(len(y))
    return np.round(y / q) * q


def test_fuel_fit_recovers_gain_lag_dead_time_and_noise_from_a_model_record():
    n = 240
    u = 3.0 + 0.25 * fuel_pattern(n)
    y = _noisy(simulate("lag", 1.9, (0.42, 0.0094), 4, u), 0.003, 0.001, seed=3)
    f = fit_channel(Record("fuel", np.arange(n), u, y))
    assert f.delay_s == 4.0
    assert f.gain == pytest.approx(1.9, rel=0.005)
    assert f.time_constants_s[0] == pytest.approx(0.42, rel=0.05)
    assert f.time_constants_s[1] == 0.0094  # the fast lag is kept fixed (invisible at 1 s sampling)
    assert f.noise_sigma == pytest.approx(0.003, rel=0.2)
    assert abs(f.gain - 1.9) < f.ci95["gain"] * 2  # the interval is honest (within 2 half-widths)
    assert f.nrmse_validation < 0.05
    assert f.quantum == pytest.approx(0.001)
    # every candidate was tried, the one kept is the best on the validation part
    assert sorted(f.dead_time_costs) == list(range(11))
    best = min(f.dead_time_costs, key=lambda d: f.dead_time_costs[d]["validation_rms"])
    assert best == 4
    assert f.model_dict()["delay_s"] == 4.0 and f.model_dict()["kind"] == "lag"


def test_air_fit_recovers_integrator_gain_servo_lag_and_bias():
    n = 200
    u = 0.004 + 0.08 * air_pattern(n)  # doublets around the (unknown) 4 mV that holds the valve still
    y = _noisy(simulate("integrating", 0.21, (0.6,), 2, u, u_bias=0.004, y0=0.9), 0.0008, 0.0001, seed=5)
    f = fit_channel(Record("air", np.arange(n), u, y))
    assert f.kind == "integrating" and f.delay_s == 2.0
    assert f.gain == pytest.approx(0.21, rel=0.03)
    assert f.time_constants_s[0] == pytest.approx(0.6, rel=0.15)
    assert f.u_bias == pytest.approx(0.004, abs=5e-4)
    assert f.noise_sigma == pytest.approx(0.0008, rel=0.25)


@pytest.mark.parametrize(
    "overrides",
    [
        {},
        {"fuel.gain_scale": 1.45, "fuel.a1_scale": 0.7, "fuel.delay_s": 2.0, "air.gain_scale": 0.75},
        {"fuel.gain_scale": 0.7, "fuel.a1_scale": 1.3, "fuel.delay_s": 4.0, "air.delay_s": 2.0},
    ],
)
def test_fit_on_the_emulator_plant_matches_its_physics(overrides):
    """The record convention: tick k reads y(k) then writes u(k); a plant delay of 3 s is 3 ticks."""
    cfg = load_plant_config()
    for k, v in overrides.items():
        cfg = configutil.replace_path(cfg, k, v)
    plant = Plant(cfg, seed=2)
    fv, av = plant.settle(FUEL_068, 1.0)
    n = 200
    uf = fv + 0.15 * fuel_pattern(n)
    ua = av + 0.08 * air_pattern(n)
    yf, ya = np.zeros(n), np.zeros(n)
    for i in range(n):
        yf[i], ya[i] = plant.measured()
        plant.step(uf[i], ua[i], 1.0)
    ff = fit_channel(Record("fuel", np.arange(n), uf, yf))
    fa = fit_channel(Record("air", np.arange(n), ua, ya))
    assert ff.delay_s == cfg.fuel.delay_s and fa.delay_s == cfg.air.delay_s
    assert ff.gain == pytest.approx(plant.fuel_static_gain_lpm_per_v, rel=0.01)
    assert fa.gain == pytest.approx(plant.air_integrator_gain, rel=0.03)
    # the dominant pole of eq 1 with the scaled a1
    c = plant.fuel_coefficients
    poles = np.roots([c.a2, c.a1, c.a0])
    tau_dom = 1.0 / min(abs(poles))
    assert ff.time_constants_s[0] == pytest.approx(tau_dom, rel=0.1)
    assert fa.time_constants_s[0] == pytest.approx(cfg.air.T_v_s, rel=0.15)


def test_bad_records_are_refused_with_one_sentence():
    n = 100
    u = np.full(n, 2.0)
    y = np.full(n, 3.1)
    with pytest.raises(FitError, match="never moves"):
        fit_channel(Record("fuel", np.arange(n), u, y))
    with pytest.raises(FitError, match="too short"):
        fit_channel(Record("fuel", np.arange(20), fuel_pattern(20), np.ones(20)))
    y2 = y.copy()
    y2[50] = np.nan
    with pytest.raises(FitError, match="non-finite"):
        fit_channel(Record("fuel", np.arange(n), 2 + fuel_pattern(n), y2))
    with pytest.raises(FitError, match="differ in length"):
        Record("fuel", np.arange(3), np.ones(3), np.ones(4))


def test_levinson_ar_fit_on_a_level_record_has_unit_dc_gain():
    n = 300
    u = 3.0 + 0.2 * fuel_pattern(n)
    y = _noisy(simulate("lag", 1.553, (0.3628, 0.0094), 3, u), 0.003, 0.001, seed=1)
    ar = fit_ar(y, 6)
    assert len(ar["coeffs"]) == 6
    assert ar["dc_ok"] and abs(1 + ar["sum"]) < 0.01
    # the paper's printed coefficients pass the same check (their sum is -1.00004)
    assert abs(1 + sum(PAPER_FUEL_AR)) < 0.01
    # de-meaned, the check fails: the fluctuation has no unit DC gain
    assert not fit_ar(y, 6, demean=True)["dc_ok"]
    with pytest.raises(FitError, match="Levinson"):
        fit_ar(np.zeros(50), 6)


def test_model_rms_ranks_the_true_model_above_a_wrong_one():
    n = 200
    u = 3.0 + 0.2 * fuel_pattern(n)
    rec = Record(
        "fuel", np.arange(n), u, _noisy(simulate("lag", 1.553, (0.36, 0.0094), 3, u), 0.003, 0.001, 0)
    )
    good = ModelConfig(kind="lag", gain=1.553, time_constants_s=(0.36, 0.0094), delay_s=3.0)
    wrong_delay = ModelConfig(kind="lag", gain=1.553, time_constants_s=(0.36, 0.0094), delay_s=2.0)
    wrong_gain = ModelConfig(kind="lag", gain=1.3, time_constants_s=(0.36, 0.0094), delay_s=3.0)
    assert model_rms(rec, good) < 0.005
    assert model_rms(rec, good) < model_rms(rec, wrong_delay) / 5
    assert model_rms(rec, good) < model_rms(rec, wrong_gain) / 5
    ua = 0.08 * air_pattern(n)
    reca = Record("air", np.arange(n), ua, simulate("integrating", 0.26, (0.5,), 1, ua, y0=1.0))
    air = ModelConfig(kind="integrating", gain=0.26, time_constants_s=(0.5,), delay_s=1.0)
    assert model_rms(reca, air) < 1e-9  # start level and bias are fitted, not part of the model


def test_detect_quantum():
    assert detect_quantum(np.array([1.001, 1.002, 1.005])) == pytest.approx(0.001)
    assert detect_quantum(np.array([0.1234567, 0.2345678, 0.3])) == 0.0


@pytest.mark.parametrize(
    ("kind", "gain", "taus"),
    [("lag", 1.553, (0.3628, 0.0094)), ("lag", 2.0, (0.5,)), ("integrating", 0.2611, (0.5,))],
)
def test_simulate_is_the_exact_zoh_model_of_the_predictor(kind, gain, taus):
    """The closed-form superposition equals iterating predictor.discrete_model (x(k+1) = Ad x + Bd u)."""
    from shsts_rt.control.predictor import discrete_model

    n = 60
    u = (3.0 if kind == "lag" else 0.0) + 0.3 * fuel_pattern(n, clock=2)
    Ad, Bd, C = discrete_model(ModelConfig(kind=kind, gain=gain, time_constants_s=taus), 1.0)
    x = np.full(len(Bd), u[0]) if kind == "lag" else np.zeros(len(Bd))
    ref = []
    for k in range(n):
        ref.append(float(C @ x))
        x = Ad @ x + Bd * u[k]
    ym = simulate(kind, gain, taus, 0, u)
    assert np.max(np.abs(ym - np.array(ref))) < 1e-9
    d2 = simulate(kind, gain, taus, 2, u)
    assert np.allclose(d2[2:], ym[:-2]) and d2[0] == d2[1] == ym[0]


def test_two_lag_fuel_fit_reports_both_and_their_intervals():
    n = 240
    u = 3.0 + 0.25 * fuel_pattern(n, clock=2)
    y = _noisy(simulate("lag", 1.6, (0.5, 0.05), 3, u), 0.001, 0.001, seed=4)
    f = fit_channel(Record("fuel", np.arange(n), u, y), fuel_lags=2)
    assert f.fitted_lags == 2 and len(f.time_constants_s) == 2
    assert f.delay_s == 3.0 and f.gain == pytest.approx(1.6, rel=0.005)
    assert f.time_constants_s[0] == pytest.approx(0.5, rel=0.15)
    assert "tau2_s" in f.ci95 and f.ci95["tau2_s"] > 0
