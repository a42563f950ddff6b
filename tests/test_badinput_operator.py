"""Malformed operator commands on the daemon's Unix socket (issue 6, part 3): garbage, binary, huge
payloads, deep nesting, wrong units, out-of-range and non-finite values, rich pairs, oversize steps, unknown
commands and fields. Each is refused (a one-sentence ``refused: ...`` reply, or for a line over the
64 KiB limit the connection is closed) and changes nothing: setpoints, modes and manual voltages in memory,
and ``setpoints.yaml`` on disk byte for byte. The daemon keeps serving afterwards on the same connection.
"""

from __future__ import annotations

import asyncio
import json

import pytest

from shsts_rt.daemon.operator import OperatorServer

FUEL = 0.068 * 60 / 0.78

MANUAL = b'{"cmd": "set", "what": "mode", "value": "manual", '

BAD_REQUESTS = {
    "garbage": b"hello daemon\n",
    "binary": b"\x00\xff\xfe\x80\x81\n",
    "json_array": b"[1, 2, 3]\n",
    "json_number": b"42\n",
    "json_string": b'"set fuel 5"\n',
    "json_null": b"null\n",
    "unknown_cmd": b'{"cmd": "shutdown"}\n',
    "no_cmd": b'{"what": "fuel", "value": "5"}\n',
    "unknown_what": b'{"cmd": "set", "what": "oxygen", "value": "1"}\n',
    "value_missing": b'{"cmd": "set", "what": "fuel"}\n',
    "value_list": b'{"cmd": "set", "what": "fuel", "value": [5, 6]}\n',
    "value_object": b'{"cmd": "set", "what": "fuel", "value": {"v": 5}}\n',
    "value_bool": b'{"cmd": "set", "what": "fuel", "value": true}\n',
    "value_text": b'{"cmd": "set", "what": "fuel", "value": "five"}\n',
    "value_nan": b'{"cmd": "set", "what": "fuel", "value": "nan", "unit": "L/min"}\n',
    "value_inf": b'{"cmd": "set", "what": "air", "value": "inf", "unit": "kg/s"}\n',
    "value_overflow": b'{"cmd": "set", "what": "fuel", "value": "1e309", "unit": "L/min"}\n',
    "json_nan_literal": b'{"cmd": "set", "what": "fuel", "value": NaN}\n',
    "negative": b'{"cmd": "set", "what": "fuel", "value": "-1", "unit": "L/min"}\n',
    "above_range": b'{"cmd": "set", "what": "fuel", "value": "500", "unit": "L/min"}\n',
    "too_big_step": b'{"cmd": "set", "what": "fuel", "value": "8.0", "unit": "L/min"}\n',
    "rich_pair": b'{"cmd": "set", "what": "air", "value": "0.6", "unit": "kg/s"}\n',
    "afr_rich": b'{"cmd": "set", "what": "afr", "value": "9"}\n',
    "afr_with_unit": b'{"cmd": "set", "what": "afr", "value": "14.7", "unit": "kg/s"}\n',
    "fuel_unknown_unit": b'{"cmd": "set", "what": "fuel", "value": "5.3", "unit": "furlongs"}\n',
    "air_volume_unit": b'{"cmd": "set", "what": "air", "value": "1.0", "unit": "L/min"}\n',
    "unit_number": b'{"cmd": "set", "what": "fuel", "value": "5.3", "unit": 7}\n',
    "mode_unknown": b'{"cmd": "set", "what": "mode", "value": "turbo", "unit": "fuel"}\n',
    "mode_bad_channel": b'{"cmd": "set", "what": "mode", "value": "manual", "unit": "oxygen"}\n',
    "manual_voltage_text": MANUAL + b'"unit": "fuel", "voltage": "9"}\n',
    "manual_voltage_range": MANUAL + b'"unit": "fuel", "voltage": 99}\n',
    "manual_voltage_step": MANUAL + b'"unit": "air", "voltage": -9.5}\n',
    "manual_voltage_nan": MANUAL + b'"unit": "fuel", "voltage": NaN}\n',
    "auto_with_voltage": b'{"cmd": "set", "what": "mode", "value": "auto", "unit": "fuel", "voltage": 1}\n',
    "deep_nesting": b"[" * 5000 + b"]" * 5000 + b"\n",
    "long_line_under_limit": b'{"cmd": "set", "what": "fuel", "value": "' + b"9" * 60000 + b'"}\n',
}


def _state(rig):
    loop = rig.loop
    return (loop.ops.sp, dict(loop.ops.modes), dict(loop.ops.manual_v), rig.store.path.read_bytes())


async def _exchange(path, payload: bytes) -> dict | None:
    """Send one payload; the reply object, or None if the daemon closed the connection without one."""
    reader, writer = await asyncio.open_unix_connection(str(path), limit=1 << 20)
    try:
        writer.write(payload)
        await writer.drain()
        line = await asyncio.wait_for(reader.readline(), 10)
        return json.loads(line) if line else None
    finally:
        writer.close()


@pytest.fixture
async def served_rig(rel_rig, tmp_path):
    async with rel_rig() as (rig, _, log):
        await rig.run(3)
        server = OperatorServer(rig.loop, tmp_path / "op.sock", 0o660)
        await server.start()
        try:
            yield rig, server, log
        finally:
            await server.close()


async def test_every_malformed_request_is_refused_and_changes_nothing(served_rig):
    rig, server, log = served_rig
    before = _state(rig)
    for name, payload in BAD_REQUESTS.items():
        reply = await _exchange(server.path, payload)
        assert reply is not None, f"{name}: connection closed without a reply"
        assert reply["ok"] is False, (name, reply)
        msg = reply["message"]
        assert msg.startswith("refused: ") and "\n" not in msg, (name, msg)
        assert _state(rig) == before, f"{name} changed something"
        (rec,) = await rig.run(1)  # the loop ticks on, unaffected
        assert rec["state"] == "normal"
    # still serving, and a valid request is still accepted
    st = await _exchange(server.path, b'{"cmd": "status"}\n')
    assert st["ok"] and st["status"]["state"] == "normal"
    ok = await _exchange(server.path, f'{{"cmd": "set", "what": "fuel", "value": "{FUEL + 0.2}"}}\n'.encode())
    assert ok["ok"], ok


async def test_huge_payload_closes_the_connection_and_changes_nothing(served_rig):
    rig, server, log = served_rig
    before = _state(rig)
    reader, writer = await asyncio.open_unix_connection(str(server.path))
    writer.write(b'{"cmd": "set", "what": "fuel", "value": "' + b"1" * (1 << 20))  # 1 MiB, no newline
    with pytest.raises((ConnectionError, BrokenPipeError)):
        for _ in range(100):  # the daemon stops reading and closes: our writes fail or we see EOF
            await writer.drain()
            data = await asyncio.wait_for(reader.read(65536), 10)
            if not data:
                raise ConnectionError("closed by the daemon")
    writer.close()
    assert _state(rig) == before
    st = await _exchange(server.path, b'{"cmd": "status"}\n')
    assert st["ok"]


async def test_refusals_do_not_poison_the_connection(served_rig):
    """Many bad requests, then a good one, all on one connection."""
    rig, server, log = served_rig
    reader, writer = await asyncio.open_unix_connection(str(server.path), limit=1 << 20)
    try:
        for payload in list(BAD_REQUESTS.values())[:30]:
            writer.write(payload)
            reply = json.loads(await asyncio.wait_for(reader.readline(), 10))
            assert reply["ok"] is False
        writer.write(b'{"cmd": "set", "what": "afr", "value": "15.0"}\n')
        reply = json.loads(await asyncio.wait_for(reader.readline(), 10))
        assert reply["ok"], reply
        assert rig.loop.ops.sp.afr == 15.0
    finally:
        writer.close()


async def test_deep_nesting_gets_a_refusal_reply(served_rig):
    rig, server, log = served_rig
    reply = await _exchange(server.path, BAD_REQUESTS["deep_nesting"])
    assert reply is not None and reply["ok"] is False


async def test_unknown_fields_are_refused(served_rig):
    rig, server, log = served_rig
    before = _state(rig)
    req = {"cmd": "set", "what": "fuel", "value": str(FUEL + 0.1), "unit": "L/min", "force": True}
    reply = await _exchange(server.path, (json.dumps(req) + "\n").encode())
    assert reply["ok"] is False and _state(rig) == before
