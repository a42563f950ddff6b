"""Turn a scenario run into the configuration objects the shipping code takes.

Plant overrides are dotted paths into :class:`shsts_rt.sim.plant.config.PlantConfig` applied with
:func:`shsts_rt.configutil.replace_path` (so they are validated exactly like ``config/plant.yaml``);
control overrides likewise into the control configuration. Disturbances become plant
:class:`~shsts_rt.sim.plant.config.Disturbance` entries: a disturbance is part of the plant, not of the loop.
"""

from __future__ import annotations

from typing import Any

from ..configutil import ConfigError, Problem
from .scenario import RunSpec, Scenario, apply_overrides, default_daemon_config, prefixed_control, unprefixed


def plant_config_for(sc: Scenario, run: RunSpec, base: Any | None = None) -> Any:
    """The plant configuration of one run: defaults, scenario overrides, run overrides, disturbances."""
    from ..sim.plant.config import load_plant_config

    cfg = base if base is not None else load_plant_config()
    problems: list[Problem] = []
    cfg, p1 = apply_overrides(cfg, dict(sc.plant), "plant")
    cfg, p2 = apply_overrides(cfg, dict(run.plant), f"runs.{run.name}.plant")
    problems += p1 + p2
    if problems:
        raise ConfigError(problems, sc.source or sc.name)
    dist = sc.disturbances if run.disturbances is None else run.disturbances
    return cfg.with_disturbances(list(dist))


def daemon_config_for(sc: Scenario, run: RunSpec, base: Any | None = None) -> Any:
    """The daemon configuration of one run: the shipping defaults (``config/shsts-rt.yaml``), with the
    scenario's and the run's ``control`` overrides applied under its ``control`` section."""
    cfg = base if base is not None else default_daemon_config()
    cfg, p1 = apply_overrides(cfg, prefixed_control(dict(sc.control)), "daemon")
    cfg, p2 = apply_overrides(cfg, prefixed_control(dict(run.control)), "daemon")
    if p1 or p2:
        raise ConfigError([unprefixed(p, run) for p in p1 + p2], sc.source or sc.name)
    return cfg
