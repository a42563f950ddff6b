"""HIL scenario files (``hil/scenarios/*.yaml``): schema, loading and validation.

A scenario is one figure of the paper (plant-and-control-notes.md §7) as a reproducible experiment:
plant parameters and variations, the initial (settled) state, a setpoint schedule, disturbances and
emulator faults with their times, the controller and its parameter overrides, the noise seed, the
duration, and the acceptance checks (metric, limit). Everything is a frozen dataclass built with
:mod:`shsts_rt.configutil`, so a bad file is reported with the key path of every problem
(``checks[2].metric: unknown metric 'fuel.overshot_pct' ...``) before anything runs.

Schema (units in the key names; every key except ``duration_s`` and ``setpoints`` has a default)::

    name: fig7_air_disturbance        # default: the file stem; must equal it when given
    figure: "Fig. 7"                  # the paper figure it reproduces
    title: "..."                      # one line for plots and tables
    duration_s: 150                   # plant seconds (= ticks at the 1 s period)
    period_s: 1.0                     # control period (the paper: 1 s)
    seed: 7                           # plant noise seed
    controller: nsmpc                 # default controller; `hil run --controller` overrides it
    plant: {"air.noise_std_kg_s": 0.001}     # dotted overrides of config/plant.yaml (replace_path)
    control: {"coordinator.enabled": true}   # dotted overrides of the control configuration
    initial: {fuel_lpm: 5.23, air_kg_s: 1.0} # the plant starts settled at these actual flows
    setpoints:                        # schedule; each entry changes the named setpoints at t_s
      - {t_s: 0, fuel_lpm: 5.23, air_kg_s: 1.0, afr: 14.7}
    disturbances:                     # input-voltage offsets (plant Disturbance)
      - {channel: air, t_s: 50, offset_v: 0.1}          # until_s: null = stays on
    faults:                           # link/PLC faults (shsts_rt.sim.faults; Modbus path only)
      - {t_s: 80, kind: drop_connections}     # also: duration_s, value, fc
    runs:                             # variants drawn in the same figure (default: one run "main")
      - {name: coordinated, label: "with coordinator"}
      - {name: uncoordinated, label: "without", control: {"coordinator.enabled": false}}
    metrics: {steady_window_s: 20, band_pct: 2.0, coordination: true}
    #   also: step_t_s (the step to measure, default the largest change), oscillation_window_s (20)
    checks:                           # acceptance: metric (dotted, see METRIC_KEYS) against a limit
      - {metric: fuel.overshoot_pct, max: 1.0}
      - {metric: coordination.ratio_error_peak_pct, run: coordinated,
         max_factor_of: {run: uncoordinated, factor: 0.5}}
      - {metric: robustness.safe_entries, max: 0}     # robustness.*: every run, no option needed

A run's ``controller`` pins that run to one controller whatever ``--controller`` says (a *reference*
run, e.g. "without predictor" in Fig. 3); runs without it use the scenario's (or the command line's)
controller. A run's ``plant``/``control`` overrides are applied on top of the scenario's; its
``disturbances`` (when given) replace the scenario's.
"""

from __future__ import annotations

import dataclasses
import difflib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from .. import configutil
from ..configutil import ConfigError, Problem, rng
from ..paths import scenario_dir
from ..sim.faults import FAULT_NAMES, fault_problem
from ..sim.plant.config import Disturbance

DEFAULT_SCENARIO_DIR = scenario_dir()  # the packaged hil/scenarios

CHANNELS = ("fuel", "air")

#: Metric keys a check may name: ``<channel>.<key>`` for fuel/air, ``coordination.<key>``.
CHANNEL_METRIC_KEYS = (
    "iae",
    "ise",
    "itae",
    "iae_step",
    "iae_bound",
    "iae_over_bound",
    "overshoot_pct",
    "settling_time_s",
    "steady_state_error",
    "steady_state_band",
    "tv_input",
    "disturbance_peak_dev",
    "disturbance_recovery_s",
    # robustness (issue 11): limit cycle and noise transfer, from the actual flows and the commands
    "oscillation_pct",
    "cmd_oscillation_v",
    "actual_sigma",
)
COORDINATION_METRIC_KEYS = (
    "ratio_error_peak_pct",
    "ratio_error_iae",
    "rich_time_s",
    "ratio_error_measured_peak_pct",
    "ratio_error_measured_iae",
    "ratio_error_floor_pct",
    "follow_gain_air",
    "follow_gain_fuel",
)
#: ``robustness.<key>``: computed for every run (no option needed), from the actual flows and the
#: daemon's state column (issue 11 item 2).
ROBUSTNESS_METRIC_KEYS = (
    "rich_ticks",
    "rich_ticks_total",
    "afr_min_actual",
    "hold_entries",
    "safe_entries",
)
METRIC_KEYS = (
    tuple(f"{c}.{k}" for c in CHANNELS for k in CHANNEL_METRIC_KEYS)
    + tuple(f"coordination.{k}" for k in COORDINATION_METRIC_KEYS)
    + tuple(f"robustness.{k}" for k in ROBUSTNESS_METRIC_KEYS)
)

FAULT_KINDS = FAULT_NAMES  # the one fault vocabulary (shsts_rt.sim.faults), shared with the soak


@dataclass(frozen=True)
class InitialState:
    """Actual flows the plant is settled at before tick 0 (``plant.settle``), and the PLC's command
    registers preset to the voltages that hold them, so the daemon's bumpless start reads them."""

    fuel_lpm: float = field(default=0.0, metadata=rng(ge=0))
    air_kg_s: float = field(default=0.0, metadata=rng(ge=0))


@dataclass(frozen=True)
class SetpointChange:
    """At ``t_s`` the named setpoints change (omitted ones keep their value)."""

    t_s: float = field(metadata=rng(ge=0))
    fuel_lpm: float | None = field(default=None, metadata=rng(ge=0))
    air_kg_s: float | None = field(default=None, metadata=rng(ge=0))
    afr: float | None = field(default=None, metadata=rng(gt=0))

    def check(self) -> list[tuple[str, str]]:
        out = []
        if self.fuel_lpm is None and self.air_kg_s is None and self.afr is None:
            out.append(("", "changes nothing: give at least one of fuel_lpm, air_kg_s, afr"))
        return out


# A scheduled disturbance in a scenario is exactly the plant's own Disturbance (one definition, one
# validation): channel, t_s, offset_v, until_s.
DisturbanceSpec = Disturbance


@dataclass(frozen=True)
class FaultSpec:
    """Link/PLC fault ``kind`` (a name of :data:`shsts_rt.sim.faults.LINK_FAULTS`) at ``t_s``, for
    ``duration_s`` (None: until the end); only over Modbus (the in-process path refuses it); the proxy
    faults put a :class:`~shsts_rt.sim.faults.FaultProxy` in front of the emulator."""

    t_s: float = field(metadata=rng(ge=0))
    kind: str
    duration_s: float | None = field(default=None, metadata=rng(gt=0))
    value: float | None = None  # delay seconds, or the Modbus exception code
    fc: int | None = field(default=None, metadata=rng(ge=1, le=127))  # only this function code

    def check(self) -> list[tuple[str, str]]:
        problem = fault_problem(self.kind)
        return [("kind", problem)] if problem else []


@dataclass(frozen=True)
class RelativeLimit:
    """A limit taken from another run of the same scenario: ``factor × <run>.<metric>``."""

    run: str
    factor: float = 1.0
    metric: str | None = None  # default: the check's own metric


@dataclass(frozen=True)
class CheckSpec:
    """One acceptance check: ``value(metric) <= max`` and/or ``>= min`` (or relative to another run);
    ``strict: true`` makes both comparisons strict."""

    metric: str
    max: float | None = None
    min: float | None = None
    max_factor_of: RelativeLimit | None = None
    min_factor_of: RelativeLimit | None = None
    run: str | None = None  # default: the first run
    name: str | None = None  # default: derived from the metric and the run
    strict: bool = False  # True: value < max and value > min ("smaller than", "in the same direction")
    # A physical floor for the upper limit: the limit is never below this metric of the same run (e.g.
    # coordination.ratio_error_floor_pct, the AFR error no causal controller can avoid).
    limit_floor: str | None = None

    def check(self) -> list[tuple[str, str]]:
        out = []
        if self.metric not in METRIC_KEYS:
            close = difflib.get_close_matches(self.metric, METRIC_KEYS, n=1)
            hint = f" (did you mean {close[0]!r}?)" if close else f" (known: {', '.join(METRIC_KEYS)})"
            out.append(("metric", f"unknown metric {self.metric!r}{hint}"))
        if self.limit_floor is not None and self.limit_floor not in METRIC_KEYS:
            out.append(("limit_floor", f"unknown metric {self.limit_floor!r}"))
        for key in ("max_factor_of", "min_factor_of"):
            ref = getattr(self, key)
            if ref is not None and ref.metric is not None and ref.metric not in METRIC_KEYS:
                out.append((f"{key}.metric", f"unknown metric {ref.metric!r}"))
        if (
            self.max is None
            and self.min is None
            and self.max_factor_of is None
            and self.min_factor_of is None
        ):
            out.append(("", "has no limit: give max, min, max_factor_of or min_factor_of"))
        return out

    @property
    def label(self) -> str:
        if self.name:
            return self.name
        return self.metric if self.run is None else f"{self.run}: {self.metric}"


@dataclass(frozen=True)
class RunSpec:
    """One variant drawn in the scenario's figure (with/without predictor, a1 ±20 %, ±0.1 V, ...)."""

    name: str
    label: str = ""
    controller: str | None = None  # pins the run to this controller (a reference run)
    plant: dict[str, Any] = field(default_factory=dict)
    control: dict[str, Any] = field(default_factory=dict)
    disturbances: tuple[DisturbanceSpec, ...] | None = None

    @property
    def legend(self) -> str:
        return self.label or self.name


@dataclass(frozen=True)
class MetricOptions:
    """How the figures are measured (plant-and-control-notes.md §6)."""

    steady_window_s: float = field(default=20.0, metadata=rng(gt=0))  # final window for sse and band
    band_pct: float = field(default=2.0, metadata=rng(gt=0, lt=100))  # settling / recovery band, % of Δr or r
    coordination: bool = False  # compute the AFR (coordination) figures
    coordination_from_s: float = field(default=0.0, metadata=rng(ge=0))  # skip the start-up transient
    disturbance_window_s: float = field(default=40.0, metadata=rng(gt=0))  # follow-gain window
    # Signal for the step *shape* (overshoot, 2 % settling, IAE/bound): the flowmeter ``reading``, or
    # ``noise_free_reading`` = the actual flow delayed by the channel's measurement dead time, i.e. the
    # reading without its noise and quantisation. With sensor noise on (the experiment figures), max(y) - r
    # on the raw reading is a noise statistic (3 sigma of 0.003 L/min is 0.9 % of a 1 L/min step), not an
    # overshoot; the accuracy band and the steady-state error stay on the raw reading.
    step_signal: Literal["reading", "noise_free_reading"] = "reading"
    # The step the step-shape figures measure: the setpoint change at this time (a channel without a
    # change then has no step figures); default (null) the channel's largest change. Robustness load
    # programmes start from rest, so their largest change is the start, not the 65 -> 100 % step.
    step_t_s: float | None = field(default=None, metadata=rng(ge=0))
    # Limit-cycle figures (oscillation_pct, cmd_oscillation_v): the last oscillation_window_s of every
    # hold-constant window (no setpoint change, disturbance start or end) at least 1.5 x as long.
    oscillation_window_s: float = field(default=20.0, metadata=rng(gt=0))


@dataclass(frozen=True)
class PlotSpec:
    """Figure layout: ``flows`` (each channel against its setpoint, commands underneath) or
    ``coordination`` (fuel × AFR against air on one axis, as the paper's Figs 6-8)."""

    layout: Literal["flows", "coordination"] = "flows"
    channels: tuple[Literal["fuel", "air"], ...] = ("fuel", "air")
    fuel_times_afr: bool = True  # coordination layout: draw fuel mass flow × AFR (Fig. 6-8); Fig. 12 not


@dataclass(frozen=True)
class Scenario:
    duration_s: float = field(metadata=rng(gt=0, le=86400))
    setpoints: tuple[SetpointChange, ...]
    name: str = ""
    figure: str = ""
    title: str = ""
    period_s: float = field(default=1.0, metadata=rng(gt=0))
    seed: int = 0
    controller: str = "nsmpc"
    plant: dict[str, Any] = field(default_factory=dict)
    control: dict[str, Any] = field(default_factory=dict)
    initial: InitialState = field(default_factory=InitialState)
    disturbances: tuple[DisturbanceSpec, ...] = ()
    faults: tuple[FaultSpec, ...] = ()
    runs: tuple[RunSpec, ...] = (RunSpec(name="main"),)
    metrics: MetricOptions = field(default_factory=MetricOptions)
    checks: tuple[CheckSpec, ...] = ()
    plot: PlotSpec = field(default_factory=PlotSpec)
    source: str = field(default="", init=False, compare=False)  # the file (set by load_scenario)

    @property
    def ticks(self) -> int:
        return int(round(self.duration_s / self.period_s))

    def run(self, name: str) -> RunSpec:
        for r in self.runs:
            if r.name == name:
                return r
        raise KeyError(name)

    def check(self) -> list[tuple[str, str]]:
        out: list[tuple[str, str]] = []
        if not self.setpoints:
            out.append(("setpoints", "must have at least one entry"))
        elif self.setpoints[0].t_s != 0:
            out.append(("setpoints[0].t_s", "the first setpoint entry must be at t_s 0"))
        else:
            first = self.setpoints[0]
            if first.fuel_lpm is None or first.air_kg_s is None:
                out.append(("setpoints[0]", "the first entry must give both fuel_lpm and air_kg_s"))
        times = [s.t_s for s in self.setpoints]
        if times != sorted(times):
            out.append(("setpoints", "entries must be in time order"))
        for i, s in enumerate(self.setpoints):
            if s.t_s >= self.duration_s:
                out.append(
                    (f"setpoints[{i}].t_s", f"is at or after the end of the run ({self.duration_s} s)")
                )
        for i, d in enumerate(self.disturbances):
            if d.t_s >= self.duration_s:
                out.append(
                    (f"disturbances[{i}].t_s", f"is at or after the end of the run ({self.duration_s} s)")
                )
        for i, f in enumerate(self.faults):
            if f.t_s >= self.duration_s:
                out.append((f"faults[{i}].t_s", f"is at or after the end of the run ({self.duration_s} s)"))
        if abs(self.duration_s / self.period_s - round(self.duration_s / self.period_s)) > 1e-9:
            out.append(("duration_s", f"must be a whole number of periods ({self.period_s} s)"))
        if not self.runs:
            out.append(("runs", "must have at least one run"))
        names = [r.name for r in self.runs]
        for i, n in enumerate(names):
            if names.index(n) != i:
                out.append((f"runs[{i}].name", f"duplicate run name {n!r}"))
            if not n or not n.replace("_", "").replace("-", "").isalnum():
                out.append((f"runs[{i}].name", f"must be a simple identifier, got {n!r}"))
        for i, c in enumerate(self.checks):
            for key, run in (
                ("run", c.run),
                ("max_factor_of.run", _ref_run(c.max_factor_of)),
                ("min_factor_of.run", _ref_run(c.min_factor_of)),
            ):
                if run is not None and run not in names:
                    out.append((f"checks[{i}].{key}", f"unknown run {run!r} (runs: {', '.join(names)})"))
            if c.metric.startswith("coordination.") and not self.metrics.coordination:
                out.append(
                    (f"checks[{i}].metric", "is a coordination metric: set metrics.coordination: true")
                )
        if self.metrics.step_t_s is not None and not any(
            abs(s.t_s - self.metrics.step_t_s) < 1e-9 for s in self.setpoints
        ):
            out.append(("metrics.step_t_s", f"no setpoint change at {self.metrics.step_t_s:g} s"))
        if self.metrics.coordination:
            afr = [s.afr for s in self.setpoints if s.afr is not None]
            if not afr:
                out.append(("setpoints[0].afr", "metrics.coordination needs a target afr in the schedule"))
        return out


def _ref_run(ref: RelativeLimit | None) -> str | None:
    return None if ref is None else ref.run


def load_scenario(
    path: str | Path,
    *,
    controller_names: tuple[str, ...] | None = None,
    validate_overrides: bool = True,
) -> Scenario:
    """Load and validate one scenario file; raise :class:`ConfigError` listing every problem.

    ``controller_names`` (default: the control package's ``CONTROLLER_NAMES`` when it is importable)
    checks the controller keys; ``validate_overrides`` applies every plant/control override to the
    default configurations now, so a misspelt parameter is reported before the run starts.
    """
    p = Path(path)
    data = configutil.load_yaml(p)
    if data is None:
        data = {}
    problems: list[Problem] = []
    raw = data if isinstance(data, dict) else {}
    name = raw.get("name")
    if isinstance(name, str) and name and name != p.stem:
        problems.append(Problem("name", f"must equal the file name {p.stem!r}, got {name!r}"))
    names = controller_names if controller_names is not None else _controller_names()
    if names is not None:
        ctl = raw.get("controller", "nsmpc")
        if isinstance(ctl, str) and ctl not in names:
            problems.append(Problem("controller", f"unknown controller {ctl!r} (known: {', '.join(names)})"))
        runs = raw.get("runs")
        for i, r in enumerate(runs if isinstance(runs, list) else []):
            ctl = r.get("controller") if isinstance(r, dict) else None
            if isinstance(ctl, str) and ctl not in names:
                problems.append(
                    Problem(
                        f"runs[{i}].controller", f"unknown controller {ctl!r} (known: {', '.join(names)})"
                    )
                )
    try:
        sc = configutil.build(Scenario, data, source=str(p))
    except ConfigError as exc:
        raise ConfigError(exc.problems + problems, str(p)) from None
    if validate_overrides and not problems:
        problems.extend(override_problems(sc))
    if problems:
        raise ConfigError(problems, str(p))
    sc = dataclasses.replace(sc, name=sc.name or p.stem)
    object.__setattr__(sc, "source", str(p))  # not a YAML key: init=False
    return sc


def scenario_paths(folder: str | Path | None = None) -> list[Path]:
    """Every ``*.yaml`` in the scenario folder, sorted by name."""
    d = Path(folder) if folder is not None else DEFAULT_SCENARIO_DIR
    if not d.is_dir():
        raise ConfigError([Problem("", "is not a folder")], str(d))
    return sorted(d.glob("*.yaml"), key=_natural)


def _natural(p: Path) -> list[Any]:
    """fig3 < fig10: digit runs compare as numbers."""
    import re

    return [int(tok) if tok.isdigit() else tok for tok in re.split(r"(\d+)", p.stem)]


def _controller_names() -> tuple[str, ...]:
    from ..control.config import CONTROLLER_NAMES

    return tuple(CONTROLLER_NAMES)


# -- plant / control overrides, tried against the default configurations ------------------------------
def apply_overrides(cfg: Any, overrides: dict[str, Any], where: str) -> tuple[Any, list[Problem]]:
    """Apply ``{dotted.path: value}`` one by one; collect a problem (with the scenario key) per failure."""
    problems: list[Problem] = []
    for dotted, value in overrides.items():
        key = f"{where}.{dotted}"
        try:
            cfg = configutil.replace_path(cfg, dotted, value)
        except ConfigError as exc:
            for p in exc.problems:
                problems.append(Problem(key, p.message if p.path == dotted else f"{p.path}: {p.message}"))
        except (KeyError, TypeError):
            problems.append(Problem(key, f"no such parameter {dotted!r} in the {where} configuration"))
    return cfg, problems


def prefixed_control(overrides: dict[str, Any]) -> dict[str, Any]:
    return {f"control.{k}": v for k, v in overrides.items()}


def unprefixed(p: Problem, run: RunSpec) -> Problem:
    return Problem(p.path.replace("daemon.control.", "control."), p.message)


def default_daemon_config() -> Any:
    """The configuration the shipping daemon starts with (``config/shsts-rt.yaml`` when present)."""
    from ..daemon.config import DEFAULT_CONFIG, DaemonConfig, load_daemon_config

    return load_daemon_config() if DEFAULT_CONFIG.exists() else DaemonConfig()


def override_problems(sc: Scenario) -> list[Problem]:
    """Every plant/control override of every run, tried against the default configurations."""
    problems: list[Problem] = []
    from ..sim.plant.config import load_plant_config

    plant_base: Any = load_plant_config()
    control_base: Any = default_daemon_config()
    for i, run in enumerate(sc.runs):
        cfg, p = apply_overrides(plant_base, dict(sc.plant), "plant")
        problems += p if i == 0 else []
        _, p = apply_overrides(cfg, dict(run.plant), f"runs[{i}].plant")
        problems += p
        cfg, p = apply_overrides(control_base, prefixed_control(dict(sc.control)), "daemon")
        problems += (
            [Problem(x.path.replace("daemon.control.", "control."), x.message) for x in p] if i == 0 else []
        )
        _, p = apply_overrides(cfg, prefixed_control(dict(run.control)), "daemon")
        problems += [Problem(x.path.replace("daemon.control.", f"runs[{i}].control."), x.message) for x in p]
    return problems
