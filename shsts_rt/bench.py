"""``shsts-rt bench [--quick] --out DIR``: the timing benchmark (issue 7).

Measures, the same way every time, the figures that tell whether the service is sound on a rig PC, and
writes ``DIR/timing.json`` (flat keys + ``machine``) and ``DIR/timing.md`` (the same as a table, with the
targets of issue 7 and whether each was met):

Sections, and how each is measured:

* **compute**: the daemon's own tick, :meth:`shsts_rt.daemon.loop.ControlLoop.tick` (quality checks, both
  NSMPC channels + the fuzzy-PI coordinator in ``controller.step``, the daemon's limits and AFR guard,
  ``controller.track``, the tick record, alarm bookkeeping), timed with ``perf_counter`` around each call
  *minus* the time spent inside the port (PLC I/O; in lockstep the port's write also steps the plant) and
  inside the historian (SQLite). Both are wrapped in timing proxies, so the code timed is exactly the code
  the daemon runs, not a re-implementation. In-process lockstep plant, with a setpoint schedule (+-10 % on
  both channels every 250 ticks) so the controllers see transients. The same ticks' CPU time
  (``time.thread_time``) is reported too: it tells a slow computation from a preempted one.
* **lateness**: the real :class:`ControlLoop` on :class:`~shsts_rt.clock.MonotonicClock` at a shortened
  wall period (20 ms; the algorithms keep their 1 s ``dt``) against the lockstep PLC program in-process;
  lateness = tick start - its absolute deadline ``t0 + k*T`` (the loop's own ``lateness_s``), after
  ``LATENESS_WARMUP`` start-up ticks. Idle; with one CPU-burning subprocess; with one burner per core; and
  that again with the loop in SCHED_FIFO (the measured remedy; only where the policy may be set). The
  benchmark starts and kills the burners, and each also stops itself after a bound, so a killed benchmark
  cannot leave them running.
* **Modbus cycle**: :class:`shsts_rt.io.modbus.ModbusPort` (the daemon's client code: FC4 read + FC16 write
  of the whole holding image, reply checks, register encoding) against ``shsts-rt emulator`` started as a
  separate process on 127.0.0.1 port 0. Realtime emulator: the field-PLC case (a write only stores);
  the lockstep one also steps the plant on every write (``*_lockstep``).
* **HIL throughput**: ``shsts-rt hil run``'s code path (:func:`shsts_rt.hil.runner.arun_scenario`, the
  Fig. 3 scenario stretched to N ticks, first run only) over loopback Modbus and in-process.
* **daemon memory**: the whole daemon (:func:`shsts_rt.daemon.app.run_daemon`: historian, operator socket,
  notifier) in a fresh Python process on a FakeClock, against a separate ``shsts-rt emulator --mode
  lockstep`` process; VmRSS of that process after its first tick and every 10 % of the run (10,000 ticks).
  Its ticks/s are reported as ``daemon_ticks_per_s_modbus_separate``.
* **other load**: for every section, how many cores processes outside the benchmark kept busy
  (``/proc/stat`` minus this process and its children), because a shared machine cannot be made quiet,
  only described. The emulator processes start only after the in-process sections, so their start-up
  does not compete with compute and lateness.

Decisions (the issue leaves them open):

* compute excludes I/O and the historian, because both are outside the computation and have their own
  rows (Modbus cycle, ``historian_p99_ms``); a tick's total wall time is ``compute + io + historian``.
* lateness is measured at 20 ms, not 1 s, so that 600 ticks take 12 s: the scheduling error of an
  absolute-deadline ``asyncio.sleep`` does not depend on the period length (reliability-and-safety.md §7),
  and at 20 ms the tick's own work (~1-2 ms incl. plant step) is a larger share of the period than at 1 s,
  i.e. the shortened period is the harder case.
* "loaded" is one burner (the issue's wording: *a* CPU-burning process); ``*_loaded_all`` adds one burner
  per core, the worst case for a 2-core rig PC.
* memory growth is judged on the second half of the run (``rss_growth_mb`` = RSS at the end - RSS at 50 %):
  the first few thousand ticks fill the historian's bounded SQLite page cache (with the historian off, RSS
  is flat from tick ~2,000; docs/timing.md), which is a one-off rise, not a leak.

``--quick`` runs every section with small counts (seconds; CI), so the command cannot rot. Its figures are
not the ones to quote: ``docs/timing.md`` quotes a full run.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import gc
import json
import math
import os
import platform
import selectors
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from .daemon.logsetup import RecordingLog

REPO = Path(__file__).resolve().parent.parent
EXIT_OK, EXIT_ERROR, EXIT_CONFIG = 0, 1, 2
CHILD_MARK = "SHSTS-BENCH-RESULT "
SPEED_SCENARIO = "fig3_fuel_step.yaml"

# The paper's coordinated operating point (Fig. 6: fuel 0.068 kg/s = 5.2308 L/min at 780 kg/m3, air 1.0 kg/s)
# and +-10 % on both channels at the same AFR 14.7: the compute run's setpoint schedule.
OPERATING_POINTS: tuple[tuple[float, float], ...] = (
    (5.2308, 1.0),
    (5.7539, 1.1),
    (5.2308, 1.0),
    (4.7077, 0.9),
)
SCHEDULE_EVERY = 250  # ticks between setpoint changes
LATENESS_WARMUP = 5  # start-up ticks left out of the lateness statistics (measure_lateness)

REQUIRED_KEYS = (
    "compute_p50_ms",
    "compute_p99_ms",
    "compute_max_ms",
    "lateness_p50_ms_idle",
    "lateness_p99_ms_idle",
    "lateness_p99_ms_loaded",
    "lateness_max_ms_loaded",
    "modbus_cycle_p50_ms",
    "modbus_cycle_p99_ms",
    "hil_ticks_per_s_modbus",
    "hil_ticks_per_s_inprocess",
    "rss_mb_start",
    "rss_mb_end",
)

# (key, comparison, limit): issue 7 "Must show" on the 2-core machine; rss_growth_mb <= 1 MB is this
# benchmark's reading of "no growth over the run" (the issue gives no number)
TARGETS: tuple[tuple[str, str, float], ...] = (
    ("compute_p99_ms", "<=", 1.0),
    ("lateness_p99_ms_idle", "<=", 5.0),
    ("lateness_p99_ms_loaded", "<=", 10.0),
    ("modbus_cycle_p99_ms", "<=", 2.0),
    ("hil_ticks_per_s_modbus", ">=", 300.0),
    ("rss_mb_end", "<=", 100.0),
    ("rss_growth_mb", "<=", 1.0),
)


class BenchError(Exception):
    """The benchmark could not measure something; the message is one sentence."""


@dataclass(frozen=True)
class BenchPlan:
    """How much of each section to run (``full`` or ``quick``)."""

    compute_ticks: int
    compute_warmup: int
    lateness_ticks: int
    lateness_period_s: float
    modbus_cycles: int
    modbus_warmup: int
    hil_ticks: int
    daemon_ticks: int

    @classmethod
    def full(cls) -> BenchPlan:
        return cls(10_000, 50, 600, 0.020, 5_000, 100, 3_000, 10_000)

    @classmethod
    def quick(cls) -> BenchPlan:
        return cls(300, 20, 40, 0.010, 200, 20, 40, 200)


# ================================================================================================ helpers
def stats_ms(samples_s: Sequence[float], prefix: str, suffix: str = "") -> dict[str, float]:
    """``{prefix_p50_ms, prefix_p99_ms, prefix_max_ms}`` (linear-interpolated percentiles) of seconds."""
    a = np.asarray(samples_s, dtype=float) * 1e3
    if a.size == 0 or not np.all(np.isfinite(a)):
        raise BenchError(f"no usable samples for {prefix}")
    return {
        f"{prefix}_p50_ms{suffix}": float(np.percentile(a, 50)),
        f"{prefix}_p99_ms{suffix}": float(np.percentile(a, 99)),
        f"{prefix}_max_ms{suffix}": float(a.max()),
    }


def rss_mb() -> float:
    """Resident set size of this process, MB (VmRSS; falls back to the peak from getrusage)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def machine_info() -> dict[str, Any]:
    cpu = platform.processor() or "unknown"
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    try:
        usable = len(os.sched_getaffinity(0))
    except (AttributeError, OSError):
        usable = os.cpu_count() or 1
    try:
        load = [round(x, 2) for x in os.getloadavg()]
    except OSError:
        load = []
    return {
        "cores": os.cpu_count() or 1,
        "cores_usable": usable,
        "cpu_model": cpu,
        "python": platform.python_version(),
        "implementation": platform.python_implementation(),
        "kernel": f"{platform.system()} {platform.release()}",
        "arch": platform.machine(),
        "loadavg_at_start": load,
    }


def _cpu_busy_s() -> tuple[float, float]:
    """(non-idle, steal) CPU seconds of the whole machine since boot (all cores; /proc/stat); NaN if unknown.

    Steal is time the hypervisor ran something else while a virtual CPU wanted to run."""
    try:
        f = [int(x) for x in Path("/proc/stat").read_text().split("\n", 1)[0].split()[1:]]
    except (OSError, ValueError):
        return math.nan, math.nan
    tick = os.sysconf("SC_CLK_TCK")
    busy = f[0] + f[1] + f[2] + sum(f[5:8])  # user nice system (idle iowait) irq softirq steal
    return busy / tick, (f[7] if len(f) > 7 else math.nan) / tick


def _children_cpu_s() -> dict[int, float]:
    """CPU seconds (user + system) of every live child process of this one, by pid (/proc)."""
    me, tick = os.getpid(), os.sysconf("SC_CLK_TCK")
    out: dict[int, float] = {}
    with contextlib.suppress(OSError):
        for entry in os.scandir("/proc"):
            if not entry.name.isdigit():
                continue
            try:
                fields = Path(entry.path, "stat").read_text().rsplit(")", 1)[1].split()
            except (OSError, IndexError):
                continue
            if len(fields) > 12 and int(fields[1]) == me:  # fields[0] = state, [1] = ppid, [11:13] = ut, st
                out[int(entry.name)] = (int(fields[11]) + int(fields[12])) / tick
    return out


def _own_cpu_s() -> float:
    t = os.times()
    return time.process_time() + t.children_user + t.children_system  # + children already waited for


class ForeignLoad:
    """How many cores *other* processes kept busy while a section ran.

    (machine non-idle CPU - the CPU of this process and of its children: emulators, burners, the daemon
    child) / wall time. The benchmark cannot make a shared machine quiet; it says how quiet it was."""

    cores = math.nan
    steal_ms = math.nan  # hypervisor steal over the section, summed over the cores

    def __enter__(self) -> ForeignLoad:
        (self._busy, self._steal), self._own = _cpu_busy_s(), _own_cpu_s()
        self._kids = _children_cpu_s()
        self._t = time.perf_counter()
        return self

    def __exit__(self, *exc: object) -> None:
        wall = time.perf_counter() - self._t
        kids = _children_cpu_s()
        live = sum(v - self._kids.get(pid, 0.0) for pid, v in kids.items())
        busy, steal = _cpu_busy_s()
        other = (busy - self._busy) - (_own_cpu_s() - self._own) - live
        self.cores = max(0.0, other / wall) if wall > 0 and math.isfinite(other) else math.nan
        self.steal_ms = (steal - self._steal) * 1e3


def _daemon_config() -> Any:
    from .daemon.config import DEFAULT_CONFIG, DaemonConfig, load_daemon_config

    return load_daemon_config() if DEFAULT_CONFIG.exists() else DaemonConfig()


class _TimedPort:
    """Proxy around a PlcPort that adds the wall time spent in every port call to ``io_s``."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.io_s = 0.0  # wall time
        self.io_cpu_s = 0.0  # CPU time of this thread (the in-process PLC + plant run here)

    @property
    def connected(self) -> bool:
        return bool(self.inner.connected)

    async def _timed(self, coro: Any) -> Any:
        t, c = time.perf_counter(), time.thread_time()
        try:
            return await coro
        finally:
            self.io_s += time.perf_counter() - t
            self.io_cpu_s += time.thread_time() - c

    async def connect(self) -> bool:
        return bool(await self._timed(self.inner.connect()))

    async def read_inputs(self) -> dict[str, float]:
        return await self._timed(self.inner.read_inputs())  # type: ignore[no-any-return]

    async def read_holding(self) -> dict[str, float]:
        return await self._timed(self.inner.read_holding())  # type: ignore[no-any-return]

    async def write_holding(self, values: dict[str, float]) -> None:
        await self._timed(self.inner.write_holding(values))

    def close(self) -> None:
        self.inner.close()


class _TimedHistorian:
    """Proxy around the daemon's Historian that keeps the duration of every ``record`` call."""

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.last_s = 0.0
        self.last_cpu_s = 0.0

    def record(self, row: dict[str, Any]) -> None:
        t, c = time.perf_counter(), time.thread_time()
        try:
            self.inner.record(row)
        finally:
            self.last_s = time.perf_counter() - t
            self.last_cpu_s = time.thread_time() - c

    def close(self) -> None:
        self.inner.close()


def _lockstep_core(cfg: Any, settle: tuple[float, float]) -> tuple[Any, Any]:
    """The emulator's PLC program in lockstep, plant settled at ``settle`` (a running rig)."""
    from .registers import RegisterMap
    from .sim.emulator.plc import PlcCore
    from .sim.plant import Plant, load_plant_config

    regmap = RegisterMap.from_file(cfg.plc_map_path())
    plant = Plant(load_plant_config(), seed=0)
    core = PlcCore(plant, regmap, mode="lockstep", period_s=cfg.loop.period_s)
    fuel_v, air_v = plant.settle(*settle)
    core.preset(fuel_v, air_v)
    core.refresh_inputs()
    return core, regmap


# ================================================================================================ compute
async def measure_compute(plan: BenchPlan, state_dir: Path) -> dict[str, Any]:
    """The daemon tick's computation: ``ControlLoop.tick`` minus port and historian time (module doc)."""
    from .clock import FakeClock
    from .control import build_controller
    from .daemon.config import SetpointsFile
    from .daemon.historian import Historian
    from .daemon.loop import ControlLoop
    from .io.inprocess import InProcessPort

    cfg = _daemon_config()
    core, regmap = _lockstep_core(cfg, OPERATING_POINTS[0])
    port = _TimedPort(InProcessPort(core, regmap))
    hist = _TimedHistorian(Historian(state_dir / "compute-historian.sqlite", cfg.historian.synchronous))
    controller = build_controller(cfg.control, name=None)
    clock = FakeClock(1000.0)
    f0, a0 = OPERATING_POINTS[0]
    loop = ControlLoop(
        cfg,
        port,  # type: ignore[arg-type]
        controller,
        clock,
        hist,  # type: ignore[arg-type]
        setpoints=SetpointsFile(fuel_lpm=f0, air_kg_s=a0, afr=14.7),
        regmap=regmap,
        log=RecordingLog(),
    )
    compute: list[float] = []
    compute_cpu: list[float] = []
    historian: list[float] = []
    normal = 0
    total = plan.compute_warmup + plan.compute_ticks
    try:
        for k in range(total):
            if k and k % SCHEDULE_EVERY == 0:
                f, a = OPERATING_POINTS[(k // SCHEDULE_EVERY) % len(OPERATING_POINTS)]
                reply = loop.set_setpoints(f, a, 14.7, source="bench")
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
    finally:
        hist.close()
        port.close()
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


# ================================================================================================ lateness
_BURNER = (
    "import os, sys, time\n"
    # an ordinary process whatever the benchmark runs at (nice, policy are inherited across fork)
    "try:\n"
    "    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))\n"
    "    os.setpriority(os.PRIO_PROCESS, 0, 0)\n"
    "except (AttributeError, OSError):\n"
    "    pass\n"
    "end = time.monotonic() + float(sys.argv[1])\n"
    "print('burning', flush=True)\n"
    "x = 0\n"
    "while time.monotonic() < end:\n"
    "    for _ in range(10000):\n"
    "        x += 1\n"
)


@contextlib.contextmanager
def cpu_burners(n: int, max_s: float) -> Iterator[list[subprocess.Popen[str]]]:
    """``n`` busy-looping Python processes, each bounded to ``max_s`` by itself; killed on exit."""
    procs: list[subprocess.Popen[str]] = []
    try:
        for _ in range(n):
            procs.append(
                subprocess.Popen(
                    [sys.executable, "-c", _BURNER, str(max_s)],
                    stdout=subprocess.PIPE,
                    stderr=subprocess.DEVNULL,
                    text=True,
                )
            )
        for p in procs:  # wait (bounded) until each is really in its loop
            _read_line(p, timeout_s=10.0, what="CPU burner")
        yield procs
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        for p in procs:
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(timeout=5.0)
            if p.stdout is not None:
                p.stdout.close()


@contextlib.contextmanager
def realtime_policy(priority: int = 10) -> Iterator[int]:
    """This process in SCHED_FIFO at ``priority`` for the block (yields the priority), then back to
    SCHED_OTHER; yields 0 (and changes nothing) where that is not permitted (no CAP_SYS_NICE, not Linux)."""
    try:
        before = os.sched_getscheduler(0)
        old = os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError):
        yield 0
        return
    try:
        yield priority
    finally:
        os.sched_setscheduler(0, before, old)


async def measure_lateness(
    plan: BenchPlan, burners: int, fifo: bool = False
) -> tuple[list[float], int, int] | None:
    """Lateness of every tick of the real loop on the monotonic clock (seconds), overruns, skipped slots.

    ``fifo``: the loop runs in SCHED_FIFO, switched on only after the burners run (so they never start
    with the inherited policy); None where that policy may not be set."""
    from .clock import MonotonicClock
    from .control import build_controller
    from .daemon.config import SetpointsFile
    from .daemon.loop import ControlLoop
    from .io.inprocess import InProcessPort

    cfg = _daemon_config()
    core, regmap = _lockstep_core(cfg, OPERATING_POINTS[0])
    f0, a0 = OPERATING_POINTS[0]
    records: list[dict[str, Any]] = []
    loop = ControlLoop(
        cfg,
        InProcessPort(core, regmap),
        build_controller(cfg.control, name=None),
        MonotonicClock(),
        None,
        records.append,
        setpoints=SetpointsFile(fuel_lpm=f0, air_kg_s=a0, afr=14.7),
        regmap=regmap,
        wall_period_s=plan.lateness_period_s,
        log=RecordingLog(),
    )
    bound = 30.0 + 3 * plan.lateness_ticks * plan.lateness_period_s
    with (
        cpu_burners(burners, bound) if burners else contextlib.nullcontext(),
        realtime_policy() if fifo else contextlib.nullcontext(-1) as prio,
    ):
        if prio == 0:
            return None
        await loop.run(ticks=plan.lateness_ticks + LATENESS_WARMUP)
    loop.port.close()
    # The first ticks are start-up, not the steady state: the in-process plant computes its ZOH matrices
    # (scipy expm, ~20 ms) on its first step, an emulator-side cost that a field PLC does not put on the
    # daemon. Statistics start after LATENESS_WARMUP ticks; overruns/skips are counted from there too.
    w = min(LATENESS_WARMUP, len(records) - 1)
    steady = records[w:]
    overruns = int(records[-1]["overruns"]) - int(records[w - 1]["overruns"]) if w else loop.overruns
    skipped = int(records[-1]["skipped"]) - int(records[w - 1]["skipped"]) if w else loop.skipped
    return [float(r["lateness_s"]) for r in steady], overruns, skipped


# ================================================================================================ emulator
def _read_line(proc: subprocess.Popen[str], timeout_s: float, what: str) -> str:
    """The next stdout line of a child, waiting at most ``timeout_s`` (start-up of a subprocess)."""
    assert proc.stdout is not None
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    try:
        if not sel.select(timeout_s):
            raise BenchError(f"{what} (pid {proc.pid}) printed nothing within {timeout_s:g} s")
        line = proc.stdout.readline()
    finally:
        sel.close()
    if not line:
        raise BenchError(f"{what} (pid {proc.pid}) exited with code {proc.wait()} before it started")
    return line.strip()


@dataclass
class EmulatorProcess:
    proc: subprocess.Popen[str]
    mode: str
    stderr_path: Path
    host: str = ""
    port: int = 0

    def wait_listening(self, timeout_s: float = 30.0) -> None:
        """Parse ``listening on HOST:PORT`` (interfaces.md §3) from the child's stdout."""
        line = _read_line(self.proc, timeout_s, f"shsts-rt emulator --mode {self.mode}")
        head, _, hp = line.rpartition(" ")
        host, _, port = hp.rpartition(":")
        if head != "listening on" or not port.isdigit():
            raise BenchError(f"shsts-rt emulator printed {line!r} instead of 'listening on HOST:PORT'")
        self.host, self.port = host, int(port)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5.0)
        if self.proc.stdout is not None:
            self.proc.stdout.close()


def start_emulator(mode: str, work: Path) -> EmulatorProcess:
    """``shsts-rt emulator --host 127.0.0.1 --port 0 --mode MODE`` as a separate process (not waited on)."""
    err = work / f"emulator-{mode}.stderr"
    with err.open("w") as fh:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "shsts_rt",
                "emulator",
                "--host",
                "127.0.0.1",
                "--port",
                "0",
                "--mode",
                mode,
            ],
            stdout=subprocess.PIPE,
            stderr=fh,
            text=True,
            cwd=str(REPO),
        )
    return EmulatorProcess(proc, mode, err)


async def measure_modbus_cycle(host: str, port: int, cycles: int, warmup: int) -> list[float]:
    """Seconds per read (FC4, whole input block) + write (FC16, whole holding image) with ModbusPort."""
    from .io.modbus import ModbusPort
    from .registers import RegisterMap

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
    from .configutil import ConfigError
    from .hil import runner
    from .hil.scenario import load_scenario
    from .paths import scenario_dir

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


# ============================================================================================ daemon child
class _SamplingPort(_TimedPort):
    """The daemon's port in the memory child: samples RSS after the first write and every ``every`` writes."""

    def __init__(self, inner: Any, ticks: int, every: int, loop_ref: list[Any]) -> None:
        super().__init__(inner)
        self.ticks = ticks
        self.every = every
        self.writes = 0
        self.samples: list[tuple[int, float]] = []
        self.t_first = 0.0
        self.t_last = 0.0
        self.states: dict[str, int] = {}
        self._loop_ref = loop_ref

    async def write_holding(self, values: dict[str, float]) -> None:
        await super().write_holding(values)
        self.writes += 1
        if self.writes <= self.ticks and self._loop_ref:
            st = self._loop_ref[0].state
            self.states[st] = self.states.get(st, 0) + 1
        if self.writes == 1:
            self.t_first = time.perf_counter()
            self.samples.append((1, rss_mb()))
        elif self.writes % self.every == 0 or self.writes == self.ticks:
            if self.writes <= self.ticks:
                self.samples.append((self.writes, rss_mb()))
            if self.writes == self.ticks:
                self.t_last = time.perf_counter()


async def _daemon_child(host: str, port: int, ticks: int, state_dir: Path) -> dict[str, Any]:
    from .clock import FakeClock
    from .daemon import logsetup
    from .daemon.app import run_daemon
    from .daemon.config import SETPOINTS_NAME, SetpointsFile
    from .daemon.operator import SetpointStore
    from .io.modbus import ModbusPort
    from .registers import RegisterMap

    logsetup.configure("auto", "error")  # the state transitions of a cold start are not benchmark output
    cfg = dataclasses.replace(_daemon_config(), state_dir=str(state_dir))
    f0, a0 = OPERATING_POINTS[0]
    SetpointStore(state_dir / SETPOINTS_NAME).save(SetpointsFile(fuel_lpm=f0, air_kg_s=a0, afr=14.7))
    regmap = RegisterMap.from_file(cfg.plc_map_path())
    loops: list[Any] = []
    sp = _SamplingPort(
        ModbusPort(regmap, host, port, timeout_s=cfg.plc.timeout_s), ticks, max(1, ticks // 10), loops
    )
    rss_before = rss_mb()
    rc = await run_daemon(
        cfg,
        state_dir=state_dir,
        plc=(host, port),
        ticks=ticks,
        quiet=True,
        clock=FakeClock(1000.0),
        port=sp,  # type: ignore[arg-type]
        loop_out=loops,
    )
    if rc != 0 or sp.writes < ticks:
        raise BenchError(f"the daemon exited with code {rc} after {sp.writes} of {ticks} writes")
    rss = [v for _, v in sp.samples]
    half = next(v for k, v in sp.samples if k >= ticks // 2)
    return {
        "rss_mb_before_start": rss_before,
        "rss_mb_start": rss[0],
        "rss_mb_end": rss[-1],
        "rss_mb_peak": max(rss),
        "rss_growth_mb": rss[-1] - half,
        "rss_samples": sp.samples,
        "daemon_ticks": ticks,
        "daemon_ticks_per_s_modbus_separate": (ticks - 1) / (sp.t_last - sp.t_first),
        "daemon_states": sp.states,
    }


def _child_main(argv: Sequence[str]) -> int:
    """``python -m shsts_rt.bench --daemon-child HOST PORT TICKS STATE_DIR`` (used by the benchmark only)."""
    host, port, ticks, state_dir = argv[0], int(argv[1]), int(argv[2]), Path(argv[3])
    try:
        res = asyncio.run(_daemon_child(host, port, ticks, state_dir))
    except BenchError as exc:
        print(f"daemon child: {exc}", file=sys.stderr)
        return EXIT_ERROR
    print(CHILD_MARK + json.dumps(res), flush=True)
    return EXIT_OK


def run_daemon_child(emu: EmulatorProcess, ticks: int, work: Path) -> dict[str, Any]:
    state = Path(tempfile.mkdtemp(prefix="d", dir=work))  # short: the operator socket lives here
    err = work / "daemon-child.stderr"
    with err.open("w") as fh:
        try:
            proc = subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "shsts_rt.bench",
                    "--daemon-child",
                    emu.host,
                    str(emu.port),
                    str(ticks),
                    str(state),
                ],
                stdout=subprocess.PIPE,
                stderr=fh,
                text=True,
                cwd=str(REPO),
                timeout=600,
                check=False,
            )
        except subprocess.TimeoutExpired:
            raise BenchError(f"the daemon memory run did not finish {ticks} ticks within 600 s") from None
    for line in proc.stdout.splitlines():
        if line.startswith(CHILD_MARK):
            return json.loads(line[len(CHILD_MARK) :])  # type: ignore[no-any-return]
    tail = (err.read_text(errors="replace").strip().splitlines() or ["no output"])[-1]
    raise BenchError(f"the daemon memory run exited with code {proc.returncode}: {tail}")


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


def run_bench(out_dir: str | Path, *, quick: bool = False, progress: Any = None) -> dict[str, Any]:
    """Run every section, write ``timing.json`` and ``timing.md`` into ``out_dir``; return the document."""
    out = Path(out_dir)
    if out.exists() and not out.is_dir():
        raise BenchError(f"--out {out} exists and is not a directory")
    out.mkdir(parents=True, exist_ok=True)
    plan = BenchPlan.quick() if quick else BenchPlan.full()
    say = progress or (lambda _msg: None)
    machine = machine_info()
    t0 = time.perf_counter()
    with tempfile.TemporaryDirectory(prefix="shsts-bench-") as tmp:
        res = asyncio.run(_run_async(plan, Path(tmp), say))
    rss_samples = res.pop("_rss_samples")
    states = res.pop("_daemon_states")
    # strict JSON: a figure that could not be taken (e.g. no /proc/stat) is null, never NaN
    doc: dict[str, Any] = {
        k: ((round(v, 4) if math.isfinite(v) else None) if isinstance(v, float) else v)
        for k, v in res.items()
    }
    doc["quick"] = quick
    doc["bench_wall_s"] = round(time.perf_counter() - t0, 2)
    with contextlib.suppress(OSError):
        machine["loadavg_at_end"] = [round(x, 2) for x in os.getloadavg()]
    doc["machine"] = machine
    missing = [k for k in REQUIRED_KEYS if not (isinstance(doc.get(k), float) and math.isfinite(doc[k]))]
    if missing:
        raise BenchError(f"no finite value for {', '.join(missing)}")
    (out / "timing.json").write_text(json.dumps(doc, indent=2) + "\n", encoding="utf-8")
    (out / "timing.md").write_text(timing_markdown(doc, rss_samples, states), encoding="utf-8")
    return doc


# ================================================================================================ report
_ROWS: tuple[tuple[str, str], ...] = (
    ("compute_p50_ms", "controller computation per tick, median (ms)"),
    ("compute_p99_ms", "controller computation per tick, p99 (ms)"),
    ("compute_max_ms", "controller computation per tick, max (ms)"),
    ("compute_cpu_p99_ms", "CPU time of that computation, p99 (ms; preemption excluded)"),
    ("compute_cpu_max_ms", "CPU time of that computation, max (ms)"),
    ("historian_p99_ms", "historian row (SQLite) per tick, p99 (ms)"),
    ("historian_max_ms", "historian row (SQLite) per tick, max (ms)"),
    ("lateness_p50_ms_idle", "tick lateness, idle, median (ms)"),
    ("lateness_p99_ms_idle", "tick lateness, idle, p99 (ms)"),
    ("lateness_max_ms_idle", "tick lateness, idle, max (ms)"),
    ("lateness_p50_ms_loaded", "tick lateness, 1 CPU burner, median (ms)"),
    ("lateness_p99_ms_loaded", "tick lateness, 1 CPU burner, p99 (ms)"),
    ("lateness_max_ms_loaded", "tick lateness, 1 CPU burner, max (ms)"),
    ("lateness_p99_ms_loaded_all", "tick lateness, 1 burner per core, p99 (ms)"),
    ("lateness_max_ms_loaded_all", "tick lateness, 1 burner per core, max (ms)"),
    ("lateness_p99_ms_loaded_all_fifo", "tick lateness, 1 burner per core, loop in SCHED_FIFO, p99 (ms)"),
    ("lateness_max_ms_loaded_all_fifo", "tick lateness, 1 burner per core, loop in SCHED_FIFO, max (ms)"),
    ("modbus_cycle_p50_ms", "Modbus read+write, realtime emulator process, median (ms)"),
    ("modbus_cycle_p99_ms", "Modbus read+write, realtime emulator process, p99 (ms)"),
    ("modbus_cycle_p99_ms_lockstep", "Modbus read+write, lockstep emulator process (plant step), p99 (ms)"),
    ("hil_ticks_per_s_modbus", "lockstep HIL (`hil run`), loopback Modbus (ticks/s)"),
    ("hil_ticks_per_s_inprocess", "lockstep HIL (`hil run --inprocess`) (ticks/s)"),
    ("daemon_ticks_per_s_modbus_separate", "whole daemon, lockstep, emulator in its own process (ticks/s)"),
    ("rss_mb_start", "daemon resident memory after its first tick (MB)"),
    ("rss_mb_end", "daemon resident memory at the end of the run (MB)"),
    ("rss_growth_mb", "daemon memory growth over the second half of the run (MB)"),
)


def _section_of(key: str) -> str:
    """Which section (and so which ``other_load_cores_*``) a key was measured in."""
    if key.startswith(("compute", "historian")):
        return "compute"
    if key.startswith("lateness"):
        return next(c for c in ("loaded_all_fifo", "loaded_all", "loaded", "idle") if key.endswith(c))
    if key.startswith("modbus_cycle"):
        return "modbus_lockstep" if key.endswith("_lockstep") else "modbus"
    if key.startswith("hil"):
        return "hil"
    return "daemon"


def _fmt(v: Any) -> str:
    if isinstance(v, float):
        return f"{v:.3f}" if abs(v) < 100 else f"{v:.0f}"
    return str(v)


def timing_markdown(
    doc: dict[str, Any], rss_samples: Sequence[Sequence[float]] = (), states: dict[str, int] | None = None
) -> str:
    m = doc["machine"]
    targets = {k: (op, lim) for k, op, lim in TARGETS}
    lines = [
        f"# shsts-rt timing benchmark{' (--quick: smoke run, do not quote)' if doc.get('quick') else ''}",
        "",
        f"Machine: {m['cores']} cores ({m['cores_usable']} usable), {m['cpu_model']}, "
        f"{m['kernel']} {m['arch']}, "
        f"{m['implementation']} {m['python']}; load average at start {m['loadavg_at_start']}, at the end "
        f"{m.get('loadavg_at_end', '?')}.",
        "",
        f"Controller: {doc.get('controller', '?')} (the daemon's default configuration). "
        f"Counts: compute {int(doc['compute_ticks'])} ticks; lateness {int(doc['lateness_ticks'])} ticks per "
        f"condition at a {doc['lateness_period_ms']:g} ms wall period; "
        f"Modbus {int(doc['modbus_cycles'])} cycles; "
        f"HIL {int(doc['hil_ticks'])} ticks per transport; daemon {int(doc['daemon_ticks'])} ticks. "
        f"Whole benchmark {doc['bench_wall_s']:g} s.",
        "",
        "| metric | key | value | target | met | other load (cores) |",
        "|---|---|---:|---|---|---:|",
    ]
    for key, label in _ROWS:
        if key not in doc:
            continue
        v = doc[key]
        target, met = "", ""
        if key in targets:
            op, lim = targets[key]
            target = f"{op} {lim:g}"
            ok = v <= lim if op == "<=" else v >= lim
            met = "yes" if ok else "**no**"
        load = doc.get(f"other_load_cores_{_section_of(key)}")
        load_s = f"{load:.2f}" if isinstance(load, float) and math.isfinite(load) else ""
        lines.append(f"| {label} | `{key}` | {_fmt(v)} | {target} | {met} | {load_s} |")
    lines += [
        "",
        "Other load: cores kept busy by processes outside the benchmark while that section ran "
        "(/proc/stat minus the benchmark's own processes).",
        "",
        "Hypervisor steal per section (ms, all cores): "
        + ", ".join(
            f"{k[len('steal_ms_') :]} {doc[k]:.0f}"
            for k in sorted(doc)
            if k.startswith("steal_ms_") and isinstance(doc[k], float)
        )
        + ".",
        "",
        "Lateness overruns / skipped slots, as the loop counts them: "
        + ", ".join(
            f"{c} {int(doc[f'lateness_overruns_{c}'])}/{int(doc[f'lateness_skipped_{c}'])}"
            for c in ("idle", "loaded", "loaded_all", "loaded_all_fifo")
            if f"lateness_overruns_{c}" in doc
        )
        + ".",
    ]
    if rss_samples:
        lines.append(
            "Daemon RSS (tick: MB): " + ", ".join(f"{int(k)}: {v:.1f}" for k, v in rss_samples) + "."
        )
    if states:
        lines.append(
            "Daemon states over its ticks: " + ", ".join(f"{k} {v}" for k, v in sorted(states.items())) + "."
        )
    lines.append("")
    return "\n".join(lines)


def bench_cli(ns: argparse.Namespace) -> int:
    """``shsts-rt bench [--quick] --out DIR``."""

    def say(msg: str) -> None:
        print(f"bench: {msg}", file=sys.stderr, flush=True)

    try:
        doc = run_bench(ns.out, quick=bool(ns.quick), progress=say)
    except BenchError as exc:
        print(f"shsts-rt bench: {exc}", file=sys.stderr)
        return EXIT_CONFIG if "--out" in str(exc) else EXIT_ERROR
    except OSError as exc:
        print(f"shsts-rt bench: cannot write into {ns.out}: {exc.strerror or exc}", file=sys.stderr)
        return EXIT_CONFIG
    out = Path(ns.out)
    print(f"wrote {out / 'timing.json'} and {out / 'timing.md'}")
    for key in (
        "compute_p99_ms",
        "lateness_p99_ms_idle",
        "lateness_p99_ms_loaded",
        "modbus_cycle_p99_ms",
        "hil_ticks_per_s_modbus",
        "rss_mb_end",
    ):
        print(f"  {key} = {_fmt(doc[key])}")
    checked = [(k, op, lim, doc[k]) for k, op, lim in TARGETS if isinstance(doc.get(k), int | float)]
    missed = [f"{k} {_fmt(v)} (target {op} {lim:g})" for k, op, lim, v in checked if not _meets(v, op, lim)]
    print(
        f"bench: {'PASS' if not missed else 'FAIL'} ({len(checked) - len(missed)}/{len(checked)} targets met"
        + (f"; missed: {', '.join(missed)}" if missed else "")
        + ")"
    )
    return EXIT_OK


def _meets(v: float, op: str, lim: float) -> bool:
    return v <= lim if op == "<=" else v >= lim


if __name__ == "__main__":
    if len(sys.argv) == 6 and sys.argv[1] == "--daemon-child":
        raise SystemExit(_child_main(sys.argv[2:]))
    print("usage: shsts-rt bench [--quick] --out DIR", file=sys.stderr)
    raise SystemExit(EXIT_CONFIG)
