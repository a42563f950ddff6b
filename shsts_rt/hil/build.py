"""Turn a scenario run into the configuration objects the shipping code takes.

Plant overrides are dotted paths into :class:`shsts_rt.plant.config.PlantConfig` applied with
:func:`shsts_rt.configutil.replace_path` (so they are validated exactly like ``config/plant.yaml``);
control overrides likewise into the control configuration. Disturbances become plant
:class:`~shsts_rt.plant.config.Disturbance` entries: a disturbance is part of the plant, not of the loop.
"""

from __future__ import annotations

from typing import Any

from .. import configutil
from ..configutil import ConfigError, Problem
from .scenario import RunSpec, Scenario


def _apply(cfg: Any, overrides: dict[str, Any], where: str) -> tuple[Any, list[Problem]]:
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


def plant_config_for(sc: Scenario, run: RunSpec, base: Any | None = None) -> Any:
    """The plant configuration of one run: defaults, scenario overrides, run overrides, disturbances."""
    from ..plant.config import load_plant_config

    cfg = base if base is not None else load_plant_config()
    problems: list[Problem] = []
    cfg, p1 = _apply(cfg, dict(sc.plant), "plant")
    cfg, p2 = _apply(cfg, dict(run.plant), f"runs.{run.name}.plant")
    problems += p1 + p2
    if problems:
        raise ConfigError(problems, sc.source or sc.name)
    dist = sc.disturbances if run.disturbances is None else run.disturbances
    return cfg.with_disturbances(list(dist))


def _prefixed(overrides: dict[str, Any]) -> dict[str, Any]:
    return {f"control.{k}": v for k, v in overrides.items()}


def daemon_config_for(sc: Scenario, run: RunSpec, base: Any | None = None) -> Any:
    """The daemon configuration of one run: the shipping defaults (``config/shsts-rt.yaml``), with the
    scenario's and the run's ``control`` overrides applied under its ``control`` section."""
    cfg = base if base is not None else default_daemon_config()
    cfg, p1 = _apply(cfg, _prefixed(dict(sc.control)), "daemon")
    cfg, p2 = _apply(cfg, _prefixed(dict(run.control)), "daemon")
    if p1 or p2:
        raise ConfigError([_unprefix(p, run) for p in p1 + p2], sc.source or sc.name)
    return cfg


def _unprefix(p: Problem, run: RunSpec) -> Problem:
    return Problem(p.path.replace("daemon.control.", "control."), p.message)


def default_daemon_config() -> Any:
    """The configuration the shipping daemon starts with (``config/shsts-rt.yaml`` when present)."""
    from ..daemon.config import DEFAULT_CONFIG, DaemonConfig, load_daemon_config

    return load_daemon_config() if DEFAULT_CONFIG.exists() else DaemonConfig()


def override_problems(sc: Scenario) -> list[Problem]:
    """Every plant/control override of every run, tried against the default configurations."""
    problems: list[Problem] = []
    from ..plant.config import load_plant_config

    plant_base: Any = load_plant_config()
    control_base: Any = default_daemon_config()
    for i, run in enumerate(sc.runs):
        cfg, p = _apply(plant_base, dict(sc.plant), "plant")
        problems += p if i == 0 else []
        _, p = _apply(cfg, dict(run.plant), f"runs[{i}].plant")
        problems += p
        cfg, p = _apply(control_base, _prefixed(dict(sc.control)), "daemon")
        problems += (
            [Problem(x.path.replace("daemon.control.", "control."), x.message) for x in p] if i == 0 else []
        )
        _, p = _apply(cfg, _prefixed(dict(run.control)), "daemon")
        problems += [Problem(x.path.replace("daemon.control.", f"runs[{i}].control."), x.message) for x in p]
    return problems
