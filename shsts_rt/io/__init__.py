"""The port to the field PLC (Protocol, Modbus/TCP client port, in-process port)."""

from .port import BadReply, LinkDown, PlcPort, PlcRefused, PortError

__all__ = ["BadReply", "LinkDown", "PlcPort", "PlcRefused", "PortError"]
