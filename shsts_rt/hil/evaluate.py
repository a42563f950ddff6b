"""The HIL figures of one run: which part of the trajectory each metric is measured on.

The metric *formulas* (IAE, ISE, ITAE, overshoot, 2 % settling, steady-state error, input total
variation, ratio error, rich time) live in :mod:`shsts_rt.control.metrics` and are reused here; this
module only decides the windows and signals (plant-and-control-notes.md §6):

* **Errors** ``e = r − y`` use the *flowmeter readings* the controller sees (fuel L/min with its 3 s
  dead time, air kg/s with its 1 s dead time): that is what the paper plots and what its accuracy
  figures (±0.01 L/min, ±2.5 g/s) mean. IAE/ISE in the channel's unit × s, ITAE in unit × s².
* **The step** of a channel is the largest setpoint change in its schedule (the first entry counts as
  a step from the initial state). Overshoot and 2 % settling time are measured on the window from that
  step to the next event (a setpoint change or a disturbance) or the end, against the new setpoint:
  overshoot = (max y − r)/Δr · 100 % (in the direction of the step), settling = the first sample back
  inside |y − r| ≤ 2 % |Δr| after the last one outside, from the step. With ``metrics.step_signal:
  noise_free_reading`` (the noisy experiment figures) these step-shape figures use the actual flow
  delayed by the measurement dead time, i.e. the reading without its noise (see scenario.MetricOptions).
* **IAE beside its bound**: no causal controller moves a measurement before its dead time has passed,
  so a step Δr costs at least (θ + T)·|Δr| of IAE (θ: the channel's measurement delay from the plant
  configuration). ``iae_step`` is the IAE over the step window, ``iae_over_bound`` their ratio.
* **Steady state**: mean error and the band max|e| over the final ``steady_window_s`` of the run.
* **Disturbance** (the first one of the run, at t_d): peak |e| after t_d, and the recovery time from t_d
  to the first sample back inside band_pct % of the setpoint after the last one outside (0 when it never
  left the band; inf, written null, when it is still outside at the end).
* **Coordination** from the *actual* flows entering the combustor (the plant state; that is what sets
  the gas temperature), and the same from the readings under ``ratio_error_measured_*``:
  ratio error = (air / fuel mass flow − AFR)/AFR (peak in %, integral in % · s); ``rich_time_s`` counts
  the time with the actual AFR below the envelope's ``afr_min`` (control configuration, 14.0).
  ``ratio_error_floor_pct``: the peak AFR error over [t_d, t_d + θ + T] (θ: the disturbed channel's
  measurement delay), which no causal controller can avoid (see coordination_metrics).
  ``follow_gain_air`` = Σ a·f / Σ f² over the disturbance window, with a and f the air and fuel actual
  deviations from their setpoints, each normalised by its setpoint: 0 when air ignores a fuel upset, 1
  when it follows it exactly in proportion; ``follow_gain_fuel`` the same the other way round.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from ..control import metrics as cm
from .scenario import CHANNELS, CheckSpec, RunSpec, Scenario

UNIT = {"fuel": "lpm", "air": "kg_s"}


@dataclass(frozen=True)
class Step:
    t_s: float
    r_before: float
    r_after: float

    @property
    def delta(self) -> float:
        return self.r_after - self.r_before


def column(rows: Sequence[Mapping[str, Any]], name: str) -> np.ndarray:
    return np.array([float("nan") if r.get(name) is None else float(r[name]) for r in rows], dtype=float)


def channel_steps(sc: Scenario, channel: str) -> list[Step]:
    key = f"{channel}_{'lpm' if channel == 'fuel' else 'kg_s'}"
    r = float(getattr(sc.initial, key))
    steps = []
    for change in sc.setpoints:
        v = getattr(change, key)
        if v is not None and v != r:
            steps.append(Step(change.t_s, r, float(v)))
            r = float(v)
    return steps


def main_step(sc: Scenario, channel: str) -> Step | None:
    steps = channel_steps(sc, channel)
    if not steps:
        return None
    if sc.metrics.step_t_s is not None:  # the scenario names its step (robustness load programmes)
        at = [s for s in steps if abs(s.t_s - sc.metrics.step_t_s) < 1e-9]
        return at[0] if at else None
    return max(steps, key=lambda s: abs(s.delta))  # max() keeps the first of equals


def event_times(sc: Scenario, run: RunSpec) -> list[float]:
    dist = sc.disturbances if run.disturbances is None else run.disturbances
    return sorted({c.t_s for c in sc.setpoints} | {d.t_s for d in dist})


def first_disturbance_time(sc: Scenario, run: RunSpec) -> float | None:
    dist = sc.disturbances if run.disturbances is None else run.disturbances
    return min((d.t_s for d in dist), default=None)


def _window(t: np.ndarray, start: float, end: float) -> np.ndarray:
    return (t >= start - 1e-9) & (t < end - 1e-9)  # the same half-open window as control.metrics


def noise_free_reading(
    sc: Scenario, rows: Sequence[Mapping[str, Any]], channel: str, dead_time_s: float
) -> np.ndarray:
    """The reading without noise: the actual flow delayed by the measurement dead time (lockstep rows are
    one period apart; before the first delayed sample the plant sat at its settled initial flow)."""
    act = column(rows, f"actual_{channel}_{UNIT[channel]}")
    d = int(round(dead_time_s / sc.period_s))
    if d <= 0 or act.size == 0:
        return act
    return np.concatenate([np.full(min(d, act.size), act[0]), act[:-d]])[: act.size]


def channel_metrics(
    sc: Scenario, run: RunSpec, rows: Sequence[Mapping[str, Any]], channel: str, dead_time_s: float
) -> dict[str, float | None]:
    """Figures of one channel (units: the channel's own, × s for integrals, × s² for ITAE)."""
    T = sc.period_s
    t = column(rows, "t_s")
    y = column(rows, f"{channel}_{UNIT[channel]}")
    r = column(rows, f"sp_{channel}_{UNIT[channel]}")
    u = column(rows, f"{channel}_cmd_v")
    y_step = y if sc.metrics.step_signal == "reading" else noise_free_reading(sc, rows, channel, dead_time_s)
    out: dict[str, float | None] = {}
    step = main_step(sc, channel)
    t0 = step.t_s if step is not None else 0.0
    out["iae"] = cm.iae(t, r, y, T=T)
    out["ise"] = cm.ise(t, r, y, T=T)
    out["itae"] = cm.itae(t, r, y, t0=t0, T=T)
    out["tv_input"] = cm.total_variation(u)
    if step is not None:
        later = [x for x in event_times(sc, run) if x > step.t_s + 1e-9]
        end = later[0] if later else None
        iae_step = cm.iae(t, r, y_step, t0=step.t_s, t1=end, T=T)
        bound = cm.dead_time_iae_bound(step.delta, dead_time_s, T)
        out["iae_step"] = iae_step
        out["iae_bound"] = bound
        out["iae_over_bound"] = iae_step / bound if bound else None
        out["overshoot_pct"] = cm.overshoot_pct(t, y_step, step.r_before, step.r_after, t0=step.t_s, t1=end)
        band = sc.metrics.band_pct / 100.0 * abs(step.delta)
        out["settling_time_s"] = cm.settling_time(t, y_step, step.r_after, band, t0=step.t_s, t1=end)
    else:
        for k in ("iae_step", "iae_bound", "iae_over_bound", "overshoot_pct", "settling_time_s"):
            out[k] = None
    w = sc.metrics.steady_window_s
    out["steady_state_error"] = cm.steady_state_error(t, r, y, window_s=w)
    out["steady_state_band"] = cm.steady_state_band(t, r, y, window_s=w)
    td = first_disturbance_time(sc, run)
    out["disturbance_peak_dev"] = None
    out["disturbance_recovery_s"] = None
    if td is not None:
        later = [x for x in event_times(sc, run) if x > td + 1e-9]
        end = later[0] if later else None
        m = _window(t, td, end if end is not None else math.inf)
        if m.any():
            r_d = float(r[m][0])  # the setpoint the disturbance pushes the flow away from
            out["disturbance_peak_dev"] = float(np.max(np.abs(r[m] - y[m])))
            band = sc.metrics.band_pct / 100.0 * abs(r_d)
            out["disturbance_recovery_s"] = cm.settling_time(t, y, r_d, band, t0=td, t1=end)
    out.update(limit_cycle_metrics(sc, run, rows, channel))
    return out


# --- robustness figures (issue 11 item 2) ---------------------------------------------------------------
def hold_constant_windows(sc: Scenario, run: RunSpec) -> list[tuple[float, float]]:
    """[start, end) intervals with nothing scheduled inside: between consecutive setpoint changes,
    disturbance starts and disturbance ends (and the end of the run)."""
    dist = sc.disturbances if run.disturbances is None else run.disturbances
    marks = {0.0, float(sc.duration_s)} | {c.t_s for c in sc.setpoints} | {d.t_s for d in dist}
    marks |= {d.until_s for d in dist if d.until_s is not None and d.until_s < sc.duration_s}
    edges = sorted(marks)
    return [(a, b) for a, b in zip(edges, edges[1:], strict=False) if b > a]


def _detrend(t: np.ndarray, y: np.ndarray, degree: int) -> np.ndarray:
    """``y`` minus its least-squares polynomial of ``degree`` in t (finite samples only)."""
    x = t - t[0]
    return y - np.polyval(np.polyfit(x, y, degree), x)


def _detrended_half_p2p(t: np.ndarray, y: np.ndarray) -> float | None:
    """Half the peak-to-peak of ``y`` after removing its least-squares quadratic: the amplitude of what
    oscillates about a (possibly still creeping) mean. A slow approach to the setpoint (an exponential
    tail, a PI still integrating after a ramp) is a smooth curve the quadratic takes up; a limit cycle
    with a period shorter than the window is not."""
    ok = np.isfinite(y)
    if ok.sum() < 4:
        return None
    res = _detrend(t[ok], y[ok], 2)
    return float((res.max() - res.min()) / 2.0)


def limit_cycle_metrics(
    sc: Scenario, run: RunSpec, rows: Sequence[Mapping[str, Any]], channel: str
) -> dict[str, float | None]:
    """``oscillation_pct``: over the last ``oscillation_window_s`` of every hold-constant window at least
    1.5 × that long, the largest half peak-to-peak of the (quadratically) detrended *actual* flow, in % of the
    setpoint (a limit cycle keeps it up however long the window; a settled loop leaves the noise it
    passes into the actual flow). ``cmd_oscillation_v``: the same on the command (V).
    ``actual_sigma``: the standard deviation of the linearly detrended actual flow over the final
    ``steady_window_s`` (the noise the loop passes into the flow; issue 11: ≤ 2 × the PI baseline's);
    undefined (None, a check on it fails) when a tick of that window is not in the ``normal`` state."""
    t = column(rows, "t_s")
    act = column(rows, f"actual_{channel}_{UNIT[channel]}")
    r = column(rows, f"sp_{channel}_{UNIT[channel]}")
    u = column(rows, f"{channel}_cmd_v")
    w = sc.metrics.oscillation_window_s
    osc: float | None = None
    cmd: float | None = None
    for a, b in hold_constant_windows(sc, run):
        if b - a < 1.5 * w - 1e-9:
            continue
        m = _window(t, b - w, b)
        if m.sum() < 4:
            continue
        ref = float(np.nanmean(np.abs(r[m])))
        amp = _detrended_half_p2p(t[m], act[m])
        if amp is not None and ref > 0:
            osc = max(osc or 0.0, 100.0 * amp / ref)
        amp_u = _detrended_half_p2p(t[m], u[m])
        if amp_u is not None:
            cmd = max(cmd or 0.0, amp_u)
    sigma: float | None = None
    states = [r.get("state", "normal") for r in rows]
    if t.size:
        m = t >= t[-1] - sc.metrics.steady_window_s + 1e-9
        ok = m & np.isfinite(act)
        controlling = all(s == "normal" for s, w in zip(states, m, strict=True) if w)
        # in hold / safe the loop is not controlling (in safe the fuel is cut: sigma 0): undefined
        if ok.sum() >= 3 and controlling:
            sigma = float(np.std(_detrend(t[ok], act[ok], 1)))
    return {"oscillation_pct": osc, "cmd_oscillation_v": cmd, "actual_sigma": sigma}


def _entries(states: Sequence[Any], state: str) -> int:
    """How many times the run *entered* ``state`` (a run that starts in it counts once)."""
    n = 0
    prev: Any = None
    for s in states:
        if s == state and prev != state:
            n += 1
        prev = s
    return n


def causal_windows(
    sc: Scenario, run: RunSpec, dead_times_s: Mapping[str, float] | None
) -> list[tuple[float, float]]:
    """[t_d, t_d + θ + T] after every disturbance start (θ: the disturbed channel's measurement delay):
    until then the flows are those of commands computed before any reading showed the upset, whatever
    the controller (the same arithmetic as ``ratio_error_floor_pct``, Fig. 7), in whole ticks."""
    if dead_times_s is None:
        return []
    dist = sc.disturbances if run.disturbances is None else run.disturbances
    # whole ticks: a reading is taken on the tick grid, so a fractional dead time shows the upset at the
    # next tick (ceil), whose command moves the flow by the tick after (+ T)
    T = sc.period_s
    return [(d.t_s, d.t_s + math.ceil(dead_times_s[d.channel] / T - 1e-9) * T + T) for d in dist]


def robustness_metrics(
    rows: Sequence[Mapping[str, Any]],
    afr_min: float,
    sc: Scenario | None = None,
    run: RunSpec | None = None,
    dead_times_s: Mapping[str, float] | None = None,
) -> dict[str, float | None]:
    """From the actual flows and the daemon's state column (every run, no option needed):

    * ``rich_ticks_total`` = ticks with fuel flowing (actual_fuel_kg_s > 0) and actual AFR < ``afr_min``
      (the same rule as ``rich_time_s``); ``rich_ticks`` = those outside the causal window of every
      disturbance (:func:`causal_windows`): a rich tick there is the upset's, not the loop's (a fuel
      +0.1 V / air -0.1 V upset makes the mixture rich before any reading shows it);
    * ``afr_min_actual`` = the lowest actual AFR of the run with fuel flowing (every tick);
    * ``hold_entries`` / ``safe_entries`` = entries into the fallback states (fault-free: 0)."""
    fuel = column(rows, "actual_fuel_kg_s")
    air = column(rows, "actual_air_kg_s")
    t = column(rows, "t_s")
    flowing = np.isfinite(fuel) & np.isfinite(air) & (fuel > 0)
    with np.errstate(divide="ignore", invalid="ignore"):
        afr = np.where(flowing, air / np.where(flowing, fuel, 1.0), np.nan)
    rich = flowing & (afr < afr_min)
    hidden = np.zeros(len(rows), dtype=bool)
    if sc is not None and run is not None:
        for a, b in causal_windows(sc, run, dead_times_s):
            hidden |= (t >= a - 1e-9) & (t <= b + 1e-9)
    states = [r.get("state") for r in rows]
    return {
        "rich_ticks": float(np.sum(rich & ~hidden)),
        "rich_ticks_total": float(np.sum(rich)),
        "afr_min_actual": float(np.nanmin(afr)) if flowing.any() else None,
        "hold_entries": float(_entries(states, "hold")),
        "safe_entries": float(_entries(states, "safe")),
    }


def coordination_metrics(
    sc: Scenario,
    run: RunSpec,
    rows: Sequence[Mapping[str, Any]],
    density_kg_l: float,
    afr_min: float,
    dead_times_s: Mapping[str, float] | None = None,
) -> dict[str, float | None]:
    """AFR figures from the actual flows (and from the readings, ``*_measured_*``). The ratio-error
    integral is in % · s (``ratio_error_iae``), its peak in %."""
    T = sc.period_s
    t = column(rows, "t_s")
    afr = column(rows, "sp_afr")
    t0 = sc.metrics.coordination_from_s
    out: dict[str, float | None] = {}
    for tag, fuel_col, air_col in (
        ("", "actual_fuel_lpm", "actual_air_kg_s"),
        ("_measured", "fuel_lpm", "air_kg_s"),
    ):
        fuel = column(rows, fuel_col)
        air = column(rows, air_col)
        err = cm.ratio_error(fuel, air, afr, density_kg_per_l=density_kg_l)
        out[f"ratio_error{tag}_peak_pct"] = cm.ratio_error_peak_pct(t, err, t0=t0)
        out[f"ratio_error{tag}_iae"] = cm.ratio_error_iae(t, err, t0=t0, T=T)
        if not tag:
            m = t >= t0 - 1e-9
            out["rich_time_s"] = cm.rich_time_s(fuel[m], air[m], afr_min, density_kg_per_l=density_kg_l, T=T)
    td = first_disturbance_time(sc, run)
    out["ratio_error_floor_pct"] = None
    if td is not None and dead_times_s is not None:
        # The AFR error no causal controller can avoid: tick k reads the disturbed flow as it was at
        # k - theta, and its command acts from k on, so up to t_d + theta + T the flows are those of the
        # undisturbed commands whatever the controller does (the same in every run of the scenario).
        dist = sc.disturbances if run.disturbances is None else run.disturbances
        first = min(dist, key=lambda d: d.t_s)
        err = cm.ratio_error(
            column(rows, "actual_fuel_lpm"), column(rows, "actual_air_kg_s"), afr, density_kg_l
        )
        out["ratio_error_floor_pct"] = cm.ratio_error_peak_pct(
            t, err, t0=td, t1=td + dead_times_s[first.channel] + T + 1e-6
        )
    out["follow_gain_air"] = None
    out["follow_gain_fuel"] = None
    if td is not None:
        f = column(rows, "actual_fuel_lpm") / column(rows, "sp_fuel_lpm") - 1.0
        a = column(rows, "actual_air_kg_s") / column(rows, "sp_air_kg_s") - 1.0
        t1 = td + sc.metrics.disturbance_window_s
        out["follow_gain_air"] = cm.follow_gain(t, a, f, t0=td, t1=t1)
        out["follow_gain_fuel"] = cm.follow_gain(t, f, a, t0=td, t1=t1)
    return out


def run_metrics(
    sc: Scenario,
    run: RunSpec,
    rows: Sequence[Mapping[str, Any]],
    *,
    dead_times_s: Mapping[str, float],
    density_kg_l: float,
    afr_min: float,
) -> dict[str, Any]:
    out: dict[str, Any] = {
        "channels": {c: channel_metrics(sc, run, rows, c, dead_times_s[c]) for c in CHANNELS},
        "coordination": (
            coordination_metrics(sc, run, rows, density_kg_l, afr_min, dead_times_s)
            if sc.metrics.coordination
            else None
        ),
        "robustness": robustness_metrics(rows, afr_min, sc, run, dead_times_s),
    }
    return out


def metric_value(run_metrics_obj: Mapping[str, Any], metric: str) -> float | None:
    head, key = metric.split(".", 1)
    if head in ("coordination", "robustness"):
        section = run_metrics_obj.get(head)
    else:
        section = run_metrics_obj["channels"][head]
    if section is None:
        return None
    v = section.get(key)
    return None if v is None or not math.isfinite(float(v)) else float(v)


def evaluate_checks(sc: Scenario, per_run: Mapping[str, Mapping[str, Any]]) -> list[dict[str, Any]]:
    """Each check against its limit; a metric that could not be computed (None) fails its check."""
    results = []
    for c in sc.checks:
        run = c.run or sc.runs[0].name
        value = metric_value(per_run[run], c.metric)
        lo, hi = c.min, c.max
        hi = _min_opt(hi, _relative(c, c.max_factor_of, per_run))
        lo = _max_opt(lo, _relative(c, c.min_factor_of, per_run))
        floor = metric_value(per_run[run], c.limit_floor) if c.limit_floor else None
        asked = hi
        if hi is not None and floor is not None and floor > hi:
            hi = floor  # the asked-for limit is below what physics allows: the floor is the limit
        if c.strict:
            ok = value is not None and (hi is None or value < hi) and (lo is None or value > lo)
        else:
            ok = value is not None and (hi is None or value <= hi) and (lo is None or value >= lo)
        if (c.max_factor_of is not None and hi is None) or (c.min_factor_of is not None and lo is None):
            ok = False  # the reference figure is missing: the check cannot pass
        entry: dict[str, Any] = {"name": c.label, "metric": c.metric, "run": run, "value": value}
        if hi is not None or c.max_factor_of is not None:
            entry["limit"] = hi
        if lo is not None or c.min_factor_of is not None:
            entry["min_limit"] = lo
        if c.limit_floor:
            entry["limit_floor"] = floor  # the physical floor the limit was not allowed to go below
            entry["limit_asked"] = asked
        if c.strict:
            entry["strict"] = True
        entry["passed"] = bool(ok)
        results.append(entry)
    return results


def _relative(c: CheckSpec, ref: Any, per_run: Mapping[str, Mapping[str, Any]]) -> float | None:
    if ref is None:
        return None
    v = metric_value(per_run[ref.run], ref.metric or c.metric)
    return None if v is None else ref.factor * v


def _min_opt(a: float | None, b: float | None) -> float | None:
    return b if a is None else (a if b is None else min(a, b))


def _max_opt(a: float | None, b: float | None) -> float | None:
    return b if a is None else (a if b is None else max(a, b))


def limit_text(c: dict[str, Any]) -> str:
    """``>= 0.1 and <= 2`` (``>``/``<`` for strict checks); ``n/a`` when a relative limit was missing."""
    lt, gt = ("<", ">") if c.get("strict") else ("<=", ">=")
    parts = []
    if c.get("min_limit") is not None:
        parts.append(f"{gt} {c['min_limit']:.4g}")
    if c.get("limit") is not None:
        parts.append(f"{lt} {c['limit']:.4g}")
    text = " and ".join(parts) or "n/a"
    floor, asked = c.get("limit_floor"), c.get("limit_asked")
    if floor is not None and asked is not None and c.get("limit") == floor and floor > asked:
        text += f": the physical floor, above the asked {asked:.4g}"
    return text
