"""The operator-socket requests ``shsts-rt identify`` needs, answered inside the daemon (on the control
loop's event loop, so they never race a tick). Wired in by shsts_rt/daemon/operator.py:

* ``{"cmd": "last-tick"}``: the last tick's record (reading, command, state, modes, ``limited``,
  alarms), what the live test follows tick by tick;
* ``{"cmd": "model"}``: the running channel models, the envelope's afr_min and density, the command
  ranges and the manual-step limit (what the live test must stay inside);
* ``{"cmd": "load-model", "path": P}``: merge the model fragment P (``identify``'s model.yaml) over the
  running control configuration, validate it, build a fresh controller of the same kind and re-initialise
  it bumplessly from what the actuators have at the next tick (``ControlLoop._reinit_pending``: the same
  path the loop takes after a PLC reconnect). Refused (nothing changed) with the reason on any problem.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

from .. import configutil
from ..configutil import ConfigError

if TYPE_CHECKING:
    from ..daemon.loop import ControlLoop

REQUESTS: dict[str, frozenset[str]] = {
    "last-tick": frozenset({"cmd"}),
    "model": frozenset({"cmd"}),
    "load-model": frozenset({"cmd", "path"}),
}
TICK_KEYS = (
    "k",
    "t",
    "state",
    "mode_fuel",
    "mode_air",
    "sp_fuel_lpm",
    "sp_air_kg_s",
    "sp_afr",
    "fuel_lpm",
    "air_kg_s",
    "q_fuel",
    "q_air",
    "link",
    "written",
    "fuel_cmd_v",
    "air_cmd_v",
    "limited",
    "alarms",
)


def _num(v: Any) -> Any:
    if isinstance(v, float) and not math.isfinite(v):
        return None
    return v


def handle(loop: ControlLoop, req: dict[str, Any]) -> dict[str, Any]:
    cmd = req.get("cmd")
    if cmd == "last-tick":
        r = loop.last_record
        if not r:
            return {"ok": False, "message": "refused: no tick has completed yet"}
        return {"ok": True, "message": "last tick", "tick": {k: _num(r.get(k)) for k in TICK_KEYS}}
    if cmd == "model":
        return {"ok": True, "message": "running model", "model": running_model(loop)}
    if cmd == "load-model":
        return load_model(loop, req.get("path"))
    return {"ok": False, "message": f"refused: unknown command {cmd!r}"}


def running_model(loop: ControlLoop) -> dict[str, Any]:
    from ..daemon.config import envelope

    c = loop.cfg.control
    afr_min, density = envelope(loop.cfg)
    return {
        "fuel": configutil.to_dict(c.fuel.model),
        "air": configutil.to_dict(c.air.model),
        "fuel_predictor": configutil.to_dict(c.fuel.predictor),
        "period_s": loop.period_s,
        "afr_min": afr_min,
        "density_kg_l": density,
        "controller": getattr(loop.controller, "name", type(loop.controller).__name__),
        "fuel_cmd_range_v": list(loop.regmap.limits("fuel_cmd")),
        "air_cmd_range_v": list(loop.regmap.limits("air_cmd")),
        "max_manual_step_v": loop.cfg.operator.max_manual_step_v,
        "model_file": loop.cfg.model_file,
        "config": loop.cfg.source,
    }


def load_model(loop: ControlLoop, path: Any) -> dict[str, Any]:
    from ..control import CONTROLLER_NAMES, build_controller
    from ..control.config import ControlConfig
    from ..daemon.config import deep_merge, load_model_fragment, model_file_path

    if not isinstance(path, str) or not path:
        return {"ok": False, "message": "refused: load-model needs the model file's path"}
    p = Path(path)
    if not p.is_absolute():
        return {"ok": False, "message": f"refused: the model file path must be absolute, got {path!r}"}
    name = getattr(loop.controller, "name", None)
    if name not in CONTROLLER_NAMES:
        return {"ok": False, "message": f"refused: the running controller {name!r} cannot be rebuilt"}
    try:
        frag = load_model_fragment(p)
        merged = deep_merge(configutil.to_dict(loop.cfg.control), frag)
        new_control = configutil.build(ControlConfig, merged, source=str(p), path="control")
        controller = build_controller(new_control, name)
    except ConfigError as exc:
        return {"ok": False, "message": "refused: " + "; ".join(exc.lines())}
    except ValueError as exc:
        return {"ok": False, "message": f"refused: {exc}"}
    old = loop.cfg.control
    loop.cfg = dataclasses.replace(loop.cfg, control=new_control)
    loop.controller = controller
    loop._reinit_pending = True  # bumpless: initialise from the actuators' commands at the next tick
    _rebuild_quality(loop, new_control)
    kept = (
        bool(loop.cfg.model_file)
        and bool(loop.cfg.source)
        and (model_file_path(loop.cfg.model_file, loop.cfg.source).resolve() == p.resolve())
    )
    changes = []
    for ch in ("fuel", "air"):
        a, b = getattr(old, ch).model, getattr(new_control, ch).model
        if a != b:
            changes.append(f"{ch} gain {a.gain:.4g} -> {b.gain:.4g}, delay {a.delay_s:g} -> {b.delay_s:g} s")
    loop.log.info("model loaded", path=str(p), changes=changes, controller=name, persistent=kept)
    persist = (
        "kept across restarts (model_file)"
        if kept
        else f"not kept across restarts: set model_file: {p} in the daemon configuration"
    )
    return {
        "ok": True,
        "message": f"accepted: model {p} loaded ({'; '.join(changes) or 'no model change'}), "
        f"{name} re-initialised bumplessly; {persist}",
    }


def _rebuild_quality(loop: ControlLoop, control: Any) -> None:
    """The residual monitor and the stuck checks read the channel model too: rebuild them on the new one
    (their models re-learn from the next readings, as after an operator reset); the PLC-freshness count
    carries over. Two layouts of the quality configuration are handled: the models read from
    ``control.<ch>.model`` (``InputQuality(cfg, period, control)``), or the older copies in
    ``quality.*_model_*`` (updated here from the new models)."""
    import inspect

    from ..daemon.quality import InputQuality

    old_q = loop.quality
    q_cfg = loop.cfg.quality
    if "control" in inspect.signature(InputQuality).parameters:
        new_q = InputQuality(q_cfg, loop.cfg.loop.period_s, control)  # type: ignore[call-arg]
    else:
        keys = {
            "fuel_model_gain_lpm_per_v": control.fuel.model.gain,
            "fuel_model_time_constants_s": tuple(control.fuel.model.time_constants_s),
            "fuel_model_delay_s": control.fuel.model.delay_s,
            "air_model_gain_kg_s2_per_v": control.air.model.gain,
            "air_model_time_constants_s": tuple(control.air.model.time_constants_s),
            "air_model_delay_s": control.air.model.delay_s,
        }
        present = {f.name for f in dataclasses.fields(q_cfg)}
        q_cfg = dataclasses.replace(q_cfg, **{k: v for k, v in keys.items() if k in present})
        loop.cfg = dataclasses.replace(loop.cfg, quality=q_cfg)
        new_q = InputQuality(q_cfg, loop.cfg.loop.period_s)
    for attr in ("_last_cycle", "cycle_unchanged"):
        if hasattr(old_q, attr):
            setattr(new_q, attr, getattr(old_q, attr))
    loop.quality = new_q
