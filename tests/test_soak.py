"""``shsts-rt hil soak`` (issue 6, part 4): the CI-sized run (2,000 ticks, every fault class injected at
least once), its soak.json contract and its pass criteria; the benchmark run (86,400 ticks) uses the same
code (docs/reliability.md has the figures and the command).
"""

from __future__ import annotations

import csv
import json
import sqlite3

import pytest

from shsts_rt.cli import main
from shsts_rt.hil.soak import FAULT_CLASSES

ISSUE_KEYS = {
    "ticks",
    "faults_injected",
    "crashes",
    "rss_growth_mb",
    "historian_rows",
    "missing_records",
    "worst_tick_ms",
}
# classes the daemon's checks always see; "stuck" (only while the command moves) and "noise_burst" (only
# samples faster than the plausible rate) are seen in part; drift and offset inside the flowmeter span not
# at all (see tests/test_faults_sensor.py, the xfail tests)
PARTLY = {"stuck", "noise_burst"}
# disk_full caps the database at its present page count: the rows first fill the free space left in its
# last pages, so the first failed write (and the alarm) comes a few ticks after the injection
SLOW = {"disk_full": 10}
DETECTABLE = set(FAULT_CLASSES) - {"drift", "offset"} - PARTLY


@pytest.fixture(scope="module")
def soak_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("soak")
    code = main(["hil", "soak", "--ticks", "2000", "--seed", "7", "--out", str(out)])
    return code, out, json.loads((out / "soak.json").read_text())


def test_soak_passes_and_writes_the_contract(soak_run):
    code, out, res = soak_run
    assert code == 0, res
    assert set(res) >= ISSUE_KEYS
    assert res["ticks"] == 2000
    assert res["crashes"] == 0
    assert res["missing_records"] == 0
    assert res["historian_rows"] == 2000
    assert res["rss_growth_mb"] < 10
    assert res["worst_tick_ms"] > 0
    assert res["stale_replies_accepted"] == 0
    assert res["write_violations"] == 0
    assert res["operator_violations"] == 0
    assert set(res["function_codes"]) <= {"3", "4", "16"}
    # issue 12: with the default configuration fuel is never re-admitted by the daemon itself; every
    # lockout ended with the (simulated) operator's resume
    assert res["auto_recoveries"] == 0
    assert res["trips"] >= 1 and res["lockouts"] >= 1
    assert res["resumes"] == res["operator_resumes_sent"] >= res["lockouts"] - 1
    # a full disk loses no record (queued and written on recovery); the flood was refused by the cap
    assert res["historian_failures"] >= 1 and res["historian_dropped"] == 0
    assert res["operator_connections_refused"] > 0


def test_every_fault_class_injected_detected_and_recovered(soak_run):
    code, out, res = soak_run
    assert set(res["faults_injected"]) == set(FAULT_CLASSES)
    for cls, n in res["faults_injected"].items():
        assert n >= 1, cls
        c = res["by_class"][cls]
        assert c["recovered"] == c["injected"], (cls, c)
        if cls in DETECTABLE:
            assert c["detected"] == c["injected"], (cls, c)
            assert c["detect_ticks_max"] <= SLOW.get(cls, 1), (cls, c)
        elif cls in PARTLY and c["detected"]:
            assert c["detect_ticks_max"] <= 8, (cls, c)
        assert c["recover_ticks_max"] is not None and c["recover_ticks_max"] <= 8, (cls, c)


def test_every_tick_is_in_the_historian_with_its_fault_marked(soak_run):
    code, out, res = soak_run
    with open(out / "soak_events.csv", newline="") as f:
        events = list(csv.DictReader(f))
    assert len(events) == sum(res["faults_injected"].values())
    db = sqlite3.connect(out / "state" / "historian.sqlite")
    ks = [r[0] for r in db.execute("SELECT k FROM ticks ORDER BY id")]
    assert ks == list(range(2000))
    marked = {r[0]: r[1] for r in db.execute("SELECT k, soak_fault FROM ticks")}
    db.close()
    for e in events:
        start, end = int(e["start_tick"]), int(e["end_tick"])
        for k in range(start, max(end, start + 1)):
            assert marked[k] == e["class"], (k, e)
    assert (out / "soak.log").stat().st_size > 0


def test_the_schedule_is_a_function_of_the_seed(tmp_path):
    runs = []
    for sub in ("a", "b", "c"):
        seed = 11 if sub != "c" else 12
        assert main(["hil", "soak", "--ticks", "200", "--seed", str(seed), "--out", str(tmp_path / sub)]) == 0
        with open(tmp_path / sub / "soak_events.csv", newline="") as f:
            runs.append(
                [(e["class"], e["start_tick"], e["end_tick"], e["params"]) for e in csv.DictReader(f)]
            )
    assert runs[0] == runs[1] and runs[0] != runs[2]
