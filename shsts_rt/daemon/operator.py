"""Operator interface: ``shsts-rt set …`` / ``shsts-rt status`` talk to the running daemon over a local
Unix socket (mode 0660 by default: owner and the operators' group only), one JSON object per line each way.

Requests (the daemon parses and validates everything; the CLI only forwards what was typed):

* ``{"cmd": "status"}``
* ``{"cmd": "set", "what": "fuel"|"air"|"afr", "value": "1.5", "unit": "L/min"}``
* ``{"cmd": "set", "what": "mode", "value": "manual"|"auto", "unit": "fuel"|"air", "voltage": 2.1}``
* ``{"cmd": "set", "what": "reset", "value": "plc"}`` (PLC watchdog reset: clears the PLC's latch only)
* ``{"cmd": "set", "what": "resume"}`` (re-admit fuel after the daemon's safe state / lockout; validated)

Replies: ``{"ok": true|false, "message": "..."}`` (``status`` adds ``"status": {...}``). Every accepted
change is logged and persisted atomically (temp file + fsync + rename + directory fsync) to
``<state_dir>/setpoints.yaml``; a refused one changes nothing, in memory or on disk.

Units (``set fuel|air``): L/min, L/h (fuel volume), kg/s, g/s, kg/h (mass; fuel mass converted to L/min with
the configured kerosene density).
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import math
import os
import secrets
import socket
import sys
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

from .. import configutil
from ..configutil import ConfigError, Problem
from ..control.api import Setpoints
from ..identify import daemon_side as _identify
from ..units import kg_s_to_lpm
from .config import (
    SETPOINTS_NAME,
    SOCKET_NAME,
    SetpointsFile,
    afr_of,
    envelope,
    resolve_state_dir,
    validate_setpoints,
)

if TYPE_CHECKING:
    from .loop import ControlLoop

FILE_MODE = 0o640  # setpoints and the historian: owner read/write, the operators' group read
MASS_UNITS = {"kg/s": 1.0, "g/s": 1e-3, "kg/h": 1.0 / 3600.0, "kg/min": 1.0 / 60.0}
FUEL_VOLUME_UNITS = {"l/min": 1.0, "l/h": 1.0 / 60.0, "lpm": 1.0}
# the fields each request may carry; any other field is refused (naming it) and nothing is executed
REQUEST_FIELDS: dict[str, frozenset[str]] = {
    "status": frozenset({"cmd"}),
    "set": frozenset({"cmd", "what", "value", "unit", "voltage"}),
}
# `shsts-rt identify`'s requests: last-tick, model, load-model (shsts_rt/identify/daemon_side.py)
REQUEST_FIELDS.update(_identify.REQUESTS)


def parse_quantity(what: str, value: str, unit: str | None, density_kg_l: float) -> float:
    """Operator text -> canonical value (fuel L/min, air kg/s, afr dimensionless).

    Raises ValueError with one sentence naming what is wrong."""
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ValueError(f"{what} value {value!r} is not a number") from None
    if not math.isfinite(v):
        raise ValueError(f"{what} value {value!r} is not a finite number")
    u = (unit or "").strip().lower().replace(" ", "")
    if what == "afr":
        if u not in ("", "-", "1", "ratio"):
            raise ValueError(f"AFR is a plain ratio, got unit {unit!r}")
        return v
    if what == "fuel":
        if u in ("", *FUEL_VOLUME_UNITS):
            return v * FUEL_VOLUME_UNITS.get(u, 1.0)
        if u in MASS_UNITS:
            return kg_s_to_lpm(v * MASS_UNITS[u], density_kg_l)
        raise ValueError(f"unknown fuel unit {unit!r} (L/min, L/h, kg/s, g/s, kg/h)")
    if what == "air":
        if u == "" or u in MASS_UNITS:
            return v * MASS_UNITS.get(u, 1.0)
        raise ValueError(f"unknown air unit {unit!r} (kg/s, g/s, kg/h)")
    raise ValueError(f"unknown setpoint {what!r} (fuel, air, afr, mode, reset, resume)")


# ==================================================================== persistence
class SetpointStore:
    """``<state_dir>/setpoints.yaml``, written atomically; seeded from ``config/setpoints.yaml``."""

    def __init__(self, path: str | Path, seed: str | Path | None = None) -> None:
        self.path = Path(path)
        self.seed = Path(seed) if seed is not None else None

    def load(self) -> SetpointsFile:
        """The state file if present, else the seed; ConfigError (with key paths, or one sentence for a
        file that is not text) if invalid."""
        src = self.path if self.path.exists() or self.seed is None else self.seed
        try:
            raw = src.read_bytes()
        except OSError as exc:
            raise ConfigError([Problem("", f"cannot read file ({exc.strerror or exc})")], str(src)) from None
        bad = _not_text(raw)
        if bad:
            raise ConfigError([Problem("", bad)], str(src))
        return configutil.load(SetpointsFile, src)

    def save(self, sp: SetpointsFile) -> None:
        self._write(self.path, configutil.to_dict(sp))

    def save_rejected(self, text: str | bytes) -> Path:
        """Keep an operator's refused edit beside the file (nothing typed is lost), byte for byte."""
        p = self.path.with_name(self.path.name + ".rejected")
        self._write_text(p, text)
        return p

    def _write(self, path: Path, data: dict[str, Any]) -> None:
        text = "# operator setpoints: kept current by `shsts-rt set`; edit + SIGHUP also works\n"
        text += yaml.safe_dump(data, sort_keys=False)
        self._write_text(path, text)

    @staticmethod
    def _write_text(path: Path, text: str | bytes) -> None:
        """Atomic write: a fresh temp file in the same directory, created exclusively (O_EXCL) without
        following a symlink (O_NOFOLLOW) and mode 0640 whatever the umask, fsync, rename, directory fsync.
        A planted ``.<name>.*.tmp`` symlink is never written through; the rename replaces a symlink at
        ``path`` itself rather than its target."""
        data = text.encode("utf-8") if isinstance(text, str) else text
        path.parent.mkdir(parents=True, exist_ok=True)
        flags = os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW | os.O_CLOEXEC
        for _ in range(16):
            tmp = path.with_name(f".{path.name}.{os.getpid()}.{secrets.token_hex(4)}.tmp")
            try:
                fd = os.open(tmp, flags, FILE_MODE)
                break
            except FileExistsError:
                continue
        else:  # pragma: no cover - 16 random names taken
            raise FileExistsError(f"no free temporary file name beside {path}")
        try:
            try:
                os.fchmod(fd, FILE_MODE)
                view = memoryview(data)
                while view:
                    view = view[os.write(fd, view) :]
                os.fsync(fd)
            finally:
                os.close(fd)
            os.replace(tmp, path)
        except BaseException:
            with contextlib.suppress(OSError):
                os.unlink(tmp)
            raise
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)


def _not_text(raw: bytes) -> str | None:
    """One sentence if ``raw`` is not UTF-8 text (a binary or corrupted setpoints file), else None."""
    try:
        raw.decode("utf-8")
    except UnicodeDecodeError as exc:
        return f"is not UTF-8 text (byte 0x{raw[exc.start]:02x} at offset {exc.start}): not a setpoints file"
    nul = raw.find(b"\0")
    if nul >= 0:
        return f"is binary data (a NUL byte at offset {nul}): not a setpoints file"
    return None


# ==================================================================== commands (inside the daemon)
CHANNELS = ("fuel", "air")


@dataclass
class Reply:
    """Answer to an operator request: accepted or refused, with one sentence."""

    ok: bool
    message: str

    def as_dict(self) -> dict[str, Any]:
        return {"ok": self.ok, "message": self.message}


class OperatorCommands:
    """The operator's side of the control loop: setpoints, modes and manual voltages, the reset and
    resume requests, ``status``. Owned by the :class:`~shsts_rt.daemon.loop.ControlLoop` (``loop.ops``);
    the tick reads ``sp``, ``modes``, ``manual_v`` and ``reset_pending`` and never calls back here.

    It runs on the loop's event loop (the operator server and SIGHUP call it between ticks), so a
    request and a tick never race. Every method answers with a :class:`Reply` of one sentence; a refused
    change leaves setpoints, modes and the setpoints file untouched."""

    def __init__(
        self,
        loop: ControlLoop,
        setpoints: SetpointsFile | None = None,
        persist: Callable[[SetpointsFile], None] | None = None,
    ) -> None:
        self.loop = loop
        self.persist = persist
        sp = setpoints or SetpointsFile(fuel_lpm=0.0, air_kg_s=0.0)
        self.sp = Setpoints(fuel_lpm=sp.fuel_lpm, air_kg_s=sp.air_kg_s, afr=sp.afr)
        self.modes: dict[str, str] = {"fuel": sp.fuel_mode, "air": sp.air_mode}
        self.manual_v: dict[str, float] = {}
        self.reset_pending = False  # a PLC watchdog reset edge is to be sent with the next write
        self._sp_changes: deque[tuple[float, float, float]] = deque()  # (loop time, |d fuel|, |d air|)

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
        loop = self.loop
        new = Setpoints(
            fuel_lpm=self.sp.fuel_lpm if fuel_lpm is None else float(fuel_lpm),
            air_kg_s=self.sp.air_kg_s if air_kg_s is None else float(air_kg_s),
            afr=self.sp.afr if afr is None else float(afr),
        )
        problems = validate_setpoints(loop.cfg, new.fuel_lpm, new.air_kg_s, new.afr)
        op = loop.cfg.operator
        now = loop.k * loop.period_s  # loop time: what the plant sees, also in fast lockstep runs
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
            loop.log.warning("setpoint refused", source=source, reason=msg, requested=sp_dict(new))
            return Reply(False, msg)
        old = self.sp
        self.sp = new
        if not self._persist(old_sp=old):
            return Reply(False, "refused: the setpoints could not be saved, nothing changed")
        if check_steps and (d_fuel or d_air):
            self._sp_changes.append((now, abs(d_fuel), abs(d_air)))
        msg = f"accepted: fuel {new.fuel_lpm:g} L/min, air {new.air_kg_s:g} kg/s, AFR target {new.afr:g}"
        loop.log.info("setpoint accepted", source=source, old=sp_dict(old), new=sp_dict(new))
        return Reply(True, msg)

    def set_mode(self, channel: str, mode: str, voltage: float | None = None) -> Reply:
        """Manual mode per channel (operator sets the voltage) or back to auto (bumpless both ways)."""
        loop = self.loop
        if channel not in CHANNELS:
            return Reply(False, f"refused: unknown channel {channel!r} (fuel or air)")
        if mode not in ("auto", "manual"):
            return Reply(False, f"refused: unknown mode {mode!r} (auto or manual)")
        name = f"{channel}_cmd"
        lo, hi = loop.regmap.limits(name)
        current = None if loop.cmd is None else loop.cmd[CHANNELS.index(channel)]
        if mode == "manual":
            v = current if voltage is None else float(voltage)
            if v is None:
                return Reply(False, "refused: the actuator voltage is not known yet (no PLC link)")
            if not math.isfinite(v) or not lo <= v <= hi:
                return Reply(False, f"refused: {channel} voltage {v!r} outside {lo:g} .. {hi:g} V")
            step = loop.cfg.operator.max_manual_step_v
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
            loop.log.info("mode changed", channel=channel, mode="manual", voltage=v)
            return Reply(True, f"accepted: {channel} in manual at {v:.3g} V")
        if voltage is not None:
            return Reply(False, "refused: --voltage applies to manual mode only")
        old_mode = self.modes[channel]
        self.modes[channel] = "auto"
        if not self._persist():
            self.modes[channel] = old_mode
            return Reply(False, "refused: the mode could not be saved, nothing changed")
        self.manual_v.pop(channel, None)
        loop.log.info("mode changed", channel=channel, mode="auto")
        return Reply(True, f"accepted: {channel} back in auto (bumpless)")

    def _manual_fuel_rich(self, fuel_v: float) -> str | None:
        """A manual fuel voltage whose steady-state flow with the measured air would be richer than
        control.envelope.afr_min: refuse it (never command rich). The flow per volt is the pump gain the
        controller has learnt from the record when it has one (a pump weaker than the model had every
        manual voltage refused, even the present one), else control.fuel.model.gain."""
        loop = self.loop
        gain = loop.fuel_gain_learnt or getattr(
            getattr(getattr(loop.cfg.control, "fuel", None), "model", None), "gain", None
        )
        air = loop.last_inputs.get("air_flow")
        if gain is None or air is None or not math.isfinite(air):
            return None
        afr_min, density = loop.afr_min, loop.density
        fuel_lpm = gain * fuel_v
        ratio = afr_of(fuel_lpm, air, density)
        if ratio < afr_min:
            return (
                f"fuel {fuel_v:.3g} V (~{fuel_lpm:.2f} L/min) with the measured air {air:.3f} kg/s would be "
                f"a rich mixture (AFR {ratio:.1f} < minimum {afr_min:g})"
            )
        return None

    def request_reset(self) -> Reply:
        """Operator reset of a PLC watchdog trip: one rising edge of command_word bit 1. It clears the
        PLC's own latch only; fuel comes back after the daemon's safe state only with ``request_resume``."""
        self.reset_pending = True
        # the operator's reset also restarts the residual models (re-learnt from the readings): the way
        # out of a residual alarm that is not a fault any more (see quality.py, relearn)
        self.loop.quality.restart_models()
        self.loop.log.info("plc watchdog reset requested")
        return Reply(True, "accepted: PLC watchdog reset sent with the next tick")

    def request_resume(self) -> Reply:
        """``shsts-rt set resume``: re-admit fuel after the safe state / lockout. Validated against the
        last tick (link up, inputs good, PLC not tripped, no foreign writer); executed on the next good
        tick as a bounded ramp of the fuel reference from the measured flow."""
        loop = self.loop
        why = loop.fb.request_resume()
        if why is not None:
            loop.log.warning("resume refused", tick=loop.k, state=loop.state, reason=why)
            return Reply(False, f"refused: {why}")
        loop.log.warning("resume requested", tick=loop.k, state=loop.state)
        return Reply(
            True,
            f"accepted: fuel re-admitted with the next tick, ramping at "
            f"{loop.cfg.fallback.resume_ramp_lpm_per_s:g} L/min per s from the measured flow",
        )

    def _persist(self, old_sp: Setpoints | None = None) -> bool:
        if self.persist is None:
            return True
        try:
            self.persist(self.setpoints_file())
        except OSError as exc:
            self.loop.log.error("setpoints not saved", error=str(exc))
            if old_sp is not None:
                self.sp = old_sp
            return False
        return True

    def status(self) -> dict[str, Any]:
        loop = self.loop
        r = loop.last_record
        return {
            "state": loop.state,
            "k": loop.k,
            "setpoints": sp_dict(self.sp),
            "modes": dict(self.modes),
            "manual_v": dict(self.manual_v),
            "measurements": {"fuel_lpm": r.get("fuel_lpm"), "air_kg_s": r.get("air_kg_s")},
            "quality": {"fuel": r.get("q_fuel"), "air": r.get("q_air")},
            "commands": {"fuel_cmd_v": r.get("fuel_cmd_v"), "air_cmd_v": r.get("air_cmd_v")},
            "alarms": dict(loop.alarms),
            "link": r.get("link"),
            "timing": {
                "period_s": loop.period_s,
                "wall_period_s": loop.wall_period_s,
                "lateness_s": r.get("lateness_s"),
                "duration_s": r.get("duration_s"),
                "overruns": loop.overruns,
                "skipped": loop.skipped,
                "reconnects": loop.reconnects,
            },
            "controller": getattr(loop.controller, "name", type(loop.controller).__name__),
            "historian": None
            if loop.historian is None
            else {
                "fault": getattr(loop.historian, "fault", None),
                "pending": getattr(loop.historian, "pending", 0),
                "dropped": getattr(loop.historian, "dropped", 0),
                "pruned": getattr(loop.historian, "pruned", 0),
            },
            "fallback": {
                **loop.fb.counters(),
                "auto_recoveries_left": loop.fb.auto_budget(loop.k * loop.period_s),
                "resume_refusal": loop.fb.resume_refusal() if loop.state in ("safe", "lockout") else None,
                "fuel_ref_lpm": loop.fuel_ref_lpm,
            },
        }


def _exceeds(value: float, limit: float) -> bool:
    """value > limit, tolerating float rounding (5.2308 - 3.2308 = 2.0000000000000004 is at a 2.0 limit)."""
    return value > limit + 1e-9 * max(1.0, abs(limit))


def sp_dict(sp: Setpoints) -> dict[str, float]:
    return {"fuel_lpm": sp.fuel_lpm, "air_kg_s": sp.air_kg_s, "afr": sp.afr}


# ==================================================================== server (inside the daemon)
class OperatorServer:
    """The daemon side: runs on the control loop's event loop, so requests and ticks never race."""

    def __init__(
        self,
        loop: ControlLoop,
        path: str | Path,
        mode: int = 0o660,
        max_connections: int | None = None,
        timeout_s: float | None = None,
    ) -> None:
        self.loop = loop
        self.path = Path(path)
        self.mode = mode
        op = getattr(getattr(loop, "cfg", None), "operator", None)
        self.max_connections: int = max_connections or int(getattr(op, "max_connections", 16))
        self.timeout_s: float = timeout_s or float(getattr(op, "request_timeout_s", 5.0))
        self._server: asyncio.AbstractServer | None = None
        self.requests = 0
        self.active = 0  # connections being served now
        self.refused = 0  # connections refused over the cap
        self.timeouts = 0  # connections dropped on a read or write timeout
        self._refusing = 0  # over-cap connections waiting for their refusal

    async def start(self) -> None:
        self.path.parent.mkdir(parents=True, exist_ok=True)
        if self.path.exists() or self.path.is_symlink():
            if _socket_alive(self.path):
                raise RuntimeError(f"another daemon is already listening on {self.path}")
            self.path.unlink()
        old = os.umask(0o777 & ~self.mode)  # the socket is created with the right mode: no window
        try:
            self._server = await asyncio.start_unix_server(self._handle, path=str(self.path))
        finally:
            os.umask(old)
        os.chmod(self.path, self.mode)

    async def close(self) -> None:
        if self._server is not None:
            self._server.close()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(self._server.wait_closed(), 0.5)
            self._server = None
        try:
            self.path.unlink()
        except FileNotFoundError:
            pass
        except OSError as exc:  # a read-only directory, a path replaced: the stop must still succeed
            self.loop.log.warning("operator socket not removed", socket=str(self.path), error=str(exc))

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        if self.active >= self.max_connections:  # over the cap: a one-line refusal, then closed
            await self._refuse(reader, writer)
            return
        self.active += 1
        try:
            while True:
                try:
                    line = await asyncio.wait_for(reader.readline(), self.timeout_s)
                except TimeoutError:
                    self.timeouts += 1
                    break
                except (ValueError, ConnectionError):
                    break
                if not line:
                    break
                reply = self.handle_line(line)
                writer.write((json.dumps(reply, default=_json_default) + "\n").encode())
                try:  # a client that never reads cannot hold the connection (or the reply) for good
                    await asyncio.wait_for(writer.drain(), self.timeout_s)
                except TimeoutError:
                    self.timeouts += 1
                    break
        except ConnectionError:
            pass
        finally:
            self.active -= 1
            if writer.transport.get_write_buffer_size():
                writer.transport.abort()  # an unread reply is dropped, not kept in memory
            else:
                writer.close()
            with contextlib.suppress(Exception):
                await asyncio.wait_for(writer.wait_closed(), 0.1)

    async def _refuse(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        """Over the cap. The client's request is read first (briefly), so the refusal reaches it instead of
        a reset; beyond 4 x the cap of such connections at once they are dropped at once (a flood)."""
        self.refused += 1
        if self.refused == 1 or self.refused % 1000 == 0:
            self.loop.log.warning(
                "operator connection refused", limit=self.max_connections, refused_total=self.refused
            )
        if self._refusing >= 4 * self.max_connections:
            writer.transport.abort()
            return
        self._refusing += 1
        try:
            with contextlib.suppress(Exception):
                await asyncio.wait_for(reader.readline(), min(0.2, self.timeout_s))
            msg = {
                "ok": False,
                "message": f"refused: {self.max_connections} operator connections are already open, "
                "try again later",
            }
            with contextlib.suppress(Exception):
                writer.write((json.dumps(msg) + "\n").encode())
                await asyncio.wait_for(writer.drain(), min(0.2, self.timeout_s))
        finally:
            self._refusing -= 1
            writer.close()

    def handle_line(self, line: bytes) -> dict[str, Any]:
        self.requests += 1
        try:
            req = json.loads(line)
        except (json.JSONDecodeError, UnicodeDecodeError):
            return {"ok": False, "message": "refused: the request is not one JSON object per line"}
        except RecursionError:  # e.g. thousands of nested brackets: refuse, keep the connection
            return {"ok": False, "message": "refused: the request is nested too deeply to parse"}
        except Exception as exc:  # any other parse failure still gets a reply, never a dropped handler
            return {
                "ok": False,
                "message": f"refused: the request could not be parsed ({type(exc).__name__})",
            }
        if not isinstance(req, dict):
            return {"ok": False, "message": "refused: the request must be a JSON object"}
        try:
            return self.handle(req)
        except RecursionError:
            return {"ok": False, "message": "refused: the request is nested too deeply to handle"}

    def handle(self, req: dict[str, Any]) -> dict[str, Any]:
        cmd = req.get("cmd")
        allowed = REQUEST_FIELDS.get(cmd) if isinstance(cmd, str) else None
        if allowed is not None:
            unknown = sorted(str(k) for k in req if k not in allowed)
            if unknown:  # refused before anything is executed: a typo must not be silently dropped
                return {
                    "ok": False,
                    "message": f"refused: unknown field {', '.join(map(repr, unknown))} in a {cmd!r} "
                    f"request (allowed: {', '.join(sorted(allowed))})",
                }
        if cmd == "status":
            return {"ok": True, "message": "status", "status": operator_view(self.loop)}
        if cmd in _identify.REQUESTS:
            return _identify.handle(self.loop, req)
        if cmd != "set":
            return {"ok": False, "message": f"refused: unknown command {cmd!r} (status, set)"}
        what = str(req.get("what", "")).lower()
        value = req.get("value")
        unit = req.get("unit")
        log = self.loop.log
        if what == "mode":
            channel = str(unit or "").lower()
            voltage = req.get("voltage")
            if voltage is not None and not isinstance(voltage, int | float):
                return {"ok": False, "message": f"refused: voltage {voltage!r} is not a number"}
            reply = self.loop.ops.set_mode(channel, str(value).lower(), voltage)
        elif what == "reset":
            reply = self.loop.ops.request_reset()
        elif what == "resume":
            if value not in (None, ""):
                return {"ok": False, "message": f"refused: `set resume` takes no value, got {value!r}"}
            reply = self.loop.ops.request_resume()
        else:
            _, density = _density(self.loop)
            try:
                v = parse_quantity(what, str(value), None if unit is None else str(unit), density)
            except ValueError as exc:
                log.warning("setpoint refused", reason=str(exc))
                return {"ok": False, "message": f"refused: {exc}"}
            if what == "fuel":
                reply = self.loop.ops.set_setpoints(fuel_lpm=v)
            elif what == "air":
                reply = self.loop.ops.set_setpoints(air_kg_s=v)
            else:
                reply = self.loop.ops.set_setpoints(afr=v)
        if what in ("fuel", "air", "afr", "mode"):  # not the requests that clear the forcing
            return with_forced_note(reply.as_dict(), operator_view(self.loop))
        return reply.as_dict()


ACCEPT_OUT_OF_RESOURCES = "socket.accept() out of system resource"


def install_exception_handler(aloop: asyncio.AbstractEventLoop, log: Any, quiet_s: float = 60.0) -> None:
    """Out of file descriptors (EMFILE/ENFILE) on accept: asyncio stops accepting and retries after a
    back-off by itself; its default handler would print a traceback each time. Log it once, then at most
    once per ``quiet_s`` with the count, without a traceback; everything else goes to the default."""
    state = {"last": -math.inf, "count": 0}

    def handler(loop: asyncio.AbstractEventLoop, context: dict[str, Any]) -> None:
        exc = context.get("exception")
        if context.get("message") == ACCEPT_OUT_OF_RESOURCES and isinstance(exc, OSError):
            state["count"] += 1
            now = loop.time()
            if now - state["last"] >= quiet_s:
                state["last"] = now
                log.error(
                    "operator socket out of file descriptors: not accepting for a while",
                    error=exc.strerror or str(exc),
                    times=state["count"],
                )
            return
        loop.default_exception_handler(context)

    aloop.set_exception_handler(handler)


# ==================================================================== what the operator sees
# the coordinator holds the AFR target only while the setpoint pair is within this of it (control/nsmpc.py)
COORDINATION_TOLERANCE = 0.10


def forced_outputs(st: dict[str, Any], auto_recover: bool = True) -> tuple[str, str] | None:
    """(what forces the outputs, what clears it) when the outputs do not follow the setpoints, else None."""
    state, alarms = st.get("state"), st.get("alarms") or {}
    if "plc_watchdog_tripped" in alarms:
        return "the PLC watchdog tripped: the PLC forces fuel 0 V and air 0 V", "`shsts-rt set reset plc`"
    if "plc_local" in alarms:
        return "the PLC is in local/manual and ignores remote writes", "the PLC is switched back to remote"
    if state == "lockout":
        return "the daemon is in lockout: fuel 0 V", "`shsts-rt set resume`"
    if state == "safe":
        clears = (
            "the inputs are good again (automatic, within fallback.max_auto_recoveries), or "
            "`shsts-rt set resume`"
            if auto_recover
            else "`shsts-rt set resume` once the inputs are good"
        )
        return "the daemon is in its safe state: fuel 0 V, air 0 V", clears
    if state == "hold":
        return "outputs held at their last values (bad input or link)", "the inputs are good again"
    if not st.get("link"):
        return "no link to the PLC: nothing is written", "the PLC answers again"
    return None


def operator_view(loop: ControlLoop) -> dict[str, Any]:
    """``loop.ops.status()`` plus what the operator needs to read it: measured AFR, the setpoint pair's own
    AFR, whether the AFR target is acted on, and what forces the outputs (``forced``)."""
    st = dict(loop.ops.status())
    afr_min, density = _density(loop)
    sp, m = st.get("setpoints") or {}, st.get("measurements") or {}

    def ratio(fuel: Any, air: Any) -> float | None:
        try:
            r = afr_of(float(fuel), float(air), density)
        except (TypeError, ValueError):
            return None
        return r if math.isfinite(r) else None

    pair = ratio(sp.get("fuel_lpm"), sp.get("air_kg_s"))
    target = sp.get("afr")
    ratio_mode = getattr(loop.controller, "mode", None) == "ratio"
    if ratio_mode:
        acts = "air setpoint = fuel setpoint x AFR target (controller in ratio mode)"
    elif pair is not None and target and abs(pair / float(target) - 1.0) <= COORDINATION_TOLERANCE:
        acts = "the coordinator holds the measured ratio at the target"
    else:
        acts = (
            f"not applied: the fuel/air setpoints give AFR {_f(pair, '.1f')}, more than "
            f"{COORDINATION_TOLERANCE:.0%} from the target, and set the ratio themselves"
        )
    st["afr"] = {
        "measured": ratio(m.get("fuel_lpm"), m.get("air_kg_s")),
        "setpoints": pair,
        "target": target,
        "minimum": afr_min,
        "target_acts": acts,
    }
    forced = forced_outputs(st, bool(getattr(loop.cfg.fallback, "auto_recover", False)))
    st["forced"] = None if forced is None else {"reason": forced[0], "clears": forced[1]}
    return st


def with_forced_note(reply: dict[str, Any], st: dict[str, Any]) -> dict[str, Any]:
    """An accepted setpoint while the outputs are forced says so: it takes effect only later."""
    forced = st.get("forced")
    msg = str(reply.get("message", ""))
    if reply.get("ok") and forced and msg.startswith("accepted"):
        held = st.get("state") == "hold" or not st.get("link")
        stay = "outputs stay as they are" if held else "outputs stay at 0 V"
        reply = dict(reply)
        reply["message"] = f"{msg}, but {stay} until {forced['clears']} ({forced['reason']})"
    return reply


def _density(loop: ControlLoop) -> tuple[float, float]:
    return envelope(loop.cfg)


def _json_default(o: Any) -> Any:
    return str(o)


def _socket_alive(path: Path) -> bool:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.settimeout(0.5)
    try:
        s.connect(str(path))
        return True
    except OSError:
        return False
    finally:
        s.close()


# ==================================================================== client (the CLI)
def find_socket(explicit: str | None = None) -> Path:
    """--socket, else $SHSTS_RT_SOCKET, $RUNTIME_DIRECTORY, $STATE_DIRECTORY, ./state, /run/shsts-rt."""
    if explicit:
        return Path(explicit)
    env = os.environ.get("SHSTS_RT_SOCKET")
    if env:
        return Path(env)
    candidates = []
    for var in ("RUNTIME_DIRECTORY", "STATE_DIRECTORY"):
        if os.environ.get(var):
            candidates.append(Path(os.environ[var].split(":")[0]) / SOCKET_NAME)
    candidates += [resolve_state_dir(None) / SOCKET_NAME, Path("/run/shsts-rt") / SOCKET_NAME]
    for c in candidates:
        if c.exists():
            return c
    return candidates[0]


def request(path: Path, req: dict[str, Any], timeout_s: float = 3.0) -> dict[str, Any]:
    """One request/reply over the operator socket (blocking; the CLI has no event loop)."""
    with socket.socket(socket.AF_UNIX, socket.SOCK_STREAM) as s:
        s.settimeout(timeout_s)
        s.connect(str(path))
        s.sendall((json.dumps(req) + "\n").encode())
        buf = b""
        while not buf.endswith(b"\n"):
            chunk = s.recv(65536)
            if not chunk:
                break
            buf += chunk
    return json.loads(buf)


def _send(ns: argparse.Namespace, req: dict[str, Any]) -> dict[str, Any] | None:
    path = find_socket(getattr(ns, "socket", None))
    try:
        return request(path, req)
    except (FileNotFoundError, ConnectionRefusedError):
        print(
            f"shsts-rt {ns.command}: no daemon is listening on {path} (is `shsts-rt run` running?)",
            file=sys.stderr,
        )
    except PermissionError:
        print(
            f"shsts-rt {ns.command}: permission denied on {path} (join the daemon's group)", file=sys.stderr
        )
    except (OSError, json.JSONDecodeError) as exc:
        print(f"shsts-rt {ns.command}: no valid answer from {path} ({exc})", file=sys.stderr)
    return None


SETPOINT_UNITS = {"fuel": "L/min, L/h, kg/s, g/s, kg/h, kg/min", "air": "kg/s, g/s, kg/h, kg/min"}
SET_WHATS = ("fuel", "air", "afr", "mode", "reset", "resume")


def _client_check(ns: argparse.Namespace) -> str | None:
    """What the CLI can tell before asking the daemon (one sentence), or None."""
    what = str(ns.what).lower()
    if what in ("fuel", "air"):
        if ns.value is None:
            return f"`set {what}` needs a value and a unit, e.g. `shsts-rt set {what} 1.5 {_example(what)}`"
        try:
            float(ns.value)
        except ValueError:
            return f"{what} value {ns.value!r} is not a number"
        if ns.unit is None:
            article = "an" if what == "air" else "a"
            return (
                f"{article} {what} setpoint needs a unit: {SETPOINT_UNITS[what]} "
                f"(e.g. `{ns.value} {_example(what)}`)"
            )
    elif what == "afr":
        if ns.value is None:
            return "`set afr` needs a value, e.g. `shsts-rt set afr 14.7`"
    elif what == "mode":
        if ns.value is None or ns.unit is None:
            return (
                "`set mode` needs a mode and a channel: `shsts-rt set mode auto|manual fuel|air` "
                "(manual: --voltage V)"
            )
    elif what == "reset":
        if ns.value is None:
            return "`set reset` needs what to reset: `shsts-rt set reset plc`"
    elif what not in SET_WHATS and what != "resume":
        return f"unknown setting {ns.what!r} (one of: {', '.join(SET_WHATS)})"
    return None


def _example(what: str) -> str:
    return "L/min" if what == "fuel" else "kg/s"


def set_cli(ns: argparse.Namespace) -> int:
    """``shsts-rt set fuel 1.5 L/min`` / ``air 1.0 kg/s`` / ``afr 14.7`` / ``mode manual fuel --voltage 2``
    / ``mode auto fuel`` / ``reset plc``. 0 accepted, 2 refused (reason on stderr), 1 no daemon."""
    problem = _client_check(ns)
    if problem:
        print(f"shsts-rt set: refused: {problem}", file=sys.stderr)
        return 2
    req: dict[str, Any] = {"cmd": "set", "what": ns.what, "value": ns.value, "unit": ns.unit}
    if ns.voltage is not None:
        req["voltage"] = ns.voltage
    reply = _send(ns, req)
    if reply is None:
        return 1
    if reply.get("ok"):
        print(reply.get("message", "accepted"))
        return 0
    print(f"shsts-rt set: {reply.get('message', 'refused')}", file=sys.stderr)
    return 2


def status_cli(ns: argparse.Namespace) -> int:
    if getattr(ns, "watch", False):
        return watch_status(ns)
    reply = _send(ns, {"cmd": "status"})
    if reply is None:
        return 1
    st = reply.get("status", {})
    if ns.json:
        print(json.dumps(st, indent=2))
        return 0
    print(format_status(st))
    return 0


def _f(v: Any, fmt: str) -> str:
    if v is None:
        return "-"
    try:
        return format(v, fmt)
    except (TypeError, ValueError):
        return str(v)


def format_status(st: dict[str, Any]) -> str:
    """The operator's view: one row per channel (setpoint, measured, output, mode), the AFR (measured beside
    its target, what the target acts on), one line when the outputs are forced and what clears it."""
    sp, m, c, q = (
        st.get("setpoints") or {},
        st.get("measurements") or {},
        st.get("commands") or {},
        st.get("quality") or {},
    )
    tm, modes = st.get("timing") or {}, st.get("modes") or {}
    alarms = st.get("alarms") or {}
    afr = st.get("afr") or {}
    manual = st.get("manual_v") or {}

    def mode(ch: str) -> str:
        md = modes.get(ch, "-")
        return f"manual {manual[ch]:.3g} V" if md == "manual" and ch in manual else str(md)

    lines = [
        f"state {st.get('state')}  tick {st.get('k')}  controller {st.get('controller')}  "
        f"link {'up' if st.get('link') else 'DOWN'}",
        f"{'':8}setpoint{'':6}measured{'':6}quality output   mode",
        f"{'fuel':6}{_f(sp.get('fuel_lpm'), '.4f'):>8} L/min{_f(m.get('fuel_lpm'), '.4f'):>8} L/min "
        f"{str(q.get('fuel') or '-'):<6}{_f(c.get('fuel_cmd_v'), '.3f'):>7} V  {mode('fuel')}",
        f"{'air':6}{_f(sp.get('air_kg_s'), '.4f'):>8} kg/s {_f(m.get('air_kg_s'), '.4f'):>8} kg/s  "
        f"{str(q.get('air') or '-'):<6}{_f(c.get('air_cmd_v'), '.3f'):>7} V  {mode('air')}",
        f"{'AFR':6}{_f(afr.get('target', sp.get('afr')), '.2f'):>8} target"
        f"{_f(afr.get('measured'), '.2f'):>8} measured   "
        f"(setpoints give {_f(afr.get('setpoints'), '.2f')}, minimum {_f(afr.get('minimum'), 'g')})",
    ]
    if afr.get("target_acts"):
        lines.append(f"{'':6}`set afr`: {afr['target_acts']}")
    forced = st.get("forced")
    if forced:
        lines.append(f"OUTPUTS FORCED: {forced['reason']}; cleared by {forced['clears']}")
    lines.append(
        f"timing: period {_f(tm.get('period_s'), 'g')} s, lateness {_f(tm.get('lateness_s'), '.4f')} s, "
        f"tick {_f(tm.get('duration_s'), '.4f')} s, overruns {tm.get('overruns')}, "
        f"reconnects {tm.get('reconnects')}"
    )
    lines.append("alarms: " + ("; ".join(f"{k}: {v}" for k, v in alarms.items()) if alarms else "none"))
    return "\n".join(lines)


_SPARK = "▁▂▃▄▅▆▇█"


def sparkline(values: list[float | None], width: int = 60) -> str:
    """A one-line trend of the last ``width`` values (None: a gap), scaled to their own min..max."""
    vals = values[-width:]
    finite = [v for v in vals if v is not None and math.isfinite(v)]
    if not finite:
        return ""
    lo, hi = min(finite), max(finite)
    span = hi - lo
    out = []
    for v in vals:
        if v is None or not math.isfinite(v):
            out.append(" ")
        else:
            out.append(_SPARK[0 if span <= 1e-12 else min(7, int((v - lo) / span * 7.999))])
    return "".join(out)


def format_watch(st: dict[str, Any], history: dict[str, list[float | None]], width: int = 60) -> str:
    """``status --watch``: the status block plus one trend line each for fuel, air and AFR."""
    lines = [format_status(st), "", f"trend (last {len(history['fuel'][-width:])} ticks, own scale each):"]
    for key, label, unit, fmt in (
        ("fuel", "fuel", "L/min", ".3f"),
        ("air", "air", "kg/s", ".3f"),
        ("afr", "AFR", "", ".2f"),
    ):
        vals = [v for v in history[key][-width:] if v is not None and math.isfinite(v)]
        rng_text = f"{min(vals):{fmt}} .. {max(vals):{fmt}} {unit}".rstrip() if vals else "no data"
        lines.append(f"  {label:<5}{sparkline(history[key], width):<{width}}  {rng_text}")
    return "\n".join(lines)


def watch_status(ns: argparse.Namespace) -> int:
    """``status --watch``: refresh every tick (the daemon's wall period), a trend of the last minutes;
    ``--once``: one frame, then exit (for scripts and tests). Ctrl-C ends it (exit 0)."""
    import time

    history: dict[str, list[float | None]] = {"fuel": [], "air": [], "afr": []}
    tty = sys.stdout.isatty()
    try:
        while True:
            reply = _send(ns, {"cmd": "status"})
            if reply is None:
                return 1
            st = reply.get("status", {})
            m = st.get("measurements") or {}
            history["fuel"].append(m.get("fuel_lpm"))
            history["air"].append(m.get("air_kg_s"))
            history["afr"].append((st.get("afr") or {}).get("measured"))
            for h in history.values():
                del h[:-600]
            frame = format_watch(st, history)
            if tty and not ns.once:
                sys.stdout.write("\x1b[H\x1b[2J")
            print(frame, flush=True)
            if ns.once:
                return 0
            tm = st.get("timing") or {}
            period = tm.get("wall_period_s") or tm.get("period_s") or 1.0
            time.sleep(max(0.05, float(period)))
    except KeyboardInterrupt:
        return 0


__all__ = [
    "OperatorServer",
    "SetpointStore",
    "find_socket",
    "format_status",
    "format_watch",
    "operator_view",
    "parse_quantity",
    "request",
    "set_cli",
    "status_cli",
    "SETPOINTS_NAME",
]
