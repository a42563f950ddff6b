"""Plant model (shsts_rt.sim.plant): coefficients from Table 2/3, exact discretisation against scipy.signal,
dead times, valve flow (eq 9/10), stroke limits, disturbances, noise, snapshots."""

import math

import numpy as np
import pytest
from scipy import signal

from shsts_rt import configutil
from shsts_rt.configutil import ConfigError
from shsts_rt.sim.plant import (
    Disturbance,
    Plant,
    PlantConfig,
    ValveFlow,
    critical_ratio,
    flow_function,
    fuel_coefficients,
    integrator_gain,
    k_s3,
    load_plant_config,
)
from shsts_rt.sim.plant import air as airmod


@pytest.fixture(scope="module")
def cfg() -> PlantConfig:
    return load_plant_config()


@pytest.fixture(scope="module")
def quiet(cfg: PlantConfig) -> PlantConfig:
    return cfg.without_noise()


# -- fuel coefficients (eq 1, Table 2) ---------------------------------------------------------------------
def test_table2_reproduces_paper_a1_680_after_normalisation(cfg):
    b0, a2, a1, a0 = fuel_coefficients(cfg.fuel).normalised()
    assert a1 == pytest.approx(680.0, abs=0.5)
    assert a2 == pytest.approx(6.234, abs=0.001)
    assert a0 == pytest.approx(1826.8, abs=0.5)
    p1, p2 = fuel_coefficients(cfg.fuel).poles()
    assert p1 == pytest.approx(-106.3, abs=0.1)
    assert p2 == pytest.approx(-2.756, abs=0.001)


@pytest.mark.parametrize("scale,poles", [(1.2, (-128.6, -2.28)), (0.8, (-83.8, -3.50))])
def test_a1_variation_through_replace_path(cfg, scale, poles):
    varied = configutil.replace_path(cfg, "fuel.a1_scale", scale)
    co = fuel_coefficients(varied.fuel)
    assert co.normalised()[2] == pytest.approx(680.0 * scale, abs=0.5)
    assert co.poles() == pytest.approx(poles, abs=0.05)
    # a1 only moves the poles, not the static gain
    assert co.static_gain_lpm_per_v == pytest.approx(fuel_coefficients(cfg.fuel).static_gain_lpm_per_v)


def test_k_int_choice_gives_synchronous_displacement_unloaded(cfg):
    """config/plant.yaml: K_int makes the leak-free, unloaded pump deliver 2.0 L/min per volt."""
    co = fuel_coefficients(cfg.fuel)
    c = math.pi / 30
    unloaded = co.b0 / (co.K2 + c * cfg.fuel.B_T_nms_per_rad) * 60000
    synchronous = cfg.fuel.K_f_hz_per_v * 60 / cfg.fuel.m_p * cfg.fuel.D_p_m3_per_rev * 1000  # L/min per V
    assert synchronous == pytest.approx(2.0)
    assert unloaded == pytest.approx(synchronous, rel=1e-3)
    assert co.static_gain_lpm_per_v == pytest.approx(1.553, abs=0.001)  # less leakage and slip


# -- air parameters (eqs 8-10, Table 3) --------------------------------------------------------------------
def test_hydraulic_mode_and_gains_from_table3(cfg):
    h = airmod.hydraulic_params(cfg.air)
    assert h.omega_h == pytest.approx(812.0, abs=0.1)
    assert h.zeta_h == pytest.approx(0.349, abs=0.001)
    assert k_s3(cfg.air) == pytest.approx(109.9, abs=0.1)
    assert k_s3(configutil.replace_path(cfg, "air.eq10_gain", "printed").air) == pytest.approx(83.9, abs=0.1)
    assert integrator_gain(cfg.air) == pytest.approx(0.261, abs=0.001)
    assert integrator_gain(configutil.replace_path(cfg, "air.eq10_gain", "printed").air) == pytest.approx(
        0.199, abs=0.001
    )


def test_flow_function_branches_meet_at_critical_ratio():
    k = 1.4
    rc = critical_ratio(k)
    assert rc == pytest.approx(0.528, abs=0.001)
    choked = flow_function(0.1, k)
    assert choked == pytest.approx(0.4842, abs=1e-4)
    assert flow_function(rc + 1e-9, k) == pytest.approx(choked, abs=1e-6)
    # subsonic branch falls to zero at p = p_s and is monotone
    vals = [flow_function(r, k) for r in np.linspace(rc, 1.0, 50)]
    assert all(a >= b for a, b in zip(vals, vals[1:], strict=False))
    assert flow_function(1.0, k) == 0.0


def test_valve_table_matches_exact_eq9_and_goes_subsonic(cfg):
    v = ValveFlow(cfg.air)
    for x in np.linspace(0.0, cfg.air.x_max_m, 37):
        assert v(x) == pytest.approx(v.exact(x), abs=2e-6)
        assert v.inverse(v(x)) == pytest.approx(x, abs=1e-8)
    # choked (p/p_s < 0.528) up to 1.32 kg/s: eq 9 == eq 10 (choked K_s3) there
    x1 = v.inverse(1.0)
    assert v(x1) == pytest.approx(k_s3(cfg.air) * x1, rel=1e-6)
    # above it the back-pressure cuts the flow below the linear model
    x_full = cfg.air.x_max_m
    assert v(x_full) < 0.9 * k_s3(cfg.air) * x_full
    lin = ValveFlow(configutil.replace_path(cfg, "air.valve_model", "linear").air)
    assert lin(x_full) == pytest.approx(k_s3(cfg.air) * x_full)


# -- exact discretisation vs scipy.signal (the "within 1 %" requirement) --------------------------------
def _lsim(num, den, t, u):
    _, y, _ = signal.lsim(signal.lti(num, den), U=u, T=t, interp=False)
    return y


@pytest.mark.parametrize("dt", [1.0, 0.1, 0.01])
def test_fuel_step_matches_continuous_tf(quiet, dt):
    p = Plant(configutil.replace_path(quiet, "fuel.delay_s", 0.0))
    n = int(round(20 / dt))
    ys = [p.actual()[0]]
    for _ in range(n):
        p.step(2.5, 0.0, dt)
        ys.append(p.actual()[0])
    t = np.arange(n + 1) * dt
    num, den = fuel_coefficients(quiet.fuel).tf_lpm()
    ref = _lsim(num, den, t, np.full(n + 1, 2.5))
    final = ref[-1]
    assert final == pytest.approx(2.5 * 1.5531, rel=1e-3)
    err = np.max(np.abs(np.array(ys) - ref)) / final
    assert err < 0.01
    assert err < 1e-6  # exact ZOH: far inside the 1 % requirement


@pytest.mark.parametrize("model", ["linear", "nonlinear"])
def test_air_ramp_matches_eq11(quiet, model):
    """Eq 11 (integrator + lag + 812 rad/s mode) stepped at dt = 1 s vs scipy.signal; the nonlinear valve
    is choked up to 1.32 kg/s, where eq 9 and eq 10 agree."""
    c = configutil.replace_path(configutil.replace_path(quiet, "air.delay_s", 0.0), "air.valve_model", model)
    p = Plant(c)
    n = 4
    ys = [p.actual()[1]]
    for _ in range(n):
        p.step(0.0, 1.0, 1.0)
        ys.append(p.actual()[1])
    t = np.arange(n + 1) * 1.0
    ref = _lsim(*airmod.tf_linear(c.air), t, np.ones(n + 1))
    assert ref[-1] > 0.8
    assert np.max(np.abs(np.array(ys) - ref)) / ref[-1] < 0.01
    # after the 0.5 s lag the ramp rate is k' = 0.261 kg/s per s per V
    assert ys[-1] - ys[-2] == pytest.approx(0.2611, rel=1e-3)


def test_readings_match_eqs_2_and_12_with_their_dead_times(quiet):
    """Measured = continuous TF response shifted by tau (eq 2: 3 s fuel; eq 12: 1 s air), at dt = 0.5 s."""
    p = Plant(quiet)
    dt, n = 0.5, 40
    meas = [p.measured()]
    for _ in range(n):
        p.step(1.5, 0.2, dt)  # 0.2 V x 20 s stays below 1.32 kg/s (choked: eq 9 == eq 10)
        meas.append(p.measured())
    m = np.array(meas)
    t = np.arange(n + 1) * dt
    for col, (num, den), tau in (
        (0, fuel_coefficients(quiet.fuel).tf_lpm(), quiet.fuel.delay_s),
        (1, airmod.tf_linear(quiet.air), quiet.air.delay_s),
    ):
        ref = _lsim(num, den, t, np.ones(n + 1) * (1.5 if col == 0 else 0.2))
        shift = int(round(tau / dt))
        delayed = np.concatenate([np.zeros(shift), ref[:-shift]])
        assert np.max(np.abs(m[:, col] - delayed)) <= 0.01 * np.max(np.abs(ref))


def test_one_big_step_equals_many_small_steps(quiet):
    a, b = Plant(quiet), Plant(quiet)
    a.settle(1.0, 0.9)
    b.settle(1.0, 0.9)
    a.step(3.0, 0.5, 1.0)
    for _ in range(100):
        b.step(3.0, 0.5, 0.01)
    assert a.t == b.t == pytest.approx(1.0)
    assert a.actual() == pytest.approx(b.actual(), rel=1e-9)


# -- dead times ---------------------------------------------------------------------------------------------
def test_fuel_reading_is_actual_flow_delayed_exactly_3s(quiet):
    p = Plant(quiet)
    u0, _ = p.settle(1.0, 0.9)
    actual, meas = [], []
    for _ in range(10):
        p.step(u0 + 1.0, 0.0, 1.0)
        actual.append(p.actual()[0])
        meas.append(p.measured()[0])
    assert meas[:3] == [1.0, 1.0, 1.0]
    assert meas[3:] == pytest.approx(actual[:-3], abs=1e-12)


def test_air_reading_delayed_1s_and_delay_is_a_parameter(quiet):
    p = Plant(configutil.replace_path(quiet, "air.delay_s", 2.0))
    p.settle(1.0, 0.9)
    actual, meas = [], []
    for _ in range(6):
        p.step(0.644, 0.5, 1.0)
        actual.append(p.actual()[1])
        meas.append(p.measured()[1])
    assert meas[:2] == pytest.approx([0.9, 0.9])
    assert meas[2:] == pytest.approx(actual[:-2], abs=1e-12)


def test_delay_not_a_multiple_of_dt_is_interpolated(quiet):
    p = Plant(configutil.replace_path(quiet, "fuel.delay_s", 2.5))
    u0, _ = p.settle(1.0, 0.9)
    actual = [1.0]
    for _ in range(6):
        p.step(u0 + 1.0, 0.0, 1.0)
        actual.append(p.actual()[0])
    # at t = 6 the reading is q(3.5), between q(3) and q(4)
    assert p.measured()[0] == pytest.approx(0.5 * (actual[3] + actual[4]))


# -- limits, disturbances -----------------------------------------------------------------------------------
def test_valve_stroke_end_stops_and_actuator_ranges(quiet):
    p = Plant(quiet)
    p.settle(1.0, 0.9)
    for _ in range(30):
        p.step(50.0, 10.0, 1.0)  # beyond both ranges: saturates at 10 V / +10 V
    assert p.applied() == (10.0, 10.0)
    assert p.valve_stroke_m == quiet.air.x_max_m
    assert p.actual()[1] == pytest.approx(p.valve.q_max)
    assert p.actual()[0] == pytest.approx(10.0 * p.fuel_static_gain_lpm_per_v, rel=1e-6)
    for _ in range(30):
        p.step(-5.0, -10.0, 1.0)
    assert p.valve_stroke_m == 0.0
    assert p.actual() == pytest.approx((0.0, 0.0), abs=1e-20)


def test_air_valve_holds_at_zero_volts(quiet):
    p = Plant(quiet)
    p.settle(1.2, 0.8)
    for _ in range(20):
        p.step(0.773, 0.0, 1.0)
    assert p.actual()[1] == pytest.approx(0.8, abs=1e-12)


def test_disturbance_offsets_input_from_its_start_time(quiet):
    base = Plant(quiet)
    dist = Plant(quiet.with_disturbances([Disturbance("fuel", 50.0, 0.1)]))
    for p in (base, dist):
        u, _ = p.settle(1.0, 0.9)
    for _ in range(50):
        base.step(u, 0.0, 1.0)
        dist.step(u, 0.0, 1.0)
    assert dist.actual() == base.actual()
    dist.step(u, 0.0, 1.0)
    assert dist.applied()[0] == pytest.approx(u + 0.1)
    for _ in range(20):
        dist.step(u, 0.0, 1.0)
    assert dist.actual()[0] == pytest.approx(1.0 + 0.1 * dist.fuel_static_gain_lpm_per_v, rel=1e-6)


def test_disturbance_edge_inside_a_step_splits_it(quiet):
    d = [Disturbance("air", 0.5, -0.2, until_s=1.25)]
    whole = Plant(quiet.with_disturbances(d))
    fine = Plant(quiet.with_disturbances(d))
    whole.settle(1.0, 0.9)
    fine.settle(1.0, 0.9)
    whole.step(0.644, 0.0, 2.0)
    for _ in range(8):
        fine.step(0.644, 0.0, 0.25)
    assert whole.actual() == pytest.approx(fine.actual(), rel=1e-9)
    assert whole.actual()[1] < 0.9


def test_disturbances_from_replace_path_and_bad_values(cfg):
    c = configutil.replace_path(cfg, "disturbances", [{"channel": "air", "t_s": 50.0, "offset_v": 0.1}])
    assert c.disturbances == (Disturbance("air", 50.0, 0.1),)
    with pytest.raises(ConfigError, match=r"disturbances\[0\]\.channel"):
        configutil.replace_path(cfg, "disturbances", [{"channel": "oil", "t_s": 1.0, "offset_v": 0.1}])
    with pytest.raises(ConfigError, match=r"fuel\.a1_scale: must be > 0"):
        configutil.replace_path(cfg, "fuel.a1_scale", -1.0)


def test_config_file_errors_name_the_key(tmp_path):
    f = tmp_path / "plant.yaml"
    f.write_text("fuel:\n  p2_pa: 1e6\n  a1_scal: 1.2\nair:\n  valve_model: cubic\n")
    with pytest.raises(ConfigError) as ei:
        load_plant_config(f)
    text = str(ei.value)
    assert "fuel.p2_pa: must be a number, got '1e6'" in text  # PyYAML: no dot -> string
    assert "fuel.a1_scal: unknown key (did you mean 'a1_scale'?)" in text
    assert "air.valve_model: must be one of 'nonlinear', 'linear'" in text


def test_step_rejects_non_finite_input(quiet):
    p = Plant(quiet)
    with pytest.raises(ValueError, match="finite"):
        p.step(float("nan"), 0.0, 1.0)
    with pytest.raises(ValueError, match="dt"):
        p.step(1.0, 0.0, 0.0)
    with pytest.raises(ValueError, match="outside the valve"):
        p.settle(1.0, 5.0)


# -- settle, noise, snapshots --------------------------------------------------------------------------------
def test_settle_returns_holding_commands(quiet):
    p = Plant(quiet)
    u_f, u_a = p.settle(1.5, 1.0)
    assert u_a == 0.0
    assert u_f == pytest.approx(1.5 / 1.5531, rel=1e-4)
    assert p.measured() == pytest.approx((1.5, 1.0))
    for _ in range(30):
        p.step(u_f, u_a, 1.0)
    assert p.actual() == pytest.approx((1.5, 1.0), abs=1e-12)
    assert p.measured() == pytest.approx((1.5, 1.0), abs=1e-12)


def test_settle_accounts_for_active_disturbance(quiet):
    p = Plant(quiet.with_disturbances([Disturbance("air", 0.0, 0.1)]))
    u_f, u_a = p.settle(1.0, 0.9)
    assert u_a == pytest.approx(-0.1)
    for _ in range(10):
        p.step(u_f, u_a, 1.0)
    assert p.actual()[1] == pytest.approx(0.9, abs=1e-12)


def test_noise_is_seeded_quantised_and_the_configured_size(cfg):
    def run(seed):
        p = Plant(cfg, seed=seed)
        u, _ = p.settle(1.0, 0.9)
        out = []
        for _ in range(2000):
            p.step(u, 0.0, 1.0)
            out.append(p.measured())
        return np.array(out)

    a, b, c = run(7), run(7), run(8)
    assert np.array_equal(a, b)
    assert not np.array_equal(a, c)
    assert np.std(a[:, 0]) == pytest.approx(0.003, rel=0.15)
    assert np.std(a[:, 1]) == pytest.approx(0.0008, rel=0.15)
    assert np.max(np.abs(a[:, 0] - 1.0)) <= 0.0155  # the paper's +-0.01 L/min scale
    assert np.max(np.abs(a[:, 1] - 0.9)) <= 0.004  # and +-2.5 g/s
    assert np.allclose(a[:, 0] / 0.001, np.round(a[:, 0] / 0.001), atol=1e-6)
    assert np.allclose(a[:, 1] / 0.0001, np.round(a[:, 1] / 0.0001), atol=1e-6)


def test_snapshot_restore_resumes_exactly(cfg):
    p = Plant(cfg, seed=3)
    p.settle(1.0, 0.9)
    for _ in range(5):
        p.step(1.0, 0.3, 1.0)
    snap = p.snapshot()
    first = []
    for _ in range(10):
        p.step(0.8, -0.2, 1.0)
        first.append((p.t, p.measured(), p.actual()))
    p.restore(snap)
    assert p.t == 5.0
    second = []
    for _ in range(10):
        p.step(0.8, -0.2, 1.0)
        second.append((p.t, p.measured(), p.actual()))
    assert first == second
    with pytest.raises(TypeError):
        p.restore({"t": 1})


def test_plant_time_does_not_drift_with_small_steps(quiet):
    p = Plant(quiet)
    for _ in range(100_000):
        p._advance_time(0.01)  # the time bookkeeping only; t = t_base + n*h
    assert p.t == pytest.approx(1000.0, abs=1e-9)


def test_summary_numbers_agree_with_the_model(cfg):
    from shsts_rt.sim.plant import plant_summary

    s = plant_summary(cfg)
    v = ValveFlow(cfg.air)
    q_sub = s["air"]["subsonic_above_kg_s"]
    assert q_sub == pytest.approx(1.3207, abs=1e-3)
    ks3 = k_s3(cfg.air)
    below, above = v.inverse(q_sub - 0.01), v.inverse(q_sub + 0.05)
    assert v(below) == pytest.approx(ks3 * below, rel=1e-6)  # choked: eq 9 == eq 10
    assert v(above) < ks3 * above * (1 - 1e-4)  # subsonic: the back-pressure bites
    assert s["fuel"]["volts_for_lpm"]["1.0"] * s["fuel"]["static_gain_lpm_per_v"] == pytest.approx(1.0)
    assert s["air"]["stroke_mm_for_kg_s"]["1.0"] == pytest.approx(1e3 * v.inverse(1.0))
