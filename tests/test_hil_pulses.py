"""shsts_rt.hil.pulses (``shsts-rt hil pulses``): the air-pulse matrix's cases, its summary and its CLI's
refusals. One case's run is exercised by the closed-loop tests (tests/test_control_closed_loop.py,
``_air_pulse_run``), which run through ``execute_pulse``."""

from __future__ import annotations

import argparse

from shsts_rt.hil import pulses


def test_the_matrix_covers_the_issues_ranges_once_each():
    cases = pulses.pulse_cases()
    names = [c.name for c in cases]
    assert len(names) == len(set(names)) == 45
    plants = {tuple(sorted(c.plant.items())) for c in cases}
    assert (("air.delay_s", 2.0), ("air.gain_scale", 1.3)) in plants
    assert (("air.delay_s", 2.0), ("air.gain_scale", 0.7)) in plants
    assert {c.offset_v for c in cases} == {0.1, 0.15, 0.2}
    assert {c.duration_s for c in cases} == {3.0, 5.0, 10.0}
    # the identified envelope only where the scenario has one (Fig. 12's), else the shipped configuration
    assert all(c.scenario.startswith("fig12") for c in cases if c.identified)


def _records(afr_by_seed, states=()):
    case = pulses.pulse_cases()[0].name
    return [
        {
            "case": case,
            "controller": "nsmpc",
            "seed": s,
            "afr_min_after_onset": a,
            "rich_ticks": 0.0 if a >= 14.0 else 1.0,
            "states": list(states),
        }
        for s, a in enumerate(afr_by_seed, start=1)
    ]


def test_a_case_fails_on_any_seeds_rich_tick_and_shows_in_bold():
    recs = _records([14.3, 13.9], states=["hold"])
    for other in pulses.pulse_cases()[1:]:
        recs += [
            dict(r, case=other.name, afr_min_after_onset=14.5, rich_ticks=0.0, states=[]) for r in recs[:2]
        ]
    summary = pulses.summarise(recs, ["nsmpc"])
    first = summary["rows"][0]["nsmpc"]
    assert first == {"afr_min": 13.9, "passed": False, "states": ["hold"]}
    assert summary["passed"] == {"nsmpc": 44}
    md = pulses.markdown(summary, ["nsmpc"], 2, 1.0)
    assert "| **13.900** `hold` |" in md
    assert "| **cases without a rich tick** | 44/45 |" in md


def test_an_unknown_controller_is_refused_by_name(tmp_path, capsys):
    ns = argparse.Namespace(out=str(tmp_path / "p"), controllers="nsmpc,mpc9", seeds=1, workers=1)
    assert pulses.pulses_cli(ns) == 2
    err = capsys.readouterr().err
    assert "unknown controller(s) mpc9" in err and "nsmpc" in err
    assert not (tmp_path / "p").exists()  # nothing written
