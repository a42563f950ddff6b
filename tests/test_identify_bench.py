"""identify bench: the scoring and the predictor comparison on a synthetic record (the full bench is a
measurement, run by hand: python -m shsts_rt.identify.bench)."""

from __future__ import annotations

import numpy as np
import pytest

from shsts_rt.control.config import ModelConfig
from shsts_rt.identify import bench
from shsts_rt.identify.fit import Record, fit_channel, simulate
from shsts_rt.identify.live import fuel_pattern


def test_draws_stay_in_the_issue_ranges():
    rng = np.random.default_rng(0)
    for _ in range(50):
        d = bench.draw(rng)
        assert 0.7 <= d["fuel.gain_scale"] <= 1.5 and 0.7 <= d["air.gain_scale"] <= 1.3
        assert 0.7 <= d["fuel.a1_scale"] <= 1.3 and 1.0 <= d["noise_scale"] <= 2.0
        assert d["fuel.delay_s"] in (2.0, 3.0, 4.0) and d["air.delay_s"] in (1.0, 2.0)
    tr = bench.truth(bench.plant_for({"fuel.a1_scale": 0.7, "fuel.gain_scale": 1.0}))
    assert tr["fuel"]["lag_s"] == pytest.approx(0.247, abs=0.002)  # eq 1's dominant pole with 0.7 a1


def test_score_and_predictors_on_a_synthetic_record():
    n = 300
    u = 3.0 + 0.1 * fuel_pattern(n)
    y = simulate("lag", 1.8, (0.3, 0.0094), 4, u) + 0.003 * np.random.default_rng(1).standard_normal(n)
    rec = Record("fuel", np.arange(n), u, np.round(y, 3))
    f = fit_channel(rec)
    sc = bench.score(f, {"gain": 1.8, "lag_s": 0.3, "delay_s": 4.0})
    assert sc["passed"] and abs(sc["gain_err_pct"]) < 1
    bad = bench.score(f, {"gain": 1.6, "lag_s": 0.3, "delay_s": 3.0})
    assert not bad["passed"] and not bad["pass"]["gain"] and not bad["pass"]["delay"]
    p = bench.predictor_errors(rec, f, 4, ModelConfig())
    dt = p["dead_time"]
    # the fitted model predictor sees the moves on their way through the dead time: near the noise
    assert dt["model_fitted"] < 0.01 < dt["none"]
    assert dt["model_fitted"] < dt["model_nominal"]
    assert abs(1 + p["ar_fitted_sum"]) < 0.01
    assert p["one_step"]["model_fitted"] < p["one_step"]["none"]


def test_live_test_ignores_only_the_advisory_model_alarms():
    from shsts_rt.identify.live import _hard_alarms

    assert _hard_alarms(["model_residual_fuel", "model_mismatch_fuel", ""]) == []
    assert _hard_alarms(["model_residual_fuel", "fuel_bad", "fallback_hold"]) == ["fallback_hold", "fuel_bad"]
