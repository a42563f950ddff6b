"""The plant emulator as a Modbus/TCP server: pymodbus 3.16.1 ``ModbusTcpServer`` + a ``SimDevice`` whose
async action hook hands every request to :class:`~shsts_rt.sim.emulator.plc.PlcCore` (pymodbus-3.16.md §4).

* The device is the 4-tuple form (coils, discrete inputs, holding, input) so HR and IR are separate
  (P10), with 0-based ``SimData`` blocks sized from ``config/plc.yaml`` (P9).
* The hook is the whole PLC interface: on FC4/FC3 it copies the core's image into the live block before
  pymodbus answers; on FC16 it asks ``core.write_holding`` and returns exception 3 (nothing stored) or
  lets pymodbus store exactly what the core accepted. Any other function code gets exception 1.
  The hook never awaits on the normal path (P8: a slow hook makes clients accept wrong replies).
* Time: lockstep needs nothing here (the write steps the plant). Realtime: a timer task on the server's
  loop advances the core by the measured wall-clock time (``loop.time()``), every ``tick_s``; the core
  sub-steps the plant on its own fixed grid.
* Fault injection for tests: ``drop_connections()``, ``set_silent(True)`` (connections stay open, requests
  are swallowed: nothing answered, nothing applied), ``set_delay(s)``, ``set_exception(code, fc=...)``,
  ``restart(keep_state=True|False)`` (the listener and all connections go away and come back on the same
  port; keep_state=False is a PLC reboot: registers zero, plant physics kept). Sensor faults live on
  ``core.faults``. By name, for scenarios and the soak: :mod:`shsts_rt.sim.faults`.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import logging
import signal
import sys
from typing import Any

from pymodbus.constants import ExcCodes
from pymodbus.server import ModbusTcpServer
from pymodbus.simulator import DataType, SimData, SimDevice

from ...clock import Clock, MonotonicClock
from ...configutil import ConfigError
from .plc import PlcCore

log = logging.getLogger("shsts_rt.emulator")
# pymodbus reports a malformed frame at ERROR with a hex dump of the last frames appended (an attacker's
# garbage would fill stderr): such records are counted and logged here at debug level, first line only.
MALFORMED_FRAME = (
    "Invalid Modbus protocol id",
    "Very short frame",
    "Short frame",
    "request ask for",
    "Unable to decode",
    "unexpected data",
    "Frame check failed",
    "requested device id does not exist",
)


class _PymodbusLogFilter(logging.Filter):
    """On the ``pymodbus.logging`` logger: malformed frames counted (``malformed``) and re-logged at debug
    without the frame dump; pymodbus' other records also go to debug (the daemon and the emulator report
    link and request problems themselves)."""

    def __init__(self) -> None:
        super().__init__()
        self.malformed = 0

    def filter(self, record: logging.LogRecord) -> bool:
        first = record.getMessage().split("\n", 1)[0]
        if any(p in first for p in MALFORMED_FRAME):
            self.malformed += 1
            log.debug("malformed Modbus frame ignored (%d so far): %s", self.malformed, first[:200])
        else:
            log.debug("pymodbus: %s", first[:200])
        return False


PYMODBUS_FILTER = _PymodbusLogFilter()


def _install_pymodbus_filter() -> None:
    pm_log = logging.getLogger("pymodbus.logging")
    if PYMODBUS_FILTER not in pm_log.filters:
        pm_log.addFilter(PYMODBUS_FILTER)
    pm_log.setLevel(logging.ERROR)  # frame errors must reach the filter to be counted


ALLOWED_FUNCTIONS = (3, 4, 16)
_ANY_FC = -1  # key in the exception table: every function code


class Emulator:
    def __init__(
        self,
        core: PlcCore,
        host: str = "127.0.0.1",
        port: int = 0,
        tick_s: float = 0.02,
        clock: Clock | None = None,
    ) -> None:
        """``clock``: what the realtime timer reads and sleeps on (default the monotonic clock, which is
        ``loop.time()``); tests pass a FakeClock to drive realtime mode without waiting."""
        self.core = core
        self.clock: Clock = clock or MonotonicClock()
        self.host = host
        self.port = port
        self.tick_s = tick_s
        self._server: ModbusTcpServer | None = None
        self._timer: asyncio.Task[None] | None = None
        self._silent = False
        self._swallowed: set[asyncio.Future[None]] = set()
        self._delay_s = 0.0
        self._exceptions: dict[int, int] = {}
        self.requests = 0  # requests answered or swallowed (diagnostics / benchmarks)
        self._malformed0 = PYMODBUS_FILTER.malformed

    @property
    def malformed_frames(self) -> int:
        """Malformed frames pymodbus rejected since this emulator was made (counted process-wide: with two
        emulators in one process each sees the other's too)."""
        return PYMODBUS_FILTER.malformed - self._malformed0

    # -- lifecycle -----------------------------------------------------------------------------------------
    def _device(self) -> SimDevice:
        rm = self.core.regmap
        bits = [SimData(0, count=1, values=False, datatype=DataType.BITS)]
        hr = [SimData(rm.holding_start, count=rm.holding_count, values=0, datatype=DataType.REGISTERS)]
        ir = [SimData(rm.input_start, count=rm.input_count, values=0, datatype=DataType.REGISTERS)]
        return SimDevice(id=rm.unit_id, simdata=(bits, bits, hr, ir), action=self._hook)

    async def start(self) -> None:
        """Listen on (host, port); port 0 binds an ephemeral port, then ``self.port`` is the real one."""
        _install_pymodbus_filter()  # pymodbus-3.16.md §3.7: no WARNING noise, no frame dumps on stderr
        server = ModbusTcpServer(self._device(), address=(self.host, self.port))
        await server.serve_forever(background=True)
        self._server = server
        self.port = server.transport.sockets[0].getsockname()[1]  # type: ignore[attr-defined]
        if self.core.mode == "realtime" and self._timer is None:
            self._timer = asyncio.get_running_loop().create_task(self._realtime())
        log.info("emulator listening on %s:%d (%s)", self.host, self.port, self.core.mode)

    async def stop(self) -> None:
        if self._timer is not None:
            self._timer.cancel()
            with contextlib.suppress(asyncio.CancelledError):
                await self._timer
            self._timer = None
        await self._stop_server()

    async def _stop_server(self) -> None:
        self._release_swallowed()
        if self._server is not None:
            await self._server.shutdown()  # never ServerAsyncStop() (P11)
            self._server = None

    async def restart(self, keep_state: bool = True) -> None:
        """The server goes away (clients see the drop) and comes back on the same port. keep_state=False
        also reboots the PLC (holding registers zero; the plant keeps its physical state)."""
        await self._stop_server()
        if not keep_state:
            self.core.reboot()
        server = ModbusTcpServer(self._device(), address=(self.host, self.port))
        await server.serve_forever(background=True)
        self._server = server

    async def __aenter__(self) -> Emulator:
        await self.start()
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.stop()

    @property
    def connections(self) -> int:
        return 0 if self._server is None else len(self._server.active_connections)

    # -- fault injection -----------------------------------------------------------------------------------
    def drop_connections(self) -> None:
        """Close every client connection (the listener stays up: clients can reconnect at once)."""
        if self._server is None:
            return
        for conn in list(self._server.active_connections.values()):
            conn.close()

    def set_silent(self, silent: bool) -> None:
        """Silent peer: accept connections and requests, never answer, apply nothing."""
        self._silent = silent
        if not silent:
            self._release_swallowed()

    def set_delay(self, seconds: float) -> None:
        """Answer every request (and apply every write) only after ``seconds``."""
        if not seconds >= 0:
            raise ValueError(f"delay must be >= 0 s, got {seconds!r}")
        self._delay_s = seconds

    def set_exception(self, code: int | None, *, fc: int | None = None) -> None:
        """Answer requests of function code ``fc`` (None: every one) with Modbus exception ``code``;
        ``code=None`` ends it (for ``fc``, or with ``fc=None`` every injected exception)."""
        if code is None:
            if fc is None:
                self._exceptions.clear()
            else:
                self._exceptions.pop(fc, None)
            return
        ExcCodes(code)  # ValueError for a code Modbus does not define
        if fc is None:
            self._exceptions.clear()
            self._exceptions[_ANY_FC] = code
        else:
            self._exceptions[fc] = code

    def _release_swallowed(self) -> None:
        for fut in self._swallowed:
            fut.cancel()  # the request task ends with CancelledError: nothing is sent
        self._swallowed.clear()

    # -- the PLC interface -----------------------------------------------------------------------------------
    async def _hook(
        self,
        function_code: int,
        start_address: int,
        address: int,
        count: int,
        registers: list[int],
        set_values: Any,
    ) -> ExcCodes | None:
        self.requests += 1
        if self._silent:
            fut: asyncio.Future[None] = asyncio.get_running_loop().create_future()
            self._swallowed.add(fut)
            await fut  # cancelled by set_silent(False) / stop(): the request is never answered
        if self._delay_s > 0:
            await asyncio.sleep(self._delay_s)
        injected = self._exceptions.get(function_code, self._exceptions.get(_ANY_FC))
        if injected is not None:
            return ExcCodes(injected)
        if function_code not in ALLOWED_FUNCTIONS:
            return ExcCodes.ILLEGAL_FUNCTION
        core = self.core
        if function_code == 16:
            if set_values is None:
                return ExcCodes.ILLEGAL_VALUE
            code = core.write_holding(address, list(set_values))
            if code is not None:
                return ExcCodes(code)
            # pymodbus stores set_values into the block after we return; keep the rest in step too
            registers[:] = core.read_holding()
            return None
        image = core.read_inputs() if function_code == 4 else core.read_holding()
        registers[:] = image
        return None

    async def _realtime(self) -> None:
        """Realtime mode: every ``tick_s`` (absolute deadlines, no drift) advance the plant by the clock
        time that really passed; the core sub-steps it on its fixed grid."""
        clock = self.clock
        last = clock.now()
        deadline = last
        while True:
            deadline += self.tick_s
            await clock.sleep_until(deadline)
            now = clock.now()
            if now - deadline > 1.0:  # stalled (suspend, debugger): realign instead of bursting
                deadline = now
            # at most 2 s of plant time per tick: after a long stall the plant falls behind the wall
            # clock rather than computing an hour of sub-steps on the server's loop
            self.core.advance(min(max(0.0, now - last), 2.0))
            last = now


# -- command line ------------------------------------------------------------------------------------------
def build_core(ns: argparse.Namespace) -> PlcCore:
    """Plant + register map + PLC from the CLI arguments (raises ConfigError / ValueError)."""
    from ...registers import DEFAULT_PLC_MAP, RegisterMap
    from ..plant import Plant, load_plant_config

    cfg = load_plant_config(getattr(ns, "config", None))
    regmap = RegisterMap.from_file(getattr(ns, "plc_map", None) or DEFAULT_PLC_MAP)
    plant = Plant(cfg, seed=getattr(ns, "seed", 0) or 0)
    return PlcCore(plant, regmap, mode=getattr(ns, "mode", "realtime") or "realtime")


def run_cli(ns: argparse.Namespace) -> int:
    """``shsts-rt emulator``: serve until SIGINT/SIGTERM. Prints "listening on HOST:PORT" (flushed)."""
    try:
        core = build_core(ns)
    except ConfigError as exc:
        return exc.report("shsts-rt emulator: ")
    except (OSError, ValueError) as exc:
        print(f"shsts-rt emulator: {exc}", file=sys.stderr)
        return 2
    port = ns.port
    if not 0 <= port < 65536:
        print(f"shsts-rt emulator: --port must be 0..65535, got {port}", file=sys.stderr)
        return 2
    try:
        return asyncio.run(_serve(core, ns.host, port))
    except KeyboardInterrupt:
        return 0


async def _serve(core: PlcCore, host: str, port: int) -> int:
    emu = Emulator(core, host=host, port=port)
    try:
        await emu.start()
    except (OSError, RuntimeError) as exc:
        print(f"shsts-rt emulator: cannot listen on {host}:{port} ({exc})", file=sys.stderr)
        return 1
    stop = asyncio.Event()
    loop = asyncio.get_running_loop()
    for sig in (signal.SIGINT, signal.SIGTERM):
        with contextlib.suppress(NotImplementedError, RuntimeError):
            loop.add_signal_handler(sig, stop.set)
    # only now: a SIGTERM right after "listening" must already be a clean stop
    print(f"listening on {host}:{emu.port}", flush=True)
    print(f"mode {core.mode}, unit id {core.regmap.unit_id}; Ctrl-C to stop", file=sys.stderr, flush=True)
    try:
        await stop.wait()
    finally:
        await emu.stop()
    return 0
