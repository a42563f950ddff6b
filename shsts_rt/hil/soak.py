"""``shsts-rt hil soak --ticks N [--seed S] --out DIR``: a long lockstep run of the shipping daemon loop
against the emulator over loopback Modbus/TCP, with a random fault schedule drawn from the seed.

What runs (the same code as on the rig, only time is driven):

* the rig of :func:`shsts_rt.sim.rig.build_rig` with ``transport="proxy"``: the lockstep emulator
  (:class:`~shsts_rt.sim.emulator.server.Emulator` + ``PlcCore`` + the plant) on 127.0.0.1, an ephemeral
  port; in front of it a :class:`~shsts_rt.sim.faults.FaultProxy` (loopback only) that injects the network
  faults the emulator cannot: RST in the middle of a request, truncated frames, wrong reply types and
  lengths, and *late answers re-stamped with the next request's transaction id* (pymodbus-3.16.md P8,
  the worst case: a stale reply that the client's TID check cannot tell from the real one);
* the daemon's :class:`~shsts_rt.daemon.loop.ControlLoop` with the real NSMPC, a
  :class:`~shsts_rt.clock.FakeClock`, the real :class:`~shsts_rt.io.modbus.ModbusPort` (to the proxy) and
  the real SQLite historian. Ticks are driven one by one with ``ControlLoop.tick()`` so the fault schedule
  is applied between ticks.

Fault classes (``FAULT_CLASSES``; the link and PLC classes are faults of the one vocabulary of
:mod:`shsts_rt.sim.faults` (``LINK_CLASSES``), which the HIL scenarios use too; each injection picks its
duration and parameters from the seeded RNG; classes are drawn as shuffled rounds, so every class occurs
once every ``len(FAULT_CLASSES)`` injections):

========================  =====================================================================
class                     injection
========================  =====================================================================
conn_refused              the proxy's listener goes away: every connect is refused
conn_reset                the proxy answers the next request(s) with a TCP RST (SO_LINGER 0)
silent_peer               the emulator accepts and swallows every request, answers nothing
delay_timeout             the emulator answers only after 2 x the client timeout
late_answer               the proxy holds a reply past the timeout and delivers it, re-stamped with
                          the transaction id of the next request on that connection (P8)
truncated_frame           the proxy forwards half a reply frame, then closes
wrong_reply               the proxy rewrites a reply's function code or drops a register
exception_read            Modbus exception 4 / 6 / 11 on FC4
exception_write           Modbus exception 4 / 6 on FC16
plc_reboot                the emulator restarts with its registers lost (holding image zero)
watchdog_trip             plant time passes without a heartbeat: the PLC watchdog trips; after the
                          fault the soak sends the operator reset (the daemon never resets by itself)
stuck                     fuel or air reading frozen while the operator moves the setpoint
drift                     a ramp added to a reading (L/min or kg/s per tick)
offset                    a constant added to a reading
spike                     a one-scan jump faster than the configured plausible rate
nan                       NaN or +inf reading
out_of_range              a reading beyond the flowmeter span
noise_burst               large Gaussian noise on a reading for a few ticks
bad_operator_command      malformed / out-of-range operator requests to the operator handler
plc_restart_warm          the emulator restarts keeping its registers (connections drop, nothing lost)
plc_outage_cold           the emulator is gone for 4-8 ticks (hold, then the safe state), then comes back
                          rebooted (registers zero): lockout until the soak's operator sends `set resume`
second_writer             a second daemon (its own ControlLoop and ModbusPort) runs against the same PLC
                          for 3-8 ticks: foreign_writer, safe, lockout; resumed once it has gone
operator_flood            300 idle connections to the real operator socket (the cap refuses them)
disk_full                 the historian's database is capped at its present size for 3-40 ticks
========================  =====================================================================

``DIR/soak.json`` keys (issue 6): ``ticks``, ``faults_injected`` (by class), ``crashes``,
``rss_growth_mb`` (VmRSS at the end minus after warm-up), ``historian_rows``, ``missing_records`` (ticks
with no historian row), ``worst_tick_ms`` (wall time of the slowest tick, including ticks that wait out a
request timeout). Extra keys: ``by_class`` (per class: injected, detected, worst/mean ticks to detect and
to recover); ``stale_replies_accepted`` (ticks whose recorded measurement is neither the PLC's image at
the start of the tick nor one it served during the tick; must be 0); ``late_writes_landed`` (ticks that
read a fresh image because an FC16 the client had timed out on was executed by the PLC meanwhile);
``write_violations`` (FC16 writes outside the mapped holding block or out of range; must be 0);
``function_codes`` (every function code the daemon sent); ``operator_violations`` (malformed operator
requests that changed something; must be 0); ``rich_ticks`` (ticks with the *actual* AFR below the
envelope minimum), ``rich_ticks_by_class`` and ``worst_actual_afr_by_class`` (attributed to the fault
active, or removed <= 30 ticks before; "no fault" otherwise); ``ticks_per_s``; ``worst_fault_free_tick_ms``.

Decisions:

* The soak uses ``plc.timeout_s = 0.05`` (loopback answers in < 1 ms, so 50x margin): every silent or late
  tick costs one timeout of wall time, and 0.15 s would triple the soak's wall time for nothing.
* Ticks to detect count from the first tick after the injection (a sensor fault changes the PLC's input
  image at the next PLC scan, i.e. during that tick's write, so it is read one tick later: sensor classes
  include that one scan). A fault counts as detected when a tick shows it: link down, a BAD quality flag,
  the loop not in ``normal``, or any alarm. Ticks to recover count from the tick the fault was removed to
  the first tick back in ``normal`` with GOOD inputs and the link up.
* ``drift`` and ``offset`` within the flowmeter span are seen only by the residual monitor
  (``quality.ResidualMonitor``), and only beyond its limits: the soak's fuel offsets (+-0.5 L/min) and fuel
  ramps are caught, its air offsets (+-0.05 kg/s, below the 0.1 kg/s limit) and short air ramps are not.
  The soak reports the detection rate per class honestly instead of hiding the misses.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import csv
import dataclasses
import gc
import json
import math
import random
import sqlite3
import sys
import time
import traceback
from collections import Counter, deque
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from ..daemon.logsetup import LevelMethods
from ..progress import ProgressBar
from ..sim.faults import LINK_FAULTS, clear_fault, start_fault
from ..units import kg_s_to_lpm, lpm_to_kg_s

# ============================================================================ the soak
FAULT_CLASSES = (
    "conn_refused",
    "conn_reset",
    "silent_peer",
    "delay_timeout",
    "late_answer",
    "truncated_frame",
    "wrong_reply",
    "exception_read",
    "exception_write",
    "plc_reboot",
    "watchdog_trip",
    "stuck",
    "drift",
    "offset",
    "spike",
    "nan",
    "out_of_range",
    "noise_burst",
    "bad_operator_command",
    # issue 12
    "plc_restart_warm",
    "plc_outage_cold",
    "second_writer",
    "operator_flood",
    "disk_full",
)
SOAK_TIMEOUT_S = 0.05
# the soak's link and PLC classes in the one fault vocabulary (shsts_rt.sim.faults): class -> (fault, value,
# fc); the fc, the exception code and the reply mode are drawn per injection (Soak._inject)
LINK_CLASSES: dict[str, tuple[str, float | None, int | None]] = {
    "conn_refused": ("refuse", None, None),
    "conn_reset": ("reset", None, None),
    "silent_peer": ("silent", None, None),
    "delay_timeout": ("delay", 2 * SOAK_TIMEOUT_S, None),
    "late_answer": ("stale", None, None),
    "truncated_frame": ("truncate", None, None),
    "wrong_reply": ("wrong_fc", None, 4),
    "exception_read": ("exception", None, 4),
    "exception_write": ("exception", None, 16),
    "plc_reboot": ("reboot", None, None),
    "plc_restart_warm": ("restart", None, None),
    "plc_outage_cold": ("outage", None, None),
}
FUEL_068 = kg_s_to_lpm(0.068, 0.78)  # 0.068 kg/s of kerosene at 780 kg/m3 = 5.2308 L/min (paper Fig. 6)

BAD_OPERATOR_REQUESTS: tuple[bytes, ...] = (
    b"garbage\n",
    b"\xff\xfe\x00\x01binary\n",
    b"[1, 2, 3]\n",
    b"42\n",
    b'{"cmd": "shutdown"}\n',
    b'{"cmd": "set", "what": "fuel", "value": "1e309", "unit": "L/min"}\n',
    b'{"cmd": "set", "what": "fuel", "value": "nan", "unit": "L/min"}\n',
    b'{"cmd": "set", "what": "fuel", "value": "-3", "unit": "L/min"}\n',
    b'{"cmd": "set", "what": "fuel", "value": "500", "unit": "L/min"}\n',
    b'{"cmd": "set", "what": "fuel", "value": "5.3", "unit": "furlongs/fortnight"}\n',
    b'{"cmd": "set", "what": "air", "value": "1.0", "unit": "L/min"}\n',
    b'{"cmd": "set", "what": "afr", "value": "3"}\n',
    b'{"cmd": "set", "what": "afr", "value": "14.7", "unit": "kg/s"}\n',
    b'{"cmd": "set", "what": "oxygen", "value": "1"}\n',
    b'{"cmd": "set", "what": "fuel", "value": [1, 2]}\n',
    b'{"cmd": "set", "what": "mode", "value": "manual", "unit": "fuel", "voltage": "high"}\n',
    b'{"cmd": "set", "what": "mode", "value": "manual", "unit": "fuel", "voltage": 99}\n',
    b'{"cmd": "set", "what": "mode", "value": "turbo", "unit": "fuel"}\n',
    b"{" + b'"a": ' * 200 + b"1" + b"}" * 200 + b"\n",
)


@dataclass
class Injection:
    cls: str
    start: int  # first tick after the injection
    end: int = -1  # tick at which the fault was removed (-1: still active)
    params: dict[str, Any] = field(default_factory=dict)
    detect_tick: int | None = None
    recover_tick: int | None = None
    link: tuple[str, int | None] | None = None  # (fault name, function code) of a link class


class SoakLog(LevelMethods):
    """A duck-typed logger for the ControlLoop (info/warning/error/debug(event, **kw)): JSON lines to a file,
    events counted by name."""

    def __init__(self, path: Path) -> None:
        self._f = open(path, "w", encoding="utf-8")  # noqa: SIM115 - closed by close()
        self.counts: Counter[str] = Counter()

    def _emit(self, level: str, event: str, **kw: Any) -> None:
        self.counts[event] += 1
        self._f.write(json.dumps({"level": level, "event": event, **kw}, default=str) + "\n")

    def close(self) -> None:
        self._f.close()


def rss_mb() -> float:
    """Resident set size of this process in MB (VmRSS from /proc/self/status; ru_maxrss elsewhere)."""
    try:
        with open("/proc/self/status", encoding="ascii") as f:
            for line in f:
                if line.startswith("VmRSS:"):
                    return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    import resource

    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def _triple(fuel: float, air: float, cycle: float) -> tuple[str, str, str]:
    """A reading as comparable text (NaN equals NaN)."""
    return (repr(float(fuel)), repr(float(air)), repr(float(cycle)))


def _marked(rec: dict[str, Any]) -> bool:
    """The tick shows something wrong: link down, BAD input, not in normal, or an alarm."""
    return (
        not rec["link"]
        or rec["q_fuel"] != "GOOD"
        or rec["q_air"] != "GOOD"
        or rec["state"] != "normal"
        or bool(rec["alarms"])
    )


def _healthy(rec: dict[str, Any]) -> bool:
    return rec["link"] and rec["state"] == "normal" and rec["q_fuel"] == "GOOD" and rec["q_air"] == "GOOD"


class Soak:
    """One soak run; ``await Soak(...).run()`` returns the soak.json dictionary."""

    def __init__(
        self, ticks: int, seed: int, out: Path, *, gap: tuple[int, int] = (25, 70), progress: bool = False
    ) -> None:
        self.ticks = ticks
        self.seed = seed
        self.out = out
        self.rng = random.Random(seed)
        self.gap = gap
        self.progress = progress
        self.injections: list[Injection] = []
        self.active: Injection | None = None
        self._round: list[str] = []
        self.crashes = 0
        self.stale_accepted = 0
        self.write_violations = 0
        self.operator_violations = 0
        self.operator_resumes = 0
        self._second: Any = None  # the second daemon of a second_writer injection
        self._second_log: Any = None
        self._server: Any = None  # the real operator socket (operator_flood)
        self._flood_conns: list[Any] = []
        self._refused0 = 0
        self.rich_ticks = 0
        self.rich_by_class: Counter[str] = Counter()  # rich ticks by the fault active (or <= 30 ticks ago)
        self.worst_afr: dict[str, float] = {}  # lowest actual AFR by the same attribution
        self.worst_tick_s = 0.0
        self.worst_clean_tick_s = 0.0
        self.k = 0
        self._reconnects = 0
        self.stale_samples: list[dict[str, Any]] = []
        self.late_writes_landed = 0
        self._served: deque[tuple[int, tuple[str, str, str]]] = deque(maxlen=64)  # FC4 images served
        self._seq = 0
        self._seq0 = 0

    # -- wiring ------------------------------------------------------------------------------------------
    def _instrument(self, core: Any) -> None:
        """Watch every FC16 that reaches the PLC (test instrumentation, not a mock: the real PlcCore runs)."""
        regmap = core.regmap
        write_holding, read_inputs = core.write_holding, core.read_inputs

        def served() -> list[int]:
            image = read_inputs()
            v = regmap.decode_inputs(list(image))
            self._seq += 1
            self._served.append((self._seq, _triple(v["fuel_flow"], v["air_flow"], v["plc_cycle"])))
            return image

        def written(address: int, values: list[int]) -> int | None:
            wrong_block = address != regmap.holding_start or len(values) != regmap.holding_count
            if wrong_block or regmap.holding_violations(regmap.decode_holding(list(values))):
                self.write_violations += 1
            return write_holding(address, values)

        core.write_holding = written
        core.read_inputs = served

    def _mark_historian(self, rig: Any) -> None:
        """Every historian row also carries the injected fault active at that tick (``soak_fault``, empty
        when none) and the plant's actual flows after the tick's write (``plant_fuel_lpm``,
        ``plant_air_kg_s``): the soak's record says what was done to the daemon, beside what it saw."""
        hist = rig.historian
        if hist is None:
            return
        record = hist.record
        plant = rig.core.plant

        def marked(row: dict[str, Any]) -> None:
            fuel, air = plant.actual()
            fault = self.active.cls if self.active is not None else ""
            record({**row, "soak_fault": fault, "plant_fuel_lpm": fuel, "plant_air_kg_s": air})

        hist.record = marked

    def _next_class(self) -> str:
        if not self._round:
            self._round = list(FAULT_CLASSES)
            self.rng.shuffle(self._round)
        return self._round.pop()

    # -- injection -------------------------------------------------------------------------------------------
    async def _inject(self, cls: str, rig: Any) -> Injection:
        r = self.rng
        core, loop = rig.core, rig.loop
        inj = Injection(cls, self.k)
        ch = r.choice(("fuel", "air"))
        p = inj.params
        dur = r.randint(1, 6)
        if cls in LINK_CLASSES:
            fault, value, fc = LINK_CLASSES[cls]
            if cls == "conn_reset":
                p["fc"] = fc = r.choice((4, 16, None))
            elif cls in ("late_answer", "truncated_frame"):
                p["fc"] = fc = r.choice((4, 16))
            elif cls == "wrong_reply":
                p["mode"] = fault = r.choice(("wrong_fc", "short_reply"))
            elif cls == "exception_read":
                p["code"] = value = r.choice((4, 6, 11))
            elif cls == "exception_write":
                p["code"] = value = r.choice((4, 6))
            inj.link = (fault, fc)
            await start_fault(rig, fault, value=value, fc=fc)
            if LINK_FAULTS[fault].momentary:
                dur = 0
            elif cls == "plc_outage_cold":
                dur = r.randint(loop.cfg.fallback.hold_ticks + 1, loop.cfg.fallback.hold_ticks + 5)
        elif cls == "watchdog_trip":
            core.advance(core.watchdog_s + 0.5)
            core.refresh_inputs()
        elif cls == "stuck":
            setattr(core.faults, ch, "freeze")
            dur = r.randint(8, 14)
            self._move_setpoint(loop, ch, big=True)
        elif cls == "drift":
            p["rate"] = r.choice((-1, 1)) * (0.05 if ch == "fuel" else 0.005)
            dur = r.randint(10, 30)
        elif cls == "offset":
            p["value"] = r.choice((-1, 1)) * (0.5 if ch == "fuel" else 0.05)
            setattr(core.faults, f"{ch}_offset", p["value"])
            dur = r.randint(5, 15)
        elif cls == "spike":
            p["value"] = r.uniform(16.0, 19.0) if ch == "fuel" else r.uniform(1.6, 1.9)
            setattr(core.faults, f"{ch}_spike", p["value"])
            dur = 1
        elif cls == "nan":
            setattr(core.faults, ch, r.choice(("nan", "inf")))
        elif cls == "out_of_range":
            p["value"] = 40.0 if ch == "fuel" else 5.0
            setattr(core.faults, f"{ch}_offset", p["value"])
        elif cls == "noise_burst":
            p["sigma"] = 8.0 if ch == "fuel" else 0.8
            dur = r.randint(3, 8)
        elif cls == "bad_operator_command":
            if self._bad_operator(rig):  # every request refused, nothing changed: detected at once
                inj.detect_tick = self.k
            dur = 0
        elif cls == "second_writer":
            self._second = self._second_daemon(rig)
            dur = r.randint(3, 8)
        elif cls == "operator_flood":
            await self._flood(300)
            if self._server is not None and self._server.refused > self._refused0:
                inj.detect_tick = self.k  # refused by the cap: seen at once
            dur = r.randint(2, 5)
        elif cls == "disk_full":
            hist = rig.historian
            pages = int(hist.db.execute("PRAGMA page_count").fetchone()[0])
            page = int(hist.db.execute("PRAGMA page_size").fetchone()[0])
            hist.set_max_size_mb(pages * page / (1 << 20))
            dur = r.randint(3, 40)
        p["channel"] = ch
        p["ticks"] = dur
        return inj

    async def _clear(self, inj: Injection, rig: Any) -> None:
        core, loop = rig.core, rig.loop
        ch = inj.params["channel"]
        cls = inj.cls
        if inj.link is not None:
            await clear_fault(rig, inj.link[0], fc=inj.link[1])
        elif cls == "watchdog_trip":
            loop.ops.request_reset()  # the operator's reset: the daemon never resets a trip by itself
        elif cls == "second_writer":
            if self._second is not None:
                self._second.port.close()
                self._second = None
        elif cls == "operator_flood":
            for _, w in self._flood_conns:
                w.close()
            self._flood_conns.clear()
        elif cls == "disk_full":
            rig.historian.set_max_size_mb(0)
        elif cls in ("stuck", "nan"):
            setattr(core.faults, ch, None)
        elif cls in ("drift", "offset", "out_of_range", "noise_burst", "spike"):
            setattr(core.faults, f"{ch}_offset", 0.0)
            setattr(core.faults, f"{ch}_spike", 0.0)
        inj.end = self.k

    def _per_tick(self, inj: Injection, rig: Any) -> None:
        """Faults that change every tick (drift ramp, noise burst)."""
        ch = inj.params["channel"]
        if inj.cls == "drift":
            n = self.k - inj.start + 1
            setattr(rig.core.faults, f"{ch}_offset", inj.params["rate"] * n)
        elif inj.cls == "noise_burst":
            setattr(rig.core.faults, f"{ch}_offset", self.rng.gauss(0.0, inj.params["sigma"]))

    def _second_daemon(self, rig: Any) -> Any:
        """A second daemon on the same PLC (straight to the emulator, not through the proxy)."""
        from ..clock import FakeClock
        from ..control import build_controller
        from ..daemon.loop import ControlLoop
        from ..io.modbus import ModbusPort

        cfg = rig.loop.cfg
        port = ModbusPort(rig.core.regmap, "127.0.0.1", rig.emu.port, timeout_s=SOAK_TIMEOUT_S)
        return ControlLoop(
            cfg,
            port,
            build_controller(cfg.control, "nsmpc"),
            FakeClock(0.0),
            setpoints=rig.store.load(),
            regmap=rig.core.regmap,
            log=self._second_log,
        )

    async def _flood(self, n: int) -> None:
        if self._server is None:
            return
        self._refused0 = self._server.refused
        for _ in range(n):
            try:
                self._flood_conns.append(await asyncio.open_unix_connection(str(self._server.path)))
            except OSError:
                break
        await asyncio.sleep(0)

    def _move_setpoint(self, loop: Any, ch: str, big: bool = False) -> None:
        """A valid operator setpoint change on the ratio line (AFR 14.7), so commands move."""
        from ..daemon.config import envelope

        sp = loop.ops.sp
        fuel = min(max(sp.fuel_lpm + self.rng.choice((-1, 1)) * (0.8 if big else 0.4), 4.0), 6.0)
        air = lpm_to_kg_s(fuel, envelope(loop.cfg)[1]) * 14.7
        loop.ops.set_setpoints(fuel_lpm=fuel, air_kg_s=air, source="soak")

    def _bad_operator(self, rig: Any) -> bool:
        from ..daemon.operator import OperatorServer

        server = OperatorServer(rig.loop, self.out / "unused.sock")
        loop = rig.loop
        before = (loop.ops.sp, dict(loop.ops.modes), dict(loop.ops.manual_v), rig.store.path.read_bytes())
        ok = True
        for line in self.rng.sample(BAD_OPERATOR_REQUESTS, 4):
            reply = server.handle_line(line)
            after = (loop.ops.sp, dict(loop.ops.modes), dict(loop.ops.manual_v), rig.store.path.read_bytes())
            if reply.get("ok") or after != before:
                self.operator_violations += 1
                ok = False
        return ok

    # -- bookkeeping ---------------------------------------------------------------------------------------
    def _observe(
        self, rec: dict[str, Any], before: dict[str, float], rig: Any, afr_min: float, density: float
    ) -> None:
        """Per-tick checks. ``before``: the PLC's input image at the start of the tick.

        A tick with the link up must have recorded the image the PLC held when the tick started, or one
        the PLC served later in that tick (a write that the PLC executed after the client had given up on
        it - a timed-out FC16 still in the PLC's queue - steps the plant while the next tick reconnects:
        that reading is fresh, counted in ``late_writes_landed``). A reading equal to neither is a stale or
        foreign reply taken as current (``stale_replies_accepted``)."""
        if rec["link"]:
            got = _triple(rec["fuel_lpm"], rec["air_kg_s"], rec["plc_cycle"])
            if got != _triple(before["fuel_flow"], before["air_flow"], before["plc_cycle"]):
                later = {img for seq, img in self._served if seq > self._seq0}
                if got in later:
                    self.late_writes_landed += 1
                else:
                    self.stale_accepted += 1
                    if len(self.stale_samples) < 20:
                        last = self.injections[-1] if self.injections else None
                        self.stale_samples.append(
                            {
                                "tick": self.k,
                                "fault": None
                                if last is None
                                else [last.cls, last.start, last.end, last.params],
                                "recorded": list(got),
                                "plc_image": [before["fuel_flow"], before["air_flow"], before["plc_cycle"]],
                            }
                        )
        fuel, air = rig.core.plant.actual()
        fuel_kg_s = lpm_to_kg_s(fuel, density)
        if fuel_kg_s > 0.002:
            last = self.injections[-1] if self.injections else None
            near = last is not None and (last.end < 0 or self.k <= last.end + 30)
            cls = last.cls if near and last is not None else "no fault"
            afr = air / fuel_kg_s
            self.worst_afr[cls] = min(self.worst_afr.get(cls, math.inf), afr)
            if afr < afr_min:
                self.rich_ticks += 1
                self.rich_by_class[cls] += 1
        reconnected = rec["reconnects"] != self._reconnects
        self._reconnects = rec["reconnects"]
        for inj in self.injections[-3:]:
            if (
                inj.detect_tick is None
                and self.k >= inj.start
                and (_marked(rec) or reconnected)
                and (inj.end < 0 or self.k <= inj.end + 3)
            ):
                inj.detect_tick = self.k
            if inj.end >= 0 and inj.recover_tick is None and self.k >= inj.end and _healthy(rec):
                inj.recover_tick = self.k

    # -- the run -------------------------------------------------------------------------------------------
    async def run(self) -> dict[str, Any]:
        from ..daemon.config import envelope, load_daemon_config
        from ..sim.rig import build_rig

        self.out.mkdir(parents=True, exist_ok=True)
        cfg = load_daemon_config()
        cfg = dataclasses.replace(cfg, plc=dataclasses.replace(cfg.plc, timeout_s=SOAK_TIMEOUT_S))
        afr_min, density = envelope(cfg)
        state = self.out / "state"
        # a fresh start in a reused DIR: the old historian and setpoints would change the run
        for pattern in ("historian.sqlite*", "setpoints.yaml*", "unused.sock", "lockout"):
            for old in state.glob(pattern) if state.exists() else ():
                old.unlink()
        log = SoakLog(self.out / "soak.log")
        t_wall0 = time.perf_counter()
        bar = ProgressBar(self.ticks, "soak") if self.progress else None
        warm = min(1000, max(self.ticks // 10, 1))
        rss_warm = rss_end = 0.0
        try:
            async with build_rig(
                state, transport="proxy", settle=(FUEL_068, 1.0), cfg=cfg, log=log, plant_seed=self.seed
            ) as rig:
                rig.loop.on_tick = None  # keep nothing in memory: the historian is the record
                from ..daemon.operator import OperatorServer

                self._second_log = SoakLog(self.out / "soak_second_writer.log")
                sock = self.out / "op.sock"
                self._server = OperatorServer(rig.loop, sock, 0o660)
                try:
                    await self._server.start()
                except OSError as exc:  # e.g. a --out path too long for a Unix socket: no flood class
                    log.warning("operator socket not started, operator_flood is a no-op", error=str(exc))
                    self._server = OperatorServer(rig.loop, sock, 0o660)
                self._instrument(rig.core)
                self._mark_historian(rig)
                T = rig.loop.wall_period_s
                next_fault = self.rng.randint(*self.gap)
                next_setpoint = next_fault // 2
                for k in range(self.ticks):
                    self.k = k
                    inj = self.active
                    if inj is not None and self.k >= inj.start + inj.params["ticks"]:
                        await self._clear(inj, rig)
                        self.active = None
                        next_fault = self.k + self.rng.randint(*self.gap)
                        next_setpoint = self.k + (next_fault - self.k) // 2
                    if self.active is None and self.k == next_fault:
                        self.active = await self._inject(self._next_class(), rig)
                        self.injections.append(self.active)
                    if self.active is None and self.k == next_setpoint and self.rng.random() < 0.5:
                        self._move_setpoint(rig.loop, "fuel")
                    if self.active is not None:
                        self._per_tick(self.active, rig)
                        if self._second is not None:  # the second master ticks too
                            self._second.clock.advance(T)
                            with contextlib.suppress(Exception):
                                await self._second.tick()
                    elif (
                        rig.loop.state == "lockout"
                        and rig.loop.fb.resume_refusal() is None
                        and rig.loop.ops.request_resume().ok
                    ):
                        # the operator re-admits fuel once the fault is gone (the daemon never does
                        # by itself with the default configuration: auto_recoveries stays 0)
                        self.operator_resumes += 1
                    rig.clock.advance(T)
                    before = rig.core.input_values
                    self._seq0 = self._seq
                    t = time.perf_counter()
                    try:
                        rec = await rig.loop.tick()
                    except Exception:  # counted, logged, and the soak goes on with the next tick
                        self.crashes += 1
                        log.error("tick crashed", tick=self.k, traceback=traceback.format_exc())
                        continue
                    dt = time.perf_counter() - t
                    self.worst_tick_s = max(self.worst_tick_s, dt)
                    if self.active is None and rec["link"]:
                        self.worst_clean_tick_s = max(self.worst_clean_tick_s, dt)
                    self._observe(rec, before, rig, afr_min, density)
                    if self.k + 1 == warm:
                        gc.collect()
                        rss_warm = rss_mb()
                    if bar is not None and (self.k + 1) % 200 == 0:
                        bar.update(self.k + 1, f"ticks, {len(self.injections)} faults")
                if self.active is not None:
                    await self._clear(self.active, rig)
                await self._server.close()
                self._second_log.close()
                hist = rig.historian
                historian_stats = {
                    "historian_failures": hist.failures if hist is not None else 0,
                    "historian_dropped": hist.dropped if hist is not None else 0,
                    "historian_recoveries": hist.recoveries if hist is not None else 0,
                    "operator_connections_refused": self._server.refused,
                }
                gc.collect()
                rss_end = rss_mb()
                function_codes = dict(rig.proxy.function_codes)
                fb = rig.loop.fb
                fallback = {
                    "trips": fb.trips,
                    "lockouts": fb.lockouts,
                    "resumes": fb.resumes,
                    "auto_recoveries": fb.auto_recoveries,
                }
                hist_path = rig.historian.path if rig.historian is not None else None
        finally:
            log.close()
            if bar is not None:
                bar.close()
        wall = time.perf_counter() - t_wall0
        with open(self.out / "soak_events.csv", "w", newline="", encoding="utf-8") as f:
            w = csv.writer(f)
            w.writerow(["class", "start_tick", "end_tick", "detect_tick", "recover_tick", "params"])
            for inj in self.injections:
                w.writerow(
                    [inj.cls, inj.start, inj.end, inj.detect_tick, inj.recover_tick, json.dumps(inj.params)]
                )
        rows, ks = 0, set()
        if hist_path is not None:
            db = sqlite3.connect(f"file:{hist_path}?mode=ro", uri=True)
            rows = db.execute("SELECT COUNT(*) FROM ticks").fetchone()[0]
            ks = {int(r[0]) for r in db.execute("SELECT k FROM ticks")}
            db.close()
        missing = sum(1 for k in range(self.ticks) if k not in ks)
        return {
            "ticks": self.ticks,
            "seed": self.seed,
            "faults_injected": dict(sorted(Counter(i.cls for i in self.injections).items())),
            "crashes": self.crashes,
            "rss_growth_mb": round(rss_end - rss_warm, 3),
            "historian_rows": rows,
            "missing_records": missing,
            "worst_tick_ms": round(1e3 * self.worst_tick_s, 3),
            "worst_fault_free_tick_ms": round(1e3 * self.worst_clean_tick_s, 3),
            "ticks_per_s": round(self.ticks / wall, 1),
            "wall_s": round(wall, 1),
            "rss_after_warmup_mb": round(rss_warm, 1),
            "stale_replies_accepted": self.stale_accepted,
            "stale_samples": self.stale_samples,
            "late_writes_landed": self.late_writes_landed,
            "write_violations": self.write_violations,
            "function_codes": {str(k): v for k, v in sorted(function_codes.items())},
            "operator_violations": self.operator_violations,
            "rich_ticks": self.rich_ticks,
            "rich_ticks_by_class": dict(sorted(self.rich_by_class.items())),
            "worst_actual_afr_by_class": {k: round(v, 2) for k, v in sorted(self.worst_afr.items())},
            "log_events": dict(sorted(log.counts.items())),
            # fallback: entries into safe, lockouts, operator resumes executed, automatic re-admissions
            **fallback,
            "operator_resumes_sent": self.operator_resumes,
            **historian_stats,
            "by_class": self._by_class(),
        }

    def _by_class(self) -> dict[str, dict[str, Any]]:
        out: dict[str, dict[str, Any]] = {}
        for cls in FAULT_CLASSES:
            injs = [i for i in self.injections if i.cls == cls]
            det = [i.detect_tick - i.start for i in injs if i.detect_tick is not None]
            rec = [i.recover_tick - i.end for i in injs if i.recover_tick is not None and i.end >= 0]
            out[cls] = {
                "injected": len(injs),
                "detected": len(det),
                "detect_ticks_max": max(det) if det else None,
                "detect_ticks_mean": round(sum(det) / len(det), 2) if det else None,
                "recovered": len(rec),
                "recover_ticks_max": max(rec) if rec else None,
                "recover_ticks_mean": round(sum(rec) / len(rec), 2) if rec else None,
            }
        return out


def soak_cli(ns: argparse.Namespace) -> int:
    """``shsts-rt hil soak --ticks N --seed S --out DIR``: 0 when crashes, missing records, stale replies,
    write and operator violations are all zero and RSS grew < 10 MB after warm-up; 1 otherwise."""
    out = Path(ns.out)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        print(f"shsts-rt hil soak: cannot create {out}: {exc.strerror}", file=sys.stderr)
        return 2
    soak = Soak(int(ns.ticks), int(ns.seed), out, progress=sys.stderr.isatty())
    result = asyncio.run(soak.run())
    (out / "soak.json").write_text(json.dumps(result, indent=2) + "\n", encoding="utf-8")
    criteria = {
        "crashes": result["crashes"] == 0,
        "missing records": result["missing_records"] == 0,
        "stale replies accepted": result["stale_replies_accepted"] == 0,
        "write violations": result["write_violations"] == 0,
        "operator violations": result["operator_violations"] == 0,
        "RSS growth < 10 MB": result["rss_growth_mb"] < 10.0,
    }
    ok = all(criteria.values())
    failed = [k for k, v in criteria.items() if not v]
    print(
        f"soak: {'PASS' if ok else 'FAIL'} ({sum(criteria.values())}/{len(criteria)} criteria met"
        + (f"; failed: {', '.join(failed)}" if failed else "")
        + f"): {result['ticks']} ticks, {sum(result['faults_injected'].values())} faults, "
        f"crashes {result['crashes']}, missing {result['missing_records']}, "
        f"RSS growth {result['rss_growth_mb']} MB, worst tick {result['worst_tick_ms']} ms, "
        f"{result['ticks_per_s']} ticks/s -> {out / 'soak.json'}"
    )
    return 0 if ok else 1
