"""The daemon's configuration (``config/shsts-rt.yaml``) and the operator setpoints file
(``setpoints.yaml``), as frozen dataclasses built by :mod:`shsts_rt.configutil`.

``shsts-rt check-config FILE`` recognises the kind of file from its top-level keys (daemon configuration,
setpoints, register map, plant) and lists every problem with its key path.

State directory (setpoints, historian, operator socket): ``state_dir`` in the file if given, else
``$STATE_DIRECTORY`` (set by systemd's ``StateDirectory=``), else ``./state``.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import math
import os
import sys
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, ClassVar, Literal

from .. import configutil, paths
from ..configutil import ConfigError, Problem, rng
from ..control.config import ControlConfig  # the controllers' own configuration section
from ..units import afr_of  # re-exported: loop, operator and tests import it from here

DEFAULT_CONFIG = paths.default_file(paths.CONFIG_NAME)  # the packaged config/shsts-rt.yaml
DEFAULT_SETPOINTS = paths.default_file(paths.SETPOINTS_SEED_NAME)
SOCKET_NAME = "shsts-rt.sock"
SETPOINTS_NAME = "setpoints.yaml"
HISTORIAN_NAME = "historian.sqlite"


def _range_problems(key: str, r: tuple[float, float]) -> list[tuple[str, str]]:
    return [] if r[0] < r[1] else [(key, f"must be [low, high] with low < high, got {list(r)}")]


@dataclass(frozen=True)
class PlcSection:
    host: str = "127.0.0.1"
    port: int = field(default=5020, metadata=rng(gt=0, lt=65536))
    timeout_s: float = field(default=0.15, metadata=rng(gt=0, le=5))  # bounds every request and connect
    map: str = ""  # register map file; "" = the packaged plc.yaml; relative paths: relative to this file
    wait_at_start: bool = True  # False: exit 3 if the PLC is unreachable at start
    start_attempts: int = field(default=5, metadata=rng(ge=1))  # attempts (one per period) when not waiting


@dataclass(frozen=True)
class LoopSection:
    period_s: float = field(default=1.0, metadata=rng(gt=0, le=60))  # control period T (also the dt)
    tick_budget: float = field(default=0.8, metadata=rng(gt=0, lt=1))  # the I/O of a tick is cut at this x T
    overrun_fraction: float = field(default=0.5, metadata=rng(gt=0, le=1))  # lateness > this x T: overrun


@dataclass(frozen=True)
class QualitySection:
    """Per-input checks (reliability-and-safety.md §5.4): finite, in range, fresh, plausible rate, stuck."""

    # the channel model has one home (issue 10): the old quality copies are refused with where it lives
    MOVED_KEYS: ClassVar[dict[str, str]] = {
        "fuel_model_gain_lpm_per_v": "control.fuel.model.gain",
        "fuel_model_time_constants_s": "control.fuel.model.time_constants_s",
        "fuel_model_delay_s": "control.fuel.model.delay_s",
        "air_model_gain_kg_s2_per_v": "control.air.model.gain",
        "air_model_time_constants_s": "control.air.model.time_constants_s",
        "air_model_delay_s": "control.air.model.delay_s",
    }

    fuel_range_lpm: tuple[float, float] = (-0.5, 25.0)  # flowmeter span with margin
    air_range_kg_s: tuple[float, float] = (-0.05, 3.0)
    fuel_max_rate_lpm_s: float = field(default=15.0, metadata=rng(gt=0))  # |dy/dt| above this: spike
    air_max_rate_kg_s_s: float = field(default=1.5, metadata=rng(gt=0))
    stale_ticks: int = field(default=2, metadata=rng(ge=1))  # plc_cycle unchanged this many ticks: stale
    stuck_ticks: int = field(default=5, metadata=rng(ge=2))  # bit-identical value this many ticks ...
    stuck_min_cmd_change_v: float = field(default=0.2, metadata=rng(gt=0))  # ... while the command moved this
    # ticks before a command change can show in the reading: fuel 3 s flowmeter delay + ZOH/lag -> 4;
    # air 1 s delay + 0.5 s servo lag -> 2 (plant-and-control-notes.md §1-2)
    fuel_dead_ticks: int = field(default=4, metadata=rng(ge=0))
    air_dead_ticks: int = field(default=2, metadata=rng(ge=0))
    echo_lag_ticks: int = field(default=2, metadata=rng(ge=1))  # heartbeat_echo behind by more: alarm
    # air (integrating valve) stuck check: bit-identical readings while the applied commands imply at
    # least this much valve travel, k' * sum |u| * T over the commands beyond the dead time (quality.py)
    air_stuck_travel_kg_s: float = field(default=0.01, metadata=rng(gt=0))
    # residual monitor (quality.py): each reading against the channel's one model (control.fuel.model,
    # control.air.model: the same the controllers, predictor, envelope and guard read) driven by the
    # applied commands
    residual_check: bool = True
    fuel_residual_max_lpm: float = field(default=0.3, metadata=rng(gt=0))  # |residual - bias| above: fault
    air_residual_max_kg_s: float = field(default=0.1, metadata=rng(gt=0))
    residual_persist_ticks: int = field(default=3, metadata=rng(ge=1))  # ... for this many ticks in a row
    residual_bias_tau_s: float = field(default=120.0, metadata=rng(gt=0))  # fuel: slow bias adaptation
    air_observer_tau_s: float = field(default=5.0, metadata=rng(gt=0))  # air: PI observer double pole
    fuel_noise_max_lpm: float = field(default=0.2, metadata=rng(gt=0))  # RMS of residual steps over ...
    air_noise_max_kg_s: float = field(default=0.03, metadata=rng(gt=0))
    noise_window_ticks: int = field(default=6, metadata=rng(ge=3, le=100))  # ... this many ticks: noisy

    def check(self) -> list[tuple[str, str]]:
        return _range_problems("fuel_range_lpm", self.fuel_range_lpm) + _range_problems(
            "air_range_kg_s", self.air_range_kg_s
        )


@dataclass(frozen=True)
class FallbackSection:
    hold_ticks: int = field(default=3, metadata=rng(ge=0))  # hold the last outputs this many bad ticks
    recover_ticks: int = field(default=2, metadata=rng(ge=1))  # good ticks in a row before resuming
    safe_fuel_cmd_v: float = field(default=0.0, metadata=rng(ge=0, le=10))  # = the PLC's forced fallback
    safe_air_cmd_v: float = field(default=0.0, metadata=rng(ge=-10, le=10))  # 0 V: air valve holds
    # leave the safe state by itself once inputs are good again (opt-in): at most max_auto_recoveries per
    # window_s, then lockout until `shsts-rt set resume` (daemon/fallback.py)
    auto_recover: bool = False
    auto_reset_plc_watchdog: bool = False  # reset a PLC watchdog trip without an operator request
    max_auto_recoveries: int = field(default=3, metadata=rng(ge=0))
    window_s: float = field(default=3600.0, metadata=rng(gt=0))
    # fuel re-admission after resume / auto-recovery: the fuel reference rises from the measured flow at
    # this rate (never a step), never above what the measured air burns at control.envelope.afr_min
    resume_ramp_lpm_per_s: float = field(default=0.2, metadata=rng(gt=0))
    # second master: read back the holding registers each tick (one FC3 before the FC16) and compare
    readback_check: bool = True
    foreign_quiet_ticks: int = field(default=5, metadata=rng(ge=1))  # no foreign write this long: resume ok


@dataclass(frozen=True)
class LimitsSection:
    """The daemon's own last-line limits, after the controller (which owns the cross-limiting envelope)."""

    fuel_slew_v_per_tick: float = field(default=5.0, metadata=rng(gt=0))
    air_slew_v_per_tick: float = field(default=10.0, metadata=rng(gt=0))
    # measured AFR below this: fuel may not rise, air may not fall (an independent backstop behind the
    # controller's cross-limiting envelope, whose afr_min / density in control.envelope are used here too)
    afr_guard: float = field(default=13.5, metadata=rng(gt=0))
    guard_min_fuel_kg_s: float = field(default=0.002, metadata=rng(ge=0))  # below: no ratio to speak of


@dataclass(frozen=True)
class OperatorSection:
    socket: str = ""  # "" = $RUNTIME_DIRECTORY/shsts-rt.sock under systemd, else <state_dir>/shsts-rt.sock
    socket_mode: int = field(default=0o660, metadata=rng(ge=0, le=0o777))
    fuel_range_lpm: tuple[float, float] = (0.0, 15.0)
    air_range_kg_s: tuple[float, float] = (0.0, 2.0)
    afr_max: float = field(default=80.0, metadata=rng(gt=0))  # leanest accepted setpoint pair / target
    max_fuel_step_lpm: float = field(default=2.0, metadata=rng(gt=0))  # per change
    max_air_step_kg_s: float = field(default=0.5, metadata=rng(gt=0))
    # and as a rate: the sum of the accepted changes over the last 60 s of loop time (k x period_s)
    max_fuel_rate_lpm_per_min: float = field(default=4.0, metadata=rng(gt=0))
    max_air_rate_kg_s_per_min: float = field(default=1.0, metadata=rng(gt=0))
    max_manual_step_v: float = field(default=2.0, metadata=rng(gt=0))  # manual voltage vs current command
    max_connections: int = field(default=16, metadata=rng(ge=1, le=1024))  # more: a one-line refusal
    request_timeout_s: float = field(default=5.0, metadata=rng(gt=0, le=300))  # read request / write reply
    # first-start setpoints (before <state_dir>/setpoints.yaml exists); "" = the packaged setpoints.yaml
    setpoints_seed: str = ""

    def check(self) -> list[tuple[str, str]]:
        out = _range_problems("fuel_range_lpm", self.fuel_range_lpm)
        out += _range_problems("air_range_kg_s", self.air_range_kg_s)
        if self.socket_mode & 0o007:
            out.append(("socket_mode", f"must give no access to others (got {oct(self.socket_mode)})"))
        return out


@dataclass(frozen=True)
class EmulatorSection:
    """``run --emulator`` only: the in-process plant emulator."""

    plant: str = ""  # plant model file; "" = the packaged plant.yaml; relative paths: relative to this file


@dataclass(frozen=True)
class HistorianSection:
    enabled: bool = True
    file: str = HISTORIAN_NAME  # relative to the state directory
    synchronous: Literal["NORMAL", "FULL"] = "NORMAL"  # NORMAL: survives SIGKILL; FULL: also power loss
    retention_days: float = field(default=30.0, metadata=rng(ge=0))  # older rows pruned; 0 = keep all
    prune_interval_s: float = field(default=3600.0, metadata=rng(gt=0))  # pruning runs this often (thread)
    max_size_mb: float = field(default=0.0, metadata=rng(ge=0))  # database size cap; 0 = none (disk)


@dataclass(frozen=True)
class LogSection:
    format: Literal["auto", "json", "console"] = "auto"  # auto: json under systemd, console otherwise
    level: Literal["debug", "info", "warning", "error"] = "info"


@dataclass(frozen=True)
class DaemonConfig:
    plc: PlcSection = field(default_factory=PlcSection)
    loop: LoopSection = field(default_factory=LoopSection)
    quality: QualitySection = field(default_factory=QualitySection)
    fallback: FallbackSection = field(default_factory=FallbackSection)
    limits: LimitsSection = field(default_factory=LimitsSection)
    operator: OperatorSection = field(default_factory=OperatorSection)
    historian: HistorianSection = field(default_factory=HistorianSection)
    log: LogSection = field(default_factory=LogSection)
    control: ControlConfig = field(default_factory=ControlConfig)
    emulator: EmulatorSection = field(default_factory=EmulatorSection)
    state_dir: str = ""  # "" = $STATE_DIRECTORY, else ./state
    # a channel-model fragment (`shsts-rt identify` model.yaml: control: {fuel: {model: ...}, ...}) merged
    # over the control section; relative paths are relative to this file; "" = none
    model_file: str = ""
    # the file this came from: set by the loader, never a key of the file itself
    source: str = field(default="", compare=False, metadata={"internal": True})

    def state_path(self) -> Path:
        return resolve_state_dir(self.state_dir or None)

    def plc_map_path(self) -> Path:
        return paths.relative_to_config(self.plc.map, self.source, paths.PLC_MAP_NAME)

    def setpoints_seed_path(self) -> Path:
        return paths.relative_to_config(self.operator.setpoints_seed, self.source, paths.SETPOINTS_SEED_NAME)

    def plant_path(self) -> Path:
        return paths.relative_to_config(self.emulator.plant, self.source, paths.PLANT_NAME)


def resolve_state_dir(explicit: str | None = None) -> Path:
    """``explicit`` (--state-dir / config), else $STATE_DIRECTORY (systemd), else ./state."""
    if explicit:
        return Path(explicit)
    env = os.environ.get("STATE_DIRECTORY")
    if env:
        return Path(env.split(":")[0])
    return Path.cwd() / "state"


@dataclass(frozen=True)
class SetpointsFile:
    """``setpoints.yaml``: what the operator last set; read at start, rewritten atomically on each change."""

    fuel_lpm: float = field(metadata=rng(ge=0))
    air_kg_s: float = field(metadata=rng(ge=0))
    afr: float = field(default=14.7, metadata=rng(gt=0))
    fuel_mode: Literal["auto", "manual"] = "auto"
    air_mode: Literal["auto", "manual"] = "auto"


def load_daemon_config(path: str | Path | None = None) -> DaemonConfig:
    """Load and validate the daemon configuration (default: the packaged ``shsts-rt.yaml``; the daemon's
    search order is :func:`shsts_rt.paths.find_config`)."""
    p = Path(path) if path is not None else DEFAULT_CONFIG
    data = configutil.load_yaml(p)
    data = {} if data is None else data
    data = merge_model_file(data, p)
    given_twice = _period_given_twice(data)
    if given_twice:  # checked like a field error; the rest of the file is still validated
        data = copy.deepcopy(data)
        del data["control"]["period_s"]
    try:
        cfg = configutil.build(DaemonConfig, data, source=str(p))
    except ConfigError as exc:
        # cross-field rules still run on everything that parsed (bad fields at their defaults), so one
        # check-config lists every problem at once
        problems = given_twice + exc.problems
        partial = _lenient_build(data, exc.problems)
        if partial is not None:
            bad = [q.path for q in exc.problems]
            problems += [
                Problem(k, m)
                for k, m in cross_check(dataclasses.replace(partial, source=str(p)))
                if not any(_related(k, b) for b in bad)
            ]
        raise ConfigError(problems, str(p)) from None
    cfg = _derive_period(dataclasses.replace(cfg, source=str(p)))
    problems = given_twice + [Problem(k, m) for k, m in cross_check(cfg)]
    if problems:
        raise ConfigError(problems, str(p))
    return cfg


def _period_given_twice(data: Any) -> list[Problem]:
    """The control period is given once, as ``loop.period_s``; ``control.period_s`` derives from it."""
    ctl = data.get("control") if isinstance(data, dict) else None
    if isinstance(ctl, dict) and "period_s" in ctl:
        return [
            Problem(
                "control.period_s",
                "the period is given once, as loop.period_s (control.period_s follows it): remove this key"
                + (
                    f" and set loop.period_s: {ctl['period_s']}"
                    if ctl["period_s"] != _loop_period(data)
                    else ""
                ),
            )
        ]
    return []


def _loop_period(data: dict[str, Any]) -> Any:
    loop = data.get("loop")
    return loop.get("period_s", LoopSection.period_s) if isinstance(loop, dict) else LoopSection.period_s


def _derive_period(cfg: DaemonConfig) -> DaemonConfig:
    if hasattr(cfg.control, "period_s") and cfg.control.period_s != cfg.loop.period_s:
        return dataclasses.replace(cfg, control=dataclasses.replace(cfg.control, period_s=cfg.loop.period_s))
    return cfg


def _related(a: str, b: str) -> bool:
    """Key paths ``a`` and ``b`` are the same key, or one is inside the other."""
    a, b = a.split("[")[0], b.split("[")[0]
    return not a or not b or a == b or a.startswith(b + ".") or b.startswith(a + ".")


def _drop(data: Any, path: str) -> bool:
    """Remove the key at dotted ``path`` (up to its first list index) from nested dicts."""
    keys = [k for k in path.split("[")[0].split(".") if k]
    node = data
    for k in keys[:-1]:
        if not isinstance(node, dict) or not isinstance(node.get(k), dict):
            return False
        node = node[k]
    if keys and isinstance(node, dict) and keys[-1] in node:
        del node[keys[-1]]
        return True
    return False


def _lenient_build(data: Any, problems: list[Problem]) -> DaemonConfig | None:
    """The configuration with every key that has a problem left at its default (None if that fails)."""
    d = copy.deepcopy(data)
    for _ in range(5):
        if not any([_drop(d, q.path) for q in problems]):
            return None
        try:
            return _derive_period(configutil.build(DaemonConfig, d))
        except ConfigError as exc:
            problems = exc.problems
    return None


def model_file_path(model_file: str, config_path: str | Path) -> Path:
    mp = Path(model_file)
    return mp if mp.is_absolute() else Path(config_path).resolve().parent / mp


def load_model_fragment(path: str | Path) -> dict[str, Any]:
    """A ``model_file`` (``shsts-rt identify``'s model.yaml): its ``control`` mapping, validated on its own
    (ConfigError naming the fragment's keys and file)."""
    frag = configutil.load_yaml(path)
    if not isinstance(frag, dict) or set(frag) != {"control"} or not isinstance(frag["control"], dict):
        raise ConfigError([Problem("", "a model file holds exactly one mapping, control: {...}")], str(path))
    configutil.build(ControlConfig, frag["control"], source=str(path), path="control")
    return frag["control"]


def deep_merge(base: Any, over: Any) -> Any:
    """``over`` on top of ``base`` (mappings merged key by key, anything else replaced)."""
    if isinstance(base, dict) and isinstance(over, dict):
        out = dict(base)
        for k, v in over.items():
            out[k] = deep_merge(base.get(k), v)
        return out
    return over


def merge_model_file(data: Any, config_path: str | Path) -> Any:
    """The configuration mapping with its ``model_file`` fragment merged over ``control`` (if any)."""
    if not isinstance(data, dict) or not data.get("model_file") or not isinstance(data["model_file"], str):
        return data
    frag = load_model_fragment(model_file_path(data["model_file"], config_path))
    return {**data, "control": deep_merge(data.get("control") or {}, frag)}


def cross_check(cfg: DaemonConfig) -> list[tuple[str, str]]:
    """Rules across sections (their fields are already valid)."""
    out: list[tuple[str, str]] = []
    n = 4 if cfg.fallback.readback_check else 3  # connect + FC4 (+ FC3 read-back) + FC16
    if cfg.plc.timeout_s * n >= cfg.loop.period_s * cfg.loop.tick_budget:
        what = "connect + read + read-back + write" if n == 4 else "connect + read + write"
        out.append(
            (
                "plc.timeout_s",
                f"{what} ({n} x {cfg.plc.timeout_s:g} s) must fit in the tick budget "
                f"({cfg.loop.tick_budget:g} x {cfg.loop.period_s:g} s)",
            )
        )
    afr_min, _ = envelope(cfg)
    if cfg.operator.afr_max <= afr_min:
        out.append(("operator.afr_max", f"must exceed control.envelope.afr_min ({afr_min:g})"))
    if cfg.limits.afr_guard > afr_min:
        out.append(("limits.afr_guard", f"must not exceed control.envelope.afr_min ({afr_min:g})"))
    period = getattr(cfg.control, "period_s", cfg.loop.period_s)
    if abs(period - cfg.loop.period_s) > 1e-9:
        out.append(("control.period_s", f"must equal loop.period_s ({cfg.loop.period_s:g})"))
    for key, p in (
        ("plc.map", cfg.plc_map_path()),
        ("operator.setpoints_seed", cfg.setpoints_seed_path()),
        ("emulator.plant", cfg.plant_path()),
    ):
        if not p.is_file():
            out.append((key, f"file not found: {p}"))
    return out


def envelope(cfg: DaemonConfig) -> tuple[float, float]:
    """(afr_min, fuel density kg/L) from the controllers' envelope section."""
    env = getattr(cfg.control, "envelope", None)
    return (float(getattr(env, "afr_min", 14.0)), float(getattr(env, "fuel_density_kg_per_l", 0.78)))


def validate_setpoints(cfg: DaemonConfig, fuel_lpm: float, air_kg_s: float, afr: float) -> list[str]:
    """Bounds and AFR limits of a setpoint triple; one sentence per problem (empty: acceptable)."""
    op = cfg.operator
    afr_min, density = envelope(cfg)
    out = []
    for name, v, (lo, hi), unit in (
        ("fuel", fuel_lpm, op.fuel_range_lpm, "L/min"),
        ("air", air_kg_s, op.air_range_kg_s, "kg/s"),
    ):
        if not math.isfinite(v):
            out.append(f"{name} setpoint {v!r} is not a finite number")
        elif not lo <= v <= hi:
            out.append(f"{name} setpoint {v:g} {unit} is outside the allowed {lo:g} .. {hi:g} {unit}")
    if not math.isfinite(afr) or not afr_min <= afr <= op.afr_max:
        out.append(f"AFR target {afr!r} is outside the allowed {afr_min:g} .. {op.afr_max:g}")
    if not out:
        ratio = afr_of(fuel_lpm, air_kg_s, density)
        if ratio < afr_min:
            out.append(
                f"fuel {fuel_lpm:g} L/min with air {air_kg_s:g} kg/s is a rich mixture "
                f"(AFR {ratio:.2f} < minimum {afr_min:g})"
            )
    return out


# -- check-config ------------------------------------------------------------------------------------------
def _kind(data: Any) -> str:
    if isinstance(data, dict):
        if "input_registers" in data or "holding_registers" in data:
            return "plc"
        if "fuel_lpm" in data or "air_kg_s" in data:
            return "setpoints"
        if "fuel" in data and "air" in data and "plc" not in data and "loop" not in data:
            return "plant"
    return "daemon"


def check_file(path: str | Path, schemas: Mapping[str, type] | None = None) -> tuple[str, list[str]]:
    """Validate one configuration file of any kind; (kind, problem lines). Empty lines: valid.

    ``schemas``: the dataclasses of the kinds the daemon does not read itself (``{"plant": PlantConfig}``,
    the emulator's file, given by the CLI: the daemon does not import the simulator)."""
    p = Path(path)
    try:
        data = configutil.load_yaml(p)
    except ConfigError as exc:
        return "unknown", exc.lines()
    kind = _kind(data)
    try:
        if kind == "plc":
            from ..registers import PlcMapConfig

            configutil.build(PlcMapConfig, data, source=str(p))
        elif kind == "setpoints":
            sp = configutil.build(SetpointsFile, data, source=str(p))
            problems = validate_setpoints(DaemonConfig(), sp.fuel_lpm, sp.air_kg_s, sp.afr)
            if problems:
                return kind, [f"{p}: {m}" for m in problems]
        elif kind in (schemas or {}):
            configutil.build((schemas or {})[kind], data, source=str(p))
        elif kind == "plant":
            return kind, [
                f"{p}: a plant file; check it with `shsts-rt check-config` (the simulator's schema)"
            ]
        else:
            load_daemon_config(p)
    except ConfigError as exc:
        return kind, exc.lines()
    return kind, []


def check_config_cli(ns: argparse.Namespace, schemas: Mapping[str, type] | None = None) -> int:
    """``shsts-rt check-config [FILE]``: 0 valid, 2 with every problem listed on stderr. Without FILE: the
    daemon configuration ``run`` would use (paths.find_config)."""
    name = ns.file
    if name is None:
        path, how = paths.find_config(None)
        name = str(path)
        print(f"checking {name} ({how})")
    kind, lines = check_file(name, schemas)
    if lines:
        for line in lines:
            print(line, file=sys.stderr)
        print(f"{name}: {len(lines)} problem(s) in this {kind} file", file=sys.stderr)
        return 2
    print(f"{name}: valid {kind} configuration")
    return 0
