"""The timing benchmark (issue 7): CI runs ``shsts-rt bench --quick`` so the command cannot rot.

No test here asserts a duration: the quick run checks that every figure was measured (present, finite,
ordered p50 <= p99 <= max) and reported; the helpers are checked on inputs whose answer is known.
"""

from __future__ import annotations

import json
import math

import pytest

from shsts_rt import bench, cli


@pytest.fixture(scope="module")
def quick_run(tmp_path_factory: pytest.TempPathFactory) -> tuple[int, dict, str]:
    out = tmp_path_factory.mktemp("bench") / "out"
    rc = cli.main(["bench", "--quick", "--out", str(out)])
    doc = json.loads((out / "timing.json").read_text()) if (out / "timing.json").exists() else {}
    md = (out / "timing.md").read_text() if (out / "timing.md").exists() else ""
    return rc, doc, md


def test_quick_run_writes_every_key_with_a_finite_value(quick_run):
    rc, doc, _ = quick_run
    assert rc == 0
    for key in bench.REQUIRED_KEYS:
        assert key in doc, key
        assert isinstance(doc[key], float) and math.isfinite(doc[key]), (key, doc[key])
    assert doc["quick"] is True
    m = doc["machine"]
    assert m["cores"] >= 1 and m["cpu_model"] and m["python"].count(".") == 2 and m["kernel"]


def test_quick_run_figures_are_consistent(quick_run):
    _, doc, _ = quick_run
    for prefix, suffix in (
        ("compute", ""),
        ("compute_cpu", ""),
        ("lateness", "_idle"),
        ("lateness", "_loaded"),
        ("modbus_cycle", ""),
        ("modbus_cycle", "_lockstep"),
    ):
        p50, p99, pmax = (doc[f"{prefix}_{q}_ms{suffix}"] for q in ("p50", "p99", "max"))
        assert 0 <= p50 <= p99 <= pmax, (prefix, suffix, p50, p99, pmax)
    assert doc["compute_normal_fraction"] >= 0.99  # the controller ran on (nearly) every timed tick
    assert doc["compute_ticks"] == bench.BenchPlan.quick().compute_ticks
    assert doc["lateness_ticks"] == bench.BenchPlan.quick().lateness_ticks
    assert doc["daemon_ticks"] == bench.BenchPlan.quick().daemon_ticks
    for section in ("compute", "idle", "loaded", "loaded_all", "modbus", "hil", "daemon", "modbus_lockstep"):
        assert doc[f"other_load_cores_{section}"] >= 0, section
    assert doc["hil_ticks_per_s_modbus"] > 0 and doc["hil_ticks_per_s_inprocess"] > 0
    assert doc["rss_mb_start"] > 0 and 0 < doc["rss_mb_end"] <= doc["rss_mb_peak"]


def test_quick_run_markdown_has_the_table(quick_run):
    _, doc, md = quick_run
    assert "| metric | key | value | target | met | other load (cores) |" in md
    assert "--quick" in md and doc["machine"]["cpu_model"] in md
    for key in bench.REQUIRED_KEYS:
        row = next((line for line in md.splitlines() if f"`{key}`" in line), None)
        assert row is not None, key
        assert row.count("|") == 7, row


def test_out_that_is_a_file_is_refused(tmp_path, capsys):
    f = tmp_path / "timing"
    f.write_text("keep me")
    assert cli.main(["bench", "--quick", "--out", str(f)]) == 2
    err = capsys.readouterr().err.strip()
    assert str(f) in err and "not a directory" in err and len(err.splitlines()) == 1
    assert f.read_text() == "keep me"


def test_stats_ms_on_known_samples():
    s = bench.stats_ms([i / 1000.0 for i in range(1, 101)], "x")  # 1..100 ms
    assert s["x_p50_ms"] == pytest.approx(50.5)
    assert s["x_p99_ms"] == pytest.approx(99.01)
    assert s["x_max_ms"] == pytest.approx(100.0)
    with pytest.raises(bench.BenchError, match="no usable samples for y"):
        bench.stats_ms([0.001, math.nan], "y")


def test_markdown_marks_a_missed_target():
    doc: dict[str, object] = {k: 1.0 for k in bench.REQUIRED_KEYS}
    doc.update(
        compute_p99_ms=3.0,
        hil_ticks_per_s_modbus=299.0,
        rss_mb_end=50.0,
        quick=False,
        compute_ticks=1.0,
        lateness_ticks=1.0,
        lateness_period_ms=20.0,
        modbus_cycles=1.0,
        hil_ticks=1.0,
        daemon_ticks=1.0,
        bench_wall_s=1.0,
        **{
            f"lateness_{w}_{c}": 0.0
            for w in ("overruns", "skipped")
            for c in ("idle", "loaded", "loaded_all")
        },
    )
    doc["machine"] = bench.machine_info()
    table = [line.split("|") for line in bench.timing_markdown(doc).splitlines() if line.startswith("| ")]
    rows = {cells[2].strip().strip("`"): "|".join(cells) for cells in table[1:]}
    assert "| <= 1 | **no** |" in rows["compute_p99_ms"]
    assert "| >= 300 | **no** |" in rows["hil_ticks_per_s_modbus"]
    assert "| <= 100 | yes |" in rows["rss_mb_end"]
    assert "| <= 5 | yes |" in rows["lateness_p99_ms_idle"]


def test_cpu_burners_run_and_are_stopped():
    with bench.cpu_burners(1, max_s=60.0) as procs:
        assert len(procs) == 1 and procs[0].poll() is None  # it said "burning" and is still running
        assert procs[0].pid in bench._children_cpu_s()  # its CPU counts as the benchmark's, not foreign
    assert procs[0].poll() is not None  # killed on leaving, long before its own 60 s bound


def test_realtime_policy_is_restored():
    import os

    before = os.sched_getscheduler(0)
    with bench.realtime_policy(5) as prio:
        if prio:  # permitted here (root / CAP_SYS_NICE): really in SCHED_FIFO at that priority
            assert os.sched_getscheduler(0) == os.SCHED_FIFO and os.sched_getparam(0).sched_priority == 5
        else:  # not permitted: nothing changed
            assert os.sched_getscheduler(0) == before
    assert os.sched_getscheduler(0) == before
