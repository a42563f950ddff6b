"""Emulator speed benchmark: plant steps per second in-process and lockstep steps per second over loopback.

    .venv/bin/python -m shsts_rt.sim.emulator.bench            # full run, JSON on stdout
    .venv/bin/python -m shsts_rt.sim.emulator.bench --quick    # fewer repetitions

What is timed (``time.perf_counter``), each with the default ``config/plant.yaml`` (noise on):

* ``plant_600s``: one 600 s scenario, ``Plant.step(dt=1 s)`` x 600 with a changing command, repeated;
  reports the median wall time of one scenario and plant steps/s.
* ``plant_realtime_substeps``: ``Plant.step(dt=0.01 s)``, the realtime sub-step, steps/s.
* ``core_lockstep``: PlcCore ``read_inputs`` + ``write_holding`` (heartbeat + 1) in-process: steps/s.
* ``tcp_lockstep_same_process``: pymodbus client and emulator server on one event loop over 127.0.0.1:
  one step = FC4 read of the input image + FC16 write of the holding image (the daemon's tick).
* ``tcp_lockstep_subprocess``: the same against ``shsts-rt emulator --mode lockstep`` in its own process.

Used by the timing benchmark (``shsts-rt bench``) through :func:`run_bench`.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import platform
import statistics
import sys
import time
from typing import Any


def _pct(xs: list[float], q: float) -> float:
    s = sorted(xs)
    return s[min(len(s) - 1, int(q * (len(s) - 1) + 0.5))]


def bench_plant(repeats: int) -> dict[str, Any]:
    from ..plant import Plant, load_plant_config

    cfg = load_plant_config()
    times = []
    for r in range(repeats):
        p = Plant(cfg, seed=r)
        u, _ = p.settle(1.0, 0.9)
        t0 = time.perf_counter()
        for k in range(600):
            p.step(u + (0.3 if k % 100 < 50 else 0.0), 0.1 if k % 60 < 30 else -0.1, 1.0)
            p.measured()
        times.append(time.perf_counter() - t0)
    med = statistics.median(times)
    p = Plant(cfg)
    p.settle(1.0, 0.9)
    n = 20_000
    t0 = time.perf_counter()
    for _ in range(n):
        p.step(0.7, 0.0, 0.01)
    sub = time.perf_counter() - t0
    return {
        "plant_600s": {"scenario_wall_s_median": med, "scenario_wall_s_max": max(times), "repeats": repeats,
                       "steps_per_s": 600 / med},
        "plant_realtime_substeps": {"dt_s": 0.01, "steps": n, "steps_per_s": n / sub,
                                    "cpu_share_of_realtime": sub / (n * 0.01)},
    }  # fmt: skip


def bench_core(steps: int) -> dict[str, Any]:
    from ...registers import RegisterMap
    from ..plant import Plant, load_plant_config
    from .plc import PlcCore

    rm = RegisterMap.from_file()
    core = PlcCore(Plant(load_plant_config()), rm, "lockstep")
    t0 = time.perf_counter()
    for k in range(1, steps + 1):
        rm.decode_inputs(core.read_inputs())
        regs = rm.encode_holding({"fuel_cmd": 1.0, "heartbeat": k & 0xFFFF, "command_word": 1})
        core.write_holding(rm.holding_start, regs)
    dt = time.perf_counter() - t0
    return {"steps": steps, "steps_per_s": steps / dt}


async def _tcp_steps(port: int, steps: int, rm: Any) -> dict[str, Any]:
    from pymodbus.client import AsyncModbusTcpClient

    c = AsyncModbusTcpClient("127.0.0.1", port=port, timeout=2.0, retries=0, reconnect_delay=0)
    if not await c.connect():
        raise RuntimeError(f"cannot connect to the emulator on 127.0.0.1:{port}")
    lat = []
    try:
        # warm-up, and align with whatever heartbeat the server has
        for k in range(1, 51):
            await c.read_input_registers(rm.input_start, count=rm.input_count, device_id=rm.unit_id)
            regs = rm.encode_holding({"heartbeat": k, "command_word": 1})
            await c.write_registers(rm.holding_start, regs, device_id=rm.unit_id)
        t0 = time.perf_counter()
        for k in range(51, 51 + steps):
            a = time.perf_counter()
            ir = await c.read_input_registers(rm.input_start, count=rm.input_count, device_id=rm.unit_id)
            regs = rm.encode_holding({"fuel_cmd": 1.0, "heartbeat": k & 0xFFFF, "command_word": 1})
            wr = await c.write_registers(rm.holding_start, regs, device_id=rm.unit_id)
            if ir.isError() or wr.isError():
                raise RuntimeError(f"emulator error reply during the benchmark: {ir!r} {wr!r}")
            lat.append(time.perf_counter() - a)
        total = time.perf_counter() - t0
    finally:
        c.close()
    return {
        "steps": steps,
        "steps_per_s": steps / total,
        "step_ms_p50": 1e3 * _pct(lat, 0.5),
        "step_ms_p99": 1e3 * _pct(lat, 0.99),
        "step_ms_max": 1e3 * max(lat),
    }


async def bench_tcp_same_process(steps: int) -> dict[str, Any]:
    from ...registers import RegisterMap
    from ..plant import Plant, load_plant_config
    from .plc import PlcCore
    from .server import Emulator

    rm = RegisterMap.from_file()
    core = PlcCore(Plant(load_plant_config()), rm, "lockstep")
    async with Emulator(core, port=0) as emu:
        out = await _tcp_steps(emu.port, steps, rm)
    out["plant_t_s"] = core.plant.t
    return out


async def bench_tcp_subprocess(steps: int) -> dict[str, Any]:
    from ...registers import RegisterMap

    rm = RegisterMap.from_file()
    proc = await asyncio.create_subprocess_exec(
        sys.executable, "-m", "shsts_rt", "emulator", "--port", "0", "--mode", "lockstep",
        stdout=asyncio.subprocess.PIPE, stderr=asyncio.subprocess.DEVNULL,
    )  # fmt: skip
    try:
        assert proc.stdout is not None
        line = (await asyncio.wait_for(proc.stdout.readline(), 60)).decode().strip()
        if not line.startswith("listening on "):
            raise RuntimeError(f"emulator subprocess did not start: {line!r}")
        return await _tcp_steps(int(line.rsplit(":", 1)[1]), steps, rm)
    finally:
        if proc.returncode is None:
            proc.terminate()
            await proc.wait()


def run_bench(quick: bool = False, subprocess: bool = True) -> dict[str, Any]:
    """All the figures above as one JSON-able dict."""
    steps = 2000 if quick else 10_000
    out: dict[str, Any] = {
        "python": platform.python_version(),
        "machine": platform.machine(),
        "quick": quick,
    }
    out.update(bench_plant(repeats=5 if quick else 20))
    out["core_lockstep"] = bench_core(steps)
    out["tcp_lockstep_same_process"] = asyncio.run(bench_tcp_same_process(steps))
    if subprocess:
        out["tcp_lockstep_subprocess"] = asyncio.run(bench_tcp_subprocess(steps))
    return out


def main(argv: list[str] | None = None) -> int:
    doc = (__doc__ or "").splitlines()[0]
    ap = argparse.ArgumentParser(prog="python -m shsts_rt.sim.emulator.bench", description=doc)
    ap.add_argument("--quick", action="store_true", help="fewer steps and repetitions")
    ap.add_argument("--no-subprocess", action="store_true", help="skip the separate-process emulator")
    ap.add_argument("--summary", action="store_true", help="print the plant's derived numbers instead")
    ns = ap.parse_args(argv)
    if ns.summary:
        from ..plant import load_plant_config, plant_summary

        print(json.dumps(plant_summary(load_plant_config()), indent=2))
        return 0
    print(json.dumps(run_bench(quick=ns.quick, subprocess=not ns.no_subprocess), indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
