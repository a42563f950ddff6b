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
import math
import os
import platform
import sys
import time
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from ..configutil import ConfigError
from . import evaluate, outputs, plots, runner
from .scenario import DEFAULT_SCENARIO_DIR, Scenario, load_scenario, scenario_paths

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
DEFAULT_SEEDS = 10  # noisy scenarios run over seeds 1..10 (issue 14: at least 10)


def controller_names() -> tuple[str, ...]:
    from ..control.config import CONTROLLER_NAMES

    return tuple(CONTROLLER_NAMES)


def channels_of(sc: Scenario) -> tuple[str, ...]:
    return tuple(sc.plot.channels) if sc.plot.layout == "flows" else ("fuel", "air")


def _pass_cells(by: Mapping[tuple[str, str], Any], scenario: str, controllers: Sequence[str]) -> list[str]:
    """One pass/fail table row's cells: '**pass** n/N' or 'fail n/N' per controller, '–' where not run."""
    cells = []
    for c in controllers:
        m = by.get((scenario, c))
        if m is None:
            cells.append("–")
            continue
        n_ok = sum(1 for ch in m["checks"] if ch["passed"])
        cells.append(f"{'**pass**' if m['passed'] else 'fail'} {n_ok}/{len(m['checks'])}")
    return cells


def run_bench(
    scenarios: Sequence[Scenario],
    controllers: Sequence[str],
    out_dir: str | Path,
    *,
    plots_on: bool = True,
    speed: bool = True,
    log: Any = None,
    robustness: Sequence[Scenario] = (),
    seeds: int = 0,
    workers: int = 1,
    scheduler: str | None = None,
) -> dict[str, Any]:
    """Run everything, write every file; returns ``{"results": [...metrics...], "speed": {...}}``.

    ``robustness``: the robustness scenarios (``hil/scenarios/robustness``), run like the paper ones and
    tabled in their own section. ``seeds`` > 0: every noisy scenario (sensor noise on, paper and
    robustness) is also run with seeds 1..``seeds`` for every controller (in-process, through the
    campaign's pool: ``workers`` processes or the Dask cluster at ``scheduler``); pass rates and the
    spread of every checked figure go into that scenario × controller's bench.json object under
    ``seeds`` and into bench.md."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    say = log or (lambda msg: print(msg, file=sys.stderr, flush=True))
    draw = plots_on and plots.available()
    if plots_on and not draw:
        say(plots.notice())
    results: list[dict[str, Any]] = []
    t_all = time.perf_counter()
    for sc in [*scenarios, *robustness]:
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
    seeds_info = None
    if seeds > 0:
        noisy = [sc for sc in [*scenarios, *robustness] if is_noisy(sc)]
        seeds_info = run_seeds(
            noisy, controllers, seeds, results, workers=workers, scheduler=scheduler, say=say
        )
    speed_info = measure_speed(scenarios) if speed else None
    doc = {
        "generated_by": "shsts-rt hil bench",
        "python": platform.python_version(),
        "machine": f"{platform.machine()}, {os.cpu_count()} CPUs",
        "total_wall_s": time.perf_counter() - t_all,
        "results": results,
        "speed": speed_info,
        "seeds": seeds_info,
        "robustness": [sc.name for sc in robustness],
    }
    outputs.write_json(out / "bench.json", results)  # interfaces.md §4: a list of metrics objects
    outputs.write_json(out / "bench_meta.json", {k: v for k, v in doc.items() if k != "results"})
    md = bench_markdown(doc, scenarios, controllers)
    if robustness:
        md += robustness_markdown(doc, robustness, controllers)
    if seeds_info:
        md += seeds_markdown(doc, [*scenarios, *robustness], controllers)
    (out / "bench.md").write_text(md, encoding="utf-8")
    return doc


# --- noisy scenarios over seeds (issue 14) --------------------------------------------------------------
def is_noisy(sc: Scenario) -> bool:
    """Sensor noise on in the scenario's first run (then one seed is one draw of the noise)."""
    from . import build

    cfg = build.plant_config_for(sc, sc.runs[0])
    return bool(cfg.sensors.noise) and (cfg.sensors.fuel_sigma_lpm > 0 or cfg.sensors.air_sigma_kg_s > 0)


def seed_stats(records: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Pass rate over the seeds and, per check, its pass rate and the spread (min/median/max) of its
    value; the runs that could not be run count as failed."""
    from . import campaign

    n = len(records)
    ok = sum(1 for r in records if r["passed"])
    checks: dict[str, Any] = {}
    for name, cs in campaign.check_stats(records).items():
        sp = cs["spread"]
        checks[name] = {
            "passed": cs["passed"],
            "runs": cs["runs"],
            "pass_rate": cs["pass_rate"],
            "min": sp["min"],
            "median": sp["median"],
            "max": sp["max"],
            "undefined": sp["undefined"],
            "worst_seed": next((r["seed"] for r in records if r["id"] == cs["worst"]["id"]), None),
        }
    return {
        "seeds": sorted(r["seed"] for r in records),
        "runs": n,
        "passed": ok,
        "pass_rate": ok / n if n else None,
        "errors": [r["error"] for r in records if r.get("error")],
        "checks": checks,
    }


def run_seeds(
    noisy: Sequence[Scenario],
    controllers: Sequence[str],
    n_seeds: int,
    results: list[dict[str, Any]],
    *,
    workers: int = 1,
    scheduler: str | None = None,
    say: Any = None,
) -> dict[str, Any]:
    """Every noisy scenario × controller over seeds 1..n_seeds (in-process, the campaign's pool); the
    statistics are attached to the matching metrics object of ``results`` under ``seeds``."""
    from . import campaign

    tasks = [
        campaign.make_task(sc, ctl, seed)
        for sc in noisy
        for ctl in controllers
        for seed in range(1, n_seeds + 1)
    ]
    t0 = time.perf_counter()
    recs: dict[tuple[str, str], list[dict[str, Any]]] = {}
    for rec in campaign.run_tasks(tasks, workers=workers, scheduler=scheduler):
        recs.setdefault((rec["scenario"], rec["controller"]), []).append(rec)
    wall = time.perf_counter() - t0
    for m in results:
        key = (m["scenario"], m["controller"])
        if key in recs:
            m["seeds"] = seed_stats(recs[key])
    if say is not None:
        say(
            f"seeds: {len(tasks)} runs ({len(noisy)} noisy scenarios x {len(controllers)} controllers x "
            f"{n_seeds} seeds) in {wall:.1f} s"
        )
    return {
        "seeds": list(range(1, n_seeds + 1)),
        "scenarios": [sc.name for sc in noisy],
        "runs": len(tasks),
        "wall_s": wall,
        "workers": workers if scheduler is None else None,
        "scheduler": scheduler,
    }


#: Robustness figures tabled per scenario × controller: (section, key, label)
ROBUSTNESS_FIGURES = (
    ("robustness", "rich_ticks", "rich ticks"),
    ("robustness", "afr_min_actual", "min AFR"),
    ("robustness", "hold_entries", "hold"),
    ("robustness", "safe_entries", "safe"),
    ("fuel", "overshoot_pct", "fuel OS %"),
    ("air", "overshoot_pct", "air OS %"),
    ("fuel", "settling_time_s", "fuel settle s"),
    ("air", "settling_time_s", "air settle s"),
    ("fuel", "oscillation_pct", "fuel osc %"),
    ("air", "oscillation_pct", "air osc %"),
    ("fuel", "actual_sigma", "fuel σ L/min"),
)


def robustness_markdown(
    doc: dict[str, Any], robustness: Sequence[Scenario], controllers: Sequence[str]
) -> str:
    by = {(m["scenario"], m["controller"]): m for m in doc["results"]}
    lines = [
        "",
        "# Robustness (issue 11): fault-free plant variations on one load programme",
        "",
        "`hil/scenarios/robustness/*.yaml`: start from rest to 65 % load, 65 → 100 % step, ramps down "
        "and up, simultaneous rich upsets (fuel +0.1 V, air −0.1 V), on one plant variation (or a "
        "combination) each, with the default sensor noise (2 × where named). Checks: actual AFR never "
        "below afr_min, no hold / safe entry, overshoot ≤ 5 % and settling ≤ 40 s on the step, no limit "
        "cycle (≤ 1 %), fuel-flow σ ≤ 2 × the PI reference run. Single seed (the scenario's); the seed "
        "spread is in the seeds section.",
        "",
        "## Pass/fail (checks passed / checks)",
        "",
        "| scenario | " + " | ".join(controllers) + " |",
        "|---|" + "---|" * len(controllers),
    ]
    for sc in robustness:
        lines.append(f"| {sc.name} | " + " | ".join(_pass_cells(by, sc.name, controllers)) + " |")
    for sc in robustness:
        lines += ["", f"## {sc.name}: {sc.title}", ""]
        lines.append("| controller | " + " | ".join(label for _, _, label in ROBUSTNESS_FIGURES) + " |")
        lines.append("|---|" + "---|" * len(ROBUSTNESS_FIGURES))
        for c in controllers:
            m = by.get((sc.name, c))
            if m is None:
                continue
            cells = [_fmt_figure(key, _get_any(m, sec, key)) for sec, key, _ in ROBUSTNESS_FIGURES]
            lines.append(f"| {c} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def seeds_markdown(doc: dict[str, Any], scenarios: Sequence[Scenario], controllers: Sequence[str]) -> str:
    info = doc["seeds"]
    by = {(m["scenario"], m["controller"]): m for m in doc["results"]}
    seeds = info["seeds"]
    lines = [
        "",
        f"# Seeds: every noisy scenario over seeds {seeds[0]}-{seeds[-1]} (issue 14)",
        "",
        "Sensor noise on: one seed is one draw of the flowmeter noise, so a single-seed pass tests the "
        f"draw. {info['runs']} in-process runs in {info['wall_s']:.1f} s. Per scenario: the pass rate over "
        "the seeds per controller, then per check its pass count and the spread of its value "
        "(min / median / max).",
        "",
        "| scenario | " + " | ".join(controllers) + " |",
        "|---|" + "---|" * len(controllers),
    ]
    names = [sc.name for sc in scenarios if sc.name in info["scenarios"]]
    for n in names:
        cells = []
        for c in controllers:
            st = (by.get((n, c)) or {}).get("seeds")
            cells.append("–" if st is None else f"{st['passed']}/{st['runs']}")
        lines.append(f"| {n} | " + " | ".join(cells) + " |")
    for n in names:
        lines += ["", f"## {n} over {len(seeds)} seeds", ""]
        checks: list[str] = []
        for c in controllers:
            st = (by.get((n, c)) or {}).get("seeds") or {}
            checks += [k for k in st.get("checks", {}) if k not in checks]
        lines.append("| check | " + " | ".join(controllers) + " |")
        lines.append("|---|" + "---|" * len(controllers))
        for k in checks:
            cells = []
            for c in controllers:
                cs = (((by.get((n, c)) or {}).get("seeds") or {}).get("checks") or {}).get(k)
                if cs is None:
                    cells.append("–")
                    continue
                spread = f"{_fmt(cs['min'])} / {_fmt(cs['median'])} / {_fmt(cs['max'])}"
                cells.append(f"{cs['passed']}/{cs['runs']} ({spread})")
            lines.append(f"| {k} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def _fmt_figure(key: str, v: float | None) -> str:
    """Counts as integers, a step that never settled as "never", the rest as _fmt."""
    if v is not None and key in ("rich_ticks", "hold_entries", "safe_entries"):
        return f"{v:.0f}"
    if v is not None and key == "settling_time_s" and not math.isfinite(v):
        return "never"
    return _fmt(v)


def _get_any(m: dict[str, Any], section: str, key: str) -> float | None:
    if section == "robustness":
        sec = m.get("robustness") or {}
        v = sec.get(key)
        return None if v is None else float(v)
    return _get(m, section, key)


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
        cells = _pass_cells(by, sc.name, controllers)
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
                    f"(limit {evaluate.limit_text(x)})"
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


def _get(m: dict[str, Any] | None, section: str, key: str) -> float | None:
    if m is None:
        return None
    sec = m["coordination"] if section == "coordination" else m["channels"].get(section)
    if not sec:
        return None
    v = sec.get(key)
    return None if v is None else float(v)


def bench_cli(ns: argparse.Namespace) -> int:
    """``shsts-rt hil bench --out DIR [--scenarios DIR] [--robustness DIR | --no-robustness] [--seeds N]
    [--workers N] [--no-plots]``."""
    try:
        scenarios = [load_scenario(p) for p in scenario_paths(ns.scenarios)]
        rob_dir = getattr(ns, "robustness", None)
        if rob_dir is None:  # default: the robustness/ folder beside the paper scenarios, when there
            rob_dir = (Path(ns.scenarios) if ns.scenarios else DEFAULT_SCENARIO_DIR) / "robustness"
            rob_dir = rob_dir if rob_dir.is_dir() else None
        robustness = (
            []
            if getattr(ns, "no_robustness", False) or rob_dir is None
            else [load_scenario(p) for p in scenario_paths(rob_dir)]
        )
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

    workers = getattr(ns, "workers", None) or (os.cpu_count() or 1)
    try:
        doc = run_bench(
            scenarios,
            controller_names(),
            ns.out,
            plots_on=not ns.no_plots,
            log=log,
            robustness=robustness,
            seeds=getattr(ns, "seeds", DEFAULT_SEEDS),
            workers=workers,
        )
    except (runner.ScenarioRunError, ConfigError) as exc:
        bar.close()
        print(str(exc), file=sys.stderr)
        return 1
    bar.close()
    print(f"bench written to {Path(ns.out) / 'bench.md'} and bench.json ({doc['total_wall_s']:.1f} s)")
    # the exit code is the paper scenarios' (robustness rows and seed pass rates are reported, not gated)
    paper = {sc.name for sc in scenarios}
    nsmpc = [m for m in doc["results"] if m["controller"] == "nsmpc" and m["scenario"] in paper]
    nsmpc_ok = all(m["passed"] for m in nsmpc)
    runs_ok = sum(bool(m["passed"]) for m in doc["results"])
    print(
        f"hil bench: {'PASS' if nsmpc_ok else 'FAIL'}: nsmpc passed {sum(bool(m['passed']) for m in nsmpc)}/"
        f"{len(nsmpc)} paper scenarios; all controllers {runs_ok}/{len(doc['results'])} runs passed"
    )
    return 0 if nsmpc_ok else 1
