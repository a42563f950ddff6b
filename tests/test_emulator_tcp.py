"""The emulator over a real Modbus/TCP socket on loopback (pymodbus client, pyModbusTCP, the CLI).

Time is driven, never waited for: lockstep steps on heartbeat writes; the realtime tests run the
server's own timer on a FakeClock."""

import asyncio
import math
import struct
import sys

import pytest
from pymodbus.client import AsyncModbusTcpClient
from pymodbus.exceptions import ModbusIOException
from pymodbus.pdu.register_message import ReadHoldingRegistersResponse, ReadInputRegistersResponse

from shsts_rt.clock import FakeClock
from shsts_rt.registers import CMD_REMOTE_ENABLE, CMD_WATCHDOG_RESET, STATUS_WATCHDOG_TRIPPED
from shsts_rt.sim.emulator.server import Emulator
from shsts_rt.sim.plant import Plant

EN = CMD_REMOTE_ENABLE


async def read_ir(client, rm):
    rr = await client.read_input_registers(rm.input_start, count=rm.input_count, device_id=rm.unit_id)
    assert isinstance(rr, ReadInputRegistersResponse) and not rr.isError(), rr
    return rm.decode_inputs(rr.registers)


async def read_hr(client, rm):
    rr = await client.read_holding_registers(rm.holding_start, count=rm.holding_count, device_id=rm.unit_id)
    assert isinstance(rr, ReadHoldingRegistersResponse) and not rr.isError(), rr
    return rr.registers


async def write_hr(client, rm, fuel=0.0, air=0.0, hb=0, cw=EN):
    regs = rm.encode_holding({"fuel_cmd": fuel, "air_cmd": air, "heartbeat": hb, "command_word": cw})
    return await client.write_registers(rm.holding_start, regs, device_id=rm.unit_id)


async def tick(client, rm, k, fuel=0.0, air=0.0, cw=EN):
    """The daemon's tick k: read at plant time k, then write commands + heartbeat k+1 (moves to k+1)."""
    ir = await read_ir(client, rm)
    wr = await write_hr(client, rm, fuel, air, (k + 1) & 0xFFFF, cw)
    assert not wr.isError(), wr
    return ir


def f32(x: float) -> float:
    return struct.unpack(">f", struct.pack(">f", x))[0]


async def until(cond, max_yields=200_000):
    for _ in range(max_yields):
        if cond():
            return
        await asyncio.sleep(0)
    raise AssertionError("condition not reached")


# -- the must-show behaviours (lockstep) ---------------------------------------------------------------------
async def test_fuel_step_appears_exactly_after_the_3s_dead_time(emu_lockstep, emu_client, emu_regmap):
    rm, core = emu_regmap, emu_lockstep.core
    ref = Plant(core.plant.cfg)  # independent copy of the same physics, stepped directly
    readings, ref_actual = {}, {0: 0.0}
    for k in range(15):
        cmd = 2.5 if k >= 5 else 0.0
        ir = await tick(emu_client, rm, k, fuel=cmd)
        readings[k] = ir["fuel_flow"]
        ref.step(cmd, 0.0, 1.0)
        ref_actual[k + 1] = ref.actual()[0]
        assert core.plant.t == k + 1
    # the command of tick 5 starts acting at t = 5; the reading sees it from t = 5 + 3 + 1 sample
    assert [readings[k] for k in range(9)] == [0.0] * 9
    assert readings[9] > 3.0  # 2.5 V: 1 s into a 0.36 s lag towards 3.88 L/min
    for k in range(9, 15):
        assert readings[k] == f32(ref_actual[k - 3])
    assert readings[14] == pytest.approx(2.5 * core.plant.fuel_static_gain_lpm_per_v, rel=1e-3)


async def test_air_command_ramps_after_1s_at_the_table3_rate_and_holds(emu_lockstep, emu_client, emu_regmap):
    rm, core = emu_regmap, emu_lockstep.core
    readings = []
    for k in range(20):
        cmd = 1.0 if 2 <= k < 6 else 0.0  # 1 V for 4 s from t = 2
        readings.append((await tick(emu_client, rm, k, air=cmd))["air_flow"])
    k_prime = core.plant.air_integrator_gain
    assert k_prime == pytest.approx(0.261, abs=0.001)  # K_s1 K_s2 K_s3 K_sq / A_p
    assert readings[:4] == [0.0] * 4  # acts from t = 2, seen 1 s later; t = 3 still shows q(2) = 0
    assert readings[4] > 0.0
    # after the 0.5 s servo-valve lag the reading rises by k' per second
    for k in (6, 7):
        assert readings[k] - readings[k - 1] == pytest.approx(k_prime, rel=0.01)
    # back to 0 V at t = 6: the spool decays (T_v), the valve holds; the reading holds from ~t = 7 + 4
    assert readings[12] == pytest.approx(readings[19], abs=1e-5)
    assert readings[19] == pytest.approx(k_prime * 1.0 * 4.0, rel=0.01)  # area under the spool = 4 V s
    assert readings[19] == pytest.approx(core.plant.actual()[1], abs=1e-6)


async def test_out_of_range_writes_are_rejected_with_exception_3(emu_lockstep, emu_client, emu_regmap):
    rm, core = emu_regmap, emu_lockstep.core
    await tick(emu_client, rm, 0, fuel=1.0, air=-0.5)
    hr0, ir0, t0 = await read_hr(emu_client, rm), await read_ir(emu_client, rm), core.plant.t
    for fuel, air in ((10.5, 0.0), (-0.01, 0.0), (1.0, 10.01), (1.0, -12.0), (math.nan, 0.0)):
        wr = await write_hr(emu_client, rm, fuel, air, hb=7)
        assert wr.isError() and wr.exception_code == 3 and wr.function_code == 0x90
    assert await read_hr(emu_client, rm) == hr0
    assert await read_ir(emu_client, rm) == ir0
    assert core.plant.t == t0
    # the limits themselves are accepted
    assert not (await write_hr(emu_client, rm, 10.0, -10.0, hb=8)).isError()
    assert rm.decode_holding(await read_hr(emu_client, rm))["fuel_cmd"] == 10.0


async def test_only_fc3_fc4_fc16_are_served(emu_lockstep, emu_client, emu_regmap):
    c = emu_client
    for rr in (
        await c.write_register(4, 1, device_id=1),  # FC6
        await c.read_coils(0, count=1, device_id=1),  # FC1
        await c.readwrite_registers(read_address=0, read_count=2, write_address=4, values=[1], device_id=1),
    ):
        assert rr.isError() and rr.exception_code == 1, rr
    rr = await c.read_input_registers(emu_regmap.input_count, count=1, device_id=1)  # past the map
    assert rr.isError() and rr.exception_code == 2
    assert emu_lockstep.core.plant.t == 0.0 and emu_lockstep.core.read_holding() == [0] * 6


# -- watchdog in realtime mode (the server's own timer, on a FakeClock)
async def test_watchdog_trips_in_realtime_when_heartbeat_stops_and_resets(emu_make_core, emu_regmap):
    rm = emu_regmap
    core = emu_make_core("realtime")
    clock = FakeClock(1000.0)
    async with Emulator(core, port=0, clock=clock) as emu:
        c = AsyncModbusTcpClient("127.0.0.1", port=emu.port, timeout=1.0, retries=0, reconnect_delay=0)
        assert await c.connect()
        try:
            await until(lambda: core.plant.t >= 1.0)  # the timer runs the plant
            assert not (await write_hr(c, rm, fuel=2.0, hb=1)).isError()
            t_hb = core.plant.t
            await until(lambda: core.plant.t >= t_hb + 2.5)
            assert not (await read_ir(c, rm))["plc_status"] & STATUS_WATCHDOG_TRIPPED
            assert core.outputs() == (2.0, 0.0)
            await until(lambda: core.plant.t >= t_hb + 3.2)
            ir = await read_ir(c, rm)
            assert ir["plc_status"] & STATUS_WATCHDOG_TRIPPED
            assert core.tripped and core.outputs() == (0.0, 0.0)
            assert core.plant.t - clock.now() == pytest.approx(-1000.0, abs=0.05)  # plant on the clock
            # heartbeat moves, no reset edge: stays tripped
            assert not (await write_hr(c, rm, fuel=2.0, hb=2)).isError()
            await until(lambda: core.plant.t >= t_hb + 3.5)
            assert (await read_ir(c, rm))["plc_status"] & STATUS_WATCHDOG_TRIPPED
            # heartbeat moves with the reset bit rising: outputs back, status clear at the next scan
            assert not (await write_hr(c, rm, fuel=2.0, hb=3, cw=EN | CMD_WATCHDOG_RESET)).isError()
            assert core.outputs() == (2.0, 0.0)
            t_reset = core.plant.t
            await until(lambda: core.plant.t >= t_reset + 0.2)
            ir = await read_ir(c, rm)
            assert not ir["plc_status"] & STATUS_WATCHDOG_TRIPPED
            assert ir["heartbeat_echo"] == 3
        finally:
            c.close()


# -- fault injection
async def test_drop_connections_and_reconnect(emu_lockstep, emu_client, emu_regmap):
    await tick(emu_client, emu_regmap, 0, fuel=1.0)
    assert emu_lockstep.connections == 1
    emu_lockstep.drop_connections()
    await until(lambda: not emu_client.connected)
    assert await emu_client.connect()
    ir = await tick(emu_client, emu_regmap, 1, fuel=1.0)
    assert ir["heartbeat_echo"] == 1 and emu_lockstep.core.plant.t == 2.0


async def test_silent_peer_answers_nothing_and_applies_nothing(emu_lockstep, emu_regmap):
    rm, core = emu_regmap, emu_lockstep.core
    c = AsyncModbusTcpClient("127.0.0.1", port=emu_lockstep.port, timeout=0.3, retries=0, reconnect_delay=0)
    assert await c.connect()
    try:
        await tick(c, rm, 0, fuel=1.0)
        emu_lockstep.set_silent(True)
        with pytest.raises(ModbusIOException):
            await write_hr(c, rm, fuel=5.0, hb=2)
        assert core.plant.t == 1.0 and core.holding_values["fuel_cmd"] == 1.0
        assert c.connected  # the TCP link stays up: a hung PLC, not a closed one
        emu_lockstep.set_silent(False)
        ir = await tick(c, rm, 1, fuel=1.0)
        assert ir["heartbeat_echo"] == 1 and core.plant.t == 2.0
    finally:
        c.close()


async def test_delayed_answers_time_the_client_out(emu_lockstep, emu_regmap):
    c = AsyncModbusTcpClient("127.0.0.1", port=emu_lockstep.port, timeout=0.1, retries=0, reconnect_delay=0)
    assert await c.connect()
    try:
        emu_lockstep.set_delay(0.4)
        with pytest.raises(ModbusIOException):
            await read_ir(c, emu_regmap)
    finally:
        c.close()
    with pytest.raises(ValueError):
        emu_lockstep.set_delay(-1.0)


async def test_injected_exception_codes(emu_lockstep, emu_client, emu_regmap):
    emu_lockstep.set_exception(4, fc=4)
    rr = await emu_client.read_input_registers(0, count=7, device_id=1)
    assert rr.isError() and rr.exception_code == 4
    assert not (await emu_client.read_holding_registers(0, count=6, device_id=1)).isError()
    emu_lockstep.set_exception(None, fc=4)
    await read_ir(emu_client, emu_regmap)
    emu_lockstep.set_exception(6)  # one argument: every function code answers "server busy"
    assert (await write_hr(emu_client, emu_regmap, hb=1)).exception_code == 6
    assert emu_lockstep.core.plant.t == 0.0
    emu_lockstep.set_exception(None)
    assert not (await write_hr(emu_client, emu_regmap, hb=1)).isError()
    with pytest.raises(ValueError):
        emu_lockstep.set_exception(99, fc=3)


@pytest.mark.parametrize("keep_state", [True, False])
async def test_restart_drops_clients_and_keeps_or_loses_registers(
    emu_lockstep, emu_client, emu_regmap, keep_state
):
    rm, core = emu_regmap, emu_lockstep.core
    for k in range(5):
        await tick(emu_client, rm, k, fuel=3.0, air=0.2)
    port, t, flows, hr = emu_lockstep.port, core.plant.t, core.plant.actual(), await read_hr(emu_client, rm)
    await emu_lockstep.restart(keep_state=keep_state)
    await until(lambda: not emu_client.connected)
    assert emu_lockstep.port == port
    assert await emu_client.connect()
    assert core.plant.t == t and core.plant.actual() == flows  # the physics carries on
    if keep_state:
        assert await read_hr(emu_client, rm) == hr
        assert (await read_ir(emu_client, rm))["heartbeat_echo"] == 5
    else:
        assert await read_hr(emu_client, rm) == [0] * rm.holding_count  # PLC reboot
        ir = await read_ir(emu_client, rm)
        assert (ir["heartbeat_echo"], ir["plc_cycle"]) == (0, 1)


async def test_nan_sensor_goes_over_the_wire(emu_lockstep, emu_client, emu_regmap):
    emu_lockstep.core.faults.fuel = "nan"
    ir = await tick(emu_client, emu_regmap, 0)
    ir = await read_ir(emu_client, emu_regmap)
    assert math.isnan(ir["fuel_flow"]) and ir["air_flow"] == 0.0


# -- a third-party client: pyModbusTCP (not pymodbus), word order and addresses from interfaces.md ----------
def _pymodbustcp_session(port: int) -> dict:
    from pyModbusTCP.client import ModbusClient

    def words(x: float) -> list[int]:  # float32 ABCD: high word first (interfaces.md §1)
        return list(struct.unpack(">HH", struct.pack(">f", x)))

    def value(ws: list[int]) -> float:
        return struct.unpack(">f", struct.pack(">HH", *ws))[0]

    c = ModbusClient(host="127.0.0.1", port=port, unit_id=1, timeout=5.0, auto_open=True, auto_close=False)
    out: dict = {}
    try:
        ir = c.read_input_registers(0, 7)
        out["fuel_flow"], out["air_flow"] = value(ir[0:2]), value(ir[2:4])
        out["status"], out["echo"], out["cycle"] = ir[4], ir[5], ir[6]
        out["write_ok"] = c.write_multiple_registers(0, words(2.5) + words(-1.25) + [42, EN])
        out["hr"] = c.read_holding_registers(0, 6)
        ir = c.read_input_registers(0, 7)
        out["echo_after"], out["cycle_after"] = ir[5], ir[6]
        out["bad_write"] = c.write_multiple_registers(0, words(11.0) + words(0.0) + [43, EN])
        out["bad_except"] = c.last_except
        out["fc6"] = c.write_single_register(4, 44)
        out["fc6_except"] = c.last_except
        out["hr_after_bad"] = c.read_holding_registers(0, 6)
    finally:
        c.close()
    return out


async def test_pymodbustcp_reads_and_writes_the_map(emu_make_core, emu_regmap):
    core = emu_make_core("lockstep")
    u_f, u_a = core.plant.settle(1.5, 0.9)
    core.preset(u_f, u_a)
    core.refresh_inputs()
    async with Emulator(core, port=0) as emu:
        out = await asyncio.to_thread(_pymodbustcp_session, emu.port)
    assert out["fuel_flow"] == f32(1.5) and out["air_flow"] == f32(0.9)
    assert (out["status"], out["echo"]) == (0, 0)
    assert out["write_ok"] is True
    assert out["hr"] == [16416, 0, 49056, 0, 42, EN]  # 2.5 = 0x4020 0000, -1.25 = 0xBFA0 0000
    assert core.holding_values == {"fuel_cmd": 2.5, "air_cmd": -1.25, "heartbeat": 42, "command_word": EN}
    assert (out["echo_after"], out["cycle_after"]) == (42, out["cycle"] + 1)  # lockstep stepped once
    assert out["bad_write"] is False and out["bad_except"] == 3
    assert out["fc6"] is False and out["fc6_except"] == 1
    assert out["hr_after_bad"] == out["hr"]


# -- the command line
async def test_cli_emulator_prints_its_port_serves_and_stops_on_sigterm(emu_regmap):
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "shsts_rt", "emulator", "--port", "0", "--mode", "lockstep", "--seed", "3",
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
    )  # fmt: skip
    try:
        line = (await asyncio.wait_for(proc.stdout.readline(), 60)).decode()
        assert line.startswith("listening on 127.0.0.1:")
        port = int(line.rsplit(":", 1)[1])
        c = AsyncModbusTcpClient("127.0.0.1", port=port, timeout=2.0, retries=0, reconnect_delay=0)
        assert await c.connect()
        try:
            for k in range(3):
                ir = await tick(c, emu_regmap, k, fuel=1.0)
            ir = await read_ir(c, emu_regmap)
            assert (ir["heartbeat_echo"], ir["plc_cycle"]) == (3, 4)
        finally:
            c.close()
        proc.terminate()
        assert await asyncio.wait_for(proc.wait(), 30) == 0
    finally:
        if proc.returncode is None:
            proc.kill()
            await proc.wait()


async def test_cli_emulator_bad_config_exits_2_with_the_key(tmp_path):
    bad = tmp_path / "plant.yaml"
    bad.write_text("air:\n  x_max_m: -1.0\n")
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "shsts_rt", "emulator", "--port", "0", "--config", str(bad),
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.PIPE,
    )  # fmt: skip
    out, err = await asyncio.wait_for(proc.communicate(), 60)
    assert proc.returncode == 2
    assert "air.x_max_m: must be > 0, got -1.0" in err.decode()
    assert out == b""
