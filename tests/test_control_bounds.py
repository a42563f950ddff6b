"""predictor.FlowBounds: bounds on the actual flow that hold for every plant of the envelope's ranges
(issue 11), driven here by an exact simulation of a lag / integrating channel with a dead time, no rig."""

from __future__ import annotations

import math

import numpy as np
import pytest

from shsts_rt.control.config import AirModelConfig, FuelModelConfig
from shsts_rt.control.predictor import FlowBounds, discrete_model


def _plant(model, gain_scale: float, delay: int, commands, tau_scale: float = 1.0):
    """Actual and measured flow of a channel whose gain is gain_scale x the model's (its first lag
    tau_scale x) and whose reading is ``delay`` ticks late; the command of tick k acts over [k, k+1]."""
    taus = tuple(t * (tau_scale if i == 0 else 1.0) for i, t in enumerate(model.time_constants_s))
    m = type(model)(gain=model.gain * gain_scale, time_constants_s=taus)
    Ad, Bd, C = discrete_model(m, 1.0)
    x = np.zeros(len(Bd))
    actual = [float(C @ x)]
    for u in commands:
        x = Ad @ x + Bd * u
        actual.append(float(C @ x))
    reading = [actual[max(0, k - delay)] for k in range(len(actual))]
    return actual, reading


@pytest.mark.parametrize("gain_scale", [0.7, 1.0, 1.5])
@pytest.mark.parametrize("delay", [2, 3, 4])
def test_fuel_bounds_contain_the_actual_flow_for_every_plant_of_the_range(gain_scale, delay):
    model = FuelModelConfig(noise_sigma=0.0)
    rng = np.random.default_rng(delay)
    commands = np.concatenate([np.linspace(0, 3, 8), np.full(10, 3.0), 3 + rng.uniform(-0.5, 0.5, 30)])
    actual, reading = _plant(model, gain_scale, delay, commands)
    b = FlowBounds(model, 1.0, (0.7, 1.5), 1.0)
    b.reset(0.0, 0.0)
    u_prev = 0.0
    for k in range(1, len(commands)):
        lo, hi = b.update(reading[k], u_prev)
        assert lo - 1e-9 <= actual[k] <= hi + 1e-9, (k, lo, actual[k], hi)
        u_prev = commands[k]


@pytest.mark.parametrize("tau_scale", [0.7, 1.3])
def test_fuel_bounds_hold_a_start_ramp_on_a_pump_slower_or_faster_than_the_model(tau_scale):
    """The pump's lag is known to within its a1 range (0.7-1.3 x): a start from rest at the highest gain
    and the longest dead time, the bounds one period ahead against the actual flow. Without the lag's
    dynamics term (LAG_MARGIN) the slower pump runs above the upper bound once the ramp stops, and the
    faster one above the upper bound on the ramp's first tick (measured; with the bank of three lags,
    FlowBounds._alt, both hold: the rich start tick of robustness combined_rich seeds 7-10)."""
    model = FuelModelConfig(noise_sigma=0.0)
    commands = list(np.linspace(0.0, 1.5, 5)) + [1.5] * 12
    actual, reading = _plant(model, 1.5, 4, commands, tau_scale=tau_scale)
    b = FlowBounds(model, 1.0, (0.7, 1.5), 1.0)
    b.reset(0.0, 0.0)
    u_prev = 0.0
    for k in range(1, len(commands) - 1):
        b.update(reading[k], u_prev)
        u = commands[k]
        assert b.next_lower(u) - 1e-9 <= actual[k + 1] <= b.next_upper(u) + 1e-9, (k, actual[k + 1])
        u_prev = u


def test_fuel_bounds_meet_the_reading_once_still_and_learn_the_gain():
    model = FuelModelConfig(noise_sigma=0.0)
    commands = [2.0] * 30
    actual, reading = _plant(model, 1.3, 3, commands)
    b = FlowBounds(model, 1.0, (0.7, 1.5), 1.0)
    b.reset(0.0, 0.0)
    for k in range(1, 30):
        b.update(reading[k], commands[k - 1])
    assert b.upper - b.lower == pytest.approx(
        2 * FlowBounds.REL_MARGIN * reading[-1], rel=1e-6
    )  # margins only
    g = b.gain_estimate()
    assert g is not None and g == pytest.approx(1.3 * model.gain, rel=0.01)


def test_a_start_from_rest_assumes_the_highest_gain():
    """No record yet: the fuel the guard allows is what the 1.5 x pump would give (the rich start of
    issue 11 on a 2.0 L/min/V pump), with the fastest lag of its a1 range (LAG_MARGIN)."""
    import dataclasses

    model = FuelModelConfig(noise_sigma=0.0)
    b = FlowBounds(model, 1.0, (0.7, 1.5), 1.0)
    b.reset(0.0, 0.0)
    b.update(0.0, 0.0)
    u = b.max_command(3.0)
    taus = model.time_constants_s
    fast = dataclasses.replace(model, time_constants_s=(taus[0] * (1 - FlowBounds.LAG_MARGIN), *taus[1:]))
    _a, bd, c = discrete_model(fast, 1.0)
    step = float(c @ bd) / model.gain  # the fastest lag's one-tick response, unit gain
    assert 1.5 * model.gain * step * u == pytest.approx(3.0, rel=1e-6)


@pytest.mark.parametrize("gain_scale", [0.7, 1.3])
@pytest.mark.parametrize("delay", [1, 2])
def test_air_lower_bound_holds_while_the_air_is_closed_down(gain_scale, delay):
    model = AirModelConfig(noise_sigma=0.0)
    commands = [0.5] * 4 + [0.0] * 6 + [-0.3] * 5 + [0.0] * 10
    actual, reading = _plant(model, gain_scale, delay, commands)
    actual = [a + 0.5 for a in actual]  # from a running flow of 0.5 kg/s
    reading = [r + 0.5 for r in reading]
    b = FlowBounds(model, 1.0, (0.7, 1.3), 1.0)
    b.reset(0.5, 0.0)
    for k in range(1, len(commands)):
        lo, _ = b.update(reading[k], commands[k - 1])
        assert lo <= actual[k] + 1e-9, (k, lo, actual[k])


def _air_run(inputs, *, sigma, estimate, seed, noisy=True, spike=0.0, confirm=None, grows=None):
    """An air channel at rest (0.9 kg/s, command 0 V) whose valve takes the input disturbance ``inputs``
    (V per tick), the command held (the model still), the reading 2 ticks late, with white noise of
    ``sigma`` (``noisy``) and ``spike`` added to the reading at tick 20; the bounds with the rig loop's
    noise estimate ``estimate`` and, with ``confirm``, both of the growth's rules at that many sigmas
    (inf: the rate alone), with ``grows`` the ticks an onset's further growth is followed at once (0:
    none). Per tick: (actual now, the guard's bound now, the guard's bound one period
    ahead, actual one period ahead, the floor's bound now)."""
    model = AirModelConfig(noise_sigma=sigma)
    rng = np.random.default_rng(seed)
    actual, reading = _plant(model, 1.0, 2, inputs)
    actual = [a + 0.9 for a in actual]
    reading = [r + 0.9 + (rng.normal(0.0, sigma) if noisy else 0.0) for r in reading]
    reading[20] += spike
    b = FlowBounds(model, 1.0, (0.7, 1.3), 1.0)
    if confirm is not None:
        b.GROWTH_CONFIRM = b.GROWTH_ALONE = confirm
    if grows is not None:
        b.ONSET_GROWS = grows
    b.reset(reading[0], 0.0)
    b.noise_sigma = estimate
    out = []
    for k in range(1, len(inputs)):
        b.update(reading[k], 0.0)  # the command never moved: the disturbance is the valve's
        out.append((actual[k], b.guard_lower, b.next_lower(0.0, guard=True), actual[k + 1], b.lower))
    return out


def _air_upset(noise_sigma: float, estimate: float, seed: int = 3):
    """A -0.1 V valve upset at tick 30 (_air_run); per tick (actual, guard_lower, lower)."""
    out = _air_run([0.0] * 30 + [-0.1] * 12, sigma=noise_sigma, estimate=estimate, seed=seed)
    return [(a, g, lo) for a, g, _n, _a1, lo in out]


def test_the_fuel_guards_air_bound_takes_an_upsets_onset_at_once():
    """The reading first shows the upset at tick 33 (the flow then is already fixed by earlier commands);
    the air floor's rate follows it at the trend's filter (0.6), the fuel guard's takes it at once, so
    from the next tick, the first a fuel command can act on, the guard's bound holds the actual air and
    the other does not (measured here: it is above the actual air at ticks 34, 35 and 37; on the
    robustness rich upset that lag let one tick run at AFR 13.998)."""
    out = _air_upset(0.0008, 0.0008)
    onset = [k for k, (a, g, lo) in enumerate(out) if g < lo - 1e-6]
    assert onset and out[onset[0]][0] < 0.9 - 0.05, onset  # they part when the reading shows the fall
    for _a, g, lo in out:
        assert g <= lo + 1e-12  # never above the other (only ever tightens the fuel)
    after = out[onset[0] + 1 :]
    assert all(g <= a for a, g, lo in after), after
    assert any(lo > a for a, g, lo in after)  # the slow rate's bound misses the fall


def test_without_a_noise_estimate_the_guards_air_bound_is_the_other():
    """lmpc and a start without a noise estimate: no onset gate, the two bounds are one."""
    for _a, g, lo in _air_upset(0.0008, 0.0):
        assert g == pytest.approx(lo, abs=1e-12)


def _air_onset(seed: int, confirm: float | None = None, spike: float = 0.0, noisy: bool = True):
    """As _air_upset, but the -0.1 V upset begins within tick 30 (a fifth of it shows in the first
    increment) or, with ``spike``, no upset and one reading off by ``spike`` at tick 20 (_air_run)."""
    inputs = [0.0] * 40 if spike else [0.0] * 30 + [-0.02] + [-0.1] * 12
    return _air_run(
        inputs, sigma=0.0008, estimate=0.0008, seed=seed, noisy=noisy, spike=spike, confirm=confirm
    )


def _holds_from_the_onset(out) -> bool:
    """From the tick the gate takes the onset (the guard's bound parts from the floor's) on, the guard's
    bound holds the actual air now and one period ahead."""
    onset = next(i for i, o in enumerate(out) if o[1] < o[4] - 1e-6)
    return all(g <= a + 1e-9 and n <= a1 + 1e-9 for a, g, n, a1, _lo in out[onset:])


def test_the_guards_rate_counts_a_confirmed_onsets_growth_one_tick_more():
    """An upset that begins between two readings shows a fifth of its rate in the first increment the
    gate takes: the guard's rate taken at once is short and its bound (now, and one period ahead, the
    fuel command's horizon) stands above the actual air at the onset. With the onset's growth counted
    once more the bound holds from the onset on 17 of 20 noise seeds (measured), without it on none."""
    with_growth = sum(_holds_from_the_onset(_air_onset(s)) for s in range(20))
    without = sum(_holds_from_the_onset(_air_onset(s, confirm=math.inf)) for s in range(20))
    assert with_growth >= 15 and without <= 1, (with_growth, without)


def test_an_onsets_rate_still_growing_the_tick_after_is_followed_at_once():
    """A -0.06 V upset that begins late in a tick (a sixth of it in the first increment): the gate takes
    the onset, but the next increment's growth is within its 4 sigmas and was smoothed, so the guard's
    bound one period ahead stood above the actual air. Followed at once (and grown) on the tick after an
    onset, the bound holds from the onset on 20 of 20 noise seeds (measured), smoothed on 9."""
    inputs = [0.0] * 30 + [-0.01] + [-0.06] * 12

    def holds(grows):
        runs = [_air_run(inputs, sigma=0.0008, estimate=0.0008, seed=s, grows=grows) for s in range(20)]
        return sum(_holds_from_the_onset(out) for out in runs)

    followed, smoothed = holds(None), holds(0)
    assert followed >= 18 and smoothed <= 12, (followed, smoothed)


def test_a_lone_spike_at_rest_is_not_grown_into_a_faster_onset():
    """The growth needs the tick before to have moved the same way (the ramp's partial first increment)
    or a move beyond GROWTH_ALONE (5) sigmas of an increment (1.13 g/s here). A single reading 5 g/s low
    at rest (4.4 sigma: past the gate's 4, short of 5) is taken as an onset at once but not grown: the
    guard's bound bottoms at 0.8789 kg/s (measured). At 6 g/s (5.3 sigma) it is grown: 0.8639."""

    def lowest(spike):
        out = _air_onset(0, spike=spike, noisy=False)
        assert any(g < lo - 0.005 for _a, g, _n, _a1, lo in out)  # the gate took it at once
        return min(g for _a, g, _n, _a1, _lo in out)

    assert lowest(-0.005) > 0.875
    assert lowest(-0.006) < 0.87


def test_an_onset_past_five_sigmas_is_grown_without_the_tick_before(monkeypatch):
    """A -0.1 V valve upset from a tick's start, read 2 ticks late at twice the model's noise (1.6 g/s,
    the rig loop's estimate the same): the first increment is the servo lag's share of the rate (0.57 of
    it at best, less when the upset starts within the tick), about 5-6 sigma of an increment here, and
    the tick before shows nothing. Grown from 5 sigma alone the guard's bound holds the actual air from
    the onset on 14 of 20 noise seeds, from 6 on 8 (measured: the rest are the first increment's
    shortfall, which no rate from one reading can see)."""
    inputs = [0.0] * 30 + [-0.1] * 12

    def holds(alone):
        monkeypatch.setattr(FlowBounds, "GROWTH_ALONE", alone)
        runs = [_air_run(inputs, sigma=0.0016, estimate=0.0016, seed=s) for s in range(20)]
        return sum(_holds_from_the_onset(out) for out in runs)

    five, six = holds(5.0), holds(6.0)
    assert five >= 12 and six <= 10, (five, six)


def _air_loop(
    gain_scale: float,
    delay: int,
    seed: int,
    ticks: int = 140,
    upset: tuple[int, int, float] = (60, 10**9, -0.1),
):
    """An air channel gain_scale x the model's gain, its reading ``delay`` ticks late with the model's
    noise, under a proportional law on the reading (r = 0.9 kg/s, 0.7 from tick 10, 0.9 from tick 25);
    a valve upset (``upset``: from tick, until tick, V; default -0.1 V from 60 on) that the law answers by
    holding its command off zero, and a setpoint step to 0.85 at tick 100 on top of it. Per tick from 1:
    (actual, lower bound, g_lo, g_hi, the gain range of the true dead time's hypothesis)."""
    model = AirModelConfig()
    m = type(model)(gain=model.gain * gain_scale, time_constants_s=model.time_constants_s)
    Ad, Bd, C = discrete_model(m, 1.0)
    rng = np.random.default_rng(seed)
    x = np.zeros(len(Bd))
    actual = [0.9]
    b = FlowBounds(model, 1.0, (0.7, 1.3), 1.0)
    b.reset(0.9, 0.0)
    b.noise_sigma = model.noise_sigma
    u, out = 0.0, []  # (u: the command applied over the period that ends at tick k)
    for k in range(1, ticks):
        d = upset[2] if upset[0] < k <= upset[1] else 0.0
        x = Ad @ x + Bd * (u + d)
        actual.append(0.9 + float(C @ x))
        y = actual[max(0, k - delay)] + rng.normal(0.0, model.noise_sigma)
        lo, _ = b.update(y, u)
        out.append((actual[k], lo, b.g_lo, b.g_hi, b.g_ranges[delay - b.d_lo]))
        r = 0.7 if 10 <= k < 25 else 0.85 if k >= 100 else 0.9
        u = 1.0 * (r - y)  # (a proportional law: the upset leaves the command held off zero, at 0.1 V)
    return out


@pytest.mark.parametrize("gain_scale", [0.8, 1.2])
def test_an_answered_input_disturbance_does_not_collapse_the_air_gain_fit(gain_scale):
    """An input disturbance the law holds its command against ramps the model's increments by a constant
    while the reading stays still: fitted without an intercept that reads as a gain near zero (the fitted
    range fell to the prior's lowest, 0.6 x the true gain, on a 1.18 x valve: programmes campaign,
    ramp_step_down d0096). With the intercept and the fits started afresh after the onset, the range
    keeps the true gain from the first fit on, through the upset and the setpoint step after it."""
    true = AirModelConfig().gain * gain_scale
    out = _air_loop(gain_scale, 2, seed=1)
    fitted = [(g_lo, g_hi) for _a, _lo, g_lo, g_hi, _r in out[30:]]
    assert fitted[0][1] - fitted[0][0] < 0.5 * AirModelConfig().gain  # the fit has narrowed the prior
    missed = [f for f in fitted if not f[0] <= true <= f[1]]
    assert not missed, missed[:3]
    # and the (slow-rate) lower bound holds the actual air again once its rate has followed the upset
    # (tick 67: the reading shows it at 63), to the end
    assert all(lo <= a + 1e-9 for a, lo, _g, _h, _r in out[66:])


@pytest.mark.parametrize("gain_scale", [0.8, 1.3])
def test_a_fit_through_an_upsets_end_narrows_no_gain_range(gain_scale):
    """A +0.1 V upset that ends while the law still moves its command against it (ticks 60-70): no onset
    gate sees the end (the model moves), so the fit's window holds a rate that was not constant. Fitted
    through it, the true dead time's gain came out at half the true one and its range dropped the true
    gain (a 1.3 x valve read 2 s late in Fig. 12: range (0.18, 0.21) against 0.34, and a rich tick at
    AFR 13.8). Such a fit's residual is many times the reading's noise: it narrows nothing, and the
    true dead time's range keeps the true gain on every tick, through the end and the setpoint step."""
    true = AirModelConfig().gain * gain_scale
    out = _air_loop(gain_scale, 2, seed=1, upset=(60, 70, 0.1))
    ranges = [r for *_x, r in out[30:]]
    missed = [(k + 31, r) for k, r in enumerate(ranges) if not r[0] <= true <= r[1]]
    assert not missed, missed[:3]
    assert min(hi - lo for lo, hi in ranges) < 0.5 * AirModelConfig().gain  # and it does narrow


def _onset_steps(inputs, *, estimate: float, spike: float = 0.0, noisy: bool = False, seed: int = 3):
    """The air bounds' onset_step per tick of an exact valve run (reading 2 ticks late, the command never
    moved: every move is the valve's upset), a reading off by ``spike`` at tick 20; and the valve's
    disturbance rate per tick at the model's gain (reading units)."""
    sigma = 0.0008
    model = AirModelConfig(noise_sigma=sigma)
    rng = np.random.default_rng(seed)
    _actual, reading = _plant(model, 1.0, 2, inputs)
    reading = [r + 0.9 + (rng.normal(0.0, sigma) if noisy else 0.0) for r in reading]
    reading[20] += spike
    b = FlowBounds(model, 1.0, (0.7, 1.3), 1.0)
    b.reset(reading[0], 0.0)
    b.noise_sigma = estimate
    steps = []
    for k in range(1, len(inputs)):
        b.update(reading[k], 0.0)
        steps.append(b.onset_step)
    return steps, model.gain * max(inputs, key=abs)


@pytest.mark.parametrize(("estimate", "noisy"), [(0.0, False), (0.0008, True)])
def test_an_upsets_onset_step_is_the_rate_it_shows_and_its_growth(estimate, noisy):
    """A +0.1 V valve upset from rest (the air law's onset feed-forward takes onset_step): on a noise-free
    reading (no noise estimate) and through the onset gate on a noisy one, the steps come on the
    reading's first two increments of the upset (the servo lag's partial first one, then its growth),
    nothing before, and add up to the upset's rate (measured 0.97-1.0 of it)."""
    steps, rate = _onset_steps([0.0] * 30 + [0.1] * 12, estimate=estimate, noisy=noisy)
    taken = [k for k, s in enumerate(steps) if s != 0.0]
    assert taken and taken[0] >= 30 and len(taken) <= 3, taken
    assert all(s > 0.0 for s in steps if s != 0.0)
    assert sum(steps) == pytest.approx(rate, rel=0.1), (sum(steps), rate)


def test_a_spikes_return_is_no_onset_the_other_way(monkeypatch):
    """A reading 7 g/s low at rest (6 sigma of an increment at the 0.8 g/s estimate) is an onset the gate
    takes (the guard's side), and the next reading's return moves the rate 7 g/s back up: measured from
    the spike's rate that is an onset of its own, 'lean', which stepped the air law for nothing
    (programmes step_down_up d0073). From zero it is no upset: no lean step at all (and with the whole
    move counted, one)."""
    steps, _rate = _onset_steps([0.0] * 40, estimate=0.0008, spike=-0.007)
    assert any(s < 0.0 for s in steps)  # the spike itself: taken
    assert max(steps) == 0.0, steps
    monkeypatch.setattr(FlowBounds, "_onset_step", lambda self, i, new, old, inc_sigma: new - old)
    steps, _rate = _onset_steps([0.0] * 40, estimate=0.0008, spike=-0.007)
    assert max(steps) > 0.005


def test_an_increment_short_of_five_sigmas_steps_nothing(monkeypatch):
    """A reading 5 g/s high at rest (4.4 sigma of an increment at the 0.8 g/s estimate): the gate takes it
    at once for the guard's bound, but the law steps only on a rate beyond 5 sigma: no step. From 4 sigma
    (the gate's own threshold) it stepped, and on a noisy reading whose estimate ran 15 % low a 4.8 sigma
    increment stepped the air law 0.027 V and the fuel followed the dip (robustness-noise-per-draw
    d0096, measured)."""
    steps, _rate = _onset_steps([0.0] * 40, estimate=0.0008, spike=0.005)
    assert steps == [0.0] * len(steps)
    monkeypatch.setattr(FlowBounds, "GROWTH_ALONE", FlowBounds.BIAS_STEP)
    steps, _rate = _onset_steps([0.0] * 40, estimate=0.0008, spike=0.005)
    assert max(steps) > 0.004
