"""Pure control algorithms (no I/O, no asyncio, dt passed in): NSMPC per channel, the fuzzy-PI
cross-coupling coordinator, the baselines and the combustion cross-limiting envelope.

``build_controller(cfg, name)`` gives a RigController (api.py) for any of CONTROLLER_NAMES.
"""

from __future__ import annotations

from .api import ControlOutput, InputError, Measurements, RigController, Setpoints
from .config import CONTROLLER_NAMES, ControlConfig, build_control_config, load_control_config

__all__ = [
    "CONTROLLER_NAMES",
    "ControlConfig",
    "ControlOutput",
    "InputError",
    "Measurements",
    "RigController",
    "Setpoints",
    "build_control_config",
    "build_controller",
    "load_control_config",
]


def build_controller(cfg: ControlConfig | None = None, name: str | None = None) -> RigController:
    """A fresh rig controller. ``name`` None -> ``cfg.default``; an unknown name -> ValueError."""
    from .baselines import pi_channels
    from .nsmpc import NsmpcChannel
    from .twochannel import TwoChannelController

    cfg = cfg if cfg is not None else ControlConfig()
    name = cfg.default if name is None else name
    dt = cfg.period_s
    if name == "nsmpc":
        return TwoChannelController(
            name,
            cfg,
            NsmpcChannel("fuel", cfg.fuel, dt),
            NsmpcChannel("air", cfg.air, dt),
            coordinated=cfg.coordinator.enabled,
        )
    if name == "nsmpc_nopred":
        return TwoChannelController(
            name,
            cfg,
            NsmpcChannel("fuel", cfg.fuel, dt, predictor="none"),
            NsmpcChannel("air", cfg.air, dt, predictor="none"),
            coordinated=cfg.coordinator.enabled,
        )
    if name in ("pi", "smith_pi"):  # the air's trajectory feed-forward is in PiChannel (fair baselines)
        f, a = pi_channels(cfg, smith=name == "smith_pi")
        return TwoChannelController(name, cfg, f, a, coordinated=False, feedforward=False)
    if name == "ratio":
        f, a = pi_channels(cfg, smith=False)
        return TwoChannelController(name, cfg, f, a, coordinated=False, mode="ratio", feedforward=False)
    if name == "lmpc":
        from .lmpc import LinearMpc  # needs the [mpc] extra (daqp); a clear error names it

        return LinearMpc(name, cfg)
    raise ValueError(f"unknown controller {name!r} (choices: {', '.join(CONTROLLER_NAMES)})")
