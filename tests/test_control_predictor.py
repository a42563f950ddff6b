"""Levinson-Durbin fit and predictors: known answers against independent solves."""

import numpy as np
import pytest
from scipy.signal import lfilter

from shsts_rt.control.config import PAPER_FUEL_AR, AirModelConfig, FuelModelConfig
from shsts_rt.control.predictor import (
    ArPredictor,
    ModelPredictor,
    ar_predict,
    autocorrelation,
    dc_gain,
    discrete_model,
    levinson_fit,
)


def _ar2_series(n=4000, seed=0):
    rng = np.random.default_rng(seed)
    # y(k) = 1.5 y(k-1) - 0.7 y(k-2) + e(k)  ->  paper sign a = [-1.5, 0.7]
    return lfilter([1.0], [1.0, -1.5, 0.7], rng.standard_normal(n))


@pytest.mark.parametrize("demean", [False, True])
def test_levinson_equals_yule_walker_dense_solve(demean):
    y = _ar2_series() + (3.0 if not demean else 0.0)
    for order in (1, 2, 4, 6):
        r = autocorrelation(y, order, demean)
        R = np.array([[r[abs(i - j)] for j in range(order)] for i in range(order)])
        phi = np.linalg.solve(R, r[1 : order + 1])  # dense Yule-Walker solve, no Levinson
        np.testing.assert_allclose(levinson_fit(y, order, demean), -phi, rtol=1e-9, atol=1e-12)


def test_levinson_close_to_least_squares_and_truth():
    y = _ar2_series(20000)
    a = levinson_fit(y, 2, demean=True)
    X = np.column_stack([y[1:-1], y[:-2]])
    phi_ls, *_ = np.linalg.lstsq(X, y[2:], rcond=None)
    np.testing.assert_allclose(a, -phi_ls, atol=0.01)  # Yule-Walker ~ least squares for a long record
    np.testing.assert_allclose(a, [-1.5, 0.7], atol=0.03)


def test_levinson_rejects_bad_records():
    with pytest.raises(ValueError, match="more than 6 samples"):
        levinson_fit(np.ones(5), 6)
    with pytest.raises(ValueError, match="non-finite"):
        levinson_fit(np.array([1.0, np.nan, 2.0, 3.0]), 1)
    with pytest.raises(ValueError, match="no energy"):
        levinson_fit(np.ones(50), 2, demean=True)


def test_ar_predict_by_hand():
    a = [-1.2, 0.3]
    h = np.array([2.0, 1.0])  # y(k)=2, y(k-1)=1
    p1 = 1.2 * 2.0 - 0.3 * 1.0  # eq 27 one step
    p2 = 1.2 * p1 - 0.3 * 2.0  # eq 28: the prediction replaces y(k+1)
    assert ar_predict(a, h, 1) == pytest.approx(p1)
    assert ar_predict(a, h, 2) == pytest.approx(p2)


def test_paper_coefficients_have_unit_dc_gain_and_hold_a_level():
    assert sum(PAPER_FUEL_AR) == pytest.approx(-1.00004, abs=1e-6)
    assert abs(dc_gain(PAPER_FUEL_AR)) > 1e4  # one root at ~1: a level is reproduced, not decayed
    p = ArPredictor(PAPER_FUEL_AR, 5)
    p.reset(1.0)
    for _ in range(20):
        out = p.update(1.0)
    assert out == pytest.approx(1.0, abs=1e-3)


def _delayed_plant(model, dt, d, u_seq, offset=0.0, dist=None):
    Ad, Bd, C = discrete_model(model, dt)
    x = np.zeros(len(Bd))
    ys = []
    for k, u in enumerate(u_seq):
        ys.append(float(C @ x))
        x = Ad @ x + Bd * (u + (dist[k] if dist is not None else 0.0))
    ys = np.array(ys) + offset
    meas = np.concatenate([np.full(d, ys[0]), ys[:-d]]) if d else ys
    return ys, meas


def test_model_predictor_recovers_the_undelayed_output_exactly():
    model = FuelModelConfig()
    rng = np.random.default_rng(3)
    u = np.repeat(rng.uniform(0, 3, 12), 5)
    ys, meas = _delayed_plant(model, 1.0, 3, u, offset=0.2)  # offset: a gain/zero error the residual absorbs
    p = ModelPredictor(model, 1.0)
    p.reset(meas[0], 0.0)
    p.x[:] = 0.0  # the plant above starts from zero state with the offset
    p._ym.clear()
    p._ym.extend([0.0] * 4)
    preds = [p.update(meas[k], u[k - 1] if k else 0.0) for k in range(len(u))]
    np.testing.assert_allclose(preds[5:], ys[5:], atol=1e-9)


def test_integrating_predictor_with_trend_has_no_offset_under_input_disturbance():
    model = AirModelConfig()
    n = 80
    dist = np.where(np.arange(n) >= 10, 0.1, 0.0)  # +0.1 V from k = 10, compensated by u = -0.1 later
    u = np.where(np.arange(n) >= 20, -0.1, 0.0)
    ys, meas = _delayed_plant(model, 1.0, 1, u, dist=dist)
    p = ModelPredictor(model, 1.0, trend_gain=1.0, trend_filter=0.6)
    p.reset(meas[0], 0.0)
    preds = np.array([p.update(meas[k], u[k - 1] if k else 0.0) for k in range(n)])
    assert abs(preds[-1] - ys[-1]) < 1e-6  # exact once the residual ramp is learnt
    plain = ModelPredictor(model, 1.0, trend_gain=0.0)
    plain.reset(meas[0], 0.0)
    preds0 = np.array([plain.update(meas[k], u[k - 1] if k else 0.0) for k in range(n)])
    assert abs(preds0[-1] - ys[-1]) > 0.01  # the plain Smith predictor keeps an offset on an integrator


def test_the_integrating_predictor_takes_the_gain_the_record_shows():
    """An air valve 1.25 x the model's: the plain Smith predictor on the integrating channel is wrong by
    the gain error of every move still inside the dead time; with the gain set (the rig loop's estimate,
    FlowBounds) it is exact again once the moves made before it have left the dead time."""
    import dataclasses

    model = AirModelConfig()
    plant = dataclasses.replace(model, gain=1.25 * model.gain)
    rng = np.random.default_rng(5)
    u = np.repeat(rng.uniform(-0.2, 0.2, 16), 4)
    d = 2
    ys, meas = _delayed_plant(plant, 1.0, d, u)
    p = ModelPredictor(model, 1.0, trend_gain=0.0)
    p.set_delay(d)
    p.reset(meas[0], 0.0)
    k_set = 30
    preds = []
    for k in range(len(u)):
        if k == k_set:
            before = p.update(meas[k], u[k - 1])
            preds.append(before)
            p.set_gain(plant.gain)
            continue
        preds.append(p.update(meas[k], u[k - 1] if k else 0.0))
    err = np.abs(np.array(preds) - ys)
    assert err[10:k_set].max() > 0.005  # the wrong gain: off by the moves inside the dead time
    np.testing.assert_allclose(preds[k_set + d + 2 :], ys[k_set + d + 2 :], atol=1e-9)
    assert p.gain == pytest.approx(plant.gain)


def test_the_air_trend_within_its_noise_is_shrunk_and_a_disturbance_ramp_passes_whole():
    model = AirModelConfig()
    n = 80
    sigma = 0.0008  # the air reading's default noise, kg/s
    # a steady input disturbance, compensated: the residual ramps k' x 0.1 per tick for good; the ramp is
    # 11 x the shrinkage's band (4 sigma_t), so it passes but for (1/11)^4 (a soft dead band would leave
    # its whole band, 2.3 g/s, in the prediction for good)
    dist = np.where(np.arange(n) >= 10, 0.1, 0.0)
    u = np.where(np.arange(n) >= 20, -0.1, 0.0)
    ys, meas = _delayed_plant(model, 1.0, 1, u, dist=dist)
    p = ModelPredictor(model, 1.0, trend_gain=1.0, trend_filter=0.6, trend_noise_sigmas=4.0)
    p.noise_sigma = sigma
    p.reset(meas[0], 0.0)
    preds = np.array([p.update(meas[k], u[k - 1] if k else 0.0) for k in range(n)])
    assert abs(preds[-1] - ys[-1]) < 1e-5
    # white reading noise on a still flow: the trend's part of the prediction shrinks (the raw trend's
    # share is what made the prediction 1.4-1.8 x as noisy as the reading)
    rng = np.random.default_rng(5)
    noisy = 1.0 + sigma * rng.standard_normal(400)

    def spread(k_sigmas: float) -> float:
        q = ModelPredictor(model, 1.0, trend_gain=1.0, trend_filter=0.6, trend_noise_sigmas=k_sigmas)
        q.noise_sigma = sigma
        q.reset(1.0, 0.0)
        return float(np.std([q.update(y, 0.0) for y in noisy][20:]))

    assert spread(4.0) < 0.8 * spread(0.0)
    assert spread(4.0) < 1.1 * sigma  # about the reading's own noise
    # without a noise estimate (lmpc, a noise-free reading before any residual): the trend as it is
    q = ModelPredictor(model, 1.0, trend_gain=1.0, trend_filter=0.6, trend_noise_sigmas=4.0)
    q._trend = 1e-4
    assert q._trend_eff() == 1e-4


def test_fit_on_a_step_response_without_demeaning_gives_the_papers_pattern():
    """The paper's {a_i} sum to -1 (unit DC gain): what Yule-Walker on a raw step response gives."""
    k = np.arange(80.0)
    y = np.where(k < 4, 0.0, 1.0 - 0.5 ** (k - 3))  # a dead-time + first-order step response, 80 samples
    a = levinson_fit(y, 6, demean=False)
    assert a.sum() == pytest.approx(-1.0, abs=0.05)
    assert a[0] < -1.0  # momentum beyond a pure hold, as in the paper's -1.1159
    assert levinson_fit(y, 6, demean=True).sum() > -0.95  # de-meaned: no longer a level-holding model
