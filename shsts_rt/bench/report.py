"""The report: the whole run into timing.json and timing.md (the table with the targets), and the
``shsts-rt bench`` command."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from .measures import _run_async
from .plan import EXIT_CONFIG, EXIT_ERROR, EXIT_OK, REQUIRED_KEYS, TARGETS, BenchError, BenchPlan
from .probes import machine_info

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
