"""HIL plots: limits drawn, PASS/FAIL, y-limits not set by an unstable run (clipped, marked)."""

from __future__ import annotations

import numpy as np
import pytest

pytest.importorskip("matplotlib")

from shsts_rt.hil import plots  # noqa: E402
from shsts_rt.hil.runner import run_scenario, write_outputs  # noqa: E402
from shsts_rt.hil.scenario import load_scenario  # noqa: E402
from shsts_rt.paths import resolve_scenario  # noqa: E402


def test_an_unstable_series_does_not_set_the_scale():
    t = np.arange(100.0)
    good = np.minimum(t / 10.0, 1.0)
    wild = 5.0 * np.sin(t)  # +-5 around a 0..1 step
    panel = plots._Panel("fuel flow, L/min")
    panel.series += [
        plots._Series(t, good, "good", "b"),
        plots._Series(t, wild, "unstable", "r", trusted=False),
    ]
    lo, hi = plots.robust_ylim(panel)
    assert -0.7 < lo < 0.0 and 1.0 < hi < 1.7  # half a span (+ padding) beyond the trusted data
    everything = plots._Panel("x", series=[plots._Series(t, wild, "u", "r")])
    assert plots.robust_ylim(everything)[1] > 4.9  # with nothing trusted the data sets it


def test_overshoot_and_settling_limits_are_drawn_for_the_step():
    sc = load_scenario(resolve_scenario("fig3_fuel_step"))
    checks = [
        {"metric": "fuel.overshoot_pct", "run": "main", "limit": 1.0, "passed": True, "value": 0.0},
        {"metric": "fuel.settling_time_s", "run": "main", "limit": 20.0, "passed": False, "value": 25.0},
    ]
    panel = plots._Panel("fuel flow, L/min")
    plots._channel_overlays(panel, sc, "fuel", checks, ["main", "nopred"], sc.duration_s)
    (line,) = panel.hlines
    assert line[0] == pytest.approx(1.01) and line[4] == "overshoot limit 1 %"  # 1 % of the 0 -> 1 step
    (band,) = panel.bands
    assert band[:2] == pytest.approx((0.98, 1.02))
    (deadline,) = panel.vlines
    step_t = sc.setpoints[0].t_s
    assert deadline[0] == pytest.approx(step_t + 20.0) and deadline[2].endswith("FAILED")


def test_run_plot_is_written_with_its_verdict(tmp_path, monkeypatch):
    seen = {}
    real = plots._checks_table

    def spy(ax, checks):
        seen["checks"] = list(checks)
        seen["title"] = ax.figure.get_suptitle()
        return real(ax, checks)

    monkeypatch.setattr(plots, "_checks_table", spy)
    sc = load_scenario(resolve_scenario("fig3_fuel_step"))
    res = run_scenario(sc, "nsmpc", inprocess=True)
    written = write_outputs(res, tmp_path, plots_on=True)
    png = tmp_path / "fig3_fuel_step.png"
    assert png in written and png.stat().st_size > 20_000
    assert len(seen["checks"]) == len(res.checks) == 4
    verdict = "PASS" if res.passed else "FAIL"
    assert f"| {verdict} ({sum(c['passed'] for c in res.checks)}/4 checks)" in seen["title"]
