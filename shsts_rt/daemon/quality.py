"""Input quality (reliability-and-safety.md §2 and §5.4): each flowmeter reading is GOOD or BAD with a reason.

Checks, in order, per channel (fuel L/min, air kg/s):

1. **finite** (``math.isfinite``): NaN / inf are BAD at once;
2. **in range**: the flowmeter span with margin (``quality.*_range_*``);
3. **fresh**: ``plc_cycle`` must move; unchanged for ``stale_ticks`` consecutive ticks marks *every*
   input BAD (stale data from a hung PLC program or a frozen gateway);
4. **plausible rate**: ``|y_k - y_last_good| / (n T)`` above the configured maximum is a spike;
   one sample is rejected (BAD), and the reference stays the last GOOD value;
5. **stuck**: a bit-identical value for ``stuck_ticks`` ticks while that channel's command had moved by
   at least ``stuck_min_cmd_change_v`` in total over ``stuck_ticks`` ticks that lie ``*_dead_ticks`` earlier
   (a live plant answers a moving input after its dead time; a frozen transmitter never does). The dead
   time matters: without it a plant started from rest (fuel reads exactly 0 L/min for the flowmeter's
   3 s) was flagged stuck in the first seconds of ``run --emulator``. A plant at rest with a constant
   command is not flagged. Once flagged,
   the channel stays BAD until the reading moves (else holding the command would "clear" it).

   For the integrating air channel also: bit-identical readings while the applied commands imply valve
   travel k' * |sum (u + b_u)| * T >= ``air_stuck_travel_kg_s`` beyond the dead time (a small constant
   closing command keeps closing the valve; gap 2 of docs/reliability.md);
6. **model residual, drift, noise** (:class:`ResidualMonitor`, gap 3): the reading against a model of its
   channel driven by the applied commands; a frozen reading (3 identical samples) whose residual exceeds
   its limit is flagged stuck at once.

A BAD reading is never used as a measurement: the loop then does not call ``controller.step`` (adaptation
and predictor history stay frozen) and holds, then drives the safe state (see ``loop.py``).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from ..registers import STATUS_LOCAL_MANUAL, STATUS_WATCHDOG_TRIPPED
from .config import QualitySection

# a residual this many times its limit is alarmed at once (no persistence): a -1 L/min fuel offset made
# the loop add fuel within the 3 ticks of persistence (actual AFR 13.65, measured); model mismatch of the
# paper's variations stays far below (see docs/daemon.md, residual monitor)
GROSS_FACTOR = 3.0
# drift (lag channels only): |residual| above half its limit and growing by more than this fraction of the
# limit every tick for DRIFT_TICKS ticks. Not for the integrating air channel, where a growing residual is
# exactly what a genuine input disturbance looks like until the observer has learnt it.
DRIFT_TICKS = 4
# fuel residual alarm in safe at 0 V this long (more than the 3 s dead time + lags): re-learn if the
# reading is at zero (see InputQuality._relearn_fuel)
RELEARN_TICKS = 10
# commands within this band (V) over the residual's window count as still: a residual that moves then is a
# sensor's doing, whatever the plant's gain and dead time
STILL_CMD_V = 0.02
# relative gain error the soft path allows for (the envelope's default range: 0.7-1.5 x the model)
MODEL_UNCERTAINTY = 1.0
# soft residual alarms on this many ticks (decaying by one per quiet tick): the model is wrong, say so
MISMATCH_TICKS = 20
DRIFT_STEP_FRACTION = 0.1
BIAS_WINDOW = 60  # ticks of the input bias whose spread is the stuck check's travel uncertainty


@dataclass
class ChannelQuality:
    name: str
    unit: str
    lo: float
    hi: float
    max_rate: float
    stuck_ticks: int
    stuck_min_cmd_change_v: float
    dead_ticks: int = 0  # ticks before a command change can show in this reading (dead time + lag)
    travel_gain: float = 0.0  # integrating channel: k' (unit/s per V); > 0 enables the travel stuck check
    travel_min: float = math.inf  # implied travel (unit) over bit-identical readings that flags stuck
    closed_below: float = 0.005  # reading at or below this: the valve is shut, closing commands do nothing
    last_good: float | None = None
    ticks_since_good: int = 0
    stuck_at: float | None = None  # latched once detected: BAD until the reading moves again
    # (value, command) pairs over the stuck check's ticks and the dead time
    history: deque[tuple[float, float]] = field(default_factory=deque)
    # the input bias the command includes (the air observer's b_u, 0 for none) over the last BIAS_WINDOW
    # ticks: its spread is the travel's uncertainty
    bias_record: deque[float] = field(default_factory=lambda: deque(maxlen=BIAS_WINDOW))

    def check(self, y: float, cmd_v: float | None, period_s: float, bias_v: float = 0.0) -> str | None:
        """Return None if GOOD, else the reason (one short phrase). ``bias_v``: the learnt input bias
        ``cmd_v`` already includes (integrating channel), whose recent movement is its uncertainty."""
        self.history.append((y, math.nan if cmd_v is None else cmd_v))
        while len(self.history) > self.stuck_ticks + self.dead_ticks:
            self.history.popleft()
        self.bias_record.append(bias_v)
        reason = self._reason(y, period_s)
        if reason is None:
            self.last_good = y
            self.ticks_since_good = 0
        else:
            self.ticks_since_good += 1
        return reason

    def _reason(self, y: float, period_s: float) -> str | None:
        if not math.isfinite(y):
            return f"{self.name} reading is {y!r}"
        if not self.lo <= y <= self.hi:
            return f"{self.name} reading {y:g} {self.unit} outside {self.lo:g} .. {self.hi:g}"
        if self.last_good is not None:
            dt = period_s * (self.ticks_since_good + 1)
            rate = abs(y - self.last_good) / dt
            if rate > self.max_rate:
                return f"{self.name} changed at {rate:.3g} {self.unit}/s (> {self.max_rate:g}): implausible"
        if self.stuck_at is not None:
            if y == self.stuck_at:
                return f"{self.name} reading stuck at {y:g} {self.unit} (latched until it moves)"
            self.stuck_at = None
        if self.travel_gain > 0:
            reason = self._travel_stuck(y, period_s)
            if reason is not None:
                return reason
        if len(self.history) >= self.stuck_ticks + self.dead_ticks:
            # the commands old enough that their effect must show in the latest stuck_ticks readings
            hist = list(self.history)
            values = [h[0] for h in hist[self.dead_ticks :]]
            cmds = [h[1] for h in hist[: self.stuck_ticks]]
            if all(v == values[0] for v in values) and all(math.isfinite(c) for c in cmds):
                moved = sum(abs(b - a) for a, b in zip(cmds, cmds[1:], strict=False))
                if moved >= self.stuck_min_cmd_change_v:
                    self.stuck_at = y
                    return (
                        f"{self.name} reading stuck at {y:g} {self.unit} for {len(values)} ticks "
                        f"while its command moved {moved:.2f} V"
                    )
        return None

    def identical_run(self) -> int:
        """How many of the latest readings are bit-identical to the newest one."""
        hist = list(self.history)
        n = 0
        while n < len(hist) and hist[-1 - n][0] == hist[-1][0]:
            n += 1
        return n

    def _travel_stuck(self, y: float, period_s: float) -> str | None:
        """Integrating channel: the valve travel the applied commands imply, k' * |sum u| * T, over the
        bit-identical readings (each interval's command taken ``dead_ticks`` earlier, beyond the dead
        time). A live valve moved by that much changes the reading; a frozen transmitter does not. Needs no
        varying command: a small constant closing command still moves the valve (gap 2)."""
        hist = list(self.history)
        n = self.identical_run()
        if n < 3:
            # two identical readings of a live, noisy, quantised transmitter happen by chance (measured:
            # about one tick in 20 at the rig's noise and 0.1 g/s quantum); three in a row do not
            return None
        # the input bias is an estimate: while it still moves (the observer converging after an upset),
        # the command + bias is that uncertain, and so is the travel it implies. Its spread up to the run's
        # first identical reading is taken off each interval's command. Decision, measured: after a -0.1 V
        # air upset the observer's bias was still 0.03 V short when three quantised readings came out
        # identical; "stuck" went to hold, whose 0 V let the upset drift the air down, and the resume ran
        # a tick at AFR 13.88 (robustness fuel_delay_2s, smith_pi, seed 7; campaign d0037 likewise). A
        # frozen transmitter under a still bias is caught as before.
        # The spread is taken over the last BIAS_WINDOW ticks up to that reading, not over the few of the
        # history: the observer converges over tens of ticks, and over the history's 5 it moved 0.018 V
        # while it was still 0.034 V short, three quantised readings came out identical 35 s after the
        # robustness rich upset and "stuck" held the outputs (robustness campaign d0108, nsmpc, 255 s)
        bias = list(self.bias_record)[: len(self.bias_record) - n + 1]
        unc = max(bias) - min(bias) if bias else 0.0
        # the valve integrates its command, so what the run's first and last readings must differ by is
        # the net of the intervals' commands, not the sum of their sizes. Decision, measured: with the sum,
        # a start whose air commands turned over (-0.084 then +0.025 V) while the air stood still tripped
        # "stuck" on three identical noisy readings (robustness campaign d0051, smith_pi, 10 s: hold)
        net, used = 0.0, 0
        for i in range(len(hist) - n + 1, len(hist)):  # the n-1 intervals between identical readings
            j = i - self.dead_ticks
            if j < 0:
                return None  # not enough history beyond the dead time yet
            u = hist[j][1]
            if not math.isfinite(u):
                return None
            if y <= self.closed_below and u < 0:
                continue  # a shut valve cannot close further: identical readings are expected
            net += u
            used += 1
        travel = max(0.0, abs(net) - used * unc) * self.travel_gain * period_s
        if travel >= self.travel_min:
            self.stuck_at = y
            return (
                f"{self.name} reading stuck at {y:g} {self.unit} for {n} ticks while the applied commands "
                f"imply {travel:.3g} {self.unit} of valve travel"
            )
        return None

    def reset_reference(self) -> None:
        """Forget the rate reference (after a long outage the plant may have moved legitimately)."""
        self.last_good = None
        self.ticks_since_good = 0
        self.history.clear()
        self.bias_record.clear()
        self.stuck_at = None


class InputQuality:
    """Quality of the two flowmeters and of the PLC data as a whole (freshness via ``plc_cycle``)."""

    def __init__(self, cfg: QualitySection, period_s: float = 1.0, control: Any = None) -> None:
        """``control``: the daemon's ControlConfig (None: its defaults); its channel models
        (``control.<ch>.model``) and the envelope's dead-time margins are the residual monitor's and
        the stuck checks' model: one model per channel."""
        from ..control.config import ControlConfig

        ctl = control if control is not None else ControlConfig()
        fm, am = ctl.fuel.model, ctl.air.model
        env = ctl.envelope
        # the stuck checks must wait out the longest dead time the envelope allows for, not the model's
        fuel_dead = max(cfg.fuel_dead_ticks, math.ceil((fm.delay_s + env.fuel_delay_margin_s) / period_s) + 1)
        air_dead = max(cfg.air_dead_ticks, math.ceil((am.delay_s + env.air_delay_margin_s) / period_s) + 1)
        margin_ticks = {
            "fuel": math.ceil(env.fuel_delay_margin_s / period_s),
            "air": math.ceil(env.air_delay_margin_s / period_s),
        }
        self.cfg = cfg
        self.fuel = ChannelQuality(
            "fuel_flow",
            "L/min",
            *cfg.fuel_range_lpm,
            cfg.fuel_max_rate_lpm_s,
            cfg.stuck_ticks,
            cfg.stuck_min_cmd_change_v,
            dead_ticks=fuel_dead,
        )
        self.air = ChannelQuality(
            "air_flow",
            "kg/s",
            *cfg.air_range_kg_s,
            cfg.air_max_rate_kg_s_s,
            cfg.stuck_ticks,
            cfg.stuck_min_cmd_change_v,
            dead_ticks=air_dead,
            travel_gain=am.gain * env.air_gain_factors[0],  # the least travel any valve of the range gives
            travel_min=cfg.air_stuck_travel_kg_s,
        )
        self.monitors: dict[str, ResidualMonitor] = {}
        if cfg.residual_check:
            common = dict(
                dt=period_s,
                persist=cfg.residual_persist_ticks,
                window=cfg.noise_window_ticks,
                bias_tau_s=cfg.residual_bias_tau_s,
            )
            self.monitors["fuel"] = ResidualMonitor(
                "fuel_flow",
                "L/min",
                "lag",
                fm.gain,
                fm.time_constants_s,
                fm.delay_s,
                residual_max=cfg.fuel_residual_max_lpm,
                noise_max=cfg.fuel_noise_max_lpm,
                **common,  # type: ignore[arg-type]
            )
            common["bias_tau_s"] = cfg.air_observer_tau_s
            self.monitors["air"] = ResidualMonitor(
                "air_flow",
                "kg/s",
                "integrating",
                am.gain,
                am.time_constants_s,
                am.delay_s,
                residual_max=cfg.air_residual_max_kg_s,
                noise_max=cfg.air_noise_max_kg_s,
                **common,  # type: ignore[arg-type]
            )
        self._margin_ticks = margin_ticks
        self._last_cycle: float | None = None
        self.cycle_unchanged = 0

    def restart_models(self) -> None:
        """Restart the residual models (operator reset): re-learnt from the next readings."""
        for m in self.monitors.values():
            m.restart()

    def assess(
        self,
        inputs: dict[str, float],
        last_cmd: tuple[float, float] | None,
        period_s: float,
        safe: bool = False,
        controlling: bool | None = None,
    ) -> dict[str, str | None]:
        """Reasons per channel (None = GOOD) plus ``stale`` for the PLC data as a whole."""
        cycle = inputs.get("plc_cycle")
        if self._last_cycle is not None and cycle == self._last_cycle:
            self.cycle_unchanged += 1
        else:
            self.cycle_unchanged = 0
        self._last_cycle = cycle
        stale = (
            f"plc_cycle frozen at {cycle:g} for {self.cycle_unchanged} ticks: stale data"
            if cycle is not None and self.cycle_unchanged >= self.cfg.stale_ticks
            else None
        )
        fuel_cmd, air_cmd = last_cmd if last_cmd is not None else (None, None)
        fuel = self.fuel.check(inputs.get("fuel_flow", math.nan), fuel_cmd, period_s)
        m_air = self.monitors.get("air")
        air_valve = air_cmd
        air_bias = 0.0
        if air_cmd is not None and m_air is not None and m_air.started:
            # the valve moves with the command *plus* the input disturbance the observer has learnt: a
            # steady -0.1 V that balances a +0.1 V disturbance holds the valve still (Fig. 7, measured:
            # flagged as stuck with the bare command)
            air_bias = m_air.b_u
            air_valve = air_cmd + air_bias
        air = self.air.check(inputs.get("air_flow", math.nan), air_valve, period_s, air_bias)
        fresh = self.cycle_unchanged == 0  # a new PLC sample: the models advance one period
        status = int(inputs.get("plc_status", 0) or 0)
        if status & (STATUS_WATCHDOG_TRIPPED | STATUS_LOCAL_MANUAL):
            # the PLC drives the outputs itself (forced safe / local): the commands we hold are not what
            # the plant gets, and a trip means ticks were missed; start the models afresh afterwards
            for m in self.monitors.values():
                m.restart()
        elif fresh and last_cmd is not None and self.monitors:
            fuel_cmd, air_cmd = last_cmd
            # always advanced (the model follows the applied commands); adapted only on a GOOD reading
            # the level error is learnt only while the loop controls (not in hold or safe, where the
            # commands come to rest because of a fault, whose reading must not become the model's level)
            settle = (not safe) if controlling is None else controlling
            r_fuel = self.monitors["fuel"].update(
                inputs.get("fuel_flow", math.nan), fuel_cmd, fuel is None, settle=settle
            )
            r_air = self.monitors["air"].update(
                inputs.get("air_flow", math.nan), air_cmd, air is None, settle=settle
            )
            # a frozen reading that disagrees with the model of its commands: stuck, without waiting for
            # the residual's persistence (bit-identical for 3 samples and one residual beyond the limit)
            for ch, q in (("fuel", self.fuel), ("air", self.air)):
                m = self.monitors[ch]
                if (
                    (r_fuel if ch == "fuel" else r_air) is None
                    and (fuel if ch == "fuel" else air) is None
                    and m.age > m.warmup_ticks
                    and abs(m.e) > m.residual_max
                    # a reading still at rest one dead-time margin longer than the model expects is a
                    # late plant, not a frozen transmitter (measured: a 4 s fuel dead time against the
                    # model's 3 s went to hold at every start from rest)
                    and q.identical_run() >= 3 + self._margin_ticks[ch]
                    and m.over >= 1 + self._margin_ticks[ch]
                    # ... while the model of its commands moved: a steady flow read bit-identically
                    # (quantised) is no evidence of a frozen transmitter, and on a rig whose gain differs
                    # from the model's the residual sits beyond its limit after a move (model error, soft)
                    # (measured: a 0.75 x pump, 5.218 L/min read three times at still commands, the residual
                    # -0.30 L/min from the ramp before: a false hold; campaign draw seed 7, draw 177)
                    and m.model_moved(q.identical_run()) > DRIFT_STEP_FRACTION * m.residual_max
                ):
                    q.stuck_at = q.history[-1][0]
                    msg = (
                        f"{q.name} reading stuck at {q.stuck_at:g} {q.unit} while the model of its commands "
                        f"departs by {m.e:+.3g} {q.unit}"
                    )
                    if ch == "fuel":
                        r_fuel = msg
                    else:
                        r_air = msg
            r_fuel = self._relearn_fuel(r_fuel, fuel, inputs, fuel_cmd, safe)
            fuel = fuel or r_fuel
            air = air or r_air
        if stale:
            fuel = fuel or stale
            air = air or stale
        return {"fuel": fuel, "air": air, "stale": stale}

    def _relearn_fuel(
        self, r_fuel: str | None, other: str | None, inputs: dict[str, float], u: float, safe: bool
    ) -> str | None:
        """Automatic way out of a fuel residual alarm that outlived its fault: in the safe state with the
        pump commanded to 0 V the true flow is 0 after the dead time, so the reading itself tells whether
        the flowmeter is sound. After ``RELEARN_TICKS`` alarmed ticks in safe, at 0 V, with an otherwise
        GOOD reading within the residual limit of 0, the model restarts (re-learnt). A reading away from 0
        with the pump stopped keeps the alarm (an offset, proven). The air channel has no such zero
        reference (0 V holds the valve wherever it is), so its model restarts only on an operator reset,
        a reconnect or a PLC trip (fail-safe: the loop stays in safe)."""
        m = self.monitors["fuel"]
        m.alarm_ticks = m.alarm_ticks + 1 if r_fuel is not None else 0
        if r_fuel is None or other is not None or not safe or u > 0.0:
            return r_fuel
        y = inputs.get("fuel_flow", math.nan)
        if m.alarm_ticks >= RELEARN_TICKS and abs(y) <= m.residual_max:
            m.restart()
            return None
        return r_fuel

    def advisories(self) -> dict[str, str]:
        """Soft evidence (model error, not a sensor fault): advisory alarms, never a BAD input.
        ``model_residual_<ch>`` while the residual is beyond its limit with moving commands;
        ``model_mismatch_<ch>`` once that has persisted (MISMATCH_TICKS), with the hint to identify."""
        out: dict[str, str] = {}
        for ch, m in self.monitors.items():
            if m.advisory is None:
                continue
            out[f"model_residual_{ch}"] = m.advisory
            if m.soft_ticks >= MISMATCH_TICKS:
                out[f"model_mismatch_{ch}"] = (
                    f"{m.name} keeps departing from its channel model while the commands move (residual "
                    f"{m.e:+.3g} {m.unit}): the rig's gain or dead time differs from the model; run "
                    "`shsts-rt identify` and apply its model"
                )
        return out

    def air_balance_v(self) -> float | None:
        """The air command that holds the integrating valve still under the input disturbance the air
        observer has learnt (-b_u: the valve moves with u + b_u), or None without a started air model
        (``residual_check`` off, or not yet learnt). Frozen while the air reading is BAD (the bias is);
        the hold's air command (daemon/lastline.py)."""
        m = self.monitors.get("air")
        if m is None or not m.started or m.kind != "integrating":
            return None
        return -m.b_u

    def residuals(self) -> dict[str, float]:
        """The monitors' present residuals and input biases (for the tick record)."""
        out: dict[str, float] = {}
        for ch, m in self.monitors.items():
            out[f"resid_{ch}"] = m.e
            out[f"resid_{ch}_bias_v"] = m.b_u
        return out

    def reset_reference(self) -> None:
        self.fuel.reset_reference()
        self.air.reset_reference()
        for m in self.monitors.values():
            m.restart()
        self._last_cycle = None
        self.cycle_unchanged = 0


class ResidualMonitor:
    """Model residual, drift and noise check of one flowmeter (gap 3 of docs/reliability.md).

    The reading y(k) is compared with the output of a nominal model of its channel driven by the commands
    that were really applied (what the PLC holds, so holds, the safe state and manual voltages count):

        x(k+1) = Ad x(k) + Bd (u(k) + b_u),   y_m(k) = C x(k),   e(k) = y(k) - y_m(k - d)

    with (Ad, Bd, C) the ZOH model of ``control/predictor.py`` (:func:`discrete_model`, reused so the
    daemon and the controller share one model code), d = round(delay / T) and b_u a slowly adapted input
    bias (V) that absorbs genuine slow changes: a +-0.1 V input disturbance, a gain or a1 variation, the
    valve nonlinearity of the air channel.

    * lag channel (fuel): b_u += (T / tau_b) e / gain  (first-order, time constant ``residual_bias_tau_s``);
    * integrating channel (air): a constant input disturbance turns e into a ramp, so the observer is
      second order (PI): the output state is corrected by gamma_l e and b_u by gamma_b e, with
      gamma_l = 2 (1 - p) and gain T gamma_b = (1 - p)^2, p = exp(-T / tau_o) (critically damped
      double pole at p; tau_o = ``air_observer_tau_s`` = 5 s: a +0.1 V input disturbance makes the
      residual ramp at k' T 0.1 = 0.026 kg/s per tick, which a 20 s observer let reach the 0.1 kg/s
      limit in 4 ticks (Fig. 7 failed, measured); with 5 s its peak is about k' T 0.1 tau_o / e =
      0.05 kg/s);

    Alarms (each a BAD reason, so the loop holds and then drives the safe state):

    * **residual**: |e - 0| above ``*_residual_max`` for ``residual_persist_ticks`` ticks in a row
      (an offset, or a drift once it has grown past the threshold);
    * **noise**: RMS of the residual's first differences over ``noise_window_ticks`` above
      ``*_noise_max`` (the model explains commanded moves, so what is left is the instrument's noise,
      sigma 0.003 L/min / 0.8 g/s on the rig, far below the limits); on the integrating channel the
      second differences / sqrt(3): for white noise the same figure (both sqrt(2) sigma), so the limit
      means what it meant, but a ramp of the residual has none. Decision, measured: on the first
      differences an input disturbance on the air channel (the residual ramps at k' T du per tick until
      the observer learns it) read as a noisy transmitter: a -0.15 V air upset on a 1.28 x valve put the
      loop in hold, the hold's air command lost the upset's compensation and the safe state followed
      (campaign draw seed 31, d0003; -0.1 V on a 1.3 x valve ramps 0.034 kg/s per tick against the 0.03
      limit). The lag channel keeps the first differences: a model error there is a step or a pulse of
      the residual, never a ramp, and a +-0.5 L/min fuel offset is caught by this check a tick before
      the residual's persistence (tests/test_faults_residual.py).

    Decisions: the bias is frozen while the channel is BAD (a fault must not be learned); for the first
    d + 3 ticks after a (re)start nothing is alarmed and the model is pulled onto the reading (the plant's
    response to commands from before the start is unknown); a tick without a fresh PLC sample (plc_cycle
    unchanged) does not advance the model.
    """

    def __init__(
        self,
        name: str,
        unit: str,
        kind: str,
        gain: float,
        taus: tuple[float, ...],
        delay_s: float,
        dt: float,
        residual_max: float,
        noise_max: float,
        persist: int,
        window: int,
        bias_tau_s: float,
    ) -> None:
        from ..control.config import ModelConfig
        from ..control.predictor import discrete_model

        self.name, self.unit, self.kind, self.gain, self.dt = name, unit, kind, gain, dt
        model = ModelConfig(kind=kind, gain=gain, time_constants_s=taus, delay_s=delay_s)  # type: ignore[arg-type]
        self.Ad, self.Bd, self.C = discrete_model(model, dt)
        self.d = int(round(delay_s / dt))
        self.residual_max, self.noise_max = residual_max, noise_max
        self.persist, self.window = persist, window
        if kind == "integrating":
            p = math.exp(-dt / bias_tau_s)
            self.gamma_l = 2.0 * (1.0 - p)
            self.gamma_b = (1.0 - p) ** 2 / (gain * dt)
        else:
            self.gamma_l = 0.0
            self.gamma_b = dt / bias_tau_s / gain
        self.warmup_ticks = self.d + 3
        self.started = False
        self.x = np.zeros(len(self.Bd))
        # the model output, newest last: ym[-1 - d] is the one this tick's reading is compared with, and the
        # older entries are the compared ones of the last d + persist + 3 ticks (model_moved)
        self.ym: deque[float] = deque(maxlen=2 * self.d + persist + 3)
        self.b_u = 0.0
        self.e = 0.0
        self.age = 0
        self.over = 0
        self.steps: deque[float] = deque(maxlen=window + 1)  # the residual's first differences
        self.alarm: str | None = None
        self.prev_ok = False
        self.noisy = False
        self.noise_rms = 0.0
        self.e_prev = 0.0
        self.growing = 0
        self.alarm_ticks = 0
        self.cmds: deque[float] = deque(maxlen=self.d + persist + 3)
        self.was_still = False
        self.excursion = False  # the residual is beyond its limit since ...
        self.excursion_hard = False  # ... a start no model error of the moves explained
        self.u_ref = 0.0  # the command when the model's level was last right (start, or commands at rest)
        self.travel = 0.0  # integrating: valve travel k'-free (V s) since then
        self.soft_ticks = 0
        self.advisory: str | None = None

    def _noise(self) -> str | None:
        """Variance check with hysteresis: raised when the RMS of the residual's first differences (on
        the integrating channel its second differences / sqrt(3)) over the window exceeds the limit; once
        raised, released when the last two of either the first or the second differences are within the
        limit (a ramp has small second differences, a reading back at its level after a jump small first
        ones; white noise neither); the window is then cleared, so a noisy transmitter is alarmed again
        after a full window."""
        steps = list(self.steps)
        if self.kind == "integrating":  # the checked differences: second / sqrt(3), or first
            checked = [(b - a) / math.sqrt(3.0) for a, b in zip(steps, steps[1:], strict=False)]
        else:
            checked = steps[-self.window :]
        if self.noisy:
            lim = self.noise_max
            if any(len(x) == 2 and all(abs(s) <= lim for s in x) for x in (steps[-2:], checked[-2:])):
                self.noisy = False
                self.steps.clear()
                return None
        elif len(checked) == self.window:
            rms = math.sqrt(sum(s * s for s in checked) / self.window)
            self.noisy = rms > self.noise_max
            self.noise_rms = rms
        if self.noisy:
            return (
                f"{self.name} reading noise {self.noise_rms:.3g} {self.unit} RMS over {self.window} ticks "
                f"(limit {self.noise_max:g}): noisy transmitter"
            )
        return None

    def restart(self) -> None:
        self.started = False

    def _start(self, y: float, u: float) -> None:
        n = len(self.x)
        if self.kind == "integrating":  # at rest: u balances an unknown disturbance (b_u = -u)
            self.x = np.zeros(n)
            self.x[n - 1] = y
            self.b_u = -u
        else:  # settled: the states sit at u + b_u, and b_u absorbs the offset y - gain u
            self.b_u = y / self.gain - u
            self.x = np.full(n, u + self.b_u)
        ym = float(self.C @ self.x)
        self.ym.clear()
        self.ym.extend([ym] * (self.d + 1))
        self.e = 0.0
        self.age = 0
        self.over = 0
        self.steps.clear()
        self.noisy = False
        self.prev_ok = True
        self.e_prev = 0.0
        self.growing = 0
        self.alarm = None
        self.cmds.clear()
        self.was_still = False
        self.excursion = self.excursion_hard = False
        self.u_ref, self.travel = u, 0.0
        self.soft_ticks = 0
        self.advisory = None
        self.started = True

    def _shift(self, de: float) -> None:
        """Move the model output (state and delay line) by de."""
        n = len(self.x)
        if self.kind == "integrating":
            self.x[n - 1] += de
        else:
            self.x += de / self.gain
            self.b_u += de / self.gain
        for i in range(len(self.ym)):
            self.ym[i] += de

    def update(self, y: float, u: float, adapt: bool, settle: bool = True) -> str | None:
        """One fresh sample y (with u the command applied over the period that produced it); the reason
        for an alarm, or None. ``adapt`` False (the channel is BAD for another reason): bias frozen."""
        if not math.isfinite(u):
            return None
        if not self.started:
            if math.isfinite(y):
                self._start(y, u)
            return None
        # the model follows the applied command whatever the reading is
        self.x = self.Ad @ self.x + self.Bd * (u + self.b_u)
        self.ym.append(float(self.C @ self.x))
        self.cmds.append(u)
        self.travel += abs(u + self.b_u) * self.dt
        if not math.isfinite(y):  # the finite check reports it; no residual from this sample
            self.prev_ok = False
            return None
        e = y - self.ym[-1 - self.d]
        self.age += 1
        if self.age <= self.warmup_ticks:  # the response to commands from before the start is unknown
            if adapt:  # pulled only onto otherwise GOOD samples (a spike must not set the level)
                self._shift(e)
            self.e = 0.0
            self.prev_ok = True
            return None
        # residual steps for the noise check only between consecutive otherwise-GOOD samples: a spike
        # or an out-of-range sample is the rate / range check's business, not noise
        if adapt and self.prev_ok:
            self.steps.append(e - self.e)
        self.prev_ok = adapt
        still = self.commands_still()
        if adapt and settle and still and not self.was_still and abs(e) <= self.explainable():
            # the commands have just come to rest: a residual left that the moves since the level was
            # last right can explain is the model's level error (a gain or lag error settles into a
            # constant; on the integrating channel the integral of the gain error over the move), learnt
            # at once; from here on, any move of the residual with still commands is the sensor's (hard
            # evidence), and so is a residual no model error of the moves explains
            self._shift(e)
            e = 0.0
            self.u_ref, self.travel = u, 0.0
        self.was_still = still
        self.e = e
        over = abs(e) > self.residual_max
        if adapt:  # a sample BAD for another reason (range, rate) neither counts nor resets persistence
            self.over = self.over + 1 if over else 0
        alarm: str | None = None
        gross = adapt and abs(e) > GROSS_FACTOR * self.residual_max
        if adapt:
            grow = (
                abs(e) > abs(self.e_prev) + DRIFT_STEP_FRACTION * self.residual_max and e * self.e_prev >= 0
            )
            self.growing = self.growing + 1 if grow else 0
        self.e_prev = e
        drifting = self.kind == "lag" and self.growing >= DRIFT_TICKS and abs(e) > 0.5 * self.residual_max
        if self.over >= self.persist or gross:
            alarm = (
                f"{self.name} reading departs from the model of its commands by {e:+.3g} {self.unit} "
                f"for {self.over} ticks (limit {self.residual_max:g}): offset or drift"
            )
        elif drifting:
            alarm = (
                f"{self.name} reading drifts from the model of its commands: residual {e:+.3g} {self.unit}, "
                f"growing for {self.growing} ticks"
            )
        else:
            alarm = self._noise()
        # an excursion is judged when it starts: the loop's own reaction to a sensor fault moves the
        # commands afterwards and must not make the fault look like model error (measured: a -0.5 L/min
        # offset passed as soft once the guard had cut the fuel)
        if (over or alarm is not None) and not self.excursion:
            self.excursion = True
            self.excursion_hard = still or abs(e) > self.explainable()
        elif not over and alarm is None:
            self.excursion = False
        soft = alarm is not None and not (self.excursion and self.excursion_hard) and not still
        soft = soft and abs(e) <= self.explainable()

        if adapt and (alarm is None or soft) and (not over or (soft and self.kind == "lag")):
            # a residual beyond the limit is never learned while it is sensor evidence; on the lag channel
            # model error (soft) is learned, so a rig that differs from its model settles into it instead
            # of alarming for ever (not on the integrating channel: a bias learnt from a large residual
            # there ramps the model away for good, measured: +45 kg/s after a fuel fault's safe state)
            if self.kind == "integrating":
                self._shift(self.gamma_l * e)
                self.e = e - self.gamma_l * e
            self.b_u += self.gamma_b * e
        self.alarm = alarm
        if soft:
            # Soft evidence (decision, issue 11): the commands moved while the residual grew, so a gain or
            # dead-time error of the model explains it as well as a sensor fault does. Advisory only: it
            # never cuts fuel by itself. The same residual with still commands (the model's gain and dead
            # time cannot matter then: any plant of the range gives a constant residual) stays hard.
            self.soft_ticks += 1
            self.advisory = alarm
            return None
        self.soft_ticks = max(0, self.soft_ticks - 1) if alarm is None else self.soft_ticks
        if alarm is None and self.soft_ticks == 0:
            self.advisory = None
        return alarm

    def explainable(self) -> float:
        """The largest residual a model error could make of the recent command moves: the plants the
        envelope allows for differ in gain by up to MODEL_UNCERTAINTY of the model's, and a dead-time
        error shifts a move by a tick. Lag: gain x sum |du|; integrating: gain x sum |u| x T (the valve
        travel). Beyond it the residual is the sensor's, however the commands moved (measured: a fuel
        reading drifting 3 L/min per tick while the guard cut the command was taken for model error)."""
        c = list(self.cmds)
        if not c:
            return 0.0
        if self.kind == "lag":
            # a gain error leaves (g_true - g) x (the move since the model's level was last right)
            activity = max(abs(x - self.u_ref) for x in c) + sum(
                abs(b - a) for a, b in zip(c, c[1:], strict=False)
            )
        else:
            # the valve travel since the level was last right (gain error), plus the flow's move over the
            # dead-time margin's tick (dead-time error)
            return self.gain * (
                MODEL_UNCERTAINTY * self.travel + max(abs(x + self.b_u) for x in c[-2:]) * self.dt
            )
        return MODEL_UNCERTAINTY * self.gain * activity

    def model_moved(self, n: int) -> float:
        """How far the model output the readings were compared with moved over the last n samples."""
        seen = list(self.ym)[: len(self.ym) - self.d][-max(1, n) :]
        return max(seen) - min(seen) if seen else 0.0

    def commands_still(self) -> bool:
        """The applied commands did not move over the dead time, the lags and the persistence window."""
        if len(self.cmds) < self.cmds.maxlen:  # type: ignore[operator]
            return False
        return max(self.cmds) - min(self.cmds) <= STILL_CMD_V
