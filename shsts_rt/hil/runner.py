"""``shsts-rt hil run SCENARIO --out DIR``: one scenario, the shipping daemon loop against the emulator.

For every run of the scenario (its variants: with/without predictor, a1 ±20 %, ...), on the rig of
:func:`shsts_rt.sim.rig.build_rig` (steps 1-3; the builder the soak, the benchmark and the tests use):

1. the plant (:class:`shsts_rt.sim.plant.Plant`) is built from ``config/plant.yaml`` with the scenario's
   overrides and disturbances, seeded, and settled at the initial flows; the PLC program
   (:class:`shsts_rt.sim.emulator.plc.PlcCore`, lockstep mode) holds the voltages that keep it there, so the
   daemon's bumpless start reads them exactly as it would on the rig;
2. the emulator serves that PLC over Modbus/TCP on 127.0.0.1 (an ephemeral port), or, with
   ``--inprocess``, :class:`shsts_rt.io.inprocess.InProcessPort` calls the same PLC program directly
   through the same register encoding (same float32 rounding: the same trajectory to the digit);
3. the daemon's :class:`shsts_rt.daemon.loop.ControlLoop`, the code that runs on the rig, ticks against
   it with a :class:`~shsts_rt.clock.FakeClock` (the only difference from production: time is driven,
   not waited for). Lockstep: tick k reads the plant at time k·T and its write moves the plant to
   (k+1)·T. Setpoint changes go through the loop's operator API (validated like an operator's), faults
   by name through the one fault vocabulary (:mod:`shsts_rt.sim.faults`, the soak's too; the proxy
   faults put a ``FaultProxy`` in front of the emulator);
4. each tick's record is joined with the actual flows entering the combustor (the plant state, sampled
   at the same plant time as the measurement the tick read), then the metrics and checks are computed.

Exit code: 0 only when every check passed, 1 when one failed or the run broke, 2 on a bad scenario or
controller name.
"""

from __future__ import annotations

import argparse
import asyncio
import math
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..configutil import ConfigError
from ..daemon.logsetup import RecordingLog
from ..units import lpm_to_kg_s
from . import build, evaluate, outputs, plots
from .scenario import RunSpec, Scenario, load_scenario

Progress = Callable[[str, int, int], None]
HIL_TIMEOUT_S = 0.25  # Modbus request timeout in lockstep HIL runs (3 x 0.25 s fits the 0.8 s tick budget)


@dataclass
class RunResult:
    """One run of a scenario: the trend rows, the figures and how long it took."""

    run: RunSpec
    controller: str
    rows: list[dict[str, Any]]
    wall_s: float
    figures: dict[str, Any]  # {"channels": {...}, "coordination": {...} | None}
    events: list[dict[str, Any]] = field(default_factory=list)

    @property
    def ticks(self) -> int:
        return len(self.rows)


@dataclass
class ScenarioResult:
    scenario: Scenario
    controller: str
    transport: str  # "modbus" | "inprocess"
    runs: list[RunResult]
    checks: list[dict[str, Any]]
    wall_s: float

    @property
    def passed(self) -> bool:
        return all(c["passed"] for c in self.checks)

    @property
    def ticks(self) -> int:
        return sum(r.ticks for r in self.runs)

    def metrics(self) -> dict[str, Any]:
        """The ``metrics.json`` object (interfaces.md §4): the first run's figures at the top level,
        every run's under ``runs``, the checks, timing."""
        first = self.runs[0]
        wall_ticks = sum(r.wall_s for r in self.runs)
        return {
            "scenario": self.scenario.name,
            "figure": self.scenario.figure,
            "title": self.scenario.title,
            "controller": self.controller,
            "transport": self.transport,
            "passed": self.passed,
            "ticks": first.ticks,
            "wall_s": first.wall_s,
            "channels": first.figures["channels"],
            "coordination": first.figures["coordination"],
            "robustness": first.figures.get("robustness"),
            "checks": self.checks,
            "runs": {
                r.run.name: {
                    "label": r.run.legend,
                    "controller": r.controller,
                    "ticks": r.ticks,
                    "wall_s": r.wall_s,
                    "ticks_per_s": r.ticks / r.wall_s if r.wall_s > 0 else None,
                    "channels": r.figures["channels"],
                    "coordination": r.figures["coordination"],
                    "robustness": r.figures.get("robustness"),
                    "events": r.events,
                }
                for r in self.runs
            },
            "total_ticks": self.ticks,
            "total_wall_s": self.wall_s,
            "ticks_per_s": self.ticks / wall_ticks if wall_ticks > 0 else None,
        }


class ScenarioRunError(RuntimeError):
    """The scenario could not be run as written (a refused setpoint, an unsupported fault, ...)."""


def _controller_for(sc: Scenario, run: RunSpec, override: str | None) -> str:
    if run.controller is not None:
        return run.controller  # a reference run keeps its controller
    return override or sc.controller


def _density_kg_l(plant_cfg: Any) -> float:
    return float(plant_cfg.fuel.rho_kg_m3) / 1000.0


async def run_once(
    sc: Scenario,
    run: RunSpec,
    controller_name: str,
    *,
    inprocess: bool = False,
    progress: Progress | None = None,
    configs: tuple[Any, Any] | None = None,
) -> RunResult:
    """One run: plant + PLC + (Modbus server) + the shipping ControlLoop, ``sc.ticks`` ticks.
    ``configs``: the run's (plant, daemon) configurations as ``build.plant_config_for`` /
    ``build.daemon_config_for`` give them, built once by a caller that runs one run with several
    controllers (building them costs about as much as 100 ticks); default: built here."""
    from ..clock import FakeClock
    from ..control import build_controller
    from ..daemon.config import SetpointsFile, validate_setpoints
    from ..sim.faults import LINK_FAULTS, clear_fault, start_fault
    from ..sim.rig import build_rig

    if configs is None:
        configs = (build.plant_config_for(sc, run), build.daemon_config_for(sc, run))
    plant_cfg, dcfg = configs
    controller = build_controller(dcfg.control, controller_name)
    sp0 = sc.setpoints[0]
    assert sp0.fuel_lpm is not None and sp0.air_kg_s is not None  # Scenario.check
    first = SetpointsFile(fuel_lpm=sp0.fuel_lpm, air_kg_s=sp0.air_kg_s, afr=sp0.afr or 14.7)
    refused = validate_setpoints(dcfg, first.fuel_lpm, first.air_kg_s, first.afr)
    if refused:
        raise ScenarioRunError(
            f"{sc.name}: the daemon refuses the setpoints at t = 0 s: {'; '.join(refused)}"
        )
    if inprocess and sc.faults:
        raise ScenarioRunError(f"{sc.name}: faults need the Modbus path (run without --inprocess)")
    period = sc.period_s
    schedule = {int(round(c.t_s / period)): c for c in sc.setpoints[1:]}
    faults: dict[int, list[Any]] = {}
    for f in sc.faults:
        faults.setdefault(int(round(f.t_s / period)), []).append(f)
    ends: dict[int, list[Any]] = {}
    for f in sc.faults:
        if f.duration_s is not None:
            ends.setdefault(int(round((f.t_s + f.duration_s) / period)), []).append(f)
    density = _density_kg_l(plant_cfg)
    rows: list[dict[str, Any]] = []
    ticks = sc.ticks
    loop_ref: list[Any] = []
    log = RecordingLog(lambda: loop_ref[0].k if loop_ref else 0)
    if inprocess:
        transport = "inprocess"
    else:
        transport = "proxy" if any(LINK_FAULTS[f.kind].where == "proxy" for f in sc.faults) else "tcp"

    t0 = time.perf_counter()
    # Lockstep has no real-time constraint: a generous request timeout keeps a scheduling hiccup on a loaded
    # CI machine from becoming a lost link and a different trajectory. Any tick that still loses the link
    # without a scheduled fault fails the run ("unscheduled link faults").
    async with build_rig(
        None,
        transport=transport,  # type: ignore[arg-type]
        cfg=dcfg,
        plant_cfg=plant_cfg,
        plant_seed=sc.seed,
        period_s=period,
        settle=(sc.initial.fuel_lpm, sc.initial.air_kg_s),
        boot_settled=True,  # the PLC boots over the settled plant (its boot scan reads the initial flows)
        setpoints=first,
        controller=controller,
        historian=False,
        timeout_s=max(dcfg.plc.timeout_s, HIL_TIMEOUT_S),
        clock=FakeClock(),
        log=log,
    ) as rig:
        loop, clock, plant = rig.loop, rig.clock, rig.plant
        loop.on_tick = None  # the rows below are the record
        loop_ref.append(loop)
        for k in range(ticks):
            for f in ends.get(k, []):
                await clear_fault(rig, f.kind, fc=f.fc)
            for f in faults.get(k, []):
                await start_fault(rig, f.kind, value=f.value, fc=f.fc)
            change = schedule.get(k)
            if change is not None:
                # through the operator API, with the operator's bounds, AFR and step limits
                reply = loop.ops.set_setpoints(
                    change.fuel_lpm, change.air_kg_s, change.afr, source="scenario"
                )
                if not reply.ok:
                    raise ScenarioRunError(
                        f"{sc.name}: the daemon refused the setpoint change at t = {change.t_s:g} s: "
                        f"{reply.message}"
                    )
            t_plant = plant.t
            act_f, act_a = plant.actual()
            rec = await loop.tick()
            clock.advance(period)
            rows.append(_row(k * period, t_plant, act_f, act_a, density, rec))
            if progress is not None and ((k + 1) % 10 == 0 or k + 1 == ticks):
                progress(run.name, k + 1, ticks)
    wall = time.perf_counter() - t0
    figures = evaluate.run_metrics(
        sc,
        run,
        rows,
        dead_times_s={"fuel": plant_cfg.fuel.delay_s, "air": plant_cfg.air.delay_s},
        density_kg_l=density,
        afr_min=_afr_min(dcfg),
    )
    return RunResult(
        run=run, controller=controller_name, rows=rows, wall_s=wall, figures=figures, events=log.events
    )


def _afr_min(dcfg: Any) -> float:
    from ..daemon.config import envelope

    return envelope(dcfg)[0]


def _row(
    t_s: float, t_plant: float, act_f: float, act_a: float, density: float, rec: dict[str, Any]
) -> dict[str, Any]:
    """One trend.csv row: time, setpoints, readings, actual flows, AFR errors, commands, then every
    other field of the daemon's tick record (controller internals ``c_*``, quality, state, timing)."""
    afr = float(rec["sp_afr"])
    fuel_kg_s = lpm_to_kg_s(act_f, density)
    meas_fuel_kg_s = lpm_to_kg_s(float(rec["fuel_lpm"]), density)

    def ratio(air: float, fuel: float) -> float:
        return (air / fuel - afr) / afr if fuel > 0 and math.isfinite(air) else math.nan

    row: dict[str, Any] = {
        "t_s": t_s,
        "plant_t_s": t_plant,
        "sp_fuel_lpm": rec["sp_fuel_lpm"],
        "sp_air_kg_s": rec["sp_air_kg_s"],
        "sp_afr": afr,
        "fuel_lpm": rec["fuel_lpm"],
        "air_kg_s": rec["air_kg_s"],
        "actual_fuel_lpm": act_f,
        "actual_air_kg_s": act_a,
        "actual_fuel_kg_s": fuel_kg_s,
        "ratio_error_actual": ratio(act_a, fuel_kg_s),
        "ratio_error_measured": ratio(float(rec["air_kg_s"]), meas_fuel_kg_s),
        "fuel_cmd_v": rec["fuel_cmd_v"],
        "air_cmd_v": rec["air_cmd_v"],
    }
    skip = {"time", "t", "duration_s", "lateness_s"}  # wall-clock fields: they differ between reruns
    for k, v in rec.items():
        if k not in row and k not in skip:
            row[k] = v
    return row


async def arun_scenario(
    sc: Scenario, controller: str | None = None, *, inprocess: bool = False, progress: Progress | None = None
) -> ScenarioResult:
    t0 = time.perf_counter()
    results = []
    for run in sc.runs:
        name = _controller_for(sc, run, controller)
        results.append(await run_once(sc, run, name, inprocess=inprocess, progress=progress))
    per_run = {r.run.name: r.figures for r in results}
    checks = evaluate.evaluate_checks(sc, per_run)
    if not sc.faults:
        for r in results:
            lost = sum(1 for row in r.rows if not row.get("link", True))
            if lost:  # the trajectory is not the scenario's: say so instead of reporting its figures
                checks.append(
                    {
                        "name": f"{r.run.name}: unscheduled link faults",
                        "metric": "link_faults",
                        "run": r.run.name,
                        "value": float(lost),
                        "limit": 0.0,
                        "passed": False,
                    }
                )
    return ScenarioResult(
        scenario=sc,
        controller=controller or sc.controller,
        transport="inprocess" if inprocess else "modbus",
        runs=results,
        checks=checks,
        wall_s=time.perf_counter() - t0,
    )


def run_scenario(
    sc: Scenario | str | Path,
    controller: str | None = None,
    *,
    inprocess: bool = False,
    progress: Progress | None = None,
) -> ScenarioResult:
    """Synchronous wrapper (its own event loop); ``sc`` may be a path."""
    if not isinstance(sc, Scenario):
        sc = load_scenario(sc)
    return asyncio.run(arun_scenario(sc, controller, inprocess=inprocess, progress=progress))


def write_outputs(result: ScenarioResult, out_dir: str | Path, *, plots_on: bool = True) -> list[Path]:
    """metrics.json, trend.csv (the first run; the others as trend_<run>.csv) and the figure's PNG."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = [outputs.write_json(out / "metrics.json", result.metrics())]
    for i, r in enumerate(result.runs):
        name = "trend.csv" if i == 0 else f"trend_{r.run.name}.csv"
        written.append(outputs.write_trend_csv(out / name, r.rows))
    if plots_on and plots.available():
        traces = {r.run.name: r.rows for r in result.runs}
        labels = {
            r.run.name: r.controller
            if len(result.runs) == 1 and not r.run.label
            else f"{r.run.legend} ({r.controller})"
            for r in result.runs
        }
        written.append(
            plots.plot_scenario(
                result.scenario,
                traces,
                out / f"{result.scenario.name}.png",
                labels=labels,
                checks=result.checks,
            )
        )
    return written


def summary_lines(result: ScenarioResult) -> list[str]:
    sc = result.scenario
    lines = [
        f"{sc.name} ({sc.figure}) with {result.controller} over {result.transport}: "
        f"{'PASSED' if result.passed else 'FAILED'}, {result.ticks} ticks in {result.wall_s:.2f} s"
    ]
    for c in result.checks:
        v = "n/a" if c["value"] is None else f"{c['value']:.4g}"
        verdict = "ok  " if c["passed"] else "FAIL"
        lines.append(f"  {verdict} {c['name']}: {v} (limit {evaluate.limit_text(c)})")
    return lines


def _progress_printer(name: str) -> Progress:
    tty = sys.stderr.isatty()

    def show(run: str, k: int, n: int) -> None:
        if tty:
            print(f"\r{name} [{run}] tick {k}/{n}", end="" if k < n else "\n", file=sys.stderr, flush=True)
        elif k == n:
            print(f"{name} [{run}] {n} ticks done", file=sys.stderr, flush=True)

    return show


def run_cli(ns: argparse.Namespace) -> int:
    """``shsts-rt hil run SCENARIO --out DIR [--controller NAME] [--inprocess] [--no-plots]``."""
    from ..paths import resolve_scenario

    try:
        sc = load_scenario(resolve_scenario(ns.scenario))
    except FileNotFoundError as exc:
        print(f"shsts-rt hil run: {exc}", file=sys.stderr)
        return 2
    except ConfigError as exc:
        return exc.report()
    if ns.controller is not None:
        from ..control.config import CONTROLLER_NAMES

        if ns.controller not in CONTROLLER_NAMES:
            print(
                f"--controller: unknown controller {ns.controller!r} (known: {', '.join(CONTROLLER_NAMES)})",
                file=sys.stderr,
            )
            return 2
    try:  # before the run: an unwritable --out must not cost the run
        Path(ns.out).mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"shsts-rt hil run: cannot create --out {ns.out}: {exc.strerror or exc}", file=sys.stderr)
        return 2
    try:
        result = run_scenario(sc, ns.controller, inprocess=ns.inprocess, progress=_progress_printer(sc.name))
    except (ScenarioRunError, ConfigError) as exc:
        print(str(exc), file=sys.stderr)
        return 1
    want_plots = not ns.no_plots
    if want_plots and not plots.available():
        print(plots.notice(), file=sys.stderr)
    write_outputs(result, ns.out, plots_on=want_plots)
    for line in summary_lines(result):
        print(line)
    print(f"results in {Path(ns.out)}/")
    return 0 if result.passed else 1


__all__ = [
    "RunResult",
    "ScenarioResult",
    "ScenarioRunError",
    "arun_scenario",
    "run_cli",
    "run_once",
    "run_scenario",
    "write_outputs",
]
