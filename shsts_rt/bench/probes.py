"""Probes: percentiles, memory, the machine, the CPU other processes use, and the timing proxies
around the daemon's port and historian (the code timed is exactly the code the daemon runs)."""

from __future__ import annotations

import contextlib
import math
import os
import platform
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from .plan import BenchError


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
