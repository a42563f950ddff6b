"""``shsts-rt hil bench --out DIR``: every scenario with every controller, over loopback Modbus.

Writes ``DIR/bench.json`` (a list of the ``metrics.json`` objects, one per scenario × controller),
``DIR/bench_meta.json`` (machine, total wall time, the speed measurement), ``DIR/bench.md`` (the same
as tables, generated: no figure is typed by hand) and, per
scenario × controller, ``DIR/<scenario>/<controller>/`` with that run's metrics.json, trend.csv and
plot, and ``DIR/<scenario>/compare.png`` overlaying the controllers (the first run of each).

The tables say where a baseline beats NSMPC: for each scenario the key figures of every controller are
listed beside NSMPC's, and a final section lists every (scenario, figure) where a baseline is better.

Speed: every run's wall time and ticks per second are in bench.json; a dedicated 300 s run of the Fig. 3
scenario over loopback Modbus (and the same in-process) measures the issue's "300 s in under 2 s"
target on this machine. Wall-clock figures are measurements, never asserted by a test.

Exit code: 0 when the bench completed and NSMPC passed every scenario, 1 otherwise (baselines failing
checks is information, not an error), 2 on a bad scenario folder or file.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import sys
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from ..configutil import ConfigError
from . import outputs, plots, runner
from .scenario import Scenario, load_scenario, scenario_paths

#: Figures shown per scenario in bench.md: (section, key, label, better) with better "low" | "high".
CHANNEL_FIGURES = (
    ("iae", "IAE", "low"),
    ("iae_over_bound", "IAE/bound", "low"),
    ("overshoot_pct", "overshoot %", "low"),
    ("settling_time_s", "settle s", "low"),
    ("steady_state_error", "sse", "abs"),
    ("steady_state_band", "band", "low"),
    ("disturbance_peak_dev", "dist. peak", "low"),
    ("disturbance_recovery_s", "recover s", "low"),
    ("tv_input", "TV V", "low"),
)
COORD_FIGURES = (
    ("ratio_error_peak_pct", "AFR err peak %", "low"),
    ("ratio_error_iae", "AFR err IAE s", "low"),
    ("rich_time_s", "rich s", "low"),
    ("follow_gain_fuel", "fuel follows", "high"),
    ("follow_gain_air", "air follows", "high"),
)
SPEED_SCENARIO = "fig3_fuel_step"
SPEED_DURATION_S = 300.0


def controller_names() -> tuple[str, ...]:
    from ..control.config import CONTROLLER_NAMES

    return tuple(CONTROLLER_NAMES)


def channels_of(sc: Scenario) -> tuple[str, ...]:
    return tuple(sc.plot.channels) if sc.plot.layout == "flows" else ("fuel", "air")


def run_bench(
    scenarios: Sequence[Scenario],
    controllers: Sequence[str],
    out_dir: str | Path,
    *,
    plots_on: bool = True,
    speed: bool = True,
    log: Any = None,
) -> dict[str, Any]:
    """Run everything, write every file; returns ``{"results": [...metrics...], "speed": {...}}``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    say = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    draw = plots_on and plots.available()
    if plots_on and not draw:
        say(plots.notice())
    results: list[dict[str, Any]] = []
    t_all = time.perf_counter()
    for sc in scenarios:
        per_controller: dict[str, runner.ScenarioResult] = {}
        for name in controllers:
            res = runner.run_scenario(sc, name)
            per_controller[name] = res
            runner.write_outputs(res, out / sc.name / name, plots_on=draw)
            m = res.metrics()
            results.append(m)
            failed = [c["name"] for c in res.checks if not c["passed"]]
            say(
                f"{sc.name:<32} {name:<13} {'passed' if res.passed else 'FAILED'}"
                + (f" ({'; '.join(failed)})" if failed else "")
                + f"  {res.ticks} ticks {res.wall_s:.2f} s"
            )
        if draw:
            traces = {n: r.runs[0].rows for n, r in per_controller.items()}
            first = sc.runs[0]
            plots.plot_scenario(
                sc,
                traces,
                out / sc.name / "compare.png",
                runs=[first],
                labels={n: f"{n} ({'PASS' if r.passed else 'FAIL'})" for n, r in per_controller.items()},
                trusted={n for n, r in per_controller.items() if r.passed} or None,
                title_suffix=f' | all controllers, run "{first.legend}"',
            )
    speed_info = measure_speed(scenarios) if speed else None
    doc = {
        "generated_by": "shsts-rt hil bench",
        "python": platform.python_version(),
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs",
        "total_wall_s": time.perf_counter() - t_all,
        "results": results,
        "speed": speed_info,
    }
    outputs.write_json(out / "bench.json", results)  # interfaces.md §4: a list of metrics objects
    outputs.write_json(out / "bench_meta.json", {k: v for k, v in doc.items() if k != "results"})
    (out / "bench.md").write_text(bench_markdown(doc, scenarios, controllers), encoding="utf-8")
    return doc


def measure_speed(scenarios: Sequence[Scenario]) -> dict[str, Any] | None:
    """A 300 s run of the Fig. 3 scenario (first run only), over loopback Modbus and in-process."""
    base = next((s for s in scenarios if s.name == SPEED_SCENARIO), scenarios[0] if scenarios else None)
    if base is None:
        return None
    sc = dataclasses.replace(base, duration_s=SPEED_DURATION_S, runs=(base.runs[0],), checks=())
    out: dict[str, Any] = {"scenario": base.name, "duration_s": SPEED_DURATION_S, "controller": sc.controller}
    for transport, inproc in (("modbus", False), ("inprocess", True)):
        res = runner.run_scenario(sc, inprocess=inproc)
        r = res.runs[0]
        out[transport] = {"ticks": r.ticks, "wall_s": r.wall_s, "ticks_per_s": r.ticks / r.wall_s}
    return out


def _fmt(v: Any) -> str:
    if v is None:
        return "–"
    if isinstance(v, bool):
        return "yes" if v else "no"
    v = float(v)
    if v == 0:
        return "0"
    if abs(v) >= 100:
        return f"{v:.0f}"
    if abs(v) >= 1:
        return f"{v:.2f}"
    return f"{v:.3g}"


#: Smallest difference that counts as "better" (absolute, in the figure's unit; fuel / air where the
#: unit differs) and the relative share of the larger value: below these a difference is rounding or
#: noise, not a result (a 3e-8 L/min steady-state error does not beat a 2e-5 one in any sense).
RESOLUTION: dict[str, tuple[float, float, float]] = {  # key: (abs fuel, abs air, relative)
    "iae": (0.01, 0.001, 0.02),
    "iae_over_bound": (0.01, 0.01, 0.02),
    "overshoot_pct": (0.1, 0.1, 0.0),
    "settling_time_s": (0.5, 0.5, 0.0),
    "steady_state_error": (0.001, 0.0001, 0.0),
    "steady_state_band": (0.001, 0.0001, 0.0),
    "disturbance_peak_dev": (0.001, 0.0001, 0.02),
    "disturbance_recovery_s": (0.5, 0.5, 0.0),
    "tv_input": (0.01, 0.01, 0.05),
    "ratio_error_peak_pct": (0.1, 0.1, 0.02),
    "ratio_error_iae": (0.5, 0.5, 0.02),
    "rich_time_s": (0.5, 0.5, 0.0),
    "follow_gain_fuel": (0.05, 0.05, 0.0),
    "follow_gain_air": (0.05, 0.05, 0.0),
}


def _better(a: float | None, b: float | None, kind: str, key: str = "", channel: str = "fuel") -> bool:
    """Is a better than b by more than the figure's resolution (RESOLUTION)?"""
    if a is None or b is None:
        return False
    if kind == "abs":
        a, b = abs(a), abs(b)
        kind = "low"
    res_f, res_a, rel = RESOLUTION.get(key, (0.0, 0.0, 1e-3))
    tol = max(res_a if channel == "air" else res_f, rel * max(abs(a), abs(b)), 1e-12)
    return a < b - tol if kind == "low" else a > b + tol


def objective_keys(sc: Scenario) -> set[tuple[str, str]]:
    """The figures a scenario is about: what its checks name, plus IAE, IAE/bound and input TV of the
    channels it plots (flows layout) or the AFR error peak and integral (coordination layout). Only
    these count when the tables say a baseline beats NSMPC: in a coordination figure NSMPC moves the
    fuel on purpose, so a PI's smaller fuel IAE there is no win."""
    keys = {tuple(c.metric.split(".", 1)) for c in sc.checks}
    if sc.plot.layout == "flows":
        for ch in sc.plot.channels:
            keys |= {(ch, "iae"), (ch, "iae_over_bound"), (ch, "tv_input")}
    else:
        keys |= {("coordination", "ratio_error_peak_pct"), ("coordination", "ratio_error_iae")}
    return keys  # type: ignore[return-value]


def _disturbed_channel(sc: Scenario) -> str | None:
    dist = sc.disturbances if sc.runs[0].disturbances is None else sc.runs[0].disturbances
    return min(dist, key=lambda d: d.t_s).channel if dist else None


def bench_markdown(doc: dict[str, Any], scenarios: Sequence[Scenario], controllers: Sequence[str]) -> str:
    results = doc["results"]
    by = {(m["scenario"], m["controller"]): m for m in results}
    lines = [
        "# HIL benchmark: every paper scenario with every controller",
        "",
        f"Generated by `shsts-rt hil bench` (Python {doc['python']}, {doc['machine']}); every figure below "
        "is computed by the benchmark itself, over loopback Modbus/TCP against the lockstep emulator. "
        "Errors use the flowmeter readings; AFR figures use the actual flows entering the combustor. "
        "A check names its run when the scenario has several (with/without predictor, a1 ±20 %, ±0.1 V, "
        "with/without coordinator); the figures in the tables are those of each scenario's first run.",
        "",
        "## Pass/fail (checks passed / checks)",
        "",
        "| scenario | " + " | ".join(controllers) + " |",
        "|---|" + "---|" * len(controllers),
    ]
    for sc in scenarios:
        cells = []
        for c in controllers:
            m = by.get((sc.name, c))
            if m is None:
                cells.append("–")
                continue
            n_ok = sum(1 for ch in m["checks"] if ch["passed"])
            cells.append(f"{'**pass**' if m['passed'] else 'fail'} {n_ok}/{len(m['checks'])}")
        lines.append(f"| {sc.name} ({sc.figure}) | " + " | ".join(cells) + " |")
    wins: list[str] = []
    for sc in scenarios:
        lines += [
            "",
            f"## {sc.figure}: {sc.title}",
            "",
            f"`hil/scenarios/{sc.name}.yaml`, first run: {sc.runs[0].legend}.",
            "",
        ]
        cols: list[tuple[str, str, str, str]] = []
        for ch in channels_of(sc):
            for key, label, kind in CHANNEL_FIGURES:
                if any(_get(by.get((sc.name, c)), ch, key) is not None for c in controllers):
                    cols.append((ch, key, f"{ch} {label}", kind))
        if sc.metrics.coordination:
            disturbed = _disturbed_channel(sc)
            for key, label, kind in COORD_FIGURES:
                # only the follower's gain means something: the flow that was not disturbed
                if key.startswith("follow_gain_") and (disturbed is None or key.endswith(disturbed)):
                    continue
                if any(_get(by.get((sc.name, c)), "coordination", key) is not None for c in controllers):
                    cols.append(("coordination", key, label, kind))
        objective = objective_keys(sc)
        lines.append("| controller | checks | " + " | ".join(c[2] for c in cols) + " |")
        lines.append("|---|---|" + "---|" * len(cols))
        ref = by.get((sc.name, "nsmpc"))
        for c in controllers:
            m = by.get((sc.name, c))
            if m is None:
                continue
            n_ok = sum(1 for x in m["checks"] if x["passed"])
            cells = []
            for sec, key, label, kind in cols:
                v = _get(m, sec, key)
                cell = _fmt(v)
                counts = (sec, key) in objective
                if (
                    sec != "coordination"
                    and _get(m, sec, "iae_bound") is not None
                    and _get(m, sec, "settling_time_s") is None
                ):
                    counts = False  # it never reached the step's setpoint: no figure of it is a win
                if (
                    counts
                    and c != "nsmpc"
                    and ref is not None
                    and _better(v, _get(ref, sec, key), kind, key, sec)
                ):
                    cell = f"**{cell}**"
                    wins.append(f"{sc.name}: {label} — {c} {_fmt(v)} vs nsmpc {_fmt(_get(ref, sec, key))}")
                cells.append(cell)
            lines.append(f"| {c} | {n_ok}/{len(m['checks'])} | " + " | ".join(cells) + " |")
        if len(sc.runs) > 1 and ref is not None:
            lines += ["", "Every run with nsmpc (reference runs with their own controller):", ""]
            lines.append("| run | controller | " + " | ".join(c[2] for c in cols) + " |")
            lines.append("|---|---|" + "---|" * len(cols))
            for run in sc.runs:
                rm = ref["runs"].get(run.name)
                if rm is None:
                    continue
                cells = [_fmt(_get(rm, sec, key)) for sec, key, _, _ in cols]
                lines.append(f"| {run.legend} | {rm['controller']} | " + " | ".join(cells) + " |")
        failed = [
            (c, x)
            for c in controllers
            for x in (by.get((sc.name, c)) or {"checks": []})["checks"]
            if not x["passed"]
        ]
        if failed:
            lines += [
                "",
                "Failed checks: "
                + "; ".join(
                    f"{c} {x['name']} = {_fmt(x['value']) if x['value'] is not None else 'n/a'} "
                    f"(limit {_limit_text(x)})"
                    for c, x in failed
                ),
            ]
    lines += [
        "",
        "## Where a baseline beats NSMPC (bold above)",
        "",
        "Counted on the figures each scenario is about (its checks; IAE, IAE/bound and input TV of the "
        "plotted channels; the AFR error in the coordination figures), and only by more than the figure's "
        "resolution (`RESOLUTION` in shsts_rt/hil/bench.py).",
        "",
    ]
    lines += [f"- {w}" for w in wins] if wins else ["- nowhere in these figures"]
    sp = doc.get("speed")
    lines += ["", "## Speed (lockstep; wall time on this machine, measured by the bench)", ""]
    if sp:
        lines.append(
            f"A {sp['duration_s']:.0f} s run of `{sp['scenario']}` with {sp['controller']}: "
            f"over loopback Modbus/TCP {sp['modbus']['wall_s']:.2f} s "
            f"({sp['modbus']['ticks_per_s']:.0f} ticks/s), "
            f"in-process {sp['inprocess']['wall_s']:.2f} s ({sp['inprocess']['ticks_per_s']:.0f} ticks/s)."
        )
    lines += ["", "| scenario | controller | runs | ticks | wall s | ticks/s |", "|---|---|---|---|---|---|"]
    for m in results:
        lines.append(
            f"| {m['scenario']} | {m['controller']} | {len(m['runs'])} | {m['total_ticks']} | "
            f"{m['total_wall_s']:.2f} | {_fmt(m['ticks_per_s'])} |"
        )
    lines.append(f"\nWhole bench: {doc['total_wall_s']:.1f} s wall.")
    return "\n".join(lines) + "\n"


def _limit_text(x: dict[str, Any]) -> str:
    return runner.limit_text(x)


def _get(m: dict[str, Any] | None, section: str, key: str) -> float | None:
    if m is None:
        return None
    sec = m["coordination"] if section == "coordination" else m["channels"].get(section)
    if not sec:
        return None
    v = sec.get(key)
    return None if v is None else float(v)


def bench_cli(ns: argparse.Namespace) -> int:
    """``shsts-rt hil bench --out DIR [--scenarios DIR] [--no-plots]``."""
    try:
        scenarios = [load_scenario(p) for p in scenario_paths(ns.scenarios)]
    except ConfigError as exc:
        return exc.report()
    if not scenarios:
        print(f"{ns.scenarios}: no *.yaml scenario files in this folder", file=sys.stderr)
        return 2
    from ..progress import ProgressBar

    names = {sc.name for sc in scenarios}
    bar = ProgressBar(len(scenarios) * len(controller_names()), "hil bench")
    done = 0

    def log(msg: str) -> None:  # each run's line, with a progress bar under it on a terminal
        nonlocal done
        if bar.enabled:
            sys.stderr.write("\r\x1b[K")
        print(msg, file=sys.stderr, flush=True)
        done += bool(msg.split() and msg.split()[0] in names)
        bar.update(done, force=True)

    try:
        doc = run_bench(scenarios, controller_names(), ns.out, plots_on=not ns.no_plots, log=log)
    except (runner.ScenarioRunError, ConfigError) as exc:
        bar.close()
        print(str(exc), file=sys.stderr)
        return 1
    bar.close()
    print(f"bench written to {Path(ns.out) / 'bench.md'} and bench.json ({doc['total_wall_s']:.1f} s)")
    nsmpc_ok = all(m["passed"] for m in doc["results"] if m["controller"] == "nsmpc")
    nsmpc = [m for m in doc["results"] if m["controller"] == "nsmpc"]
    runs_ok = sum(bool(m["passed"]) for m in doc["results"])
    print(
        f"hil bench: {'PASS' if nsmpc_ok else 'FAIL'}: nsmpc passed {sum(bool(m['passed']) for m in nsmpc)}/"
        f"{len(nsmpc)} scenarios; all controllers {runs_ok}/{len(doc['results'])} runs passed"
    )
    return 0 if nsmpc_ok else 1
