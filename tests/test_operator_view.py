"""What the operator sees: `status` (measured AFR beside its target, what `set afr` acts on, the outputs,
one line when they are forced and what clears it), `set` replies while the outputs are forced,
`status --watch --once`, and the CLI's own refusals (a setpoint without a unit, `set mode` without a
channel). Real daemon loop on the lockstep emulator over loopback Modbus, real Unix socket, real CLI."""

from __future__ import annotations

import asyncio

import pytest

from shsts_rt import cli
from shsts_rt.control import build_controller
from shsts_rt.daemon.config import load_daemon_config
from shsts_rt.daemon.operator import OperatorServer, forced_outputs, format_status, sparkline
from shsts_rt.sim.rig import build_rig as lockstep_rig

FUEL_068 = 0.068 * 60 / 0.78


async def shell(*argv: str) -> int:
    return await asyncio.to_thread(cli.main, list(argv))


def rig(tmp_path):
    cfg = load_daemon_config()
    return lockstep_rig(tmp_path, settle=(FUEL_068, 1.0), controller=build_controller(cfg.control, "nsmpc"))


async def test_status_shows_measured_afr_outputs_and_what_afr_acts_on(tmp_path, capsys):
    sock = tmp_path / "op.sock"
    async with rig(tmp_path) as r:
        server = OperatorServer(r.loop, sock)
        await server.start()
        try:
            await r.run(5)
            capsys.readouterr()
            assert await shell("status", "--socket", str(sock)) == 0
            out = capsys.readouterr().out
            afr_row = next(line for line in out.splitlines() if line.startswith("AFR"))
            assert "14.70 target" in afr_row and "measured" in afr_row
            measured = float(afr_row.split("target")[1].split("measured")[0])
            assert measured == pytest.approx(14.7, rel=0.05)
            assert "the coordinator holds the measured ratio at the target" in out
            fuel_row = next(line for line in out.splitlines() if line.startswith("fuel "))
            assert f"{r.records[-1]['fuel_cmd_v']:.3f} V" in fuel_row  # the actual output
            assert "OUTPUTS FORCED" not in out
            # a fuel setpoint 14 % lean of the target: the target is not what sets the ratio any more
            assert await shell("set", "fuel", "4.5", "L/min", "--socket", str(sock)) == 0
            assert capsys.readouterr().out.startswith("accepted: fuel 4.5 L/min")
            await r.run(1)
            assert await shell("status", "--socket", str(sock)) == 0
            out = capsys.readouterr().out
            assert "not applied: the fuel/air setpoints give AFR 17.1" in out
        finally:
            await server.close()


async def test_plc_trip_is_one_line_with_its_reset_and_set_says_outputs_stay_at_0v(tmp_path, capsys):
    sock = tmp_path / "op.sock"
    async with rig(tmp_path) as r:
        server = OperatorServer(r.loop, sock)
        await server.start()
        try:
            await r.run(3)
            r.core.advance(r.core.watchdog_s + 0.5)  # no heartbeat change for longer than the watchdog
            r.core.refresh_inputs()
            assert r.core.tripped
            (rec,) = await r.run(1)
            assert rec["state"] == "safe"
            capsys.readouterr()
            assert await shell("status", "--socket", str(sock)) == 0
            out = capsys.readouterr().out
            forced = [line for line in out.splitlines() if line.startswith("OUTPUTS FORCED")]
            assert len(forced) == 1
            assert "PLC watchdog tripped" in forced[0] and "`shsts-rt set reset plc`" in forced[0]
            assert await shell("set", "fuel", "5.0", "L/min", "--socket", str(sock)) == 0
            reply = capsys.readouterr().out
            assert reply.startswith("accepted: fuel 5 L/min")
            assert "but outputs stay at 0 V until `shsts-rt set reset plc`" in reply
            assert await shell("set", "reset", "plc", "--socket", str(sock)) == 0
            assert "stay at 0 V" not in capsys.readouterr().out  # the reset itself is not "accepted, but"
            recs = await r.run(6)
            # the trip was a safe state: fuel stays cut (lockout) until the operator re-admits it
            assert recs[-1]["state"] == "lockout"
            capsys.readouterr()
            assert await shell("status", "--socket", str(sock)) == 0
            forced = [ln for ln in capsys.readouterr().out.splitlines() if ln.startswith("OUTPUTS FORCED")]
            assert len(forced) == 1 and "lockout" in forced[0] and "`shsts-rt set resume`" in forced[0]
            assert await shell("set", "resume", "--socket", str(sock)) == 0
            recs = await r.run(6)
            assert recs[-1]["state"] == "normal"
            capsys.readouterr()
            assert await shell("status", "--socket", str(sock)) == 0
            assert "OUTPUTS FORCED" not in capsys.readouterr().out
        finally:
            await server.close()


async def test_status_watch_once_draws_a_frame_with_trends(tmp_path, capsys):
    sock = tmp_path / "op.sock"
    async with rig(tmp_path) as r:
        server = OperatorServer(r.loop, sock)
        await server.start()
        try:
            await r.run(3)
            capsys.readouterr()
            assert await shell("status", "--watch", "--once", "--socket", str(sock)) == 0
            out = capsys.readouterr().out
        finally:
            await server.close()
    assert out.startswith("state normal")
    assert "\x1b[" not in out  # not a terminal: no screen control
    trend = out.split("trend (last 1 ticks")[1].splitlines()
    labels = [line.split()[0] for line in trend[1:4]]
    assert labels == ["fuel", "air", "AFR"]
    assert "L/min" in trend[1] and "kg/s" in trend[2]


def test_sparkline_scales_and_marks_gaps():
    assert sparkline([0.0, 1.0, None, 0.5]) == "▁█ ▄"
    assert sparkline([2.0, 2.0]) == "▁▁"
    assert sparkline([None]) == ""


@pytest.mark.parametrize(
    ("argv", "says"),
    [
        (("set", "fuel", "4.6"), "a fuel setpoint needs a unit: L/min, L/h, kg/s, g/s, kg/h"),
        (("set", "air", "1.0"), "an air setpoint needs a unit: kg/s, g/s"),
        (("set", "mode", "auto"), "`set mode` needs a mode and a channel"),
        (("set", "fuel"), "`set fuel` needs a value and a unit"),
        (("set", "turbo", "1"), "unknown setting 'turbo'"),
    ],
)
def test_cli_refuses_before_asking_the_daemon(tmp_path, capsys, argv, says):
    # no daemon at this socket: the refusal (exit 2) comes before any connection attempt (which would be 1)
    assert cli.main([*argv, "--socket", str(tmp_path / "none.sock")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("shsts-rt set: refused: ") and says in err
    assert err.count("\n") == 1


@pytest.mark.parametrize(
    ("st", "reason", "clears"),
    [
        (
            {"state": "safe", "alarms": {"plc_watchdog_tripped": "x"}, "link": True},
            "PLC watchdog",
            "reset plc",
        ),
        ({"state": "lockout", "alarms": {}, "link": True}, "lockout", "set resume"),
        ({"state": "safe", "alarms": {}, "link": True}, "safe state", "inputs are good again"),
        ({"state": "hold", "alarms": {}, "link": True}, "held", "inputs are good again"),
        ({"state": "normal", "alarms": {"plc_local": "x"}, "link": True}, "local/manual", "remote"),
    ],
)
def test_forced_outputs_names_the_cause_and_the_way_out(st, reason, clears):
    got = forced_outputs(st)
    assert got is not None and reason in got[0] and clears in got[1]
    text = format_status({**st, "forced": {"reason": got[0], "clears": got[1]}})
    assert sum(line.startswith("OUTPUTS FORCED") for line in text.splitlines()) == 1


def test_normal_state_forces_nothing():
    assert forced_outputs({"state": "normal", "alarms": {}, "link": True}) is None
