"""A lockstep test rig for the daemon: the emulator's PLC program + plant, the real port (Modbus/TCP over
loopback, or in-process), the real ControlLoop on a FakeClock. Used by the daemon's own tests and meant for
the HIL, soak and fault-injection suites too::

    async with lockstep_rig(tmp_path, settle=(5.2308, 1.0)) as rig:
        await rig.loop.run(ticks=30)
        rig.core.faults.fuel = "nan"          # PLC-side fault injection (shsts_rt.sim.emulator.plc.Faults)
        await rig.run(10)
        rig.records                           # every tick record, in order

Nothing here sleeps on the wall clock: the FakeClock jumps to each deadline and the lockstep emulator
advances the plant one period per heartbeat change.
"""

from __future__ import annotations

import contextlib
import dataclasses
from collections.abc import AsyncIterator
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from ..clock import FakeClock
from ..io.inprocess import InProcessPort
from ..registers import RegisterMap
from .config import SETPOINTS_NAME, DaemonConfig, SetpointsFile, load_daemon_config
from .historian import Historian
from .loop import ControlLoop
from .operator import SetpointStore


@dataclass
class Rig:
    cfg: DaemonConfig
    core: Any  # shsts_rt.sim.emulator.plc.PlcCore
    emu: Any  # shsts_rt.sim.emulator.server.Emulator | None (in-process)
    port: Any
    loop: ControlLoop
    clock: FakeClock
    store: SetpointStore
    historian: Historian | None
    records: list[dict[str, Any]] = field(default_factory=list)

    async def run(self, ticks: int) -> list[dict[str, Any]]:
        start = len(self.records)
        await self.loop.run(ticks=ticks)
        return self.records[start:]


def default_controller(cfg: DaemonConfig) -> Any:
    from ..control import build_controller

    return build_controller(cfg.control, name=None)


@contextlib.asynccontextmanager
async def lockstep_rig(
    state_dir: str | Path,
    *,
    settle: tuple[float, float] | None = None,
    setpoints: SetpointsFile | None = None,
    controller: Any = None,
    cfg: DaemonConfig | None = None,
    transport: Literal["tcp", "inprocess"] = "tcp",
    historian: bool = True,
    plant_seed: int = 0,
    plant_cfg: Any = None,
    **loop_kw: Any,
) -> AsyncIterator[Rig]:
    """Build the rig; ``settle=(fuel_lpm, air_kg_s)`` starts the plant at that operating point with the PLC's
    holding registers preset to the commands that hold it (a running plant). ``plant_cfg``: a PlantConfig
    (default ``config/plant.yaml``, with flowmeter noise)."""
    from ..sim.emulator.plc import PlcCore
    from ..sim.plant import Plant, load_plant_config

    cfg = cfg or load_daemon_config()
    state = Path(state_dir)
    state.mkdir(parents=True, exist_ok=True)
    cfg = dataclasses.replace(cfg, state_dir=str(state))
    regmap = RegisterMap.from_file(cfg.plc_map_path())
    plant = Plant(plant_cfg if plant_cfg is not None else load_plant_config(), seed=plant_seed)
    core = PlcCore(plant, regmap, mode="lockstep", period_s=cfg.loop.period_s)
    if settle is not None:
        fuel_v, air_v = plant.settle(*settle)
        core.preset(fuel_v, air_v)
        core.refresh_inputs()
    store = SetpointStore(state / SETPOINTS_NAME)
    sp = setpoints or SetpointsFile(
        fuel_lpm=settle[0] if settle else 0.0, air_kg_s=settle[1] if settle else 0.0, afr=14.7
    )
    if not store.path.exists():
        store.save(sp)
    sp = store.load()
    hist = Historian(state / cfg.historian.file, cfg.historian.synchronous) if historian else None
    clock = FakeClock(1000.0)
    async with contextlib.AsyncExitStack() as stack:
        emu = None
        if transport == "tcp":
            from ..io.modbus import ModbusPort
            from ..sim.emulator.server import Emulator

            emu = await stack.enter_async_context(Emulator(core, host="127.0.0.1", port=0))
            port: Any = ModbusPort(regmap, "127.0.0.1", emu.port, timeout_s=cfg.plc.timeout_s)
        else:
            port = InProcessPort(core, regmap)
        stack.callback(port.close)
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
            persist=store.save,
            regmap=regmap,
            **loop_kw,
        )
        yield Rig(cfg, core, emu, port, loop, clock, store, hist, records)


async def measure_throughput(
    ticks: int = 1000, transport: Literal["tcp", "inprocess"] = "tcp", synchronous: str = "NORMAL"
) -> dict[str, float]:
    """Lockstep ticks per second of wall time at the 0.068 kg/s / 1.0 kg/s point (real NSMPC, historian)."""
    import tempfile
    import time

    cfg = load_daemon_config()
    cfg = dataclasses.replace(cfg, historian=dataclasses.replace(cfg.historian, synchronous=synchronous))  # type: ignore[arg-type]
    with tempfile.TemporaryDirectory() as d:
        async with lockstep_rig(d, settle=(0.068 * 60 / 0.78, 1.0), transport=transport, cfg=cfg) as rig:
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
    """``python -m shsts_rt.daemon.testing [TICKS]``: the lockstep throughput figures of docs/daemon.md."""
    import asyncio
    import sys

    from .logsetup import configure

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
