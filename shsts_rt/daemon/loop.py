"""The fixed-period control loop: one tick = read -> quality -> (fallback) -> controller.step -> limits ->
write -> historian -> sd_notify WATCHDOG. The same tick code runs in production and in HIL; only the
clock (:class:`~shsts_rt.clock.MonotonicClock` / :class:`~shsts_rt.clock.FakeClock`) and the port differ.

Timing: slot k starts at the absolute deadline ``t0 + k * T_wall`` on the injected clock (never an
accumulated sleep). A tick that ends after the next deadline skips the missed slots (no burst catch-up),
counts them in ``skipped`` and the event in ``overruns``. All PLC I/O of one tick is cut at
``loop.tick_budget * T_wall``; each request is bounded by ``plc.timeout_s`` in the port as well.
``dt`` passed to the controller is always the configured ``loop.period_s`` (``--wall-period`` changes only
the wall-clock pacing of lockstep runs).

Fallback: the pure state machine of :mod:`shsts_rt.daemon.fallback` (start / normal / hold / safe /
lockout). Each tick condenses what it saw into a ``Verdict`` (inputs GOOD, link up, PLC tripped or local,
write refused, a foreign writer, a fuel cut by the PLC); the ``Decision`` says what the outputs are:

* ``start``: nothing is written, because nothing is known about the actuators.
* ``normal``: the controller steps every tick.
* ``hold``: the controller is not called (adaptation and predictor history frozen, api.py), fuel held
  (capped by the last GOOD air), air 0 V, for ``fallback.hold_ticks``; recovers by itself (bumpless).
* ``safe``: the configured safe commands (default fuel 0 V, air 0 V, the same as the PLC's own forced
  fallback, so the two never disagree). A PLC watchdog trip, a foreign writer or a fuel cut by the PLC
  (a PLC restart that lost its registers) go here at once.
* ``lockout``: the fault is gone but fuel stays cut until ``shsts-rt set resume`` (:meth:`request_resume`),
  or, with ``fallback.auto_recover``, at most ``max_auto_recoveries`` per ``window_s``. Re-admission is
  a ramp of the fuel reference from the measured flow (``fallback.resume_ramp_lpm_per_s``), capped by
  what the measured air burns at afr_min; the controller is re-initialised from the applied commands.

Second master: each tick (when ``fallback.readback_check``) the holding registers are read back (FC3
before the FC16) and compared with what this daemon wrote last tick; a difference, or a heartbeat echo
ahead of ours, raises ``foreign_writer``.

After every (re)connect the holding registers are read back and adopted as "what the actuators have"
(a rebooted PLC may hold other values than the daemon last wrote), and the heartbeat continues from the
larger of the PLC's and the daemon's value, so it always moves.

The daemon's own last-line limits after the controller: register range clamp, a per-tick slew limit,
and the measured-AFR guard (measured AFR below ``limits.afr_guard``: fuel may not rise, air may not fall).
What was actually written is reported back with ``controller.track`` (anti-windup).
"""

from __future__ import annotations

import asyncio
import math
import random
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from ..clock import Clock
from ..control.api import ControlOutput, Measurements, RigController, Setpoints
from ..control.limits import fuel_limit_lpm
from ..io.port import PlcPort, PlcRefused, PortError
from ..registers import (
    CMD_REMOTE_ENABLE,
    CMD_WATCHDOG_RESET,
    STATUS_AIR_SERVO_FAULT,
    STATUS_FUEL_DRIVE_FAULT,
    STATUS_LOCAL_MANUAL,
    STATUS_WATCHDOG_TRIPPED,
    RegisterMap,
)
from ..units import kg_s_to_lpm, lpm_to_kg_s
from .config import DaemonConfig, SetpointsFile, afr_of, envelope, validate_setpoints
from .fallback import Decision, Fallback, Verdict
from .historian import Historian
from .logsetup import Deduplicator, get_logger
from .notify import Notifier
from .quality import InputQuality

CHANNELS = ("fuel", "air")


@dataclass
class Reply:
    """Answer to an operator request: accepted or refused, with one sentence."""

    ok: bool
    message: str

    def as_dict(self) -> dict[str, Any]:
        return {"ok": self.ok, "message": self.message}


class ControlLoop:
    def __init__(
        self,
        cfg: DaemonConfig,
        port: PlcPort,
        controller: RigController,
        clock: Clock,
        historian: Historian | None = None,
        on_tick: Callable[[dict[str, Any]], None] | None = None,
        *,
        setpoints: SetpointsFile | None = None,
        persist: Callable[[SetpointsFile], None] | None = None,
        notifier: Notifier | None = None,
        regmap: RegisterMap | None = None,
        wall_period_s: float | None = None,
        log: Any = None,
        lockout_path: Path | None = None,
    ) -> None:
        self.cfg = cfg
        self.port = port
        self.controller = controller
        self.clock = clock
        self.historian = historian
        self.on_tick = on_tick
        self.persist = persist
        self.notifier = notifier or Notifier("")
        # repeated messages (every tick, or a flapping alarm) are summarised: logsetup.Deduplicator
        self.log = Deduplicator(log or get_logger(), now=lambda: self.k * self.period_s)
        self.regmap = regmap or RegisterMap.from_file(cfg.plc_map_path())
        self.period_s = cfg.loop.period_s
        self.wall_period_s = wall_period_s or cfg.loop.period_s
        sp = setpoints or SetpointsFile(fuel_lpm=0.0, air_kg_s=0.0)
        self.sp = Setpoints(fuel_lpm=sp.fuel_lpm, air_kg_s=sp.air_kg_s, afr=sp.afr)
        self.modes = {"fuel": sp.fuel_mode, "air": sp.air_mode}
        self.manual_v: dict[str, float] = {}
        self.quality = InputQuality(cfg.quality, cfg.loop.period_s, cfg.control)
        self._afr_min, self._density = envelope(cfg)
        # state
        self.k = 0  # completed ticks
        self.fb = Fallback(cfg.fallback)  # the fallback state machine (daemon/fallback.py)
        # the lockout survives a restart of the daemon (a crash, systemd's Restart=): a marker file in the
        # state directory, written on every safe entry and removed when fuel is re-admitted
        self.lockout_path = lockout_path
        if lockout_path is not None and lockout_path.exists():
            self.fb = Fallback(cfg.fallback, state="lockout")
            self.fb.lockouts = 1
            self.log.warning(
                "lockout kept from before the restart: fuel stays cut until `shsts-rt set resume`",
                marker=str(lockout_path),
            )
        self.cmd: tuple[float, float] | None = None  # last written (or adopted) commands, V
        self.heartbeat = 0
        self._need_resync = True
        self._reset_pending = False
        self._expect_hr: dict[str, float] | None = None  # what this daemon last wrote (read-back check)
        self._plc_fuel_cut: str | None = None  # set by _adopt_holding: the PLC cut fuel we had not cut
        self._ramp_ref: float | None = None  # the fuel reference while re-admitting fuel (L/min)
        self._rng = random.Random()  # heartbeat strides after a foreign write (see _foreign_write)
        self._sp_changes: deque[tuple[float, float, float]] = deque()  # (loop time, |d fuel|, |d air|)
        self._refused: str | None = None  # the reason while the PLC refuses our writes (cleared on accept)
        self._last_good: dict[str, float] = {}  # last GOOD reading per channel (the hold fuel cap)
        self._alarms: dict[str, str] = {}
        self._stop = asyncio.Event()
        self._deadline: float | None = None
        self._link_was_up = False
        self._ever_connected = False
        self.last_record: dict[str, Any] = {}
        self._fuel_gain_learnt: float | None = None  # the controller's estimate of the pump gain
        self.last_inputs: dict[str, float] = {}
        # counters
        self.overruns = 0
        self.skipped = 0
        self.reconnects = 0
        self.link_losses = 0
        self.write_failures = 0

    @property
    def state(self) -> str:
        return self.fb.state

    # ================================================================ operator interface (same loop)
    @property
    def setpoints(self) -> Setpoints:
        return self.sp

    def setpoints_file(self) -> SetpointsFile:
        return SetpointsFile(
            fuel_lpm=self.sp.fuel_lpm,
            air_kg_s=self.sp.air_kg_s,
            afr=self.sp.afr,
            fuel_mode=self.modes["fuel"],  # type: ignore[arg-type]
            air_mode=self.modes["air"],  # type: ignore[arg-type]
        )

    def set_setpoints(
        self,
        fuel_lpm: float | None = None,
        air_kg_s: float | None = None,
        afr: float | None = None,
        *,
        check_steps: bool = True,
        source: str = "operator",
    ) -> Reply:
        """Validate (bounds, AFR limits, step limits) and apply at the next tick; persist if accepted.

        Refused changes leave setpoints, modes and the file untouched."""
        new = Setpoints(
            fuel_lpm=self.sp.fuel_lpm if fuel_lpm is None else float(fuel_lpm),
            air_kg_s=self.sp.air_kg_s if air_kg_s is None else float(air_kg_s),
            afr=self.sp.afr if afr is None else float(afr),
        )
        problems = validate_setpoints(self.cfg, new.fuel_lpm, new.air_kg_s, new.afr)
        op = self.cfg.operator
        now = self.k * self.period_s  # loop time: what the plant sees, also in fast lockstep runs
        d_fuel = new.fuel_lpm - self.sp.fuel_lpm
        d_air = new.air_kg_s - self.sp.air_kg_s
        if check_steps and not problems:
            while self._sp_changes and now - self._sp_changes[0][0] >= 60.0:
                self._sp_changes.popleft()
            moved_fuel = sum(f for _, f, _ in self._sp_changes)
            moved_air = sum(a for _, _, a in self._sp_changes)
            if _exceeds(abs(d_fuel), op.max_fuel_step_lpm):
                problems.append(
                    f"fuel step {d_fuel:+g} L/min exceeds the allowed "
                    f"{op.max_fuel_step_lpm:g} L/min per change"
                )
            elif _exceeds(moved_fuel + abs(d_fuel), op.max_fuel_rate_lpm_per_min):
                problems.append(
                    f"fuel step {d_fuel:+g} L/min after {moved_fuel:g} L/min of changes in the last 60 s "
                    f"exceeds the allowed {op.max_fuel_rate_lpm_per_min:g} L/min per minute"
                )
            if _exceeds(abs(d_air), op.max_air_step_kg_s):
                problems.append(
                    f"air step {d_air:+g} kg/s exceeds the allowed {op.max_air_step_kg_s:g} kg/s per change"
                )
            elif _exceeds(moved_air + abs(d_air), op.max_air_rate_kg_s_per_min):
                problems.append(
                    f"air step {d_air:+g} kg/s after {moved_air:g} kg/s of changes in the last 60 s "
                    f"exceeds the allowed {op.max_air_rate_kg_s_per_min:g} kg/s per minute"
                )
        if problems:
            msg = "refused: " + "; ".join(problems)
            self.log.warning("setpoint refused", source=source, reason=msg, requested=_sp_dict(new))
            return Reply(False, msg)
        old = self.sp
        self.sp = new
        if not self._persist(old_sp=old):
            return Reply(False, "refused: the setpoints could not be saved, nothing changed")
        if check_steps and (d_fuel or d_air):
            self._sp_changes.append((now, abs(d_fuel), abs(d_air)))
        msg = f"accepted: fuel {new.fuel_lpm:g} L/min, air {new.air_kg_s:g} kg/s, AFR target {new.afr:g}"
        self.log.info("setpoint accepted", source=source, old=_sp_dict(old), new=_sp_dict(new))
        return Reply(True, msg)

    def set_mode(self, channel: str, mode: str, voltage: float | None = None) -> Reply:
        """Manual mode per channel (operator sets the voltage) or back to auto (bumpless both ways)."""
        if channel not in CHANNELS:
            return Reply(False, f"refused: unknown channel {channel!r} (fuel or air)")
        if mode not in ("auto", "manual"):
            return Reply(False, f"refused: unknown mode {mode!r} (auto or manual)")
        name = f"{channel}_cmd"
        lo, hi = self.regmap.limits(name)
        current = None if self.cmd is None else self.cmd[CHANNELS.index(channel)]
        if mode == "manual":
            v = current if voltage is None else float(voltage)
            if v is None:
                return Reply(False, "refused: the actuator voltage is not known yet (no PLC link)")
            if not math.isfinite(v) or not lo <= v <= hi:
                return Reply(False, f"refused: {channel} voltage {v!r} outside {lo:g} .. {hi:g} V")
            step = self.cfg.operator.max_manual_step_v
            if current is not None and abs(v - current) > step:
                return Reply(
                    False,
                    f"refused: {channel} voltage step {v - current:+.3g} V from the present {current:.3g} V "
                    f"exceeds the allowed {step:g} V per change",
                )
            if channel == "fuel":
                rich = self._manual_fuel_rich(v)
                if rich:
                    return Reply(False, f"refused: {rich}")
            old_mode, old_v = self.modes[channel], self.manual_v.get(channel)
            self.modes[channel] = "manual"
            self.manual_v[channel] = v
            if not self._persist():
                self.modes[channel] = old_mode
                if old_v is None:
                    self.manual_v.pop(channel, None)
                else:
                    self.manual_v[channel] = old_v
                return Reply(False, "refused: the mode could not be saved, nothing changed")
            self.log.info("mode changed", channel=channel, mode="manual", voltage=v)
            return Reply(True, f"accepted: {channel} in manual at {v:.3g} V")
        if voltage is not None:
            return Reply(False, "refused: --voltage applies to manual mode only")
        old_mode = self.modes[channel]
        self.modes[channel] = "auto"
        if not self._persist():
            self.modes[channel] = old_mode
            return Reply(False, "refused: the mode could not be saved, nothing changed")
        self.manual_v.pop(channel, None)
        self.log.info("mode changed", channel=channel, mode="auto")
        return Reply(True, f"accepted: {channel} back in auto (bumpless)")

    def _manual_fuel_rich(self, fuel_v: float) -> str | None:
        """A manual fuel voltage whose steady-state flow with the measured air would be richer than
        control.envelope.afr_min: refuse it (never command rich). The flow per volt is the pump gain the
        controller has learnt from the record when it has one (a pump weaker than the model had every
        manual voltage refused, even the present one), else control.fuel.model.gain."""
        gain = self._fuel_gain_learnt or getattr(
            getattr(getattr(self.cfg.control, "fuel", None), "model", None), "gain", None
        )
        air = self.last_inputs.get("air_flow")
        if gain is None or air is None or not math.isfinite(air):
            return None
        fuel_lpm = gain * fuel_v
        ratio = afr_of(fuel_lpm, air, self._density)
        if ratio < self._afr_min:
            return (
                f"fuel {fuel_v:.3g} V (~{fuel_lpm:.2f} L/min) with the measured air {air:.3f} kg/s would be "
                f"a rich mixture (AFR {ratio:.1f} < minimum {self._afr_min:g})"
            )
        return None

    def request_reset(self) -> Reply:
        """Operator reset of a PLC watchdog trip: one rising edge of command_word bit 1. It clears the
        PLC's own latch only; fuel comes back after the daemon's safe state only with ``request_resume``."""
        self._reset_pending = True
        # the operator's reset also restarts the residual models (re-learnt from the readings): the way
        # out of a residual alarm that is not a fault any more (see quality.py, relearn)
        self.quality.restart_models()
        self.log.info("plc watchdog reset requested")
        return Reply(True, "accepted: PLC watchdog reset sent with the next tick")

    def request_resume(self) -> Reply:
        """``shsts-rt set resume``: re-admit fuel after the safe state / lockout. Validated against the
        last tick (link up, inputs good, PLC not tripped, no foreign writer); executed on the next good
        tick as a bounded ramp of the fuel reference from the measured flow."""
        why = self.fb.request_resume()
        if why is not None:
            self.log.warning("resume refused", tick=self.k, state=self.state, reason=why)
            return Reply(False, f"refused: {why}")
        self.log.warning("resume requested", tick=self.k, state=self.state)
        return Reply(
            True,
            f"accepted: fuel re-admitted with the next tick, ramping at "
            f"{self.cfg.fallback.resume_ramp_lpm_per_s:g} L/min per s from the measured flow",
        )

    def _persist(self, old_sp: Setpoints | None = None) -> bool:
        if self.persist is None:
            return True
        try:
            self.persist(self.setpoints_file())
        except OSError as exc:
            self.log.error("setpoints not saved", error=str(exc))
            if old_sp is not None:
                self.sp = old_sp
            return False
        return True

    def status(self) -> dict[str, Any]:
        r = self.last_record
        return {
            "state": self.state,
            "k": self.k,
            "setpoints": _sp_dict(self.sp),
            "modes": dict(self.modes),
            "manual_v": dict(self.manual_v),
            "measurements": {"fuel_lpm": r.get("fuel_lpm"), "air_kg_s": r.get("air_kg_s")},
            "quality": {"fuel": r.get("q_fuel"), "air": r.get("q_air")},
            "commands": {"fuel_cmd_v": r.get("fuel_cmd_v"), "air_cmd_v": r.get("air_cmd_v")},
            "alarms": dict(self._alarms),
            "link": r.get("link"),
            "timing": {
                "period_s": self.period_s,
                "wall_period_s": self.wall_period_s,
                "lateness_s": r.get("lateness_s"),
                "duration_s": r.get("duration_s"),
                "overruns": self.overruns,
                "skipped": self.skipped,
                "reconnects": self.reconnects,
            },
            "controller": getattr(self.controller, "name", type(self.controller).__name__),
            "historian": None
            if self.historian is None
            else {
                "fault": getattr(self.historian, "fault", None),
                "pending": getattr(self.historian, "pending", 0),
                "dropped": getattr(self.historian, "dropped", 0),
                "pruned": getattr(self.historian, "pruned", 0),
            },
            "fallback": {
                "trips": self.fb.trips,
                "lockouts": self.fb.lockouts,
                "resumes": self.fb.resumes,
                "auto_recoveries": self.fb.auto_recoveries,
                "auto_recoveries_left": self.fb.auto_budget(self.k * self.period_s),
                "resume_refusal": self.fb.resume_refusal() if self.state in ("safe", "lockout") else None,
                "fuel_ref_lpm": self._ramp_ref,
            },
        }

    # ================================================================ running
    def stop(self) -> None:
        self._stop.set()

    @property
    def stopping(self) -> bool:
        return self._stop.is_set()

    async def _sleep_until(self, deadline: float) -> None:
        if self._stop.is_set():
            return
        sleeper = asyncio.ensure_future(self.clock.sleep_until(deadline))
        stopper = asyncio.ensure_future(self._stop.wait())
        try:
            await asyncio.wait({sleeper, stopper}, return_when=asyncio.FIRST_COMPLETED)
        finally:
            for t in (sleeper, stopper):
                if not t.done():
                    t.cancel()

    async def run(self, ticks: int | None = None) -> None:
        """Tick on absolute deadlines t0 + k*T_wall until ``stop()`` or ``ticks`` completed ticks."""
        T = self.wall_period_s
        t0 = self.clock.now()
        slot = 0
        done = 0
        while not self._stop.is_set() and (ticks is None or done < ticks):
            deadline = t0 + slot * T
            await self._sleep_until(deadline)
            if self._stop.is_set():
                break
            self._deadline = deadline
            await self.tick()
            done += 1
            slot += 1
            now = self.clock.now()
            next_deadline = t0 + slot * T
            if now > next_deadline:
                missed = int(math.floor((now - next_deadline) / T)) + 1
                slot += missed
                self.skipped += missed
                self.overruns += 1
                self.log.warning("overrun", tick=self.k, late_s=round(now - next_deadline, 6), skipped=missed)

    async def shutdown(self) -> bool:
        """Clean stop: write the safe commands once (bounded), send STOPPING. True if the PLC took them."""
        self.notifier.stopping("stopping: writing safe state")
        ok = False
        if self.port.connected or await self._try_connect():
            fb = self.cfg.fallback
            try:
                async with asyncio.timeout(self.cfg.loop.tick_budget * max(self.wall_period_s, 0.5)):
                    self.heartbeat = (self.heartbeat + 1) & 0xFFFF
                    await self.port.write_holding(self._image(fb.safe_fuel_cmd_v, fb.safe_air_cmd_v, False))
                ok = True
                self.cmd = (fb.safe_fuel_cmd_v, fb.safe_air_cmd_v)
            except (PortError, TimeoutError) as exc:
                self.log.error("safe state not written at stop", error=str(exc))
        self.log.info("stopped", ticks=self.k, safe_state_written=ok)
        self.port.close()
        return ok

    async def _try_connect(self) -> bool:
        try:
            async with asyncio.timeout(self.cfg.plc.timeout_s + 0.1):
                return await self.port.connect()
        except TimeoutError:
            return False

    # ================================================================ one tick
    def _image(self, fuel_v: float, air_v: float, reset: bool) -> dict[str, float]:
        word = CMD_REMOTE_ENABLE | (CMD_WATCHDOG_RESET if reset else 0)
        return {"fuel_cmd": fuel_v, "air_cmd": air_v, "heartbeat": self.heartbeat, "command_word": word}

    async def tick(self) -> dict[str, Any]:
        """One control period; returns the record written to the historian (flat dict)."""
        t_start = self.clock.now()
        wall_start = time.time()
        deadline = self._deadline if self._deadline is not None else t_start
        budget = self.cfg.loop.tick_budget * self.wall_period_s
        alarms: dict[str, str] = {}
        inputs: dict[str, float] | None = None
        link_reason: str | None = None
        resynced = False
        foreign: str | None = None  # another client wrote the command registers (read-back check)
        self._last_ref = math.nan

        # -- 1 read (with at most one bounded connect attempt: strategy A) --------------------------------
        try:
            async with asyncio.timeout(budget):
                if not self.port.connected:
                    if not await self.port.connect():
                        raise PortError(f"PLC at {self._plc_name()} unreachable")
                    self._need_resync = True
                    if self._ever_connected:
                        self.reconnects += 1
                        self.log.info("link restored", tick=self.k, reconnects=self.reconnects)
                    self._ever_connected = True
                inputs = await self.port.read_inputs()
                if self._need_resync:
                    hr = await self.port.read_holding()
                    self._adopt_holding(hr)
                    resynced = True
                elif self.cfg.fallback.readback_check and self._expect_hr is not None:
                    # second master: what the PLC holds must be what this daemon wrote last tick
                    foreign = self._foreign_write(await self.port.read_holding(), inputs)
        except PortError as exc:
            link_reason = exc.reason
        except TimeoutError:
            link_reason = f"PLC I/O exceeded the tick budget of {budget:g} s"
            self.port.close()
        if link_reason is not None:
            self._expect_hr = None
            if self._link_was_up:
                self.link_losses += 1
                self.log.warning("link lost", tick=self.k, reason=link_reason)
            self._link_was_up = False
            self._need_resync = True
            alarms["link_down"] = link_reason
            inputs = None
        else:
            self._link_was_up = True

        # -- 2 quality -----------------------------------------------------------------------------------
        reasons: dict[str, str | None] = {"fuel": "no data (link down)", "air": "no data (link down)"}
        status = 0
        meas: Measurements | None = None
        if inputs is not None:
            self.last_inputs = inputs
            reasons = self.quality.assess(
                inputs, self.cmd, self.period_s, safe=self.state == "safe", controlling=self.state == "normal"
            )
            status = int(inputs.get("plc_status", 0))
            for ch in CHANNELS:
                if reasons[ch]:
                    alarms[f"{ch}_bad"] = str(reasons[ch])
            alarms.update(self.quality.advisories())  # model error: advisory, never a BAD input
            if status & STATUS_WATCHDOG_TRIPPED:
                alarms["plc_watchdog_tripped"] = "PLC watchdog tripped: outputs forced safe by the PLC"
            if status & STATUS_LOCAL_MANUAL:
                alarms["plc_local"] = "PLC in local/manual: remote writes ignored"
            if status & STATUS_FUEL_DRIVE_FAULT:
                alarms["fuel_drive_fault"] = "PLC reports a fuel drive fault"
            if status & STATUS_AIR_SERVO_FAULT:
                alarms["air_servo_fault"] = "PLC reports an air servo fault"
            lag = (self.heartbeat - int(inputs.get("heartbeat_echo", 0))) & 0xFFFF
            if (
                self.k > 0
                and not resynced
                and self.state != "start"
                and foreign is None
                and lag > self.cfg.quality.echo_lag_ticks
            ):
                alarms["heartbeat_lag"] = f"PLC echoes heartbeat {lag} behind: it is not accepting writes"
            for ch, key in (("fuel", "fuel_flow"), ("air", "air_flow")):
                if not reasons[ch]:
                    self._last_good[ch] = float(inputs[key])
            if not reasons["fuel"] and not reasons["air"]:
                meas = Measurements(fuel_lpm=inputs["fuel_flow"], air_kg_s=inputs["air_flow"])
            if status & STATUS_LOCAL_MANUAL:
                self._need_resync = True  # re-read what the PLC has when it hands back control

        # -- 3 fallback / 5 control ------------------------------------------------------------------------
        out: ControlOutput | None = None
        limited: list[str] = []
        tripped = bool(status & STATUS_WATCHDOG_TRIPPED)
        local = bool(status & STATUS_LOCAL_MANUAL)
        fb = self.cfg.fallback
        cmd: tuple[float, float] | None = None
        # a refused FC16 (Modbus exception) is an alarm for that tick; the controller is told what the PLC
        # really holds (track, below). 7b: while the PLC refuses our writes the controller would step
        # against commands that were never applied: the refusal is a reason to hold (not stepped), and it
        # counts toward the safe state like any other bad tick.
        if self._refused is not None and link_reason is None:
            alarms["write_refused"] = self._refused
        if foreign is not None:
            alarms["foreign_writer"] = foreign
        if self._plc_fuel_cut is not None:
            alarms["plc_fuel_cut"] = self._plc_fuel_cut
        verdict = Verdict(
            known=self.cmd is not None,  # the actuators are known: we may write
            link_up=link_reason is None,
            inputs_good=meas is not None,
            plc_tripped=tripped,
            plc_local=local,
            write_refused=self._refused is not None,
            foreign_writer=foreign is not None,
            plc_fuel_cut=self._plc_fuel_cut is not None,
            reason=self._first_reason(alarms) if alarms else "",
        )
        self._plc_fuel_cut = None
        decision = self.fb.step(verdict, self.k * self.period_s)
        self._on_decision(decision, meas)
        if self.fb.foreign_latched:
            alarms.setdefault("foreign_writer", "another Modbus client wrote the PLC's command registers")
        if decision.outputs == "control" and meas is not None:
            try:
                out = self._step(meas)
                cmd, limited = self._limit(out, meas)
            except Exception as exc:  # a controller fault must not kill the loop: hold, then safe
                alarms["controller_error"] = f"controller failed: {exc}"
                self.log.error("controller error", tick=self.k, error=repr(exc))
                self._on_decision(self.fb.controller_failed("controller error"), meas)
                out = None
                cmd = None
        if cmd is None and self.cmd is not None:
            if self.state in ("safe", "lockout"):
                cmd = (fb.safe_fuel_cmd_v, fb.safe_air_cmd_v)
            else:
                cmd = self._hold_commands(limited)
        if self.state == "lockout":
            alarms.setdefault(
                "lockout", "fuel cut until `shsts-rt set resume`: " + (self.fb.resume_refusal() or "ready")
            )
        if self.state == "hold":
            alarms.setdefault("fallback_hold", "outputs held: " + self._first_reason(alarms))
        elif self.state == "safe":
            alarms.setdefault("fallback_safe", "safe state commanded: " + self._first_reason(alarms))
        if self.cmd is None and link_reason is None:
            alarms.setdefault("waiting", "waiting for the PLC's holding registers")

        # PLC watchdog reset: one rising edge, only on request (or automatically if configured)
        reset = False
        if tripped and (self._reset_pending or (fb.auto_reset_plc_watchdog and inputs is not None)):
            reset = True
            self._reset_pending = False
        elif not tripped:
            self._reset_pending = False

        # -- 7 write ----------------------------------------------------------------------------------------
        written = False
        if cmd is not None and link_reason is None:
            prev_hb = self.heartbeat
            self.heartbeat = (self.heartbeat + 1) & 0xFFFF  # only once a valid command is computed
            try:
                remaining = max(budget - (self.clock.now() - t_start), self.cfg.plc.timeout_s)
                async with asyncio.timeout(remaining + 0.05):
                    await self.port.write_holding(self._image(cmd[0], cmd[1], reset))
                written = True
                self.cmd = cmd
                self._refused = None
                self._expect_hr = self._image(cmd[0], cmd[1], reset)
            except PlcRefused as exc:
                self.write_failures += 1
                self._expect_hr = None
                alarms["write_refused"] = exc.reason
                self._refused = exc.reason
                self.heartbeat = prev_hb
            except (PortError, TimeoutError) as exc:
                self.write_failures += 1
                reason = getattr(exc, "reason", None) or f"write exceeded the tick budget of {budget:g} s"
                alarms["link_down"] = reason
                self.heartbeat = prev_hb
                self._need_resync = True
                self._expect_hr = None
                if self._link_was_up:
                    self.link_losses += 1
                    self.log.warning("link lost", tick=self.k, reason=reason)
                self._link_was_up = False
                self.port.close()

        if out is not None and self.cmd is not None:
            self.controller.track(*self.cmd)  # what the PLC really holds now (anti-windup)

        # -- 8 record ------------------------------------------------------------------------------------
        hist_fault = getattr(self.historian, "fault", None)
        if hist_fault:  # one alarm while the historian cannot write (it queues and retries by itself)
            alarms["historian"] = hist_fault
        self._update_alarms(alarms)
        t_end = self.clock.now()
        rec: dict[str, Any] = {
            "time": wall_start,
            "t": t_start,
            "k": self.k,
            "state": self.state,
            "mode_fuel": self.modes["fuel"],
            "mode_air": self.modes["air"],
            "sp_fuel_lpm": self.sp.fuel_lpm,
            "sp_air_kg_s": self.sp.air_kg_s,
            "sp_afr": self.sp.afr,
            "fuel_lpm": math.nan if inputs is None else inputs["fuel_flow"],
            "air_kg_s": math.nan if inputs is None else inputs["air_flow"],
            "q_fuel": "BAD" if reasons["fuel"] else "GOOD",
            "q_air": "BAD" if reasons["air"] else "GOOD",
            "plc_status": status,
            "plc_cycle": math.nan if inputs is None else inputs.get("plc_cycle", math.nan),
            "heartbeat_echo": math.nan if inputs is None else inputs.get("heartbeat_echo", math.nan),
            "heartbeat": self.heartbeat,
            "link": link_reason is None,
            "written": written,
            "fuel_cmd_v": math.nan if cmd is None else cmd[0],
            "air_cmd_v": math.nan if cmd is None else cmd[1],
            "ctrl_fuel_cmd_v": math.nan if out is None else out.fuel_cmd_v,
            "ctrl_air_cmd_v": math.nan if out is None else out.air_cmd_v,
            "limited": ",".join(limited + list(out.limited if out else ())),
            "alarms": ",".join(sorted(self._alarms)),
            "lateness_s": t_start - deadline,
            "duration_s": t_end - t_start,
            "overruns": self.overruns,
            "skipped": self.skipped,
            "reconnects": self.reconnects,
        }
        rec.update(self.quality.residuals())
        if out is not None:
            for key, v in out.components.items():
                rec[f"c_{key}"] = v
            learnt = out.components.get("env.fuel_gain")
            if learnt is not None and math.isfinite(learnt) and learnt > 0:
                self._fuel_gain_learnt = float(learnt)  # for the hold's cap (kept through the hold)
        # fallback counters and the fuel reference (appended: the columns before are unchanged)
        rec["trips"] = self.fb.trips
        rec["lockouts"] = self.fb.lockouts
        rec["resumes"] = self.fb.resumes
        rec["auto_recoveries"] = self.fb.auto_recoveries
        rec["fuel_ref_lpm"] = self._last_ref
        if rec["lateness_s"] > self.cfg.loop.overrun_fraction * self.wall_period_s:
            self.overruns += 1
            rec["overruns"] = self.overruns
        self.k += 1
        self.last_record = rec
        if self.historian is not None:
            try:
                self.historian.record(rec)
            except Exception as exc:  # a full disk must not stop the control loop
                self._update_alarms({**self._alarms, "historian": f"historian write failed: {exc}"})
        if self.on_tick is not None:
            try:
                self.on_tick(rec)
            except Exception as exc:  # e.g. a closed stdout (`run | head`): the loop must go on
                self.on_tick = None
                self.log.error("per-tick output disabled", error=repr(exc))
        self.log.flush()  # summaries of repeated messages whose 60 s window has passed
        self.notifier.watchdog()  # the tick completed its whole sequence: the loop is alive
        return rec

    # ---------------------------------------------------------------------------------------------------
    def _plc_name(self) -> str:
        return f"{getattr(self.port, 'host', 'in-process')}:{getattr(self.port, 'port', '')}".rstrip(":")

    def _adopt_holding(self, hr: dict[str, float]) -> None:
        """After a (re)connect: what the actuators have now is what the PLC holds (clamped to range)."""
        f_lo, f_hi = self.regmap.limits("fuel_cmd")
        a_lo, a_hi = self.regmap.limits("air_cmd")
        fuel = hr.get("fuel_cmd", 0.0)
        air = hr.get("air_cmd", 0.0)
        fuel = min(max(fuel if math.isfinite(fuel) else 0.0, f_lo), f_hi)
        air = min(max(air if math.isfinite(air) else 0.0, a_lo), a_hi)
        if self.cmd is not None and (abs(self.cmd[0] - fuel) > 1e-6 or abs(self.cmd[1] - air) > 1e-6):
            self.log.warning(
                "PLC holds other commands than last written",
                written=[round(v, 6) for v in self.cmd],
                plc=[round(fuel, 6), round(air, 6)],
            )
            safe_fuel = self.cfg.fallback.safe_fuel_cmd_v
            if self.cmd[0] > safe_fuel + 1e-3 and fuel <= safe_fuel + 1e-3:
                # the PLC restarted (or something else cut fuel): that is a flame-out, and re-admitting
                # fuel a re-light decision: the safe state, then lockout until resume
                self._plc_fuel_cut = (
                    f"the PLC holds fuel {fuel:.3g} V after a reconnect, not the {self.cmd[0]:.3g} V last "
                    "written: fuel was cut (PLC restart)"
                )
            if self.state == "normal":  # re-initialise from what the actuators really have
                self._reinit_pending = True
        self.cmd = (fuel, air)
        hb = int(hr.get("heartbeat", 0))
        if self.k == 0 or ((hb - self.heartbeat) & 0xFFFF) < 0x8000:
            self.heartbeat = hb  # continue after the larger one so the next write always moves it
        for ch in CHANNELS:
            if self.modes[ch] == "manual" and ch not in self.manual_v:
                self.manual_v[ch] = self.cmd[CHANNELS.index(ch)]
        self._need_resync = False
        self.quality.reset_reference()

    _reinit_pending = False

    def _foreign_write(self, hr: dict[str, float], inputs: dict[str, float]) -> str | None:
        """The holding registers read back (FC3 before this tick's FC16) against what this daemon wrote
        last tick, and the heartbeat echo ahead of our heartbeat: one sentence if another client wrote."""
        exp = self.regmap.decode_holding(self.regmap.encode_holding(self._expect_hr or {}))
        tripped = bool(int(inputs.get("plc_status", 0)) & STATUS_WATCHDOG_TRIPPED)
        diffs = []
        if int(hr.get("heartbeat", -1)) != int(exp["heartbeat"]):
            diffs.append(f"heartbeat {int(hr.get('heartbeat', -1))} (wrote {int(exp['heartbeat'])})")
        if not tripped:  # a tripped PLC may read back its forced outputs (interfaces.md §1)
            for name in ("fuel_cmd", "air_cmd"):
                got, want = hr.get(name, math.nan), exp[name]
                if not abs(got - want) <= 1e-6 * max(1.0, abs(want)):
                    diffs.append(f"{name} {got:.4g} V (wrote {want:.4g} V)")
            if (int(hr.get("command_word", 0)) ^ int(exp["command_word"])) & CMD_REMOTE_ENABLE:
                diffs.append("command_word remote-enable bit")
        echo = int(inputs.get("heartbeat_echo", self.heartbeat))
        ahead = (echo - self.heartbeat) & 0xFFFF
        if 0 < ahead < 0x8000:
            diffs.append(f"heartbeat_echo {echo} ahead of the {self.heartbeat} written")
        if not diffs:
            return None
        # Two masters that both count +1 from the same base write identical images and could not tell each
        # other's writes from their own: jump our heartbeat by a random stride so the next read-back differs
        # again (the PLC only needs the heartbeat to change).
        self.heartbeat = (int(hr.get("heartbeat", 0)) + self._rng.randint(2, 0x3FFF)) & 0xFFFF
        return "another Modbus client writes the PLC's command registers: read back " + ", ".join(diffs)

    def _on_decision(self, d: Decision, meas: Measurements | None) -> None:
        """Apply a state change of the fallback machine: log it, re-initialise the controller bumplessly
        when control resumes, start the fuel re-admission ramp after a safe state."""
        if d.changed:
            emit = self.log.warning if d.state in ("hold", "safe", "lockout") or d.ramp else self.log.info
            emit(
                "state change",
                tick=self.k,
                new=d.state,
                reason=d.reason,
                cause=d.event,
                trips=self.fb.trips,
                lockouts=self.fb.lockouts,
                resumes=self.fb.resumes,
                auto_recoveries=self.fb.auto_recoveries,
            )
            self.notifier.status(f"{d.state}: {d.reason}")
        if d.changed and d.state in ("safe", "lockout"):
            self._ramp_ref = None  # (a hold keeps the ramp: fuel held, then the ramp goes on from there)
        if d.changed and d.state == "safe":
            self._mark_lockout(f"{d.reason} (tick {self.k})")
        if d.ramp:
            self._mark_lockout(None)
        if d.changed and d.state == "normal" and meas is not None:
            if d.ramp:
                self._ramp_ref = max(0.0, meas.fuel_lpm)
                if self.modes["fuel"] == "manual" and self.cmd is not None:
                    # a manual fuel voltage set before (or during) the lockout is not re-applied as a
                    # step: manual restarts from what the pump has (0 V); the operator raises it again
                    self.manual_v["fuel"] = self.cmd[0]
                    self.log.warning("manual fuel restarts from the safe command", voltage=self.cmd[0])
            assert self.cmd is not None
            self.controller.initialise(self._control_sp(meas), meas, self.cmd[0], self.cmd[1])
            self._reinit_pending = False

    def _mark_lockout(self, reason: str | None) -> None:
        """Write (or with None remove) the lockout marker; best effort, a failure is logged."""
        if self.lockout_path is None:
            return
        try:
            if reason is None:
                self.lockout_path.unlink(missing_ok=True)
            else:
                from .operator import SetpointStore

                SetpointStore._write_text(self.lockout_path, f"safe state entered: {reason}\n")
        except OSError as exc:
            self.log.error("lockout marker not updated", marker=str(self.lockout_path), error=str(exc))

    def _control_sp(self, meas: Measurements) -> Setpoints:
        """The setpoints the controller gets: the operator's, except while fuel is being re-admitted after
        a safe state, when the fuel reference starts at the measured flow and rises at
        ``fallback.resume_ramp_lpm_per_s``, never above what the measured air burns at afr_min."""
        if self._ramp_ref is None:
            return self.sp
        air_allows = kg_s_to_lpm(max(0.0, meas.air_kg_s) / self._afr_min, self._density)  # L/min
        target = min(self.sp.fuel_lpm, air_allows)
        ref = self._ramp_ref = min(self._ramp_ref, target)  # a later rise of the air never steps it
        if ref >= self.sp.fuel_lpm - 1e-9:
            self._ramp_ref = None  # the ramp has reached the operator's setpoint: done
            return self.sp
        return Setpoints(fuel_lpm=ref, air_kg_s=self.sp.air_kg_s, afr=self.sp.afr)

    def _step(self, meas: Measurements) -> ControlOutput:
        if self._reinit_pending:
            assert self.cmd is not None
            self.controller.initialise(self._control_sp(meas), meas, self.cmd[0], self.cmd[1])
            self._reinit_pending = False
        manual = {
            ch: self.manual_v[ch] for ch in CHANNELS if self.modes[ch] == "manual" and ch in self.manual_v
        }
        if self._ramp_ref is not None:
            self._ramp_ref += self.cfg.fallback.resume_ramp_lpm_per_s * self.period_s
        sp = self._control_sp(meas)
        self._last_ref = sp.fuel_lpm
        out = self.controller.step(sp, meas, self.period_s, manual=manual or None)
        if not (math.isfinite(out.fuel_cmd_v) and math.isfinite(out.air_cmd_v)):
            raise ValueError(f"non-finite command ({out.fuel_cmd_v!r}, {out.air_cmd_v!r})")
        return out

    def _limit(self, out: ControlOutput, meas: Measurements) -> tuple[tuple[float, float], list[str]]:
        """Register clamp, per-tick slew limit and the measured-AFR guard; returns (commands, what acted)."""
        assert self.cmd is not None
        lim = self.cfg.limits
        limited: list[str] = []
        prev_f, prev_a = self.cmd
        fuel, air = out.fuel_cmd_v, out.air_cmd_v
        f_lo, f_hi = self.regmap.limits("fuel_cmd")
        a_lo, a_hi = self.regmap.limits("air_cmd")
        # slew (manual channels too: an operator typo cannot jump an actuator). Fuel only on increases:
        # a fuel cut is the safe direction ("fuel leads on decrease") and is never slowed here.
        if fuel - prev_f > lim.fuel_slew_v_per_tick:
            fuel = prev_f + lim.fuel_slew_v_per_tick
            limited.append("fuel_slew")
        if abs(air - prev_a) > lim.air_slew_v_per_tick:
            air = prev_a + math.copysign(lim.air_slew_v_per_tick, air - prev_a)
            limited.append("air_slew")
        # measured-AFR guard: while the measured mixture is rich, fuel may not rise and air may not fall
        fuel_kg_s = lpm_to_kg_s(meas.fuel_lpm, self._density)
        if (
            fuel_kg_s > lim.guard_min_fuel_kg_s
            and afr_of(meas.fuel_lpm, meas.air_kg_s, self._density) < lim.afr_guard
        ):
            if fuel > prev_f:
                fuel = prev_f
                limited.append("rich_guard_fuel")
            if air < prev_a:
                air = prev_a
                limited.append("rich_guard_air")
        # register range (the PLC would reject the whole FC16, heartbeat included)
        if not f_lo <= fuel <= f_hi:
            fuel = min(max(fuel, f_lo), f_hi)
            limited.append("fuel_range")
        if not a_lo <= air <= a_hi:
            air = min(max(air, a_lo), a_hi)
            limited.append("air_range")
        return (fuel, air), limited

    def _hold_commands(self, limited: list[str]) -> tuple[float, float]:
        """The commands written in ``hold`` (gap 1 of docs/reliability.md).

        Air: 0 V. The servo-valve cylinder integrates its input (eq 11), so a held non-zero *voltage* keeps
        the valve opening or closing; 0 V is what holds the valve *position* (the PLC's own fallback).
        Fuel: the last command, but never above what the last GOOD measured air can burn at the envelope's
        afr_min, with the fuel flow of the held command estimated with the highest static gain the
        envelope allows for (``control.fuel.model.gain`` x ``control.envelope.fuel_gain_factors[1]``),
        i.e. cap = (air / afr_min) / gain_hi in flow terms. Clamped to the register range and never below
        the safe fuel command."""
        assert self.cmd is not None
        fuel, _ = self.cmd
        air = 0.0
        env = getattr(self.cfg.control, "envelope", None)
        air_good = self._last_good.get("air")
        if env is not None and air_good is not None:
            # the fuel flow the held command gives (static gain, its upper bound); not the fuel reading,
            # which is often the suspect input in a hold
            # the pump gain the controller has learnt from the record (a bumpless start already knows it
            # from the running rig; the head-room between afr_min and the target covers its error), else
            # the envelope's prior upper bound
            g_hi = self.cfg.control.fuel.model.gain * env.fuel_gain_factors[1]
            if self._fuel_gain_learnt is not None:
                g_hi = self._fuel_gain_learnt
            cap = fuel_limit_lpm(env, air_good) / g_hi
            if fuel > cap:
                fuel = max(cap, self.cfg.fallback.safe_fuel_cmd_v)
                limited.append("hold_fuel_rich")
        f_lo, f_hi = self.regmap.limits("fuel_cmd")
        a_lo, a_hi = self.regmap.limits("air_cmd")
        return min(max(fuel, f_lo), f_hi), min(max(air, a_lo), a_hi)

    @staticmethod
    def _first_reason(alarms: dict[str, str]) -> str:
        for key in (
            "foreign_writer",
            "plc_fuel_cut",
            "link_down",
            "plc_watchdog_tripped",
            "plc_local",
            "fuel_bad",
            "air_bad",
            "controller_error",
        ):
            if key in alarms:
                return alarms[key]
        return next(iter(alarms.values()), "unknown")

    def _update_alarms(self, alarms: dict[str, str]) -> None:
        """Alarms as state transitions: log raised / cleared once, with the reason."""
        for key in alarms.keys() - self._alarms.keys():
            self.log.warning("alarm raised", alarm=key, reason=alarms[key], tick=self.k)
        for key in self._alarms.keys() - alarms.keys():
            self.log.info("alarm cleared", alarm=key, tick=self.k)
        self._alarms = dict(alarms)


def _exceeds(value: float, limit: float) -> bool:
    """value > limit, tolerating float rounding (5.2308 - 3.2308 = 2.0000000000000004 is at a 2.0 limit)."""
    return value > limit + 1e-9 * max(1.0, abs(limit))


def _sp_dict(sp: Setpoints) -> dict[str, float]:
    return {"fuel_lpm": sp.fuel_lpm, "air_kg_s": sp.air_kg_s, "afr": sp.afr}
