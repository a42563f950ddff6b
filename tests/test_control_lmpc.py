"""The lmpc baseline (control/lmpc.py): closed loop on the plant model, the RigController contract
(bumpless start, manual, bounds, the rich guard), the solver options, one HIL run over loopback; and the
fair (two-degree-of-freedom) PI baselines."""

from __future__ import annotations

import dataclasses
import sys

import numpy as np
import pytest

from shsts_rt.control import ControlConfig, Measurements, Setpoints, build_controller
from shsts_rt.control import metrics as M
from shsts_rt.control import report as R
from shsts_rt.control.config import identified
from shsts_rt.control.sim import simulate

# the paper's cases with the identified model, as for NSMPC (tests/test_control_closed_loop.py)
CFG = identified(ControlConfig())


def _cfg(**lmpc: object) -> ControlConfig:
    return dataclasses.replace(CFG, lmpc=dataclasses.replace(CFG.lmpc, **lmpc))


# ------------------------------------------------------------------------------------- closed loop
@pytest.fixture(scope="module")
def fuel_step():
    return R.fuel_step(CFG, "lmpc")


def test_fuel_step_settles_without_overshoot_near_the_dead_time_bound(fuel_step):
    r = fuel_step
    assert r["overshoot_pct"] <= 0.5
    assert r["iae_ratio"] <= 1.05  # issue 14: IAE <= 1.05 x the dead-time bound
    assert r["settling_s"] <= 10.0
    assert abs(r["sse"]) <= 0.005


def test_air_step_without_overshoot():
    r = R.air_step(CFG, "lmpc")
    assert r["overshoot_pct"] <= 1.0
    assert r["settling_s"] <= 15.0
    assert abs(r["sse"]) <= 0.002


@pytest.mark.parametrize("channel", ["fuel", "air"])
def test_input_disturbance_is_rejected_offset_free(channel):
    r = (R.fuel_disturbance if channel == "fuel" else R.air_disturbance)(CFG, "lmpc", 0.1)
    assert r["peak_dev"] > 0.01  # the upset is real
    assert r["recovery_s"] <= 20.0
    assert abs(r["sse"]) <= 0.002  # the input-disturbance state removes the offset


def test_fig6_matched_step_moves_both_flows_together_and_never_rich():
    m = R.matched_step(CFG, "lmpc")
    r = m["record"]
    assert m["rich_time_s"] == 0.0
    assert m["rich_peak_pct"] <= 0.1  # never richer than the target ratio beyond rounding
    assert m["fuel_min_ratio"] >= 1.0 - 1e-6  # the fuel never dips below its pre-step flow
    assert m["lean_peak_pct"] <= 10.0  # the ratio cost holds the lean error (5.5 %; q_ratio 0: 23 %)
    assert m["fuel_overshoot_pct"] <= 1.0 and m["air_overshoot_pct"] <= 1.0
    assert abs(r["fuel_act"][-1] - R.PAPER_FUEL_LPM) < 0.02 and abs(r["air_act"][-1] - 1.0) < 0.005


def test_the_ratio_cost_is_what_holds_the_ratio():
    with_cost = R.matched_step(CFG, "lmpc")["lean_peak_pct"]
    without = R.matched_step(_cfg(q_ratio=0.0), "lmpc")["lean_peak_pct"]
    assert without > 1.8 * with_cost  # identified model: 3.3 % against 6.8 % (default model: 6.5 / 17.3 %)


def test_fig7_air_upset_the_fuel_follows_on_the_causality_floor():
    co = R.coordinated(CFG, "lmpc", "air")
    unc = R.coordinated(CFG, "lmpc", "air", coordinated=False)
    t = unc["record"]["t"]
    err = M.ratio_error(unc["record"]["fuel_act"], unc["record"]["air_act"], 14.7) * 100
    floor = abs(err[np.searchsorted(t, 52.0)])
    assert co["ratio_peak_pct"] <= floor + 0.05
    assert co["fuel_peak_dev_pct"] > 1.0  # the fuel follows the air up
    assert co["ratio_iae"] < unc["ratio_iae"]
    assert co["rich_time_s"] == 0.0


def _run(ctl, plant, start, sched, duration):
    u0 = plant.settle(*start)
    return simulate(plant, ctl, sched, duration, 1.0, init_cmds=u0)


def test_commands_stay_in_range_and_slew_on_saturating_requests():
    """Requests beyond the actuators: fuel 0 -> 9 L/min (5.8 V, more than one slew step) at 1.8 kg/s of
    air, then air to 5 kg/s (beyond the valve's 1.9 kg/s) and everything to zero."""
    ctl = build_controller(CFG, "lmpc")
    sched = [
        (0.0, Setpoints(0.0, 1.8)),
        (5.0, Setpoints(9.0, 1.8)),
        (40.0, Setpoints(9.0, 5.0)),
        (70.0, Setpoints(0.0, 0.0)),
    ]
    r = _run(ctl, R._plant(), (0.0, 1.8), sched, 110.0)
    uf, ua = r["fuel_cmd"], r["air_cmd"]
    assert uf.min() >= CFG.fuel.u_min_v - 1e-6 and uf.max() <= CFG.fuel.u_max_v + 1e-6
    assert ua.min() >= CFG.air.u_min_v - 1e-6 and ua.max() <= CFG.air.u_max_v + 1e-6
    assert np.max(np.diff(uf)) <= CFG.fuel.rate_v_per_s + 1e-5
    assert np.max(np.abs(np.diff(ua))) <= CFG.air.rate_v_per_s + 1e-5
    lim = {name for tick in r["limited"] for name in tick}
    assert "fuel.rate" in lim  # the 9 V move was slew-limited: the case is real
    assert abs(r["fuel_act"][39] - 9.0) < 0.05
    assert r["fuel_act"][-1] < 0.05 and np.all(np.isfinite(r["air_act"]))


def test_a_rich_request_is_never_served():
    """The operator asks for twice the fuel the air burns: the actual AFR never goes below afr_min."""
    ctl = build_controller(CFG, "lmpc")
    sched = [(0.0, Setpoints(R.PAPER_FUEL_LPM, 1.0, 14.7)), (10.0, Setpoints(2 * R.PAPER_FUEL_LPM, 1.0))]
    r = _run(ctl, R._plant(), (R.PAPER_FUEL_LPM, 1.0), sched, 60.0)
    afr = r["air_act"] / (r["fuel_act"] * 0.78 / 60.0)
    assert afr.min() >= CFG.envelope.afr_min * (1 - 1e-4)  # at the limit to the guard's float32 accuracy
    assert r["fuel_act"][-1] > 1.03 * R.PAPER_FUEL_LPM  # it used the head-room up to afr_min
    assert any("env.fuel_cmd" in lim or "lmpc.afr_soft" in lim for lim in r["limited"])


def test_the_guard_cut_is_not_slowed_by_the_slew_limit():
    ctl = build_controller(CFG, "lmpc")
    fuel_lpm = 9.0 * CFG.fuel.model.gain
    sp = Setpoints(fuel_lpm=fuel_lpm, air_kg_s=2.2)
    ctl.initialise(sp, Measurements(fuel_lpm, 2.2), 9.0, 0.0)
    out = ctl.step(sp, Measurements(fuel_lpm, 0.05), 1.0)  # the air reading collapses
    assert "env.fuel_cmd" in out.limited
    assert 9.0 - out.fuel_cmd_v > CFG.fuel.rate_v_per_s


# ------------------------------------------------------------------------------------- contract
def test_bumpless_start_from_the_present_commands():
    plant = R._plant()
    u0 = plant.settle(R.PAPER_FUEL_LPM, 1.0)
    ctl = build_controller(CFG, "lmpc")
    r = simulate(plant, ctl, Setpoints(R.PAPER_FUEL_LPM, 1.0, 14.7), 20.0, 1.0, init_cmds=u0)
    assert abs(r["fuel_cmd"][0] - u0[0]) < 1e-5 and abs(r["air_cmd"][0] - u0[1]) < 1e-5
    assert np.max(np.abs(r["fuel_cmd"] - u0[0])) < 1e-4
    assert np.max(np.abs(r["air_cmd"] - u0[1])) < 1e-4


def test_restart_with_an_offset_setpoint_moves_smoothly_from_the_present_commands():
    """A re-initialise (leaving hold) at commands that are not the model's: the first move is within slew
    and the loop converges; the disturbance state absorbed the difference."""
    plant = R._plant()
    u0 = plant.settle(1.0, 1.0)
    ctl = build_controller(CFG, "lmpc")
    r = simulate(plant, ctl, Setpoints(1.2, 1.0), 40.0, 1.0, init_cmds=u0)
    assert abs(r["fuel_cmd"][0] - u0[0]) <= CFG.fuel.rate_v_per_s + 1e-9
    assert abs(r["fuel_meas"][-1] - 1.2) < 0.005


def test_manual_channel_outputs_exactly_and_leaving_manual_is_bumpless():
    plant = R._plant()
    u0 = plant.settle(R.PAPER_FUEL_LPM, 1.0)
    ctl = build_controller(CFG, "lmpc")
    sp = Setpoints(R.PAPER_FUEL_LPM, 1.0, 14.7)
    ctl.initialise(sp, Measurements(*plant.measured()), *u0)
    manual_v = u0[0] - 0.3
    for _ in range(15):
        out = ctl.step(sp, Measurements(*plant.measured()), 1.0, manual={"fuel": manual_v})
        assert out.fuel_cmd_v == manual_v and "fuel.manual" in out.limited
        plant.step(out.fuel_cmd_v, out.air_cmd_v, 1.0)
    out = ctl.step(sp, Measurements(*plant.measured()), 1.0)  # back to auto
    # from the held value straight back towards the command that holds the setpoint, never past it: the
    # filter ran on the applied command all along, so there is no stale state to jump to
    assert manual_v < out.fuel_cmd_v <= u0[0] + 0.05
    assert "fuel.manual" not in out.limited


def test_track_takes_what_was_really_written():
    ctl = build_controller(CFG, "lmpc")
    sp, m = Setpoints(1.0, 1.0), Measurements(1.0, 1.0)
    ctl.initialise(sp, m, 0.64, 0.0)
    ctl.step(sp, m, 1.0)
    ctl.track(0.5, 0.0)  # the daemon's own limits wrote less
    assert ctl.u_prev["fuel"] == 0.5


# ------------------------------------------------------------------------------------- solvers
def test_osqp_option_gives_the_same_fuel_step(fuel_step):
    pytest.importorskip("osqp")
    r = R.fuel_step(_cfg(solver="osqp"), "lmpc")
    assert abs(r["iae"] - fuel_step["iae"]) < 0.01
    assert abs(r["overshoot_pct"] - fuel_step["overshoot_pct"]) < 0.1


def test_without_daqp_build_controller_names_the_extra(monkeypatch):
    monkeypatch.setitem(sys.modules, "daqp", None)  # import daqp -> ImportError
    with pytest.raises(ImportError, match=r"\[mpc\] extra"):
        build_controller(CFG, "lmpc")


def test_config_rejects_more_moves_than_horizon():
    from shsts_rt.configutil import ConfigError
    from shsts_rt.control import build_control_config

    with pytest.raises(ConfigError, match="moves"):
        build_control_config({"lmpc": {"horizon": 4, "moves": 6}})


# ------------------------------------------------------------------------------------- HIL
def test_hil_scenario_over_loopback_with_lmpc():
    from shsts_rt.hil import runner
    from shsts_rt.hil.scenario import load_scenario, scenario_paths

    sc = load_scenario(scenario_paths()[0].parent / "fig5_fuel_disturbance.yaml")
    result = runner.run_scenario(sc, "lmpc")
    assert result.transport == "modbus"
    assert all(r.controller == "lmpc" for r in result.runs)
    assert result.passed, [c for c in result.checks if not c["passed"]]


# ------------------------------------------------------------------------------------- fair baselines
@pytest.mark.parametrize("name", ["pi", "smith_pi"])
def test_fair_baselines_get_the_nsmpc_reference_trajectory_on_the_air(name):
    fair = R.air_step(CFG, name)
    plain_cfg = dataclasses.replace(
        CFG, baselines=dataclasses.replace(CFG.baselines, feedforward=False, air_ref_tau_s=0.0)
    )
    plain = R.air_step(plain_cfg, name)
    assert plain["overshoot_pct"] > 10.0  # the plain loop's overshoot is the missing reference filter
    assert fair["overshoot_pct"] <= 1.0
    assert fair["settling_s"] <= 30.0
    # the feedback law is the same: the same disturbance rejection
    d_fair, d_plain = R.air_disturbance(CFG, name), R.air_disturbance(plain_cfg, name)
    assert d_fair["recovery_s"] == d_plain["recovery_s"]
