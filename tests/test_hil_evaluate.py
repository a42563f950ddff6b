"""HIL figures on constructed trajectories: which window each metric sees, and how checks decide.

The trajectories are built by hand so every expected number follows from the construction (not from
running the same code twice)."""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import pytest

from shsts_rt.hil import evaluate
from shsts_rt.hil.scenario import load_scenario


def _scenario(tmp_path: Path, text: str, name: str = "figt"):
    p = tmp_path / f"{name}.yaml"
    p.write_text(text)
    return load_scenario(p)


def _rows(t, fuel, sp_fuel, air=None, sp_air=None, act_fuel=None, act_air=None, fuel_cmd=None):
    n = len(t)
    air = np.full(n, 1.0) if air is None else air
    sp_air = np.full(n, 1.0) if sp_air is None else sp_air
    act_fuel = fuel if act_fuel is None else act_fuel
    act_air = air if act_air is None else act_air
    fuel_cmd = np.zeros(n) if fuel_cmd is None else fuel_cmd
    return [
        {
            "t_s": float(t[i]),
            "sp_fuel_lpm": float(sp_fuel[i]),
            "sp_air_kg_s": float(sp_air[i]),
            "sp_afr": 14.7,
            "fuel_lpm": float(fuel[i]),
            "air_kg_s": float(air[i]),
            "actual_fuel_lpm": float(act_fuel[i]),
            "actual_air_kg_s": float(act_air[i]),
            "fuel_cmd_v": float(fuel_cmd[i]),
            "air_cmd_v": 0.0,
        }
        for i in range(n)
    ]


STEP_AND_DISTURBANCE = """
duration_s: 60
setpoints: [{t_s: 0, fuel_lpm: 1.0, air_kg_s: 1.0, afr: 14.7}]
disturbances: [{channel: fuel, t_s: 30, offset_v: 0.1}]
metrics: {steady_window_s: 10}
checks:
  - {metric: fuel.overshoot_pct, max: 1.0}
"""


def test_step_window_ends_at_the_disturbance(tmp_path):
    sc = _scenario(tmp_path, STEP_AND_DISTURBANCE)
    t = np.arange(60.0)
    y = np.ones(60)
    y[:4] = 0.0  # dead time: nothing moves for 4 samples
    y[10] = 1.005  # 0.5 % overshoot inside the step window
    y[30:36] = [1.3, 1.2, 1.1, 1.05, 1.03, 1.01]  # the disturbance: must not count as step overshoot
    rows = _rows(t, y, np.ones(60))
    m = evaluate.channel_metrics(sc, sc.runs[0], rows, "fuel", dead_time_s=3.0)
    assert m["overshoot_pct"] == pytest.approx(0.5)
    # settling: the last sample outside 2 % of the 1.0 step before the disturbance is t = 3 -> back at 4
    assert m["settling_time_s"] == pytest.approx(4.0)
    # IAE over the step window only: 4 samples of error 1 plus the 0.005 overshoot
    assert m["iae_step"] == pytest.approx(4.005)
    assert m["iae_bound"] == pytest.approx(4.0)  # (theta 3 s + T 1 s) x 1 L/min
    assert m["iae_over_bound"] == pytest.approx(4.005 / 4.0)
    # whole run IAE also holds the disturbance: 0.3 + 0.2 + 0.1 + 0.05 + 0.03 + 0.01
    assert m["iae"] == pytest.approx(4.005 + 0.69)
    # disturbance: peak 0.3 L/min; outside +-2 % (0.02) until t = 34 (1.03), back inside at 35
    assert m["disturbance_peak_dev"] == pytest.approx(0.3)
    assert m["disturbance_recovery_s"] == pytest.approx(5.0)
    assert m["steady_state_error"] == pytest.approx(0.0)
    assert m["steady_state_band"] == pytest.approx(0.0)


def test_largest_setpoint_change_is_the_step_and_never_settling_is_none(tmp_path):
    sc = _scenario(
        tmp_path,
        """
duration_s: 40
initial: {fuel_lpm: 1.0, air_kg_s: 1.0}
setpoints:
  - {t_s: 0, fuel_lpm: 1.0, air_kg_s: 1.0, afr: 14.7}
  - {t_s: 10, fuel_lpm: 1.5}
checks: [{metric: fuel.settling_time_s, max: 20}]
""",
    )
    step = evaluate.main_step(sc, "fuel")
    assert (step.t_s, step.r_before, step.r_after) == (10.0, 1.0, 1.5)
    assert evaluate.main_step(sc, "air") is None
    t = np.arange(40.0)
    sp = np.where(t < 10, 1.0, 1.5)
    y = np.where(t < 14, 1.0, 1.4)  # stuck 0.1 short: never inside the 2 % band
    m = evaluate.channel_metrics(sc, sc.runs[0], _rows(t, y, sp), "fuel", dead_time_s=3.0)
    per_run = {"main": {"channels": {"fuel": m, "air": {}}, "coordination": None}}
    (check,) = evaluate.evaluate_checks(sc, per_run)
    assert math.isinf(m["settling_time_s"])
    assert check["value"] is None and check["passed"] is False  # an undefined figure fails its check
    assert m["steady_state_error"] == pytest.approx(0.1)


def test_ratio_error_follow_gain_and_rich_time(tmp_path):
    sc = _scenario(
        tmp_path,
        """
duration_s: 40
initial: {fuel_lpm: 5.0, air_kg_s: 1.0}
setpoints: [{t_s: 0, fuel_lpm: 5.0, air_kg_s: 1.0, afr: 14.7}]
disturbances: [{channel: air, t_s: 10, offset_v: 0.1}]
metrics: {coordination: true, disturbance_window_s: 20}
checks: [{metric: coordination.ratio_error_peak_pct, max: 10}]
""",
    )
    t = np.arange(40.0)
    dens = 0.78
    fuel_sp = 1.0 / 14.7 * 60.0 / dens  # stoichiometric fuel for 1 kg/s of air, L/min
    a = np.zeros(40)
    a[10:20] = 0.10  # air +10 % for 10 s
    f = 0.5 * a  # fuel follows half of it
    air = 1.0 * (1 + a)
    fuel = fuel_sp * (1 + f)
    fuel[25] = fuel_sp * 1.2  # one rich sample: AFR 14.7 / 1.2 = 12.25 < 14.0
    rows = _rows(t, fuel, np.full(40, fuel_sp), air=air, sp_air=np.ones(40))
    m = evaluate.coordination_metrics(sc, sc.runs[0], rows, density_kg_l=dens, afr_min=14.0)
    assert m["follow_gain_fuel"] == pytest.approx(0.5)
    # the air follows the fuel's own 20 % excursion at t = 25 not at all, and moves with it before
    assert m["follow_gain_air"] == pytest.approx(np.sum(a * f) / (np.sum(f * f) + 0.2**2))
    assert m["rich_time_s"] == pytest.approx(1.0)
    # peak ratio error: (1 / 1.2 - 1) -> 16.7 % at t = 25 (bigger than (1.1 / 1.05 - 1) = 4.8 %)
    assert m["ratio_error_peak_pct"] == pytest.approx(100 * (1 - 1 / 1.2))
    iae = 100 * (10 * (1.1 / 1.05 - 1) + (1 - 1 / 1.2))
    assert m["ratio_error_iae"] == pytest.approx(iae)


def test_relative_checks_against_another_run(tmp_path):
    sc = _scenario(
        tmp_path,
        """
duration_s: 20
setpoints: [{t_s: 0, fuel_lpm: 5.0, air_kg_s: 1.0, afr: 14.7}]
runs: [{name: a}, {name: b}]
metrics: {coordination: true}
checks:
  - {metric: coordination.ratio_error_peak_pct, run: a, max_factor_of: {run: b, factor: 0.5}}
  - {metric: coordination.follow_gain_air, run: a, min: 0.1}
  - {metric: coordination.follow_gain_air, run: b, min: 0.0, strict: true}
""",
    )

    def fig(peak, gain):
        return {"channels": {}, "coordination": {"ratio_error_peak_pct": peak, "follow_gain_air": gain}}

    res = evaluate.evaluate_checks(sc, {"a": fig(4.0, 0.3), "b": fig(10.0, 0.0)})
    assert [r["passed"] for r in res] == [True, True, False]  # b's gain 0 is not > 0
    assert res[0]["limit"] == pytest.approx(5.0)
    res = evaluate.evaluate_checks(sc, {"a": fig(6.0, 0.05), "b": fig(10.0, 1e-6)})
    assert [r["passed"] for r in res] == [False, False, True]
    res = evaluate.evaluate_checks(sc, {"a": fig(1.0, 0.5), "b": fig(None, 0.0)})
    assert res[0]["passed"] is False  # no reference figure: the check cannot pass


def test_noise_free_reading_is_the_actual_flow_delayed_by_the_dead_time(tmp_path):
    text = STEP_AND_DISTURBANCE.replace(
        "metrics: {steady_window_s: 10}", "metrics: {steady_window_s: 10, step_signal: noise_free_reading}"
    )
    sc = _scenario(tmp_path, text)
    t = np.arange(60.0)
    actual = np.where(t < 1, 0.0, 1.0)
    reading = np.where(t < 4, 0.0, 1.0) + 0.004 * np.cos(np.pi * t)  # +-0.4 % "noise" on the reading
    rows = _rows(t, reading, np.ones(60), act_fuel=actual)
    clean = evaluate.noise_free_reading(sc, rows, "fuel", dead_time_s=3.0)
    assert clean.tolist() == np.where(t < 4, 0.0, 1.0).tolist()
    m = evaluate.channel_metrics(sc, sc.runs[0], rows, "fuel", dead_time_s=3.0)
    assert m["overshoot_pct"] == 0.0  # the noise is not an overshoot
    assert m["steady_state_band"] == pytest.approx(0.004)  # but it is in the accuracy band


def test_ratio_error_floor_and_a_limit_that_may_not_go_below_it(tmp_path):
    sc = _scenario(
        tmp_path,
        """
duration_s: 30
initial: {fuel_lpm: 5.0, air_kg_s: 1.0}
setpoints: [{t_s: 0, fuel_lpm: 5.0, air_kg_s: 1.0, afr: 14.7}]
disturbances: [{channel: air, t_s: 10, offset_v: 0.1}]
runs: [{name: a}, {name: b}]
metrics: {coordination: true}
checks:
  - {metric: coordination.ratio_error_peak_pct, run: a, max_factor_of: {run: b, factor: 0.5},
     limit_floor: coordination.ratio_error_floor_pct}
""",
    )
    t = np.arange(30.0)
    fuel_sp = 1.0 / 14.7 * 60.0 / 0.78
    air = np.ones(30)
    air[11], air[12], air[13] = 1.01, 1.03, 1.05  # t = 13 is after 10 + theta (1 s) + T (1 s)
    rows = _rows(t, np.full(30, fuel_sp), np.full(30, fuel_sp), air=air, sp_air=np.ones(30))
    m = evaluate.coordination_metrics(sc, sc.runs[0], rows, 0.78, 14.0, {"fuel": 3.0, "air": 1.0})
    assert m["ratio_error_floor_pct"] == pytest.approx(3.0)  # air +3 % at t = 12, fuel unchanged
    assert m["ratio_error_peak_pct"] == pytest.approx(5.0)

    def fig(peak, floor):
        return {
            "channels": {},
            "coordination": {"ratio_error_peak_pct": peak, "ratio_error_floor_pct": floor},
        }

    # half of b (2.5) is below the floor (3.0): the floor is the limit
    (res,) = evaluate.evaluate_checks(sc, {"a": fig(3.0, 3.0), "b": fig(5.0, 3.0)})
    assert res["passed"] and res["limit"] == 3.0 and res["limit_asked"] == 2.5
    (res,) = evaluate.evaluate_checks(sc, {"a": fig(3.2, 3.0), "b": fig(5.0, 3.0)})
    assert not res["passed"]
    # where half is above the floor, half is the limit
    (res,) = evaluate.evaluate_checks(sc, {"a": fig(3.2, 1.0), "b": fig(8.0, 1.0)})
    assert res["passed"] and res["limit"] == 4.0


def test_trend_csv_writes_numpy_scalars_as_numbers_that_read_back(tmp_path):
    from shsts_rt.hil.outputs import read_trend_csv, write_trend_csv

    p = write_trend_csv(tmp_path / "trend.csv", [{"a": np.float64(0.1), "b": np.float32(2.5), "c": 1.0}])
    assert "np." not in p.read_text()
    assert read_trend_csv(p) == [{"a": 0.1, "b": 2.5, "c": 1.0}]
