"""The fallback state machine (shsts_rt/daemon/fallback.py) on its own: no Modbus, no clock, table-driven.

Each row is a sequence of per-tick verdicts (one letter per tick) and the states expected after each tick:

    G good   B bad input   D link down   T PLC tripped   L PLC local   W foreign writer   C PLC fuel cut
    R operator resume request (validated against the previous tick) followed by a good tick
"""

from __future__ import annotations

import dataclasses

import pytest

from shsts_rt.daemon.config import FallbackSection
from shsts_rt.daemon.fallback import Fallback, Verdict

V = {
    "G": Verdict(),
    "B": Verdict(inputs_good=False, reason="fuel_flow reading is nan"),
    "D": Verdict(link_up=False, inputs_good=False, reason="link down"),
    "T": Verdict(plc_tripped=True, reason="PLC watchdog tripped"),
    "L": Verdict(plc_local=True, reason="PLC in local"),
    "W": Verdict(foreign_writer=True, reason="foreign writer"),
    "C": Verdict(plc_fuel_cut=True, reason="fuel cut by the PLC"),
    "U": Verdict(known=False, link_up=False, inputs_good=False),
}
ABBR = {"s": "start", "n": "normal", "h": "hold", "S": "safe", "X": "lockout"}
CFG = FallbackSection()  # hold_ticks 3, recover_ticks 2, auto_recover off


def run(
    ticks: str, cfg: FallbackSection = CFG, state: str = "start", dt: float = 1.0
) -> tuple[str, Fallback]:
    fb = Fallback(cfg, state=state)  # type: ignore[arg-type]
    out = []
    for i, c in enumerate(ticks):
        if c == "R":
            assert fb.request_resume() is None, fb.resume_refusal()
            c = "G"
        d = fb.step(V[c], t=i * dt)
        assert d.outputs == {"start": "none", "normal": "control", "hold": "hold"}.get(d.state, "safe")
        out.append(next(k for k, v in ABBR.items() if v == d.state))
    return "".join(out), fb


@pytest.mark.parametrize(
    ("ticks", "states"),
    [
        ("U", "s"),  # actuators unknown: nothing known, nothing written
        ("GGG", "nnn"),  # start -> normal (bumpless adoption)
        ("BGGG", "hhnn"),  # bad at start -> hold, recover_ticks good -> normal
        ("GBGG", "nhhn"),  # a short glitch: hold, then normal by itself (fuel was never cut)
        ("GBBBBG", "nhhhSX"),  # hold_ticks held, then safe; the fault clears -> lockout, not normal
        ("GBBBBGGGGGG", "nhhhSXXXXXX"),  # ... and lockout stays, however long the inputs are good
        ("GBBBBGR", "nhhhSXn"),  # the operator's resume re-admits fuel
        ("GDDDDGGR", "nhhhSXXn"),  # link loss: same path
        ("GTG", "nSX"),  # PLC trip: safe at once (no hold)
        ("GWG", "nSX"),  # foreign writer: safe at once
        ("GCG", "nSX"),  # the PLC cut fuel (restart): safe at once
        ("GBTG", "nhSX"),  # a trip during hold: safe at once
        ("GLLLLLLG", "nhhhhhhh"),  # PLC local: hold (track), never safe; recovers by itself
        ("GBBBBGBBG", "nhhhSXXXX"),  # faults during lockout keep it (no second trip)
        ("TG", "SX"),  # tripped at start
        ("GBBBBGRBBBBG", "nhhhSXnhhhSX"),  # a second fault after resume: a second trip, a second lockout
    ],
)
def test_transitions(ticks, states):
    got, _ = run(ticks)
    assert got == states


def test_counters_trips_lockouts_resumes():
    _, fb = run("GBBBBGRBBBBGR")
    assert (fb.trips, fb.lockouts, fb.resumes, fb.auto_recoveries) == (2, 2, 2, 0)


def test_resume_ramp_flag_only_when_fuel_is_readmitted():
    fb = Fallback(CFG)
    flags = []
    for c in "GBBGGBBBBG":
        flags.append(fb.step(V[c], 0.0).ramp)
    assert not any(flags)  # start and hold recoveries are bumpless, not ramps
    assert fb.request_resume() is None
    d = fb.step(V["G"], 0.0)
    assert d.state == "normal" and d.ramp and d.event == "resume"


@pytest.mark.parametrize(
    ("ticks", "reason"),
    [
        ("G", "nothing to resume"),  # normal
        ("GB", "nothing to resume"),  # hold
        ("GBBBB", "not GOOD"),  # safe, fault still present
        ("GBBBBD", "link is down"),
        ("GT", "set reset plc"),  # tripped: the PLC latch first
        ("GTGL", "local"),
        ("GW", "foreign_writer"),
        ("GWGG", "foreign_writer"),  # within foreign_quiet_ticks of the last foreign write
    ],
)
def test_resume_refused_with_a_reason(ticks, reason):
    _, fb = run(ticks)
    why = fb.request_resume()
    assert why is not None and reason in why
    assert not fb.resume_pending
    assert why.count(".") <= 1 and "\n" not in why  # one sentence


def test_resume_accepted_after_the_foreign_writer_is_quiet():
    quiet = CFG.foreign_quiet_ticks
    _, fb = run("GW" + "G" * quiet)
    assert fb.state == "lockout" and fb.request_resume() is None
    assert fb.step(V["G"], 0.0).state == "normal"
    assert not fb.foreign_latched  # cleared by the accepted resume


def test_a_resume_request_does_not_survive_a_new_fault():
    fb = Fallback(CFG)
    for c in "GBBBBG":
        fb.step(V[c], 0.0)
    assert fb.state == "lockout" and fb.request_resume() is None
    assert fb.step(V["T"], 0.0).state == "lockout"  # the next tick brings a trip: still cut ...
    assert not fb.resume_pending  # ... and the request is dropped, not kept for later
    assert [fb.step(V["G"], 0.0).state for _ in range(5)] == ["lockout"] * 5


AUTO = dataclasses.replace(CFG, auto_recover=True, max_auto_recoveries=2, window_s=100.0)


def test_auto_recover_is_bounded_per_window():
    # three safe entries in a row within the window: two automatic re-admissions, then lockout
    cycle = "BBBBGG"
    got, fb = run("G" + cycle * 3 + "GGG", AUTO)
    assert got == "n" + "hhhSSn" * 2 + "hhhSX" + "XXXX"
    assert (fb.trips, fb.auto_recoveries, fb.lockouts) == (3, 2, 1)


def test_auto_recover_budget_returns_after_the_window():
    # 60 s between faults, window 100 s: the first recovery has left the window by the third fault
    cycle = "BBBBGG" + "G" * 54
    got, fb = run("G" + cycle * 3, AUTO)
    assert fb.auto_recoveries == 3 and fb.lockouts == 0 and got.endswith("n")


def test_auto_recover_never_releases_a_foreign_writer_or_a_trip():
    got, fb = run("GW" + "G" * 10, AUTO)
    assert got == "nS" + "X" * 10 and fb.auto_recoveries == 0  # a second master: always lockout
    got, fb = run("GTTTTT", AUTO)
    assert got == "nSSSSS"  # tripped: never leaves safe by itself


def test_controller_failure_holds():
    fb = Fallback(CFG)
    fb.step(V["G"], 0.0)
    d = fb.controller_failed("controller error")
    assert d.state == "hold" and d.outputs == "hold"
    states = [fb.step(V["G"], 0.0).state for _ in range(2)]
    assert states == ["hold", "normal"]


def test_check_config_validates_the_new_keys(tmp_path):
    from shsts_rt.daemon.config import check_file

    p = tmp_path / "bad.yaml"
    p.write_text(
        "fallback: {max_auto_recoveries: -1, window_s: 0, resume_ramp_lpm_per_s: 0, foreign_quiet_ticks: 0}\n"
        "operator: {max_connections: 0, request_timeout_s: -1, max_fuel_rate_lpm_per_min: 0}\n"
        "historian: {retention_days: -3, max_size_mb: -1}\n"
    )
    kind, lines = check_file(p)
    text = "\n".join(lines)
    for key in (
        "fallback.max_auto_recoveries",
        "fallback.window_s",
        "fallback.resume_ramp_lpm_per_s",
        "fallback.foreign_quiet_ticks",
        "operator.max_connections",
        "operator.request_timeout_s",
        "operator.max_fuel_rate_lpm_per_min",
        "historian.retention_days",
        "historian.max_size_mb",
    ):
        assert key in text, (key, text)
    assert kind == "daemon"
