"""Modbus/TCP port to the field PLC: pymodbus 3.16.1 ``AsyncModbusTcpClient`` behind :class:`PlcPort`.

Decisions (pymodbus-3.16.md §3, reliability-and-safety.md §5.1):

* **Strategy A reconnect.** ``reconnect_delay=0`` disables pymodbus' background reconnect; the loop calls
  :meth:`ModbusPort.connect` at most once per tick while disconnected. One bounded attempt per tick, no
  background task, no duplicate sockets (P1, P2, P6), and a fixed retry interval (no backoff).
* **retries=0.** pymodbus retries re-send the request, so an FC16 could execute twice (P4); the next tick
  is the retry.
* **Every request is bounded** by ``timeout_s`` (pymodbus' own timeout) and additionally by an
  ``asyncio.timeout`` of ``timeout_s + 0.05`` so nothing inside pymodbus can hold a tick longer.
* **A timed-out or malformed exchange closes the link.** A late answer could otherwise be taken as the
  reply to the next request (P7/P8); closing discards it, and the next tick reconnects cleanly.
* **Reply type and register count are checked** (the client checks only transaction and unit ids).
* Encoding goes through :class:`shsts_rt.registers.RegisterMap` (the same code the emulator uses), not
  pymodbus' converters, so word order and scaling come from ``config/plc.yaml`` alone.
"""

from __future__ import annotations

import asyncio
import logging

from pymodbus.client import AsyncModbusTcpClient
from pymodbus.exceptions import ModbusException
from pymodbus.pdu.register_message import (
    ReadHoldingRegistersResponse,
    ReadInputRegistersResponse,
    WriteMultipleRegistersResponse,
)

from ..registers import RegisterMap
from .port import BadReply, LinkDown, PlcRefused, PortError

# pymodbus logs every failed connect / timeout at WARNING with frame dumps (P12): the loop reports
# link state transitions itself, so keep pymodbus quiet. Set once, at import.
logging.getLogger("pymodbus.logging").setLevel(logging.CRITICAL)
logging.getLogger("pymodbus").setLevel(logging.CRITICAL)

_EXCEPTION_NAMES = {
    1: "illegal function",
    2: "illegal data address",
    3: "illegal data value",
    4: "server device failure",
    5: "acknowledge",
    6: "server busy",
    8: "memory parity error",
    10: "gateway path unavailable",
    11: "gateway target failed to respond",
}


class ModbusPort:
    """The PLC over Modbus/TCP. ``timeout_s`` bounds every request (and each connect attempt)."""

    def __init__(
        self,
        regmap: RegisterMap,
        host: str,
        port: int,
        timeout_s: float = 0.15,
        source_address: tuple[str, int] | None = None,
    ) -> None:
        self.regmap = regmap
        self.host = host
        self.port = port
        self.timeout_s = timeout_s
        self._source_address = source_address
        self._client: AsyncModbusTcpClient | None = None
        self.connects = 0  # successful connects (reconnect count = connects - 1)

    # -- link ------------------------------------------------------------------------------------------
    @property
    def connected(self) -> bool:
        return self._client is not None and bool(self._client.connected)

    async def connect(self) -> bool:
        """One bounded connection attempt (strategy A). A fresh client each time, so no state (pending
        transactions, a half-dead transport) survives from the previous link."""
        if self.connected:
            return True
        self.close()
        client = AsyncModbusTcpClient(
            self.host,
            port=self.port,
            timeout=self.timeout_s,
            retries=0,
            reconnect_delay=0,
            source_address=self._source_address,
        )
        try:
            async with asyncio.timeout(self.timeout_s + 0.05):
                ok = await client.connect()
        except (TimeoutError, OSError, ModbusException):
            ok = False
        if not ok or not client.connected:
            client.close()
            return False
        self._client = client
        self.connects += 1
        return True

    def close(self) -> None:
        if self._client is not None:
            self._client.close()
            self._client = None

    # -- requests --------------------------------------------------------------------------------------
    def _require(self) -> AsyncModbusTcpClient:
        if self._client is None or not self._client.connected:
            raise LinkDown(f"not connected to the PLC at {self.host}:{self.port}")
        return self._client

    async def _call(self, what: str, coro_factory):  # type: ignore[no-untyped-def]
        client = self._require()
        try:
            async with asyncio.timeout(self.timeout_s + 0.05):
                reply = await coro_factory(client)
        except TimeoutError:
            self.close()
            raise LinkDown(f"{what}: no answer from the PLC within {self.timeout_s:g} s") from None
        except ModbusException as exc:  # ConnectionException, ModbusIOException
            self.close()
            raise LinkDown(f"{what}: {exc}") from None
        except OSError as exc:
            self.close()
            raise LinkDown(f"{what}: {exc}") from None
        if reply is None:
            self.close()
            raise BadReply(f"{what}: empty reply")
        if reply.isError():
            code = int(getattr(reply, "exception_code", 0) or 0)
            name = _EXCEPTION_NAMES.get(code, "unknown exception")
            raise PlcRefused(f"{what}: PLC answered Modbus exception {code} ({name})", code)
        return reply

    async def read_inputs(self) -> dict[str, float]:
        rm = self.regmap
        reply = await self._call(
            "read input registers",
            lambda c: c.read_input_registers(rm.input_start, count=rm.input_count, device_id=rm.unit_id),
        )
        regs = self._check(reply, ReadInputRegistersResponse, rm.input_count, "read input registers")
        return rm.decode_inputs(regs)

    async def read_holding(self) -> dict[str, float]:
        rm = self.regmap
        reply = await self._call(
            "read holding registers",
            lambda c: c.read_holding_registers(
                rm.holding_start, count=rm.holding_count, device_id=rm.unit_id
            ),
        )
        regs = self._check(reply, ReadHoldingRegistersResponse, rm.holding_count, "read holding registers")
        return rm.decode_holding(regs)

    async def write_holding(self, values: dict[str, float]) -> None:
        rm = self.regmap
        bad = rm.holding_violations(values)
        if bad:  # never put an out-of-range command on the wire (the PLC would reject the whole FC16)
            raise PortError("refusing to write out-of-range holding values: " + "; ".join(bad))
        image = rm.encode_holding(values)
        reply = await self._call(
            "write holding registers",
            lambda c: c.write_registers(rm.holding_start, image, device_id=rm.unit_id),
        )
        if not isinstance(reply, WriteMultipleRegistersResponse):
            self.close()
            raise BadReply(f"write holding registers: wrong reply type {type(reply).__name__}")
        count = getattr(reply, "count", len(image))
        address = getattr(reply, "address", rm.holding_start)
        if count != len(image) or address != rm.holding_start:
            self.close()
            raise BadReply(f"write holding registers: reply for {count} registers at {address}")

    def _check(self, reply: object, cls: type, count: int, what: str) -> list[int]:
        if not isinstance(reply, cls):
            self.close()
            raise BadReply(f"{what}: wrong reply type {type(reply).__name__}")
        regs = list(getattr(reply, "registers", []))
        if len(regs) != count:
            self.close()
            raise BadReply(f"{what}: expected {count} registers, got {len(regs)}")
        return regs
