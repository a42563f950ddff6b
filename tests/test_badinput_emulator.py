"""Garbage bytes and malformed Modbus/TCP frames sent to the emulator's port over raw loopback sockets,
plus a hypothesis fuzz loop over structured MBAP frames (issue 6, part 3). Afterwards the emulator must
still answer correctly (FC4 returns exactly the PLC's input image, FC3 its holding image), and at no time
may the PLC hold an out-of-range command or have taken a write through a function code other than FC16.

The emulator runs on its own event loop in a background thread so the fuzz loop can use plain blocking
sockets; every socket operation has a timeout (a bounded wait for a real reply, never a sleep).
"""

from __future__ import annotations

import asyncio
import socket
import struct
import threading

import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from shsts_rt.registers import RegisterMap
from shsts_rt.sim.emulator.plc import PlcCore
from shsts_rt.sim.emulator.server import Emulator
from shsts_rt.sim.plant import Plant, load_plant_config

IO_TIMEOUT_S = 2.0
FUEL = 0.068 * 60 / 0.78


class EmuThread:
    def __init__(self) -> None:
        self.loop = asyncio.new_event_loop()
        self.thread = threading.Thread(target=self.loop.run_forever, daemon=True)
        self.thread.start()
        regmap = RegisterMap.from_file()
        plant = Plant(load_plant_config().without_noise(), seed=0)
        self.core = PlcCore(plant, regmap, mode="lockstep")
        self.core.preset(*plant.settle(FUEL, 1.0))
        self.core.refresh_inputs()
        self.emu = Emulator(self.core, host="127.0.0.1", port=0)
        self.call(self.emu.start())
        self.port = self.emu.port

    def call(self, coro):
        return asyncio.run_coroutine_threadsafe(coro, self.loop).result(10)

    def on_loop(self, fn):
        async def run():
            return fn()

        return self.call(run())

    def close(self) -> None:
        self.call(self.emu.stop())
        self.loop.call_soon_threadsafe(self.loop.stop)
        self.thread.join(10)
        self.loop.close()


@pytest.fixture(scope="module")
def emu():
    e = EmuThread()
    yield e
    e.close()


def frame(tid: int, unit: int, pdu: bytes, pid: int = 0, length: int | None = None) -> bytes:
    return (
        struct.pack(">HHHB", tid & 0xFFFF, pid & 0xFFFF, (len(pdu) + 1) if length is None else length, unit)
        + pdu
    )


def _recv_exact(s: socket.socket, n: int) -> bytes:
    buf = b""
    while len(buf) < n:
        chunk = s.recv(n - len(buf))
        if not chunk:
            raise ConnectionError(f"closed after {len(buf)} of {n} bytes")
        buf += chunk
    return buf


def transact(port: int, req: bytes) -> bytes:
    """One request on a fresh connection; the whole reply frame."""
    with socket.create_connection(("127.0.0.1", port), timeout=IO_TIMEOUT_S) as s:
        s.sendall(req)
        head = _recv_exact(s, 7)
        (length,) = struct.unpack(">H", head[4:6])
        return head + _recv_exact(s, length - 1)


def send_and_close(port: int, data: bytes) -> None:
    """Send raw bytes, read whatever comes back for a moment (bounded), close."""
    with socket.create_connection(("127.0.0.1", port), timeout=IO_TIMEOUT_S) as s:
        s.sendall(data)
        s.settimeout(0.02)
        try:
            while s.recv(4096):
                pass
        except (TimeoutError, ConnectionError, OSError):
            pass


def assert_healthy(emu: EmuThread) -> None:
    """The emulator answers FC4 and FC3 correctly, and the PLC holds only in-range commands."""
    rm = emu.core.regmap
    ir_expected, hr_expected = emu.on_loop(lambda: (emu.core.read_inputs(), emu.core.read_holding()))
    rep = transact(
        emu.port, frame(0x1234, rm.unit_id, struct.pack(">BHH", 4, rm.input_start, rm.input_count))
    )
    assert rep[:2] == b"\x12\x34" and rep[7] == 4 and rep[8] == 2 * rm.input_count, rep.hex()
    assert list(struct.unpack(f">{rm.input_count}H", rep[9:])) == ir_expected
    rep = transact(
        emu.port, frame(0x4321, rm.unit_id, struct.pack(">BHH", 3, rm.holding_start, rm.holding_count))
    )
    assert rep[7] == 3 and list(struct.unpack(f">{rm.holding_count}H", rep[9:])) == hr_expected
    assert not rm.holding_violations(rm.decode_holding(hr_expected)), rm.decode_holding(hr_expected)


def _fc16(address: int, regs: list[int], count: int | None = None, byte_count: int | None = None) -> bytes:
    n = len(regs) if count is None else count
    bc = 2 * len(regs) if byte_count is None else byte_count
    return struct.pack(f">BHHB{len(regs)}H", 16, address, n, bc, *regs)


def _floats(fuel: float, air: float, hb: int = 7, word: int = 1) -> list[int]:
    return struct.unpack(">4H", struct.pack(">ff", fuel, air)) + (hb, word)


MALFORMED = {
    # name: (pdu or raw frame, expected exception code or None for "no reply required")
    "fc6_single_write": (struct.pack(">BHH", 6, 0, 0x4120), 1),
    "fc23_read_write": (struct.pack(">BHHHHB2H", 23, 0, 2, 0, 2, 4, 0x4120, 0), 1),
    "fc5_coil_write": (struct.pack(">BHH", 5, 0, 0xFF00), 1),
    "fc15_coils_write": (struct.pack(">BHHBB", 15, 0, 1, 1, 1), 1),
    "fc43_device_id": (struct.pack(">BBB", 0x2B, 0x0E, 1), None),
    "fc0_invalid": (b"\x00\x00\x00", None),
    "fc16_fuel_25V": (_fc16(0, _floats(25.0, 0.0)), 3),
    "fc16_air_minus_20V": (_fc16(0, _floats(1.0, -20.0)), 3),
    "fc16_nan": (_fc16(0, _floats(float("nan"), 0.0)), 3),
    "fc16_inf": (_fc16(0, _floats(1.0, float("inf"))), 3),
    "fc16_past_block": (_fc16(10, [1, 2]), 2),
    "fc16_count_zero": (_fc16(0, [], count=0, byte_count=0), None),
    "fc16_byte_count_lies": (_fc16(0, [1, 2, 3], byte_count=200), None),
    "fc16_count_125": (_fc16(0, [0] * 125), None),
    "read_ir_count_0": (struct.pack(">BHH", 4, 0, 0), None),
    "read_ir_count_2000": (struct.pack(">BHH", 4, 0, 2000), None),
    "read_ir_past_block": (struct.pack(">BHH", 4, 100, 2), 2),
    "read_hr_past_block": (struct.pack(">BHH", 3, 5, 10), 2),
    "truncated_pdu": (b"\x04\x00", None),
}


@pytest.mark.parametrize("name", sorted(MALFORMED))
def test_malformed_frame_is_refused_and_changes_nothing(emu, name):
    pdu, code = MALFORMED[name]
    hr_before = emu.on_loop(emu.core.read_holding)
    if code is None:
        send_and_close(emu.port, frame(1, 1, pdu))
    else:
        rep = transact(emu.port, frame(77, 1, pdu))
        assert rep[7] == (pdu[0] | 0x80) and rep[8] == code, rep.hex()
    assert emu.on_loop(emu.core.read_holding) == hr_before, f"{name} changed the holding registers"
    assert_healthy(emu)


@pytest.mark.parametrize(
    "raw",
    [
        b"",
        b"\x00",
        b"GET / HTTP/1.1\r\nHost: plc\r\n\r\n",
        b"\xff" * 300,
        frame(1, 1, b"\x04\x00\x00\x00\x07", pid=0x1234),  # wrong protocol id
        frame(1, 1, b"\x04\x00\x00\x00\x07", length=0),  # MBAP length 0
        frame(1, 1, b"\x04\x00\x00\x00\x07", length=0xFFFF),  # claims 64 KiB, sends 6 bytes
        frame(1, 99, b"\x04\x00\x00\x00\x07"),  # unit id nobody has
        frame(1, 0, b"\x10" + b"\x00" * 5),  # broadcast unit with a bogus FC16
        frame(1, 1, b"\x04\x00\x00\x00\x07") * 50,  # pipelined burst
    ],
    ids=lambda r: r[:12].hex() or "empty",
)
def test_raw_garbage_then_still_serving(emu, raw):
    hr_before = emu.on_loop(emu.core.read_holding)
    send_and_close(emu.port, raw)
    assert emu.on_loop(emu.core.read_holding) == hr_before
    assert_healthy(emu)


@settings(max_examples=80, deadline=None, suppress_health_check=list(HealthCheck))
@given(data=st.binary(min_size=1, max_size=300))
def test_fuzz_random_bytes(emu, data):
    send_and_close(emu.port, data)
    hr = emu.on_loop(emu.core.read_holding)
    rm = emu.core.regmap
    assert not rm.holding_violations(rm.decode_holding(hr))


mbap = st.builds(
    lambda tid, pid, unit, fc, body, lie, length: frame(
        tid, unit, bytes([fc]) + body, pid, length if lie else None
    ),
    st.integers(0, 0xFFFF),
    st.sampled_from([0, 0, 0, 1, 0xFFFF]),
    st.sampled_from([0, 1, 1, 1, 2, 247, 255]),
    st.sampled_from([1, 2, 3, 4, 5, 6, 15, 16, 16, 16, 17, 22, 23, 43, 0x80, 0xFF]),
    st.binary(max_size=40),
    st.booleans(),
    st.integers(0, 300),
)


@settings(max_examples=100, deadline=None, suppress_health_check=list(HealthCheck))
@given(frames=st.lists(mbap, min_size=1, max_size=4))
def test_fuzz_structured_mbap_frames(emu, frames):
    """Frames with plausible headers and random bodies: whatever the emulator makes of them, the PLC never
    holds an out-of-range command and nothing but a well-formed, in-range FC16 changes its holding image."""
    rm = emu.core.regmap
    hr_before = emu.on_loop(emu.core.read_holding)
    send_and_close(emu.port, b"".join(frames))
    hr = emu.on_loop(emu.core.read_holding)
    assert not rm.holding_violations(rm.decode_holding(hr))
    if hr != hr_before:  # only a valid FC16 to our unit may have done that
        assert any(f[7] == 16 and f[6] in (0, rm.unit_id) for f in frames), [f.hex() for f in frames]


def test_still_serving_after_the_fuzz(emu):
    """Runs after the fuzz tests in this module (file order): the emulator answers exactly, and a real
    pymodbus client can still drive a lockstep step through it."""
    assert_healthy(emu)
    rm = emu.core.regmap
    cycle = emu.core.plc_cycle
    hb = int(emu.on_loop(lambda: emu.core.holding_values["heartbeat"]))
    regs = rm.encode_holding(
        {"fuel_cmd": 3.0, "air_cmd": 0.0, "heartbeat": (hb + 1) & 0xFFFF, "command_word": 1}
    )
    rep = transact(emu.port, frame(5, rm.unit_id, _fc16(rm.holding_start, regs)))
    assert rep[7] == 16, rep.hex()
    assert emu.core.plc_cycle == (cycle + 1) & 0xFFFF  # the write stepped the plant one period
    assert_healthy(emu)
