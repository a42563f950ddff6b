"""One fault vocabulary for the simulator: the link and PLC faults the emulator and the :class:`FaultProxy`
inject, by name, used by the HIL scenarios (``faults: [{t_s, kind, value, fc, duration_s}]``) and the soak.

========================  ==========  =============================================================
name                      where       injection (``value``; ``fc``: only requests of that function code)
========================  ==========  =============================================================
drop_connections          emulator    every client connection closed; the listener stays up
silent                    emulator    requests accepted and swallowed: nothing answered, nothing applied
delay                     emulator    every answer (and write) only after ``value`` s (default 0.5)
exception                 emulator    Modbus exception ``value`` (default 4) to ``fc`` (default: every)
restart                   emulator    the server goes away and comes back, registers kept (warm)
reboot                    emulator    as restart, the PLC's registers lost (holding image zero)
outage                    emulator    the server is gone until cleared; then it comes back rebooted
refuse                    proxy       the proxy's listener closed: every connect refused
reset                     proxy       a TCP RST instead of forwarding the request
hold                      proxy       the request swallowed
delay_request             proxy       the request forwarded after ``value`` s (executed after a timeout)
delay_reply               proxy       the reply delivered after ``value`` s
truncate                  proxy       half the reply frame, then the connection closed
stale                     proxy       the reply held, then delivered re-stamped with the next request's id
wrong_fc                  proxy       the reply's function code rewritten
short_reply               proxy       one register dropped from the reply
========================  ==========  =============================================================

Sensor faults are the PLC program's own (:class:`shsts_rt.sim.emulator.plc.Faults`: frozen, NaN, offset,
spike readings); the plant's disturbances are plant configuration
(:class:`shsts_rt.sim.plant.config.Disturbance`).

:class:`FaultProxy` is a small asyncio TCP proxy (loopback only) between the daemon's port and the emulator
for the network faults the emulator cannot produce; ``build_rig(transport="proxy")`` puts one in place.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import struct
from collections import Counter, deque
from dataclasses import dataclass, field
from typing import Any, Literal

MBAP_LEN = 6  # transaction id (2), protocol id (2), length (2); then unit id (1) + PDU

PROXY_MODES = (
    "pass",
    "reset",
    "hold",
    "delay_request",
    "delay_reply",
    "truncate",
    "stale",
    "wrong_fc",
    "short_reply",
)


def frame_fc(frame: bytes) -> int:
    """Function code of a Modbus/TCP frame (exception bit cleared); -1 if the frame is too short."""
    return frame[7] & 0x7F if len(frame) > 7 else -1


def restamp(frame: bytes, tid: int) -> bytes:
    """The frame with its transaction id replaced by ``tid``."""
    return struct.pack(">H", tid & 0xFFFF) + frame[2:]


def rewrite_fc(frame: bytes) -> bytes:
    """A reply with a *wrong* function code but a body that still parses: FC3 <-> FC4 (same layout),
    FC16 -> FC6 (address + value, the same 4 bytes). Exception replies are left alone."""
    fc = frame[7]
    new = {3: 4, 4: 3, 16: 6}.get(fc)
    if new is None:
        return frame
    return frame[:7] + bytes([new]) + frame[8:]


def drop_register(frame: bytes) -> bytes:
    """A read reply (FC3/FC4) with its last register removed (byte count and MBAP length fixed up)."""
    if frame[7] not in (3, 4) or len(frame) < 11 or frame[8] < 2:
        return frame
    body = frame[9:-2]
    length = 3 + len(body)
    return frame[:4] + struct.pack(">H", length) + frame[6:8] + bytes([frame[8] - 2]) + body


@dataclass(eq=False)  # hashed by identity: kept in a set of live connections
class _Conn:
    client_w: asyncio.StreamWriter
    upstream_w: asyncio.StreamWriter | None = None
    held: bytes | None = None  # stale mode: a reply held back, delivered on the next request
    last_tid: int = 0
    tasks: list[asyncio.Task[None]] = field(default_factory=list)


class FaultProxy:
    """Loopback TCP proxy (Modbus/TCP framing) between a client and a server, injecting network faults
    frame by frame. Only ever binds ``127.0.0.1``.

    ``arm(mode, fcs=None, count=None, delay_s=0.0)``: apply ``mode`` to frames whose function code is in
    ``fcs`` (None: every one), for the next ``count`` matching frames (None: until ``arm("pass")``).
    Request-side modes: ``reset`` (TCP RST instead of forwarding), ``hold`` (swallow), ``delay_request``
    (forward after ``delay_s``: the server executes it after the client gave up). Reply-side modes:
    ``delay_reply``, ``truncate`` (half the frame, then close), ``stale`` (hold the reply; deliver it,
    re-stamped with the next request's transaction id, before that request's real reply), ``wrong_fc``,
    ``short_reply``. ``set_listening(False)`` closes the listener (clients get ECONNREFUSED).
    """

    def __init__(self, upstream_port: int, upstream_host: str = "127.0.0.1", port: int = 0) -> None:
        self.upstream = (upstream_host, upstream_port)
        self.host = "127.0.0.1"
        self.port = port
        self.mode = "pass"
        self.fcs: set[int] | None = None
        self.count: int | None = None
        self.delay_s = 0.0
        self._server: asyncio.AbstractServer | None = None
        self._conns: set[_Conn] = set()
        self._timers: set[asyncio.TimerHandle] = set()
        self.function_codes: Counter[int] = Counter()  # every request's function code
        self.requests: deque[bytes] = deque(maxlen=256)  # the last requests, raw
        self.injected = 0  # frames a fault was applied to
        self.accepted = 0  # client connections accepted

    # -- lifecycle ---------------------------------------------------------------------------------------
    async def start(self) -> None:
        self._server = await asyncio.start_server(self._handle, self.host, self.port)
        self.port = self._server.sockets[0].getsockname()[1]

    async def stop(self) -> None:
        await self.set_listening(False)

    async def set_listening(self, on: bool) -> None:
        if on and self._server is None:
            await self.start()
        elif not on and self._server is not None:
            self._server.close()
            self._server = None
            self.drop_all()
            with contextlib.suppress(Exception):
                await asyncio.sleep(0)

    def drop_all(self) -> None:
        for c in list(self._conns):
            self._close(c)
        for h in self._timers:
            h.cancel()
        self._timers.clear()

    async def __aenter__(self) -> FaultProxy:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    # -- configuration -------------------------------------------------------------------------------------
    def arm(
        self, mode: str, fcs: set[int] | None = None, count: int | None = None, delay_s: float = 0.0
    ) -> None:
        if mode not in PROXY_MODES:
            raise ValueError(f"unknown proxy mode {mode!r} (one of {', '.join(PROXY_MODES)})")
        self.mode, self.fcs, self.count, self.delay_s = mode, fcs, count, delay_s

    def _applies(self, fc: int, modes: tuple[str, ...]) -> bool:
        if self.mode not in modes or (self.fcs is not None and fc not in self.fcs):
            return False
        if self.count is not None:
            if self.count <= 0:
                return False
            self.count -= 1
            if self.count == 0:
                self.mode = "pass"
        self.injected += 1
        return True

    # -- plumbing ------------------------------------------------------------------------------------------
    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        conn = _Conn(writer)
        self._conns.add(conn)
        self.accepted += 1
        try:
            up_r, up_w = await asyncio.open_connection(*self.upstream)
        except OSError:
            self._close(conn)
            return
        conn.upstream_w = up_w
        loop = asyncio.get_running_loop()
        conn.tasks = [loop.create_task(self._c2s(conn, reader)), loop.create_task(self._s2c(conn, up_r))]
        with contextlib.suppress(asyncio.CancelledError):
            await asyncio.wait(conn.tasks, return_when=asyncio.FIRST_COMPLETED)
        self._close(conn)

    @staticmethod
    async def _frame(reader: asyncio.StreamReader) -> bytes | None:
        try:
            head = await reader.readexactly(MBAP_LEN)
            (length,) = struct.unpack(">H", head[4:6])
            return head + await reader.readexactly(length)
        except (asyncio.IncompleteReadError, ConnectionError, OSError):
            return None

    def _close(self, conn: _Conn, rst: bool = False) -> None:
        self._conns.discard(conn)
        if rst:
            sock = conn.client_w.get_extra_info("socket")
            if sock is not None:
                with contextlib.suppress(OSError):
                    sock.setsockopt(socket.SOL_SOCKET, socket.SO_LINGER, struct.pack("ii", 1, 0))
            conn.client_w.transport.abort()
        else:
            conn.client_w.close()
        if conn.upstream_w is not None:
            conn.upstream_w.close()
        for t in conn.tasks:
            if t is not asyncio.current_task():
                t.cancel()

    def _later(self, delay: float, fn: Any, *args: Any) -> None:
        loop = asyncio.get_running_loop()
        handle: asyncio.TimerHandle

        def run() -> None:
            self._timers.discard(handle)
            fn(*args)

        handle = loop.call_later(delay, run)
        self._timers.add(handle)

    @staticmethod
    def _send(w: asyncio.StreamWriter | None, data: bytes) -> None:
        if w is not None and not w.is_closing():
            w.write(data)

    async def _c2s(self, conn: _Conn, reader: asyncio.StreamReader) -> None:
        while True:
            frame = await self._frame(reader)
            if frame is None:
                return
            fc = frame_fc(frame)
            self.function_codes[fc] += 1
            self.requests.append(frame)
            (conn.last_tid,) = struct.unpack(">H", frame[:2])
            if conn.held is not None:  # stale: the held reply answers this request first
                self._send(conn.client_w, restamp(conn.held, conn.last_tid))
                conn.held = None
            if self._applies(fc, ("reset",)):
                self._close(conn, rst=True)
                return
            if self._applies(fc, ("hold",)):
                continue
            if self._applies(fc, ("delay_request",)):
                self._later(self.delay_s, self._send, conn.upstream_w, frame)
                continue
            self._send(conn.upstream_w, frame)

    async def _s2c(self, conn: _Conn, reader: asyncio.StreamReader) -> None:
        while True:
            frame = await self._frame(reader)
            if frame is None:
                return
            fc = frame_fc(frame)
            if self._applies(fc, ("delay_reply",)):
                self._later(self.delay_s, self._send, conn.client_w, frame)
            elif self._applies(fc, ("truncate",)):
                self._send(conn.client_w, frame[: max(1, len(frame) // 2)])
                with contextlib.suppress(ConnectionError, OSError):
                    await conn.client_w.drain()
                self._close(conn)
                return
            elif self._applies(fc, ("stale",)):
                conn.held = frame
            elif self._applies(fc, ("wrong_fc",)):
                self._send(conn.client_w, rewrite_fc(frame))
            elif self._applies(fc, ("short_reply",)):
                self._send(conn.client_w, drop_register(frame))
            else:
                self._send(conn.client_w, frame)


# ============================================================================ the vocabulary
@dataclass(frozen=True)
class LinkFault:
    name: str
    where: Literal["emulator", "proxy"]
    doc: str
    momentary: bool = False  # done at once (nothing to clear)


LINK_FAULTS: dict[str, LinkFault] = {
    f.name: f
    for f in (
        LinkFault("drop_connections", "emulator", "every client connection closed", momentary=True),
        LinkFault("silent", "emulator", "requests swallowed, nothing answered"),
        LinkFault("delay", "emulator", "every answer only after value s"),
        LinkFault("exception", "emulator", "Modbus exception value to fc"),
        LinkFault("restart", "emulator", "server restart, registers kept", momentary=True),
        LinkFault("reboot", "emulator", "server restart, registers lost", momentary=True),
        LinkFault("outage", "emulator", "server gone until cleared, then back rebooted"),
        LinkFault("refuse", "proxy", "every connect refused"),
        *(LinkFault(m, "proxy", f"proxy mode {m}") for m in PROXY_MODES if m != "pass"),
    )
}
FAULT_NAMES: tuple[str, ...] = tuple(LINK_FAULTS)
DEFAULT_DELAY_S = 0.5
DEFAULT_EXCEPTION = 4  # server device failure


def fault_problem(name: str, *, proxy: bool = True) -> str | None:
    """Why ``name`` is not a fault this rig can inject (None: it is)."""
    f = LINK_FAULTS.get(name)
    if f is None:
        return f"unknown fault {name!r} (one of {', '.join(FAULT_NAMES)})"
    if f.where == "proxy" and not proxy:
        return f"fault {name!r} needs the fault proxy"
    return None


def _parts(rig: Any, name: str) -> tuple[LinkFault, Any]:
    problem = fault_problem(name, proxy=getattr(rig, "proxy", None) is not None)
    if problem is not None:
        raise ValueError(problem)
    f = LINK_FAULTS[name]
    target = rig.emu if f.where == "emulator" else rig.proxy
    if target is None:
        raise ValueError(f"fault {name!r} needs the Modbus path (the emulator), not the in-process port")
    return f, target


async def start_fault(rig: Any, name: str, *, value: float | None = None, fc: int | None = None) -> None:
    """Inject fault ``name`` (module table) into ``rig`` (a :class:`shsts_rt.sim.rig.Rig`: ``emu``, ``core``,
    ``proxy``); ``value`` and ``fc`` as the table says."""
    _, target = _parts(rig, name)
    fcs = None if fc is None else {int(fc)}
    if name == "drop_connections":
        target.drop_connections()
    elif name == "silent":
        target.set_silent(True)
    elif name == "delay":
        target.set_delay(DEFAULT_DELAY_S if value is None else float(value))
    elif name == "exception":
        target.set_exception(DEFAULT_EXCEPTION if value is None else int(value), fc=fc)
    elif name in ("restart", "reboot"):
        await target.restart(keep_state=name == "restart")
    elif name == "outage":
        await target.stop()
    elif name == "refuse":
        await target.set_listening(False)
    else:
        target.arm(name, fcs=fcs, delay_s=0.0 if value is None else float(value))


async def clear_fault(rig: Any, name: str, *, fc: int | None = None) -> None:
    """End fault ``name`` (a no-op for the momentary ones)."""
    f, target = _parts(rig, name)
    if f.momentary:
        return
    if name == "silent":
        target.set_silent(False)
    elif name == "delay":
        target.set_delay(0.0)
    elif name == "exception":
        target.set_exception(None, fc=fc)
    elif name == "outage":
        rig.core.reboot()
        await target.start()
    elif name == "refuse":
        await target.set_listening(True)
    else:
        target.arm("pass")
