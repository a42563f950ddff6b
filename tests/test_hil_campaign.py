"""Robustness figures on constructed rows, and `hil campaign` end to end on a tiny spec (issue 11 item 4,
issue 14 seeds). The trajectories are built by hand so every expected number follows from the
construction; the campaign tests run a 30 s scenario for 2 draws."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import pytest

from shsts_rt.hil import bench, campaign, evaluate
from shsts_rt.hil.scenario import load_scenario

DENSITY = 0.78


def _scenario(tmp_path: Path, text: str, name: str = "robt"):
    p = tmp_path / f"{name}.yaml"
    p.write_text(text)
    return load_scenario(p)


def _rows(n: int, *, fuel_lpm=1.0, air=1.0, act_fuel=None, act_air=None, states=None, fuel_cmd=None):
    act_fuel = np.full(n, fuel_lpm) if act_fuel is None else np.asarray(act_fuel, dtype=float)
    act_air = np.full(n, air) if act_air is None else np.asarray(act_air, dtype=float)
    fuel_cmd = np.zeros(n) if fuel_cmd is None else fuel_cmd
    return [
        {
            "t_s": float(k),
            "sp_fuel_lpm": fuel_lpm,
            "sp_air_kg_s": air,
            "sp_afr": 14.7,
            "fuel_lpm": float(act_fuel[k]),
            "air_kg_s": float(act_air[k]),
            "actual_fuel_lpm": float(act_fuel[k]),
            "actual_air_kg_s": float(act_air[k]),
            "actual_fuel_kg_s": float(act_fuel[k]) * DENSITY / 60.0,
            "fuel_cmd_v": float(fuel_cmd[k]),
            "air_cmd_v": 0.0,
            "state": "normal" if states is None else states[k],
        }
        for k in range(n)
    ]


# --- robustness metrics on synthetic rows --------------------------------------------------------------
FLAT = """
duration_s: 100
setpoints: [{t_s: 0, fuel_lpm: 4.0, air_kg_s: 0.8, afr: 14.7}]
"""

UPSET = """
duration_s: 100
setpoints: [{t_s: 0, fuel_lpm: 4.0, air_kg_s: 0.8, afr: 14.7}]
disturbances: [{channel: air, t_s: 50, offset_v: -0.1}]
"""


def test_a_rich_tick_is_counted_and_zero_fuel_is_not(tmp_path):
    sc = _scenario(tmp_path, FLAT)
    fuel = np.full(100, 4.0)  # 0.052 kg/s
    air = np.full(100, 0.8)  # AFR 15.38
    fuel[:3] = 0.0  # start from rest: no fuel, no ratio (not rich)
    air[:3] = 0.0
    air[40] = 0.70  # AFR 13.46 < 14.0: one rich tick
    air[41] = 0.73  # AFR 14.04: lean enough
    rows = _rows(100, fuel_lpm=4.0, air=0.8, act_fuel=fuel, act_air=air)
    r = evaluate.robustness_metrics(rows, 14.0, sc, sc.runs[0], {"fuel": 3.0, "air": 1.0})
    assert r["rich_ticks"] == 1.0 and r["rich_ticks_total"] == 1.0
    assert r["afr_min_actual"] == pytest.approx(0.70 / (4.0 * DENSITY / 60.0))
    assert r["hold_entries"] == 0.0 and r["safe_entries"] == 0.0
    # as a check of the scenario's: fails at 1 against max 0
    figs = {
        "main": evaluate.run_metrics(
            sc, sc.runs[0], rows, dead_times_s={"fuel": 3.0, "air": 1.0}, density_kg_l=DENSITY, afr_min=14.0
        )
    }
    assert evaluate.metric_value(figs["main"], "robustness.rich_ticks") == 1.0


def test_rich_ticks_inside_an_upsets_causal_window_count_only_in_the_total(tmp_path):
    sc = _scenario(tmp_path, UPSET)
    air = np.full(100, 0.8)
    air[50:53] = 0.70  # t 50, 51, 52: inside [50, 50 + 1 s air delay + 1 s tick]
    air[53] = 0.70  # t 53: the loop has had a reading of the upset and a tick to act: counts
    rows = _rows(100, fuel_lpm=4.0, air=0.8, act_air=air)
    r = evaluate.robustness_metrics(rows, 14.0, sc, sc.runs[0], {"fuel": 3.0, "air": 1.0})
    assert r["rich_ticks_total"] == 4.0
    assert r["rich_ticks"] == 1.0


def test_hold_and_safe_entries_are_counted_as_transitions(tmp_path):
    states = ["start"] + ["normal"] * 10 + ["hold"] * 3 + ["safe"] * 4 + ["normal"] * 5 + ["hold"] * 2
    states += ["normal"] * (40 - len(states))
    rows = _rows(40, states=states)
    r = evaluate.robustness_metrics(rows, 14.0)
    assert r["hold_entries"] == 2.0  # two separate hold episodes, each entered once
    assert r["safe_entries"] == 1.0
    clean = evaluate.robustness_metrics(_rows(40), 14.0)
    assert clean["hold_entries"] == 0.0 and clean["safe_entries"] == 0.0


def test_a_limit_cycle_is_detected_and_settled_noise_or_a_slow_approach_is_not(tmp_path):
    sc = _scenario(tmp_path, FLAT)
    t = np.arange(100.0)
    rng = np.random.default_rng(3)
    # a sustained oscillation of +-0.2 L/min (5 % of 4 L/min) with a 9 s period
    cycling = 4.0 + 0.2 * np.sin(2 * np.pi * t / 9.0)
    r = evaluate.limit_cycle_metrics(sc, sc.runs[0], _rows(100, fuel_lpm=4.0, act_fuel=cycling), "fuel")
    assert r["oscillation_pct"] == pytest.approx(5.0, abs=0.3)
    # settled with flowmeter-like noise (sigma 0.003 L/min): far inside 1 %
    noisy = 4.0 + rng.normal(0.0, 0.003, t.size)
    r = evaluate.limit_cycle_metrics(sc, sc.runs[0], _rows(100, fuel_lpm=4.0, act_fuel=noisy), "fuel")
    assert r["oscillation_pct"] < 0.5
    # a slow exponential approach (tau 30 s, still 0.2 L/min off at the end) is a drift, not a cycle
    creeping = 4.0 - 5.0 * np.exp(-t / 30.0)
    r = evaluate.limit_cycle_metrics(sc, sc.runs[0], _rows(100, fuel_lpm=4.0, act_fuel=creeping), "fuel")
    assert r["oscillation_pct"] < 0.5
    # the command oscillation in V, same window
    u = 2.0 + 0.3 * np.sin(2 * np.pi * t / 9.0)
    r = evaluate.limit_cycle_metrics(sc, sc.runs[0], _rows(100, fuel_lpm=4.0, fuel_cmd=u), "fuel")
    assert r["cmd_oscillation_v"] == pytest.approx(0.3, abs=0.03)


def test_oscillation_windows_are_the_tails_of_hold_constant_windows(tmp_path):
    sc = _scenario(
        tmp_path,
        """
duration_s: 100
setpoints: [{t_s: 0, fuel_lpm: 4.0, air_kg_s: 0.8, afr: 14.7}, {t_s: 60, fuel_lpm: 4.4}]
disturbances: [{channel: fuel, t_s: 80, offset_v: 0.1, until_s: 90}]
""",
    )
    assert evaluate.hold_constant_windows(sc, sc.runs[0]) == [
        (0.0, 60.0),
        (60.0, 80.0),
        (80.0, 90.0),
        (90.0, 100.0),
    ]
    t = np.arange(100.0)
    # oscillating only in 20-40 s: not in the tail [40, 60) of the only window >= 30 s: not a limit cycle
    fuel = np.where((t >= 20) & (t < 40), 4.0 + 0.2 * np.sin(2 * np.pi * t / 9.0), 4.0)
    r = evaluate.limit_cycle_metrics(sc, sc.runs[0], _rows(100, fuel_lpm=4.0, act_fuel=fuel), "fuel")
    assert r["oscillation_pct"] == pytest.approx(0.0, abs=1e-9)
    fuel = np.where(t >= 45, 4.0 + 0.2 * np.sin(2 * np.pi * t / 9.0), 4.0)
    r = evaluate.limit_cycle_metrics(sc, sc.runs[0], _rows(100, fuel_lpm=4.0, act_fuel=fuel), "fuel")
    assert r["oscillation_pct"] > 3.0


def test_actual_sigma_is_the_detrended_spread_over_the_steady_window(tmp_path):
    sc = _scenario(tmp_path, FLAT)
    t = np.arange(100.0)
    alt = np.where(t % 2 == 0, 0.01, -0.01)  # +-0.01: sigma exactly 0.01 over an even window
    fuel = 4.0 + 0.001 * t + alt  # a ramp under it is removed (detrended)
    r = evaluate.limit_cycle_metrics(sc, sc.runs[0], _rows(100, fuel_lpm=4.0, act_fuel=fuel), "fuel")
    assert r["actual_sigma"] == pytest.approx(0.01, rel=0.02)
    # ending in safe (fuel cut, sigma 0) is not a quiet loop: undefined
    states = ["normal"] * 90 + ["safe"] * 10
    r = evaluate.limit_cycle_metrics(
        sc, sc.runs[0], _rows(100, fuel_lpm=4.0, act_fuel=fuel, states=states), "fuel"
    )
    assert r["actual_sigma"] is None


def test_step_t_s_names_the_measured_step_and_is_validated(tmp_path):
    sc = _scenario(
        tmp_path,
        """
duration_s: 100
initial: {fuel_lpm: 0.0, air_kg_s: 0.0}
setpoints: [{t_s: 0, fuel_lpm: 3.4, air_kg_s: 0.65, afr: 14.7}, {t_s: 60, fuel_lpm: 5.230769, air_kg_s: 1.0}]
metrics: {step_t_s: 60}
""",
    )
    step = evaluate.main_step(sc, "fuel")
    assert step is not None and step.t_s == 60 and step.r_before == 3.4  # not the larger 0 -> 3.4 start
    with pytest.raises(Exception, match=r"metrics\.step_t_s: no setpoint change at 50 s"):
        _scenario(
            tmp_path,
            """
duration_s: 100
setpoints: [{t_s: 0, fuel_lpm: 3.4, air_kg_s: 0.65, afr: 14.7}, {t_s: 60, fuel_lpm: 5.0}]
metrics: {step_t_s: 50}
""",
            name="robt_bad",
        )


# --- the campaign -------------------------------------------------------------------------------------
SHORT = """
figure: "robustness"
title: "short start from rest"
duration_s: 30
seed: 1
initial: {fuel_lpm: 0.0, air_kg_s: 0.0}
setpoints: [{t_s: 0, fuel_lpm: 1.0, air_kg_s: 1.0, afr: 14.7}]
metrics: {coordination: true}
checks:
  - {metric: robustness.rich_ticks, max: 0}
  - {metric: robustness.safe_entries, max: 0}
  - {metric: fuel.overshoot_pct, max: 5.0}
"""

SPEC = """
name: tiny
scenarios: [short]
controllers: [nsmpc, pi]
draws: 2
draw_seed: 11
seeds: [3]
ranges:
  fuel.gain_scale: {low: 0.7, high: 1.5}
  fuel.delay_s: {low: 2.0, high: 4.0}
  noise_scale: {low: 1.0, high: 2.0, scales: [sensors.fuel_sigma_lpm, sensors.air_sigma_kg_s]}
"""


@pytest.fixture
def tiny(tmp_path):
    (tmp_path / "short.yaml").write_text(SHORT)
    spec = tmp_path / "tiny.yaml"
    spec.write_text(SPEC)
    return spec


def _ns(spec, out, **kw):
    return argparse.Namespace(
        spec=str(spec),
        out=str(out),
        workers=kw.get("workers", 1),
        scheduler=kw.get("scheduler"),
        no_plots=kw.get("no_plots", False),
    )


def test_tiny_campaign_writes_its_outputs_and_resumes_without_rerunning(tiny, tmp_path, monkeypatch):
    out = tmp_path / "camp"
    code = campaign.campaign_cli(_ns(tiny, out))
    doc = json.loads((out / "campaign.json").read_text())
    runs = doc["runs"]
    assert len(runs) == 2 * 2 * 1  # draws x controllers x seeds
    assert {r["controller"] for r in runs} == {"nsmpc", "pi"}
    for r in runs:
        assert r["error"] is None and r["seed"] == 3
        assert 0.7 <= r["params"]["fuel.gain_scale"] <= 1.5 and 2.0 <= r["params"]["fuel.delay_s"] <= 4.0
        # the draw reached the plant: the scaled sigma is the default times the factor
        assert r["overrides"]["sensors.fuel_sigma_lpm"] == pytest.approx(0.003 * r["params"]["noise_scale"])
        assert [c["name"] for c in r["checks"]] == [
            "robustness.rich_ticks",
            "robustness.safe_entries",
            "fuel.overshoot_pct",
        ]
        assert r["passed"] == all(c["passed"] for c in r["checks"])
        assert (out / "runs" / f"{r['id']}.json").exists()
    # both draws differ, and each is the same for both controllers
    d = {(r["draw"], r["controller"]): r["params"] for r in runs}
    assert d[(0, "nsmpc")] == d[(0, "pi")] and d[(0, "nsmpc")] != d[(1, "nsmpc")]
    assert code == 0  # completed, no target set
    md = (out / "campaign.md").read_text()
    assert "| nsmpc | 2 |" in md and "| pi | 2 |" in md and "worst run" in md and "median" in md
    assert (out / "failures.png").stat().st_size > 1000
    assert doc["timing"]["runs_executed"] == 4

    def boom(task):
        raise AssertionError(f"rerun of {task['id']}")

    monkeypatch.setattr(campaign, "execute", boom)
    assert campaign.campaign_cli(_ns(tiny, out)) == 0
    again = json.loads((out / "campaign.json").read_text())
    assert again["timing"]["runs_executed"] == 0 and again["timing"]["runs_skipped"] == 4
    assert [r["passed"] for r in again["runs"]] == [r["passed"] for r in runs]


def test_a_changed_draw_is_rerun_not_taken_from_the_folder(tiny, tmp_path):
    out = tmp_path / "camp"
    c = campaign.load_campaign(tiny)
    campaign.run_campaign(c, out, plots_on=False)
    spec2 = tmp_path / "tiny2.yaml"
    spec2.write_text(SPEC.replace("draw_seed: 11", "draw_seed: 12").replace("name: tiny", "name: tiny"))
    doc = campaign.run_campaign(campaign.load_campaign(spec2), out, plots_on=False)
    assert doc["timing"]["runs_executed"] == 4  # same ids, other draws: nothing reused


def test_draws_do_not_depend_on_the_number_of_draws(tiny):
    spec = campaign.load_campaign(tiny).spec
    import dataclasses

    big = dataclasses.replace(spec, draws=50)
    assert campaign.draw_params(spec, 1) == campaign.draw_params(big, 1)
    vals = [campaign.draw_params(big, i)["fuel.gain_scale"] for i in range(50)]
    assert min(vals) >= 0.7 and max(vals) <= 1.5 and np.ptp(vals) > 0.4  # spread over the range


def test_a_missed_pass_rate_target_exits_1(tiny, tmp_path):
    tiny.write_text(SPEC + "min_pass_rate: {nsmpc: 1.0}\n")
    out = tmp_path / "camp"
    code = campaign.campaign_cli(_ns(tiny, out, no_plots=True))
    s = json.loads((out / "campaign.json").read_text())["summary"]["controllers"]["nsmpc"]
    assert code == (0 if s["passed"] == s["runs"] else 1)
    assert s["target_met"] == (s["passed"] == s["runs"])


BAD_SPEC = """
scenarios: [short, no_such_scenario]
controllers: [nsmpc, nosuchctl]
draws: 0
seeds: []
ranges:
  fuel.gain_scal: {low: 0.7, high: 1.5}
  air.gain_scale: {low: 1.3, high: 0.7}
  fuel.delay_s: {low: -1.0, high: 2.0}
  noise_scale: {low: 1.0, high: 2.0, scales: [sensors.fuel_sigma]}
  fuel.a1_scale: {low: 0.7, hi: 1.3}
"""


def test_a_bad_spec_is_rejected_with_every_key_path(tiny, tmp_path, capsys):
    bad = tmp_path / "bad.yaml"
    bad.write_text(BAD_SPEC)
    out = tmp_path / "never"
    assert campaign.campaign_cli(_ns(bad, out)) == 2
    err = capsys.readouterr().err
    # field problems and cross-file problems, all in one go, each with its key path
    assert "draws: must be >= 1" in err
    assert "ranges.fuel.a1_scale.hi: unknown key" in err
    assert "ranges.air.gain_scale.high: must be >= low" in err
    assert "scenarios[1]: no such scenario 'no_such_scenario'" in err
    assert "controllers[1]: unknown controller 'nosuchctl'" in err
    assert "ranges.fuel.gain_scal: no numeric plant parameter 'fuel.gain_scal'" in err
    assert "ranges.fuel.delay_s.low: " in err and "must be >= 0" in err
    assert "ranges.noise_scale.scales[0]: no numeric plant parameter 'sensors.fuel_sigma'" in err
    assert "scenarios[0]" not in err  # the valid entry is not reported
    assert not out.exists()
    # the cross-field rules (run once the fields are valid)
    bad.write_text(SPEC.replace("seeds: [3]", "seeds: []") + "min_pass_rate: {lmpcx: 0.9}\n")
    assert campaign.campaign_cli(_ns(bad, out)) == 2
    err = capsys.readouterr().err
    assert "seeds: must have at least one entry" in err
    assert "min_pass_rate.lmpcx: is not one of the campaign's controllers" in err
    assert not out.exists()


def test_process_pool_gives_the_same_records_as_inline(tiny, tmp_path):
    c = campaign.load_campaign(tiny)
    a = campaign.run_campaign(c, tmp_path / "a", workers=1, plots_on=False)["runs"]
    b = campaign.run_campaign(c, tmp_path / "b", workers=2, plots_on=False)["runs"]
    strip = [{k: v for k, v in r.items() if k != "wall_s"} for r in a]
    assert strip == [{k: v for k, v in r.items() if k != "wall_s"} for r in b]


def test_dask_cluster_runs_the_same_code_path(tiny, tmp_path):
    pytest.importorskip("distributed")
    from distributed import LocalCluster

    c = campaign.load_campaign(tiny)
    inline = campaign.run_campaign(c, tmp_path / "inline", plots_on=False)["runs"]
    with LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cl:
        doc = campaign.run_campaign(c, tmp_path / "dask", scheduler=cl.scheduler_address, plots_on=False)
    assert doc["timing"]["scheduler"] == cl.scheduler_address and doc["timing"]["runs_executed"] == 4
    strip = [{k: v for k, v in r.items() if k != "wall_s"} for r in inline]
    assert strip == [{k: v for k, v in r.items() if k != "wall_s"} for r in doc["runs"]]


def test_worst_run_and_quantiles_from_records():
    recs = [
        {
            "id": f"r{i}",
            "seed": i,
            "params": {"p": float(i)},
            "passed": v <= 1.0,
            "checks": [{"name": "x", "value": v, "limit": 1.0, "passed": v <= 1.0}],
        }
        for i, v in enumerate([0.5, 3.0, 0.2, 1.0, 2.0])
    ]
    recs.append(
        {
            "id": "r5",
            "seed": 5,
            "params": {"p": 5.0},
            "passed": False,
            "checks": [{"name": "x", "value": None, "limit": 1.0, "passed": False}],
        }
    )
    st = campaign.check_stats(recs)["x"]
    assert st["passed"] == 3 and st["runs"] == 6
    assert st["worst"]["id"] == "r5"  # undefined (a step that never settled) is the worst
    assert st["spread"]["min"] == 0.2 and st["spread"]["median"] == 1.0 and st["spread"]["max"] == 3.0
    assert st["spread"]["undefined"] == 1
    del recs[5]
    assert campaign.check_stats(recs)["x"]["worst"]["id"] == "r1"
    seeds = bench.seed_stats(recs)
    assert seeds["passed"] == 3 and seeds["runs"] == 5 and seeds["checks"]["x"]["worst_seed"] == 1
    # a tie names the same worst run whatever order the runs finished in (the bench's pool order varies)
    tied = [
        {
            "id": f"t{i}",
            "seed": i,
            "passed": True,
            "checks": [{"name": "x", "value": 0.5, "limit": 1.0, "passed": True}],
        }
        for i in (3, 1, 2)
    ]
    for order in (tied, tied[::-1], tied[1:] + tied[:1]):
        assert bench.seed_stats(order)["checks"]["x"]["worst_seed"] == 1
    infl = campaign.influence(recs, ["p"])
    assert infl["p"] is not None and 0.0 <= infl["p"] <= 1.0


# --- seeds in the bench ---------------------------------------------------------------------------------
NOISELESS = SHORT.replace('title: "short start from rest"', 'title: "noise off"') + (
    "plant: {sensors.noise: false}\n"
)


def test_bench_runs_noisy_scenarios_over_ten_seeds(tmp_path):
    (tmp_path / "short.yaml").write_text(SHORT)
    (tmp_path / "quiet.yaml").write_text(NOISELESS)
    scs = [load_scenario(tmp_path / "short.yaml"), load_scenario(tmp_path / "quiet.yaml")]
    assert bench.is_noisy(scs[0]) and not bench.is_noisy(scs[1])
    out = tmp_path / "bench"
    doc = bench.run_bench(
        scs[:1],
        ["nsmpc", "pi"],
        out,
        plots_on=False,
        speed=False,
        robustness=scs[1:],
        seeds=10,
        workers=1,
        log=lambda m: None,
    )
    results = json.loads((out / "bench.json").read_text())
    assert isinstance(results, list) and len(results) == 4  # still one metrics object per row
    for m in results:
        if m["scenario"] == "short":
            st = m["seeds"]
            assert st["seeds"] == list(range(1, 11)) and st["runs"] == 10
            assert 0 <= st["passed"] <= 10 and st["pass_rate"] == st["passed"] / 10
            ov = st["checks"]["fuel.overshoot_pct"]
            assert ov["min"] <= ov["median"] <= ov["max"]
        else:
            assert "seeds" not in m  # noise off: one seed is the whole story
    assert doc["seeds"]["runs"] == 20
    md = (out / "bench.md").read_text()
    assert "# Seeds: every noisy scenario over seeds 1-10" in md and "# Robustness" in md
    assert "| quiet |" in md
    assert not math.isnan(doc["seeds"]["wall_s"])


def test_progress_bar_on_a_terminal_and_in_a_log():
    import io

    class Tty(io.StringIO):
        def isatty(self):
            return True

    tty = Tty()
    show = campaign.progress_bar("c", stream=tty)
    for k in range(5):
        show(k, 4)
    text = tty.getvalue()
    assert "\rc [" in text and "4/4 runs" in text and "runs/s" in text and text.endswith("\n")
    log = io.StringIO()
    show = campaign.progress_bar("c", stream=log)
    for k in range(0, 21):
        show(k, 20)
    lines = log.getvalue().splitlines()
    assert lines[0] == "c: 0/20 runs" and lines[-1] == "c: 20/20 runs" and len(lines) == 11  # per 10 %


# --- the shipped files ----------------------------------------------------------------------------------
def test_robustness_scenarios_share_the_programme_and_checks_and_differ_by_the_plant():
    from shsts_rt.hil.scenario import DEFAULT_SCENARIO_DIR, scenario_paths

    paths = scenario_paths(DEFAULT_SCENARIO_DIR / "robustness")
    scs = {p.stem: load_scenario(p) for p in paths}
    assert len(scs) >= 13 and "nominal" in scs
    ref = scs["nominal"]
    plants = set()
    for name, sc in scs.items():
        for key in ("setpoints", "disturbances", "runs", "metrics", "checks", "initial", "duration_s"):
            assert getattr(sc, key) == getattr(ref, key), f"{name}.{key} differs from nominal.yaml"
        assert not sc.faults and bench.is_noisy(sc)  # fault-free, sensor noise on: seeds apply
        plants.add(tuple(sorted(sc.plant.items())))
    assert len(plants) == len(scs)  # one variation (or combination) each


@pytest.mark.parametrize("spec", sorted(p.name for p in campaign.DEFAULT_CAMPAIGN_DIR.glob("*.yaml")))
def test_every_committed_campaign_spec_is_valid_and_covers_the_issue_ranges(spec):
    c = campaign.load_campaign(campaign.DEFAULT_CAMPAIGN_DIR / spec)
    r = c.spec.ranges
    assert c.spec.draws >= 100 and "nsmpc" in c.spec.controllers
    assert (r["fuel.gain_scale"].low, r["fuel.gain_scale"].high) == (0.7, 1.5)
    assert (r["air.gain_scale"].low, r["air.gain_scale"].high) == (0.7, 1.3)
    assert (r["fuel.a1_scale"].low, r["fuel.a1_scale"].high) == (0.7, 1.3)
    assert (r["fuel.delay_s"].low, r["fuel.delay_s"].high) == (2.0, 4.0)
    assert (r["air.delay_s"].low, r["air.delay_s"].high) == (1.0, 2.0)
    assert r["noise_scale"].high == 2.0 and set(r["noise_scale"].scales) == {
        "sensors.fuel_sigma_lpm",
        "sensors.air_sigma_kg_s",
    }
    if spec == "robustness.yaml":
        assert c.spec.draws == 200 and "pi" in c.spec.controllers
        assert c.spec.min_pass_rate == {"nsmpc": 0.97}


def test_the_out_of_sample_programmes_keep_the_robustness_checks_on_programmes_of_their_own():
    from shsts_rt.hil.scenario import DEFAULT_SCENARIO_DIR, scenario_paths

    ref = load_scenario(DEFAULT_SCENARIO_DIR / "robustness" / "nominal.yaml")
    scs = [load_scenario(p) for p in scenario_paths(DEFAULT_SCENARIO_DIR / "programmes")]
    assert len(scs) >= 2
    for sc in scs:
        assert (sc.checks, sc.runs, sc.initial, sc.plant) == (ref.checks, ref.runs, ref.initial, ref.plant)
        assert sc.setpoints != ref.setpoints and sc.disturbances != ref.disturbances, sc.name
        assert sc.metrics.step_t_s is not None and bench.is_noisy(sc) and not sc.faults
        steps = [
            b.fuel_lpm - a.fuel_lpm
            for a, b in zip(sc.setpoints, sc.setpoints[1:], strict=False)
            if a.fuel_lpm and b.fuel_lpm
        ]
        assert min(steps) < 0 < max(steps)  # load goes down as well as up


def _campaign_draw_passes(spec: str, scenario: str, draw: int) -> list[dict]:
    """A committed campaign's own NSMPC task (its draw's plant overrides and noise seed), in-process with
    the real rig loop: asserts every check of the scenario passes, returns the main run's rows."""
    from shsts_rt.hil import runner

    c = campaign.load_campaign(campaign.DEFAULT_CAMPAIGN_DIR / spec)
    (task,) = [
        t
        for t in campaign.campaign_tasks(c)
        if (t["scenario"], t["controller"], t["draw"]) == (scenario, "nsmpc", draw)
    ]
    res = runner.run_scenario(campaign.scenario_for(task), "nsmpc", inprocess=True)
    failed = [c["name"] for c in res.checks if not c["passed"]]
    assert not failed, failed
    return list(res.runs[0].rows)


def test_the_rich_pair_on_an_unidentified_rig_is_answered_without_a_deep_lean_swing():
    """The rich pair (fuel +0.1 V, air -0.1 V at 220 s) on draw d0096 of the out-of-sample programme B,
    in-process with the real rig loop. Fitted through the two upsets, the bounds' gain ranges bent (the
    fuel's 28 % low, the air's to the prior's lowest), the guard cut the fuel to 2.03 L/min where the air
    burnt 3.2 at afr_min (the mixture 71 % lean at 228 s), the air floor then drove the air 15 % over and
    the coordinator's fuel after it: both flows still swinging at 260 s (limit-cycle checks failed). With
    the fits restarted at each onset (FlowBounds._fit) the fuel's lowest is 2.45 L/min, the lean peak 37
    %, and every check of the programme passes (measured)."""
    # a 1.22 x pump with a 3.3 s dead time, a 1.18 x valve read 1.77 s late, 1.19 x noise, seed 100096
    rows = _campaign_draw_passes("programmes.yaml", "ramp_step_down", 96)
    rows = [r for r in rows if 220.0 <= float(r["t_s"]) <= 240.0]
    assert min(float(r["actual_fuel_lpm"]) for r in rows) > 2.3
    assert max(float(r["ratio_error_actual"]) for r in rows) < 0.5


def test_an_air_upset_on_a_hot_slow_valve_is_rejected_without_a_limit_cycle():
    """The +0.1 V air upset at 240 s of the out-of-sample low-load programme on draw d0007 (a 1.29 x
    valve read 1.84 s late), in-process with the real rig loop. With the model's gain in the air law's
    predictor the air undershot after the upset and swung 1.6 % of its setpoint 10-30 s later (the
    limit-cycle check failed); with the gain the record shows (the bounds' fit, as on the fuel) the
    swing is under the 1 % limit and every check of the programme passes (measured)."""
    rows = _campaign_draw_passes("programmes.yaml", "low_load", 7)
    rows = [r for r in rows if 250.0 <= float(r["t_s"]) <= 270.0]
    air = [float(r["actual_air_kg_s"]) for r in rows]
    assert (max(air) - min(air)) / 2 < 0.01 * float(rows[0]["sp_air_kg_s"])


def test_an_air_upset_under_a_noisy_reading_opens_the_onset_gate():
    """The rich pair at 220 s of the robustness programme on noise-seed-2 draw d0011 (a 0.74 x valve read
    1.7 s late, 1.98 x noise), in-process with the real rig loop. The guard's onset gate opens only while
    the model is at rest under every kept dead time, "at rest" meaning within the reading's noise: taken
    at the configured noise (0.8 g/s) the law's own answer to the 2 x noisy reading (a 0.0116 V command,
    2.6 g/s of model move under the shortest dead time) kept it shut through the -0.1 V upset, the guard
    followed at the filtered rate and the mixture ran 4 ticks below AFR 14, to 13.67 (measured). At the
    noise the rig loop estimates, the gate takes the onset and no tick past the causal window is rich.
    (With the noise estimate biased low at start-up, before 4316af6, a false onset at 21 s had
    frozen the kept dead times without the shortest one, which hid the fault.)"""
    rows = _campaign_draw_passes("robustness-noise2.yaml", "nominal", 11)
    rows = [r for r in rows if 224.0 <= float(r["t_s"]) <= 230.0]
    assert min(float(r["ratio_error_actual"]) for r in rows) > -0.0476  # AFR 14.0 from 224 s on


def test_seed_per_draw_gives_every_draw_its_own_noise_and_every_controller_the_same(tiny, tmp_path):
    tiny.write_text(SPEC + "seed_per_draw: true\n")
    c = campaign.load_campaign(tiny)
    seeds = {(t["draw"], t["controller"]): t["seed"] for t in campaign.campaign_tasks(c)}
    assert seeds == {(0, "nsmpc"): 300000, (0, "pi"): 300000, (1, "nsmpc"): 300001, (1, "pi"): 300001}
    out = tmp_path / "camp"
    campaign.run_campaign(c, out, plots_on=False)
    runs = json.loads((out / "campaign.json").read_text())["runs"]
    assert {r["seed"] for r in runs} == {300000, 300001}
    assert "per draw: noise seed s × 100000 + draw" in (out / "campaign.md").read_text()
    # the seed reaches the run's scenario (its noise seed)
    assert [campaign.scenario_for(t).seed for t in campaign.campaign_tasks(c)[::2]] == [300000, 300001]


def test_seed_per_draw_refuses_more_draws_than_the_stride(tiny, tmp_path, capsys):
    tiny.write_text(SPEC.replace("draws: 2", "draws: 100001") + "seed_per_draw: true\n")
    with pytest.raises(Exception) as e:
        campaign.load_campaign(tiny)
    assert "draws" in str(e.value) and "seed_per_draw" in str(e.value)
