"""HIL bench: every scenario x every controller into bench.json / bench.md, tables generated, and a
baseline that beats NSMPC on a figure is shown as such."""

from __future__ import annotations

import argparse
import json

from shsts_rt.control.config import CONTROLLER_NAMES
from shsts_rt.hil import bench
from shsts_rt.hil.scenario import load_scenario

SHORT = """
figure: "Fig. T"
title: "short fuel step"
duration_s: 25
initial: {fuel_lpm: 0.0, air_kg_s: 1.0}
setpoints: [{t_s: 0, fuel_lpm: 1.0, air_kg_s: 1.0, afr: 14.7}]
plot: {layout: flows, channels: [fuel]}
checks: [{metric: fuel.overshoot_pct, max: 1.0}]
"""


def test_bench_runs_every_scenario_with_every_controller(tmp_path, capsys):
    sdir = tmp_path / "scenarios"
    sdir.mkdir()
    (sdir / "figt_short.yaml").write_text(SHORT)
    out = tmp_path / "bench"
    code = bench.bench_cli(argparse.Namespace(out=str(out), scenarios=str(sdir), no_plots=True))
    results = json.loads((out / "bench.json").read_text())
    assert isinstance(results, list)
    assert sorted(m["controller"] for m in results) == sorted(CONTROLLER_NAMES)
    assert {m["scenario"] for m in results} == {"figt_short"}
    nsmpc = next(m for m in results if m["controller"] == "nsmpc")
    assert code == (0 if nsmpc["passed"] else 1)
    for m in results:
        assert (out / "figt_short" / m["controller"] / "metrics.json").exists()
        assert m["ticks"] == 25 and m["wall_s"] > 0
    md = (out / "bench.md").read_text()
    assert "| figt_short (Fig. T) |" in md
    for name in CONTROLLER_NAMES:
        assert f"| {name} |" in md
    meta = json.loads((out / "bench_meta.json").read_text())
    speed = meta["speed"]
    assert (
        speed["duration_s"] == 300 and speed["modbus"]["ticks"] == 300 and speed["inprocess"]["ticks"] == 300
    )
    assert "300 s run of `figt_short`" in md


def test_markdown_marks_where_a_baseline_beats_nsmpc(tmp_path):
    p = tmp_path / "figt_short.yaml"
    p.write_text(SHORT)
    sc = load_scenario(p)

    def m(controller, iae, overshoot, passed, settled=True):
        fuel = {
            "iae": iae,
            "overshoot_pct": overshoot,
            "iae_bound": 4.0,
            "settling_time_s": 9.0 if settled else None,
        }
        return {
            "scenario": sc.name,
            "controller": controller,
            "passed": passed,
            "channels": {"fuel": fuel, "air": {}},
            "coordination": None,
            "checks": [{"name": "fuel.overshoot_pct", "value": overshoot, "limit": 1.0, "passed": passed}],
            "runs": {"main": {}},
            "total_ticks": 25,
            "total_wall_s": 0.1,
            "ticks_per_s": 250.0,
        }

    doc = {
        "python": "3",
        "machine": "x",
        "total_wall_s": 1.0,
        "speed": None,
        "results": [m("nsmpc", 5.0, 0.0, True), m("pi", 4.0, 3.0, False), m("ratio", 3.0, 0.0, False, False)],
    }
    md = bench.bench_markdown(doc, [sc], ["nsmpc", "pi", "ratio"])
    assert "| pi | 0/1 | **4.00** | 3.00 |" in md  # lower IAE: bold; higher overshoot: not
    assert "- figt_short: fuel IAE — pi 4.00 vs nsmpc 5.00" in md
    assert "pi fuel.overshoot_pct = 3.00 (limit <= 1)" in md
    # a controller that never reached the setpoint wins nothing, however small its IAE here
    assert "ratio 3.00 vs nsmpc" not in md and "| ratio | 0/1 | 3.00 |" in md


def test_targets_table_prints_the_bench_figures_and_n_a_for_what_is_missing(tmp_path, capsys):
    from shsts_rt.hil import targets

    def fig3(ctl, iae_ratio, overshoot):
        fuel = {"iae_over_bound": iae_ratio, "overshoot_pct": overshoot, "settling_time_s": 8.0}
        return {"scenario": "fig3_fuel_step", "controller": ctl, "passed": True,
                "runs": {"main": {"channels": {"fuel": fuel}}}}  # fmt: skip

    rows = [
        fig3("nsmpc", 1.057, 0.0027),
        fig3("lmpc", 1.026, 0.0235),
        {"scenario": "fuel_gain_high", "controller": "nsmpc", "passed": True,
         "seeds": {"passed": 9, "runs": 10, "checks": {"robustness.rich_ticks": {"max": 2.0}}}},
    ]  # fmt: skip
    table = targets.targets_table(rows, controllers=("nsmpc", "lmpc"))
    lines = table.splitlines()
    assert lines[0] == "| figure | target | nsmpc | lmpc |"
    assert "| Fig 3 fuel step: IAE / dead-time bound | <= 1.05 | 1.06 | 1.03 |" in lines
    assert "| Fig 3: overshoot % | <= 1 | 0.0027 | 0.0235 |" in lines
    assert "| Fig 6: rich time s | 0 | n/a | n/a |" in lines  # no fig6 rows in this bench.json
    assert "| robustness over seeds: runs passed |  | 9/10 | 0/0 |" in lines
    assert lines[-1].endswith("| 2 | 0 |")  # nsmpc's worst seed had 2 rich ticks
    # the command: a file in, the table out; a file that is not a bench.json is a one-line error
    p = tmp_path / "bench.json"
    p.write_text(json.dumps(rows))
    assert targets.main([str(p)]) == 0 and capsys.readouterr().out.startswith("| figure |")
    p.write_text("{}")
    assert targets.main([str(p)]) == 2 and "not a hil bench bench.json" in capsys.readouterr().err
