"""``shsts-rt hil soak`` (issue 6, part 4): the CI-sized run (2,000 ticks, every fault class injected at
least once), its soak.json contract and its pass criteria; the benchmark run (86,400 ticks) uses the same
code (docs/reliability.md has the figures and the command).
"""

from __future__ import annotations

import asyncio
import csv
import json
import sqlite3

import pytest

from shsts_rt.cli import main
from shsts_rt.hil.soak import FAULT_CLASSES, Soak

ISSUE_KEYS = {
    "ticks",
    "faults_injected",
    "crashes",
    "rss_growth_mb",
    "historian_rows",
    "missing_records",
    "worst_tick_ms",
}
# sensor classes the daemon's checks see only in part (docs/reliability.md, the 86,400-tick run: stuck 64,
# drift 79, offset 49, noise burst 88 of 87-88 detected): the stuck check only while the command moves;
# drift and offset in the span by the residual monitor, whose limits (0.3 L/min, 0.1 kg/s) let the soak's
# air offsets (0.05 kg/s) and short air ramps pass. Minimum detection rates, at or below what the runs
# measure today (CI run: stuck 1/1, noise burst 1/1; sensor run below: stuck 2/2, drift 2/3, offset 2/2,
# noise burst 3/3)
MIN_DETECTION_RATE = {"stuck": 0.5, "drift": 0.5, "offset": 0.5, "noise_burst": 1.0}
PARTLY = set(MIN_DETECTION_RATE)
# disk_full caps the database at its present page count: the rows first fill the free space left in its
# last pages, so the first failed write (and the alarm) comes a few ticks after the injection
SLOW = {"disk_full": 10}
DETECTABLE = set(FAULT_CLASSES) - PARTLY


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
        elif cls in ("stuck", "noise_burst"):  # drift and offset: see the sensor run below
            assert c["detected"] >= MIN_DETECTION_RATE[cls] * c["injected"], (cls, c)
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


class _SensorSoak(Soak):
    """The soak with only the partly detected sensor classes, drawn in the same shuffled rounds."""

    def _next_class(self) -> str:
        if not self._round:
            self._round = list(MIN_DETECTION_RATE)
            self.rng.shuffle(self._round)
        return self._round.pop()


@pytest.fixture(scope="module")
def sensor_run(tmp_path_factory):
    """1,700 ticks, a sensor fault every 130-160 ticks (each one recovered before the next: after about
    tick 1,760 of this seed an air fault holds the loop in safe, which would count the next faults as
    detected at once)."""
    out = tmp_path_factory.mktemp("sensor_soak")
    res = asyncio.run(_SensorSoak(1700, 7, out, gap=(130, 160)).run())
    with open(out / "soak_events.csv", newline="") as f:
        events = list(csv.DictReader(f))
    return res, events


def test_sensor_faults_are_detected_at_least_at_the_stated_rates(sensor_run):
    res, events = sensor_run
    assert res["crashes"] == 0
    assert {e["class"] for e in events} == PARTLY
    # every fault started from a healthy loop (the previous one recovered first): no detection is a
    # leftover of the fault before
    for prev, e in zip(events, events[1:], strict=False):
        assert prev["recover_tick"] != "" and int(prev["recover_tick"]) < int(e["start_tick"]), (prev, e)
    for cls, rate in MIN_DETECTION_RATE.items():
        c = res["by_class"][cls]
        assert c["injected"] >= 2, (cls, c)
        assert c["detected"] >= rate * c["injected"], (cls, c)
        assert c["recovered"] == c["injected"], (cls, c)


def test_in_span_fuel_offset_and_drift_are_always_detected(sensor_run):
    """The soak's fuel offsets (+-0.5 L/min) are beyond the fuel residual limit (0.3 L/min) and its fuel
    ramps (0.05 L/min per tick) are caught by the fuel drift rule: every one must be detected."""
    res, events = sensor_run
    fuel = [
        e
        for e in events
        if e["class"] in ("drift", "offset") and json.loads(e["params"])["channel"] == "fuel"
    ]
    assert {e["class"] for e in fuel} == {"drift", "offset"}
    for e in fuel:
        assert e["detect_tick"] != "", e
        assert int(e["detect_tick"]) - int(e["start_tick"]) <= 5, e
