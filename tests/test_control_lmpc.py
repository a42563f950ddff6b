"""The lmpc baseline (control/lmpc.py): closed loop on the plant model, the RigController contract
(bumpless start, manual, bounds, the rich guard), the solver options, one HIL run over loopback; and the
fair (two-degree-of-freedom) PI baselines."""

from __future__ import annotations

import dataclasses
import sys

import numpy as np
import pytest
from hilcases import PAPER_FUEL_LPM, case, nominal_plant

from shsts_rt.control import ControlConfig, Measurements, Setpoints, build_controller
from shsts_rt.control.config import identified
from shsts_rt.control.sim import simulate

# the paper's cases as the HIL scenarios run them (in-process through the runner), with the identified
# model as for NSMPC (tests/test_control_closed_loop.py); CFG for the bare-controller contract tests
CFG = identified(ControlConfig())


def _cfg(**lmpc: object) -> ControlConfig:
    return dataclasses.replace(CFG, lmpc=dataclasses.replace(CFG.lmpc, **lmpc))


# ------------------------------------------------------------------------------------- closed loop
def test_fuel_step_settles_without_overshoot_near_the_dead_time_bound():
    r = case("fig3_fuel_step", controller="lmpc")  # step at t = 0 from rest (report.py: at 5 s)
    assert r.fig("fuel.overshoot_pct") <= 0.5
    assert r.fig("fuel.iae_over_bound") <= 1.05  # issue 14: IAE <= 1.05 x the dead-time bound
    assert r.fig("fuel.settling_time_s") <= 10.0
    assert abs(r.fig("fuel.steady_state_error")) <= 0.005


def test_air_step_without_overshoot():
    r = case("control/fig11_air_step", controller="lmpc")  # step at 10 s, fuel at 1 L/min
    assert r.fig("air.overshoot_pct") <= 1.0
    assert r.fig("air.settling_time_s") <= 15.0
    assert abs(r.fig("air.steady_state_error")) <= 0.002


@pytest.mark.parametrize(
    ("channel", "scenario"), [("fuel", "fig5_fuel_disturbance"), ("air", "control/fig11_air_step")]
)
def test_input_disturbance_is_rejected_offset_free(channel, scenario):
    r = case(scenario, "plus", "lmpc")  # +0.1 V at 50 s
    assert r.fig(f"{channel}.disturbance_peak_dev") > 0.01  # the upset is real
    assert r.fig(f"{channel}.disturbance_recovery_s") <= 20.0
    # the input-disturbance state removes the offset
    assert abs(r.fig(f"{channel}.steady_state_error")) <= 0.002


FIG6_FUEL0 = 3.4  # hil/scenarios/fig6_matched_responses.yaml: 65 % load, step at 10 s


def test_fig6_matched_step_moves_both_flows_together_and_never_rich():
    m = case("fig6_matched_responses", controller="lmpc")
    assert m.fig("coordination.rich_time_s") == 0.0
    assert m.rich_peak_pct(10.0) <= 0.1  # never richer than the target ratio beyond rounding
    # the fuel never dips below its pre-step flow
    assert np.min(m.col("actual_fuel_lpm")[m.t >= 10.0]) / FIG6_FUEL0 >= 1.0 - 1e-6
    assert m.lean_peak_pct(10.0) <= 10.0  # the ratio cost holds the lean error (q_ratio 0: several x)
    assert m.fig("fuel.overshoot_pct") <= 1.0 and m.fig("air.overshoot_pct") <= 1.0
    assert abs(m.col("actual_fuel_lpm")[-1] - PAPER_FUEL_LPM) < 0.02
    assert abs(m.col("actual_air_kg_s")[-1] - 1.0) < 0.005


def test_the_ratio_cost_is_what_holds_the_ratio():
    with_cost = case("fig6_matched_responses", controller="lmpc").lean_peak_pct(10.0)
    without = case("fig6_matched_responses", controller="lmpc", control={"lmpc.q_ratio": 0.0})
    assert without.lean_peak_pct(10.0) > 1.8 * with_cost  # identified model: 3.3 % against 6.8 %


def test_fig7_air_upset_the_fuel_follows_on_the_causality_floor():
    co = case("fig7_air_disturbance", "coordinated", "lmpc")
    unc = case("fig7_air_disturbance", "uncoordinated", "lmpc")
    # the ratio error at t = 52 s, fixed before any controller can know of the upset at 50 s
    floor = abs(unc.col("ratio_error_actual")[np.searchsorted(unc.t, 52.0)]) * 100
    assert co.fig("coordination.ratio_error_peak_pct") <= floor + 0.05
    assert co.peak_dev_pct("fuel", PAPER_FUEL_LPM, 50.0) > 1.0  # the fuel follows the air up
    assert co.fig("coordination.ratio_error_iae") < unc.fig("coordination.ratio_error_iae")
    assert co.fig("coordination.rich_time_s") == 0.0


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
    r = _run(ctl, nominal_plant(), (0.0, 1.8), sched, 110.0)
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
    sched = [(0.0, Setpoints(PAPER_FUEL_LPM, 1.0, 14.7)), (10.0, Setpoints(2 * PAPER_FUEL_LPM, 1.0))]
    r = _run(ctl, nominal_plant(), (PAPER_FUEL_LPM, 1.0), sched, 60.0)
    afr = r["air_act"] / (r["fuel_act"] * 0.78 / 60.0)
    assert afr.min() >= CFG.envelope.afr_min * (1 - 1e-4)  # at the limit to the guard's float32 accuracy
    assert r["fuel_act"][-1] > 1.03 * PAPER_FUEL_LPM  # it used the head-room up to afr_min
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
    plant = nominal_plant()
    u0 = plant.settle(PAPER_FUEL_LPM, 1.0)
    ctl = build_controller(CFG, "lmpc")
    r = simulate(plant, ctl, Setpoints(PAPER_FUEL_LPM, 1.0, 14.7), 20.0, 1.0, init_cmds=u0)
    assert abs(r["fuel_cmd"][0] - u0[0]) < 1e-5 and abs(r["air_cmd"][0] - u0[1]) < 1e-5
    assert np.max(np.abs(r["fuel_cmd"] - u0[0])) < 1e-4
    assert np.max(np.abs(r["air_cmd"] - u0[1])) < 1e-4


def test_restart_with_an_offset_setpoint_moves_smoothly_from_the_present_commands():
    """A re-initialise (leaving hold) at commands that are not the model's: the first move is within slew
    and the loop converges; the disturbance state absorbed the difference."""
    plant = nominal_plant()
    u0 = plant.settle(1.0, 1.0)
    ctl = build_controller(CFG, "lmpc")
    r = simulate(plant, ctl, Setpoints(1.2, 1.0), 40.0, 1.0, init_cmds=u0)
    assert abs(r["fuel_cmd"][0] - u0[0]) <= CFG.fuel.rate_v_per_s + 1e-9
    assert abs(r["fuel_meas"][-1] - 1.2) < 0.005


def test_manual_channel_outputs_exactly_and_leaving_manual_is_bumpless():
    plant = nominal_plant()
    u0 = plant.settle(PAPER_FUEL_LPM, 1.0)
    ctl = build_controller(CFG, "lmpc")
    sp = Setpoints(PAPER_FUEL_LPM, 1.0, 14.7)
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
def test_osqp_option_gives_the_same_fuel_step():
    pytest.importorskip("osqp")
    daqp = case("fig3_fuel_step", controller="lmpc")
    r = case("fig3_fuel_step", controller="lmpc", control={"lmpc.solver": "osqp"})
    assert abs(r.fig("fuel.iae") - daqp.fig("fuel.iae")) < 0.01
    assert abs(r.fig("fuel.overshoot_pct") - daqp.fig("fuel.overshoot_pct")) < 0.1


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
PLAIN = {"baselines.feedforward": False, "baselines.air_ref_tau_s": 0.0}  # a practitioner's plain PI


@pytest.mark.parametrize("name", ["pi", "smith_pi"])
def test_fair_baselines_get_the_nsmpc_reference_trajectory_on_the_air(name):
    # control/fig11_air_step run plus: the step at 10 s, measured until the +0.1 V at 50 s, then the upset
    # (the run main is the same trajectory up to 50 s)
    fair = case("control/fig11_air_step", "plus", name)
    plain = case("control/fig11_air_step", "plus", name, control=PLAIN)
    assert plain.fig("air.overshoot_pct") > 10.0  # the plain loop's overshoot is the missing reference filter
    assert fair.fig("air.overshoot_pct") <= 1.0
    assert fair.fig("air.settling_time_s") <= 30.0
    # the feedback law is the same: the same disturbance rejection
    assert fair.fig("air.disturbance_recovery_s") == plain.fig("air.disturbance_recovery_s")
