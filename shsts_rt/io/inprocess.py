"""In-process port: the emulator's PLC program called directly, with the same register encoding.

The values go through exactly the same :class:`RegisterMap` encode/decode (float32 rounding, word order,
scaling) as over Modbus/TCP, so an in-process HIL run gives the same trajectory digit for digit as a
loopback run; only the socket is missing. ``fail_next``/``set_down`` inject link faults for tests.
"""

from __future__ import annotations

from typing import Protocol

from ..registers import RegisterMap
from .port import LinkDown, PlcRefused, PortError


class PlcCoreLike(Protocol):
    """What :class:`shsts_rt.sim.emulator.plc.PlcCore` offers (duck-typed: io/ does not import sim/)."""

    def read_inputs(self) -> list[int]: ...

    def read_holding(self) -> list[int]: ...

    def write_holding(self, address: int, values: list[int]) -> int | None: ...


class InProcessPort:
    def __init__(self, core: PlcCoreLike, regmap: RegisterMap) -> None:
        self.core = core
        self.regmap = regmap
        self.connected = False
        self._down = False
        self.connects = 0

    def set_down(self, down: bool) -> None:
        """Simulate a pulled cable (True) or its return (False)."""
        self._down = down
        if down:
            self.connected = False

    async def connect(self) -> bool:
        if not self._down and not self.connected:
            self.connected = True
            self.connects += 1
        return self.connected

    def close(self) -> None:
        self.connected = False

    def _require(self) -> None:
        if not self.connected:
            raise LinkDown("not connected to the in-process PLC")

    async def read_inputs(self) -> dict[str, float]:
        self._require()
        return self.regmap.decode_inputs(list(self.core.read_inputs()))

    async def read_holding(self) -> dict[str, float]:
        self._require()
        return self.regmap.decode_holding(list(self.core.read_holding()))

    async def write_holding(self, values: dict[str, float]) -> None:
        self._require()
        bad = self.regmap.holding_violations(values)
        if bad:
            raise PortError("refusing to write out-of-range holding values: " + "; ".join(bad))
        code = self.core.write_holding(self.regmap.holding_start, self.regmap.encode_holding(values))
        if code is not None:
            raise PlcRefused(f"write holding registers: PLC answered Modbus exception {int(code)}", int(code))
