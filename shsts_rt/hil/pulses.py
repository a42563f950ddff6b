"""``shsts-rt hil pulses --out DIR``: the air-pulse matrix. Does a lean air upset that *ends* run the
mixture rich, on the plants and loads of the issues' ranges?

A +V air upset (more air: lean) raises the air; the air law cancels it; when it ends, the cancel is
still held for the reading's dead time and the air drops below its setpoint. The fuel guard must have
kept the fuel under what that air burns at afr_min (docs/control.md "The end of a lean air upset",
"A fit the noise cannot explain"). The scenario files hold one such pulse each; this matrix holds 45:

* ``fig12-identified``: Fig. 12's coordinated run with its identified envelope (the scenario's
  ``control`` overrides), full load, +0.10/0.15/0.20 V for 3/5/10 s at 50 s;
* ``low@40``, ``low@100``: programmes/low_load's main run (the shipped configuration), 30 % load, +0.10/0.15 V
  for 3/5/10 s at 40 s (the start-up's record only) or 100 s (after the 30 -> 65 % step);
* ``fig12-default`` and ``low@40`` on four plants of the ranges (a 2 s air reading, a 1.3 x valve, both,
  a 0.7 x valve read 2 s late), +0.10 V for 3/5/10 s, the shipped configuration.

Each case runs in-process over seeds 1..N (``--seeds``, default 2) for every controller asked. A case
passes when no tick of any seed has fuel flowing at an actual AFR under afr_min (the rule of the
scenarios' ``robustness.rich_ticks_total``). Out: ``pulses.json`` (every run's lowest AFR from the onset
on, when, and the fallback states entered) and ``pulses.md`` (one row per case, one column per
controller: the lowest AFR over the seeds, **bold** under afr_min). Exit 0 when every case of every
controller passes, 1 otherwise.
"""

from __future__ import annotations

import argparse
import dataclasses
import itertools
import os
import sys
import time
from collections.abc import Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from . import outputs


@dataclass(frozen=True)
class PulseCase:
    """One air pulse on one scenario run: +offset_v from t_on for duration_s."""

    group: str  # fig12-identified, low@40, low@100, fig12-default, ...
    scenario: str  # a packaged scenario name
    run: str  # the run of it
    t_on: float
    offset_v: float
    duration_s: float
    identified: bool  # the scenario's control overrides (True) or the shipped configuration
    plant: Mapping[str, float] = field(default_factory=dict)

    @property
    def name(self) -> str:
        pl = " ".join(f"{k.split('.')[-1]}={v:g}" for k, v in self.plant.items())
        return f"{self.group}{' ' + pl if pl else ''} +{self.offset_v:g} V {self.duration_s:g} s"


FIG12 = ("fig12_coordinated_experiment", "coordinated", 50.0)
LOW = ("programmes/low_load", "main")
PLANTS: tuple[dict[str, float], ...] = (
    {"air.delay_s": 2.0},
    {"air.gain_scale": 1.3},
    {"air.gain_scale": 1.3, "air.delay_s": 2.0},
    {"air.gain_scale": 0.7, "air.delay_s": 2.0},
)
DURATIONS = (3.0, 5.0, 10.0)


def pulse_cases() -> list[PulseCase]:
    """The matrix (module docstring), in report order."""
    sc, run, t12 = FIG12
    cases = [
        PulseCase("fig12-identified", sc, run, t12, v, dur, True)
        for v, dur in itertools.product((0.1, 0.15, 0.2), DURATIONS)
    ]
    cases += [
        PulseCase(f"low@{t:g}", LOW[0], LOW[1], t, v, dur, False)
        for t, v, dur in itertools.product((40.0, 100.0), (0.1, 0.15), DURATIONS)
    ]
    for pl, dur in itertools.product(PLANTS, DURATIONS):
        cases.append(PulseCase("fig12-default", sc, run, t12, 0.1, dur, False, pl))
        cases.append(PulseCase("low@40", LOW[0], LOW[1], 40.0, 0.1, dur, False, pl))
    return cases


def execute_pulse(task: Mapping[str, Any]) -> dict[str, Any]:
    """One case, one controller, one seed, in-process (a pool worker): the lowest actual AFR from the onset
    on (fuel flowing), its time, the run's rich ticks and the fallback states it entered."""
    from ..sim.plant.config import Disturbance
    from . import runner
    from .scenario import DEFAULT_SCENARIO_DIR, load_scenario

    case: PulseCase = task["case"]
    sc0 = load_scenario(DEFAULT_SCENARIO_DIR / f"{case.scenario}.yaml")
    pulse = Disturbance(
        channel="air", t_s=case.t_on, offset_v=case.offset_v, until_s=case.t_on + case.duration_s
    )
    plant = {**sc0.plant, **case.plant}
    sc = dataclasses.replace(
        sc0,
        runs=tuple(r for r in sc0.runs if r.name == case.run),
        checks=(),
        seed=int(task["seed"]),
        disturbances=(pulse,),
        plant=plant,
        control=dict(sc0.control) if case.identified else {},
        duration_s=case.t_on + 60.0,
    )
    t0 = time.perf_counter()
    res = runner.run_scenario(sc, task["controller"], inprocess=True)
    r = res.runs[0]
    worst, t_worst = float("inf"), None
    for row in r.rows:
        t, fuel = float(row["t_s"]), float(row["actual_fuel_kg_s"])
        if t >= case.t_on and fuel > 1e-9:
            afr = float(row["actual_air_kg_s"]) / fuel
            if afr < worst:
                worst, t_worst = afr, t
    rob = r.figures.get("robustness") or {}
    return {
        "case": case.name,
        "controller": task["controller"],
        "seed": int(task["seed"]),
        "afr_min_after_onset": worst,
        "t_s": t_worst,
        "rich_ticks": rob.get("rich_ticks_total"),
        "states": sorted({str(row.get("state")) for row in r.rows} - {"normal"}),
        "wall_s": round(time.perf_counter() - t0, 3),
    }


def run_pulses(controllers: list[str], seeds: int, workers: int) -> Iterator[dict[str, Any]]:
    from .campaign import run_tasks

    tasks = [
        {"id": f"{i}-{c}-{s}", "case": case, "controller": c, "seed": s}
        for i, case in enumerate(pulse_cases())
        for c in controllers
        for s in range(1, seeds + 1)
    ]
    yield from run_tasks(tasks, workers=workers, fn=execute_pulse)


def summarise(records: list[dict[str, Any]], controllers: list[str]) -> dict[str, Any]:
    """Per case and controller: the lowest AFR over the seeds and whether every seed stayed lean of
    afr_min (no rich tick) and out of the fallback states."""
    rows: list[dict[str, Any]] = []
    for case in pulse_cases():
        cells: dict[str, dict[str, Any]] = {}
        for c in controllers:
            recs = [r for r in records if r["case"] == case.name and r["controller"] == c]
            cells[c] = {
                "afr_min": min(r["afr_min_after_onset"] for r in recs),
                "passed": all(r["rich_ticks"] == 0 for r in recs),
                "states": sorted({s for r in recs for s in r["states"]}),
            }
        rows.append({"case": case.name, **cells})
    passed = {c: sum(row[c]["passed"] for row in rows) for c in controllers}
    return {"cases": len(rows), "passed": passed, "rows": rows}


def markdown(summary: dict[str, Any], controllers: list[str], seeds: int, wall_s: float) -> str:
    n = summary["cases"]
    lines = [
        "# Air-pulse matrix (`shsts-rt hil pulses`)",
        "",
        f"{n} cases x seeds 1-{seeds}, in-process lockstep, {wall_s:.0f} s. Each cell: the lowest actual "
        "AFR from the pulse's onset on over the seeds; **bold**: a tick under afr_min (a rich tick); "
        "`hold`/`safe`: a fallback state entered.",
        "",
        "| case | " + " | ".join(controllers) + " |",
        "|---|" + "---|" * len(controllers),
    ]
    for row in summary["rows"]:
        cells = []
        for c in controllers:
            cell = row[c]
            txt = f"{cell['afr_min']:.3f}" if cell["passed"] else f"**{cell['afr_min']:.3f}**"
            cells.append(txt + "".join(f" `{s}`" for s in cell["states"]))
        lines.append(f"| {row['case']} | " + " | ".join(cells) + " |")
    lines.append(
        "| **cases without a rich tick** | "
        + " | ".join(f"{summary['passed'][c]}/{n}" for c in controllers)
        + " |"
    )
    return "\n".join(lines) + "\n"


def pulses_cli(ns: argparse.Namespace) -> int:
    """``shsts-rt hil pulses --out DIR [--controllers A,B] [--seeds N] [--workers N]``."""
    from .campaign import parse_controllers

    names, problem = parse_controllers(str(ns.controllers))
    if problem is not None:
        print(f"shsts-rt hil pulses --controllers: {problem}", file=sys.stderr)
        return 2
    controllers = list(names)
    out = Path(ns.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"shsts-rt hil pulses: cannot create {out}: {exc.strerror}", file=sys.stderr)
        return 2
    t0 = time.perf_counter()
    records = list(run_pulses(controllers, int(ns.seeds), int(ns.workers or os.cpu_count() or 1)))
    wall = time.perf_counter() - t0
    summary = summarise(records, controllers)
    outputs.write_json(
        out / "pulses.json",
        {"controllers": controllers, "seeds": int(ns.seeds), "wall_s": wall, **summary, "runs": records},
    )
    (out / "pulses.md").write_text(markdown(summary, controllers, int(ns.seeds), wall), encoding="utf-8")
    n = summary["cases"]
    print(
        "pulses: "
        + ", ".join(f"{c} {summary['passed'][c]}/{n} cases without a rich tick" for c in controllers)
        + f" ({len(records)} runs, {wall:.0f} s) -> {out / 'pulses.md'}"
    )
    return 0 if all(summary["passed"][c] == n for c in controllers) else 1
