"""Emulator (issue 12): a write covering only one word of a float32 is refused with exception 3 (a PLC
with typed tags refuses it); malformed frames are counted and logged at debug level, never dumped to
stderr."""

from __future__ import annotations

import asyncio
import logging

import pytest


@pytest.mark.parametrize(
    ("address", "words"),
    [(0, 1), (1, 1), (1, 2), (1, 3), (3, 1), (3, 2)],  # fuel_cmd is HR 0-1, air_cmd HR 2-3
)
async def test_a_write_of_one_word_of_a_float32_is_refused_with_exception_3(
    emu_client, emu_lockstep, address, words
):
    core = emu_lockstep.core
    rm = core.regmap
    full = rm.encode_holding({"fuel_cmd": 2.0, "air_cmd": 0.5, "heartbeat": 1, "command_word": 1})
    assert not (await emu_client.write_registers(0, full, device_id=rm.unit_id)).isError()
    before = core.read_holding()
    nine = rm.encode_holding({"fuel_cmd": 9.0, "air_cmd": 9.0})
    reply = await emu_client.write_registers(address, nine[address : address + words], device_id=rm.unit_id)
    assert reply.isError() and reply.exception_code == 3
    assert core.read_holding() == before  # nothing stored
    assert core.holding_values["fuel_cmd"] == 2.0
    assert core.partial_writes == 1


async def test_whole_tags_may_still_be_written_alone(emu_client, emu_lockstep):
    core = emu_lockstep.core
    rm = core.regmap
    air = rm.encode_holding({"air_cmd": -1.5})[2:4]
    assert not (await emu_client.write_registers(2, air, device_id=rm.unit_id)).isError()
    assert not (await emu_client.write_registers(4, [7], device_id=rm.unit_id)).isError()  # heartbeat
    assert core.holding_values["air_cmd"] == -1.5 and core.holding_values["heartbeat"] == 7
    assert core.partial_writes == 0


GARBAGE = [
    b"GET / HTTP/1.0\r\n\r\n",
    bytes(range(256)),
    b"\x00\x01\x00\x07\x00\x06\x01\x03\x00\x00\x00\x02",  # protocol id 7
    b"\xff" * 64,
]


async def test_malformed_frames_are_counted_and_logged_at_debug_only(emu_lockstep, emu_client, capfd, caplog):
    caplog.set_level(logging.DEBUG, logger="shsts_rt.emulator")
    before = emu_lockstep.malformed_frames
    for payload in GARBAGE:
        reader, writer = await asyncio.open_connection("127.0.0.1", emu_lockstep.port)
        writer.write(payload)
        await writer.drain()
        with pytest.raises(TimeoutError):  # no reply to garbage (bounded wait)
            await asyncio.wait_for(reader.read(1), 0.2)
        writer.close()
    assert emu_lockstep.malformed_frames - before >= 3
    err = capfd.readouterr().err
    assert ">>>>>" not in err and "0x47 0x45 0x54" not in err and "protocol id" not in err
    debug = [r for r in caplog.records if r.name == "shsts_rt.emulator" and "malformed" in r.getMessage()]
    assert debug and all(r.levelno == logging.DEBUG for r in debug)
    assert all(">>>>>" not in r.getMessage() for r in debug)
    # and a real client is still served
    reply = await emu_client.read_input_registers(0, count=7, device_id=1)
    assert not reply.isError()
