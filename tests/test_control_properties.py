"""Hypothesis: any finite inputs -> finite, in-limit, slew-limited outputs; NaN/inf -> InputError."""

import math

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from shsts_rt.control import (
    CONTROLLER_NAMES,
    ControlConfig,
    InputError,
    Measurements,
    Setpoints,
    build_controller,
)

CFG = ControlConfig()
f32 = st.floats(allow_nan=False, allow_infinity=False, width=32)  # what a float32 register pair can carry
sp_fuel = st.floats(0.0, 20.0)
sp_air = st.floats(0.0, 3.0)
afr = st.floats(1.0, 80.0)


@pytest.mark.parametrize("name", CONTROLLER_NAMES)
@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(data=st.data())
def test_finite_inputs_give_finite_outputs_within_limits(name, data):
    ctl = build_controller(CFG, name)
    sp0 = Setpoints(data.draw(sp_fuel), data.draw(sp_air), data.draw(afr))
    ctl.initialise(
        sp0,
        Measurements(data.draw(f32), data.draw(f32)),
        data.draw(st.floats(0, 10)),
        data.draw(st.floats(-10, 10)),
    )
    prev = None
    for _ in range(data.draw(st.integers(1, 8))):
        sp = Setpoints(data.draw(sp_fuel), data.draw(sp_air), data.draw(afr))
        out = ctl.step(sp, Measurements(data.draw(f32), data.draw(f32)), 1.0)
        assert math.isfinite(out.fuel_cmd_v) and math.isfinite(out.air_cmd_v)
        assert 0.0 <= out.fuel_cmd_v <= 10.0 and -10.0 <= out.air_cmd_v <= 10.0
        assert all(math.isfinite(v) for v in out.components.values())
        # plain floats (a numpy scalar wrote "np.float64(...)" into trend.csv)
        assert all(type(v) is float for v in out.components.values()), out.components
        if prev is not None:
            # the slew limit bounds every fuel rise; a faster cut only where the rich-command guard asked
            assert out.fuel_cmd_v - prev.fuel_cmd_v <= CFG.fuel.rate_v_per_s + 1e-9
            if prev.fuel_cmd_v - out.fuel_cmd_v > CFG.fuel.rate_v_per_s + 1e-9:
                assert "env.fuel_cmd" in out.limited, out.limited
            assert abs(out.air_cmd_v - prev.air_cmd_v) <= CFG.air.rate_v_per_s + 1e-9
        prev = out


BAD = [math.nan, math.inf, -math.inf]


@pytest.mark.parametrize("name", CONTROLLER_NAMES)
@pytest.mark.parametrize("bad", BAD)
@pytest.mark.parametrize("where", ["fuel_meas", "air_meas", "fuel_sp", "air_sp", "afr", "dt"])
def test_non_finite_inputs_are_rejected_and_not_propagated(name, bad, where):
    good_sp, good_m = Setpoints(5.2308, 1.0, 14.7), Measurements(5.2, 1.01)
    ctl, twin = build_controller(CFG, name), build_controller(CFG, name)  # twin never sees the bad tick
    for c in (ctl, twin):
        c.initialise(good_sp, good_m, 3.37, 0.0)
        c.step(good_sp, good_m, 1.0)
    sp = Setpoints(
        bad if where == "fuel_sp" else 5.2308,
        bad if where == "air_sp" else 1.0,
        bad if where == "afr" else 14.7,
    )
    m = Measurements(bad if where == "fuel_meas" else 5.2, bad if where == "air_meas" else 1.01)
    with pytest.raises(InputError, match="must be a finite number"):
        ctl.step(sp, m, bad if where == "dt" else 1.0)
    for _ in range(3):  # the rejected tick changed nothing: identical to the twin afterwards
        a, b = ctl.step(good_sp, good_m, 1.0), twin.step(good_sp, good_m, 1.0)
        assert (a.fuel_cmd_v, a.air_cmd_v) == (b.fuel_cmd_v, b.air_cmd_v)
        assert a.components == b.components


def test_other_bad_inputs_have_clear_errors():
    ctl = build_controller(CFG)
    m = Measurements(1.0, 1.0)
    with pytest.raises(InputError, match="setpoints must be >= 0"):
        ctl.step(Setpoints(-1.0, 1.0), m, 1.0)
    with pytest.raises(InputError, match="afr must be > 0"):
        ctl.step(Setpoints(1.0, 1.0, 0.0), m, 1.0)
    with pytest.raises(InputError, match="dt must be > 0"):
        ctl.step(Setpoints(1.0, 1.0), m, 0.0)
    with pytest.raises(InputError, match="manual channel"):
        ctl.step(Setpoints(1.0, 1.0), m, 1.0, manual={"oxygen": 1.0})
    with pytest.raises(InputError, match="manual_fuel_v must be a finite number"):
        ctl.step(Setpoints(1.0, 1.0), m, 1.0, manual={"fuel": math.nan})


def test_rich_command_guard_cut_is_not_slowed_by_the_slew_limit():
    """Fuel leads on a decrease: when the measured air collapses at a high fuel flow, the guard's fuel cut
    comes in one tick, not at the slew limit's 5 V/s (which would hold a rich mixture a second longer)."""
    from shsts_rt.control import build_controller

    ctl = build_controller(CFG, "nsmpc")
    gain = CFG.fuel.model.gain
    fuel_lpm = 9.0 * gain  # 9 V steady: 14 L/min, which needs 2.2 kg/s of air at AFR 14.7
    sp = Setpoints(fuel_lpm=fuel_lpm, air_kg_s=2.2)
    ctl.initialise(sp, Measurements(fuel_lpm, 2.2), 9.0, 0.0)
    out = ctl.step(sp, Measurements(fuel_lpm, 0.05), 1.0)  # the air reading collapses
    assert "env.fuel_cmd" in out.limited
    assert 9.0 - out.fuel_cmd_v > CFG.fuel.rate_v_per_s  # more than one slew step in a single tick
