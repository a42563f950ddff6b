"""The fixed-period control loop. One tick is a short sequence of named stages, each a method with its
inputs and outputs visible (:meth:`ControlLoop.tick`; docs/daemon.md "The tick"):

1. **read** (:meth:`ControlLoop._read` -> :class:`Reading`): at most one bounded connect, FC4 of the
   inputs, FC3 of the holding block after a (re)connect (adopted) or for the read-back check;
2. **assess** (:meth:`ControlLoop._assess` -> :class:`Assessment`): input quality per flowmeter
   (:mod:`shsts_rt.daemon.quality`), PLC status bits, the heartbeat echo;
3. **decide** (:meth:`ControlLoop._decide` -> :class:`~shsts_rt.daemon.fallback.Decision`): the tick
   condensed into a ``Verdict`` for the pure fallback state machine (:mod:`shsts_rt.daemon.fallback`);
4. **control** (:meth:`ControlLoop._control` -> ``ControlOutput`` or None): ``controller.step`` when the
   decision says so;
5. **last line** (:meth:`ControlLoop._last_line` -> commands, tags): the pure limits of
   :mod:`shsts_rt.daemon.lastline` (slew, AFR guard, range; the hold and safe commands);
6. **write** (:meth:`ControlLoop._write`): one FC16 of the image, ``controller.track`` of what the PLC holds;
7. **publish** (:meth:`ControlLoop._publish`): alarm edges, the :class:`~shsts_rt.daemon.record.TickRecord`
   to the historian and ``on_tick``, the systemd watchdog.

Each stage returns the alarms it found; publish assembles them in stage order (the order ``status``
shows). The same tick code runs in production and in HIL; only the clock
(:class:`~shsts_rt.clock.MonotonicClock` / :class:`~shsts_rt.clock.FakeClock`) and the port differ. The
operator's commands (setpoints, modes, reset, resume, status) live in
:class:`~shsts_rt.daemon.operator.OperatorCommands`, owned as ``loop.ops``.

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
  (capped by the last GOOD air), air 0 V or the learnt balance of an input disturbance that would close
  the valve at 0 V (lastline.py), for ``fallback.hold_ticks``; recovers by itself (bumpless).
* ``safe``: the configured safe commands (default fuel 0 V, air 0 V, the same as the PLC's own forced
  fallback, so the two never disagree). A PLC watchdog trip, a foreign writer or a fuel cut by the PLC
  (a PLC restart that lost its registers) go here at once.
* ``lockout``: the fault is gone but fuel stays cut until ``shsts-rt set resume``
  (:meth:`OperatorCommands.request_resume`), or, with ``fallback.auto_recover``, at most
  ``max_auto_recoveries`` per ``window_s``. Re-admission is a ramp of the fuel reference from the measured
  flow (``fallback.resume_ramp_lpm_per_s``), capped by what the measured air burns at afr_min; the
  controller is re-initialised from the applied commands.

Second master: each tick (when ``fallback.readback_check``) the holding registers are read back (FC3
before the FC16) and compared with what this daemon wrote last tick; a difference, or a heartbeat echo
ahead of ours, raises ``foreign_writer``.

After every (re)connect the holding registers are read back and adopted as "what the actuators have"
(a rebooted PLC may hold other values than the daemon last wrote), and the heartbeat continues from the
larger of the PLC's and the daemon's value, so it always moves.

What was actually written is reported back with ``controller.track`` (anti-windup).
"""

from __future__ import annotations

import asyncio
import math
import random
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..clock import Clock
from ..control.api import ControlOutput, Measurements, RigController, Setpoints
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
from ..units import kg_s_to_lpm
from .config import DaemonConfig, SetpointsFile, envelope
from .fallback import Decision, Fallback, Verdict, first_reason
from .historian import Historian
from .lastline import HOLD, SAFE, LastLineConfig, last_line
from .logsetup import Deduplicator, get_logger
from .notify import Notifier
from .operator import CHANNELS, OperatorCommands, Reply, SetpointStore
from .quality import InputQuality
from .record import TickRecord

__all__ = ["CHANNELS", "Assessment", "ControlLoop", "Reading", "Reply"]  # Reply: re-exported (operator.py)

Alarms = dict[str, str]


@dataclass
class Reading:
    """What the read stage got from the PLC."""

    inputs: dict[str, float] | None  # the input block; None when the link is down
    link_down: str | None  # why the link is down this tick, None when it is up
    resynced: bool  # the holding registers were read and adopted this tick (after a (re)connect)
    foreign: str | None  # the read-back found another client's writes (one sentence), else None

    @property
    def alarms(self) -> Alarms:
        return {} if self.link_down is None else {"link_down": self.link_down}


@dataclass
class Assessment:
    """What the assess stage made of the reading: per-channel BAD reasons, the PLC status word, the
    measurements the controller may use (None unless both channels are GOOD), and the alarms found."""

    reasons: dict[str, str | None]
    status: int = 0
    meas: Measurements | None = None
    alarms: Alarms = field(default_factory=dict)

    @property
    def tripped(self) -> bool:
        return bool(self.status & STATUS_WATCHDOG_TRIPPED)

    @property
    def local(self) -> bool:
        return bool(self.status & STATUS_LOCAL_MANUAL)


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
        self.regmap = regmap or RegisterMap.from_file(cfg.plc_map_path())
        self.cfg = cfg  # the property below: what is derived from it follows every assignment
        self.port = port
        self.controller = controller
        self.clock = clock
        self.historian = historian
        self.on_tick = on_tick
        self.notifier = notifier or Notifier("")
        # repeated messages (every tick, or a flapping alarm) are summarised: logsetup.Deduplicator
        self.log = Deduplicator(log or get_logger(), now=lambda: self.k * self.period_s)
        self.period_s = cfg.loop.period_s
        self.wall_period_s = wall_period_s or cfg.loop.period_s
        self.ops = OperatorCommands(self, setpoints, persist)  # the operator's commands and setpoints
        self.quality = InputQuality(cfg.quality, cfg.loop.period_s, cfg.control)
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
        self._expect_hr: dict[str, float] | None = None  # what this daemon last wrote (read-back check)
        self._plc_fuel_cut: str | None = None  # set by _adopt_holding: the PLC cut fuel we had not cut
        self._ramp_ref: float | None = None  # the fuel reference while re-admitting fuel (L/min)
        self._last_ref = math.nan  # the fuel reference the controller got this tick (L/min)
        self._rng = random.Random()  # heartbeat strides after a foreign write (see _foreign_write)
        self._refused: str | None = None  # the reason while the PLC refuses our writes (cleared on accept)
        self._last_good: dict[str, float] = {}  # last GOOD reading per channel (the hold fuel cap)
        self._alarms: Alarms = {}
        self._stop = asyncio.Event()
        self._deadline: float | None = None
        self._link_was_up = False
        self._ever_connected = False
        self.last_record: dict[str, Any] = {}  # the last tick's historian row (TickRecord.row())
        self.last_tick: TickRecord | None = None
        self.fuel_gain_learnt: float | None = None  # the controller's estimate of the pump gain
        self.last_inputs: dict[str, float] = {}
        # counters
        self.overruns = 0
        self.skipped = 0
        self.reconnects = 0
        self.link_losses = 0
        self.write_failures = 0

    @property
    def cfg(self) -> DaemonConfig:
        return self._cfg

    @cfg.setter
    def cfg(self, cfg: DaemonConfig) -> None:
        """The configuration and what the tick derives from it (the envelope's afr_min and fuel density,
        the last line's limits), derived once here and again at every replacement (SIGHUP reload,
        identify's load-model), not in every tick."""
        self._cfg = cfg
        self.afr_min, self.density = envelope(cfg)
        self._lastline_cfg = LastLineConfig.of(cfg, self.regmap, self.density)

    @property
    def state(self) -> str:
        return self.fb.state

    @property
    def alarms(self) -> Alarms:
        """The alarms standing after the last tick (key -> one sentence)."""
        return self._alarms

    @property
    def fuel_ref_lpm(self) -> float | None:
        """The fuel reference while fuel is being re-admitted after a safe state, else None."""
        return self._ramp_ref

    # operator commands (setpoints, modes, reset/resume, status) are OperatorCommands', ``loop.ops``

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
        """One control period, stage by stage; returns the historian row (``TickRecord.row()``)."""
        t_start = self.clock.now()
        wall_start = time.time()
        deadline = self._deadline if self._deadline is not None else t_start
        budget = self.cfg.loop.tick_budget * self.wall_period_s
        self._last_ref = math.nan

        reading = await self._read(budget)
        seen = self._assess(reading)
        decision, decided = self._decide(reading, seen)
        out, failed = self._control(decision, seen.meas)
        cmd, limited = self._last_line(out, seen.meas)
        reset = self._reset_edge(seen.tripped, reading.inputs is not None)
        written, write_alarms = await self._write(cmd, reset, reading, budget, t_start)
        if out is not None and self.cmd is not None:
            self.controller.track(*self.cmd)  # what the PLC really holds now (anti-windup)
        found = [reading.alarms, seen.alarms, decided, failed]  # what each stage found, in stage order
        return self._publish(
            found, write_alarms, reading, seen, out, cmd, limited, written, t_start=t_start,
            wall_start=wall_start, deadline=deadline,
        )  # fmt: skip

    # -- 1 read ------------------------------------------------------------------------------------------
    async def _read(self, budget: float) -> Reading:
        """At most one bounded connect attempt (strategy A), FC4 of the inputs, then FC3 of the holding
        block: adopted after a (re)connect, else compared with what this daemon wrote (second master)."""
        inputs: dict[str, float] | None = None
        link_down: str | None = None
        resynced = False
        foreign: str | None = None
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
                    self._adopt_holding(await self.port.read_holding())
                    resynced = True
                elif self.cfg.fallback.readback_check and self._expect_hr is not None:
                    foreign = self._foreign_write(await self.port.read_holding(), inputs)
        except PortError as exc:
            link_down = exc.reason
        except TimeoutError:
            link_down = f"PLC I/O exceeded the tick budget of {budget:g} s"
            self.port.close()
        if link_down is not None:
            self._link_lost(link_down)
            inputs = None
        else:
            self._link_was_up = True
        return Reading(inputs, link_down, resynced, foreign)

    def _link_lost(self, reason: str) -> None:
        """The one place a lost link is booked (read or write): count and log it once per loss, forget
        what was written, re-read the holding registers after the reconnect."""
        self._expect_hr = None
        self._need_resync = True
        if self._link_was_up:
            self.link_losses += 1
            self.log.warning("link lost", tick=self.k, reason=reason)
        self._link_was_up = False

    # -- 2 assess ----------------------------------------------------------------------------------------
    def _assess(self, reading: Reading) -> Assessment:
        """Input quality per flowmeter, the model residual advisories, the PLC status bits and the
        heartbeat echo lag. The measurements are only given to the controller when both are GOOD."""
        inputs = reading.inputs
        if inputs is None:
            return Assessment({"fuel": "no data (link down)", "air": "no data (link down)"})
        self.last_inputs = inputs
        reasons = self.quality.assess(
            inputs, self.cmd, self.period_s, safe=self.state == "safe", controlling=self.state == "normal"
        )
        status = int(inputs.get("plc_status", 0))
        alarms: Alarms = {f"{ch}_bad": str(reasons[ch]) for ch in CHANNELS if reasons[ch]}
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
            and not reading.resynced
            and self.state != "start"
            and reading.foreign is None
            and lag > self.cfg.quality.echo_lag_ticks
        ):
            alarms["heartbeat_lag"] = f"PLC echoes heartbeat {lag} behind: it is not accepting writes"
        for ch, key in (("fuel", "fuel_flow"), ("air", "air_flow")):
            if not reasons[ch]:
                self._last_good[ch] = float(inputs[key])
        meas = None
        if not reasons["fuel"] and not reasons["air"]:
            meas = Measurements(fuel_lpm=inputs["fuel_flow"], air_kg_s=inputs["air_flow"])
        if status & STATUS_LOCAL_MANUAL:
            self._need_resync = True  # re-read what the PLC has when it hands back control
        return Assessment(reasons, status, meas, alarms)

    # -- 3 decide ----------------------------------------------------------------------------------------
    def _decide(self, reading: Reading, seen: Assessment) -> tuple[Decision, Alarms]:
        """The tick as a Verdict for the fallback state machine; applies its Decision (log, bumpless
        re-initialisation, the re-admission ramp). Returns the decision and the alarms of this stage."""
        alarms: Alarms = {}
        # a refused FC16 (Modbus exception) is an alarm for that tick; the controller is told what the PLC
        # really holds (track). 7b: while the PLC refuses our writes the controller would step against
        # commands that were never applied: the refusal is a reason to hold (not stepped), and it counts
        # toward the safe state like any other bad tick.
        if self._refused is not None and reading.link_down is None:
            alarms["write_refused"] = self._refused
        if reading.foreign is not None:
            alarms["foreign_writer"] = reading.foreign
        if self._plc_fuel_cut is not None:
            alarms["plc_fuel_cut"] = self._plc_fuel_cut
        found = {**reading.alarms, **seen.alarms, **alarms}
        verdict = Verdict(
            known=self.cmd is not None,  # the actuators are known: we may write
            link_up=reading.link_down is None,
            inputs_good=seen.meas is not None,
            plc_tripped=seen.tripped,
            plc_local=seen.local,
            write_refused=self._refused is not None,
            foreign_writer=reading.foreign is not None,
            plc_fuel_cut=self._plc_fuel_cut is not None,
            reason=first_reason(found) if found else "",
        )
        self._plc_fuel_cut = None
        decision = self.fb.step(verdict, self.k * self.period_s)
        self._on_decision(decision, seen.meas)
        if self.fb.foreign_latched:
            alarms.setdefault("foreign_writer", "another Modbus client wrote the PLC's command registers")
        return decision, alarms

    # -- 4 control ---------------------------------------------------------------------------------------
    def _control(self, decision: Decision, meas: Measurements | None) -> tuple[ControlOutput | None, Alarms]:
        """``controller.step`` when the decision is to control; a controller that raises (or gives a
        non-finite command) puts the fallback in hold. Returns the output (or None) and this stage's
        alarms."""
        if decision.outputs != "control" or meas is None:
            return None, {}
        try:
            out = self._step(meas)
        except Exception as exc:  # a controller fault must not kill the loop: hold, then safe
            self.log.error("controller error", tick=self.k, error=repr(exc))
            self._on_decision(self.fb.controller_failed("controller error"), meas)
            return None, {"controller_error": f"controller failed: {exc}"}
        learnt = out.components.get("env.fuel_gain")
        if learnt is not None and math.isfinite(learnt) and learnt > 0:
            self.fuel_gain_learnt = float(learnt)  # for the hold's cap (kept through the hold)
        return out, {}

    # -- 5 last line -------------------------------------------------------------------------------------
    def _last_line(
        self, out: ControlOutput | None, meas: Measurements | None
    ) -> tuple[tuple[float, float] | None, list[str]]:
        """The commands to write and the last line's tags (daemon/lastline.py): the controller's output
        limited, else the hold or safe commands; None while the actuators are not known."""
        if self.cmd is None:
            return None, []
        cfg = self._lastline_cfg
        if out is not None:
            return last_line(out, self.cmd, cfg, meas=meas)
        return last_line(
            SAFE if self.state in ("safe", "lockout") else HOLD,
            self.cmd,
            cfg,
            last_good_air_kg_s=self._last_good.get("air"),
            fuel_gain_learnt=self.fuel_gain_learnt,
            air_balance_v=self.quality.air_balance_v(),
        )

    # -- 6 write -----------------------------------------------------------------------------------------
    def _reset_edge(self, tripped: bool, have_inputs: bool) -> bool:
        """The PLC watchdog reset bit of this write: one rising edge, only on request (or automatically
        if configured) and only while tripped; a request made while not tripped is dropped."""
        reset = False
        auto = self.cfg.fallback.auto_reset_plc_watchdog and have_inputs
        if tripped and (self.ops.reset_pending or auto):
            reset = True
            self.ops.reset_pending = False
        elif not tripped:
            self.ops.reset_pending = False
        return reset

    async def _write(
        self, cmd: tuple[float, float] | None, reset: bool, reading: Reading, budget: float, t_start: float
    ) -> tuple[bool, Alarms]:
        """One FC16 of fuel_cmd, air_cmd, heartbeat (+1, only now that a valid command exists) and the
        command word, within what is left of the tick budget. Returns (written, this stage's alarms)."""
        if cmd is None or reading.link_down is not None:
            return False, {}
        prev_hb = self.heartbeat
        self.heartbeat = (self.heartbeat + 1) & 0xFFFF
        try:
            remaining = max(budget - (self.clock.now() - t_start), self.cfg.plc.timeout_s)
            async with asyncio.timeout(remaining + 0.05):
                await self.port.write_holding(self._image(cmd[0], cmd[1], reset))
        except PlcRefused as exc:
            self.write_failures += 1
            self._expect_hr = None
            self._refused = exc.reason
            self.heartbeat = prev_hb
            return False, {"write_refused": exc.reason}
        except (PortError, TimeoutError) as exc:
            self.write_failures += 1
            reason = getattr(exc, "reason", None) or f"write exceeded the tick budget of {budget:g} s"
            self.heartbeat = prev_hb
            self._link_lost(reason)
            self.port.close()
            return False, {"link_down": reason}
        self.cmd = cmd
        self._refused = None
        self._expect_hr = self._image(cmd[0], cmd[1], reset)
        return True, {}

    # -- 7 publish ---------------------------------------------------------------------------------------
    def _publish(
        self,
        found: list[Alarms],
        write_alarms: Alarms,
        reading: Reading,
        seen: Assessment,
        out: ControlOutput | None,
        cmd: tuple[float, float] | None,
        limited: list[str],
        written: bool,
        *,
        t_start: float,
        wall_start: float,
        deadline: float,
    ) -> dict[str, Any]:
        """The tick's alarms assembled (:meth:`_assemble`) and their edges logged once, the tick's record
        to the historian and ``on_tick``, then ``WATCHDOG=1``: the tick completed its whole sequence."""
        self._update_alarms(self._assemble(found, write_alarms, reading))
        t_end = self.clock.now()
        lateness = t_start - deadline
        if lateness > self.cfg.loop.overrun_fraction * self.wall_period_s:
            self.overruns += 1
        inputs = reading.inputs
        tick = TickRecord(
            time=wall_start,
            t=t_start,
            k=self.k,
            state=self.state,
            mode_fuel=self.ops.modes["fuel"],
            mode_air=self.ops.modes["air"],
            sp_fuel_lpm=self.ops.sp.fuel_lpm,
            sp_air_kg_s=self.ops.sp.air_kg_s,
            sp_afr=self.ops.sp.afr,
            fuel_lpm=math.nan if inputs is None else inputs["fuel_flow"],
            air_kg_s=math.nan if inputs is None else inputs["air_flow"],
            q_fuel="BAD" if seen.reasons["fuel"] else "GOOD",
            q_air="BAD" if seen.reasons["air"] else "GOOD",
            plc_status=seen.status,
            plc_cycle=math.nan if inputs is None else inputs.get("plc_cycle", math.nan),
            heartbeat_echo=math.nan if inputs is None else inputs.get("heartbeat_echo", math.nan),
            heartbeat=self.heartbeat,
            link=reading.link_down is None,
            written=written,
            fuel_cmd_v=math.nan if cmd is None else cmd[0],
            air_cmd_v=math.nan if cmd is None else cmd[1],
            ctrl_fuel_cmd_v=math.nan if out is None else out.fuel_cmd_v,
            ctrl_air_cmd_v=math.nan if out is None else out.air_cmd_v,
            limited=",".join(limited + list(out.limited if out else ())),
            alarms=",".join(sorted(self._alarms)),
            lateness_s=lateness,
            duration_s=t_end - t_start,
            overruns=self.overruns,
            skipped=self.skipped,
            reconnects=self.reconnects,
            **self.fb.counters(),
            fuel_ref_lpm=self._last_ref,
            residuals=self.quality.residuals(),
            components={} if out is None else dict(out.components),
        )
        rec = tick.row()
        self.k += 1
        self.last_tick = tick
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

    def _assemble(self, found: list[Alarms], write_alarms: Alarms, reading: Reading) -> Alarms:
        """One tick's alarms: what the stages before the write found (in stage order), the fallback
        state's own alarms worded from them, ``waiting``, the write's, the historian's."""
        alarms: Alarms = {}
        for stage in found:
            alarms.update(stage)
        alarms.update(self.fb.state_alarms(alarms))
        if self.cmd is None and reading.link_down is None:
            alarms.setdefault("waiting", "waiting for the PLC's holding registers")
        alarms.update(write_alarms)
        hist_fault = getattr(self.historian, "fault", None)
        if hist_fault:  # one alarm while the historian cannot write (it queues and retries by itself)
            alarms["historian"] = hist_fault
        return alarms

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
            if self.ops.modes[ch] == "manual" and ch not in self.ops.manual_v:
                self.ops.manual_v[ch] = self.cmd[CHANNELS.index(ch)]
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
                **self.fb.counters(),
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
                if self.ops.modes["fuel"] == "manual" and self.cmd is not None:
                    # a manual fuel voltage set before (or during) the lockout is not re-applied as a
                    # step: manual restarts from what the pump has (0 V); the operator raises it again
                    self.ops.manual_v["fuel"] = self.cmd[0]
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
                SetpointStore._write_text(self.lockout_path, f"safe state entered: {reason}\n")
        except OSError as exc:
            self.log.error("lockout marker not updated", marker=str(self.lockout_path), error=str(exc))

    def _control_sp(self, meas: Measurements) -> Setpoints:
        """The setpoints the controller gets: the operator's, except while fuel is being re-admitted after
        a safe state, when the fuel reference starts at the measured flow and rises at
        ``fallback.resume_ramp_lpm_per_s``, never above what the measured air burns at afr_min."""
        if self._ramp_ref is None:
            return self.ops.sp
        air_allows = kg_s_to_lpm(max(0.0, meas.air_kg_s) / self.afr_min, self.density)  # L/min
        target = min(self.ops.sp.fuel_lpm, air_allows)
        ref = self._ramp_ref = min(self._ramp_ref, target)  # a later rise of the air never steps it
        if ref >= self.ops.sp.fuel_lpm - 1e-9:
            self._ramp_ref = None  # the ramp has reached the operator's setpoint: done
            return self.ops.sp
        return Setpoints(fuel_lpm=ref, air_kg_s=self.ops.sp.air_kg_s, afr=self.ops.sp.afr)

    def _step(self, meas: Measurements) -> ControlOutput:
        if self._reinit_pending:
            assert self.cmd is not None
            self.controller.initialise(self._control_sp(meas), meas, self.cmd[0], self.cmd[1])
            self._reinit_pending = False
        ops = self.ops
        manual = {ch: ops.manual_v[ch] for ch in CHANNELS if ops.modes[ch] == "manual" and ch in ops.manual_v}
        if self._ramp_ref is not None:
            self._ramp_ref += self.cfg.fallback.resume_ramp_lpm_per_s * self.period_s
        sp = self._control_sp(meas)
        self._last_ref = sp.fuel_lpm
        out = self.controller.step(sp, meas, self.period_s, manual=manual or None)
        if not (math.isfinite(out.fuel_cmd_v) and math.isfinite(out.air_cmd_v)):
            raise ValueError(f"non-finite command ({out.fuel_cmd_v!r}, {out.air_cmd_v!r})")
        return out

    def _update_alarms(self, alarms: dict[str, str]) -> None:
        """Alarms as state transitions: log raised / cleared once, with the reason."""
        # in the alarms' own (stage) order, not a set's: a set of strings iterates in hash order, which
        # changes from process to process, and the HIL event lists came out in a different order per run
        for key in [k for k in alarms if k not in self._alarms]:
            self.log.warning("alarm raised", alarm=key, reason=alarms[key], tick=self.k)
        for key in [k for k in self._alarms if k not in alarms]:
            self.log.info("alarm cleared", alarm=key, tick=self.k)
        self._alarms = dict(alarms)
