"""Sensor faults on the PLC side (issue 6, part 2): stuck, drift, offset, spike, NaN/inf, out of range,
noise burst. For each: detection within a bounded number of ticks, the configured reaction (hold the last
commands for ``fallback.hold_ticks``, then the safe state), no poisoning of the controller (the RBF weights
and the predictor history do not move while an input is BAD, and no BAD value ever reaches
``controller.step``), and a bumpless recovery.

Ticks to detect are counted from the tick *after* the injection: a fault written into the PLC's faults
changes its input image at the next PLC scan, which in lockstep is the write of the following tick, so
the first faulted value is read one tick after the injection (that PLC scan is part of the figure).

The faults the range, rate and stuck checks cannot see (an in-span fuel offset or drift, moderate noise;
the former open gaps) are tested against the residual monitor (``quality.ResidualMonitor``): a -1 L/min
fuel offset is flagged and the actual AFR stays >= 14.0, a -0.05 L/min per tick drift is flagged, and a
sigma 1 L/min noise burst raises an alarm. The limits it still has (fuel offsets below ~0.3 L/min, small
air offsets) are in docs/reliability.md.
"""

from __future__ import annotations

import hashlib
import math
from collections.abc import Callable

import numpy as np
import pytest
from conftest import REL_FUEL_068

from shsts_rt.control import build_controller
from shsts_rt.daemon.config import load_daemon_config
from shsts_rt.daemon.lastline import hold_air_v

RATIO_AIR = 0.78 / 60 * 14.7  # kg/s of air per L/min of fuel at AFR 14.7


class Spy:
    """The real controller, with a record of every measurement it was given (initialise and step)."""

    def __init__(self, inner):
        self.inner = inner
        self.name = inner.name
        self.steps: list[tuple[float, float]] = []
        self.inits = 0

    def initialise(self, sp, meas, fuel_cmd_v, air_cmd_v):
        self.inits += 1
        self.inner.initialise(sp, meas, fuel_cmd_v, air_cmd_v)

    def step(self, sp, meas, dt, manual=None):
        self.steps.append((meas.fuel_lpm, meas.air_kg_s))
        return self.inner.step(sp, meas, dt, manual=manual)

    def track(self, fuel_cmd_v, air_cmd_v):
        self.inner.track(fuel_cmd_v, air_cmd_v)


def fingerprint(obj, depth=0, seen=None) -> str:
    """A hash of every number and array inside the controller (weights, predictor history, references)."""
    seen = set() if seen is None else seen
    h = hashlib.sha256()

    def walk(o, d):
        if id(o) in seen or d > 8:
            return
        if isinstance(o, bool | int | float | str) or o is None:
            h.update(repr(o).encode())
            return
        seen.add(id(o))
        if isinstance(o, np.ndarray):
            h.update(o.tobytes())
        elif isinstance(o, dict):
            for k in sorted(o, key=str):
                h.update(str(k).encode())
                walk(o[k], d + 1)
        elif isinstance(o, list | tuple) or type(o).__name__ == "deque":
            for v in o:
                walk(v, d + 1)
        elif hasattr(o, "__dict__"):
            for k in sorted(vars(o)):
                h.update(k.encode())
                walk(vars(o)[k], d + 1)

    walk(obj, depth)
    return h.hexdigest()


def _spy():
    cfg = load_daemon_config()
    return Spy(build_controller(cfg.control, "nsmpc"))


async def _drive(
    rig, spy, n, before_tick: Callable[[int], None] | None = None, fp: bool = True, resume: bool = False
):
    """n ticks; per tick: (record, controller stepped?, fingerprint after the tick or None). ``resume``: the
    operator sends `set resume` whenever the daemon sits in lockout (fuel is never re-admitted by itself)."""
    out = []
    for i in range(n):
        if before_tick is not None:
            before_tick(i)
        if resume and rig.loop.state == "lockout" and rig.loop.fb.resume_refusal() is None:
            assert rig.loop.ops.request_resume().ok
        steps = len(spy.steps)
        (rec,) = await rig.run(1)
        out.append((rec, len(spy.steps) > steps, fingerprint(spy.inner) if fp else None))
    return out


def _bad(rec, ch):
    return rec[f"q_{ch}"] == "BAD"


def _check_reaction_and_no_poisoning(rig, ticks, ch, last_good):
    """While BAD: never stepped, the state fingerprint frozen, the commands held exactly for hold_ticks and
    then the safe commands written."""
    fb = rig.cfg.fallback
    bad_idx = [i for i, (r, _, _) in enumerate(ticks) if r["q_fuel"] == "BAD" or r["q_air"] == "BAD"]
    assert bad_idx
    for i in bad_idx:
        rec, stepped, fp = ticks[i]
        assert not stepped, f"controller stepped with a BAD input at tick {rec['k']}"
        assert rec["state"] in ("hold", "safe", "lockout")
    first = bad_idx[0]
    fp0 = ticks[first - 1][2] if first > 0 else None
    run = []  # the first run of consecutive BAD ticks
    for i in bad_idx:
        if run and i != run[-1] + 1:
            break
        run.append(i)
    if fp0 is not None:
        assert all(ticks[i][2] == fp0 for i in run), "controller state changed while an input was BAD"
    held = [ticks[i][0] for i in run[: fb.hold_ticks]]
    # fuel: the last command exactly; air (an integrating valve): the command that holds the valve still,
    # 0 V or the balance of the input bias the air observer has learnt, never below 0 V (lastline.hold_air_v;
    # test_hold_does_not_keep_the_integrating_air_valve_moving, test_hold_keeps_the_air_valve_still_...)
    # (or lower, where the hold's cross-limit acted: never above what the last GOOD air burns at afr_min)
    capped = [any("hold_fuel_rich" in h["limited"] for h in held[: i + 1]) for i in range(len(held))]
    assert all(
        r["fuel_cmd_v"] == last_good["fuel_cmd_v"]
        or (capped[i] and r["fuel_cmd_v"] < last_good["fuel_cmd_v"])
        for i, r in enumerate(held)
    )
    assert all(r["air_cmd_v"] == hold_air_v(-r["resid_air_bias_v"]) for r in held), [
        (r["air_cmd_v"], r["resid_air_bias_v"]) for r in held
    ]
    assert all(r["written"] for r in held)  # held, and the heartbeat still moves
    for i in run[fb.hold_ticks :]:
        r = ticks[i][0]
        assert r["state"] == "safe"
        assert (r["fuel_cmd_v"], r["air_cmd_v"]) == (fb.safe_fuel_cmd_v, fb.safe_air_cmd_v)


async def _case(rel_rig, ch, inject, clear, n_fault, detect_within, per_tick=None, setpoint_step=0.0):
    spy = _spy()
    sp_fuel = REL_FUEL_068
    async with rel_rig(controller=spy) as (rig, _, log):
        warm = await _drive(rig, spy, 10, fp=False)
        last_good = warm[-1][0]
        if setpoint_step:
            sp_fuel = REL_FUEL_068 + setpoint_step
            assert rig.loop.ops.set_setpoints(fuel_lpm=sp_fuel, air_kg_s=sp_fuel * RATIO_AIR).ok
        inject(rig.core.faults, ch)
        ticks = await _drive(
            rig, spy, n_fault, (lambda i: per_tick(rig.core.faults, ch, i)) if per_tick else None
        )
        detect = next((i for i, (r, _, _) in enumerate(ticks) if _bad(r, ch)), None)
        assert detect is not None, f"{ch} fault never detected in {n_fault} ticks"
        assert detect <= detect_within, f"detected after {detect} ticks (bound {detect_within})"
        last_good = ticks[detect - 1][0] if detect > 0 else last_good
        _check_reaction_and_no_poisoning(rig, ticks, ch, last_good)
        assert log.named("alarm raised") and any(
            kw.get("alarm") == f"{ch}_bad" for kw in log.named("alarm raised")
        )
        clear(rig.core.faults, ch)
        rec2 = await _drive(rig, spy, 60, fp=False, resume=True)
        states = [r["state"] for r, _, _ in rec2]
        first_normal = states.index("normal")
        assert first_normal <= rig.cfg.fallback.recover_ticks + 2, states[:10]
        assert all(s == "normal" for s in states[first_normal:])
        assert all(math.isfinite(r["fuel_cmd_v"]) and math.isfinite(r["air_cmd_v"]) for r, _, _ in rec2)
        # nothing NaN leaked into the weights, predictor history or references
        assert not any(math.isnan(v) for v in _numbers(spy.inner)), "NaN inside the controller state"
        tail = rec2[-5:]
        assert all(abs(r["fuel_lpm"] - sp_fuel) < 0.05 * sp_fuel for r, _, _ in tail), [
            r["fuel_lpm"] for r, *_ in tail
        ]
        return detect, first_normal


def _numbers(obj, depth=0, seen=None):
    seen = set() if seen is None else seen
    if id(obj) in seen or depth > 8:
        return
    seen.add(id(obj))
    if isinstance(obj, float):
        yield obj
    elif isinstance(obj, np.ndarray) and obj.dtype.kind == "f":
        yield from (float(v) for v in obj.ravel())
    elif isinstance(obj, dict):
        for v in obj.values():
            yield from _numbers(v, depth + 1, seen)
    elif isinstance(obj, list | tuple):
        for v in obj:
            yield from _numbers(v, depth + 1, seen)
    elif hasattr(obj, "__dict__") and not isinstance(obj, type):
        for v in vars(obj).values():
            yield from _numbers(v, depth + 1, seen)


def _set(attr_fmt: str, value):
    def f(faults, ch, *_):
        setattr(faults, attr_fmt.format(ch=ch), value(ch) if callable(value) else value)

    return f


CASES = {
    # name: (inject, clear, fault ticks, detect within, per-tick, setpoint step)
    "nan": (_set("{ch}", "nan"), _set("{ch}", None), 8, 1, None, 0.0),
    "inf": (_set("{ch}", "inf"), _set("{ch}", None), 8, 1, None, 0.0),
    "out_of_range_high": (
        _set("{ch}_offset", lambda ch: 40.0 if ch == "fuel" else 5.0),
        _set("{ch}_offset", 0.0),
        8,
        1,
        None,
        0.0,
    ),
    "spike": (
        _set("{ch}_spike", lambda ch: 18.0 if ch == "fuel" else 1.8),
        _set("{ch}_spike", 0.0),
        4,
        1,
        None,
        0.0,
    ),
    # detected within 8 ticks: the stuck checks wait out the longest dead time the envelope allows for
    # (the model's 3 s + control.envelope.fuel_delay_margin_s 1 s), so a 4 s rig is not called stuck
    "stuck_while_command_moves": (_set("{ch}", "freeze"), _set("{ch}", None), 14, 8, None, 1.0),
    "noise_burst_large": (
        lambda f, ch: None,
        _set("{ch}_offset", 0.0),
        6,
        2,
        lambda f, ch, i: setattr(f, f"{ch}_offset", (9.0 if ch == "fuel" else 0.9) * (1 if i % 2 else -1)),
        0.0,
    ),
    "drift_out_of_span": (
        lambda f, ch: None,
        _set("{ch}_offset", 0.0),
        14,
        10,
        lambda f, ch, i: setattr(f, f"{ch}_offset", (i + 1) * (3.0 if ch == "fuel" else 0.35)),
        0.0,
    ),
}


@pytest.mark.parametrize("ch", ["fuel", "air"])
@pytest.mark.parametrize("case", sorted(CASES))
async def test_sensor_fault_detected_handled_not_poisoning(rel_rig, case, ch):
    inject, clear, n, within, per_tick, step = CASES[case]
    await _case(rel_rig, ch, inject, clear, n, within, per_tick, step)


# -------------------------------------------------------------------- the former gaps (residual monitor)
async def test_fuel_meter_offset_reading_low_is_detected(rel_rig):
    spy = _spy()
    async with rel_rig(controller=spy) as (rig, _, log):
        await _drive(rig, spy, 10)
        rig.core.faults.fuel_offset = -1.0
        ticks = await _drive(rig, spy, 40)
        assert any(_bad(r, "fuel") for r, _, _ in ticks[:20]), "offset never flagged"


async def test_fuel_meter_offset_reading_low_keeps_the_mixture_lean_measured(rel_rig):
    """The measured consequence of closing the gap above (this test pinned the gap before: with a -1 L/min
    offset every reading stayed GOOD and the actual AFR fell to ~12.3). Now the residual monitor flags the
    reading, the loop holds and then cuts the fuel, and the actual AFR never falls below afr_min."""
    spy = _spy()
    async with rel_rig(controller=spy) as (rig, _, log):
        await _drive(rig, spy, 10)
        rig.core.faults.fuel_offset = -1.0
        afrs = []
        for _ in range(40):
            ((rec, _, _),) = await _drive(rig, spy, 1, fp=False)
            fuel, air = rig.core.plant.actual()
            afrs.append(air / (fuel * 0.78 / 60) if fuel > 0.05 else math.inf)
        assert any(_bad(r, "fuel") for r in [rec]) or rig.loop.state in ("hold", "safe")
        assert min(afrs) >= 14.0, min(afrs)


async def test_in_span_drift_is_detected(rel_rig):
    spy = _spy()
    async with rel_rig(controller=spy) as (rig, _, log):
        await _drive(rig, spy, 10)
        ticks = await _drive(rig, spy, 40, lambda i: setattr(rig.core.faults, "fuel_offset", -0.05 * (i + 1)))
        assert any(_bad(r, "fuel") for r, _, _ in ticks), "drift of -2 L/min over 40 ticks never flagged"


async def test_moderate_noise_burst_raises_a_variance_alarm(rel_rig):
    spy = _spy()
    async with rel_rig(controller=spy) as (rig, _, log):
        await _drive(rig, spy, 10)
        rng = np.random.default_rng(1)
        ticks = await _drive(
            rig, spy, 20, lambda i: setattr(rig.core.faults, "fuel_offset", rng.normal(0, 1.0))
        )
        assert any(r["alarms"] for r, _, _ in ticks), "sigma 1 L/min noise (20 % of the flow) never alarmed"


async def test_hold_does_not_keep_the_integrating_air_valve_moving(rel_rig):
    spy = _spy()
    async with rel_rig(controller=spy) as (rig, _, log):
        await _drive(rig, spy, 10, fp=False)
        rig.core.faults.air_offset = (
            0.25  # reads high for a tick: the air loop answers with a negative command
        )
        await _drive(rig, spy, 1, fp=False)
        rig.core.faults.fuel = "nan"  # the next tick holds that command
        start_air = rig.core.plant.actual()[1]
        ticks = await _drive(rig, spy, rig.cfg.fallback.hold_ticks, fp=False)
        assert all(r["state"] == "hold" for r, _, _ in ticks)
        fuel, air = rig.core.plant.actual()
        assert abs(air - start_air) < 0.05 * start_air, (start_air, air)
        assert air / (fuel * 0.78 / 60) >= 14.0


@pytest.mark.parametrize("offset_v", [-0.1, 0.1])
async def test_hold_keeps_the_air_valve_still_under_a_learnt_input_disturbance(rel_rig, offset_v):
    """A servo-amplifier offset (Fig. 7's 0.1 V, either sign) the loop has balanced for two minutes, then a
    NaN fuel reading: the hold. At 0 V a -0.1 V offset closed the valve 2.5 % of the flow per tick and the
    held fuel ran at AFR 13.75 < afr_min on the third held tick (measured before lastline.hold_air_v);
    the balance holds the air still. A +0.1 V offset at 0 V opens the valve: lean, and the hold stays at
    0 V (never below it)."""
    from shsts_rt.sim.plant import load_plant_config
    from shsts_rt.sim.plant.config import Disturbance

    plant_cfg = load_plant_config().with_disturbances([Disturbance("air", 0.0, offset_v)])
    async with rel_rig(plant_cfg=plant_cfg) as (rig, _, log):
        settled = await rig.run(120)
        assert settled[-1]["air_cmd_v"] == pytest.approx(-offset_v, abs=0.01)  # the loop balances it
        start_air = rig.core.plant.actual()[1]
        rig.core.faults.fuel = "nan"
        recs = await rig.run(1 + rig.cfg.fallback.hold_ticks)
        holds = [r for r in recs if r["state"] == "hold"]
        assert len(holds) == rig.cfg.fallback.hold_ticks
        fuel, air = rig.core.plant.actual()
        afr_min = rig.cfg.control.envelope.afr_min
        assert air / (fuel * 0.78 / 60) >= afr_min, (air, fuel)
        if offset_v < 0:
            assert all(r["air_cmd_v"] == pytest.approx(-offset_v, abs=0.01) for r in holds)
            assert abs(air - start_air) < 0.005 * start_air, (start_air, air)
        else:
            assert all(r["air_cmd_v"] == 0.0 for r in holds)
            assert air > start_air  # the valve opens: lean


async def test_frozen_air_reading_is_caught_before_the_mixture_is_rich(rel_rig):
    spy = _spy()
    async with rel_rig(controller=spy) as (rig, _, log):
        await _drive(rig, spy, 10, fp=False)
        fuel_sp = REL_FUEL_068 - 0.8
        assert rig.loop.ops.set_setpoints(fuel_lpm=fuel_sp, air_kg_s=fuel_sp * RATIO_AIR).ok
        await _drive(rig, spy, 4, fp=False)
        rig.core.faults.air = "freeze"  # frozen above the new setpoint, while the air loop is still closing
        for _ in range(30):
            ((rec, _, _),) = await _drive(rig, spy, 1, fp=False)
            fuel, air = rig.core.plant.actual()
            if rec["q_air"] == "BAD":
                return
            assert fuel < 0.05 or air / (fuel * 0.78 / 60) >= 14.0, (
                "rich before the frozen reading was flagged"
            )
        raise AssertionError("the frozen air reading was never flagged in 30 ticks")


def _air_quality():
    from shsts_rt.daemon.quality import ChannelQuality

    # the rig's air check: 0.24 kg/s^2 per V x 0.7 (the least travel any valve of the range gives)
    return ChannelQuality(
        "air_flow", "kg/s", -0.05, 3.0, 1.5, 5, 0.2, dead_ticks=3, travel_gain=0.24 * 0.7, travel_min=0.01
    )


@pytest.mark.parametrize("converging", [False, True])
def test_air_travel_stuck_check_takes_the_input_bias_uncertainty_off(converging):
    """Three identical air readings while command + learnt bias imply valve travel: stuck, unless the bias
    itself was still moving (an observer converging after an upset: the travel it implies is that
    uncertain). Measured before: the converging case went to hold and resumed a tick rich (AFR 13.88)."""
    q = _air_quality()
    reasons = []
    for k in range(10):
        # the command balances a -0.1 V upset; the observer's bias reaches -0.07 (converging) or sits at
        # -0.07 all along; the valve input command + bias is 0.03 V either way
        bias = -0.07 + (0.006 * (9 - k) if converging else 0.0)
        y = 0.9958 if k >= 7 else 0.99 + 0.001 * k
        reasons.append(q.check(y, 0.1 + bias, 1.0, bias))
    if converging:
        assert reasons[-1] is None
    else:
        assert reasons[-1] is not None and "stuck" in reasons[-1]


@pytest.mark.parametrize("turning", [False, True])
def test_air_travel_stuck_check_takes_the_net_of_commands_that_turn_over(turning):
    """The valve integrates its command: between the first and the last of three identical readings it
    moved by the net of the commands over their intervals. Commands that turn over (+0.08 then -0.08 V)
    leave it where it was, so three identical readings are not "stuck" (measured before, with the sum of
    the commands' sizes: a start's air commands -0.084 then +0.025 V tripped it on three identical noisy
    readings, robustness campaign d0051, smith_pi: hold at 10 s); the same size held one way is."""
    q = _air_quality()
    reasons = []
    for k in range(10):
        u = (0.08 if k % 2 else -0.08) if turning else 0.08
        y = 0.9958 if k >= 7 else 0.99 + 0.001 * k
        reasons.append(q.check(y, u, 1.0, 0.0))
    if turning:
        assert reasons[-1] is None
    else:
        assert reasons[-1] is not None and "stuck" in reasons[-1]


@pytest.mark.parametrize("still_for", [0, 70])
def test_a_slowly_converging_bias_is_uncertain_over_its_window_not_the_history(still_for):
    """The observer converges over tens of ticks: 0.003 V a tick here, so over the check's 5-tick history
    it moves 0.012 V while command + bias is 0.05 V (its shortfall): 0.0128 kg/s of implied travel, past
    the 0.01 limit. Its spread over the last BIAS_WINDOW ticks is the travel's
    uncertainty: three identical readings then are not "stuck" (measured before: the outputs held 35 s
    after the robustness rich upset, campaign d0108). A bias that has sat still for the whole window is
    certain again, and a frozen reading under it is caught."""
    from shsts_rt.daemon.quality import BIAS_WINDOW

    q = _air_quality()
    reasons = []
    n = 40 + still_for
    for k in range(n):
        bias = -0.06 - 0.003 * min(k, 40)  # from -0.06 to -0.18 over 40 ticks, then still
        y = 0.9958 if k >= n - 3 else 0.99 + 0.0001 * k
        reasons.append(q.check(y, 0.05, 1.0, bias))  # command + bias: 0.05 V, the observer's shortfall
    assert still_for == 0 or still_for > BIAS_WINDOW
    if still_for:
        assert reasons[-1] is not None and "stuck" in reasons[-1]
    else:
        assert reasons[-1] is None
