"""The control-law cases as the HIL runner runs them (test helper, not a test module).

One harness: the paper's cases are the scenario files (``hil/scenarios/*.yaml``; the control-only ones in
``hil/scenarios/control/``), run here in-process by :func:`shsts_rt.hil.runner.run_once` (the daemon's
loop against the lockstep PLC through the register encoding: the trajectory of the Modbus path to the
digit), and measured by ``hil/evaluate.py``, the figures ``shsts-rt hil bench`` reports. A test reads a
figure by its check name (``case.fig("fuel.overshoot_pct")``) and a trend column as an array; the few
figures no check names (a signed peak deviation, the lean/rich peaks) are read off the trend rows with
``shsts_rt.control.metrics``, the functions evaluate.py uses.

The controller-contract and envelope tests that ask the controller for what the daemon's operator
checks refuse (a rich setpoint pair, 9 L/min at 1 kg/s) run the bare controller instead:
:func:`settled_sim` (``control/sim.py``'s closed loop against the noise-free plant).
"""

from __future__ import annotations

import asyncio
import dataclasses
import functools
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np

from shsts_rt.hil import build, evaluate, runner
from shsts_rt.hil.scenario import Scenario, load_scenario

SCENARIOS = Path(__file__).resolve().parents[1] / "hil" / "scenarios"
PAPER_FUEL_LPM = 0.068 / 0.78 * 60.0  # 0.068 kg/s of kerosene at 780 kg/m^3 (the scenarios: 5.230769)
PAPER_AIR_KG_S = 1.0


@dataclasses.dataclass(frozen=True)
class Case:
    """One run of one scenario: its figures (``metrics.json``'s per-run object) and its trend rows."""

    scenario: Scenario
    run: str
    controller: str
    figures: Mapping[str, Any]
    rows: tuple[Mapping[str, Any], ...]

    def fig(self, metric: str) -> float:
        """A figure by its check name (``fuel.settling_time_s``). A time that never came (settling,
        recovery) is inf; any other undefined figure fails the test instead of passing a comparison."""
        v = evaluate.metric_value(self.figures, metric)
        if v is None:
            assert metric.endswith("_s"), f"{self.scenario.name} ({self.run}): {metric} is undefined"
            return float("inf")
        return v

    def col(self, name: str) -> np.ndarray:
        return np.asarray([r[name] for r in self.rows], dtype=float)

    @property
    def t(self) -> np.ndarray:
        return self.col("t_s")

    def limited(self, k: int) -> set[str]:
        return {x for x in str(self.rows[k]["limited"]).split(",") if x}

    def peak_dev_pct(self, channel: str, sp: float, t0: float) -> float:
        """The signed largest relative deviation of the actual flow from ``sp`` from ``t0`` on, %."""
        y = self.col("actual_fuel_lpm" if channel == "fuel" else "actual_air_kg_s")[self.t >= t0] / sp - 1.0
        return float(y[np.argmax(np.abs(y))] * 100.0)

    def lean_peak_pct(self, t0: float) -> float:
        return float(np.max(self.col("ratio_error_actual")[self.t >= t0]) * 100.0)

    def rich_peak_pct(self, t0: float) -> float:
        return float(-np.min(self.col("ratio_error_actual")[self.t >= t0]) * 100.0)


@functools.cache
def _load(name: str) -> Scenario:
    # the overrides are validated by the scenario tests and by the run itself (build.*_config_for);
    # validating them here again would cost more than the run's ticks
    return load_scenario(SCENARIOS / f"{name}.yaml", validate_overrides=False)


def scenario(name: str, control: Mapping[str, Any] | None = None) -> Scenario:
    """``hil/scenarios/<name>.yaml`` (``control/<x>`` for the control folder), with extra dotted
    ``control`` overrides on top of the file's (as a ``control:`` block in the file would add them)."""
    sc = _load(name)
    if control:
        sc = dataclasses.replace(sc, control={**sc.control, **control})
    return sc


@functools.cache
def _configs(name: str, run: str, control: tuple[tuple[str, Any], ...]) -> tuple[Any, Any]:
    """The run's plant and daemon configurations (frozen dataclasses), built once per run and shared by
    the controllers that run it: building them (YAML, validation) costs about as much as 100 ticks."""
    sc = scenario(name, dict(control))
    spec = sc.run(run)
    return build.plant_config_for(sc, spec), build.daemon_config_for(sc, spec)


@functools.cache
def _case(name: str, run: str | None, controller: str, control: tuple[tuple[str, Any], ...]) -> Case:
    sc = scenario(name, dict(control))
    spec = sc.run(run) if run is not None else sc.runs[0]
    ctl = spec.controller or controller  # a reference run keeps its controller (as the runner does)
    res = asyncio.run(
        runner.run_once(sc, spec, ctl, inprocess=True, configs=_configs(name, spec.name, control))
    )
    return Case(sc, spec.name, ctl, res.figures, tuple(res.rows))


def case(
    name: str, run: str | None = None, controller: str = "nsmpc", control: Mapping[str, Any] | None = None
) -> Case:
    """One run (default the first) of a scenario with ``controller``, in-process; cached per session."""
    return _case(name, run, controller, tuple(sorted((control or {}).items(), key=lambda kv: kv[0])))


def settled_sim(
    cfg: Any, name: str, start: tuple[float, float], sched: Any, duration_s: float, **plant: Any
) -> dict[str, Any]:
    """The bare controller ``name`` against the noise-free plant settled at ``start`` (fuel L/min, air
    kg/s), bumpless from the settle commands, 1 s ticks (``control/sim.py``); dotted plant overrides
    as keyword arguments with ``__`` for the dots."""
    from shsts_rt.control import build_controller
    from shsts_rt.control.sim import simulate

    plant_obj = nominal_plant(**plant)
    u0 = plant_obj.settle(*start)
    return simulate(plant_obj, build_controller(cfg, name), sched, duration_s, cfg.period_s, init_cmds=u0)


def nominal_plant(**replace: Any) -> Any:
    """``config/plant.yaml`` without sensor noise, seed 0 (dotted overrides with ``__`` for the dots)."""
    from shsts_rt import configutil
    from shsts_rt.sim.plant import Plant, load_plant_config

    cfg = load_plant_config().without_noise()
    for key, value in replace.items():
        cfg = configutil.replace_path(cfg, key.replace("__", "."), value)
    return Plant(cfg, seed=0)
