"""The daemon's fallback as a pure state machine: no I/O, no clock, no Modbus.

Each tick the loop condenses what it saw into a :class:`Verdict` and calls :meth:`Fallback.step`; the
:class:`Decision` says which state the daemon is in and what the outputs must be:

* ``outputs="none"``: nothing is written (``start``: the actuators' commands are not known yet);
* ``"control"``: the controller steps (``normal``); ``ramp`` is True on the tick fuel is re-admitted
  after a safe state (the loop then raises the fuel reference at a bounded rate from the measured flow);
* ``"hold"``: the controller is frozen, fuel held (capped by the last good air), air valve held still
  (0 V, or the learnt balance of an input disturbance that would close it at 0 V: lastline.py);
* ``"safe"``: the configured safe commands (fuel 0 V, air 0 V), whatever the controller would say.

States and transitions (reliability-and-safety.md §1: a fuel cut is a flame-out, re-admitting fuel a
re-light decision):

========= ======================================================== ======================================
state     entered when                                             left when
========= ======================================================== ======================================
start     the daemon starts; actuators unknown                     the holding registers are read: a good
                                                                   tick -> normal (bumpless), else hold
normal    start, hold recovered, resume / bounded auto-recovery    any bad tick -> hold; a PLC trip, a
                                                                   foreign writer or a fuel cut by the
                                                                   PLC -> safe at once
hold      a bad tick in normal                                     ``recover_ticks`` good ticks -> normal
                                                                   (by itself: fuel was never cut);
                                                                   more than ``hold_ticks`` bad ticks
                                                                   (unless the PLC is in local) -> safe
safe      hold ran out, PLC trip, foreign writer, PLC fuel cut     the fault is gone: lockout, or with
                                                                   ``auto_recover`` and budget left,
                                                                   ``recover_ticks`` good -> normal (ramp)
lockout   the fault that caused the safe state is gone             only an accepted operator resume
                                                                   (``shsts-rt set resume``) -> normal
                                                                   (ramp). Faults during lockout keep it
========= ======================================================== ======================================

``auto_recover`` (default off; never after a foreign writer) is bounded: at most ``max_auto_recoveries``
per ``window_s`` seconds (of loop time); once used up, the next safe state ends in lockout. A resume is
validated against the last verdict (:meth:`Fallback.resume_refusal`): link up, inputs good, PLC not
tripped, not in local, and no foreign writer seen for ``foreign_quiet_ticks`` ticks.

Counters: ``trips`` (entries into safe), ``lockouts`` (entries into lockout), ``resumes`` (operator
re-admissions executed), ``auto_recoveries``.
"""

from __future__ import annotations

from collections import deque
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Literal

from .config import FallbackSection

State = Literal["start", "normal", "hold", "safe", "lockout"]
Outputs = Literal["none", "control", "hold", "safe"]


@dataclass(frozen=True)
class Verdict:
    """What one tick saw. ``known``: the actuators' present commands are known (holding registers read)."""

    known: bool = True
    link_up: bool = True
    inputs_good: bool = True
    plc_tripped: bool = False
    plc_local: bool = False
    write_refused: bool = False
    foreign_writer: bool = False
    plc_fuel_cut: bool = False  # the PLC holds a fuel cut this daemon did not command (PLC restart)
    reason: str = ""

    @property
    def good(self) -> bool:
        return (
            self.link_up
            and self.inputs_good
            and not self.plc_tripped
            and not self.plc_local
            and not self.write_refused
            and not self.foreign_writer
            and not self.plc_fuel_cut
        )

    @property
    def cuts_fuel(self) -> bool:
        """Faults that go to the safe state at once (no hold)."""
        return self.plc_tripped or self.foreign_writer or self.plc_fuel_cut


@dataclass(frozen=True)
class Decision:
    state: State
    outputs: Outputs
    changed: bool = False
    reason: str = ""
    ramp: bool = False  # fuel is re-admitted this tick: start the bounded fuel-reference ramp
    event: str | None = None  # "trip" | "lockout" | "resume" | "auto_recovery" | "recover" | None


# which of a tick's alarms names the cause of a hold or a safe state (the first present wins)
REASON_ORDER = (
    "foreign_writer",
    "plc_fuel_cut",
    "link_down",
    "plc_watchdog_tripped",
    "plc_local",
    "fuel_bad",
    "air_bad",
    "controller_error",
)


def first_reason(alarms: Mapping[str, str]) -> str:
    """The sentence of the alarm that best names why the outputs are forced (:data:`REASON_ORDER`),
    else the first alarm's, else ``"unknown"``."""
    for key in REASON_ORDER:
        if key in alarms:
            return alarms[key]
    return next(iter(alarms.values()), "unknown")


OUTPUTS: dict[State, Outputs] = {
    "start": "none",
    "normal": "control",
    "hold": "hold",
    "safe": "safe",
    "lockout": "safe",
}


class Fallback:
    def __init__(self, cfg: FallbackSection, state: State = "start") -> None:
        self.cfg = cfg
        self.state: State = state
        self.bad_ticks = 0
        self.good_ticks = 0
        self.resume_pending = False
        self.trips = 0
        self.lockouts = 0
        self.resumes = 0
        self.auto_recoveries = 0
        self._auto_times: deque[float] = deque()
        self._ticks_since_foreign: int | None = None  # None: no foreign writer seen since the last resume
        self.last: Verdict | None = None

    # ------------------------------------------------------------------------------------------------
    def auto_budget(self, t: float) -> int:
        """Automatic recoveries still allowed at time ``t`` (0 when auto_recover is off)."""
        if not self.cfg.auto_recover:
            return 0
        while self._auto_times and t - self._auto_times[0] >= self.cfg.window_s:
            self._auto_times.popleft()
        return max(0, self.cfg.max_auto_recoveries - len(self._auto_times))

    def resume_refusal(self) -> str | None:
        """None if an operator resume is acceptable now, else one sentence saying why not."""
        v = self.last
        if self.state not in ("safe", "lockout"):
            return f"nothing to resume: the daemon is in {self.state}, not in its safe state or lockout"
        if v is None or not v.link_up:
            return "the PLC link is down"
        if v.plc_tripped:
            return "the PLC watchdog is tripped: send `shsts-rt set reset plc` first"
        if v.plc_local:
            return "the PLC is in local/manual"
        if v.foreign_writer or (
            self._ticks_since_foreign is not None and self._ticks_since_foreign < self.cfg.foreign_quiet_ticks
        ):
            return (
                "another Modbus client wrote the PLC's command registers within the last "
                f"{self.cfg.foreign_quiet_ticks} ticks (foreign_writer)"
            )
        if v.write_refused:
            return "the PLC refuses this daemon's writes"
        if not v.inputs_good:
            return "the flow measurements are not GOOD" + (f" ({v.reason})" if v.reason else "")
        return None

    def request_resume(self) -> str | None:
        """Validate and arm an operator resume (executed on the next good tick); the refusal, or None."""
        why = self.resume_refusal()
        if why is None:
            self.resume_pending = True
        return why

    def counters(self) -> dict[str, int]:
        """The four counters, in the order the record, the log and ``status`` show them."""
        return {
            "trips": self.trips,
            "lockouts": self.lockouts,
            "resumes": self.resumes,
            "auto_recoveries": self.auto_recoveries,
        }

    @property
    def foreign_latched(self) -> bool:
        """A foreign writer was seen since the last accepted resume."""
        return self._ticks_since_foreign is not None

    def state_alarms(self, found: Mapping[str, str]) -> dict[str, str]:
        """The alarms the present state itself raises, worded from the tick's other alarms ``found``:
        ``lockout`` (with why a resume would be refused now), ``fallback_hold`` / ``fallback_safe`` (with
        the first reason). A key already in ``found`` is not repeated."""
        out: dict[str, str] = {}
        if self.state == "lockout" and "lockout" not in found:
            out["lockout"] = "fuel cut until `shsts-rt set resume`: " + (self.resume_refusal() or "ready")
        key = {"hold": "fallback_hold", "safe": "fallback_safe"}.get(self.state)
        if key is not None and key not in found:
            what = "outputs held: " if self.state == "hold" else "safe state commanded: "
            out[key] = what + first_reason({**found, **out})
        return out

    # ------------------------------------------------------------------------------------------------
    def step(self, v: Verdict, t: float) -> Decision:
        """One tick: the new state and what the outputs must be. ``t``: loop time in seconds."""
        self.last = v
        if self.resume_pending and not v.good:
            self.resume_pending = False  # a resume is for the next tick only: a new fault drops it
        if v.foreign_writer:
            self._ticks_since_foreign = 0
        elif self._ticks_since_foreign is not None:
            self._ticks_since_foreign += 1
        if v.good:
            self.good_ticks += 1
            self.bad_ticks = 0
        else:
            self.good_ticks = 0
            self.bad_ticks += 1
        if not v.known:
            return self._stay()
        s = self.state
        if s == "start":
            if v.cuts_fuel:
                return self._to("safe", v.reason, "trip")
            if v.good:
                return self._to("normal", "start")
            self.bad_ticks = 1
            return self._to("hold", v.reason or "bad inputs at start")
        if s == "normal":
            if v.cuts_fuel:
                return self._to("safe", v.reason, "trip")
            if not v.good:
                self.bad_ticks = 1
                return self._to("hold", v.reason)
            return self._stay()
        if s == "hold":
            if v.cuts_fuel:
                return self._to("safe", v.reason, "trip")
            if v.good:
                if self.good_ticks >= self.cfg.recover_ticks:
                    return self._to("normal", "inputs good again", "recover")
                return self._stay()
            if self.bad_ticks > self.cfg.hold_ticks and not v.plc_local:
                return self._to(
                    "safe", f"still bad after {self.cfg.hold_ticks} held ticks: {v.reason}", "trip"
                )
            return self._stay()
        if s == "safe":
            if not v.good:
                return self._stay()
            if self.resume_pending:
                return self._readmit("operator resume", "resume")
            if self.auto_budget(t) > 0 and not self.foreign_latched:  # a second master: always lockout
                if self.good_ticks >= self.cfg.recover_ticks:
                    self._auto_times.append(t)
                    return self._readmit("inputs good again (automatic recovery)", "auto_recovery")
                return self._stay()
            why = (
                "fault cleared; fuel stays cut until `shsts-rt set resume`"
                if not self.cfg.auto_recover
                else f"fault cleared; {self.cfg.max_auto_recoveries} automatic recoveries used in "
                f"{self.cfg.window_s:g} s: fuel stays cut until `shsts-rt set resume`"
            )
            return self._to("lockout", why, "lockout")
        # lockout
        if self.resume_pending and v.good:
            return self._readmit("operator resume", "resume")
        return self._stay()

    def controller_failed(self, reason: str) -> Decision:
        """The controller raised or gave a non-finite command in ``normal``: hold (then safe as usual)."""
        self.bad_ticks = 1
        self.good_ticks = 0
        return self._to("hold", reason)

    # ------------------------------------------------------------------------------------------------
    def _readmit(self, why: str, event: str) -> Decision:
        self.resume_pending = False
        self._ticks_since_foreign = None
        if event == "resume":
            self.resumes += 1
        else:
            self.auto_recoveries += 1
        d = self._to("normal", why, event)
        return Decision(d.state, d.outputs, d.changed, d.reason, ramp=True, event=event)

    def _stay(self) -> Decision:
        return Decision(self.state, OUTPUTS[self.state])

    def _to(self, state: State, why: str, event: str | None = None) -> Decision:
        changed = state != self.state
        if changed:
            if state == "safe":
                self.trips += 1
                self.resume_pending = False  # an earlier request must not release a new safe state
            elif state == "lockout":
                self.lockouts += 1
            if state in ("hold", "safe", "lockout"):
                self.good_ticks = 0
            if state == "normal":
                self.good_ticks = 0
                self.bad_ticks = 0
            self.state = state
        return Decision(state, OUTPUTS[state], changed, why, event=event if changed else None)
