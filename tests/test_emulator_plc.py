"""PlcCore (the PLC program, no sockets): range checks, lockstep stepping, watchdog, outputs, faults."""

import math

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from shsts_rt.registers import (
    CMD_REMOTE_ENABLE,
    CMD_WATCHDOG_RESET,
    STATUS_AIR_SERVO_FAULT,
    STATUS_FUEL_DRIVE_FAULT,
    STATUS_LOCAL_MANUAL,
    STATUS_WATCHDOG_TRIPPED,
)

EN = CMD_REMOTE_ENABLE


def hr(core, fuel=0.0, air=0.0, hb=0, cw=EN):
    return core.regmap.encode_holding({"fuel_cmd": fuel, "air_cmd": air, "heartbeat": hb, "command_word": cw})


def write(core, **kw):
    return core.write_holding(core.regmap.holding_start, hr(core, **kw))


def inputs(core):
    return core.regmap.decode_inputs(core.read_inputs())


# -- range checks
@pytest.mark.parametrize(
    "kw",
    [{"fuel": 10.01}, {"fuel": -0.1}, {"air": 10.5}, {"air": -11.0}, {"fuel": math.nan}, {"air": math.inf}],
)
def test_out_of_range_write_is_rejected_and_changes_nothing(emu_make_core, kw):
    core = emu_make_core("lockstep")
    assert write(core, fuel=2.0, air=0.5, hb=1) is None
    before_hr, before_ir, t = core.read_holding(), core.read_inputs(), core.plant.t
    assert write(core, hb=2, **{"fuel": 2.0, "air": 0.5, **kw}) == 3
    assert core.read_holding() == before_hr
    assert core.read_inputs() == before_ir
    assert core.plant.t == t


def test_partial_write_is_checked_against_the_whole_image(emu_make_core):
    core = emu_make_core("lockstep")
    assert write(core, fuel=2.0, hb=1) is None
    # write only air_cmd (HR 2..3) with an out-of-range value
    words = core.regmap.encode_holding({"air_cmd": 20.0})[2:4]
    assert core.write_holding(2, words) == 3
    assert core.holding_values["fuel_cmd"] == 2.0
    assert core.write_holding(5, [EN, 0]) == 2  # runs past the end of the holding block
    assert core.write_holding(2, core.regmap.encode_holding({"air_cmd": -1.5})[2:4]) is None
    assert core.holding_values["air_cmd"] == -1.5


# -- lockstep
def test_lockstep_steps_one_period_per_heartbeat_change(emu_make_core):
    core = emu_make_core("lockstep")
    assert core.plant.t == 0.0
    write(core, fuel=1.0, hb=1)
    assert core.plant.t == 1.0
    write(core, fuel=1.0, hb=1)  # repeated request (same heartbeat): stored, not stepped
    assert core.plant.t == 1.0
    write(core, fuel=1.0, hb=2)
    assert core.plant.t == 2.0
    ir = inputs(core)
    assert (ir["heartbeat_echo"], ir["plc_cycle"], ir["plc_status"]) == (2, 3, 0)


def test_lockstep_uses_the_commands_of_the_same_write(emu_make_core):
    a, b = emu_make_core("lockstep"), emu_make_core("lockstep")
    write(a, fuel=3.0, air=1.0, hb=1)
    b.plant.step(3.0, 1.0, 1.0)
    assert a.plant.actual() == b.plant.actual()
    assert a.plant.actual()[0] > 0.5


def test_heartbeat_wraps(emu_make_core):
    core = emu_make_core("lockstep")
    write(core, hb=65535)
    write(core, hb=0)
    assert core.plant.t == 2.0
    assert inputs(core)["heartbeat_echo"] == 0


def test_remote_enable_bit_gates_the_outputs(emu_make_core):
    core = emu_make_core("lockstep")
    write(core, fuel=4.0, air=2.0, hb=1, cw=0)
    assert core.outputs() == (0.0, 0.0)
    assert core.plant.actual() == (0.0, 0.0)
    write(core, fuel=4.0, air=2.0, hb=2, cw=EN)
    assert core.outputs() == (4.0, 2.0)


# -- watchdog
def test_watchdog_not_armed_before_first_write(emu_make_core):
    core = emu_make_core("realtime")
    core.advance(10.0)
    assert not core.tripped
    assert inputs(core)["plc_status"] == 0


def test_watchdog_trips_after_3s_without_heartbeat_and_latches(emu_make_core):
    core = emu_make_core("realtime")
    u, _ = core.plant.settle(1.0, 0.9)
    write(core, fuel=u, air=0.3, hb=1)
    core.advance(2.9)
    assert not core.tripped
    assert core.outputs() == pytest.approx((u, 0.3), abs=1e-6)  # float32 registers
    core.advance(0.2)
    assert core.tripped and core.trips == 1
    assert core.outputs() == (0.0, 0.0)
    assert inputs(core)["plc_status"] & STATUS_WATCHDOG_TRIPPED
    # outputs forced: the fuel flow decays, the air valve holds where it is
    air_at_trip = core.plant.actual()[1]
    core.advance(5.0)
    assert core.plant.actual()[0] < 0.01
    # the spool (0.3 V worth, tripped 0.1 s before air_at_trip was read) decays with T_v = 0.5 s: the
    # valve moves on by k' * 0.3 V * T_v * exp(-0.1/T_v), then holds
    more = 0.2611 * 0.3 * 0.5 * math.exp(-0.1 / 0.5)
    assert core.plant.actual()[1] == pytest.approx(air_at_trip + more, abs=0.001)
    a1 = core.plant.actual()[1]
    core.advance(5.0)
    assert core.plant.actual()[1] == pytest.approx(a1, abs=1e-5)  # spool tail e^-10
    # heartbeat moving again alone does not reset
    write(core, fuel=u, hb=2)
    core.advance(0.5)
    assert core.tripped
    # reset bit together with a moved heartbeat: rising edge resets
    write(core, fuel=u, hb=3, cw=EN | CMD_WATCHDOG_RESET)
    assert not core.tripped
    core.advance(0.1)
    assert not inputs(core)["plc_status"] & STATUS_WATCHDOG_TRIPPED
    assert core.outputs() == pytest.approx((u, 0.0), abs=1e-6)


def test_watchdog_reset_needs_heartbeat_and_an_edge(emu_make_core):
    core = emu_make_core("realtime")
    write(core, hb=1, cw=EN | CMD_WATCHDOG_RESET)  # reset bit already high before the trip
    core.advance(3.0)
    assert core.tripped
    write(core, hb=1, cw=EN | CMD_WATCHDOG_RESET)  # held high, heartbeat unchanged: no reset
    assert core.tripped
    write(core, hb=2, cw=EN | CMD_WATCHDOG_RESET)  # heartbeat moved, but no rising edge
    assert core.tripped
    write(core, hb=3, cw=EN)
    write(core, hb=3, cw=EN | CMD_WATCHDOG_RESET)  # rising edge after the heartbeat moved
    assert not core.tripped


def test_watchdog_in_lockstep_runs_on_advance(emu_make_core):
    core = emu_make_core("lockstep")
    for k in range(1, 20):
        write(core, fuel=1.0, hb=k)
    assert not core.tripped  # every tick moves the heartbeat
    core.advance(3.0)
    assert core.tripped


# -- realtime sub-stepping
def test_realtime_advance_substeps_on_a_fixed_grid_and_scans(emu_make_core):
    core = emu_make_core("realtime", substep_s=0.01, scan_s=0.1)
    write(core, fuel=2.0, hb=1)
    for _ in range(250):
        core.advance(0.004)  # timer jitter: 4 ms slices accumulate into 10 ms sub-steps
    assert core.plant.t == pytest.approx(1.0)
    assert inputs(core)["plc_cycle"] == 1 + 10  # initial scan + one per 0.1 s
    ref = emu_make_core("realtime")
    ref.plant.step(2.0, 0.0, 1.0)
    assert core.plant.actual()[0] == pytest.approx(ref.plant.actual()[0], rel=1e-9)


# -- faults, local, reboot, preset
def test_sensor_fault_injection(emu_make_core):
    core = emu_make_core("lockstep")
    core.plant.settle(1.0, 0.9)
    write(core, fuel=0.644, hb=1)
    core.faults.fuel = "nan"
    write(core, fuel=0.644, hb=2)
    assert math.isnan(inputs(core)["fuel_flow"])
    core.faults.fuel = None
    core.faults.air = "freeze"
    frozen = inputs(core)["air_flow"]
    write(core, fuel=0.644, air=5.0, hb=3)
    write(core, fuel=0.644, air=5.0, hb=4)
    assert inputs(core)["air_flow"] == frozen
    assert core.plant.measured()[1] > frozen + 0.5
    core.faults.air = "inf"
    write(core, fuel=0.644, air=0.0, hb=5)
    assert inputs(core)["air_flow"] == math.inf
    core.faults.air = None
    core.faults.fuel_offset = 0.25
    core.faults.air_spike = 0.1
    write(core, fuel=0.644, hb=6)
    ir = inputs(core)
    assert ir["fuel_flow"] == pytest.approx(core.plant.measured()[0] + 0.25, abs=1e-6)
    assert ir["air_flow"] == pytest.approx(core.plant.measured()[1] + 0.1, abs=1e-6)
    write(core, fuel=0.644, hb=7)
    assert inputs(core)["air_flow"] == pytest.approx(core.plant.measured()[1], abs=1e-6)  # spike gone
    core.faults.freeze_cycle = True
    cycle = inputs(core)["plc_cycle"]
    write(core, fuel=0.644, hb=8)
    assert inputs(core)["plc_cycle"] == cycle  # stale image
    assert core.plant.t == 8.0  # the plant still runs


def test_drive_faults_set_status_and_zero_that_output(emu_make_core):
    core = emu_make_core("lockstep")
    core.faults.fuel_drive = True
    write(core, fuel=3.0, air=1.0, hb=1)
    assert core.outputs() == (0.0, 1.0)
    assert inputs(core)["plc_status"] == STATUS_FUEL_DRIVE_FAULT
    core.faults.fuel_drive, core.faults.air_servo = False, True
    write(core, fuel=3.0, air=1.0, hb=2)
    assert core.outputs() == (3.0, 0.0)
    assert inputs(core)["plc_status"] == STATUS_AIR_SERVO_FAULT


def test_local_manual_holds_outputs_and_ignores_remote(emu_make_core):
    core = emu_make_core("realtime")
    write(core, fuel=2.0, air=0.0, hb=1)
    core.set_local_manual(True)
    write(core, fuel=5.0, air=3.0, hb=2)
    core.advance(10.0)  # no heartbeat for 10 s: no trip while in local
    assert core.outputs() == (2.0, 0.0)
    assert not core.tripped
    assert inputs(core)["plc_status"] == STATUS_LOCAL_MANUAL
    core.set_local_manual(False)
    assert core.outputs() == (5.0, 3.0)


def test_reboot_zeroes_registers_and_keeps_plant(emu_make_core):
    core = emu_make_core("lockstep")
    for k in range(1, 6):
        write(core, fuel=3.0, air=0.5, hb=k)
    t, flows = core.plant.t, core.plant.actual()
    core.reboot()
    assert core.read_holding() == [0] * core.regmap.holding_count
    assert core.plant.t == t and core.plant.actual() == flows
    ir = inputs(core)
    assert (ir["heartbeat_echo"], ir["plc_cycle"]) == (0, 1)
    assert core.outputs() == (0.0, 0.0)


def test_preset_holds_a_settled_plant(emu_make_core):
    core = emu_make_core("lockstep")
    u_f, u_a = core.plant.settle(1.5, 1.0)
    core.preset(u_f, u_a)
    assert core.outputs() == pytest.approx((u_f, 0.0), abs=1e-6)
    core.advance(20.0)
    assert core.plant.actual() == pytest.approx((1.5, 1.0), abs=1e-6)  # float32 command
    assert not core.tripped  # preset does not arm the watchdog
    with pytest.raises(ValueError, match="fuel_cmd=12 above 10"):
        core.preset(12.0, 0.0)


def test_constructor_rejects_bad_arguments(emu_make_core):
    with pytest.raises(ValueError, match="mode"):
        emu_make_core("fast")
    with pytest.raises(ValueError, match="watchdog_s"):
        emu_make_core("lockstep", watchdog_s=0.0)


def test_core_with_noise_is_seeded(emu_make_core):
    from shsts_rt.sim.plant import load_plant_config

    def run(seed):
        core = emu_make_core("lockstep", cfg=load_plant_config(), seed=seed)
        out = []
        for k in range(1, 30):
            write(core, fuel=1.0, hb=k)
            out.append(core.read_inputs()[:4])
        return out

    assert run(5) == run(5)
    assert run(5) != run(6)


@settings(max_examples=100, deadline=None)
@given(
    fuel=st.floats(-20, 20, allow_nan=False, width=32),
    air=st.floats(-20, 20, allow_nan=False, width=32),
)
def test_range_check_property(emu_regmap, emu_plant_cfg_quiet, fuel, air):
    """Any float32 command pair is accepted iff it lies inside the map's limits; a rejected write leaves
    both images and the plant untouched."""
    from shsts_rt.sim.emulator.plc import PlcCore
    from shsts_rt.sim.plant import Plant

    core = PlcCore(Plant(emu_plant_cfg_quiet), emu_regmap, "lockstep")
    before = (core.read_holding(), core.read_inputs(), core.plant.t)
    code = write(core, fuel=fuel, air=air, hb=1)
    inside = 0.0 <= fuel <= 10.0 and -10.0 <= air <= 10.0
    assert (code is None) == inside
    if inside:
        assert core.holding_values["fuel_cmd"] == fuel and core.plant.t == 1.0
    else:
        assert code == 3 and (core.read_holding(), core.read_inputs(), core.plant.t) == before
