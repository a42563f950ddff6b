"""The last line (shsts_rt/daemon/lastline.py) on its own: no Modbus, no loop, table-driven.

Numbers chosen to read easily: fuel density 0.8 kg/L (6 L/min = 0.08 kg/s), afr_min 14, afr_guard 13.5,
slew 0.5 V (fuel) / 1 V (air) per tick, fuel 0..10 V, air -10..10 V, pump model gain 1 L/min per V and
the envelope's upper gain factor 1.5 (the hold's cap: air 1.12 kg/s burns 6 L/min at afr_min 14, i.e.
4 V at 1.5 L/min per V).
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import pytest

from shsts_rt.control.api import ControlOutput, Measurements
from shsts_rt.control.config import EnvelopeConfig
from shsts_rt.daemon.lastline import HOLD, SAFE, TAGS, LastLineConfig, last_line

ENV = EnvelopeConfig(afr_min=14.0, fuel_density_kg_per_l=0.8, fuel_gain_factors=(0.7, 1.5))
CFG = LastLineConfig(
    fuel_range_v=(0.0, 10.0),
    air_range_v=(-10.0, 10.0),
    fuel_slew_v_per_tick=0.5,
    air_slew_v_per_tick=1.0,
    afr_guard=13.5,
    guard_min_fuel_kg_s=0.002,
    density_kg_per_l=0.8,
    safe_fuel_cmd_v=0.0,
    safe_air_cmd_v=0.0,
    envelope=ENV,
    fuel_model_gain=1.0,
)
LEAN = Measurements(fuel_lpm=6.0, air_kg_s=1.2)  # AFR 15
RICH = Measurements(fuel_lpm=6.0, air_kg_s=1.0)  # AFR 12.5 < afr_guard
TINY = Measurements(fuel_lpm=0.1, air_kg_s=0.0)  # 0.0013 kg/s of fuel: below guard_min_fuel, no ratio


@pytest.mark.parametrize(
    ("previous", "wanted", "meas", "expected", "tags"),
    [
        # within every limit: passed through
        ((2.0, 1.0), (2.3, 1.5), LEAN, (2.3, 1.5), []),
        # slew: a fuel rise is bounded, a fuel cut never is ("fuel leads on decrease")
        ((2.0, 1.0), (3.0, 1.0), LEAN, (2.5, 1.0), ["fuel_slew"]),
        ((8.0, 1.0), (0.5, 1.0), LEAN, (0.5, 1.0), []),
        # air is slew-limited both ways
        ((2.0, 1.0), (2.0, 3.0), LEAN, (2.0, 2.0), ["air_slew"]),
        ((2.0, 1.0), (2.0, -1.0), LEAN, (2.0, 0.0), ["air_slew"]),
        # measured mixture rich: fuel may not rise, air may not fall ...
        ((2.0, 1.0), (2.3, 0.5), RICH, (2.0, 1.0), ["rich_guard_fuel", "rich_guard_air"]),
        # ... but a fuel cut and an air rise pass
        ((2.0, 1.0), (1.5, 1.5), RICH, (1.5, 1.5), []),
        # slew first, then the guard on what is left
        ((2.0, 1.0), (3.0, 1.0), RICH, (2.0, 1.0), ["fuel_slew", "rich_guard_fuel"]),
        # no ratio to speak of below guard_min_fuel_kg_s (an unlit rig): no guard
        ((2.0, 1.0), (2.3, 0.5), TINY, (2.3, 0.5), []),
        # register range last (the PLC would refuse the whole FC16)
        ((9.8, 1.0), (10.2, 1.0), LEAN, (10.0, 1.0), ["fuel_range"]),
        ((0.2, 1.0), (-0.3, 1.0), LEAN, (0.0, 1.0), ["fuel_range"]),
        ((2.0, 9.5), (2.0, 10.5), LEAN, (2.0, 10.0), ["air_range"]),
        ((2.0, -9.5), (2.0, -12.0), LEAN, (2.0, -10.0), ["air_slew", "air_range"]),
    ],
)
def test_controller_output(previous, wanted, meas, expected, tags):
    cmd, got = last_line(ControlOutput(*wanted), previous, CFG, meas=meas)
    assert cmd == pytest.approx(expected) and got == tags


@pytest.mark.parametrize(
    ("cfg", "previous", "good_air", "learnt", "expected", "tags"),
    [
        (CFG, (3.0, 2.0), 1.12, None, (3.0, 0.0), []),  # under the cap: held; air 0 V (holds the valve)
        (CFG, (5.0, 2.0), 1.12, None, (4.0, 0.0), ["hold_fuel_rich"]),  # capped at what the air burns
        (CFG, (3.0, 2.0), 1.12, 3.0, (2.0, 0.0), ["hold_fuel_rich"]),  # the learnt pump gain wins
        (CFG, (5.0, 2.0), None, None, (5.0, 0.0), []),  # no GOOD air seen yet: nothing to cap with
        (CFG, (5.0, 2.0), 0.0, None, (0.0, 0.0), ["hold_fuel_rich"]),  # no air: fuel to the safe command
        (
            dataclasses.replace(CFG, safe_fuel_cmd_v=0.5),
            (5.0, 2.0),
            0.0,
            None,
            (0.5, 0.0),
            ["hold_fuel_rich"],
        ),  # never below the safe fuel command
        (CFG, (12.0, 2.0), None, None, (10.0, 0.0), []),  # clamped to the register range (no tag)
        (dataclasses.replace(CFG, envelope=None), (5.0, 2.0), 0.0, None, (5.0, 0.0), []),  # no envelope
    ],
)
def test_hold(cfg, previous, good_air, learnt, expected, tags):
    cmd, got = last_line(HOLD, previous, cfg, last_good_air_kg_s=good_air, fuel_gain_learnt=learnt)
    assert cmd == pytest.approx(expected) and got == tags


@pytest.mark.parametrize(
    ("balance", "expected"),
    [
        (None, 0.0),  # no air model learnt: 0 V, the PLC's own fallback
        (0.1, 0.1),  # a -0.1 V servo offset balanced by +0.1 V: 0 V would close the valve onto held fuel
        (-0.1, 0.0),  # a +0.1 V offset: 0 V lets the valve open (lean); never below 0 V
        (0.0, 0.0),
        (0.005, 0.0),  # below HOLD_BALANCE_MIN_V: the observer's own wander, 0 V as before
        (math.nan, 0.0),
        (25.0, 10.0),  # clamped to the register range
    ],
)
def test_hold_air_holds_the_valve_still_never_below_0_v(balance, expected):
    (fuel, air), tags = last_line(HOLD, (3.0, -2.0), CFG, last_good_air_kg_s=1.12, air_balance_v=balance)
    assert (fuel, air) == pytest.approx((3.0, expected)) and tags == []


@pytest.mark.parametrize("previous", [(0.0, 0.0), (5.0, -3.0), (10.0, 10.0)])
def test_safe_is_the_configured_safe_commands_whatever_was_written(previous):
    cfg = dataclasses.replace(CFG, safe_fuel_cmd_v=0.0, safe_air_cmd_v=-1.0)
    assert last_line(SAFE, previous, cfg) == ((0.0, -1.0), [])


@pytest.mark.parametrize("fuel_req", [0.0, 1.9, 2.0, 2.1, 5.0, 12.0])
@pytest.mark.parametrize("air_req", [-12.0, 0.0, 0.99, 1.0, 3.0])
def test_never_more_fuel_or_less_air_while_the_measured_mixture_is_rich(fuel_req, air_req):
    (fuel, air), _ = last_line(ControlOutput(fuel_req, air_req), (2.0, 1.0), CFG, meas=RICH)
    assert fuel <= 2.0 and air >= 1.0


def test_every_tag_is_one_of_the_vocabulary_and_undotted():
    seen = set()
    for request, prev, meas in [
        ((3.0, 3.0), (2.0, 1.0), RICH),
        ((12.0, 12.0), (11.9, 9.9), LEAN),
        ((-1.0, -12.0), (0.0, -9.9), LEAN),
    ]:
        seen.update(last_line(ControlOutput(*request), prev, CFG, meas=meas)[1])
    seen.update(last_line(HOLD, (5.0, 0.0), CFG, last_good_air_kg_s=0.0)[1])
    assert seen <= set(TAGS) and len(seen) >= 6
    assert all("." not in t for t in TAGS)  # dotted tags are the controller's (env.*, fuel.rate)


@pytest.mark.parametrize(
    ("call", "message"),
    [
        (lambda: last_line(ControlOutput(1.0, 1.0), (0.0, 0.0), CFG), "needs the tick's measurements"),
        (lambda: last_line("bogus", (0.0, 0.0), CFG), "unknown last-line request"),  # type: ignore[arg-type]
        (
            lambda: last_line(
                HOLD, (1.0, 0.0), dataclasses.replace(CFG, fuel_model_gain=None), last_good_air_kg_s=1.0
            ),
            "control.fuel.model.gain",
        ),
    ],
)
def test_bad_requests_are_refused_with_one_sentence(call, message):
    with pytest.raises(ValueError, match=message) as e:
        call()
    assert "\n" not in str(e.value)


def test_config_from_the_shipped_files():
    from shsts_rt.daemon.config import envelope, load_daemon_config
    from shsts_rt.registers import RegisterMap

    root = Path(__file__).resolve().parent.parent / "config"
    cfg = load_daemon_config(root / "shsts-rt.yaml")
    ll = LastLineConfig.of(cfg, RegisterMap.from_file(cfg.plc_map_path()), envelope(cfg)[1])
    assert ll.fuel_range_v == (0.0, 10.0) and ll.air_range_v == (-10.0, 10.0)
    assert ll.fuel_slew_v_per_tick == cfg.limits.fuel_slew_v_per_tick
    assert ll.afr_guard == cfg.limits.afr_guard < ll.envelope.afr_min  # the guard is behind the envelope
    assert ll.fuel_model_gain == cfg.control.fuel.model.gain
