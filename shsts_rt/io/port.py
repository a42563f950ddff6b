"""The port to the field PLC: what the control loop talks to (architecture.md, "io/").

Two implementations share the register encoding of :class:`shsts_rt.registers.RegisterMap`:

* :class:`shsts_rt.io.modbus.ModbusPort`: pymodbus ``AsyncModbusTcpClient`` over Modbus/TCP (production,
  and HIL over loopback);
* :class:`shsts_rt.io.inprocess.InProcessPort`: the emulator's PLC program called directly, no socket.

Every link or protocol problem raises one exception family, :class:`PortError`, so the loop has exactly
one ``except`` to degrade on. The subclasses tell the loop (and the alarms) *why*:

* :class:`LinkDown`: not connected, connect refused, no answer within the timeout;
* :class:`BadReply`: a reply of the wrong type or length (pymodbus-3.16.md P8);
* :class:`PlcRefused`: the PLC answered with a Modbus exception (``code`` = exception code).
"""

from __future__ import annotations

from typing import Protocol


class PortError(Exception):
    """Any link or protocol problem with the PLC; ``reason`` is one sentence for alarms and logs."""

    kind = "port"

    def __init__(self, reason: str) -> None:
        super().__init__(reason)
        self.reason = reason


class LinkDown(PortError):
    """Not connected, connection refused or lost, or no answer within the request timeout."""

    kind = "link"


class BadReply(PortError):
    """The PLC answered with a reply of the wrong type or register count."""

    kind = "reply"


class PlcRefused(PortError):
    """The PLC answered a request with a Modbus exception response."""

    kind = "exception"

    def __init__(self, reason: str, code: int) -> None:
        super().__init__(reason)
        self.code = code


class PlcPort(Protocol):
    """What the loop talks to. All values are engineering units decoded through the register map."""

    @property
    def connected(self) -> bool:
        """True while the link is up (as far as the port knows)."""
        ...

    async def connect(self) -> bool:
        """One bounded connection attempt; True when connected afterwards. Never raises."""
        ...

    async def read_inputs(self) -> dict[str, float]:
        """Input registers decoded: fuel_flow (L/min), air_flow (kg/s), plc_status, heartbeat_echo,
        plc_cycle. Raises PortError."""
        ...

    async def read_holding(self) -> dict[str, float]:
        """Holding registers decoded: fuel_cmd (V), air_cmd (V), heartbeat, command_word. Raises PortError."""
        ...

    async def write_holding(self, values: dict[str, float]) -> None:
        """Write the whole holding image (fuel_cmd, air_cmd, heartbeat, command_word) in one FC16.
        Raises PortError."""
        ...

    def close(self) -> None:
        """Drop the link (synchronous, idempotent)."""
        ...
