"""PNG plots in the paper's figure layouts (matplotlib: the optional extra ``[plot]``).

matplotlib is imported lazily, with the non-interactive Agg backend, so the HIL runner works without it:
:func:`available` says whether plots can be drawn and :func:`notice` is the one-line message printed
instead.

Layouts (``plot.layout`` in the scenario):

* ``flows`` (Figs 3-5, 10, 11): per channel, the flowmeter reading of every run against the setpoint,
  the commands underneath; Fig. 3 overlays with/without predictor, Fig. 4 the a1 ±20 % runs, Fig. 5 the
  ±0.1 V runs.
* ``coordination`` (Figs 6-8, 12): the actual air flow against the air the actual fuel needs (fuel mass
  flow × AFR) on one axis (Fig. 12: the fuel flow itself on its own axis, as the paper does, because ×14.7
  magnifies its noise), the actual AFR error underneath, then the commands.

What every plot shows (issue 13):

* each check's limit or band drawn where it applies (overshoot line, 2 % settling band and deadline,
  steady-state band, disturbance peak band and recovery deadline, AFR-error limits), in the colour of the
  run it belongs to, and a table of the checks with PASS/FAIL under the axes; PASS/FAIL and the count in
  the title;
* y-limits taken from the setpoints, the check limits and the runs that passed: a run far outside
  (an unstable reference such as ``nsmpc_nopred``) is clipped at the axis edge, marked with triangles and
  "(clipped)" in its legend entry, instead of setting the scale;
* legends outside the axes (never on the data); one unit per quantity across all plots (fuel L/min, air
  kg/s, commands V, AFR error %); setpoints and commands drawn as steps (they are held between ticks).

Every disturbance start is a dotted vertical line with a legend entry naming its channel and size.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from .evaluate import column, first_disturbance_time, limit_text, main_step
from .scenario import RunSpec, Scenario

UNITS = {"fuel": ("fuel flow", "L/min", "lpm"), "air": ("air flow", "kg/s", "kg_s")}
COLORS = ("tab:blue", "tab:red", "tab:green", "tab:orange", "tab:purple", "tab:brown")
PASS_COLOR, FAIL_COLOR = "tab:green", "tab:red"
LEGEND = {"loc": "upper left", "bbox_to_anchor": (1.01, 1.0), "borderaxespad": 0.0, "fontsize": 8}


def available() -> bool:
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True


def notice() -> str:
    return "plots skipped: matplotlib is not installed (pip install 'shsts-rt[plot]')"


def _pyplot() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


# ------------------------------------------------------------------------------------------ series + axes
@dataclass
class _Series:
    t: np.ndarray
    y: np.ndarray
    label: str | None
    color: str
    style: str = "-"
    width: float = 1.3
    step: bool = False
    trusted: bool = True  # takes part in the y-limits


@dataclass
class _Panel:
    """One axis: its series, the values that must be in view (setpoints, limits) and its overlays."""

    ylabel: str
    series: list[_Series] = field(default_factory=list)
    keep: list[float] = field(default_factory=list)
    bands: list[tuple[float, float, float, float, str, str | None]] = field(default_factory=list)
    hlines: list[tuple[float, float, float, str, str | None]] = field(default_factory=list)
    vlines: list[tuple[float, str, str | None]] = field(default_factory=list)
    main: bool = True
    legend: bool = True
    height: float = 1.3
    twin: _Panel | None = None  # a second y-axis on the right (Fig. 12's fuel flow)


def robust_ylim(panel: _Panel) -> tuple[float, float]:
    """y-limits from the trusted series, the setpoints and the limits; other series may widen them by at
    most half a span of those each way (beyond that they are clipped)."""

    def finite(arrs: Sequence[np.ndarray]) -> np.ndarray:
        vals = np.concatenate([a[np.isfinite(a)] for a in arrs]) if arrs else np.array([])
        return vals

    trusted = finite([s.y for s in panel.series if s.trusted])
    every = finite([s.y for s in panel.series])
    base = np.concatenate([trusted, np.array([v for v in panel.keep if math.isfinite(v)])])
    if base.size == 0:
        base = every
    if base.size == 0:
        return 0.0, 1.0
    lo, hi = float(base.min()), float(base.max())
    span = max(hi - lo, 0.05 * max(abs(lo), abs(hi)), 1e-6)
    if every.size:
        lo = min(lo, max(float(every.min()), lo - 0.5 * span))
        hi = max(hi, min(float(every.max()), hi + 0.5 * span))
    pad = 0.06 * (hi - lo if hi > lo else span)
    return lo - pad, hi + pad


def _draw(ax: Any, panel: _Panel) -> None:
    ylo, yhi = robust_ylim(panel)
    for lo, hi, t0, t1, color, label in panel.bands:
        if math.isinf(lo) or math.isinf(hi):  # the whole height: a time span
            ax.axvspan(t0, t1, color=color, alpha=0.10, linewidth=0, label=label)
        else:
            ax.fill_between([t0, t1], [lo, lo], [hi, hi], color=color, alpha=0.13, linewidth=0, label=label)
    for y, t0, t1, color, label in panel.hlines:
        ax.hlines(y, t0, t1, colors=color, linestyles=(0, (4, 2)), linewidth=1.1, label=label)
    for x, color, label in panel.vlines:
        ax.axvline(x, color=color, linestyle=(0, (1, 2)), linewidth=1.3, label=label)
    for s in panel.series:
        above, below = s.y > yhi, s.y < ylo
        clipped = bool(np.any(above) or np.any(below))
        label = s.label + " (clipped)" if clipped and s.label else s.label
        kw = {"color": s.color, "linestyle": s.style, "linewidth": s.width, "label": label}
        if s.step:
            ax.step(s.t, s.y, where="post", **kw)
        else:
            ax.plot(s.t, s.y, **kw)
        for mask, edge, marker in ((above, yhi, "^"), (below, ylo, "v")):
            if np.any(mask):
                first = mask & ~np.concatenate([[False], mask[:-1]])  # the start of each excursion
                ax.plot(
                    s.t[first], np.full(int(first.sum()), edge), marker, color=s.color, ms=6, clip_on=False
                )
    ax.set_ylim(ylo, yhi)
    ax.set_ylabel(panel.ylabel)
    ax.grid(True, alpha=0.3)


# ------------------------------------------------------------------------------------------------ checks
def _check_text(c: Mapping[str, Any]) -> str:

    v = c.get("value")
    value = "n/a" if v is None else f"{v:.4g}"
    run = f" [{c['run']}]" if c.get("run") else ""
    verdict = "PASS" if c.get("passed") else "FAIL"
    return f"{verdict}  {c.get('name', c.get('metric'))}{run}: {value}  (limit {limit_text(dict(c))})"


def _run_color(run: str | None, order: Sequence[str]) -> str:
    return COLORS[order.index(run) % len(COLORS)] if run in order else "0.3"


def _channel_overlays(
    panel: _Panel,
    sc: Scenario,
    ch: str,
    checks: Sequence[Mapping[str, Any]],
    order: Sequence[str],
    t_end: float,
) -> None:
    """Limits and bands of the checks on channel ``ch`` (fuel or air) on its flow axis."""
    step = main_step(sc, ch)
    runs = {r.name: r for r in sc.runs}
    for c in checks:
        metric = str(c.get("metric", ""))
        if not metric.startswith(ch + "."):
            continue
        key = metric.split(".", 1)[1]
        color = _run_color(c.get("run"), order)
        hi, lo = c.get("limit"), c.get("min_limit")
        tag = "" if c.get("passed") else " FAILED"
        if key == "overshoot_pct" and step is not None and hi is not None:
            sign = 1.0 if step.delta >= 0 else -1.0
            y = step.r_after + sign * float(hi) / 100.0 * abs(step.delta)
            panel.hlines.append((y, step.t_s, t_end, color, f"overshoot limit {hi:g} %{tag}"))
            panel.keep.append(y)
        elif key == "settling_time_s" and step is not None and hi is not None:
            band = sc.metrics.band_pct / 100.0 * abs(step.delta)
            panel.bands.append(
                (
                    step.r_after - band,
                    step.r_after + band,
                    step.t_s,
                    t_end,
                    color,
                    f"±{sc.metrics.band_pct:g} % band",
                )
            )
            panel.vlines.append((step.t_s + float(hi), color, f"settled by {hi:g} s{tag}"))
        elif key in ("steady_state_error", "steady_state_band"):
            r_end = _final_setpoint(sc, ch)
            t0 = max(0.0, sc.duration_s - sc.metrics.steady_window_s)
            if (
                key == "steady_state_error"
            ):  # mean of e = r - y within [min, max]: y within r - max .. r - min
                top = r_end - (float(lo) if lo is not None else -abs(float(hi or 0.0)))
                bottom = r_end - (float(hi) if hi is not None else abs(float(lo or 0.0)))
            else:
                top, bottom = r_end + float(hi or 0.0), r_end - float(hi or 0.0)
            label = "steady-state error limit" if key == "steady_state_error" else "steady-state band"
            panel.bands.append((bottom, top, t0, t_end, color, label + tag))
        elif key == "disturbance_peak_dev" and hi is not None:
            run = runs.get(str(c.get("run")))
            td = first_disturbance_time(sc, run) if run is not None else None
            if td is not None:
                r_d = _setpoint_at(sc, ch, td)
                panel.hlines.append((r_d + float(hi), td, t_end, color, f"peak deviation limit{tag}"))
                panel.hlines.append((r_d - float(hi), td, t_end, color, None))
                panel.keep += [r_d + float(hi), r_d - float(hi)]
        elif key == "disturbance_recovery_s" and hi is not None:
            run = runs.get(str(c.get("run")))
            td = first_disturbance_time(sc, run) if run is not None else None
            if td is not None:
                panel.vlines.append((td + float(hi), color, f"recovered by {hi:g} s{tag}"))


def _final_setpoint(sc: Scenario, ch: str) -> float:
    return _setpoint_at(sc, ch, math.inf)


def _setpoint_at(sc: Scenario, ch: str, t: float) -> float:
    key = f"{ch}_{UNITS[ch][2]}"
    r = float(getattr(sc.initial, key))
    for change in sc.setpoints:
        v = getattr(change, key)
        if change.t_s <= t and v is not None:
            r = float(v)
    return r


def _mark_disturbances(panels: Sequence[_Panel], sc: Scenario, runs: Sequence[RunSpec]) -> list[str]:
    """A dotted line at each disturbance start (a light band while a timed one lasts); legend texts."""
    seen: set[tuple[float, float | None, str, float]] = set()
    for run in runs:
        for d in sc.disturbances if run.disturbances is None else run.disturbances:
            seen.add((d.t_s, d.until_s, d.channel, d.offset_v))
    texts = []
    for t, until, ch, off in sorted(seen, key=lambda x: (x[0], x[3])):
        for p in panels:
            p.vlines.append((t, "0.4", None))
            if until is not None:
                p.bands.append((-math.inf, math.inf, t, until, "0.5", None))
        when = f"{t:g}-{until:g} s" if until is not None else f"from {t:g} s"
        texts.append(f"disturbance {off:+g} V on {ch} {when}")
    return texts


# ---------------------------------------------------------------------------------------------- figure
def plot_scenario(
    sc: Scenario,
    traces: Mapping[str, Sequence[Mapping[str, Any]]],
    out_path: str | Path,
    *,
    labels: Mapping[str, str] | None = None,
    runs: Sequence[RunSpec] | None = None,
    title_suffix: str = "",
    checks: Sequence[Mapping[str, Any]] | None = None,
    trusted: set[str] | None = None,
) -> Path:
    """Draw ``traces`` (legend key -> trend rows) in the scenario's layout and save a PNG.

    ``checks``: the run's evaluated checks (drawn, tabled, PASS/FAIL in the title). ``trusted``: the
    trace keys whose values set the y-limits (default: the runs whose checks all passed, or every run)."""
    plt = _pyplot()
    runs = list(runs) if runs is not None else list(sc.runs)
    labels = dict(labels or {})
    checks = list(checks or [])
    order = list(traces)
    if trusted is None:
        failed_runs = {str(c.get("run")) for c in checks if not c.get("passed")}
        checked = {str(c.get("run")) for c in checks}
        trusted = (
            {k for k in order if k in checked and k not in failed_runs}
            or {k for k in order if k in checked}
            or set(order)
        )
    t_end = sc.duration_s
    if sc.plot.layout == "coordination":
        panels = _coordination_panels(sc, traces, labels, trusted, checks, order)
    else:
        panels = _flow_panels(sc, traces, labels, trusted, checks, order, t_end)
    dist_texts = _mark_disturbances([p for p in panels if p.main], sc, runs)

    heights = [p.height for p in panels]
    n_rows = len(panels) + (1 if checks else 0)
    if checks:
        heights.append(0.17 * len(checks) + 0.1)
    fig, axes = plt.subplots(
        n_rows,
        1,
        figsize=(10.5, 1.25 * sum(heights) + 1.0),
        gridspec_kw={"height_ratios": heights},
        layout="constrained",
    )
    axes = list(np.atleast_1d(axes))
    plot_axes = axes[: len(panels)]
    for ax in plot_axes[1:]:
        ax.sharex(plot_axes[0])
    for ax, panel in zip(plot_axes, panels, strict=True):
        _draw(ax, panel)
        if panel.twin is not None:
            twin_ax = ax.twinx()
            _draw(twin_ax, panel.twin)
            twin_ax.grid(False)
            ax._shsts_twin = twin_ax
        ax.set_xlim(0.0, t_end)
        if ax is not plot_axes[-1]:
            ax.tick_params(labelbottom=False)
    for text in dist_texts:
        plot_axes[0].plot([], [], color="0.4", linestyle=(0, (1, 2)), label=text)
    for ax, panel in zip(plot_axes, panels, strict=True):
        handles, names = ax.get_legend_handles_labels()
        twin = getattr(ax, "_shsts_twin", None)
        if twin is not None:
            h2, n2 = twin.get_legend_handles_labels()
            handles, names = handles + h2, names + n2
        if panel.legend and handles:
            # beside the axes, past the twin axis' tick labels when there is one
            where = {**LEGEND, "bbox_to_anchor": (1.11, 1.0)} if twin is not None else LEGEND
            ax.legend(handles, names, **where)
    plot_axes[-1].set_xlabel("time, s")
    title = f"{sc.figure}: {sc.title}" if sc.figure else sc.title or sc.name
    verdict_color = "black"
    if checks:
        n_ok = sum(bool(c.get("passed")) for c in checks)
        ok = n_ok == len(checks)
        title += f" | {'PASS' if ok else 'FAIL'} ({n_ok}/{len(checks)} checks)"
        verdict_color = PASS_COLOR if ok else FAIL_COLOR
    fig.suptitle(title + title_suffix, fontsize=10, color=verdict_color)
    if checks:
        _checks_table(axes[-1], checks)
    p = Path(out_path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p


def _checks_table(ax: Any, checks: Sequence[Mapping[str, Any]]) -> None:
    ax.axis("off")
    n = len(checks)
    for i, c in enumerate(checks):
        ax.text(
            0.0,
            1.0 - (i + 0.5) / n,
            _check_text(c),
            transform=ax.transAxes,
            fontsize=8,
            family="monospace",
            va="center",
            color=PASS_COLOR if c.get("passed") else FAIL_COLOR,
        )


def _flow_panels(
    sc: Scenario,
    traces: Mapping[str, Sequence[Mapping[str, Any]]],
    labels: Mapping[str, str],
    trusted: set[str],
    checks: Sequence[Mapping[str, Any]],
    order: Sequence[str],
    t_end: float,
) -> list[_Panel]:
    panels: list[_Panel] = []
    for ch in sc.plot.channels:
        name, unit, key = UNITS[ch]
        flow = _Panel(f"{name}, {unit}", height=3.0)
        cmd = _Panel(f"{ch} cmd, V", legend=False)
        for j, (run, rows) in enumerate(traces.items()):
            t = column(rows, "t_s")
            color = COLORS[j % len(COLORS)]
            if j == 0:
                sp = column(rows, f"sp_{ch}_{key}")
                flow.series.append(_Series(t, sp, "setpoint", "k", "--", 1.0, step=True))
                flow.keep += [float(np.nanmin(sp)), float(np.nanmax(sp))] if sp.size else []
            ok = run in trusted
            flow.series.append(
                _Series(t, column(rows, f"{ch}_{key}"), labels.get(run, run), color, trusted=ok)
            )
            cmd.series.append(
                _Series(t, column(rows, f"{ch}_cmd_v"), None, color, width=1.0, step=True, trusted=ok)
            )
        _channel_overlays(flow, sc, ch, checks, order, t_end)
        panels += [flow, cmd]
    return panels


def _coordination_panels(
    sc: Scenario,
    traces: Mapping[str, Sequence[Mapping[str, Any]]],
    labels: Mapping[str, str],
    trusted: set[str],
    checks: Sequence[Mapping[str, Any]],
    order: Sequence[str],
) -> list[_Panel]:
    times_afr = sc.plot.fuel_times_afr
    flows = _Panel("air flow, kg/s" + (" (-- fuel x AFR)" if times_afr else ""), height=3.0)
    afr = _Panel("AFR error, %", height=1.5)
    cmd = _Panel("cmd, V (fuel --, air -)", legend=False)
    fuel = _Panel("fuel flow, L/min", main=False)  # Fig. 12: on its own (twin) axis
    for j, (run, rows) in enumerate(traces.items()):
        t = column(rows, "t_s")
        color = COLORS[j % len(COLORS)]
        lab = labels.get(run, run)
        ok = run in trusted
        if j == 0:
            sp_air = column(rows, "sp_air_kg_s")
            label = "air setpoint" + (" (= fuel setpoint x AFR)" if times_afr else "")
            flows.series.append(_Series(t, sp_air, label, "k", "--", 0.9, step=True))
            if not times_afr:
                sp_f = column(rows, "sp_fuel_lpm")
                fuel.series.append(_Series(t, sp_f, "fuel setpoint", "0.4", ":", 0.9, step=True))
        flows.series.append(_Series(t, column(rows, "actual_air_kg_s"), f"air, {lab}", color, trusted=ok))
        if times_afr:
            need = column(rows, "actual_fuel_kg_s") * column(rows, "sp_afr")
            flows.series.append(_Series(t, need, f"fuel x AFR, {lab}", color, "--", 1.1, trusted=ok))
        else:
            fuel.series.append(
                _Series(t, column(rows, "actual_fuel_lpm"), f"fuel, {lab}", color, "--", 1.1, trusted=ok)
            )
        afr.series.append(_Series(t, 100.0 * column(rows, "ratio_error_actual"), lab, color, trusted=ok))
        cmd.series.append(
            _Series(t, column(rows, "fuel_cmd_v"), None, color, "--", 1.0, step=True, trusted=ok)
        )
        cmd.series.append(_Series(t, column(rows, "air_cmd_v"), None, color, "-", 1.0, step=True, trusted=ok))
    afr.hlines.append((0.0, 0.0, sc.duration_s, "k", None))
    afr.keep.append(0.0)
    for c in checks:
        metric = str(c.get("metric", ""))
        if metric in ("coordination.ratio_error_peak_pct", "coordination.ratio_error_measured_peak_pct"):
            lim = c.get("limit")
            if lim is not None:
                color = _run_color(c.get("run"), order)
                what = "AFR error limit" + (" (readings)" if "measured" in metric else "")
                tag = "" if c.get("passed") else " FAILED"
                t0 = sc.metrics.coordination_from_s
                afr.hlines.append((float(lim), t0, sc.duration_s, color, f"{what} ±{lim:.3g} %{tag}"))
                afr.hlines.append((-float(lim), t0, sc.duration_s, color, None))
                afr.keep += [float(lim), -float(lim)]
    if not times_afr:
        flows.twin = fuel
    return [flows, afr, cmd]
