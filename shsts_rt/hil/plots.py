"""PNG plots in the paper's figure layouts (matplotlib: the optional extra ``[plot]``).

matplotlib is imported lazily, with the non-interactive Agg backend, so the HIL runner works without it:
:func:`available` says whether plots can be drawn and :func:`notice` is the one-line message printed
instead.

Layouts (``plot.layout`` in the scenario):

* ``flows`` (Figs 3-5, 10, 11): per channel, the flowmeter reading of every run against the setpoint
  (dashed), the commands underneath; Fig. 3 overlays with/without predictor, Fig. 4 the a1 ±20 % runs,
  Fig. 5 the ±0.1 V runs.
* ``coordination`` (Figs 6-8, 12): the actual fuel mass flow × AFR against the actual air flow on one
  axis (Fig. 12: fuel in g/s on its own axis, as the paper does, because ×14.7 magnifies its noise), the
  actual AFR error underneath, then the commands.

Every disturbance start is a dotted vertical line labelled with its channel and size.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from .evaluate import column
from .scenario import RunSpec, Scenario

UNITS = {"fuel": ("fuel flow", "L/min", "lpm"), "air": ("air flow", "kg/s", "kg_s")}
COLORS = ("tab:blue", "tab:red", "tab:green", "tab:orange", "tab:purple", "tab:brown")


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


def _mark_disturbances(axes: Sequence[Any], sc: Scenario, runs: Sequence[RunSpec]) -> None:
    """A dotted line at each disturbance start (and a light band while a timed one lasts), labelled."""
    seen: set[tuple[float, float | None, str, float]] = set()
    for run in runs:
        for d in sc.disturbances if run.disturbances is None else run.disturbances:
            seen.add((d.t_s, d.until_s, d.channel, d.offset_v))
    for t, until, ch, off in sorted(seen, key=lambda x: (x[0], x[3])):
        for ax in axes:
            ax.axvline(t, color="0.4", linestyle=":", linewidth=1.0)
            if until is not None:
                ax.axvspan(t, until, color="0.5", alpha=0.08, linewidth=0)
        when = f"{t:g}-{until:g} s" if until is not None else f"from {t:g} s"
        # a legend entry (not a text label that could sit on a trace)
        axes[0].plot([], [], color="0.4", linestyle=":", label=f"disturbance {off:+g} V on {ch} {when}")
    if seen:
        axes[0].legend(
            loc=getattr(axes[0], "_shsts_loc", "best"), fontsize=8, ncol=getattr(axes[0], "_shsts_ncol", 1)
        )


def plot_scenario(
    sc: Scenario,
    traces: Mapping[str, Sequence[Mapping[str, Any]]],
    out_path: str | Path,
    *,
    labels: Mapping[str, str] | None = None,
    runs: Sequence[RunSpec] | None = None,
    title_suffix: str = "",
) -> Path:
    """Draw ``traces`` (legend key -> trend rows) in the scenario's layout and save a PNG."""
    plt = _pyplot()
    runs = list(runs) if runs is not None else list(sc.runs)
    labels = dict(labels or {})
    if sc.plot.layout == "coordination":
        fig = _coordination(plt, sc, traces, labels)
    else:
        fig = _flows(plt, sc, traces, labels)
    axes = fig.axes
    _mark_disturbances([a for a in axes if getattr(a, "_shsts_main", False)] or axes, sc, runs)
    title = f"{sc.figure}: {sc.title}" if sc.figure else sc.title or sc.name
    fig.suptitle(title + title_suffix, fontsize=10)
    p = Path(out_path)
    p.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(p, dpi=110)
    plt.close(fig)
    return p


def _flows(
    plt: Any, sc: Scenario, traces: Mapping[str, Sequence[Mapping[str, Any]]], labels: Mapping[str, str]
) -> Any:
    chans = list(sc.plot.channels)
    ratios = []
    for _ in chans:
        ratios += [3, 1]
    fig, axes = plt.subplots(
        len(ratios),
        1,
        figsize=(8, 2.3 * len(chans) + 1.4 * len(chans)),
        sharex=True,
        gridspec_kw={"height_ratios": ratios},
    )
    axes = list(axes) if len(ratios) > 1 else [axes]
    for i, ch in enumerate(chans):
        name, unit, key = UNITS[ch]
        ax, axu = axes[2 * i], axes[2 * i + 1]
        ax._shsts_main = True
        axu._shsts_main = True
        first = True
        for j, (run, rows) in enumerate(traces.items()):
            t = column(rows, "t_s")
            color = COLORS[j % len(COLORS)]
            if first:
                ax.plot(t, column(rows, f"sp_{ch}_{key}"), "k--", linewidth=1.0, label="setpoint")
                first = False
            ax.plot(t, column(rows, f"{ch}_{key}"), color=color, linewidth=1.3, label=labels.get(run, run))
            axu.plot(t, column(rows, f"{ch}_cmd_v"), color=color, linewidth=1.0)
        ax.set_ylabel(f"{name}, {unit}")
        axu.set_ylabel(f"{ch} cmd, V")
        ax.grid(True, alpha=0.3)
        axu.grid(True, alpha=0.3)
        ax.legend(loc="best", fontsize=8)
    axes[-1].set_xlabel("time, s")
    fig.tight_layout(rect=(0, 0, 1, 0.96))
    return fig


def _coordination(
    plt: Any, sc: Scenario, traces: Mapping[str, Sequence[Mapping[str, Any]]], labels: Mapping[str, str]
) -> Any:
    fig, (ax, axr, axu) = plt.subplots(
        3, 1, figsize=(8, 7.5), sharex=True, gridspec_kw={"height_ratios": [3, 1.4, 1.4]}
    )
    for a in (ax, axr, axu):
        a._shsts_main = True
    ax.margins(y=0.2)
    ax._shsts_ncol = 2 if sc.plot.fuel_times_afr else 1
    ax._shsts_loc = "best" if sc.plot.fuel_times_afr else "upper left"
    axf = None if sc.plot.fuel_times_afr else ax.twinx()
    for j, (run, rows) in enumerate(traces.items()):
        t = column(rows, "t_s")
        if j == 0:
            sp_label = "air setpoint" + (" (= fuel setpoint x AFR)" if axf is None else "")
            ax.plot(t, column(rows, "sp_air_kg_s"), color="k", linestyle="--", linewidth=0.8, label=sp_label)
        color = COLORS[j % len(COLORS)]
        lab = labels.get(run, run)
        fuel_kg_s = column(rows, "actual_fuel_kg_s")
        afr = column(rows, "sp_afr")
        ax.plot(t, column(rows, "actual_air_kg_s"), color=color, linewidth=1.4, label=f"air, {lab}")
        if axf is None:
            ax.plot(
                t, fuel_kg_s * afr, color=color, linewidth=1.2, linestyle="--", label=f"fuel x AFR, {lab}"
            )
        else:
            axf.plot(t, fuel_kg_s * 1000.0, color=color, linewidth=1.2, linestyle="--", label=f"fuel, {lab}")
        axr.plot(t, 100.0 * column(rows, "ratio_error_actual"), color=color, linewidth=1.2, label=lab)
        axu.plot(t, column(rows, "fuel_cmd_v"), color=color, linewidth=1.0, linestyle="--")
        axu.plot(t, column(rows, "air_cmd_v"), color=color, linewidth=1.0)
    ax.set_ylabel("air (and fuel x AFR), kg/s" if axf is None else "air flow, kg/s")
    if axf is not None:
        axf.set_ylabel("fuel flow, g/s (dashed)")
        axf.legend(loc="upper right", fontsize=8)
    ax.legend(loc=ax._shsts_loc, fontsize=8, ncol=ax._shsts_ncol)
    axr.set_ylabel("AFR error, %")
    axr.axhline(0.0, color="k", linewidth=0.6)
    axu.set_ylabel("cmd, V\n(fuel --, air -)")
    axu.set_xlabel("time, s")
    for a in (ax, axr, axu):
        a.grid(True, alpha=0.3)
    ax.set_title("actual flows entering the combustor", fontsize=9)
    fig.tight_layout(rect=(0, 0, 1, 0.96))
    return fig
