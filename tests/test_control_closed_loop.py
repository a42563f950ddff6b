"""Closed loop, no retuning: the paper's cases as the HIL scenarios run them (hil/scenarios/, in-process
through the runner: the daemon's loop, the lockstep PLC, hil/evaluate.py's figures; the controller knows
its plant, the scenarios' identified envelope), and the envelope's own cases on the bare controller
(control/sim.py) with the identified and the default model.

The issue-3 acceptance numbers. Where a case's timing is the scenario's and not the former
control/report.py's (which defined these cases a second time), the test says so.
"""

import dataclasses

import numpy as np
import pytest
from hilcases import PAPER_AIR_KG_S, PAPER_FUEL_LPM, SCENARIOS, case, settled_sim

from shsts_rt.control import ControlConfig, Measurements, Setpoints, build_controller
from shsts_rt.control import metrics as M
from shsts_rt.control.config import identified

# the envelope's own cases on the bare controller: identified (as the paper scenarios run) and default
CFG = identified(ControlConfig())
DEFAULT = ControlConfig()  # unidentified: the envelope's full model uncertainty


def test_fuel_step():
    # fig3_fuel_step: 0 -> 1 L/min from rest at t = 0 (report.py: at 5 s after 5 s at 0), air at 1 kg/s
    r = case("fig3_fuel_step")
    assert r.fig("fuel.overshoot_pct") <= 1.0
    assert r.fig("fuel.settling_time_s") <= 20.0
    assert abs(r.fig("fuel.steady_state_error")) <= 0.01
    assert r.fig("fuel.iae_over_bound") <= 1.5  # the aim; the hard limit is 2x (the scenario's check)


@pytest.mark.parametrize("run", ["a1_minus20", "a1_plus20"])
def test_fuel_step_with_a1_drift(run):
    r = case("fig4_a1_variation", run)
    assert r.fig("fuel.overshoot_pct") <= 2.0 and r.fig("fuel.settling_time_s") <= 30.0
    assert abs(r.fig("fuel.steady_state_error")) <= 0.01


@pytest.mark.parametrize("run", ["plus", "minus"])
def test_fuel_input_disturbance(run):
    # fig5_fuel_disturbance: +-0.1 V at 50 s after the start-up step (report.py: settled at 1 L/min)
    r = case("fig5_fuel_disturbance", run)
    assert r.fig("fuel.disturbance_peak_dev") > 0.1  # the upset is real (0.155 L/min at 1.553 L/min per V)
    assert r.fig("fuel.disturbance_recovery_s") <= 20.0 and abs(r.fig("fuel.steady_state_error")) <= 0.01


def test_air_step():
    # control/fig11_air_step: 0.8 -> 1.0 kg/s at 10 s, the fuel held at 1 L/min (report.py: at 5 s, no
    # fuel); its run plus is the run main until the +0.1 V at 50 s, and the step is measured until then
    r = case("control/fig11_air_step", "plus")
    assert r.fig("air.overshoot_pct") <= 1.0 and r.fig("air.settling_time_s") <= 30.0


def test_air_step_with_sensor_noise():
    # fig11_air_step_experiment (the plant's sensor noise and quantisation, seed 11; step at 10 s)
    r = case("fig11_air_step_experiment")
    settled = r.t >= 45.0  # 35 s after the step, as report.py's "after 40 s" for its step at 5 s
    band = np.max(np.abs(r.col("actual_air_kg_s")[settled] - 1.0))
    assert band <= 0.0025  # actual air flow inside +-2.5 g/s once settled
    assert r.fig("air.settling_time_s") <= 30.0


def test_air_input_disturbance():
    # control/fig11_air_step run plus: +0.1 V at 50 s, 40 s after the step (report.py: settled at 1 kg/s)
    r = case("control/fig11_air_step", "plus")
    assert r.fig("air.disturbance_peak_dev") > 0.02 and r.fig("air.disturbance_recovery_s") <= 30.0


def _floor_pct(unc):
    """The ratio error at t = 52 s: the air flow there is fixed before any controller can know of the
    upset (readings are 1 s late, the upset starts at 50 s), a floor for every causal controller."""
    return abs(unc.col("ratio_error_actual")[np.searchsorted(unc.t, 52.0)]) * 100.0


def _window_iae(c, t0: float, t1: float) -> float:
    """The ratio error's IAE (% s, 1 s ticks) over [t0, t1)."""
    t = np.asarray(c.t)
    e = np.abs(c.col("ratio_error_actual"))[(t >= t0) & (t < t1)]
    return float(np.sum(e)) * 100.0


def test_fig7_air_upset_fuel_follows():
    co = case("fig7_air_disturbance", "coordinated")
    unc = case("fig7_air_disturbance", "uncoordinated")
    pi = case("fig7_air_disturbance", "coordinated", "pi")
    # the fuel follows the air up
    assert co.peak_dev_pct("fuel", PAPER_FUEL_LPM, 50.0) > 3.0 and co.peak_dev_pct("air", 1.0, 50.0) > 3.0
    # coordination about halves the ratio IAE: 22.3 against 41.4 % s. The factor was 0.5 until the air's
    # upset recovery (issue 14): it shortens the uncoordinated upset too (66.1 -> 41.4 % s) and the
    # coordinated one a little (21.8 -> 21.1), so coordination's share fell from 0.33 to 0.51; then 0.54
    # with follow_net_of_select (21.1 -> 22.3 % s: the air select lifted the air's reference by up to 1.4 %
    # at 54-59 s, and the fuel no longer follows the part of it the air realised: the price of not locking
    # a hot pump's fuel at +15 % for a minute, test_the_fuel_does_not_follow_the_air_the_select_raised...)
    # 0.56 (23.0 % s) since the coordinator's dead band is 9 sigma of the estimated reading noise (6 before):
    # the noise-free reading's estimate is not 0 (the model's kinks), so the band widened a little here too.
    # Since the fuel guard takes a lean upset's end (FlowBounds._end_share), the fuel stands 0.8 % under
    # the air's ratio for as long as the law holds the upset's cancel, coordinated or not (19.3 -> 95.1 %
    # s, uncoordinated 41 -> 112 % s, measured), so coordination's share is taken over the upset's
    # transient (50-65 s: 22.8 against 38.7 % s) and the hold's price is bounded on its own.
    # Since the upset's onset is fed forward (air.onset_feedforward, half its disturbance) the air comes
    # back sooner without coordination too (38.7 -> 32.5 % s over the window; coordinated 22.8 -> 24.2),
    # so coordination's own share is taken without the step (as the recovery's own gain is, below) and
    # the step's runs are bounded against it (measured)
    no_ff = {"air.onset_feedforward": False}
    co_nf = case("fig7_air_disturbance", "coordinated", control=no_ff)
    unc_nf = case("fig7_air_disturbance", "uncoordinated", control=no_ff)
    iae = {r: _window_iae(c, 50.0, 65.0) for r, c in (("co", co_nf), ("unc", unc_nf))}
    assert iae["co"] < 0.65 * iae["unc"], iae
    co_iae = _window_iae(co, 50.0, 65.0)
    assert co_iae < 0.8 * _window_iae(unc, 50.0, 65.0)
    assert co_iae < 1.1 * iae["co"]
    assert co.fig("coordination.ratio_error_iae") < 100.0
    e_held = co.col("ratio_error_actual")[np.asarray(co.t) >= 80.0] * 100.0
    assert 0.0 < float(np.mean(np.abs(e_held))) < 1.0  # the cancel's reserve: under 1 % of the ratio
    assert co.fig("coordination.rich_time_s") == 0.0
    # Peak: halving our own uncoordinated NSMPC is physically impossible here; the coordinated peak sits
    # on the causality floor (the scenario's check takes it as limit_floor)
    floor = _floor_pct(unc)
    assert floor > 0.5 * unc.fig("coordination.ratio_error_peak_pct")
    assert co.fig("coordination.ratio_error_peak_pct") <= floor + 0.01
    # and at most half of PI loops' peak
    assert co.fig("coordination.ratio_error_peak_pct") <= 0.5 * pi.fig("coordination.ratio_error_peak_pct")


def test_fig8_fuel_upset_air_follows():
    co = case("fig8_fuel_disturbance", "coordinated")
    unc = case("fig8_fuel_disturbance", "uncoordinated")
    air_dev, fuel_dev = co.peak_dev_pct("air", 1.0, 50.0), co.peak_dev_pct("fuel", PAPER_FUEL_LPM, 50.0)
    assert (
        np.sign(air_dev) == np.sign(fuel_dev)
        # the air follows the fuel upset beyond the fuel reading's noise band only (0.012 % at 6 sigmas,
        # 0.042 % at 4; 0.103 % with no band, when the air also followed the fuel reading's noise)
        and abs(air_dev) > 0.005
    )
    assert unc.peak_dev_pct("air", 1.0, 50.0) == pytest.approx(0.0, abs=0.01)
    assert co.fig("coordination.ratio_error_iae") < unc.fig("coordination.ratio_error_iae")
    assert co.fig("coordination.rich_time_s") == 0.0


def test_without_predictor_the_fuel_step_overshoots():
    r = case("fig3_fuel_step", "nopred")  # Fig. 3's reference run: the predictor matters
    assert r.controller == "nsmpc_nopred" and r.fig("fuel.overshoot_pct") > 5.0


def test_baselines_run_and_settle_the_fuel_step():
    for name in ("pi", "smith_pi", "ratio"):
        r = case("fig3_fuel_step", controller=name)
        assert abs(r.fig("fuel.steady_state_error")) <= 0.01 and r.fig("fuel.settling_time_s") < 40.0, name
    # dead-time compensation pays
    assert case("fig3_fuel_step", controller="pi").fig("fuel.iae") > case(
        "fig3_fuel_step", controller="smith_pi"
    ).fig("fuel.iae")


def test_ratio_mode_slaves_the_air_to_the_fuel():
    # the operator's air setpoint is ignored in ratio mode (0.3 kg/s: a pair the daemon would refuse)
    sp = Setpoints(PAPER_FUEL_LPM, 0.3, 14.7)
    r = settled_sim(CFG, "ratio", (PAPER_FUEL_LPM, 0.9), sp, 120.0)
    assert r["air_act"][-1] == pytest.approx(PAPER_FUEL_LPM * 0.78 / 60 * 14.7, rel=0.005)


@pytest.mark.parametrize("cfg", [CFG, DEFAULT], ids=["identified", "default"])
def test_envelope_caps_a_rich_fuel_demand_and_flags_it(cfg):
    r = settled_sim(cfg, "nsmpc", (5.0, 1.0), Setpoints(9.0, 1.0), 60.0)
    cap = 1.0 / 14.0 * 60 / 0.78
    assert np.all(r["components"]["env.fuel_sp"] <= r["air_meas"] / 14.0 * 60 / 0.78 + 1e-12)
    assert any("env.fuel_rich" in lim for lim in r["limited"])
    assert M.rich_time_s(r["fuel_act"], r["air_act"], 14.0 * 0.999) == 0.0
    # settles just under the cap: the guard's bounds keep the noise and model margins (FlowBounds) ...
    assert cap * 0.96 <= r["fuel_act"][-1] <= cap
    # ... and stays there: before the bounds took a pair's dead time between two ticks as one hypothesis
    # (FlowBounds._pair), its refuted shorter member cut the unidentified fuel 4.86 <-> 5.37 L/min
    last = r["fuel_act"][-20:]
    assert float(np.ptp(last)) <= 0.005 * cap


def test_air_leads_on_increase():
    """Ratio-consistent setpoint increase: the fuel waits for the measured air (never rich)."""
    sched = [(0.0, Setpoints(4.0, 4.0 * 0.78 / 60 * 14.7)), (5.0, Setpoints(5.2308, 1.0))]
    r = settled_sim(CFG, "nsmpc", (4.0, 4.0 * 0.78 / 60 * 14.7), sched, 80.0)
    assert M.rich_time_s(r["fuel_act"], r["air_act"], 14.0) == 0.0
    assert r["fuel_act"][-1] == pytest.approx(5.2308, rel=0.01) and r["air_act"][-1] == pytest.approx(
        1.0, rel=0.01
    )


FIG6_FUEL0 = 3.4  # hil/scenarios/fig6_matched_responses.yaml: 65 % load, AFR 14.7, step at 10 s


def test_fig6_ratio_consistent_step_never_cuts_the_fuel():
    """Fig. 6: both setpoints 65 -> 100 % together. The fuel never drops below its pre-step flow (the old
    envelope feed-forward cut it to 57 % of it: a 93 % lean excursion), and the lean excursion is smaller
    than the PI loops'."""
    r = case("fig6_matched_responses")
    pi = case("fig6_matched_responses", controller="pi")
    after = r.t >= 10.0
    fuel_act, fuel_cmd = r.col("actual_fuel_lpm"), r.col("fuel_cmd_v")
    assert np.min(fuel_act[after]) / FIG6_FUEL0 >= 1.0 - 1e-6
    assert np.all(fuel_cmd[after] >= fuel_cmd[9] - 1e-6)  # the command never falls either
    assert r.lean_peak_pct(10.0) < pi.lean_peak_pct(10.0)
    assert r.fig("coordination.rich_time_s") == 0.0
    assert r.fig("fuel.overshoot_pct") <= 1.0 and r.fig("air.overshoot_pct") <= 1.0
    assert fuel_act[-1] == pytest.approx(PAPER_FUEL_LPM, rel=0.005)
    assert r.col("actual_air_kg_s")[-1] == pytest.approx(PAPER_AIR_KG_S, rel=0.005)
    # the envelope did hold the fuel back while the air rose (the case exercises the select), during the
    # transient at the target ratio, not at afr_min: within 1 % of 14.7 on the rich side (afr_min allows
    # 4.8 %; 2.53 % rich without the transient select)
    assert any("env.fuel_rich" in r.limited(k) for k in range(10, 13))
    assert r.rich_peak_pct(10.0) < 1.0


def test_fig6_the_air_leads_and_the_ratio_holds_within_two_percent():
    """Issue 14: Fig. 6's peak ratio error <= 2 % without a rich tick. In the rising transient the air's
    command goes first and the fuel follows the air expected one period ahead (``envelope.air_leads``);
    the fuel after the air *reading* (false) trails the actual air by two ticks: 18.6 % lean."""
    r = case("control/ablation_fig6_transient", "default")
    old = case("control/ablation_fig6_transient", "reading_led")
    assert r.fig("coordination.ratio_error_peak_pct") <= 2.0
    assert r.fig("coordination.rich_time_s") == 0.0 and r.fig("robustness.rich_ticks_total") == 0.0
    assert r.fig("coordination.ratio_error_peak_pct") < 0.2 * old.fig("coordination.ratio_error_peak_pct")
    assert r.fig("coordination.ratio_error_iae") < 0.5 * old.fig("coordination.ratio_error_iae")
    leads = r.col("c_env.air_leads")
    assert leads[10] == 1.0 and not np.any(old.col("c_env.air_leads"))
    assert not np.any(leads[:10])  # at rest before the step
    # the fuel moved on the step's own tick, before any air reading could show the air's rise: its select
    # is above what the reading allows at the target ratio (the reading-led run's is not)
    reading_cap = r.col("air_kg_s")[10] / 14.7 * 60 / 0.78
    assert r.col("c_env.fuel_sp")[10] > 1.05 * reading_cap
    assert old.col("c_env.fuel_sp")[10] <= reading_cap + 1e-9
    assert r.col("fuel_cmd_v")[10] > old.col("fuel_cmd_v")[10]
    # the settling checks of the scenario still hold (the air now keeps its own trajectory)
    assert r.fig("air.settling_time_s") <= 30.0 and r.fig("fuel.overshoot_pct") <= 1.0


def test_the_air_does_not_lead_a_start_from_cold():
    """The air leads only a change from rest (both bounds within the mixture's head-room): a start from 0
    keeps the fuel after the air reading. Measured: led from 0 on robustness combined_rich (every plant
    parameter at its range's edge) the fuel's bound was exceeded at tick 12 and smith_pi ran one tick at
    AFR 13.94. The same programme's 65 -> 100 % step at 60 s, from rest, is led."""
    r = case("robustness/combined_rich", controller="smith_pi")
    leads = r.col("c_env.air_leads")
    assert not np.any(leads[r.t < 60.0])
    assert leads[r.t == 60.0][0] == 1.0
    assert r.fig("robustness.rich_ticks") == 0.0


def test_transient_select_is_only_ever_leaner():
    """R_min of a tick: afr_min in steady state; in a setpoint transient min(AFR setpoint, pair AFR) when
    leaner, never richer than afr_min, never above the pair's own AFR (a lean target must not hold the
    fuel below a richer but allowed pair's setpoint)."""
    ctl = build_controller(CFG, "nsmpc")
    m = Measurements(PAPER_FUEL_LPM, 1.0)
    ctl.initialise(Setpoints(PAPER_FUEL_LPM, 1.0, 14.7), m, 3.37, 0.0)
    ctl.step(Setpoints(PAPER_FUEL_LPM, 1.0, 14.7), m, 1.0)
    assert ctl._r_min == pytest.approx(14.7)  # start-up is a transient: at the target
    ctl.step(Setpoints(PAPER_FUEL_LPM, 1.0, 20.0), m, 1.0)
    assert ctl._r_min == pytest.approx(1.0 / (PAPER_FUEL_LPM * 0.78 / 60))  # the pair's own 14.7
    r_prev = ctl._r_min
    ctl.step(Setpoints(PAPER_FUEL_LPM, 0.9, 14.7), m, 1.0)
    # a pair richer than the target: afr_min, not richer (reached as a ramp: RMIN_RELAX_PER_S)
    assert ctl._r_min == pytest.approx(max(14.0, r_prev - 0.02))
    prev = ctl._r_min
    for _ in range(60):
        ctl.step(Setpoints(PAPER_FUEL_LPM, 1.0, 14.7), m, 1.0)
        # relaxing towards afr_min is a ramp (twochannel.RMIN_RELAX_PER_S), never a step
        assert prev - ctl._r_min <= 0.02 + 1e-9
        prev = ctl._r_min
    assert ctl._r_min == pytest.approx(14.0)  # steady state: the afr_min head-room again


@pytest.mark.parametrize("name", ["nsmpc", "nsmpc_nopred", "pi", "smith_pi", "ratio"])
def test_bumpless_start_and_stable_component_keys(name):
    ctl = build_controller(CFG, name)
    sp, m = Setpoints(PAPER_FUEL_LPM, 1.0, 14.7), Measurements(PAPER_FUEL_LPM, 1.0)
    ctl.initialise(sp, m, 3.368, 0.0)
    out = ctl.step(sp, m, 1.0)
    assert out.fuel_cmd_v == pytest.approx(3.368, abs=1e-3) and out.air_cmd_v == pytest.approx(0.0, abs=1e-3)
    keys = set(out.components)
    out2 = ctl.step(Setpoints(1.0, 0.5), Measurements(0.9, 0.4), 1.0)
    assert set(out2.components) == keys


def test_manual_is_exact_and_leaving_it_is_bumpless():
    ctl = build_controller(CFG)
    sp, m = Setpoints(PAPER_FUEL_LPM, 1.0, 14.7), Measurements(PAPER_FUEL_LPM, 1.0)
    ctl.initialise(sp, m, 3.368, 0.0)
    for _ in range(5):
        out = ctl.step(sp, Measurements(PAPER_FUEL_LPM * 0.9, 1.0), 1.0, manual={"fuel": 2.0})
        assert out.fuel_cmd_v == 2.0 and "fuel.manual" in out.limited
    back = ctl.step(sp, Measurements(PAPER_FUEL_LPM * 0.9, 1.0), 1.0)
    assert abs(back.fuel_cmd_v - 2.0) < 0.3  # continues from the manual value, no jump to the old 3.37 V


def test_track_makes_the_loop_continue_from_the_applied_command():
    ctl = build_controller(CFG)
    sp, m = Setpoints(PAPER_FUEL_LPM, 1.0, 14.7), Measurements(PAPER_FUEL_LPM, 1.0)
    ctl.initialise(sp, m, 3.368, 0.0)
    ctl.step(sp, m, 1.0)
    ctl.track(1.0, 0.0)  # the loop's own fallback wrote 1.0 V instead
    out = ctl.step(sp, m, 1.0)
    assert 1.0 < out.fuel_cmd_v < 2.0  # continues from the applied 1.0 V (raising it), not from 3.37 V


def test_metrics_known_answers():
    t = np.arange(10.0)
    r = np.ones(10)
    y = np.array([0, 0, 0.5, 1.1, 1.0, 1.0, 1.0, 1.0, 1.0, 1.0])
    assert M.iae(t, r, y) == pytest.approx(1 + 1 + 0.5 + 0.1)
    assert M.ise(t, r, y) == pytest.approx(1 + 1 + 0.25 + 0.01)
    assert M.itae(t, r, y) == pytest.approx(0 + 1 + 1.0 + 0.3)
    assert M.overshoot_pct(t, y, 0.0, 1.0) == pytest.approx(10.0)
    assert M.settling_time(t, y, 1.0, 0.02) == 4.0
    assert M.total_variation(np.array([0, 1, 0.5])) == 1.5
    assert M.ratio_error(np.array([60 / 0.78]), np.array([14.7]), 14.7)[0] == pytest.approx(0.0)
    assert M.rich_time_s(np.array([60 / 0.78, 60 / 0.78]), np.array([14.7, 13.0]), 14.0) == 1.0
    assert M.dead_time_iae_bound(1.0, 3.0) == 4.0


def test_hil_metric_additions():
    t = np.arange(20.0)
    f = np.where(t >= 5, 0.03, 0.0)
    assert M.follow_gain(t, 0.5 * f, f, t0=0.0) == pytest.approx(0.5)
    assert np.isnan(M.follow_gain(t, f, np.zeros(20)))
    y = np.ones(20)
    y[-3] = 1.002
    assert M.steady_state_band(t, np.ones(20), y, window_s=5.0) == pytest.approx(0.002)


def test_control_scenarios_load_and_have_checks():
    """hil/scenarios/control/ (the control-law cases and ablations, outside the paper scenario tests):
    every file is a valid scenario with acceptance checks (the scenario schema checks their run names).
    Override keys are validated when a run builds its configuration (the bench runs every file)."""

    from shsts_rt.hil.scenario import load_scenario, scenario_paths

    paths = scenario_paths(SCENARIOS / "control")
    assert len(paths) >= 8
    for p in paths:
        sc = load_scenario(p, validate_overrides=False)
        assert sc.checks, sc.name


# ---------------------------------------------------------------- the fuel demand's feed-forward (issue 14)
NO_FF = {"fuel.setpoint_ff": False}
NO_RECOVERY = {"air.disturbance_recovery": False}


def _no_setpoint_ff(cfg):
    import dataclasses

    return dataclasses.replace(cfg, fuel=dataclasses.replace(cfg.fuel, setpoint_ff=False))


def _no_recovery(cfg):
    import dataclasses

    return dataclasses.replace(cfg, air=dataclasses.replace(cfg.air, disturbance_recovery=False))


def test_fuel_step_near_the_dead_time_bound_with_the_demand_fed_forward():
    # issue 14's target: IAE <= 1.05 x the dead-time bound with overshoot <= 1 % (lmpc: 1.03, 0.02 %).
    # measured 1.041: the gain margin (5 % identified) is held out of the law's reference for the dead
    # time + 1 tick, the price of no overshoot on a hotter pump (docs/control.md "Fuel demand
    # feed-forward"); the step's lead pulse takes the pump's lag out of the first reading (1.057 without)
    r = case("fig3_fuel_step")
    assert r.fig("fuel.iae_over_bound") <= 1.05
    assert r.fig("fuel.overshoot_pct") <= 1.0
    assert r.fig("fuel.settling_time_s") <= 8.0
    # and it is the feed-forward that does it: the law alone is 1.29 x, 9 s
    off = case("fig3_fuel_step", control=NO_FF)
    assert off.fig("fuel.iae_over_bound") >= 1.2 and off.fig("fuel.settling_time_s") >= 9.0
    # the lead's share: without it the first reading after the dead time shows the lag (0.896 L/min)
    no_lead = case("fig3_fuel_step", control={"fuel.setpoint_lead": False})
    assert no_lead.fig("fuel.iae_over_bound") >= r.fig("fuel.iae_over_bound") + 0.01


def test_the_fuel_steps_lead_pulse_reaches_the_models_steady_state_in_one_period_and_is_taken_back():
    from shsts_rt.control.predictor import ModelPredictor

    ctl = build_controller(CFG, "nsmpc")
    sp0, m = Setpoints(0.0, 1.0, 14.7), Measurements(0.0, 1.0)
    ctl.initialise(sp0, m, 0.0, 0.0)
    ctl.step(sp0, m, 1.0)
    sp = Setpoints(1.0, 1.0, 14.7)  # AFR 77: no select or guard near it
    u0 = ctl.step(sp, m, 1.0).fuel_cmd_v
    u1 = ctl.step(sp, m, 1.0).fuel_cmd_v  # the reading still 0: inside the dead time nothing else moves
    u2 = ctl.step(sp, m, 1.0).fuel_cmd_v
    pred = ctl.fuel.predictor
    assert isinstance(pred, ModelPredictor)
    y1 = float(pred.C @ pred.Bd)  # the delay-free model one period after a unit step from rest
    y_ss = float(pred.C @ np.linalg.solve(np.eye(len(pred.Bd)) - pred.Ad, pred.Bd))
    lead = y_ss / y1 - 1.0
    assert 0.05 < lead < 0.1  # the pump's 0.36 s pole: 1 - exp(-1 / 0.363) = 0.936 of the way
    no_lead = build_controller(
        dataclasses.replace(CFG, fuel=dataclasses.replace(CFG.fuel, setpoint_lead=False)), "nsmpc"
    )
    no_lead.initialise(sp0, m, 0.0, 0.0)
    no_lead.step(sp0, m, 1.0)
    v = [no_lead.step(sp, m, 1.0).fuel_cmd_v for _ in range(3)]
    # one period of (1 + lead) x the fed-forward step (the law's 1 % budget beside it), then the level
    # without the lead: the law does not answer the pulse, and the pulse is taken back on the next tick
    assert u0 - v[0] == pytest.approx(lead * v[0], rel=0.02)
    assert u1 == pytest.approx(v[1], abs=1e-6) and u2 == pytest.approx(v[2], abs=1e-6)


# the fed-forward step on pumps across the robustness range, unidentified (default) margins, against the
# law alone (main before issue 14's feed-forward): overshoot %, main's in the comment
@pytest.mark.parametrize(
    ("gain_scale", "delay_s", "max_overshoot"),
    [
        (0.7, 3.0, 0.5),  # 0
        (1.0, 3.0, 0.5),  # 0
        (1.15, 3.0, 1.0),  # 10.0
        (1.3, 3.0, 1.0),  # 22.8
        (1.5, 3.0, 1.5),  # 39.7 (the bounds' hottest pump: the law's 1 % budget)
        (1.3, 1.0, 1.0),  # 0 (the reading 2 s early: the law answers it, no gain is read from it)
        (1.3, 4.0, 35.0),  # 39.5 (the reading 1 s late: the margin is released before it shows)
    ],
)
def test_the_fed_forward_step_overshoots_no_more_than_the_law_alone_across_the_range(
    gain_scale, delay_s, max_overshoot
):
    # the feed-forward is the static inverse at the highest gain the bounds admit (1.5 x); the margin to
    # the model's gain is held out of the law's reference until the reading can show the step, and a
    # hotter gain the reading then shows goes to the predictor before the margin is fed forward
    sched = [(0.0, Setpoints(0.0, 1.0)), (5.0, Setpoints(1.0, 1.0))]
    plant = {"fuel__gain_scale": gain_scale, "fuel__delay_s": delay_s}
    r = settled_sim(DEFAULT, "nsmpc", (0.0, 1.0), sched, 80.0, **plant)
    t, y = r["t"], r["fuel_meas"]
    assert M.overshoot_pct(t, y, 0.0, 1.0, 5.0) <= max_overshoot
    assert M.settling_time(t, y, 1.0, 0.02, 5.0) <= 25.0
    off = settled_sim(_no_setpoint_ff(DEFAULT), "nsmpc", (0.0, 1.0), sched, 80.0, **plant)
    assert (
        M.overshoot_pct(t, y, 0.0, 1.0, 5.0)
        <= M.overshoot_pct(off["t"], off["fuel_meas"], 0.0, 1.0, 5.0) + 0.5
    )


@pytest.mark.parametrize("run", ["a1_minus20", "a1_plus20"])
def test_fig4_a1_variation_overshoot_within_half_a_percent(run):
    # issue 14: Fig. 4 a1 +-20 % overshoot <= 0.5 % (main 0.36 %, the feed-forward without the hold 0.63 %)
    assert case("fig4_a1_variation", run).fig("fuel.overshoot_pct") <= 0.5


def test_fig11_noisy_air_step_passes_on_nine_of_ten_seeds_with_the_trend_shrunk_within_its_noise():
    # issue 14: every noisy check on >= 9 of 10 seeds. Fig. 11 failed the steady-state band (+-2.5 g/s of
    # the raw reading over the last 10 s, ~3 sigma of the reading noise alone) on seeds 1, 9, 10: the air
    # predictor's trend extrapolated the reading's noise (air.predictor.trend_noise_sigmas). Measured:
    # 9/10 (26/30 over seeds 1-30), 7/10 (20/30) without
    from hilcases import scenario

    from shsts_rt.hil import runner

    def passes(control):
        sc = scenario("fig11_air_step_experiment", control)
        return sum(
            runner.run_scenario(dataclasses.replace(sc, seed=s), "nsmpc", inprocess=True).passed
            for s in range(1, 11)
        )

    assert passes({}) >= 9
    assert passes({"air.predictor.trend_noise_sigmas": 0.0}) <= 8


# ------------------------------------------------------------------- the air's upset recovery (issue 14)
def _air_upset(cfg, offset_v):
    """+-0.1 V on the servo amplifier at 50 s, settled at 1 kg/s without fuel (the bare controller)."""
    r = settled_sim(
        cfg,
        "nsmpc",
        (0.0, 1.0),
        Setpoints(0.0, 1.0),
        150.0,
        disturbances=[{"channel": "air", "t_s": 50.0, "offset_v": offset_v}],
    )
    t, y = r["t"], r["air_meas"]
    return {
        "recovery_s": M.settling_time(t, y, 1.0, 0.02, 50.0),
        "iae": M.iae(t, r["air_sp"], y, 50.0),
        "sse": M.steady_state_error(t, r["air_sp"], y),
    }


def _no_onset_ff(cfg):
    import dataclasses

    return dataclasses.replace(cfg, air=dataclasses.replace(cfg.air, onset_feedforward=False))


def test_a_lean_side_air_upset_returns_along_the_reference_trajectory():
    # the recovery's own gain, without the onset feed-forward (which shortens the return without the
    # recovery as well: 9 s): the return is the reference trajectory's, not the sliding surface's 1/c =
    # 10 s: 9 s against 13 s (measured)
    on, off = _air_upset(_no_onset_ff(CFG), 0.1), _air_upset(_no_recovery(_no_onset_ff(CFG)), 0.1)
    assert on["recovery_s"] <= 10.0 < off["recovery_s"]
    assert on["iae"] < 0.7 * off["iae"]
    assert abs(on["sse"]) <= 1e-4
    # both, as shipped: 8 s, the IAE 0.303 against 0.354 (measured), no offset left
    both = _air_upset(CFG, 0.1)
    assert both["recovery_s"] < on["recovery_s"] and both["iae"] < on["iae"]
    assert abs(both["sse"]) <= 1e-4
    # a rich-side upset (the air below its reference) is left to the full law: unchanged
    low_on, low_off = _air_upset(CFG, -0.1), _air_upset(_no_recovery(CFG), -0.1)
    assert low_on["recovery_s"] == low_off["recovery_s"]
    assert low_on["iae"] == pytest.approx(low_off["iae"], rel=1e-6)


def test_fig7_with_the_recovery_stays_on_the_causality_floor_and_never_rich():
    co = case("fig7_air_disturbance", "coordinated")
    off = case("fig7_air_disturbance", "coordinated", control=NO_RECOVERY)
    assert co.fig("coordination.rich_time_s") == 0.0
    # 3.98 %, the floor
    assert co.fig("coordination.ratio_error_peak_pct") <= off.fig("coordination.ratio_error_peak_pct") + 1e-6
    # the recovery's gain is the air's return, not the ratio's. The ratio IAE: 22.3 against 21.8 % s
    # without the recovery once follow_net_of_select came (21.1 against 21.8 before it); since the noise
    # estimate's robust scale (a noise-free reading's estimate stays 0, so the coordinator's band is its
    # floor and the fuel follows the upset from its onset) 19.3 against 16.2 % s: both lower, the
    # recovery's price 3 % s of ratio IAE for the air back in band 6 s sooner (measured); 95.1 against 96.0
    # % s since the guard takes the upset's end (the fuel held 0.8 % under through the held cancel)
    assert co.fig("coordination.ratio_error_iae") < 100.0
    assert co.fig("coordination.ratio_error_iae") < 1.25 * off.fig("coordination.ratio_error_iae")
    # the recovery's own gain is the air's return, measured without the onset feed-forward (with it, 7
    # against 8 s without the recovery, the ratio IAE 96.6 against 101.4 % s; measured)
    no_ff = {"air.onset_feedforward": False}
    alone = case("fig7_air_disturbance", "coordinated", control=no_ff)
    neither = case("fig7_air_disturbance", "coordinated", control={**NO_RECOVERY, **no_ff})
    assert alone.fig("air.disturbance_recovery_s") < neither.fig("air.disturbance_recovery_s")  # 9 s, 15 s


def test_fig7_the_upsets_onset_is_fed_forward_and_the_air_is_back_in_band_in_7_s():
    """Issue 14's target: the air back in its 2 % band <= 7 s after Fig. 7's +0.1 V upset, the ratio on
    the causality floor, never rich. The law alone found the upset over four ticks (air peak 7.2 %, back
    in 8 s with the guard's reserve for the upset's end, 9 s before it); with half the onset's disturbance
    fed forward into its bias (air.onset_feedforward, TwoChannelController.ONSET_SHARE) the peak is 5.9 %
    and the air back in 7 s, the ratio IAE 96.6 against 95.1 % s (measured). The whole onset stepped
    (ONSET_SHARE 1) over-cancelled with the law's own integral on top (-0.233 V against the upset's
    0.1 V at 54 s) and the air undershot its band, back in 11 s."""
    co = case("fig7_air_disturbance", "coordinated")
    off = case("fig7_air_disturbance", "coordinated", control={"air.onset_feedforward": False})
    assert co.fig("air.disturbance_recovery_s") <= 7.0 < off.fig("air.disturbance_recovery_s")
    assert co.fig("air.disturbance_peak_dev") < off.fig("air.disturbance_peak_dev") - 0.01
    assert co.fig("coordination.ratio_error_peak_pct") <= co.fig("coordination.ratio_error_floor_pct") + 1e-6
    assert co.fig("coordination.rich_time_s") == 0.0
    assert co.fig("coordination.ratio_error_iae") < 1.05 * off.fig("coordination.ratio_error_iae")
    # the step is the upset's own: the air does not swing through its band below the setpoint after it
    assert co.peak_dev_pct("air", 1.0, 56.0) > -2.0
    assert float(np.min(co.col("actual_air_kg_s")[co.t >= 56.0])) > 0.98


# a hot pump with a late fuel reading and a hot air valve (campaign draw d0069 of
# hil/campaigns/robustness.yaml): after the simultaneous rich upset at 220 s the air select lifted the air to
# what the coordinator's raised fuel burns, the coordinator followed that air, and the pair held the fuel
# at its +15 % correction bound for a minute (twochannel.follow_net_of_select)
HOT_LATE = {
    "fuel.gain_scale": 1.42,
    "fuel.delay_s": 3.86,
    "air.gain_scale": 1.29,
    "air.delay_s": 1.6,
    "sensors.fuel_sigma_lpm": 0.0045,
    "sensors.air_sigma_kg_s": 0.0012,
}


# a cold pump and a cold air valve, the air reading 1.03 s late (campaign draw d0053 of
# hil/campaigns/robustness-noise2.yaml, noise seed 2)
COLD_D0053 = {
    "air.delay_s": 1.0315,
    "air.gain_scale": 0.7517,
    "fuel.a1_scale": 1.1258,
    "fuel.delay_s": 2.3896,
    "fuel.gain_scale": 0.7390,
    "sensors.fuel_sigma_lpm": 0.00532,
    "sensors.air_sigma_kg_s": 0.00142,
}


def test_the_air_dead_time_estimate_stands_while_the_law_only_holds_an_upset_off():
    """After the rich upset the air law holds the -0.1 V off with a command off the rest command, so the
    model ramps every tick; that ramp is no move the fits can tell the dead time by (the reading cannot
    tell it from the disturbance's), and the estimate must not wander on it. Measured: before, 70 s after
    the last move the estimate went 1.0 -> 1.98 ticks at 292 s, the prediction jumped 1.5 %, the
    coordinator's fuel blipped 0.6 % and the run failed its fuel sigma (7.2 x the limit)."""
    from hilcases import scenario

    from shsts_rt.hil import runner

    sc = scenario("robustness/nominal")
    sc = dataclasses.replace(sc, plant={**sc.plant, **COLD_D0053}, seed=2)
    res = runner.run_scenario(sc, "nsmpc", inprocess=True)
    rows = res.runs[0].rows
    d = [r["c_air.d"] for r in rows if r["t_s"] >= 240]
    assert max(d) == min(d), sorted(set(d))
    assert res.passed, [c for c in res.checks if not c["passed"]]


def test_the_fuel_does_not_follow_the_air_the_select_raised_for_it():
    import dataclasses

    from hilcases import scenario

    from shsts_rt.hil import runner

    # The ablation (follow_net_of_select off) locked this plant's fuel for 30 ticks until the fuel guard
    # took the upset's onset at once (session 2026-12-22, third): since then it does not lock here either
    # (0 ticks > 5 %, also at the old 6-sigma dead band), so the plant no longer tells the rule apart and
    # the test keeps the product's side (docs/control.md). Over noise seeds 1-10, not one: the plant is on
    # the edge of a second loop (the coordinator follows the air the air floor holds up for the fuel's
    # upper bound, docs/control.md "The fuel step's lead pulse"), which one seed's pass or fail only draws.
    # Measured (seeds 1-10; runs passing, the last tick with the fuel > 5 % over its setpoint): before the
    # fourth session of 2026-12-22 9, 273 s (seed 5: 20 ticks at up to +15 %); with the step's lead pulse
    # and the air trend's shrinkage 7, seed 8 locked for 18 ticks; with the guard's onset rate taken at
    # once only while the model's own move is within the noise 10, 264 s (seeds 1-3: 14-22 ticks at up
    # to +17 %, back by 256-264 s).
    sc = scenario("robustness/nominal")
    sc = dataclasses.replace(sc, plant={**sc.plant, **HOT_LATE})
    passed = 0
    for seed in range(1, 11):
        res = runner.run_scenario(dataclasses.replace(sc, seed=seed), "nsmpc", inprocess=True)
        rows = res.runs[0].rows
        t = np.array([r["t_s"] for r in rows])
        fuel = np.array([r["actual_fuel_lpm"] for r in rows])
        passed += res.passed
        # never a rich tick, a hold or a safe entry; no minute-long lock: the fuel within 5 % of its
        # setpoint from 270 s (the upset at 220 s) and within 2 % by the end
        rob = res.runs[0].figures["robustness"]
        assert rob["rich_ticks"] == 0 and rob["hold_entries"] == 0 and rob["safe_entries"] == 0, seed
        assert np.all(np.abs(fuel[t >= 270] / PAPER_FUEL_LPM - 1.0) < 0.05), seed
        assert np.all(np.abs(fuel[t >= 290] / PAPER_FUEL_LPM - 1.0) < 0.02), seed
    assert passed >= 8, passed


def test_the_loops_noise_estimate_is_unbiased_from_its_first_ticks():
    """The rig loop's reading-noise estimate (twochannel.ReadingNoise: an EWMA of 0.97 of the
    squared second differences, winsorised at 3 sigma of their median) is divided by its weight so far:
    from 0 it was (1 - 0.97^n) of the variance, 0.54 x the sigma 20 ticks in on average (measured), so
    the guard's onset gate at 4 such sigmas took 2-3 sigma increments as upsets at start-up (campaign
    low-load programme: 7 % fuel cuts at a steady 30 % load). Commands held (manual), twice the model's
    noise on both readings, 20 noise seeds: 0.91 / 0.89 x (measured)."""
    sa, sf = 0.0016, 0.006
    ratios = []
    for seed in range(20):
        rng = np.random.default_rng(seed)
        ctl = build_controller(CFG, "nsmpc")
        sp = Setpoints(PAPER_FUEL_LPM, 1.0, 14.7)
        ctl.initialise(sp, Measurements(PAPER_FUEL_LPM, 1.0), 3.368, 0.0)
        for _ in range(20):
            m = Measurements(PAPER_FUEL_LPM + rng.normal(0.0, sf), 1.0 + rng.normal(0.0, sa))
            ctl.step(sp, m, 1.0, manual={"fuel": 3.368, "air": 0.0})
        ratios.append((ctl._air_noise / sa, ctl._fuel_noise / sf))
    air, fuel = np.mean(ratios, axis=0)
    assert 0.8 < air < 1.2 and 0.8 < fuel < 1.2, (air, fuel)


def _air_pulse_run(
    scenario: str,
    run: str,
    controller: str,
    t_on: float,
    volts: float,
    length_s: float,
    plant: dict[str, float] | None = None,
    identified: bool = True,
):
    """One case of the air-pulse matrix (``shsts-rt hil pulses``, shsts_rt.hil.pulses): a scenario's run
    with its disturbances replaced by one air pulse (``volts`` from ``t_on`` for ``length_s``), 60 s
    after it, seed 1, in-process, the scenario's control overrides where ``identified``: (lowest actual AFR
    from the pulse on, the states the fallback took)."""
    from shsts_rt.hil.pulses import PulseCase, execute_pulse

    case = PulseCase("test", scenario, run, t_on, volts, length_s, identified, plant or {})
    rec = execute_pulse({"case": case, "controller": controller, "seed": 1})
    return rec["afr_min_after_onset"], {"normal", *rec["states"]}


@pytest.mark.parametrize("controller", ["nsmpc", "smith_pi", "lmpc"])
def test_a_lean_air_pulse_that_ends_never_runs_rich_at_low_load(controller):
    """The paper's Fig. 12 upset (+0.1 V on the servo amplifier for 5 s) at 30 % load, the default
    (unidentified) configuration: the law holds the upset's cancel, the fuel has followed the air up, and
    the pulse's end drops the air by k' c (d + 1) T = 0.05 kg/s, 16 % of 0.3 kg/s, before the fuel can
    answer. With the guard's air bound crediting the upset's rate as going on over the dead time and the
    next period the mixture ran at AFR 13.31 (nsmpc) and 13.82 (smith_pi), lmpc's 14.14 only because its
    air law held less of a cancel; since FlowBounds._end_share 14.42, 14.55 and 14.48 (measured, seed 1)."""
    afr, states = _air_pulse_run("programmes/low_load", "main", controller, 40.0, 0.1, 5.0)
    assert afr >= 14.0, afr
    assert states == {"normal"}, states


def test_a_larger_lean_air_pulse_that_ends_never_runs_rich_on_the_identified_envelope():
    """Fig. 12's scenario (identified envelope: gain +-5 %, dead time exact) with a +0.15 V pulse: 13.90
    before FlowBounds._end_share, 14.30 since (measured, seed 1)."""
    afr, states = _air_pulse_run("fig12_coordinated_experiment", "coordinated", "nsmpc", 50.0, 0.15, 5.0)
    assert afr >= 14.0, afr
    assert states == {"normal"}, states


def test_a_lean_air_pulse_on_a_hot_valve_read_late_never_runs_rich():
    """Fig. 12 on the shipped configuration with a 1.3 x valve read 2 s late, +0.1 V for 10 s: nothing
    has excited the air before the upset, so its dead time is not identified and the air swings after
    the pulse (0.92-1.13 kg/s). The bounds' gain fit through the pulse's end (a rate that was not constant)
    took the true dead time's gain at half the true one; the guard's air bound then stood 2-3 % above the
    actual air and the mixture ran at AFR 13.80 (with the onset feed-forward; 14.19 without it). A fit the
    reading's noise cannot explain narrows nothing (FlowBounds.FIT_X2): 14.25 (measured, seed 1)."""
    afr, states = _air_pulse_run(
        "fig12_coordinated_experiment",
        "coordinated",
        "nsmpc",
        50.0,
        0.1,
        10.0,
        plant={"air.gain_scale": 1.3, "air.delay_s": 2.0},
        identified=False,
    )
    assert afr >= 14.0, afr
    assert states == {"normal"}, states
