"""ModbusPort (pymodbus AsyncModbusTcpClient) against the emulator over loopback, and InProcessPort."""

from __future__ import annotations

import contextlib
import socket

import pytest

from shsts_rt.io.inprocess import InProcessPort
from shsts_rt.io.modbus import ModbusPort
from shsts_rt.io.port import LinkDown, PlcRefused, PortError


@pytest.fixture
def regmap(emu_regmap):
    return emu_regmap


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


async def test_connect_to_nothing_returns_false_without_raising(regmap):
    port = ModbusPort(regmap, "127.0.0.1", _free_port(), timeout_s=0.1)
    assert await port.connect() is False
    assert not port.connected
    with pytest.raises(LinkDown):
        await port.read_inputs()


async def test_read_write_round_trip_matches_the_plc_image(emu_lockstep, regmap):
    port = ModbusPort(regmap, "127.0.0.1", emu_lockstep.port, timeout_s=0.2)
    assert await port.connect()
    try:
        assert await port.read_inputs() == emu_lockstep.core.input_values
        await port.write_holding({"fuel_cmd": 2.5, "air_cmd": -1.25, "heartbeat": 7, "command_word": 1})
        hr = await port.read_holding()
        assert hr == {"fuel_cmd": 2.5, "air_cmd": -1.25, "heartbeat": 7, "command_word": 1}
        assert (await port.read_inputs())["heartbeat_echo"] == 7
        with pytest.raises(PortError, match="fuel_cmd=11 above 10"):
            await port.write_holding({"fuel_cmd": 11.0, "air_cmd": 0.0, "heartbeat": 8, "command_word": 1})
        assert emu_lockstep.core.holding_values["heartbeat"] == 7  # nothing went on the wire
    finally:
        port.close()


async def test_modbus_exception_reply_is_plc_refused_with_its_code(emu_lockstep, regmap):
    port = ModbusPort(regmap, "127.0.0.1", emu_lockstep.port, timeout_s=0.2)
    assert await port.connect()
    try:
        emu_lockstep.set_exception(2, fc=4)
        with pytest.raises(PlcRefused) as info:
            await port.read_inputs()
        assert info.value.code == 2 and "illegal data address" in info.value.reason
        assert port.connected  # an exception reply is an answer: the link stays
        emu_lockstep.set_exception(None, fc=4)
        assert "fuel_flow" in await port.read_inputs()
    finally:
        port.close()


async def test_silent_or_late_plc_times_out_closes_and_reconnects_cleanly(emu_lockstep, regmap):
    port = ModbusPort(regmap, "127.0.0.1", emu_lockstep.port, timeout_s=0.05)
    assert await port.connect()
    try:
        emu_lockstep.set_silent(True)
        with pytest.raises(LinkDown, match="no answer|Modbus|timeout|Request"):
            await port.read_inputs()
        assert not port.connected  # closed: a late answer can never be taken for the next reply (P8)
        emu_lockstep.set_silent(False)
        emu_lockstep.set_delay(0.2)  # answers, but too late
        assert await port.connect()
        with pytest.raises(LinkDown):
            await port.read_holding()
        emu_lockstep.set_delay(0.0)
        assert await port.connect()
        hr = await port.read_holding()
        assert set(hr) == {"fuel_cmd", "air_cmd", "heartbeat", "command_word"}
        assert await port.read_inputs() == emu_lockstep.core.input_values
    finally:
        port.close()


async def test_dropped_link_reconnects_one_attempt_per_call_without_leaking(emu_lockstep, regmap):
    port = ModbusPort(regmap, "127.0.0.1", emu_lockstep.port, timeout_s=0.1)
    assert await port.connect()
    for _ in range(5):
        emu_lockstep.drop_connections()
        with contextlib.suppress(LinkDown):
            await port.read_inputs()
        if not port.connected:
            assert await port.connect()
        await port.read_inputs()
    assert emu_lockstep.connections == 1  # strategy A: never a second socket beside the first
    assert port.connects >= 2
    port.close()


async def test_inprocess_port_decodes_like_the_modbus_port(emu_lockstep, regmap):
    tcp = ModbusPort(regmap, "127.0.0.1", emu_lockstep.port, timeout_s=0.2)
    mem = InProcessPort(emu_lockstep.core, regmap)
    assert await tcp.connect() and await mem.connect()
    try:
        assert await tcp.read_inputs() == await mem.read_inputs()
        await mem.write_holding({"fuel_cmd": 1.0, "air_cmd": 0.5, "heartbeat": 3, "command_word": 1})
        assert await tcp.read_holding() == await mem.read_holding()
        mem.set_down(True)
        assert not await mem.connect()
        with pytest.raises(LinkDown):
            await mem.read_inputs()
    finally:
        tcp.close()


async def _crafted_server(reply_pdu: bytes):
    """A hand-written Modbus/TCP server that answers every request with ``reply_pdu`` (same transaction and
    unit id): the misbehaving PLC/gateway of pymodbus-3.16.md P8, on a real loopback socket."""
    import asyncio
    import struct

    async def handle(reader, writer):
        try:
            while True:
                head = await reader.readexactly(7)
                tid, _pid, length, unit = struct.unpack(">HHHB", head)
                await reader.readexactly(length - 1)
                writer.write(struct.pack(">HHHB", tid, 0, len(reply_pdu) + 1, unit) + reply_pdu)
                await writer.drain()
        except (asyncio.IncompleteReadError, ConnectionError):
            writer.close()

    return await asyncio.start_server(handle, "127.0.0.1", 0)


@pytest.mark.parametrize(
    ("pdu", "match"),
    [
        (bytes([3, 14]) + bytes(14), "wrong reply type ReadHoldingRegistersResponse"),  # FC3 answer to FC4
        (bytes([4, 6]) + bytes(6), "expected 7 registers, got 3"),  # FC4, too short
    ],
)
async def test_wrong_reply_type_or_length_is_a_bad_reply(regmap, pdu, match):
    from shsts_rt.io.port import BadReply

    server = await _crafted_server(pdu)
    port = ModbusPort(regmap, "127.0.0.1", server.sockets[0].getsockname()[1], timeout_s=0.2)
    try:
        assert await port.connect()
        with pytest.raises(BadReply, match=match):
            await port.read_inputs()
        assert not port.connected  # dropped: the next tick starts on a clean link
    finally:
        port.close()
        server.close()
        await server.wait_closed()
