"""Issue 12 over loopback Modbus/TCP (real ModbusPort, real emulator, FakeClock, lockstep): a fuel cut stays
cut until the operator decides (lockout, `set resume`, the re-admission ramp), the bounded auto-recovery,
and a second master on the same PLC (foreign_writer)."""

from __future__ import annotations

import asyncio
import dataclasses

import pytest
from conftest import REL_FUEL_068, RecordingLog, rel_historian_rows

from shsts_rt.clock import FakeClock
from shsts_rt.control import build_controller
from shsts_rt.daemon.config import load_daemon_config
from shsts_rt.daemon.loop import ControlLoop
from shsts_rt.daemon.operator import OperatorServer
from shsts_rt.io.modbus import ModbusPort


def _cfg(**fallback):
    cfg = load_daemon_config()
    return dataclasses.replace(cfg, fallback=dataclasses.replace(cfg.fallback, **fallback))


async def _ticks(rig, n):
    out = []
    for _ in range(n):
        rig.clock.advance(rig.loop.wall_period_s)
        out.append(await rig.loop.tick())
    return out


def _spy_writes(core):
    """Every fuel_cmd value the PLC accepted, in order."""
    fuels: list[float] = []
    orig = core.write_holding

    def write(address, values):
        code = orig(address, values)
        if code is None:
            fuels.append(core.holding_values["fuel_cmd"])
        return code

    core.write_holding = write
    return fuels


# ----------------------------------------------------------------------------- PLC killed and restarted
@pytest.mark.parametrize("cold", [True, False])
async def test_plc_killed_and_restarted_costs_one_safe_entry_then_resume_and_ramp(rel_rig, cold):
    async with rel_rig() as (rig, _, log):
        await _ticks(rig, 8)
        hold = rig.cfg.fallback.hold_ticks
        await rig.emu.stop()  # the PLC is gone: link down, hold, then the safe state
        down = await _ticks(rig, hold + 4)
        assert [r["state"] for r in down] == ["hold"] * hold + ["safe"] * 4
        if cold:
            rig.core.reboot()  # registers lost: heartbeat 0, fuel 0 V
        fuels = _spy_writes(rig.core)
        await rig.emu.start()
        back = await _ticks(rig, 30)
        assert back[0]["link"] and back[-1]["state"] == "lockout"
        assert fuels and all(f == 0.0 for f in fuels)  # no fuel above 0 V until resume
        assert rig.loop.fb.trips == 1 and rig.loop.fb.lockouts == 1  # exactly one safe entry
        st = rig.loop.ops.status()
        assert st["state"] == "lockout" and st["fallback"]["trips"] == 1
        assert st["fallback"]["resume_refusal"] is None and "lockout" in st["alarms"]
        assert rig.loop.ops.request_resume().ok
        ramp = await _ticks(rig, 90)
        assert all(r["state"] == "normal" for r in ramp)
        rate = rig.cfg.fallback.resume_ramp_lpm_per_s * rig.cfg.loop.period_s
        refs = [r["fuel_ref_lpm"] for r in ramp]
        assert refs[0] <= back[-1]["fuel_lpm"] + rate + 1e-9  # from the measured flow, not a step
        assert all(b - a <= rate + 1e-9 for a, b in zip(refs, refs[1:], strict=False))
        cmds = [r["fuel_cmd_v"] for r in ramp]
        assert cmds[0] < 0.5  # the first command after resume is small
        assert abs(ramp[-1]["fuel_lpm"] - REL_FUEL_068) < 0.05 * REL_FUEL_068  # back on the setpoint
        assert (rig.loop.fb.trips, rig.loop.fb.resumes, rig.loop.fb.auto_recoveries) == (1, 1, 0)
        assert log.named("resume requested")
        assert not rig.core.tripped or not cold


async def test_auto_recover_is_bounded_then_lockout(rel_rig):
    n = 2
    cfg = _cfg(auto_recover=True, max_auto_recoveries=n, window_s=3600.0)
    async with rel_rig(cfg=cfg) as (rig, _, log):
        await _ticks(rig, 8)
        for i in range(n + 2):
            await rig.emu.restart(keep_state=False)  # a PLC reboot: the PLC cut fuel
            recs = await _ticks(rig, 12)
            if i < n:
                assert recs[-1]["state"] == "normal", [r["state"] for r in recs]
            else:  # the bound is used up: lockout, fuel stays cut
                assert recs[-1]["state"] == "lockout"
                assert all(r["fuel_cmd_v"] == 0.0 for r in recs if r["written"])
        fb = rig.loop.fb
        assert fb.auto_recoveries == n and fb.trips == n + 1 and fb.lockouts == 1
        rows = rel_historian_rows(rig)
        assert rows[-1]["auto_recoveries"] == n and rows[-1]["trips"] == n + 1


async def test_resume_over_the_operator_socket_is_validated(rel_rig, tmp_path):
    async with rel_rig() as (rig, _, log):
        server = OperatorServer(rig.loop, tmp_path / "unused.sock")
        await _ticks(rig, 5)
        reply = server.handle({"cmd": "set", "what": "resume"})
        assert not reply["ok"] and "nothing to resume" in reply["message"]
        rig.core.faults.fuel = "nan"
        await _ticks(rig, rig.cfg.fallback.hold_ticks + 3)
        assert rig.loop.state == "safe"
        reply = server.handle({"cmd": "set", "what": "resume"})
        assert not reply["ok"] and "not GOOD" in reply["message"]
        assert server.handle({"cmd": "set", "what": "resume", "value": "now"})["ok"] is False
        rig.core.faults.fuel = None
        await _ticks(rig, 3)
        assert rig.loop.state == "lockout"
        reply = server.handle({"cmd": "set", "what": "resume"})
        assert reply["ok"] and reply["message"].startswith("accepted")
        (rec,) = await _ticks(rig, 1)
        assert rec["state"] == "normal"
        assert log.named("resume refused") and log.named("resume requested")


async def test_historian_new_columns_come_after_the_old_ones(rel_rig):
    async with rel_rig() as (rig, _, _):
        recs = await _ticks(rig, 3)
        cols = list(rel_historian_rows(rig)[-1])
        new = ["trips", "lockouts", "resumes", "auto_recoveries", "fuel_ref_lpm"]
        assert cols[-len(new) :] == new
        assert cols.index("reconnects") < cols.index("trips")
        assert all(k in recs[-1] for k in new)


# ----------------------------------------------------------------------------- a second master
async def test_two_daemons_on_one_plc_both_alarm_foreign_writer_and_only_zero_fuel_reaches_it(rel_rig):
    async with rel_rig() as (rig, _, log_a):
        await _ticks(rig, 5)
        cfg = rig.cfg
        log_b = RecordingLog()
        port_b = ModbusPort(rig.core.regmap, "127.0.0.1", rig.emu.port, timeout_s=cfg.plc.timeout_s)
        clock_b = FakeClock(5000.0)
        b = ControlLoop(
            cfg,
            port_b,
            build_controller(cfg.control, "nsmpc"),
            clock_b,
            setpoints=rig.store.load(),
            regmap=rig.core.regmap,
            log=log_b,
        )
        fuels = _spy_writes(rig.core)
        try:
            recs_a, recs_b = [], []
            for _ in range(12):
                clock_b.advance(1.0)
                recs_b.append(await b.tick())  # B starts while A is running
                recs_a.extend(await _ticks(rig, 1))
            first_a = next(i for i, r in enumerate(recs_a) if "foreign_writer" in r["alarms"])
            first_b = next(i for i, r in enumerate(recs_b) if "foreign_writer" in r["alarms"])
            assert first_a <= 1 and first_b <= 2, (first_a, first_b)  # within 2 ticks of B's first write
            # from the tick both have seen it on, the PLC receives 0 V fuel only
            n_before = 2 * (max(first_a, first_b) + 1)
            assert all(f == 0.0 for f in fuels[n_before:]), fuels
            assert rig.core.holding_values["fuel_cmd"] == 0.0
            for loop in (rig.loop, b):
                assert loop.state in ("safe", "lockout") and loop.fb.trips == 1
                assert "foreign_writer" in loop.ops.status()["alarms"]
                assert "foreign_writer" in (loop.fb.request_resume() or "")  # refused while both write
            assert log_a.named("alarm raised") and any(
                kw.get("alarm") == "foreign_writer" for kw in log_b.named("alarm raised")
            )
            # B goes away: A's writes read back as its own again; after foreign_quiet_ticks A may resume
            port_b.close()
            quiet = await _ticks(rig, cfg.fallback.foreign_quiet_ticks + 1)
            assert quiet[-1]["state"] == "lockout"
            assert all(r["fuel_cmd_v"] == 0.0 for r in quiet)
            assert rig.loop.ops.request_resume().ok
            (rec,) = await _ticks(rig, 1)
            assert rec["state"] == "normal" and "foreign_writer" not in rec["alarms"]
        finally:
            port_b.close()


async def test_readback_sees_a_single_foreign_write_between_two_ticks(rel_rig):
    """One FC16 from another client between two of our ticks (a test tool, a careless engineer) is seen on
    the next tick: foreign_writer, safe, lockout."""
    from pymodbus.client import AsyncModbusTcpClient

    async with rel_rig() as (rig, _, log):
        await _ticks(rig, 5)
        other = AsyncModbusTcpClient(
            "127.0.0.1", port=rig.emu.port, timeout=0.5, retries=0, reconnect_delay=0
        )
        assert await other.connect()
        try:
            rm = rig.core.regmap
            hv = rig.core.holding_values
            image = rm.encode_holding(dict(hv, fuel_cmd=2.0))  # same heartbeat, only the fuel changed
            reply = await other.write_registers(rm.holding_start, image, device_id=rm.unit_id)
            assert not reply.isError()
        finally:
            other.close()
        (rec,) = await _ticks(rig, 1)
        assert "foreign_writer" in rec["alarms"] and rec["state"] == "safe"
        assert rec["fuel_cmd_v"] == 0.0 and rig.core.holding_values["fuel_cmd"] == 0.0
        assert "fuel_cmd 2 V" in rig.loop.ops.status()["alarms"]["foreign_writer"]


async def test_the_lockout_survives_a_restart_of_the_daemon(rel_rig, tmp_path):
    marker = tmp_path / "lockout"
    async with rel_rig(lockout_path=marker) as (rig, _, log):
        await _ticks(rig, 5)
        assert not marker.exists()
        rig.core.faults.fuel = "nan"
        await _ticks(rig, rig.cfg.fallback.hold_ticks + 2)
        assert rig.loop.state == "safe" and marker.exists()
        rig.core.faults.fuel = None
        await _ticks(rig, 3)
        assert rig.loop.state == "lockout"
        # the daemon dies here and is restarted (systemd Restart=): a new loop on the same state directory
        rig.loop.port.close()
        log2 = RecordingLog()
        port2 = ModbusPort(rig.core.regmap, "127.0.0.1", rig.emu.port, timeout_s=rig.cfg.plc.timeout_s)
        loop2 = ControlLoop(
            rig.cfg,
            port2,
            build_controller(rig.cfg.control, "nsmpc"),
            rig.clock,
            setpoints=rig.store.load(),
            regmap=rig.core.regmap,
            log=log2,
            lockout_path=marker,
        )
        fuels = _spy_writes(rig.core)
        try:
            recs = []
            for _ in range(10):
                rig.clock.advance(1.0)
                recs.append(await loop2.tick())
            assert all(r["state"] == "lockout" for r in recs)
            assert fuels and all(f == 0.0 for f in fuels)  # no fuel by itself after the restart
            assert log2.named(
                "lockout kept from before the restart: fuel stays cut until `shsts-rt set resume`"
            )
            assert loop2.ops.request_resume().ok
            rig.clock.advance(1.0)
            assert (await loop2.tick())["state"] == "normal"
            assert not marker.exists()
        finally:
            port2.close()


async def test_a_glitch_during_the_ramp_does_not_skip_the_rest_of_it(rel_rig):
    async with rel_rig() as (rig, _, log):
        await _ticks(rig, 5)
        rig.core.faults.fuel = "nan"
        await _ticks(rig, rig.cfg.fallback.hold_ticks + 2)
        rig.core.faults.fuel = None
        await _ticks(rig, 3)
        assert rig.loop.ops.request_resume().ok
        ramp = await _ticks(rig, 8)
        rig.core.faults.fuel_spike = 30.0  # one implausible sample: hold for a tick or two
        glitch = await _ticks(rig, 6)
        assert any(r["state"] == "hold" for r in glitch) and glitch[-1]["state"] == "normal"
        rate = rig.cfg.fallback.resume_ramp_lpm_per_s * rig.cfg.loop.period_s
        refs = [r["fuel_ref_lpm"] for r in ramp + glitch if r["state"] == "normal"]
        assert all(b - a <= rate + 1e-9 for a, b in zip(refs, refs[1:], strict=False)), refs
        assert refs[-1] < REL_FUEL_068 - 1.0  # still ramping, not back at the setpoint in one step


async def test_set_resume_from_the_command_line(rel_rig, tmp_path, capsys):
    from shsts_rt.cli import main

    async with rel_rig() as (rig, _, log):
        server = OperatorServer(rig.loop, tmp_path / "op.sock")
        await server.start()
        try:
            await _ticks(rig, 3)
            rc = await asyncio.to_thread(main, ["set", "resume", "--socket", str(server.path)])
            assert rc == 2 and "nothing to resume" in capsys.readouterr().err
            rig.core.faults.fuel = "nan"
            await _ticks(rig, rig.cfg.fallback.hold_ticks + 2)
            rig.core.faults.fuel = None
            await _ticks(rig, 3)
            rc = await asyncio.to_thread(main, ["set", "resume", "--socket", str(server.path)])
            assert rc == 0 and capsys.readouterr().out.startswith("accepted")
            (rec,) = await _ticks(rig, 1)
            assert rec["state"] == "normal"
            assert await asyncio.to_thread(main, ["set", "fuel", "--socket", str(server.path)]) == 2
            assert "needs a value" in capsys.readouterr().err
        finally:
            await server.close()


async def test_a_manual_fuel_voltage_is_not_reapplied_as_a_step_after_resume(rel_rig):
    async with rel_rig() as (rig, _, log):
        recs = await _ticks(rig, 5)
        assert rig.loop.ops.set_mode("fuel", "manual").ok  # manual at the present ~3.4 V
        v = rig.loop.ops.manual_v["fuel"]
        assert v > 3.0
        rig.core.faults.fuel = "nan"
        await _ticks(rig, rig.cfg.fallback.hold_ticks + 2)
        rig.core.faults.fuel = None
        lock = await _ticks(rig, 3)
        assert lock[-1]["state"] == "lockout" and all(r["fuel_cmd_v"] == 0.0 for r in lock)
        assert rig.loop.ops.request_resume().ok
        after = await _ticks(rig, 3)
        assert all(r["fuel_cmd_v"] == 0.0 for r in after)  # manual restarts from the pump's 0 V
        assert rig.loop.ops.manual_v["fuel"] == 0.0 and recs
        assert rig.loop.ops.set_mode("fuel", "manual", 1.5).ok  # the operator raises it, step-limited
        (rec,) = await _ticks(rig, 1)
        assert rec["fuel_cmd_v"] == pytest.approx(1.5)
