"""Communication faults against the lockstep emulator, each with its expected reaction (issue 6, part 1).

The daemon's real ControlLoop + NSMPC + ModbusPort talk Modbus/TCP over loopback to the emulator, through a
FaultProxy (shsts_rt.hil.soak) where the emulator's own fault injection cannot produce the fault (RST
mid-request, truncated frames, wrong replies, late answers re-stamped with the next transaction id).
Every reaction is asserted in ticks of the FakeClock loop; nothing waits on the wall clock except the
bounded request timeout that a silent or late peer costs by its nature (0.25 s here: generous, so a
loaded CI machine does not time out a healthy request).

Policy under test (daemon/loop.py docstring, reliability-and-safety.md §2, §5.1):
a link or read fault -> ``hold`` (last commands kept) for ``fallback.hold_ticks`` ticks, then ``safe``;
back to ``normal`` after ``fallback.recover_ticks`` good ticks, re-initialised from what the actuators have
(bumpless); a PLC watchdog trip -> ``safe`` at once, left only after an operator reset.
"""

from __future__ import annotations

import asyncio
import dataclasses
import json
import math
import socket
import sys

import pytest
from conftest import REL_FUEL_068, rel_historian_rows
from pymodbus.client import AsyncModbusTcpClient
from pymodbus.exceptions import ModbusException

from shsts_rt.clock import FakeClock
from shsts_rt.control import build_controller
from shsts_rt.daemon.app import run_daemon
from shsts_rt.daemon.config import load_daemon_config
from shsts_rt.io.modbus import ModbusPort
from shsts_rt.io.port import LinkDown
from shsts_rt.registers import CMD_REMOTE_ENABLE, CMD_WATCHDOG_RESET, STATUS_WATCHDOG_TRIPPED, RegisterMap
from shsts_rt.sim.emulator.plc import PlcCore
from shsts_rt.sim.emulator.server import Emulator
from shsts_rt.sim.plant import Plant, load_plant_config

BUMP_FUEL_V = 0.2  # largest allowed jump of the fuel command across a recovered fault (bumpless)
BUMP_AIR_V = 0.05


async def _ticks(rig, n):
    """Run n ticks; return their records together with the PLC's input image just before each tick."""
    out = []
    for _ in range(n):
        before = rig.core.input_values
        (rec,) = await rig.run(1)
        out.append((rec, before))
    return [r for r, _ in out], [b for _, b in out]


def _no_stale(recs, befores):
    """A tick with the link up recorded exactly the image the PLC held when the tick started (nothing else
    changes it before the tick's read): anything else is a late or foreign reply taken as current."""
    for rec, b in zip(recs, befores, strict=True):
        if rec["link"]:
            assert (rec["fuel_lpm"], rec["air_kg_s"], rec["plc_cycle"]) == (
                b["fuel_flow"],
                b["air_flow"],
                b["plc_cycle"],
            ), rec["k"]


def _assert_recovered_bumpless(before, recs, rig, within):
    """Back in normal within ``within`` ticks of the fault ending, and the first normal command continues
    from the last command written before the fault (or from what the actuators have, if that changed)."""
    states = [r["state"] for r in recs]
    assert "normal" in states[: within + 1], states
    first = recs[states.index("normal")]
    assert math.isfinite(first["fuel_cmd_v"]) and math.isfinite(first["air_cmd_v"])
    assert abs(first["fuel_cmd_v"] - before["fuel_cmd_v"]) < BUMP_FUEL_V, (first["fuel_cmd_v"], before)
    assert abs(first["air_cmd_v"] - before["air_cmd_v"]) < BUMP_AIR_V
    assert recs[-1]["state"] == "normal" and recs[-1]["written"]


# ----------------------------------------------------------------------------- refused at start
async def test_refused_at_start_waits_retries_reports_then_runs(tmp_path, monkeypatch):
    """PLC down at start: the daemon does not exit, tries once per tick, says so via sd_notify STATUS and
    `status`, pings the systemd watchdog every tick (a PLC outage is not a reason to restart it), and takes
    over bumplessly on the first tick after the PLC comes up."""
    # a free loopback port nobody listens on (bound, then closed)
    probe = socket.socket()
    probe.bind(("127.0.0.1", 0))
    plc_port = probe.getsockname()[1]
    probe.close()

    notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    notify_path = tmp_path / "notify.sock"
    notify.bind(str(notify_path))
    notify.setblocking(False)
    monkeypatch.setenv("NOTIFY_SOCKET", str(notify_path))
    messages: list[str] = []
    aloop = asyncio.get_running_loop()

    async def drain():
        while True:
            messages.append((await aloop.sock_recv(notify, 65536)).decode())

    drainer = aloop.create_task(drain())
    cfg = load_daemon_config()
    cfg = dataclasses.replace(cfg, plc=dataclasses.replace(cfg.plc, timeout_s=0.05))
    regmap = RegisterMap.from_file()
    plant = Plant(load_plant_config(), seed=0)
    core = PlcCore(plant, regmap, mode="lockstep")
    core.preset(*plant.settle(REL_FUEL_068, 1.0))
    core.refresh_inputs()
    state_dir = tmp_path / "state"
    state_dir.mkdir()
    (state_dir / "setpoints.yaml").write_text(f"fuel_lpm: {REL_FUEL_068}\nair_kg_s: 1.0\nafr: 14.7\n")
    recs: list[dict] = []
    reached = {n: asyncio.Event() for n in ("waiting", "linked", "done")}

    def on_tick(rec):
        recs.append(rec)
        if rec["k"] >= 5:
            reached["waiting"].set()
        if rec["link"]:
            reached["linked"].set()
        if sum(r["state"] == "normal" for r in recs) >= 5 or len(recs) > 50000:
            reached["done"].set()
            loop.stop()

    ready = asyncio.Event()
    loops: list = []
    task = aloop.create_task(
        run_daemon(
            cfg,
            state_dir=state_dir,
            plc=("127.0.0.1", plc_port),
            wall_period_s=1.0,
            quiet=True,
            clock=FakeClock(),
            controller=build_controller(cfg.control, "nsmpc"),
            ready=ready,
            loop_out=loops,
        )
    )
    emu = None
    try:
        await asyncio.wait_for(ready.wait(), 10)
        loop = loops[0]
        loop.on_tick = on_tick
        await asyncio.wait_for(reached["waiting"].wait(), 10)
        # `shsts-rt status` over the operator socket while the PLC is down
        reader, writer = await asyncio.open_unix_connection(str(state_dir / "shsts-rt.sock"))
        writer.write(b'{"cmd": "status"}\n')
        st = json.loads(await asyncio.wait_for(reader.readline(), 10))["status"]
        writer.close()
        assert st["link"] is False and st["state"] == "start"
        assert "unreachable" in st["alarms"]["link_down"]
        assert not any(r["written"] for r in recs)  # nothing is written while nothing is known
        emu = Emulator(core, host="127.0.0.1", port=plc_port)
        await emu.start()
        await asyncio.wait_for(reached["linked"].wait(), 10)
        await asyncio.wait_for(reached["done"].wait(), 10)
        assert await asyncio.wait_for(task, 10) == 0
    finally:
        if not task.done():
            task.cancel()
        if emu is not None:
            await emu.stop()
        drainer.cancel()
        notify.close()
    down = [r for r in recs if not r["link"]]
    first_up = next(i for i, r in enumerate(recs) if r["link"])
    assert all(r["state"] == "start" for r in down)
    assert recs[first_up]["state"] == "normal"  # the first tick with the PLC: bumpless take-over
    assert abs(recs[first_up]["fuel_cmd_v"] - plant.settle(REL_FUEL_068, 1.0)[0]) < BUMP_FUEL_V
    # sd_notify: READY with "waiting for PLC", a WATCHDOG ping for every tick, then STATUS normal, STOPPING
    text = "\n".join(messages)
    assert messages[0].startswith("READY=1") and "STATUS=waiting for PLC" in messages[0]
    assert sum(m == "WATCHDOG=1" for m in messages) == len(recs)
    assert any(m.startswith("STATUS=normal") for m in messages)
    assert "STOPPING=1" in text


async def test_unreachable_at_start_exits_3_when_configured_not_to_wait(tmp_path, capsys):
    probe = socket.socket()
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    cfg = load_daemon_config()
    cfg = dataclasses.replace(
        cfg, plc=dataclasses.replace(cfg.plc, timeout_s=0.05, wait_at_start=False, start_attempts=3)
    )
    code = await run_daemon(
        cfg, state_dir=tmp_path, plc=("127.0.0.1", port), quiet=True, clock=FakeClock(), wall_period_s=1.0
    )
    assert code == 3
    err = capsys.readouterr().err
    assert f"127.0.0.1:{port} unreachable after 3 attempts" in err


# ------------------------------------------------------------------------- reset, truncation, wrong replies
@pytest.mark.parametrize(
    ("mode", "fc"),
    [
        ("reset", 4),
        ("reset", 16),
        ("truncate", 4),
        ("truncate", 16),
        ("wrong_fc", 4),
        ("short_reply", 4),
        ("wrong_fc", 16),
    ],
)
async def test_proxy_faults_one_bad_exchange(rel_rig, mode, fc):
    """One request answered by an RST, half a frame, a reply of the wrong type or a register short: the
    tick reports the link down (never a crash, never a decoded half-frame), holds, reconnects on the next
    tick and returns to normal bumplessly; the event is in the log and in the historian."""
    async with rel_rig(proxy=True) as (rig, proxy, log):
        recs, befores = await _ticks(rig, 5)
        last_good = recs[-1]
        hr_before = rig.core.holding_values
        proxy.arm(mode, fcs={fc}, count=1)
        (bad,), bb = await _ticks(rig, 1)
        assert proxy.injected == 1
        assert "link_down" in bad["alarms"] and not bad["written"]
        if fc == 4:  # the read failed: the loop holds at once
            assert not bad["link"] and bad["state"] == "hold"
        # the PLC still drives what was written before the fault (a failed FC16 reply may still have been
        # executed by the PLC: then it holds the new command, which the daemon adopts on reconnect)
        hr_now = rig.core.holding_values
        if hr_now["heartbeat"] == hr_before["heartbeat"]:
            assert (hr_now["fuel_cmd"], hr_now["air_cmd"]) == (hr_before["fuel_cmd"], hr_before["air_cmd"])
        recs2, befores2 = await _ticks(rig, 6)
        assert recs2[0]["link"] and recs2[0]["written"]  # reconnected on the very next tick
        _assert_recovered_bumpless(last_good, recs2, rig, within=rig.cfg.fallback.recover_ticks + 1)
        _no_stale(recs + [bad] + recs2, befores + bb + befores2)
        assert log.named("link lost") and log.named("link restored")
        rows = rel_historian_rows(rig)
        row = next(r for r in rows if r["k"] == bad["k"])
        assert "link_down" in row["alarms"] and row["written"] == 0
        assert len(rows) == rig.loop.k  # every tick has its row


async def test_reset_on_every_request_for_several_ticks_goes_safe_then_recovers(rel_rig):
    async with rel_rig(proxy=True) as (rig, proxy, log):
        recs, _ = await _ticks(rig, 5)
        last = recs[-1]
        hold = rig.cfg.fallback.hold_ticks
        proxy.arm("reset")
        bad, _ = await _ticks(rig, hold + 3)
        assert [r["state"] for r in bad] == ["hold"] * hold + ["safe"] * 3
        assert not any(r["written"] for r in bad)
        # the PLC keeps what was last written (its own watchdog is the barrier once the link is gone)
        assert rig.core.holding_values["fuel_cmd"] == pytest.approx(last["fuel_cmd_v"], abs=1e-6)
        proxy.arm("pass")
        rec2, _ = await _ticks(rig, 8)
        fb = rig.cfg.fallback
        # in safe the returning link carries the safe commands; fuel stays cut (lockout) until the operator's
        # resume, then the controller restarts from them
        assert all(r["state"] == "lockout" and r["fuel_cmd_v"] == fb.safe_fuel_cmd_v for r in rec2)
        assert all(r["written"] for r in rec2)
        assert rig.loop.ops.request_resume().ok
        rec3, _ = await _ticks(rig, 2)
        assert rec3[0]["state"] == "normal"
        assert abs(rec3[0]["fuel_cmd_v"] - fb.safe_fuel_cmd_v) < 0.25 * last["fuel_cmd_v"]


# ----------------------------------------------------------------------------- silent peer, delays
async def test_silent_peer_each_tick_bounded_hold_then_safe_then_recovery(rel_rig):
    async with rel_rig() as (rig, _, log):
        recs, _ = await _ticks(rig, 5)
        last = recs[-1]
        hold = rig.cfg.fallback.hold_ticks
        rig.emu.set_silent(True)
        bad, _ = await _ticks(rig, hold + 2)
        assert all(not r["link"] and not r["written"] for r in bad)
        assert [r["state"] for r in bad] == ["hold"] * hold + ["safe"] * 2
        assert all("no answer" in r["alarms"] or "link_down" in r["alarms"] for r in bad)
        # a silent link is dropped after each timeout: connections do not pile up on the server
        assert rig.emu.connections <= 2
        rig.emu.set_silent(False)
        rec2, _ = await _ticks(rig, 6)
        assert rec2[0]["link"]
        assert rec2[-1]["state"] == "lockout"  # fuel stays cut until the operator resumes
        assert rig.loop.ops.request_resume().ok
        rec2, _ = await _ticks(rig, 2)
        assert rec2[-1]["state"] == "normal"
        assert rig.loop.link_losses >= 1 and log.named("link lost")
        assert last["fuel_cmd_v"] > 1.0  # the loop was really running before the outage


@pytest.mark.parametrize("factor", [0.3, 3.0])
async def test_delayed_answers_inside_and_past_the_timeout(rel_rig, factor):
    """Answers 0.3 x timeout late are simply slow (normal operation); 3 x timeout late are a fault: the
    late answers are never taken as current, and the loop recovers once the PLC is prompt again."""
    async with rel_rig() as (rig, _, log):
        recs, befores = await _ticks(rig, 4)
        rig.emu.set_delay(factor * rig.cfg.plc.timeout_s)
        bad, bb = await _ticks(rig, 3)
        if factor < 1:
            assert all(r["link"] and r["written"] and r["state"] == "normal" for r in bad)
        else:
            assert all(not r["link"] for r in bad)
            assert [r["state"] for r in bad] == ["hold"] * 3
        rig.emu.set_delay(0.0)
        rec2, b2 = await _ticks(rig, 5)
        _no_stale(recs + bad + rec2, befores + bb + b2)
        assert rec2[-1]["state"] == "normal"
        _assert_recovered_bumpless(recs[-1], rec2, rig, within=rig.cfg.fallback.recover_ticks + 1)


async def test_write_executed_after_the_client_gave_up_is_adopted(rel_rig):
    """The PLC executes an FC16 only after the client gave up on it (the write is answered 2 x timeout
    late): the daemon must neither assume the write never happened nor fight the PLC. It reads the holding
    registers back on reconnect and continues from them; the heartbeat keeps moving, the PLC never trips."""
    async with rel_rig() as (rig, _, log):
        await _ticks(rig, 5)
        core, emu = rig.core, rig.emu
        landed = asyncio.Event()
        # the tick's last read is the FC3 read-back of the holding registers (second-master check)
        orig_read, orig_write = core.read_holding, core.write_holding

        def read_then_slow_write():
            emu.set_delay(2 * rig.cfg.plc.timeout_s)  # the tick's next request, its FC16, will be late
            core.read_holding = orig_read
            return orig_read()

        def write(address, values):
            code = orig_write(address, values)
            landed.set()
            return code

        core.read_holding = read_then_slow_write
        core.write_holding = write
        (bad,), _ = await _ticks(rig, 1)
        emu.set_delay(0.0)
        assert not bad["written"] and "link_down" in bad["alarms"]
        await asyncio.wait_for(landed.wait(), 5)  # the emulator's own (late) handler, bounded
        assert core.holding_values["heartbeat"] == (bad["heartbeat"] + 1) & 0xFFFF  # it did execute
        hbs = []
        recs, _ = await _ticks(rig, 6)
        for _ in range(3):
            await _ticks(rig, 1)
            hbs.append(core.holding_values["heartbeat"])
        assert hbs == [hbs[0], (hbs[0] + 1) & 0xFFFF, (hbs[0] + 2) & 0xFFFF]  # moves every tick
        assert not core.tripped
        assert recs[-1]["state"] == "normal"
        assert log.named("PLC holds other commands than last written") or recs[0]["state"] == "normal"


# ----------------------------------------------------------------------------- late answers (P8)
async def test_late_answer_restamped_with_next_tid_fools_a_naive_client_but_not_the_port(rel_rig):
    """pymodbus-3.16.md P8: a reply that arrives after the timeout, carrying the next request's
    transaction id. A plain pymodbus client that keeps the connection takes it as the answer to the next
    request (the control experiment shows the injected fault is real); ModbusPort closes the link on a
    timeout, so the stale reply can never be matched to a later request."""
    async with rel_rig(proxy=True) as (rig, proxy, log):
        await _ticks(rig, 3)
        rm = rig.core.regmap
        # control experiment: a naive client on the same proxy
        naive = AsyncModbusTcpClient("127.0.0.1", port=proxy.port, timeout=0.25, retries=0, reconnect_delay=0)
        assert await naive.connect()
        try:
            proxy.arm("stale", fcs={4}, count=1)
            with pytest.raises(ModbusException):
                await naive.read_input_registers(0, count=rm.input_count, device_id=1)
            old_cycle = rig.core.plc_cycle
            rig.core.refresh_inputs()  # the PLC scans: the current image now has cycle + 1
            reply = await naive.read_input_registers(0, count=rm.input_count, device_id=1)
            got = rm.decode_inputs(list(reply.registers))
            assert got["plc_cycle"] == old_cycle != rig.core.plc_cycle  # the stale image, taken as current
        finally:
            naive.close()
        # the daemon's port on the same fault
        port = ModbusPort(rm, "127.0.0.1", proxy.port, timeout_s=0.25)
        assert await port.connect()
        proxy.arm("stale", fcs={4}, count=1)
        with pytest.raises(LinkDown):
            await port.read_inputs()
        rig.core.refresh_inputs()
        assert await port.connect()
        fresh = await port.read_inputs()
        assert fresh["plc_cycle"] == rig.core.plc_cycle
        port.close()


@pytest.mark.parametrize("fc", [4, 16])
async def test_late_answers_in_the_loop_are_never_taken_as_current(rel_rig, fc):
    async with rel_rig(proxy=True) as (rig, proxy, log):
        recs, befores = await _ticks(rig, 3)
        for _ in range(4):  # a late answer every other tick
            proxy.arm("stale", fcs={fc}, count=1)
            r1, b1 = await _ticks(rig, 2)
            recs += r1
            befores += b1
        r2, b2 = await _ticks(rig, 5)
        _no_stale(recs + r2, befores + b2)
        assert proxy.injected == 4
        assert sum(not r["link"] or not r["written"] for r in recs) >= 4
        assert r2[-1]["state"] == "normal"
        assert not rig.core.tripped


# ----------------------------------------------------------------------------- Modbus exceptions
@pytest.mark.parametrize("code", [2, 4, 6, 11])
async def test_exception_on_read(rel_rig, code):
    async with rel_rig() as (rig, _, log):
        recs, _ = await _ticks(rig, 5)
        rig.emu.set_exception(code, fc=4)
        bad, _ = await _ticks(rig, 2)
        assert all(f"exception {code}" in str(rig.loop.ops.status()["alarms"]) or not r["link"] for r in bad)
        assert [r["state"] for r in bad] == ["hold", "hold"]
        assert all(not r["written"] for r in bad)
        rig.emu.set_exception(None, fc=4)
        rec2, _ = await _ticks(rig, 5)
        _assert_recovered_bumpless(recs[-1], rec2, rig, within=rig.cfg.fallback.recover_ticks + 1)
        rows = rel_historian_rows(rig)
        assert all("link_down" in r["alarms"] for r in rows if r["k"] in {b["k"] for b in bad})


@pytest.mark.parametrize("code", [4, 6])
async def test_exception_on_write_short_keeps_plc_outputs_and_is_bumpless(rel_rig, code):
    """One FC16 answered with an exception: the PLC stores nothing (its outputs and heartbeat stay), the
    daemon raises ``write_refused`` in that tick, does not advance its heartbeat, and the next accepted
    write continues from the last accepted command."""
    async with rel_rig() as (rig, _, log):
        await _ticks(rig, 5)
        assert rig.loop.ops.set_setpoints(fuel_lpm=REL_FUEL_068 + 0.5, air_kg_s=1.1).ok  # a non-zero error
        await _ticks(rig, 3)
        hr = rig.core.holding_values
        rig.emu.set_exception(code, fc=16)
        (bad,), _ = await _ticks(rig, 1)
        assert "write_refused" in bad["alarms"] and not bad["written"] and bad["link"]
        assert f"exception {code}" in rig.loop.ops.status()["alarms"]["write_refused"]
        assert rig.core.holding_values == hr  # the PLC kept the last accepted image, heartbeat included
        assert bad["heartbeat"] == hr["heartbeat"]
        rig.emu.set_exception(None, fc=16)
        rec2, _ = await _ticks(rig, 5)
        assert all(r["written"] for r in rec2)
        # a refused write is a reason to hold (gap 7b: the controller must not step against commands the
        # PLC never applied): the next tick holds (fuel as the PLC has it, air 0 V = the integrating valve
        # holds its position), then recover_ticks GOOD ticks bring it back to normal, bumplessly
        assert rec2[0]["state"] == "hold" and "write_refused" in rec2[0]["alarms"]
        assert (
            rec2[0]["fuel_cmd_v"] == pytest.approx(hr["fuel_cmd"], abs=1e-5) and rec2[0]["air_cmd_v"] == 0.0
        )
        first = next(i for i, r in enumerate(rec2) if r["state"] == "normal")
        assert first <= rig.cfg.fallback.recover_ticks + 1
        assert all(r["state"] == "normal" for r in rec2[first:])
        assert abs(rec2[first]["fuel_cmd_v"] - hr["fuel_cmd"]) < BUMP_FUEL_V, (rec2[first]["fuel_cmd_v"], hr)
        assert abs(rec2[first]["air_cmd_v"]) < BUMP_AIR_V + 0.05  # continues from the held 0 V
        assert log.named("alarm raised")


async def test_exception_on_write_persisting_goes_stale_hold_safe(rel_rig):
    """Writes refused for many ticks: the PLC applies nothing, its cycle counter stops (lockstep: no
    accepted heartbeat, no PLC update), so the inputs go stale after ``quality.stale_ticks``; the loop
    holds, then commands the safe state, which goes out with the first accepted write; then it recovers
    from there (never jumping back to the pre-fault command)."""
    async with rel_rig() as (rig, _, log):
        recs, _ = await _ticks(rig, 8)
        rig.emu.set_exception(4, fc=16)
        hold = rig.cfg.fallback.hold_ticks
        stale = rig.cfg.quality.stale_ticks
        bad, _ = await _ticks(rig, stale + hold + 2)
        states = [r["state"] for r in bad]
        # the first refusal already holds (gap 7b), so the safe state follows hold_ticks after it; the
        # inputs also go stale after stale_ticks, which keeps it there
        assert states == ["normal"] + ["hold"] * hold + ["safe"] * (stale + 1), states
        assert all(not r["written"] for r in bad)
        assert "stale" in rig.loop.ops.status()["alarms"]["fuel_bad"]
        rig.emu.set_exception(None, fc=16)
        rec2, _ = await _ticks(rig, 8)
        fb = rig.cfg.fallback
        assert rec2[0]["written"] and rec2[0]["fuel_cmd_v"] == fb.safe_fuel_cmd_v
        assert rig.core.holding_values["fuel_cmd"] >= 0.0
        assert rec2[-1]["state"] == "lockout"
        assert rig.loop.ops.request_resume().ok
        rec2, _ = await _ticks(rig, 3)
        assert rec2[-1]["state"] == "normal"
        first = next(r for r in rec2 if r["state"] == "normal")
        assert first["fuel_cmd_v"] < 0.5 * recs[-1]["fuel_cmd_v"]  # restarts from the safe state


# ----------------------------------------------------------------------------- PLC restart, watchdog
async def test_plc_restart_that_loses_its_registers(rel_rig):
    """A PLC reboot (registers zero: the PLC has cut fuel) costs exactly one safe entry: the daemon adopts
    the 0 V instead of jumping back, never re-admits fuel by itself (lockout), and after `set resume` fuel
    returns along the bounded ramp of the fuel reference, back to the setpoint."""
    async with rel_rig() as (rig, _, log):
        recs, _ = await _ticks(rig, 8)
        assert recs[-1]["fuel_cmd_v"] > 3.0
        hb_before = rig.core.holding_values["heartbeat"]
        await rig.emu.restart(keep_state=False)
        assert rig.core.holding_values["fuel_cmd"] == 0.0 and rig.core.holding_values["heartbeat"] == 0
        rec2, _ = await _ticks(rig, 20)
        written = [r for r in rec2 if r["written"]]
        assert written and all(r["fuel_cmd_v"] == 0.0 for r in written)  # never above 0 V before resume
        assert rig.loop.fb.trips == 1 and rig.loop.fb.lockouts == 1  # exactly one safe entry
        assert rec2[-1]["state"] == "lockout" and "plc_fuel_cut" in ",".join(r["alarms"] for r in rec2)
        hv = rig.core.holding_values
        assert int(hv["command_word"]) & CMD_REMOTE_ENABLE  # remote enable written again
        assert hv["heartbeat"] > hb_before  # continues after the larger heartbeat: it always moves
        assert log.named("PLC holds other commands than last written")
        assert rig.loop.ops.request_resume().ok
        rec3, _ = await _ticks(rig, 90)
        assert not rig.core.tripped
        assert all(r["state"] == "normal" for r in rec3)
        rate = rig.cfg.fallback.resume_ramp_lpm_per_s * rig.cfg.loop.period_s
        refs = [r["fuel_ref_lpm"] for r in rec3]
        ramp = [x for x in refs if x < REL_FUEL_068 - 1e-9]
        assert len(ramp) >= REL_FUEL_068 / rate - 2  # a ramp, not a step
        assert ramp[0] <= rec2[-1]["fuel_lpm"] + rate + 1e-9  # from the measured flow
        assert all(b - a <= rate + 1e-9 for a, b in zip(refs, refs[1:], strict=False))
        # the flow follows the reference: it never runs ahead of it by more than the loop's noise
        assert all(r["fuel_lpm"] <= r["fuel_ref_lpm"] + 0.3 for r in rec3)
        assert abs(rec3[-1]["fuel_lpm"] - REL_FUEL_068) < 0.05 * REL_FUEL_068  # back on the setpoint
        assert rig.loop.fb.trips == 1 and rig.loop.fb.resumes == 1 and rig.loop.fb.auto_recoveries == 0
        rows = rel_historian_rows(rig)
        assert rows[-1]["k"] == rig.loop.k - 1
        assert (rows[-1]["trips"], rows[-1]["lockouts"], rows[-1]["resumes"]) == (1, 1, 1)


@pytest.mark.parametrize("auto_reset", [False, True])
async def test_plc_watchdog_trip_and_reset(rel_rig, auto_reset):
    cfg = load_daemon_config()
    cfg = dataclasses.replace(
        cfg, fallback=dataclasses.replace(cfg.fallback, auto_reset_plc_watchdog=auto_reset)
    )
    async with rel_rig(cfg=cfg) as (rig, _, log):
        await _ticks(rig, 4)
        words: list[int] = []
        orig_write = rig.core.write_holding

        def write(address, values):
            words.append(int(rig.core.regmap.decode_holding(list(values))["command_word"]))
            return orig_write(address, values)

        rig.core.write_holding = write
        rig.core.advance(rig.core.watchdog_s + 0.5)  # plant time without a heartbeat change: the PLC trips
        rig.core.refresh_inputs()
        assert rig.core.tripped
        (first,), _ = await _ticks(rig, 1)
        assert first["state"] == "safe" and first["plc_status"] & STATUS_WATCHDOG_TRIPPED
        assert "plc_watchdog_tripped" in first["alarms"]
        assert (first["fuel_cmd_v"], first["air_cmd_v"]) == (
            rig.cfg.fallback.safe_fuel_cmd_v,
            rig.cfg.fallback.safe_air_cmd_v,
        )
        if not auto_reset:
            held, _ = await _ticks(rig, 10)
            assert all(r["state"] == "safe" for r in held) and rig.core.tripped  # never resets by itself
            assert "PLC watchdog is tripped" in rig.loop.ops.request_resume().message  # reset plc first
            assert rig.loop.ops.request_reset().ok
            assert log.named("plc watchdog reset requested")
        rec2, _ = await _ticks(rig, 3)
        assert not rig.core.tripped
        # the PLC's latch is reset (by the operator or automatically); the daemon's own is not
        assert rec2[-1]["state"] == "lockout" and all(r["fuel_cmd_v"] == 0.0 for r in rec2)
        assert rig.loop.ops.request_resume().ok
        rec2 = rec2 + (await _ticks(rig, 3))[0]
        normal = [r for r in rec2 if r["state"] == "normal"]
        assert normal and rec2[-1]["state"] == "normal"
        prev = rec2[rec2.index(normal[0]) - 1]
        assert abs(normal[0]["fuel_cmd_v"] - prev["fuel_cmd_v"]) < 1.0  # restarts from the safe 0 V
        rows = rel_historian_rows(rig)
        assert any(int(r["plc_status"]) & STATUS_WATCHDOG_TRIPPED for r in rows)
        # the reset is one pulse of command_word bit 1 (an edge), never held on
        resets = [bool(w & CMD_WATCHDOG_RESET) for w in words]
        assert sum(resets) == 1, words
        assert all(w & CMD_REMOTE_ENABLE for w in words)


if sys.platform != "linux":  # pragma: no cover
    pytestmark = pytest.mark.skip("Linux-only (AF_UNIX notify socket, SO_LINGER RST)")
