"""The measured sections (compute, lateness, Modbus cycle, HIL throughput) and the whole run."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import gc
import os
import time
from pathlib import Path
from typing import Any

from ..daemon.logsetup import RecordingLog
from .load import EmulatorProcess, cpu_burners, realtime_policy, run_daemon_child, start_emulator
from .plan import (
    LATENESS_WARMUP,
    OPERATING_POINTS,
    SCHEDULE_EVERY,
    SPEED_SCENARIO,
    BenchError,
    BenchPlan,
    _daemon_config,
)
from .probes import ForeignLoad, _TimedHistorian, _TimedPort, stats_ms


# ================================================================================================ compute
async def measure_compute(plan: BenchPlan, state_dir: Path) -> dict[str, Any]:
    """The daemon tick's computation: ``ControlLoop.tick`` minus port and historian time (module doc)."""
    from ..control import build_controller
    from ..daemon.config import SetpointsFile
    from ..daemon.historian import Historian
    from ..sim.rig import build_rig

    cfg = _daemon_config()
    hist = _TimedHistorian(Historian(state_dir / "compute-historian.sqlite", cfg.historian.synchronous))
    controller = build_controller(cfg.control, name=None)
    f0, a0 = OPERATING_POINTS[0]
    compute: list[float] = []
    compute_cpu: list[float] = []
    historian: list[float] = []
    normal = 0
    total = plan.compute_warmup + plan.compute_ticks
    async with build_rig(
        transport="inprocess",
        cfg=cfg,
        settle=OPERATING_POINTS[0],
        setpoints=SetpointsFile(fuel_lpm=f0, air_kg_s=a0, afr=14.7),
        controller=controller,
        historian=hist,
        wrap_port=_TimedPort,
        log=RecordingLog(),
    ) as rig:
        loop, port, clock = rig.loop, rig.port, rig.clock
        loop.on_tick = None
        for k in range(total):
            if k and k % SCHEDULE_EVERY == 0:
                f, a = OPERATING_POINTS[(k // SCHEDULE_EVERY) % len(OPERATING_POINTS)]
                reply = loop.ops.set_setpoints(f, a, 14.7, source="bench")
                if not reply.ok:
                    raise BenchError(
                        f"the daemon refused the benchmark setpoints {f} L/min, {a} kg/s: {reply.message}"
                    )
            io0, cpu0 = port.io_s, port.io_cpu_s
            t, c = time.perf_counter(), time.thread_time()
            rec = await loop.tick()
            wall, cpu = time.perf_counter() - t, time.thread_time() - c
            clock.advance(cfg.loop.period_s)
            if k >= plan.compute_warmup:
                compute.append(wall - (port.io_s - io0) - hist.last_s)
                compute_cpu.append(cpu - (port.io_cpu_s - cpu0) - hist.last_cpu_s)
                historian.append(hist.last_s)
                normal += rec["state"] == "normal"
    out: dict[str, Any] = stats_ms(compute, "compute")
    coordinated = getattr(getattr(cfg.control, "coordinator", None), "enabled", None)
    out["controller"] = f"{getattr(controller, 'name', '?')} (coordinator {'on' if coordinated else 'off'})"
    out.update(stats_ms(compute_cpu, "compute_cpu"))
    out.update(stats_ms(historian, "historian"))
    out["compute_ticks"] = float(len(compute))
    out["compute_normal_fraction"] = normal / len(compute)
    if normal < 0.99 * len(compute):
        raise BenchError(
            f"only {normal} of {len(compute)} compute ticks ran the controller (state normal): "
            "the figure would not time the control computation"
        )
    return out


async def measure_lateness(
    plan: BenchPlan, burners: int, fifo: bool = False
) -> tuple[list[float], int, int] | None:
    """Lateness of every tick of the real loop on the monotonic clock (seconds), overruns, skipped slots.

    ``fifo``: the loop runs in SCHED_FIFO, switched on only after the burners run (so they never start
    with the inherited policy); None where that policy may not be set."""
    from ..clock import MonotonicClock
    from ..control import build_controller
    from ..daemon.config import SetpointsFile
    from ..sim.rig import build_rig

    cfg = _daemon_config()
    f0, a0 = OPERATING_POINTS[0]
    bound = 30.0 + 3 * plan.lateness_ticks * plan.lateness_period_s
    async with build_rig(
        transport="inprocess",
        cfg=cfg,
        settle=OPERATING_POINTS[0],
        setpoints=SetpointsFile(fuel_lpm=f0, air_kg_s=a0, afr=14.7),
        controller=build_controller(cfg.control, name=None),
        historian=False,
        clock=MonotonicClock(),
        wall_period_s=plan.lateness_period_s,
        log=RecordingLog(),
    ) as rig:
        loop, records = rig.loop, rig.records
        with (
            cpu_burners(burners, bound) if burners else contextlib.nullcontext(),
            realtime_policy() if fifo else contextlib.nullcontext(-1) as prio,
        ):
            if prio == 0:
                return None
            await loop.run(ticks=plan.lateness_ticks + LATENESS_WARMUP)
    # The first ticks are start-up, not the steady state: the in-process plant computes its ZOH matrices
    # (scipy expm, ~20 ms) on its first step, an emulator-side cost that a field PLC does not put on the
    # daemon. Statistics start after LATENESS_WARMUP ticks; overruns/skips are counted from there too.
    w = min(LATENESS_WARMUP, len(records) - 1)
    steady = records[w:]
    overruns = int(records[-1]["overruns"]) - int(records[w - 1]["overruns"]) if w else loop.overruns
    skipped = int(records[-1]["skipped"]) - int(records[w - 1]["skipped"]) if w else loop.skipped
    return [float(r["lateness_s"]) for r in steady], overruns, skipped


async def measure_modbus_cycle(host: str, port: int, cycles: int, warmup: int) -> list[float]:
    """Seconds per read (FC4, whole input block) + write (FC16, whole holding image) with ModbusPort."""
    from ..io.modbus import ModbusPort
    from ..registers import RegisterMap

    cfg = _daemon_config()
    regmap = RegisterMap.from_file(cfg.plc_map_path())
    mp = ModbusPort(regmap, host, port, timeout_s=cfg.plc.timeout_s)
    if not await mp.connect():
        raise BenchError(f"cannot connect to the emulator at {host}:{port}")
    hb = int((await mp.read_holding()).get("heartbeat", 0))
    samples: list[float] = []
    try:
        for i in range(warmup + cycles):
            hb = (hb + 1) & 0xFFFF
            image = {"fuel_cmd": 2.6, "air_cmd": 0.0, "heartbeat": hb, "command_word": 1}
            t = time.perf_counter()
            await mp.read_inputs()
            await mp.write_holding(image)
            dt = time.perf_counter() - t
            if i >= warmup:
                samples.append(dt)
    finally:
        mp.close()
    return samples


# ================================================================================================ HIL
async def measure_hil(ticks: int) -> dict[str, float]:
    """Ticks per second of ``shsts-rt hil run``'s code path, over loopback Modbus and in-process."""
    from ..configutil import ConfigError
    from ..hil import runner
    from ..hil.scenario import load_scenario
    from ..paths import scenario_dir

    path = scenario_dir() / SPEED_SCENARIO
    try:
        base = load_scenario(path)
    except (ConfigError, OSError) as exc:
        raise BenchError(f"the HIL speed scenario {path} cannot be loaded: {exc}") from None
    sc = dataclasses.replace(base, duration_s=float(ticks) * base.period_s, runs=(base.runs[0],), checks=())
    out: dict[str, float] = {}
    for name, inproc in (("modbus", False), ("inprocess", True)):
        res = await runner.arun_scenario(sc, inprocess=inproc)
        r = res.runs[0]
        if r.ticks != ticks or not r.wall_s > 0:
            raise BenchError(f"the HIL run over {name} did {r.ticks} of {ticks} ticks")
        out[f"hil_ticks_per_s_{name}"] = r.ticks / r.wall_s
    out["hil_ticks"] = float(ticks)
    return out


# ================================================================================================ the run
async def _run_async(plan: BenchPlan, work: Path, progress: Any) -> dict[str, Any]:
    res: dict[str, Any] = {}
    # The emulator processes are started only after the in-process sections: their start-up (imports)
    # would otherwise compete with the compute and lateness measurements for the CPU.
    emus: dict[str, EmulatorProcess] = {}
    try:
        progress(f"compute: {plan.compute_ticks} daemon ticks in-process")
        with ForeignLoad() as fl:
            res.update(await measure_compute(plan, work))
        res["other_load_cores_compute"] = fl.cores
        res["steal_ms_compute"] = fl.steal_ms
        gc.collect()

        cores = os.cpu_count() or 1
        # "loaded_all_fifo" measures the remedy for the loaded case: the same loop in SCHED_FIFO (what
        # systemd's CPUSchedulingPolicy=fifo gives), burners at normal priority; skipped where not allowed.
        for label, n, fifo in (
            ("idle", 0, False),
            ("loaded", 1, False),
            ("loaded_all", cores, False),
            ("loaded_all_fifo", cores, True),
        ):
            progress(
                f"lateness {label}: {plan.lateness_ticks} ticks at {plan.lateness_period_s * 1e3:g} ms, "
                f"{n} CPU burner(s){', loop in SCHED_FIFO' if fifo else ''}"
            )
            with ForeignLoad() as fl:
                got = await measure_lateness(plan, n, fifo=fifo)
            if got is None:
                progress(f"lateness {label}: skipped (SCHED_FIFO not permitted)")
                continue
            late, overruns, skipped = got
            res[f"other_load_cores_{label}"] = fl.cores
            res[f"steal_ms_{label}"] = fl.steal_ms
            s = stats_ms(late, "lateness")
            res.update({k.replace("_ms", "_ms_" + label): v for k, v in s.items()})
            res[f"lateness_overruns_{label}"] = float(overruns)
            res[f"lateness_skipped_{label}"] = float(skipped)
        res["lateness_ticks"] = float(plan.lateness_ticks)
        res["lateness_period_ms"] = plan.lateness_period_s * 1e3

        emus.update((m, start_emulator(m, work)) for m in ("realtime", "lockstep"))
        for e in emus.values():
            e.wait_listening()
        rt = emus["realtime"]
        progress(f"modbus cycle: {plan.modbus_cycles} read+write against the realtime emulator process")
        with ForeignLoad() as fl:
            cycles = await measure_modbus_cycle(rt.host, rt.port, plan.modbus_cycles, plan.modbus_warmup)
        res.update(stats_ms(cycles, "modbus_cycle"))
        res["other_load_cores_modbus"] = fl.cores
        res["steal_ms_modbus"] = fl.steal_ms
        res["modbus_cycles"] = float(plan.modbus_cycles)

        progress(f"HIL: {plan.hil_ticks} lockstep ticks over Modbus and in-process")
        with ForeignLoad() as fl:
            res.update(await measure_hil(plan.hil_ticks))
        res["other_load_cores_hil"] = fl.cores
        res["steal_ms_hil"] = fl.steal_ms

        ls = emus["lockstep"]
        progress(
            f"daemon: {plan.daemon_ticks} lockstep ticks in a fresh process against the emulator process"
        )
        with ForeignLoad() as fl:
            child = await asyncio.to_thread(run_daemon_child, ls, plan.daemon_ticks, work)
        res["other_load_cores_daemon"] = fl.cores
        res["steal_ms_daemon"] = fl.steal_ms
        res["rss_mb_start"] = child["rss_mb_start"]
        res["rss_mb_end"] = child["rss_mb_end"]
        res["rss_mb_peak"] = child["rss_mb_peak"]
        res["rss_growth_mb"] = child["rss_growth_mb"]
        res["daemon_ticks"] = float(child["daemon_ticks"])
        res["daemon_ticks_per_s_modbus_separate"] = child["daemon_ticks_per_s_modbus_separate"]
        res["_rss_samples"] = child["rss_samples"]
        res["_daemon_states"] = child["daemon_states"]

        progress("modbus cycle against the lockstep emulator process (each write steps the plant)")
        with ForeignLoad() as fl:
            cycles = await measure_modbus_cycle(ls.host, ls.port, plan.modbus_cycles, plan.modbus_warmup)
        res.update(stats_ms(cycles, "modbus_cycle", "_lockstep"))
        res["other_load_cores_modbus_lockstep"] = fl.cores
        res["steal_ms_modbus_lockstep"] = fl.steal_ms
    finally:
        for e in emus.values():
            e.stop()
    return res
