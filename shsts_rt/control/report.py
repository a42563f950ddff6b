"""The issue-3 acceptance cases, closed loop in-process, and the measured table for docs/control.md.

    .venv/bin/python -m shsts_rt.control.report     # markdown table, every case x controller

(control/ is pure: no argparse/json/sys here; the HIL bench has the JSON output.)

Each case starts the plant settled at its operating point (``Plant.settle``), initialises the controller
bumplessly from the settle commands, and runs in 1 s ticks (``sim.simulate``). Metric conventions
(decisions): single-channel step and disturbance metrics are computed on the flowmeter reading with
sensor noise off (deterministic; the reading is the delayed actual flow, so overshoot and settling are
the actual flow's, shifted by the dead time); the air "inside +-2.5 g/s" check runs with the plant's
default sensor noise on and is evaluated on the actual air flow (what the combustor sees) and, for
information, on the noisy reading; coordination metrics use the actual flows entering the combustor.
The fuel-step runs keep the air at 1 kg/s (the envelope allows no fuel without air). The cases are the
paper's, so they run as the HIL paper scenarios do: with the identified model's envelope margins
(``config.identified``); the default, unidentified configuration is measured by the robustness campaign.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import numpy as np

from .. import configutil
from . import metrics as M
from .api import Setpoints
from .config import CONTROLLER_NAMES, ControlConfig, identified
from .sim import simulate

PAPER_FUEL_LPM = 0.068 / 0.78 * 60.0  # 0.068 kg/s of kerosene at 780 kg/m^3 = 5.2308 L/min
PAPER_AIR_KG_S = 1.0


def _plant(noise: bool = False, **replace: Any) -> Any:
    from ..sim.plant import (  # plant/ is pure too; imported lazily to keep control light
        Plant,
        load_plant_config,
    )

    cfg = load_plant_config()
    if not noise:
        cfg = cfg.without_noise()
    for key, value in replace.items():
        cfg = configutil.replace_path(cfg, key.replace("__", "."), value)
    return Plant(cfg, seed=0)


def _dist(channel: str, offset_v: float, t_s: float = 50.0) -> list[dict[str, Any]]:
    return [{"channel": channel, "t_s": t_s, "offset_v": offset_v}]


def _controller(cfg: ControlConfig, name: str, coordinated: bool = True) -> Any:
    from . import build_controller

    if not coordinated:
        cfg = dataclasses.replace(cfg, coordinator=dataclasses.replace(cfg.coordinator, enabled=False))
    return build_controller(cfg, name)


def _run(
    cfg: ControlConfig,
    name: str,
    plant: Any,
    start: tuple[float, float],
    sched: Any,
    duration: float,
    coordinated: bool = True,
) -> dict[str, Any]:
    u0 = plant.settle(*start)
    ctl = _controller(cfg, name, coordinated)
    return simulate(plant, ctl, sched, duration, cfg.period_s, init_cmds=u0)


# ------------------------------------------------------------------------------------------------ cases
def fuel_step(cfg: ControlConfig, name: str, a1_scale: float = 1.0) -> dict[str, float]:
    """Fig. 3/4: fuel 0 -> 1 L/min at t = 5 s (air held at 1 kg/s); 80 s."""
    plant = _plant(fuel__a1_scale=a1_scale)
    t0 = 5.0
    sched = [(0.0, Setpoints(0.0, 1.0)), (t0, Setpoints(1.0, 1.0))]
    r = _run(cfg, name, plant, (0.0, 1.0), sched, 80.0)
    t, y, sp = r["t"], r["fuel_meas"], r["fuel_sp"]
    yf = M.final_value(t, y)
    theta = plant.cfg.fuel.delay_s
    out = {
        "overshoot_pct": M.overshoot_pct(t, y, 0.0, 1.0, t0),
        "settling_s": M.settling_time(t, y, 1.0, 0.02, t0),
        "sse": M.steady_state_error(t, sp, y),
        "iae": M.iae(t, sp, y, t0),
        "iae_bound": M.dead_time_iae_bound(1.0, theta, cfg.period_s),
        "tv": M.total_variation(r["fuel_cmd"]),
        "final": yf,
    }
    out["iae_ratio"] = out["iae"] / out["iae_bound"]
    return out


def fuel_disturbance(cfg: ControlConfig, name: str, offset_v: float) -> dict[str, float]:
    """Fig. 5: at 1 L/min, offset_v on the inverter input at t = 50 s; recovery into +-2 % (0.02 L/min)."""
    plant = _plant(disturbances=_dist("fuel", offset_v))
    r = _run(cfg, name, plant, (1.0, 1.0), Setpoints(1.0, 1.0), 120.0)
    t, y = r["t"], r["fuel_meas"]
    return {
        "recovery_s": M.settling_time(t, y, 1.0, 0.02, 50.0),
        "peak_dev": float(np.max(np.abs(y[t >= 50] - 1.0))),
        "iae": M.iae(t, r["fuel_sp"], y, 50.0),
        "sse": M.steady_state_error(t, r["fuel_sp"], y),
    }


def air_step(cfg: ControlConfig, name: str, noise: bool = False) -> dict[str, float]:
    """Fig. 11: air 0.8 -> 1.0 kg/s at t = 5 s (no fuel); 100 s. With noise: the +-2.5 g/s band after 40 s."""
    plant = _plant(noise=noise)
    t0 = 5.0
    sched = [(0.0, Setpoints(0.0, 0.8)), (t0, Setpoints(0.0, 1.0))]
    r = _run(cfg, name, plant, (0.0, 0.8), sched, 100.0)
    t, y, sp = r["t"], r["air_meas"], r["air_sp"]
    late = t >= 40.0
    out = {
        "overshoot_pct": M.overshoot_pct(t, y, 0.8, 1.0, t0),
        "settling_s": M.settling_time(t, y, 1.0, 0.02 * 0.2, t0),
        "sse": M.steady_state_error(t, sp, y),
        "iae": M.iae(t, sp, y, t0),
        "iae_bound": M.dead_time_iae_bound(0.2, plant.cfg.air.delay_s, cfg.period_s),
        "band_act_g_s": float(np.max(np.abs(r["air_act"][late] - 1.0)) * 1000.0),
        "band_meas_g_s": float(np.max(np.abs(y[late] - 1.0)) * 1000.0),
        "tv": M.total_variation(r["air_cmd"]),
    }
    out["iae_ratio"] = out["iae"] / out["iae_bound"]
    return out


def air_disturbance(cfg: ControlConfig, name: str, offset_v: float = 0.1) -> dict[str, float]:
    """+0.1 V on the servo-amplifier input at t = 50 s at 1 kg/s; recovery into +-2 % (0.02 kg/s)."""
    plant = _plant(disturbances=_dist("air", offset_v))
    r = _run(cfg, name, plant, (0.0, 1.0), Setpoints(0.0, 1.0), 150.0)
    t, y = r["t"], r["air_meas"]
    return {
        "recovery_s": M.settling_time(t, y, 1.0, 0.02, 50.0),
        "peak_dev": float(np.max(np.abs(y[t >= 50] - 1.0))),
        "iae": M.iae(t, r["air_sp"], y, 50.0),
        "sse": M.steady_state_error(t, r["air_sp"], y),
    }


def coordinated(
    cfg: ControlConfig,
    name: str,
    channel: str,
    offset_v: float = 0.1,
    coordinated: bool = True,
    noise: bool = False,
) -> dict[str, Any]:
    """Figs. 7/8: 0.068 kg/s fuel, 1 kg/s air, AFR 14.7; offset_v on ``channel`` at t = 50 s; 150 s.
    Ratio error from the actual flows entering the combustor."""
    plant = _plant(noise=noise, disturbances=_dist(channel, offset_v))
    sp = Setpoints(PAPER_FUEL_LPM, PAPER_AIR_KG_S, 14.7)
    r = _run(cfg, name, plant, (PAPER_FUEL_LPM, PAPER_AIR_KG_S), sp, 150.0, coordinated)
    t = r["t"]
    rho = plant.fuel_density_kg_per_l
    err = M.ratio_error(r["fuel_act"], r["air_act"], 14.7, rho)
    err_m = M.ratio_error(r["fuel_meas"], r["air_meas"], 14.7, rho)
    w = t >= 50.0
    dev_f = r["fuel_act"][w] / PAPER_FUEL_LPM - 1.0
    dev_a = r["air_act"][w] / PAPER_AIR_KG_S - 1.0
    return {
        "ratio_peak_pct": M.ratio_error_peak_pct(t, err, 50.0),
        "ratio_iae": M.ratio_error_iae(t, err, 50.0),
        "ratio_meas_peak_pct": M.ratio_error_peak_pct(t, err_m, 50.0),
        "rich_time_s": M.rich_time_s(r["fuel_act"], r["air_act"], cfg.envelope.afr_min, rho),
        "fuel_peak_dev_pct": float(dev_f[np.argmax(np.abs(dev_f))] * 100.0),
        "air_peak_dev_pct": float(dev_a[np.argmax(np.abs(dev_a))] * 100.0),
        "record": r,
    }


FIG6_START = (3.4, 0.65)  # 65 % load, AFR 14.7 (hil/scenarios/fig6_matched_responses.yaml)


def matched_step(cfg: ControlConfig, name: str, t0: float = 10.0) -> dict[str, Any]:
    """Fig. 6: both setpoints stepped together at t0, 3.4 L/min / 0.65 kg/s -> 0.068 kg/s / 1 kg/s (a
    ratio-consistent increase, AFR 14.7 before and after); 100 s, noise off. "Air leads on increase": the
    fuel must wait for the measured air, and must not drop below its pre-step flow meanwhile (a lean
    excursion risks a lean blow-out). ``lean_peak_pct`` is the largest lean ratio error of the actual
    flows, ``fuel_min_ratio`` the smallest actual fuel flow after t0 over the pre-step flow."""
    plant = _plant()
    sched = [(0.0, Setpoints(*FIG6_START, 14.7)), (t0, Setpoints(PAPER_FUEL_LPM, PAPER_AIR_KG_S, 14.7))]
    r = _run(cfg, name, plant, FIG6_START, sched, 100.0)
    t = r["t"]
    rho = plant.fuel_density_kg_per_l
    err = M.ratio_error(r["fuel_act"], r["air_act"], 14.7, rho)
    after = t >= t0
    return {
        "lean_peak_pct": float(np.max(err[after]) * 100.0),
        "rich_peak_pct": float(-np.min(err[after]) * 100.0),
        "fuel_min_ratio": float(np.min(r["fuel_act"][after]) / FIG6_START[0]),
        "rich_time_s": M.rich_time_s(r["fuel_act"], r["air_act"], cfg.envelope.afr_min, rho),
        "fuel_overshoot_pct": M.overshoot_pct(t, r["fuel_meas"], FIG6_START[0], PAPER_FUEL_LPM, t0),
        "air_overshoot_pct": M.overshoot_pct(t, r["air_meas"], FIG6_START[1], PAPER_AIR_KG_S, t0),
        "record": r,
    }


# ------------------------------------------------------------------------------------------------ table
CASES: dict[str, Callable[[ControlConfig, str], dict[str, Any]]] = {
    "fuel_step": lambda c, n: fuel_step(c, n),
    "fuel_step_a1+20%": lambda c, n: fuel_step(c, n, 1.2),
    "fuel_step_a1-20%": lambda c, n: fuel_step(c, n, 0.8),
    "fuel_dist+0.1V": lambda c, n: fuel_disturbance(c, n, 0.1),
    "fuel_dist-0.1V": lambda c, n: fuel_disturbance(c, n, -0.1),
    "air_step": lambda c, n: air_step(c, n),
    "air_step_noise": lambda c, n: air_step(c, n, noise=True),
    "air_dist+0.1V": lambda c, n: air_disturbance(c, n),
    "coord_air_dist": lambda c, n: coordinated(c, n, "air"),
    "coord_air_dist_uncoord": lambda c, n: coordinated(c, n, "air", coordinated=False),
    "coord_fuel_dist": lambda c, n: coordinated(c, n, "fuel"),
    "coord_fuel_dist_uncoord": lambda c, n: coordinated(c, n, "fuel", coordinated=False),
    "matched_step": lambda c, n: matched_step(c, n),
}


def measure(
    cfg: ControlConfig | None = None, names: tuple[str, ...] = CONTROLLER_NAMES
) -> dict[str, dict[str, Any]]:
    cfg = cfg or identified(ControlConfig())  # the paper's cases: a controller that knows its plant
    table: dict[str, dict[str, Any]] = {}
    for n in names:
        table[n] = {}
        for case, fn in CASES.items():
            res = fn(cfg, n)
            res.pop("record", None)
            table[n][case] = res
    return table


def _fmt(v: float) -> str:
    if isinstance(v, float) and math.isinf(v):
        return "never"
    return f"{v:.3g}" if abs(v) < 1000 else f"{v:.0f}"


def markdown(table: dict[str, dict[str, Any]]) -> str:
    rows = [
        ("fuel step: overshoot %", "fuel_step", "overshoot_pct", "<= 1"),
        ("fuel step: 2 % settling s", "fuel_step", "settling_s", "<= 20"),
        ("fuel step: sse L/min", "fuel_step", "sse", "<= 0.01"),
        ("fuel step: IAE / bound (4 L/min s)", "fuel_step", "iae_ratio", "<= 2 (aim 1.5)"),
        ("a1 +20 %: overshoot %", "fuel_step_a1+20%", "overshoot_pct", "<= 2"),
        ("a1 +20 %: settling s", "fuel_step_a1+20%", "settling_s", "<= 30"),
        ("a1 -20 %: overshoot %", "fuel_step_a1-20%", "overshoot_pct", "<= 2"),
        ("a1 -20 %: settling s", "fuel_step_a1-20%", "settling_s", "<= 30"),
        ("fuel +0.1 V: back in +-2 % after s", "fuel_dist+0.1V", "recovery_s", "<= 20"),
        ("fuel -0.1 V: back in +-2 % after s", "fuel_dist-0.1V", "recovery_s", "<= 20"),
        ("air step: overshoot %", "air_step", "overshoot_pct", "<= 1"),
        ("air step: 2 % settling s", "air_step", "settling_s", "<= 30"),
        ("air step, noise: max abs(actual - sp) g/s", "air_step_noise", "band_act_g_s", "<= 2.5"),
        ("air step, noise: max abs(reading - sp) g/s", "air_step_noise", "band_meas_g_s", "(info)"),
        ("air +0.1 V: back in +-2 % after s", "air_dist+0.1V", "recovery_s", "<= 30"),
        ("Fig 7 air upset: peak ratio error %", "coord_air_dist", "ratio_peak_pct", "<= 1/2 uncoord."),
        ("Fig 7 uncoordinated: peak %", "coord_air_dist_uncoord", "ratio_peak_pct", ""),
        ("Fig 8 fuel upset: ratio IAE % s", "coord_fuel_dist", "ratio_iae", "< uncoord."),
        ("Fig 8 uncoordinated: ratio IAE % s", "coord_fuel_dist_uncoord", "ratio_iae", ""),
        ("Fig 8: air peak deviation %", "coord_fuel_dist", "air_peak_dev_pct", "same sign as fuel"),
        ("Fig 8: fuel peak deviation %", "coord_fuel_dist", "fuel_peak_dev_pct", ""),
        ("Fig 6 65 -> 100 % step: lean peak ratio error %", "matched_step", "lean_peak_pct", "(info)"),
        ("Fig 6: rich peak ratio error %", "matched_step", "rich_peak_pct", "(info)"),
        ("Fig 6: min fuel after step / pre-step", "matched_step", "fuel_min_ratio", ">= 1"),
        ("Fig 6: time below afr_min s", "matched_step", "rich_time_s", "0"),
    ]
    names = list(table)
    out = ["| case | limit | " + " | ".join(names) + " |", "|---|---|" + "---|" * len(names)]
    for label, case, key, lim in rows:
        # ratio control slaves the air to fuel x AFR: the air-only cases (no fuel) do not apply to it
        cells = [
            "n/a" if n == "ratio" and case.startswith("air_") else _fmt(table[n][case][key]) for n in names
        ]
        out.append(f"| {label} | {lim} | " + " | ".join(cells) + " |")
    return "\n".join(out)


def _with(cfg: ControlConfig, path: str, value: Any) -> ControlConfig:
    return configutil.replace_path(cfg, path, value)


def ablation(cfg: ControlConfig | None = None) -> str:
    """Each undocumented-by-the-paper choice switched back, one at a time (markdown)."""
    cfg = cfg or identified(ControlConfig())  # the paper's cases: a controller that knows its plant
    lines = [
        "| variant (NSMPC) | fuel step overshoot % | settling s | IAE / bound | fuel +0.1 V back in s |",
        "|---|---|---|---|---|",
    ]
    for label, c in [
        ("default (model predictor, leak 0.5)", cfg),
        ("Levinson predictor, paper coefficients, d = 5", _with(cfg, "fuel.predictor.kind", "levinson")),
        ("no predictor (= nsmpc_nopred)", _with(cfg, "fuel.predictor.kind", "none")),
        ("paper weight law without consolidation (leak 0)", _with(cfg, "fuel.rbf.leak", 0.0)),
    ]:
        f, d = fuel_step(c, "nsmpc"), fuel_disturbance(c, "nsmpc", 0.1)
        lines.append(
            f"| {label} | {_fmt(f['overshoot_pct'])} | {_fmt(f['settling_s'])} | "
            f"{_fmt(f['iae_ratio'])} | {_fmt(d['recovery_s'])} |"
        )
    lines += [
        "",
        "| variant (NSMPC, air) | air step overshoot % | settling s | air +0.1 V back in s | sse kg/s |",
        "|---|---|---|---|---|",
    ]
    for label, c in [
        ("default (trajectory 6 s, residual trend 1)", cfg),
        ("no reference trajectory", _with(cfg, "air.ref_tau_s", 0.0)),
        ("plain Smith predictor (trend 0)", _with(cfg, "air.predictor.trend_gain", 0.0)),
        ("Levinson predictor", _with(cfg, "air.predictor.kind", "levinson")),
    ]:
        a, d = air_step(c, "nsmpc"), air_disturbance(c, "nsmpc", 0.1)
        lines.append(
            f"| {label} | {_fmt(a['overshoot_pct'])} | {_fmt(a['settling_s'])} | "
            f"{_fmt(d['recovery_s'])} | {_fmt(d['sse'])} |"
        )
    lines += [
        "",
        "| coordinator variant | Fig 7 peak % | Fig 7 ratio IAE % s | Fig 8 ratio IAE % s | "
        "Fig 8 air dev % |",
        "|---|---|---|---|---|",
    ]
    for label, c in [
        ("off (coordinator.enabled false)", _with(cfg, "coordinator.enabled", False)),
        ("default", cfg),
        ("fixed gains (fuzzy off)", _with(cfg, "coordinator.fuzzy", False)),
        ("follow the other's total deviation", _with(cfg, "coordinator.follow", "total")),
        ("symmetric self-terms (self_weight 1)", _with(cfg, "coordinator.self_weight", 1.0)),
        (
            "base integral ki0 0.05 / 0.01",
            _with(_with(cfg, "coordinator.ki0_fuel", 0.05), "coordinator.ki0_air", 0.01),
        ),
        ("lead 1 s on the air deviation", _with(cfg, "coordinator.lead_s", 1.0)),
    ]:
        a, f = coordinated(c, "nsmpc", "air"), coordinated(c, "nsmpc", "fuel")
        lines.append(
            f"| {label} | {_fmt(a['ratio_peak_pct'])} | {_fmt(a['ratio_iae'])} | "
            f"{_fmt(f['ratio_iae'])} | {_fmt(f['air_peak_dev_pct'])} |"
        )
    lines += [
        "",
        "| with the plant's sensor noise on | Fig 7 peak % | Fig 7 ratio IAE % s | Fig 8 ratio IAE % s | "
        "Fig 8 air dev % |",
        "|---|---|---|---|---|",
    ]
    for label, c in [
        ("off (coordinator.enabled false)", _with(cfg, "coordinator.enabled", False)),
        ("default", cfg),
        ("dead band 0.003 on the followed air deviation", _with(cfg, "coordinator.deadband", 0.003)),
    ]:
        a, f = coordinated(c, "nsmpc", "air", noise=True), coordinated(c, "nsmpc", "fuel", noise=True)
        lines.append(
            f"| {label} | {_fmt(a['ratio_peak_pct'])} | {_fmt(a['ratio_iae'])} | "
            f"{_fmt(f['ratio_iae'])} | {_fmt(f['air_peak_dev_pct'])} |"
        )
    lines += [
        "",
        "| envelope.afr_min (NSMPC) | Fig 7 peak % | Fig 7 ratio IAE % s | Fig 8 s below 14.7 | "
        "Fig 8 s below afr_min | Fig 7 noise: s below afr_min | Fig 6 lean peak % | Fig 6 rich peak % |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for label, c in [
        ("14.0 (default, 14.7 / 1.05)", cfg),
        ("14.7 (= the target, R_min = R)", _with(cfg, "envelope.afr_min", 14.7)),
    ]:
        f7, f8 = coordinated(c, "nsmpc", "air"), coordinated(c, "nsmpc", "fuel")
        an, m = coordinated(c, "nsmpc", "air", noise=True), matched_step(c, "nsmpc")
        below = M.rich_time_s(f8["record"]["fuel_act"], f8["record"]["air_act"], 14.7)
        lines.append(
            f"| {label} | {_fmt(f7['ratio_peak_pct'])} | {_fmt(f7['ratio_iae'])} | {_fmt(below)} | "
            f"{_fmt(f8['rich_time_s'])} | {_fmt(an['rich_time_s'])} | {_fmt(m['lean_peak_pct'])} | "
            f"{_fmt(m['rich_peak_pct'])} |"
        )
    lines += [
        "",
        "| Fig 6 variant (NSMPC) | lean peak % | rich peak % | min fuel / pre-step | fuel overshoot % | "
        "air overshoot % |",
        "|---|---|---|---|---|---|",
    ]
    for label, c in [
        ("default", cfg),
        (
            "no transient select at the target (afr_min 14.0 throughout)",
            _with(cfg, "envelope.transient_at_target", False),
        ),
    ]:
        m = matched_step(c, "nsmpc")
        lines.append(
            f"| {label} | {_fmt(m['lean_peak_pct'])} | {_fmt(m['rich_peak_pct'])} | "
            f"{_fmt(m['fuel_min_ratio'])} | {_fmt(m['fuel_overshoot_pct'])} | "
            f"{_fmt(m['air_overshoot_pct'])} |"
        )
    return "\n".join(lines)


def main() -> int:
    print(markdown(measure()))
    print()
    print(ablation())
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
