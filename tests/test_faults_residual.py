"""The residual monitor's reach, measured (docs/daemon.md "Safety fixes", docs/reliability.md gap 3).

Each case injects an in-span sensor fault on the lockstep rig (NSMPC, sensor noise on) and asserts the
documented detection tick (index 0 = the injection tick, the first faulted reading comes one PLC scan
later) and the lowest actual AFR of the plant over 40 ticks. The cases the monitor does not catch are
pinned too, so a change of the limits shows here. Run with ``-s`` to print the figures.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from test_faults_sensor import _drive, _spy

AFR_MIN = 14.0


def _afr(rig) -> float:
    fuel, air = rig.core.plant.actual()
    return air / (fuel * 0.78 / 60) if fuel > 0.05 else math.inf


async def _run(rel_rig, ch: str, offset_at):
    spy = _spy()
    async with rel_rig(controller=spy) as (rig, _, log):
        await _drive(rig, spy, 10, fp=False)
        det, low = None, math.inf
        for i in range(40):
            setattr(rig.core.faults, f"{ch}_offset", offset_at(i))
            ((rec, _, _),) = await _drive(rig, spy, 1, fp=False)
            low = min(low, _afr(rig))
            if det is None and rec[f"q_{ch}"] == "BAD":
                det = i
        return det, low


# (channel, offset, detected by tick or None = not detected, lowest actual AFR at least)
OFFSETS = [
    ("fuel", -1.0, 1, 14.5),
    ("fuel", -0.5, 2, 13.8),
    ("fuel", +0.5, 2, 14.5),
    ("fuel", -0.25, None, 13.9),  # below the 0.3 L/min limit: not caught
    ("air", +0.25, 1, 14.5),
    ("air", -0.15, 1, 14.5),
    ("air", +0.05, None, 13.7),  # learnt by the 5 s air observer: not caught
]


@pytest.mark.parametrize(("ch", "off", "by", "afr_low"), OFFSETS, ids=[f"{c}{o:+}" for c, o, *_ in OFFSETS])
async def test_in_span_offset_reach(rel_rig, ch, off, by, afr_low):
    det, low = await _run(rel_rig, ch, lambda i: off)
    print(f"offset {ch} {off:+}: detected at {det}, lowest actual AFR {low:.2f}")
    if by is None:
        assert det is None, det
    else:
        assert det is not None and det <= by, det
    assert low >= afr_low, low


async def test_in_span_drift_reach(rel_rig):
    det, low = await _run(rel_rig, "fuel", lambda i: -0.05 * (i + 1))
    print(f"drift fuel -0.05 L/min per tick: detected at {det}, lowest actual AFR {low:.2f}")
    assert det is not None and det <= 6, det
    assert low >= AFR_MIN, low


@pytest.mark.parametrize(("sigma", "by"), [(1.0, 3), (0.3, 5), (0.1, None)])
async def test_noise_reach(rel_rig, sigma, by):
    rng = np.random.default_rng(1)
    noise = [float(rng.normal(0, sigma)) for _ in range(40)]
    det, _ = await _run(rel_rig, "fuel", lambda i: noise[i] if i < 20 else 0.0)
    print(f"noise fuel sigma {sigma}: detected at {det}")
    if by is None:
        assert det is None, det
    else:
        assert det is not None and det <= by, det


async def test_fuel_residual_alarm_stays_while_the_offset_persists_and_relearns_at_zero(rel_rig):
    """In safe the pump is at 0 V, so the true fuel flow is 0 after the dead time: a reading of +1 L/min
    there is a proven offset (stays BAD, stays safe); once it reads 0 again the reading agrees with the model
    (or, if the model had been corrupted, it is re-learnt at zero): the loop goes to lockout (fuel stays cut)
    and the operator's `set resume` is accepted from then on."""
    spy = _spy()
    async with rel_rig(controller=spy) as (rig, _, log):
        await _drive(rig, spy, 10, fp=False)
        rig.core.faults.fuel_offset = 1.0
        ticks = await _drive(rig, spy, 30, fp=False)
        assert [r["state"] for r, _, _ in ticks[-10:]] == ["safe"] * 10
        assert all(r["q_fuel"] == "BAD" for r, _, _ in ticks[-10:])
        rig.core.faults.fuel_offset = 0.0
        after = await _drive(rig, spy, 40, fp=False, resume=True)
        states = [r["state"] for r, _, _ in after]
        cut = after[: states.index("normal")]
        assert "lockout" in states and all(r["fuel_cmd_v"] == 0.0 for r, _, _ in cut)
        assert "normal" in states, states
        first = states.index("normal")
        assert all(s == "normal" for s in states[first:]), states
        print(f"fuel offset removed: back to normal after {first} ticks")


def test_a_steady_quantised_fuel_reading_on_a_cold_pump_is_not_taken_for_a_frozen_transmitter():
    """A 0.75 x pump (inside the envelope's 0.7-1.5 x): after the ramps the residual sits at -0.30 L/min,
    beyond its limit (the model's gain error over the move: soft evidence), and the quantised reading of
    the steady flow repeats 5.218 L/min three times at still commands. The fast stuck check took that for
    a frozen transmitter and held the loop (robustness campaign, draw seed 7, draw 177; measured). A
    reading is frozen only against a model that moved meanwhile (quality.ResidualMonitor.model_moved)."""
    import dataclasses

    from hilcases import scenario

    from shsts_rt.hil import runner

    sc = scenario("robustness/nominal")
    cold = {
        "fuel.gain_scale": 0.755,
        "fuel.a1_scale": 1.036,
        "fuel.delay_s": 3.018,
        "air.gain_scale": 0.717,
        "air.delay_s": 1.372,
        "sensors.fuel_sigma_lpm": 0.00415,
        "sensors.air_sigma_kg_s": 0.00111,
    }
    res = runner.run_scenario(dataclasses.replace(sc, plant={**sc.plant, **cold}), "nsmpc", inprocess=True)
    states = [r["state"] for r in res.runs[0].rows]
    assert states.count("hold") == 0 and states.count("safe") == 0, [
        (r["t_s"], r["alarms"]) for r in res.runs[0].rows if r["state"] != "normal"
    ][:3]
