"""The fallback state machine (shsts_rt/daemon/fallback.py) one step at a time: every state against every
kind of verdict, as a table, with no Modbus and no loop. tests/test_fallback.py runs whole sequences;
this file pins each single transition (state, outputs, event, ramp, counters), what a verdict counts as,
and the alarms the state itself raises.

Verdicts: G good   B bad input   D link down   Q write refused   T PLC tripped   L PLC local
          W foreign writer   C PLC fuel cut   U actuators unknown (nothing read yet)
"""

from __future__ import annotations

import dataclasses

import pytest

from shsts_rt.daemon.config import FallbackSection
from shsts_rt.daemon.fallback import OUTPUTS, REASON_ORDER, Fallback, Verdict, first_reason

V = {
    "G": Verdict(),
    "B": Verdict(inputs_good=False, reason="fuel_flow reading is nan"),
    "D": Verdict(link_up=False, inputs_good=False, reason="link down"),
    "Q": Verdict(write_refused=True, reason="exception 4"),
    "T": Verdict(plc_tripped=True, reason="PLC watchdog tripped"),
    "L": Verdict(plc_local=True, reason="PLC in local"),
    "W": Verdict(foreign_writer=True, reason="foreign writer"),
    "C": Verdict(plc_fuel_cut=True, reason="fuel cut by the PLC"),
    "U": Verdict(known=False, link_up=False, inputs_good=False),
}
CFG = FallbackSection()  # hold_ticks 3, recover_ticks 2, auto_recover off
AUTO = dataclasses.replace(CFG, auto_recover=True, max_auto_recoveries=2, window_s=100.0)


@pytest.mark.parametrize(
    ("letter", "good", "cuts_fuel"),
    [
        ("G", True, False),
        ("B", False, False),
        ("D", False, False),
        ("Q", False, False),
        ("L", False, False),
        ("T", False, True),
        ("W", False, True),
        ("C", False, True),
        ("U", False, False),
    ],
)
def test_what_a_verdict_counts_as(letter, good, cuts_fuel):
    assert (V[letter].good, V[letter].cuts_fuel) == (good, cuts_fuel)


def machine(state: str, cfg: FallbackSection = CFG, *, bad: int = 0, good: int = 0, **attrs) -> Fallback:
    """A machine placed in ``state`` with ``bad``/``good`` ticks counted so far (and any attributes)."""
    fb = Fallback(cfg, state=state)  # type: ignore[arg-type]
    fb.bad_ticks, fb.good_ticks = bad, good
    for k, v in attrs.items():
        setattr(fb, k, v)
    return fb


# (state before, setup, verdict) -> (state after, changed, event, ramp)
ROWS = [
    # start: nothing is known until the holding registers are read
    ("start", {}, "U", "start", False, None, False),
    ("start", {}, "G", "normal", True, None, False),  # bumpless adoption
    ("start", {}, "B", "hold", True, None, False),
    ("start", {}, "D", "hold", True, None, False),
    ("start", {}, "L", "hold", True, None, False),
    ("start", {}, "T", "safe", True, "trip", False),
    ("start", {}, "W", "safe", True, "trip", False),
    ("start", {}, "C", "safe", True, "trip", False),
    # normal: any bad tick holds; a trip, a second master or a PLC fuel cut cut fuel at once
    ("normal", {}, "G", "normal", False, None, False),
    ("normal", {}, "U", "normal", False, None, False),  # unknown actuators: no decision, no change
    ("normal", {}, "B", "hold", True, None, False),
    ("normal", {}, "D", "hold", True, None, False),
    ("normal", {}, "Q", "hold", True, None, False),
    ("normal", {}, "L", "hold", True, None, False),
    ("normal", {}, "T", "safe", True, "trip", False),
    ("normal", {}, "W", "safe", True, "trip", False),
    ("normal", {}, "C", "safe", True, "trip", False),
    # hold: recover_ticks good ticks -> normal; more than hold_ticks bad ones -> safe (not in local)
    ("hold", {"bad": 1}, "G", "hold", False, None, False),
    ("hold", {"good": 1}, "G", "normal", True, "recover", False),
    ("hold", {"bad": 1}, "B", "hold", False, None, False),
    ("hold", {"bad": 3}, "B", "safe", True, "trip", False),
    ("hold", {"bad": 3}, "D", "safe", True, "trip", False),
    ("hold", {"bad": 3}, "Q", "safe", True, "trip", False),
    ("hold", {"bad": 30}, "L", "hold", False, None, False),  # local: the PLC has the outputs, never safe
    ("hold", {"bad": 1}, "T", "safe", True, "trip", False),
    ("hold", {"bad": 1}, "W", "safe", True, "trip", False),
    # safe: stays while bad; once the fault is gone, lockout unless a resume or an auto recovery is due
    ("safe", {}, "B", "safe", False, None, False),
    ("safe", {}, "T", "safe", False, None, False),
    ("safe", {}, "G", "lockout", True, "lockout", False),
    ("safe", {"resume_pending": True}, "G", "normal", True, "resume", True),
    ("safe", {"resume_pending": True}, "B", "safe", False, None, False),  # the request is dropped
    ("safe", {"cfg": AUTO}, "G", "safe", False, None, False),  # auto: waits recover_ticks good ticks
    ("safe", {"cfg": AUTO, "good": 1}, "G", "normal", True, "auto_recovery", True),
    ("safe", {"cfg": AUTO, "good": 1, "_ticks_since_foreign": 0}, "G", "lockout", True, "lockout", False),
    # lockout: only an accepted resume on a good tick re-admits fuel; faults keep it
    ("lockout", {}, "G", "lockout", False, None, False),
    ("lockout", {"cfg": AUTO, "good": 5}, "G", "lockout", False, None, False),  # no auto way out
    ("lockout", {}, "T", "lockout", False, None, False),
    ("lockout", {}, "W", "lockout", False, None, False),
    ("lockout", {"resume_pending": True}, "G", "normal", True, "resume", True),
    ("lockout", {"resume_pending": True}, "D", "lockout", False, None, False),
]


@pytest.mark.parametrize(("before", "setup", "letter", "after", "changed", "event", "ramp"), ROWS)
def test_one_step(before, setup, letter, after, changed, event, ramp):
    setup = dict(setup)
    fb = machine(before, setup.pop("cfg", CFG), bad=setup.pop("bad", 0), good=setup.pop("good", 0), **setup)

    def counters() -> tuple[int, ...]:
        return (fb.trips, fb.lockouts, fb.resumes, fb.auto_recoveries)

    counts = counters()
    d = fb.step(V[letter], t=0.0)
    assert (d.state, d.changed, d.event, d.ramp) == (after, changed, event, ramp)
    assert d.outputs == OUTPUTS[after] and fb.state == after
    assert bool(d.reason) == changed  # a change always says why; staying says nothing
    # each counter moves exactly on its event
    delta = tuple(b - a for a, b in zip(counts, counters(), strict=True))
    expected = {"trip": (1, 0, 0, 0), "lockout": (0, 1, 0, 0), "resume": (0, 0, 1, 0)}
    expected["auto_recovery"] = (0, 0, 0, 1)
    assert delta == expected.get(event, (0, 0, 0, 0))
    if event in ("resume", "auto_recovery"):
        assert not fb.resume_pending and not fb.foreign_latched
    if letter != "G" and before in ("safe", "lockout"):
        assert not fb.resume_pending  # a resume is for the next good tick only


def test_every_state_and_verdict_is_in_the_table():
    assert {r[0] for r in ROWS} == set(OUTPUTS)
    for s in ("start", "normal"):
        assert {r[2] for r in ROWS if r[0] == s} >= set(V) - {"U", "Q"}


@pytest.mark.parametrize(
    ("state", "outputs"),
    [("start", "none"), ("normal", "control"), ("hold", "hold"), ("safe", "safe"), ("lockout", "safe")],
)
def test_outputs_per_state(state, outputs):
    assert OUTPUTS[state] == outputs  # lockout writes what safe writes: fuel stays cut


def test_a_failed_controller_holds_then_counts_toward_safe():
    fb = machine("normal")
    d = fb.controller_failed("controller error")
    assert (d.state, d.outputs, d.changed, d.reason) == ("hold", "hold", True, "controller error")
    states = [fb.step(V["B"], 0.0).state for _ in range(3)]
    assert states == ["hold", "hold", "safe"]  # hold_ticks 3 bad ticks in all, then safe


@pytest.mark.parametrize(
    ("alarms", "reason"),
    [
        ({}, "unknown"),
        ({"model_residual_fuel": "m"}, "m"),  # none of the ordered ones: the first alarm's
        ({"fuel_bad": "f", "link_down": "l"}, "l"),
        ({"air_bad": "a", "fuel_bad": "f"}, "f"),
        ({"controller_error": "c", "plc_local": "p"}, "p"),
        ({"plc_watchdog_tripped": "t", "plc_fuel_cut": "c", "foreign_writer": "w"}, "w"),
        ({k: k for k in REASON_ORDER[::-1]}, REASON_ORDER[0]),
    ],
)
def test_first_reason(alarms, reason):
    assert first_reason(alarms) == reason


@pytest.mark.parametrize(
    ("state", "last", "found", "expected"),
    [
        ("normal", None, {"fuel_bad": "f"}, {}),
        ("start", None, {}, {}),
        ("hold", None, {"fuel_bad": "f"}, {"fallback_hold": "outputs held: f"}),
        ("hold", None, {"fuel_bad": "f", "link_down": "l"}, {"fallback_hold": "outputs held: l"}),
        ("hold", None, {}, {"fallback_hold": "outputs held: unknown"}),
        ("hold", None, {"fallback_hold": "kept"}, {}),  # never repeated
        ("safe", None, {"plc_watchdog_tripped": "t"}, {"fallback_safe": "safe state commanded: t"}),
        ("lockout", Verdict(), {}, {"lockout": "fuel cut until `shsts-rt set resume`: ready"}),
        (
            "lockout",
            V["T"],
            {},
            {
                "lockout": "fuel cut until `shsts-rt set resume`: the PLC watchdog is tripped: send "
                "`shsts-rt set reset plc` first"
            },
        ),  # fmt: skip
    ],
)
def test_state_alarms(state, last, found, expected):
    fb = machine(state, last=last)
    assert fb.state_alarms(found) == expected
