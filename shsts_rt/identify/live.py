"""``identify --live``: a commissioning test through the running daemon's operator socket.

Sequence (one channel is tested):

1. Preflight: the daemon is ``normal`` with no alarm, both channels in auto, the reading GOOD and the
   measured AFR at least 3 % leaner than afr_min; the loop is observed for 10 ticks in auto (their mean
   commands hold the flows still, their mean reading is the level the air test holds); the
   running model, the envelope's afr_min, the command ranges and the manual-step limit are read (``model``
   request). ``--amplitude`` must fit in half the manual-step limit (a full swing is one change).
2. The channel goes to manual at its present command u0 (no jump) for a short baseline. During an air
   test the fuel is held in manual at its present command too (a decision): left in auto, the
   coordinator makes the fuel follow the air doublets up, and when the air comes back the fuel lags, so
   the rich-command guard acted in every trial (``env.fuel_cmd`` 90-110 ticks into the test on the
   emulator), which aborts the test; held, the fuel flow stays put (a lag channel: a constant command is
   a constant flow) and the air, never below its start level, only makes the mixture leaner. During a
   fuel test the air stays in auto: an integrating valve held at a fixed voltage drifts with any
   mismatch between that voltage and the one that holds it still (measured: -5 % in 115 s, which
   tripped the envelope), while in auto it holds its setpoint.
3. Test signal around u0:
   * fuel: a maximum-length PRBS (``scipy.signal.max_len_seq``) with a clock of 6 ticks between
     u0 - A and u0 + A_up. A_up is recomputed every tick so that the fuel flow never exceeds what the
     *measured* air burns at afr_min (with a 3 % margin): the flow per volt is taken from the baseline
     (reading / command: the pump gives no flow at 0 V) and from the running model, whichever is larger
     (the higher gain is the rich side). With the mixture already at afr_min the signal only goes down.
   * air: doublets u0 + A for m ticks then u0 - A for m ticks (m = 1..4), gaps between them: the valve
     integrates, so every doublet returns the flow to where it started, and the positive half comes
     first (more air: leaner, never richer). The present command u0 is not exactly the one that holds
     the valve still (the auto command jitters with the noise): held open loop, a 0.002 V error drifted
     the air down 5 % in 110 s on the emulator (AFR to 13.97). So the test holds the level with a slow
     PI correction -Kp (e + 0.15 sum e), e = y - y_start, Kp = 0.05 / (k' T) V per kg/s (a 20 s level
     loop on the model's k'; P alone left a 1 % offset and one AFR abort, measured), updated only in
     the gaps between doublets once the last doublet has passed through the dead time (6-7 tick gaps,
     the correction held during a doublet): corrected during a doublet, it answered the doublet's own
     excursion and pushed the flow 2 % below its start (measured);
     the record stays a valid open-loop-like record (the fit uses the command actually written).
4. Every tick the daemon's last tick record is checked; the test aborts at once (and hands back) on a
   state other than ``normal``, any alarm (but the advisory model-error ones, see _hard_alarms), an
   AFR-guard action (``limited``: see GUARD_FLAGS), a
   measured AFR below afr_min, a setpoint or mode change by someone else,
   a command other than the one asked for, or a missed tick.
5. Hand-back: ``set mode auto`` for the tested channel, then the held fuel (bumpless: the controller
   tracked the manual voltages), always, also on an abort or an exception.

Waiting for the next tick is injected (``wait_tick``): the CLI polls ``last-tick`` on the wall clock, the
tests step the lockstep daemon (never a wall-clock sleep).
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import math
from collections.abc import Awaitable, Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
from scipy import signal

from ..units import kg_s_to_lpm, lpm_to_kg_s
from .fit import Record

Progress = Callable[[int, int, dict[str, Any]], None]
READING = {"fuel": "fuel_lpm", "air": "air_kg_s"}
COMMAND = {"fuel": "fuel_cmd_v", "air": "air_cmd_v"}
# Default amplitudes. Fuel: down by a flow step of 0.2 L/min (4 % of the 5.23 L/min operating point), at
# most 0.2 V, with the larger of the model's and the measured (reading/command) flow per volt; up by what
# the AFR allows (about 0.1 L/min at the 14.7 target). Two limits meet here. (1) The dominant lag: at 1 s
# sampling a 0.25 s lag (a1 0.7x) moves the first sample after a step by 2 % of the step, so +-15 % on
# it at 2x noise needs steps of about 0.3 L/min and 25+ of them (0.12 L/min steps gave 27 % errors,
# measured). (2) The daemon's reading-noise check (RMS of the residual's steps over 6 ticks <=
# quality.fuel_noise_max_lpm, 0.2 L/min): on a plant whose dead time differs from the model's, every
# step of the test becomes a residual pulse of its own size (a 1.3x pump with a 4 s delay went to hold
# with 0.2 V steps on a 3-tick PRBS clock, measured). With a 6-tick clock a 6-tick window holds at most
# one step's pulse (RMS 0.58 x step = 0.17 L/min for a 0.3 L/min step). Hence the 6-tick clock and the
# 300 s default for the fuel (50 chips). Air 0.08 V (0.021 kg/s per tick on the valve integrator).
DEFAULT_AMPLITUDE_V = {"fuel": 0.2, "air": 0.08}
DEFAULT_DURATION_S = {"fuel": 300.0, "air": 180.0}
FUEL_STEP_LPM = 0.2
PRBS_CLOCK = 6
BASELINE_TICKS = 6
OBSERVE_TICKS = 10  # ticks in auto before the test: mean commands and level
SETTLE_TICKS = {"fuel": 8, "air": 5}
AFR_MARGIN = 0.03  # the fuel's upper excursion stays this fraction below the air / afr_min limit
# The guards (a limit on a command because the mixture is, or is about to be, rich): the loop's measured-
# AFR guard, the hold's fuel cap and the controller's rich-command guard. Any of them aborts the test.
# The envelope's selects on the *references* (env.fuel_rich, env.air_rich, ...) do not: they are computed
# with the running model's estimate of the actual fuel, which on the mismatched plant being identified is
# off by the very error the test is for (a 4 s pump behind a 3 s model puts a transient of the test's step
# size into it), they only ever make the mixture leaner (air up, fuel reference down) and they do not
# touch a channel in manual. They are counted (identify.json: live.envelope_ticks). The test's own fuel
# cap (measured air / afr_min) and the measured-AFR check keep the mixture lean.
GUARD_FLAGS = frozenset({"rich_guard_fuel", "rich_guard_air", "hold_fuel_rich", "env.fuel_cmd"})
ADVISORY_ALARMS = ("model_residual", "model_mismatch")  # do not abort (see _hard_alarms)
START_AFR_MARGIN = 0.03  # the test starts only with the measured AFR at least this much leaner than afr_min
LEVEL_HOLD_RATE = 0.05  # 1/s: the air test's level correction (a 20 s loop on the integrating valve)
LEVEL_HOLD_I = 0.15  # ... with an integral part (per quiet tick): the bias left by P alone was 1 % of air
LEVEL_QUIET_TICKS = 4  # ... updated only this many ticks after the last doublet (dead time + lag)


class LiveError(ValueError):
    """The live test cannot start (bad request, daemon not ready); one sentence."""


@dataclass
class LiveResult:
    channel: str
    record: Record
    aborted: str | None
    ticks: int
    u0: float
    handed_back: bool
    hand_back_message: str = ""
    envelope_ticks: int = 0
    log: list[str] = field(default_factory=list)


class SocketSession:
    """One persistent connection to the operator socket (one JSON object per line each way)."""

    def __init__(self, path: str | Path, timeout_s: float = 5.0) -> None:
        self.path = Path(path)
        self.timeout_s = timeout_s
        self._rw: tuple[asyncio.StreamReader, asyncio.StreamWriter] | None = None

    async def __aenter__(self) -> SocketSession:
        return self

    async def __aexit__(self, *exc: object) -> None:
        await self.close()

    async def request(self, req: dict[str, Any]) -> dict[str, Any]:
        for attempt in (0, 1):  # the server closes a connection idle for 10 s: reconnect once
            if self._rw is None:
                self._rw = await asyncio.wait_for(
                    asyncio.open_unix_connection(str(self.path)), self.timeout_s
                )
            reader, writer = self._rw
            try:
                writer.write((json.dumps(req) + "\n").encode())
                await writer.drain()
                line = await asyncio.wait_for(reader.readline(), self.timeout_s)
                if not line:
                    raise ConnectionResetError("the daemon closed the connection")
                reply = json.loads(line)
                return reply if isinstance(reply, dict) else {"ok": False, "message": "bad reply"}
            except (ConnectionError, BrokenPipeError):
                await self.close()
                if attempt:
                    raise
        raise ConnectionError("unreachable")  # pragma: no cover

    async def close(self) -> None:
        if self._rw is not None:
            _, writer = self._rw
            self._rw = None
            writer.close()
            with contextlib.suppress(ConnectionError, OSError):
                await writer.wait_closed()


def poll_wait_tick(session: SocketSession, poll_s: float = 0.05) -> Callable[[], Awaitable[None]]:
    """The CLI's tick wait: poll ``last-tick`` (wall clock: production only) until its k moves."""
    state: dict[str, Any] = {"k": None}

    async def wait() -> None:
        if state["k"] is None:
            r = await session.request({"cmd": "last-tick"})
            state["k"] = (r.get("tick") or {}).get("k")
        while True:
            await asyncio.sleep(poll_s)
            r = await session.request({"cmd": "last-tick"})
            k = (r.get("tick") or {}).get("k")
            if k is not None and k != state["k"]:
                state["k"] = k
                return

    return wait


def _hard_alarms(names: list[str]) -> list[str]:
    """Every alarm but the advisory model-error ones (``model_residual_*``, ``model_mismatch_*``: soft
    evidence that the model is off, whose hint is to run identify; they never cut fuel). Aborting the
    test that fixes the model because the model is off would make it impossible (measured: 1 of 40
    drawn plants raised model_residual_fuel during its fuel test)."""
    return sorted({a for a in (x.strip() for x in names) if a and not a.startswith(ADVISORY_ALARMS)})


# ---------------------------------------------------------------------------------------------- signal
def fuel_pattern(n: int, clock: int = PRBS_CLOCK) -> np.ndarray:
    """+1 / -1 PRBS (maximum-length sequence, 6 bits: 63 chips) held ``clock`` ticks, length n."""
    seq = signal.max_len_seq(6)[0].astype(float) * 2.0 - 1.0
    chips = np.repeat(seq, clock)
    reps = int(math.ceil(n / len(chips)))
    return np.tile(chips, reps)[:n]


def air_pattern(n: int) -> np.ndarray:
    """Doublets +1 (m ticks) then -1 (m ticks), m cycling 1..4, with gaps of 6-7 ticks; length n."""
    out = np.zeros(n)
    widths = (2, 1, 3, 2, 4, 1, 3, 2)
    gaps = (6, 7, 6)
    k, i = 0, 0
    while True:
        m = widths[i % len(widths)]
        if k + 2 * m > n:
            break
        out[k : k + m] = 1.0
        out[k + m : k + 2 * m] = -1.0
        k += 2 * m + gaps[i % len(gaps)]
        i += 1
    return out


# ------------------------------------------------------------------------------------------------ test
class LiveTest:
    def __init__(
        self,
        session: Any,
        channel: str,
        wait_tick: Callable[[], Awaitable[None]],
        *,
        amplitude_v: float | None = None,
        duration_s: float | None = None,
        progress: Progress | None = None,
    ) -> None:
        if channel not in ("fuel", "air"):
            raise LiveError(f"--channel must be fuel or air, got {channel!r}")
        self.session = session
        self.channel = channel
        self.wait_tick = wait_tick
        self.amplitude_given = amplitude_v is not None
        self.amplitude_v = DEFAULT_AMPLITUDE_V[channel] if amplitude_v is None else float(amplitude_v)
        self.duration_s = DEFAULT_DURATION_S[channel] if duration_s is None else float(duration_s)
        self.progress = progress
        self.model: dict[str, Any] = {}
        self.envelope_ticks = 0

    async def _req(self, req: dict[str, Any]) -> dict[str, Any]:
        return await self.session.request(req)

    async def _tick(self) -> dict[str, Any]:
        r = await self._req({"cmd": "last-tick"})
        if not r.get("ok"):
            raise LiveError(f"the daemon gives no tick record: {r.get('message')}")
        return dict(r["tick"])

    async def preflight(self) -> dict[str, Any]:
        ch = self.channel
        r = await self._req({"cmd": "model"})
        if not r.get("ok"):
            raise LiveError(f"the daemon does not answer the model request: {r.get('message')}")
        self.model = r["model"]
        step = float(self.model["max_manual_step_v"])
        if not (math.isfinite(self.amplitude_v) and 0 < self.amplitude_v <= step / 2):
            raise LiveError(
                f"--amplitude {self.amplitude_v:g} V must be above 0 and at most half the daemon's manual "
                f"step limit ({step / 2:g} V)"
            )
        period = float(self.model["period_s"])
        ticks = int(round(self.duration_s / period))
        if not 60 <= ticks <= 3600:
            raise LiveError(f"--duration {self.duration_s:g} s must be 60 .. 3600 ticks of {period:g} s")
        tick = await self._tick()
        st = (await self._req({"cmd": "status"})).get("status") or {}  # the present state and modes
        if st.get("state") != "normal" or tick.get("state") != "normal":
            raise LiveError(f"the daemon is in state {st.get('state')!r}, not normal: no test now")
        hard = _hard_alarms(list(st.get("alarms") or {}) + str(tick.get("alarms") or "").split(","))
        if hard:
            raise LiveError(f"the daemon has active alarms ({', '.join(hard)}): clear them first")
        for c in ("fuel", "air"):
            mode = (st.get("modes") or {}).get(c)
            if mode != "auto" or tick.get(f"mode_{c}") != "auto":
                raise LiveError(f"the {c} channel is in {mode} mode: put it in auto first")
        if tick.get(f"q_{ch}") != "GOOD" or tick.get(READING[ch]) is None:
            raise LiveError(f"the {ch} reading is not GOOD: no test now")
        afr = self._afr(tick)
        afr_min = float(self.model["afr_min"])
        if afr is not None and afr < afr_min * (1.0 + START_AFR_MARGIN):
            raise LiveError(
                f"the measured mixture (AFR {afr:.2f}) is within {100 * START_AFR_MARGIN:g} % of afr_min "
                f"{afr_min:g} or richer: no test now (let the loop settle at its AFR target)"
            )
        return tick

    def _fuel_cap(self, tick: dict[str, Any], u0: float, y0: float) -> float:
        """Highest fuel command whose flow the measured air burns at afr_min (with the margin)."""
        air = tick.get("air_kg_s")
        if air is None or not math.isfinite(air):
            return u0
        afr_min, density = float(self.model["afr_min"]), float(self.model["density_kg_l"])
        f_allow = kg_s_to_lpm(air / afr_min, density) * (1.0 - AFR_MARGIN)  # L/min
        gains = [float(self.model["fuel"]["gain"])]
        if u0 > 1e-3 and y0 > 0:
            gains.append(y0 / u0)
        return f_allow / max(gains)

    def _abort_reason(
        self, tick: dict[str, Any], asked: dict[str, float], sp0: tuple[Any, ...], auto: bool = False
    ) -> str | None:
        if tick.get("state") != "normal":
            return f"the daemon left normal operation (state {tick.get('state')})"
        hard = _hard_alarms(str(tick.get("alarms") or "").split(","))
        if hard:
            return f"alarm: {', '.join(hard)}"
        limited = [x for x in str(tick.get("limited") or "").split(",") if x]
        guard = [x for x in limited if x in GUARD_FLAGS]
        if guard:
            return f"the AFR guard acted ({', '.join(guard)})"
        self.envelope_ticks += any(x.startswith("env.") for x in limited)
        if auto and (tick.get("mode_fuel"), tick.get("mode_air")) != ("auto", "auto"):
            return "a channel was put in manual by someone else"
        for ch, v in asked.items():
            if tick.get(f"mode_{ch}") != "manual":
                return f"the {ch} channel was put back in {tick.get(f'mode_{ch}')} by someone else"
            u = tick.get(COMMAND[ch])
            if u is None or abs(float(u) - v) > 1e-4:
                return f"the daemon wrote {u} V on {ch}, not the test's {v:.4g} V"
            if tick.get(f"q_{ch}") != "GOOD":
                return f"the {ch} reading went BAD"
        if (tick.get("sp_fuel_lpm"), tick.get("sp_air_kg_s"), tick.get("sp_afr")) != sp0:
            return "the setpoints were changed during the test"
        afr, afr_min = self._afr(tick), float(self.model["afr_min"])
        if afr is not None and afr < afr_min:
            return f"the measured AFR {afr:.2f} fell below afr_min {afr_min:g}"
        return None

    def _afr(self, tick: dict[str, Any]) -> float | None:
        fuel, air = tick.get("fuel_lpm"), tick.get("air_kg_s")
        density = float(self.model["density_kg_l"])
        if fuel is None or air is None or not lpm_to_kg_s(fuel, density) > 1e-4:
            return None
        return float(air) / lpm_to_kg_s(float(fuel), density)

    async def run(self) -> LiveResult:
        ch = self.channel
        other = "air" if ch == "fuel" else "fuel"
        tick = await self.preflight()
        period = float(self.model["period_s"])
        n = int(round(self.duration_s / period))
        sp0 = (tick.get("sp_fuel_lpm"), tick.get("sp_air_kg_s"), tick.get("sp_afr"))
        # observe the loop in auto first: the mean commands are what holds the flows where they are (a
        # single tick's command jitters with the noise, and a held air valve integrates that error)
        pre: list[dict[str, Any]] = []
        for _ in range(OBSERVE_TICKS):
            await self.wait_tick()
            t = await self._tick()
            reason = self._abort_reason(t, {}, sp0, auto=True)
            if reason is None and pre and int(t["k"]) != int(pre[-1]["k"]) + 1:
                reason = "missed a tick while observing the loop"
            if reason is not None:
                raise LiveError(f"the loop is not steady enough for a test: {reason}")
            pre.append(t)
        tick = pre[-1]
        u0 = float(np.mean([float(t[COMMAND[ch]]) for t in pre]))
        u_other = float(np.mean([float(t[COMMAND[other]]) for t in pre]))
        y_ref = float(np.mean([float(t[READING[ch]]) for t in pre]))
        lo, hi = (float(v) for v in self.model[f"{ch}_cmd_range_v"])
        if ch == "fuel" and not self.amplitude_given:
            gain = max(float(self.model["fuel"]["gain"]), y_ref / u0 if u0 > 1e-3 else 0.0)
            self.amplitude_v = min(self.amplitude_v, FUEL_STEP_LPM / gain)
        a = self.amplitude_v
        n_sig = max(n - BASELINE_TICKS - SETTLE_TICKS[ch], 0)
        pattern = fuel_pattern(n_sig) if ch == "fuel" else air_pattern(n_sig)
        offsets = np.concatenate([np.zeros(BASELINE_TICKS), pattern, np.zeros(n - BASELINE_TICKS - n_sig)])
        ts: list[float] = [int(t["k"]) * period for t in pre]  # the observed ticks are part of the record
        us: list[float] = [float(t[COMMAND[ch]]) for t in pre]
        ys: list[float] = [float(t[READING[ch]]) for t in pre]
        log: list[str] = []
        aborted: str | None = None
        k_prev: int | None = int(pre[-1]["k"])
        manual: list[str] = []
        correction, last_pulse, level_sum = 0.0, -(10**6), 0.0
        asked = {other: u_other} if ch == "air" else {}  # the fuel is held during an air test
        try:
            if asked:
                r = await self._req(
                    {"cmd": "set", "what": "mode", "value": "manual", "unit": other, "voltage": u_other}
                )
                if r.get("ok"):
                    manual.append(other)
                else:
                    aborted = f"the daemon refused to hold the {other} channel: {r.get('message')}"
            for i in range(n if aborted is None else 0):
                # the voltage for this tick
                v = u0
                if offsets[i] < 0:
                    v = u0 - a
                elif offsets[i] > 0:
                    v = u0 + a
                    if ch == "fuel":  # never richer than the measured air allows at afr_min
                        cap = self._fuel_cap(tick, u0, y_ref)
                        v = u0 if cap <= u0 else min(v, cap)
                if ch == "air":
                    quiet = i - last_pulse > LEVEL_QUIET_TICKS and offsets[i] == 0
                    if quiet:  # between doublets, once the last one has passed the dead time
                        kp = LEVEL_HOLD_RATE / (float(self.model["air"]["gain"]) * period)
                        err = ys[-1] - y_ref
                        level_sum += err
                        correction = -kp * (err + LEVEL_HOLD_I * level_sum)
                    v += correction
                if offsets[i] != 0:
                    last_pulse = i
                v = min(max(v, lo), hi)
                if i == 0 or abs(v - us[-1]) > 1e-9:
                    r = await self._req(
                        {"cmd": "set", "what": "mode", "value": "manual", "unit": ch, "voltage": v}
                    )
                    if ch not in manual:
                        manual.insert(0, ch)
                    if not r.get("ok"):
                        aborted = f"the daemon refused the test voltage {v:.4g} V: {r.get('message')}"
                        break
                await self.wait_tick()
                tick = await self._tick()
                k = int(tick["k"])
                if k_prev is not None and k != k_prev + 1:
                    aborted = f"missed {k - k_prev - 1} tick(s): the record would have a gap"
                    break
                k_prev = k
                reason = self._abort_reason(tick, {ch: v, **asked}, sp0)
                if reason is not None:
                    aborted = reason
                    break
                y = tick.get(READING[ch])
                # the tick's record: the reading it read and the command it wrote (the fit's convention)
                ts.append(k * period)
                us.append(float(tick[COMMAND[ch]]))
                ys.append(float(y) if y is not None else math.nan)
                if self.progress is not None:
                    self.progress(i + 1, n, tick)
        finally:
            msgs = []
            handed = True
            for c in manual:  # the tested channel first, then the held one
                r = await self._req({"cmd": "set", "what": "mode", "value": "auto", "unit": c})
                handed = handed and bool(r.get("ok"))
                msgs.append(str(r.get("message", "")))
        if aborted:
            log.append(f"aborted: {aborted}")
        rec = Record(ch, np.array(ts), np.array(us), np.array(ys), period_s=period, source="live test")
        return LiveResult(ch, rec, aborted, len(ys), u0, handed, "; ".join(msgs), self.envelope_ticks, log)
