"""HIL runner: the shipping ControlLoop against the lockstep emulator over loopback Modbus/TCP.

* every paper scenario passes with NSMPC (this is the CI gate: the runner's exit code and ``passed``);
* the Modbus path and the in-process path give the same trajectory to the digit, and a rerun too;
* the output files are what interfaces.md §4 specifies; a failed check gives exit code 1, a bad
  scenario or controller name exit code 2 with a one-sentence error;
* emulator faults scheduled in a scenario really reach the loop (it loses and regains the link).
"""

from __future__ import annotations

import argparse
import csv
import json
import math
from pathlib import Path

import pytest

from shsts_rt.hil import runner
from shsts_rt.hil.scenario import load_scenario, scenario_paths

PAPER = scenario_paths()


def _ns(scenario: Path | str, out: Path, **kw: object) -> argparse.Namespace:
    base = {
        "scenario": str(scenario),
        "out": str(out),
        "controller": None,
        "inprocess": False,
        "no_plots": True,
    }
    base.update(kw)
    return argparse.Namespace(**base)


def _same(a: object, b: object) -> bool:
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return True
    return a == b


@pytest.mark.parametrize("path", PAPER, ids=[p.stem for p in PAPER])
def test_paper_scenario_passes_with_nsmpc(path, tmp_path, capsys):
    code = runner.run_cli(_ns(path, tmp_path))
    out = capsys.readouterr().out
    metrics = json.loads((tmp_path / "metrics.json").read_text())
    assert metrics["controller"] == "nsmpc"
    assert metrics["passed"] is True, out
    assert code == 0, out


def test_modbus_and_inprocess_give_the_same_trajectory_and_a_rerun_the_same_digits():
    sc = load_scenario(scenario_paths()[0].parent / "fig7_air_disturbance.yaml")
    over_modbus = runner.run_scenario(sc)
    in_process = runner.run_scenario(sc, inprocess=True)
    again = runner.run_scenario(sc)
    for other in (in_process, again):
        for ra, rb in zip(over_modbus.runs, other.runs, strict=True):
            assert len(ra.rows) == len(rb.rows) == sc.ticks
            for i, (x, y) in enumerate(zip(ra.rows, rb.rows, strict=True)):
                diff = {k: (x[k], y.get(k)) for k in x if not _same(x[k], y.get(k))}
                assert not diff, f"{ra.run.name} tick {i}: {diff}"
        assert other.checks == over_modbus.checks
    # the disturbance really moved the plant (the comparison is not between two idle runs)
    peak = over_modbus.runs[0].figures["channels"]["air"]["disturbance_peak_dev"]
    assert peak is not None and peak > 0.01


def test_output_files_follow_the_interface(tmp_path):
    path = scenario_paths()[0].parent / "fig3_fuel_step.yaml"
    sc = load_scenario(path)
    runner.run_cli(_ns(path, tmp_path, no_plots=False))
    m = json.loads((tmp_path / "metrics.json").read_text())
    for key in ("scenario", "controller", "passed", "ticks", "wall_s", "channels", "coordination", "checks"):
        assert key in m
    assert m["scenario"] == "fig3_fuel_step" and m["ticks"] == sc.ticks
    for ch in ("fuel", "air"):
        for key in ("iae", "ise", "overshoot_pct", "settling_time_s", "steady_state_error", "tv_input"):
            assert key in m["channels"][ch]
    assert set(m["runs"]) == {"main", "nopred"}
    assert m["runs"]["nopred"]["controller"] == "nsmpc_nopred"  # a reference run keeps its controller
    for c in m["checks"]:
        assert {"name", "value", "limit", "passed"} <= set(c) or {
            "name",
            "value",
            "min_limit",
            "passed",
        } <= set(c)
    with open(tmp_path / "trend.csv", newline="") as fh:
        rows = list(csv.DictReader(fh))
    assert len(rows) == sc.ticks
    for col in (
        "t_s",
        "sp_fuel_lpm",
        "fuel_lpm",
        "actual_fuel_lpm",
        "fuel_cmd_v",
        "air_cmd_v",
        "q_fuel",
        "state",
    ):
        assert col in rows[0]
    assert [float(r["t_s"]) for r in rows[:3]] == [0.0, 1.0, 2.0]
    assert (tmp_path / "trend_nopred.csv").exists()
    png = tmp_path / "fig3_fuel_step.png"
    assert png.exists() and png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_controller_option_overrides_the_scenario_but_not_reference_runs(tmp_path):
    path = scenario_paths()[0].parent / "fig3_fuel_step.yaml"
    runner.run_cli(_ns(path, tmp_path, controller="pi", inprocess=True))
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["controller"] == "pi"
    assert m["runs"]["main"]["controller"] == "pi"
    assert m["runs"]["nopred"]["controller"] == "nsmpc_nopred"


def test_a_failed_check_gives_exit_code_1(tmp_path, capsys):
    p = tmp_path / "figf.yaml"
    p.write_text(
        """
duration_s: 30
initial: {fuel_lpm: 0.0, air_kg_s: 1.0}
setpoints: [{t_s: 0, fuel_lpm: 1.0, air_kg_s: 1.0, afr: 14.7}]
checks:
  - {metric: fuel.iae, max: 0.5}   # impossible: the 3 s dead time alone costs 4 L/min s
"""
    )
    code = runner.run_cli(_ns(p, tmp_path / "out", inprocess=True))
    m = json.loads((tmp_path / "out" / "metrics.json").read_text())
    assert code == 1 and m["passed"] is False
    assert m["checks"][0]["value"] >= 4.0  # at least the dead-time bound
    assert "FAIL" in capsys.readouterr().out


def test_bad_scenario_and_bad_controller_give_exit_code_2(tmp_path, capsys):
    p = tmp_path / "figb.yaml"
    p.write_text(
        "duration_s: 10\nsetpoints: [{t_s: 0, fuel_lpm: 1.0, air_kg_s: 1.0}]\n"
        "checks: [{metric: x.y, max: 1}]\n"
    )
    assert runner.run_cli(_ns(p, tmp_path / "o1")) == 2
    err = capsys.readouterr().err
    assert "checks[0].metric: unknown metric 'x.y'" in err and str(p) in err
    good = scenario_paths()[0]
    assert runner.run_cli(_ns(good, tmp_path / "o2", controller="fancy")) == 2
    assert "--controller: unknown controller 'fancy'" in capsys.readouterr().err
    assert not (tmp_path / "o1").exists() and not (tmp_path / "o2").exists()  # nothing half-written


def test_refused_setpoint_stops_the_run_with_the_daemons_reason(tmp_path, capsys):
    p = tmp_path / "figr.yaml"
    p.write_text(
        """
duration_s: 20
initial: {fuel_lpm: 1.0, air_kg_s: 1.0}
setpoints:
  - {t_s: 0, fuel_lpm: 1.0, air_kg_s: 1.0, afr: 14.7}
  - {t_s: 5, fuel_lpm: 9.0}   # 9 L/min with 1 kg/s of air is rich: the daemon must refuse it
checks: [{metric: fuel.iae, max: 100}]
"""
    )
    assert runner.run_cli(_ns(p, tmp_path / "out", inprocess=True)) == 1
    err = capsys.readouterr().err
    assert "refused the setpoint change at t = 5 s" in err and "rich" in err


def test_scheduled_emulator_fault_reaches_the_loop(tmp_path):
    p = tmp_path / "figd.yaml"
    p.write_text(
        """
duration_s: 30
initial: {fuel_lpm: 1.0, air_kg_s: 1.0}
setpoints: [{t_s: 0, fuel_lpm: 1.0, air_kg_s: 1.0, afr: 14.7}]
faults: [{t_s: 10, kind: drop_connections}]
checks: [{metric: fuel.iae, max: 100}]
"""
    )
    sc = load_scenario(p)
    res = runner.run_scenario(sc)
    run = res.runs[0]
    lost = [e for e in run.events if e["event"] == "link lost"]
    assert [e["tick"] for e in lost] == [10], run.events
    assert run.rows[10]["link"] is False and run.rows[10]["state"] == "hold"
    assert run.rows[-1]["state"] == "normal" and run.rows[-1]["link"] is True
    restored = [e for e in run.events if e["event"] == "link restored"]
    assert [e["tick"] for e in restored] == [11] and run.rows[-1]["reconnects"] == 1
    # the tick that lost the link wrote nothing, so in lockstep the plant did not step: one tick behind
    assert run.rows[9]["plant_t_s"] == 9.0 and run.rows[-1]["plant_t_s"] == run.rows[-1]["t_s"] - 1.0
    with pytest.raises(runner.ScenarioRunError, match="faults need the Modbus path"):
        runner.run_scenario(sc, inprocess=True)


def test_without_matplotlib_plots_are_skipped_with_a_notice(tmp_path, capsys, monkeypatch):
    from shsts_rt.hil import plots

    monkeypatch.setattr(plots, "available", lambda: False)
    path = scenario_paths()[0].parent / "fig11_air_step_experiment.yaml"
    runner.run_cli(_ns(path, tmp_path, no_plots=False, inprocess=True))
    err = capsys.readouterr().err
    assert "plots skipped: matplotlib is not installed" in err
    assert (tmp_path / "metrics.json").exists() and not list(tmp_path.glob("*.png"))


def test_the_runner_does_not_import_matplotlib_until_it_draws():
    import subprocess
    import sys

    code = "import sys, shsts_rt.hil.runner, shsts_rt.hil.bench; print('matplotlib' in sys.modules)"
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True).stdout
    assert out.strip() == "False"


def test_command_line_wiring(tmp_path):
    from shsts_rt.cli import main

    path = scenario_paths()[0].parent / "fig5_fuel_disturbance.yaml"
    code = main(["hil", "run", str(path), "--out", str(tmp_path), "--inprocess", "--no-plots"])
    m = json.loads((tmp_path / "metrics.json").read_text())
    assert m["transport"] == "inprocess" and m["scenario"] == "fig5_fuel_disturbance"
    assert code == (0 if m["passed"] else 1)
    assert set(m["runs"]) == {"plus", "minus"}
    # the two runs really differ: +0.1 V pushes the fuel up, -0.1 V down
    assert m["runs"]["plus"]["channels"]["fuel"]["disturbance_peak_dev"] > 0.05
    assert m["runs"]["minus"]["channels"]["fuel"]["disturbance_peak_dev"] > 0.05


def test_an_unscheduled_link_fault_fails_the_run(tmp_path, monkeypatch):
    from shsts_rt.io import inprocess
    from shsts_rt.io.port import LinkDown

    real = inprocess.InProcessPort.read_inputs
    calls = {"n": 0}

    async def flaky(self):
        calls["n"] += 1
        if calls["n"] == 5:
            raise LinkDown("injected by the test")
        return await real(self)

    monkeypatch.setattr(inprocess.InProcessPort, "read_inputs", flaky)
    sc = load_scenario(scenario_paths()[0].parent / "fig5_fuel_disturbance.yaml")
    res = runner.run_scenario(sc, inprocess=True)
    bad = [c for c in res.checks if c["metric"] == "link_faults"]
    assert [c["run"] for c in bad] == ["plus"] and bad[0]["value"] == 1.0
    assert res.passed is False


def test_alarm_events_come_out_in_the_same_order_whatever_the_hash_seed(tmp_path):
    """Two alarms raised in one tick (air_bad and fallback_hold: a -0.6 V air upset at rest is beyond any
    model error, the reading BAD at tick 24) are logged in the tick's stage order, not a set's hash order:
    a set of strings iterates differently per process (PYTHONHASHSEED), and two bench runs of the same
    code listed the events in different orders. (The case was lmpc's hold on air_delay_2s at tick 263
    until the air's noise check stopped reading an upset's ramp as noise.)"""
    import os
    import subprocess
    import sys

    sc = tmp_path / "upset.yaml"
    sc.write_text(
        """
duration_s: 40
initial: {fuel_lpm: 5.230769, air_kg_s: 1.0}
setpoints: [{t_s: 0, fuel_lpm: 5.230769, air_kg_s: 1.0, afr: 14.7}]
disturbances: [{channel: air, t_s: 20, offset_v: -0.6}]
checks: [{metric: fuel.iae, max: 1000}]
"""
    )
    events = []
    for seed in ("1", "2", "3"):
        out = tmp_path / f"h{seed}"
        subprocess.run(
            [sys.executable, "-m", "shsts_rt", "hil", "run", str(sc), "--controller", "nsmpc", "--inprocess",
             "--no-plots", "--out", str(out)],
            cwd=Path(__file__).resolve().parents[1], env={**os.environ, "PYTHONHASHSEED": seed},
            capture_output=True, text=True, check=False,
        )  # fmt: skip
        doc = json.loads((out / "metrics.json").read_text())
        evs = [(e.get("tick"), e.get("event"), e.get("alarm")) for e in doc["runs"]["main"]["events"]]
        events.append(evs)
    same_tick = [e for e in events[0] if e[1] == "alarm raised" and e[0] == 24]
    assert len(same_tick) >= 2  # the case this test is about: more than one alarm raised in one tick
    assert events[0] == events[1] == events[2]
