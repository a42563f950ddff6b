"""ControlConfig: defaults, key-path errors, build_controller names, envelope selects."""

import pytest

from shsts_rt.configutil import ConfigError
from shsts_rt.control import CONTROLLER_NAMES, ControlConfig, build_control_config, build_controller
from shsts_rt.control.config import PAPER_CENTRES, load_control_config
from shsts_rt.control.limits import cross_limit, fuel_limit_lpm, kg_s_to_lpm


def test_paper_defaults():
    c = ControlConfig()
    assert c.fuel.rbf.centres == PAPER_CENTRES and c.fuel.rbf.b == 2.0
    assert c.fuel.predictor.ar_horizon == 5 and len(c.fuel.predictor.ar_coeffs) == 6
    assert (c.coordinator.dkp_fuel, c.coordinator.dki_fuel, c.coordinator.dkp_air, c.coordinator.dki_air) == (
        0.02,
        0.05,
        0.05,
        0.01,
    )
    assert c.envelope.fuel_density_kg_per_l == 0.78 and c.envelope.afr_min == 14.0
    assert (c.fuel.u_min_v, c.fuel.u_max_v, c.air.u_min_v, c.air.u_max_v) == (0.0, 10.0, -10.0, 10.0)


def test_partial_section_keeps_channel_defaults():
    c = build_control_config({"air": {"rbf": {"eta": 0.2}}})
    assert c.air.rbf.eta == 0.2
    assert c.air.rbf.e_scale == ControlConfig().air.rbf.e_scale  # not the generic RbfConfig default
    assert c.air.model.kind == "integrating" and c.fuel.model.kind == "lag"


def test_errors_name_the_key_path():
    with pytest.raises(ConfigError) as ei:
        build_control_config(
            {"fuel": {"rbf": {"eta": -1, "bogus": 1}}, "envelope": {"afr_min": 15.0, "afr_max": 14.0}}
        )
    text = str(ei.value)
    assert "control.fuel.rbf.eta: must be > 0" in text
    assert "control.fuel.rbf.bogus: unknown key" in text
    assert "control.envelope.afr_max" in text


def test_load_from_daemon_style_file(tmp_path):
    p = tmp_path / "x.yaml"
    p.write_text("plc: {}\ncontrol:\n  default: pi\n")
    assert load_control_config(p).default == "pi"


def test_build_controller_names():
    for n in CONTROLLER_NAMES:
        assert build_controller(ControlConfig(), n).name == n
    assert build_controller(ControlConfig()).name == "nsmpc"
    with pytest.raises(
        ValueError, match="unknown controller 'mpc'.*nsmpc, nsmpc_nopred, pi, smith_pi, ratio"
    ):
        build_controller(ControlConfig(), "mpc")


def test_cross_limit_selects():
    env = ControlConfig().envelope
    rho = env.fuel_density_kg_per_l
    # fuel demand above what 1 kg/s of air burns at AFR 14: capped, flagged
    f, a, acted = cross_limit(env, 10.0, 1.0, 5.0, 1.0)
    assert f == pytest.approx(kg_s_to_lpm(1.0 / 14.0, rho)) and "env.fuel_rich" in acted
    # air demand below what the measured fuel needs: raised, flagged
    f, a, acted = cross_limit(env, 5.0, 0.5, 5.2308, 1.0)
    assert a == pytest.approx(5.2308 * rho / 60 * 14.0) and "env.air_rich" in acted
    # inside the envelope: untouched, no flag
    assert cross_limit(env, 5.2308, 1.0, 5.2308, 1.0) == (5.2308, 1.0, [])


def test_fuel_limit_is_what_the_air_burns_at_afr_min():
    env = ControlConfig().envelope
    assert fuel_limit_lpm(env, 1.0) == pytest.approx(kg_s_to_lpm(1.0 / 14.0, 0.78))
    assert fuel_limit_lpm(env, 1.0, afr_min=14.7) == pytest.approx(kg_s_to_lpm(1.0 / 14.7, 0.78))
    assert fuel_limit_lpm(env, 1.0, afr_min=10.0) == pytest.approx(
        kg_s_to_lpm(1.0 / 14.0, 0.78)
    )  # never richer
    assert fuel_limit_lpm(env, -0.2) == 0.0


def test_gain_factors_are_validated():
    with pytest.raises(ConfigError) as ei:
        build_control_config({"envelope": {"fuel_gain_factors": [1.2, 1.5]}})
    assert "control.envelope.fuel_gain_factors" in str(ei.value)


@pytest.mark.parametrize(
    ("envelope", "message"),
    [
        ({"afr_min": 5.0}, "control.envelope.afr_min: 5 allows a fuel-rich mixture: must be >= 13.965"),
        ({"afr_min": 13.9}, "control.envelope.afr_min: 13.9 allows a fuel-rich mixture"),
        ({"afr_min": 15.0}, "control.envelope.afr_min: must not exceed afr_target (15 > 14.7)"),
        ({"afr_target": 14.0}, "control.envelope.afr_target: must be >= 14.7"),
    ],
)
def test_envelope_minimum_is_bounded(envelope, message):
    with pytest.raises(ConfigError) as ei:
        build_control_config({"envelope": envelope})
    assert message in str(ei.value)


def test_envelope_minimum_accepts_the_documented_range():
    for afr_min in (13.965, 14.0, 14.7):
        assert build_control_config({"envelope": {"afr_min": afr_min}}).envelope.afr_min == afr_min
    lean = build_control_config({"envelope": {"afr_min": 16.0, "afr_target": 20.0}}).envelope
    assert (lean.afr_min, lean.afr_target) == (16.0, 20.0)  # a lean target may keep a wide margin
