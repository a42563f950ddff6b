"""The control loop against the lockstep emulator over loopback Modbus/TCP, real NSMPC, FakeClock.

Nothing sleeps on the wall clock: FakeClock jumps to each deadline, the emulator steps the plant one
period per heartbeat change.
"""

from __future__ import annotations

import dataclasses
import math

import pytest

from shsts_rt.control import build_controller
from shsts_rt.daemon.config import SetpointsFile, load_daemon_config
from shsts_rt.daemon.lastline import hold_air_v
from shsts_rt.sim.rig import build_rig as _rig

CONTROLLER = "nsmpc"  # the shipped default: every integration test runs the real NSMPC


def lockstep_rig(*args, **kw):
    cfg = kw.get("cfg") or load_daemon_config()
    kw.setdefault("controller", build_controller(cfg.control, CONTROLLER))
    return _rig(*args, **kw)


FUEL_068 = 0.068 * 60 / 0.78  # 0.068 kg/s of kerosene at 780 kg/m3 = 5.2308 L/min


def _cmds(recs, key="fuel_cmd_v"):
    return [r[key] for r in recs]


async def test_bumpless_start_against_running_plant(tmp_path):
    async with lockstep_rig(tmp_path, settle=(FUEL_068, 1.0)) as rig:
        before = rig.core.holding_values
        (rec,) = await rig.run(1)
        after = rig.core.holding_values
        assert rec["written"] and rec["state"] == "normal"
        assert after["heartbeat"] != before["heartbeat"]  # it really was written
        for name in ("fuel_cmd", "air_cmd"):
            tol = 0.01 * max(abs(before[name]), 1.0)  # within 1 % (of 1 V where the command is ~0 V)
            assert abs(after[name] - before[name]) <= tol, (name, before[name], after[name])
        assert before["fuel_cmd"] > 3.0  # the preset really was a running plant


async def test_setpoint_steps_are_tracked(tmp_path):
    sp = SetpointsFile(fuel_lpm=1.0, air_kg_s=0.8, afr=14.7)
    async with lockstep_rig(tmp_path, settle=(1.0, 0.8), setpoints=sp) as rig:
        await rig.run(5)
        assert rig.loop.ops.set_setpoints(fuel_lpm=1.5).ok  # paper Fig. 10: 1 -> 1.5 L/min
        recs = await rig.run(60)
        tail = recs[-10:]
        assert all(abs(r["fuel_lpm"] - 1.5) < 0.03 for r in tail), [r["fuel_lpm"] for r in tail]
        assert rig.loop.ops.set_setpoints(air_kg_s=1.0).ok  # Fig. 11: air 0.8 -> 1.0 kg/s
        recs = await rig.run(60)
        tail = recs[-10:]
        assert all(abs(r["air_kg_s"] - 1.0) < 0.02 for r in tail), [r["air_kg_s"] for r in tail]
        assert all(r["state"] == "normal" for r in rig.records)
        assert rig.loop.overruns == 0 and rig.loop.skipped == 0


class Spy:
    """The real controller, with its initialise calls recorded (sp, meas, fuel_cmd_v, air_cmd_v)."""

    def __init__(self, inner):
        self.inner, self.inits, self.tracks, self.name = inner, [], [], inner.name

    def initialise(self, sp, meas, fuel_cmd_v, air_cmd_v):
        self.inits.append((sp, meas, fuel_cmd_v, air_cmd_v))
        self.inner.initialise(sp, meas, fuel_cmd_v, air_cmd_v)

    def step(self, *a, **kw):
        return self.inner.step(*a, **kw)

    def track(self, *a):
        self.tracks.append(a)
        self.inner.track(*a)


async def test_nan_flowmeter_hold_then_safe_then_bumpless_recovery(tmp_path):
    spy = Spy(build_controller(load_daemon_config().control, CONTROLLER))
    async with lockstep_rig(tmp_path, settle=(FUEL_068, 1.0), controller=spy) as rig:
        await rig.run(10)
        rig.core.faults.fuel = "nan"
        hold_ticks = rig.cfg.fallback.hold_ticks
        # the fault appears in the IR image written by the previous tick's step: one tick later
        recs = await rig.run(1 + hold_ticks + 3)
        bad = [r for r in recs if r["q_fuel"] == "BAD"]
        assert bad, "NaN was never flagged"
        first_bad = recs.index(bad[0])
        # fuel held exactly; air: the command that holds the integrating valve's *position* (gap 1): 0 V, or
        # the balance of the input bias the air observer has learnt, never below 0 V (lastline.hold_air_v)
        holds = recs[first_bad : first_bad + hold_ticks]
        assert [r["state"] for r in holds] == ["hold"] * hold_ticks
        for r in holds:  # outputs held, heartbeat still moving
            held = recs[first_bad - 1]["fuel_cmd_v"], hold_air_v(-r["resid_air_bias_v"])
            assert (r["fuel_cmd_v"], r["air_cmd_v"]) == held
            assert r["air_cmd_v"] == 0.0  # no input disturbance here: the balance rounds to 0 V
            assert r["written"]
        safe = recs[first_bad + hold_ticks :]
        assert safe and all(r["state"] == "safe" for r in safe)
        assert rig.core.holding_values["fuel_cmd"] == rig.cfg.fallback.safe_fuel_cmd_v
        assert rig.core.holding_values["air_cmd"] == rig.cfg.fallback.safe_air_cmd_v
        assert "fuel_bad" in safe[-1]["alarms"] and "fallback_safe" in safe[-1]["alarms"]
        # recovery: GOOD again -> lockout (fuel stays cut); the operator's resume -> normal, starting
        # from what is applied
        rig.core.faults.fuel = None
        recs = await rig.run(rig.cfg.fallback.recover_ticks + 2)
        assert recs[-1]["state"] == "lockout"
        assert rig.loop.ops.request_resume().ok
        recs = recs + await rig.run(4)
        normal = [r for r in recs if r["state"] == "normal"]
        assert normal, [r["state"] for r in recs]
        first = normal[0]
        prev = recs[recs.index(first) - 1]
        # bumpless: the controller starts from what is applied (the safe 0 V) and moves from there; it
        # does not jump back to the pre-fault operating point (held[0] > 3 V)
        assert abs(first["fuel_cmd_v"] - prev["fuel_cmd_v"]) < 0.25 * abs(held[0] - prev["fuel_cmd_v"])
        # ... because the loop re-initialised the controller from the applied (safe) commands
        assert spy.inits[-1][2:] == (prev["fuel_cmd_v"], prev["air_cmd_v"])
        assert spy.inits[-1][1].fuel_lpm == first["fuel_lpm"]
        assert "fuel_bad" not in recs[-1]["alarms"]


async def test_frozen_flowmeter_is_detected_while_the_command_moves(tmp_path):
    sp = SetpointsFile(fuel_lpm=1.0, air_kg_s=0.8, afr=14.7)
    async with lockstep_rig(tmp_path, settle=(1.0, 0.8), setpoints=sp) as rig:
        await rig.run(5)
        rig.core.faults.fuel = "freeze"
        assert rig.loop.ops.set_setpoints(fuel_lpm=1.5).ok  # the controller moves the command, y stays
        recs = await rig.run(15)
        states = [r["state"] for r in recs]
        assert "hold" in states and states[-1] == "safe", states
        reason = rig.loop.ops.status()["alarms"]["fuel_bad"]
        assert "stuck" in reason
        # while held, the command was not wound up further
        first_hold = states.index("hold")
        assert recs[first_hold]["fuel_cmd_v"] == recs[first_hold - 1]["fuel_cmd_v"]


async def test_stale_plc_cycle_marks_every_input_bad(tmp_path):
    async with lockstep_rig(tmp_path, settle=(FUEL_068, 1.0)) as rig:
        await rig.run(3)
        rig.core.faults.freeze_cycle = True
        recs = await rig.run(4)
        assert recs[-1]["q_fuel"] == "BAD" and recs[-1]["q_air"] == "BAD"
        assert "stale" in rig.loop.ops.status()["alarms"]["fuel_bad"]


async def test_emulator_restart_reconnects_within_two_periods_without_bump(tmp_path):
    async with lockstep_rig(tmp_path, settle=(FUEL_068, 1.0)) as rig:
        await rig.run(10)
        before = rig.records[-1]
        await rig.emu.restart(keep_state=True)
        recs = await rig.run(8)
        down = [r for r in recs if not r["link"]]
        assert len(down) <= 2, [(r["k"], r["alarms"]) for r in recs]
        assert all(r["link"] for r in recs[2:])
        assert rig.loop.reconnects == 1  # the drop was seen and mended by one reconnect
        assert all(r["state"] in ("normal", "hold") for r in recs)  # never the safe state
        written = [r for r in recs if r["written"]]
        assert written
        # no output bump: the first commands after the outage continue from the last one
        assert abs(written[0]["fuel_cmd_v"] - before["fuel_cmd_v"]) < 0.2
        assert abs(written[0]["air_cmd_v"] - before["air_cmd_v"]) < 0.05
        assert recs[-1]["state"] == "normal"


async def test_dropped_connections_reconnect_and_rebooted_plc_is_adopted(tmp_path):
    async with lockstep_rig(tmp_path, settle=(FUEL_068, 1.0)) as rig:
        await rig.run(5)
        rig.emu.drop_connections()
        recs = await rig.run(4)
        assert sum(not r["link"] for r in recs) <= 2
        assert recs[-1]["link"]
        # a PLC reboot: its holding registers read zero; the daemon adopts them instead of jumping
        await rig.emu.restart(keep_state=False)
        recs = await rig.run(6)
        assert recs[-1]["link"]
        first = next(r for r in recs if r["written"])
        # continues from the PLC's 0 V instead of jumping back to the pre-reboot ~3.4 V
        assert first["fuel_cmd_v"] == pytest.approx(0.0, abs=0.1)


async def test_plc_watchdog_trip_goes_safe_and_needs_an_operator_reset(tmp_path):
    async with lockstep_rig(tmp_path, settle=(FUEL_068, 1.0)) as rig:
        await rig.run(3)
        rig.core.advance(rig.core.watchdog_s + 0.5)  # plant time passes without a heartbeat: trip
        rig.core.refresh_inputs()
        assert rig.core.tripped
        recs = await rig.run(3)
        assert all(r["state"] == "safe" for r in recs)
        assert "plc_watchdog_tripped" in recs[-1]["alarms"]
        assert rig.core.tripped  # no automatic reset
        assert not rig.loop.ops.request_resume().ok  # fuel cannot come back while the PLC is tripped
        assert rig.loop.ops.request_reset().ok
        recs = await rig.run(5)
        assert not rig.core.tripped
        assert recs[-1]["state"] == "lockout"  # the PLC's latch is reset; the daemon's is not
        assert rig.loop.ops.request_resume().ok
        recs = await rig.run(2)
        assert recs[-1]["state"] == "normal"
        assert "plc_watchdog_tripped" not in recs[-1]["alarms"]


async def test_overrun_skips_missed_slots_and_counts_them(tmp_path):
    async with lockstep_rig(tmp_path, settle=(FUEL_068, 1.0)) as rig:
        T = rig.loop.wall_period_s
        t0 = rig.clock.now()

        def slow(rec):
            rig.records.append(rec)
            if rec["k"] == 3:
                rig.clock.advance(2.5 * T)  # this tick took 2.5 periods

        rig.loop.on_tick = slow
        await rig.loop.run(ticks=8)
        assert rig.loop.overruns == 1 and rig.loop.skipped == 2
        starts = [r["t"] - t0 for r in rig.records]
        # every tick starts on the grid t0 + k*T; slots 4 and 5 were skipped, no burst catch-up
        assert starts == pytest.approx([0, 1, 2, 3, 6, 7, 8, 9])
        assert all(r["lateness_s"] == pytest.approx(0.0) for r in rig.records)


async def test_manual_mode_and_bumpless_return_to_auto(tmp_path):
    async with lockstep_rig(tmp_path, settle=(FUEL_068, 1.0)) as rig:
        hold_v = rig.core.holding_values["fuel_cmd"]  # the command that holds the operating point
        await rig.run(8)
        now = rig.records[-1]["fuel_cmd_v"]
        assert not rig.loop.ops.set_mode("fuel", "manual", now + 5.0).ok  # step limit per change
        rich = rig.loop.ops.set_mode("fuel", "manual", hold_v + 1.0)  # ~6.8 L/min with 1 kg/s air: AFR 11
        assert not rich.ok and "rich" in rich.message
        manual_v = hold_v - 1.0
        assert rig.loop.ops.set_mode("fuel", "manual", manual_v).ok
        recs = await rig.run(8)
        assert all(r["fuel_cmd_v"] == pytest.approx(manual_v) for r in recs)  # exactly the operator's
        assert all(r["mode_fuel"] == "manual" and r["state"] == "normal" for r in recs)
        assert rig.loop.ops.set_mode("fuel", "auto").ok
        after = await rig.run(3)
        assert after[0]["mode_fuel"] == "auto"
        # bumpless: auto starts from the manual voltage (the controller tracked it), not from where it
        # was before manual (1 V higher); from there it moves at its own pace
        first = after[0]["fuel_cmd_v"]
        assert abs(first - manual_v) < 0.5 * abs(hold_v - manual_v), (first, manual_v, hold_v)


async def test_inprocess_port_gives_the_same_trajectory_as_tcp(tmp_path):
    out = {}
    for transport in ("tcp", "inprocess"):
        sp = SetpointsFile(fuel_lpm=1.0, air_kg_s=0.8)
        async with lockstep_rig(
            tmp_path / transport, settle=(1.0, 0.8), setpoints=sp, transport=transport
        ) as rig:
            await rig.run(3)
            rig.loop.ops.set_setpoints(fuel_lpm=1.5)
            await rig.run(20)
            out[transport] = [
                (r["fuel_lpm"], r["air_kg_s"], r["fuel_cmd_v"], r["air_cmd_v"]) for r in rig.records
            ]
    assert out["tcp"] == out["inprocess"]


async def test_modbus_exception_on_write_is_an_alarm_not_a_crash(tmp_path):
    async with lockstep_rig(tmp_path, settle=(FUEL_068, 1.0)) as rig:
        await rig.run(3)
        rig.emu.set_exception(4, fc=16)  # server device failure on FC16
        recs = await rig.run(2)
        assert all(not r["written"] for r in recs)
        assert "write_refused" in recs[-1]["alarms"]
        rig.emu.set_exception(None, fc=16)
        recs = await rig.run(3)
        assert recs[-1]["written"] and "write_refused" not in recs[-1]["alarms"]


async def test_silent_plc_is_bounded_by_the_timeout_then_recovers(tmp_path):
    cfg = load_daemon_config()
    cfg = dataclasses.replace(cfg, plc=dataclasses.replace(cfg.plc, timeout_s=0.05))
    async with lockstep_rig(tmp_path, settle=(FUEL_068, 1.0), cfg=cfg) as rig:
        await rig.run(3)
        rig.emu.set_silent(True)
        recs = await rig.run(2)
        assert all(not r["link"] for r in recs)
        assert all(r["state"] == "hold" for r in recs)
        rig.emu.set_silent(False)
        recs = await rig.run(4)
        assert recs[-1]["link"] and recs[-1]["state"] == "normal"
        assert all(math.isfinite(r["fuel_cmd_v"]) for r in recs)


async def test_long_link_loss_holds_then_goes_safe_and_recovers(tmp_path):
    async with lockstep_rig(tmp_path, settle=(FUEL_068, 1.0), transport="inprocess") as rig:
        await rig.run(4)
        rig.port.set_down(True)  # a pulled cable
        recs = await rig.run(6)
        hold = rig.cfg.fallback.hold_ticks
        assert [r["state"] for r in recs] == ["hold"] * hold + ["safe"] * (6 - hold)
        assert all(not r["written"] and "link_down" in r["alarms"] for r in recs)
        rig.port.set_down(False)
        recs = await rig.run(5)
        assert recs[0]["written"] and recs[0]["fuel_cmd_v"] == rig.cfg.fallback.safe_fuel_cmd_v
        # the link is back, but fuel stays cut until the operator resumes (lockout)
        assert recs[-1]["state"] == "lockout" and rig.loop.reconnects == 1
        assert all(r["fuel_cmd_v"] == rig.cfg.fallback.safe_fuel_cmd_v for r in recs)
        assert rig.loop.ops.request_resume().ok
        recs = await rig.run(3)
        assert recs[-1]["state"] == "normal" and rig.loop.fb.resumes == 1


async def test_unreachable_plc_at_start_exits_3_when_told_not_to_wait(tmp_path):
    import socket

    from shsts_rt.clock import FakeClock
    from shsts_rt.daemon.app import run_daemon

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        free = s.getsockname()[1]
    cfg = load_daemon_config()
    cfg = dataclasses.replace(cfg, plc=dataclasses.replace(cfg.plc, wait_at_start=False, start_attempts=3))
    rc = await run_daemon(cfg, state_dir=tmp_path, plc=("127.0.0.1", free), quiet=True, clock=FakeClock())
    assert rc == 3


@pytest.mark.parametrize("noise", [False, True])
async def test_start_from_rest_is_not_mistaken_for_a_stuck_flowmeter(tmp_path, noise, emu_plant_cfg_quiet):
    """`run --emulator` starts the plant at rest: fuel reads exactly 0 L/min for the flowmeter's 3 s dead
    time while the command ramps. That is not a frozen transmitter (regression: it was flagged at tick 4)."""
    sp = SetpointsFile(fuel_lpm=FUEL_068, air_kg_s=1.0)
    plant_cfg = None if noise else emu_plant_cfg_quiet  # without noise the reading is exactly 0.0
    async with lockstep_rig(tmp_path, setpoints=sp, plant_cfg=plant_cfg) as rig:
        recs = await rig.run(25)
        assert [r["k"] for r in recs if r["state"] != "normal"] == []
        assert recs[-1]["fuel_lpm"] > 2.0 and recs[-1]["air_kg_s"] > 0.5


async def test_a_refused_write_is_not_reported_to_the_controller_as_applied(tmp_path):
    spy = Spy(build_controller(load_daemon_config().control, CONTROLLER))
    async with lockstep_rig(tmp_path, settle=(FUEL_068, 1.0), controller=spy) as rig:
        await rig.run(3)
        assert rig.loop.ops.set_setpoints(fuel_lpm=FUEL_068 - 1.0).ok  # the command moves away
        await rig.run(1)
        accepted = rig.core.holding_values
        rig.emu.set_exception(6, fc=16)  # server busy
        (rec,) = await rig.run(1)
        assert not rec["written"] and rec["ctrl_fuel_cmd_v"] != accepted["fuel_cmd"]
        # anti-windup: the controller hears what the PLC really holds, not what was refused
        assert spy.tracks[-1] == pytest.approx((accepted["fuel_cmd"], accepted["air_cmd"]))


async def test_last_line_slew_limits_fuel_rises_but_never_slows_a_fuel_cut(tmp_path):
    """Fuel leads on a decrease: the daemon's per-tick slew bounds a fuel rise, never a fuel cut."""
    from shsts_rt.control.api import ControlOutput, Measurements

    async with lockstep_rig(tmp_path, settle=(5.2308, 1.0), transport="inprocess") as rig:
        await rig.run(2)
        slew = rig.loop.cfg.limits.fuel_slew_v_per_tick
        meas = Measurements(5.23, 1.0)
        rig.loop.cmd = (8.0, 0.0)
        (fuel, _), limited = rig.loop._last_line(ControlOutput(0.5, 0.0), meas)
        assert fuel == 0.5 and "fuel_slew" not in limited  # a 7.5 V cut in one tick
        rig.loop.cmd = (1.0, 0.0)
        (fuel, _), limited = rig.loop._last_line(ControlOutput(9.9, 0.0), meas)
        assert fuel == 1.0 + slew and "fuel_slew" in limited


async def test_the_tick_record_is_the_historian_row_with_its_columns_in_order(tmp_path):
    """tick() returns TickRecord.row(): the historian's columns, names and order unchanged (identify and
    export read them by name, old historian files by position of the first ALTERs)."""
    async with _rig(tmp_path, settle=(5.2308, 1.0)) as rig:
        await rig.run(3)
        rec = rig.records[-1]
        tick = rig.loop.last_tick
    head = [
        "time",
        "t",
        "k",
        "state",
        "mode_fuel",
        "mode_air",
        "sp_fuel_lpm",
        "sp_air_kg_s",
        "sp_afr",
        "fuel_lpm",
        "air_kg_s",
        "q_fuel",
        "q_air",
        "plc_status",
        "plc_cycle",
        "heartbeat_echo",
        "heartbeat",
        "link",
        "written",
        "fuel_cmd_v",
        "air_cmd_v",
        "ctrl_fuel_cmd_v",
        "ctrl_air_cmd_v",
        "limited",
        "alarms",
        "lateness_s",
        "duration_s",
        "overruns",
        "skipped",
        "reconnects",
    ]
    tail = ["trips", "lockouts", "resumes", "auto_recoveries", "fuel_ref_lpm"]
    keys = list(rec)
    assert keys[: len(head)] == head and keys[-len(tail) :] == tail
    middle = keys[len(head) : -len(tail)]
    resid = [k for k in middle if k.startswith("resid_")]
    assert resid and middle[: len(resid)] == resid  # the residual monitor's, then the controller's
    assert middle[len(resid) :] and all(k.startswith("c_") for k in middle[len(resid) :])
    assert tick is not None and tick.row() == rec and rec["k"] == tick.k == 2
    assert (rec["state"], rec["q_fuel"], rec["link"], rec["written"]) == ("normal", "GOOD", True, True)
