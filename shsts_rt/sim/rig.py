"""The rig, built once: the emulator's PLC program + plant, a transport, the real ControlLoop on a FakeClock.

One builder for everything that runs the daemon against the simulator: ``shsts-rt run --emulator``
(:func:`emulator_server`), the HIL runner, the soak, the timing benchmark, the identification bench and the
test fixtures (:func:`build_rig`)::

    async with build_rig(tmp_path, settle=(5.2308, 1.0), transport="proxy") as rig:
        await rig.loop.run(ticks=30)
        rig.core.faults.fuel = "nan"          # PLC-side fault injection (shsts_rt.sim.emulator.plc.Faults)
        rig.proxy.arm("reset")                # a network fault (shsts_rt.sim.faults.FaultProxy)
        await rig.run(10)
        rig.records                           # every tick record, in order

Transports: ``tcp`` (the real :class:`~shsts_rt.io.modbus.ModbusPort` to the emulator on 127.0.0.1, an
ephemeral port), ``inprocess`` (:class:`~shsts_rt.io.inprocess.InProcessPort` calling the same PLC program
directly) and ``proxy`` (``tcp`` with a :class:`~shsts_rt.sim.faults.FaultProxy` between the port and the
emulator). Nothing here sleeps on the wall clock: the FakeClock jumps to each deadline and the lockstep
emulator advances the plant one period per heartbeat change.

The daemon (``shsts_rt.daemon``) never imports this package; it takes :func:`emulator_server` as a
factory from the CLI.
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import AsyncIterator, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from ..clock import Clock, FakeClock
from ..daemon.config import SETPOINTS_NAME, DaemonConfig, SetpointsFile, load_daemon_config
from ..daemon.historian import Historian
from ..daemon.loop import ControlLoop
from ..daemon.operator import SetpointStore
from ..registers import RegisterMap
from .emulator.plc import PlcCore
from .plant import Plant, load_plant_config

Transport = Literal["tcp", "inprocess", "proxy"]
TRANSPORTS: tuple[str, ...] = ("tcp", "inprocess", "proxy")


@dataclass
class Rig:
    cfg: DaemonConfig
    core: PlcCore
    emu: Any  # shsts_rt.sim.emulator.server.Emulator | None (in-process)
    port: Any
    loop: ControlLoop
    clock: Any  # a FakeClock unless build_rig was given another Clock
    store: SetpointStore | None
    historian: Any  # Historian | None
    records: list[dict[str, Any]] = field(default_factory=list)
    proxy: Any = None  # shsts_rt.sim.faults.FaultProxy with transport="proxy"

    @property
    def plant(self) -> Plant:
        return self.core.plant

    async def run(self, ticks: int) -> list[dict[str, Any]]:
        start = len(self.records)
        await self.loop.run(ticks=ticks)
        return self.records[start:]


def default_controller(cfg: DaemonConfig) -> Any:
    from ..control import build_controller

    return build_controller(cfg.control, name=None)


def build_plc(
    regmap: RegisterMap,
    *,
    plant_cfg: Any = None,
    plant_seed: int = 0,
    period_s: float = 1.0,
    settle: tuple[float, float] | None = None,
    boot_settled: bool = False,
    mode: Literal["lockstep", "realtime"] = "lockstep",
) -> PlcCore:
    """The PLC program over a seeded plant (``plant_cfg`` default: ``config/plant.yaml``, with flowmeter
    noise). ``settle=(fuel_lpm, air_kg_s)``: the plant runs at that operating point with the holding
    registers preset to the commands that hold it (a running plant). The PLC's boot scan reads the plant:
    with ``boot_settled`` the plant is settled before the PLC boots (the HIL scenarios); otherwise the PLC
    boots over the plant at rest, which is then settled and scanned once more (the daemon's tests)."""
    plant = Plant(plant_cfg if plant_cfg is not None else load_plant_config(), seed=plant_seed)
    if settle is not None and boot_settled:
        fuel_v, air_v = plant.settle(*settle)
        core = PlcCore(plant, regmap, mode=mode, period_s=period_s)
        core.preset(fuel_v, air_v)
        return core
    core = PlcCore(plant, regmap, mode=mode, period_s=period_s)
    if settle is not None:
        fuel_v, air_v = plant.settle(*settle)
        core.preset(fuel_v, air_v)
        core.refresh_inputs()
    return core


@contextlib.asynccontextmanager
async def build_rig(
    state_dir: str | Path | None = None,
    *,
    transport: Transport = "tcp",
    settle: tuple[float, float] | None = None,
    setpoints: SetpointsFile | None = None,
    controller: Any = None,
    cfg: DaemonConfig | None = None,
    historian: bool | Any = True,
    plant_seed: int = 0,
    plant_cfg: Any = None,
    period_s: float | None = None,
    boot_settled: bool = False,
    timeout_s: float | None = None,
    clock: Clock | None = None,
    wrap_port: Callable[[Any], Any] | None = None,
    **loop_kw: Any,
) -> AsyncIterator[Rig]:
    """Build the rig (module doc). ``state_dir``: the setpoint store and the historian live there; None for
    a rig without state files (the HIL runner: ``setpoints`` then required, no historian). ``timeout_s``:
    the port's request timeout (default ``cfg.plc.timeout_s``); ``period_s``: the PLC's lockstep period
    (default ``cfg.loop.period_s``); ``historian``: on/off (in ``state_dir``) or a historian object;
    ``clock``: default a FakeClock at 1000 s; ``wrap_port``: wraps the port before the loop gets it (the
    timing benchmark's timing proxy); ``loop_kw`` go to :class:`ControlLoop`."""
    if transport not in TRANSPORTS:
        raise ValueError(f"transport must be one of {', '.join(TRANSPORTS)}, got {transport!r}")
    cfg = cfg or load_daemon_config()
    store: SetpointStore | None = None
    hist: Historian | None = None
    if state_dir is not None:
        state = Path(state_dir)
        state.mkdir(parents=True, exist_ok=True)
        cfg = dataclasses.replace(cfg, state_dir=str(state))
    regmap = RegisterMap.from_file(cfg.plc_map_path())
    core = build_plc(
        regmap,
        plant_cfg=plant_cfg,
        plant_seed=plant_seed,
        period_s=period_s if period_s is not None else cfg.loop.period_s,
        settle=settle,
        boot_settled=boot_settled,
    )
    sp = setpoints or SetpointsFile(
        fuel_lpm=settle[0] if settle else 0.0, air_kg_s=settle[1] if settle else 0.0, afr=14.7
    )
    if state_dir is not None:
        store = SetpointStore(Path(state_dir) / SETPOINTS_NAME)
        if not store.path.exists():
            store.save(sp)
        sp = store.load()
        if historian is True:
            hist = Historian(Path(state_dir) / cfg.historian.file, cfg.historian.synchronous)
    if historian is not True and historian is not False:
        hist = historian
    if state_dir is None and setpoints is None and settle is None:
        raise ValueError("a rig without a state directory needs setpoints (or settle)")
    clock = clock if clock is not None else FakeClock(1000.0)
    timeout = timeout_s if timeout_s is not None else cfg.plc.timeout_s
    async with contextlib.AsyncExitStack() as stack:
        emu = proxy = None
        if transport == "inprocess":
            from ..io.inprocess import InProcessPort

            port: Any = InProcessPort(core, regmap)
        else:
            from ..io.modbus import ModbusPort
            from .emulator.server import Emulator

            emu = await stack.enter_async_context(Emulator(core, host="127.0.0.1", port=0))
            target = emu.port
            if transport == "proxy":
                from .faults import FaultProxy

                proxy = await stack.enter_async_context(FaultProxy(emu.port))
                target = proxy.port
            port = ModbusPort(regmap, "127.0.0.1", target, timeout_s=timeout)
        if wrap_port is not None:
            port = wrap_port(port)
        rig_ref: list[Rig] = []
        # the loop's port, not the one built here: a test may swap it (rig.loop.port = ...)
        stack.callback(lambda: (rig_ref[0].loop.port if rig_ref else port).close())
        if hist is not None:
            stack.callback(hist.close)
        records: list[dict[str, Any]] = []
        loop = ControlLoop(
            cfg,
            port,
            controller if controller is not None else default_controller(cfg),
            clock,
            hist,
            records.append,
            setpoints=sp,
            persist=store.save if store is not None else None,
            regmap=regmap,
            **loop_kw,
        )
        rig = Rig(cfg, core, emu, port, loop, clock, store, hist, records, proxy)
        rig_ref.append(rig)
        yield rig


def emulator_server(cfg: DaemonConfig, regmap: RegisterMap, mode: Literal["lockstep", "realtime"]) -> Any:
    """``shsts-rt run --emulator``: the emulator (``cfg.plant_path()``, seed 0) on 127.0.0.1, an ephemeral
    port; an async context manager whose value has ``.port``. The daemon takes this as a factory
    (``run_daemon(emulator=emulator_server)``) so that it never imports the simulator."""
    from .emulator.server import Emulator

    core = PlcCore(
        Plant(load_plant_config(cfg.plant_path()), seed=0), regmap, mode=mode, period_s=cfg.loop.period_s
    )
    return Emulator(core, host="127.0.0.1", port=0)


PlcServerFactory = Callable[[DaemonConfig, RegisterMap, Literal["lockstep", "realtime"]], Any]


async def measure_throughput(
    ticks: int = 1000, transport: Transport = "tcp", synchronous: str = "NORMAL"
) -> dict[str, float]:
    """Lockstep ticks per second of wall time at the 0.068 kg/s / 1.0 kg/s point (real NSMPC, historian)."""
    import tempfile
    import time

    cfg = load_daemon_config()
    cfg = dataclasses.replace(cfg, historian=dataclasses.replace(cfg.historian, synchronous=synchronous))  # type: ignore[arg-type]
    with tempfile.TemporaryDirectory() as d:
        async with build_rig(d, settle=(0.068 * 60 / 0.78, 1.0), transport=transport, cfg=cfg) as rig:
            t = time.perf_counter()
            await rig.run(ticks)
            wall = time.perf_counter() - t
            states = {r["state"] for r in rig.records}
    return {
        "ticks": ticks,
        "wall_s": wall,
        "ticks_per_s": ticks / wall,
        "ms_per_tick": 1e3 * wall / ticks,
        "all_normal": float(states == {"normal"}),
    }


def main(argv: list[str] | None = None) -> int:
    """``python -m shsts_rt.sim.rig [TICKS]``: the lockstep throughput figures of docs/daemon.md."""
    import asyncio
    import sys

    from ..daemon.logsetup import configure

    configure(level="warning")
    args = sys.argv[1:] if argv is None else argv
    ticks = int(args[0]) if args else 1000
    for transport in ("tcp", "inprocess"):
        for sync in ("NORMAL", "FULL"):
            r = asyncio.run(measure_throughput(ticks, transport, sync))  # type: ignore[arg-type]
            print(
                f"{transport:9s} historian {sync:6s}: {r['ticks_per_s']:6.0f} ticks/s "
                f"({r['ms_per_tick']:.2f} ms per tick, {ticks} ticks, all normal: {bool(r['all_normal'])})"
            )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
