"""Operator interface: ``shsts-rt set …`` / ``shsts-rt status`` talk to the running daemon over a local
Unix socket (mode 0660 by default: owner and the operators' group only), one JSON object per line each way.

Requests (the daemon parses and validates everything; the CLI only forwards what was typed):

* ``{"cmd": "status"}``
* ``{"cmd": "set", "what": "fuel"|"air"|"afr", "value": "1.5", "unit": "L/min"}``
* ``{"cmd": "set", "what": "mode", "value": "manual"|"auto", "unit": "fuel"|"air", "voltage": 2.1}``
* ``{"cmd": "set", "what": "reset", "value": "plc"}`` (PLC watchdog reset / leave the daemon's safe state)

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
import socket
import sys
from pathlib import Path
from typing import TYPE_CHECKING, Any

import yaml

from .. import configutil
from .config import SETPOINTS_NAME, SOCKET_NAME, SetpointsFile, resolve_state_dir

if TYPE_CHECKING:
    from .loop import ControlLoop

MASS_UNITS = {"kg/s": 1.0, "g/s": 1e-3, "kg/h": 1.0 / 3600.0, "kg/min": 1.0 / 60.0}
FUEL_VOLUME_UNITS = {"l/min": 1.0, "l/h": 1.0 / 60.0, "lpm": 1.0}
# the fields each request may carry; any other field is refused (naming it) and nothing is executed
REQUEST_FIELDS: dict[str, frozenset[str]] = {
    "status": frozenset({"cmd"}),
    "set": frozenset({"cmd", "what", "value", "unit", "voltage"}),
}
try:  # `shsts-rt identify`'s requests: last-tick, model, load-model (shsts_rt/identify/daemon_side.py)
    from ..identify import daemon_side as _identify

    REQUEST_FIELDS.update(_identify.REQUESTS)
except ImportError:  # pragma: no cover - a build without the identify package
    _identify = None  # type: ignore[assignment]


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
            return v * MASS_UNITS[u] * 60.0 / density_kg_l
        raise ValueError(f"unknown fuel unit {unit!r} (L/min, L/h, kg/s, g/s, kg/h)")
    if what == "air":
        if u == "" or u in MASS_UNITS:
            return v * MASS_UNITS.get(u, 1.0)
        raise ValueError(f"unknown air unit {unit!r} (kg/s, g/s, kg/h)")
    raise ValueError(f"unknown setpoint {what!r} (fuel, air, afr, mode, reset)")


# ==================================================================== persistence
class SetpointStore:
    """``<state_dir>/setpoints.yaml``, written atomically; seeded from ``config/setpoints.yaml``."""

    def __init__(self, path: str | Path, seed: str | Path | None = None) -> None:
        self.path = Path(path)
        self.seed = Path(seed) if seed is not None else None

    def load(self) -> SetpointsFile:
        """The state file if present, else the seed; ConfigError (with key paths) if invalid."""
        src = self.path if self.path.exists() or self.seed is None else self.seed
        return configutil.load(SetpointsFile, src)

    def save(self, sp: SetpointsFile) -> None:
        self._write(self.path, configutil.to_dict(sp))

    def save_rejected(self, text: str) -> Path:
        """Keep an operator's refused edit beside the file (nothing typed is lost)."""
        p = self.path.with_name(self.path.name + ".rejected")
        self._write_text(p, text)
        return p

    def _write(self, path: Path, data: dict[str, Any]) -> None:
        text = "# operator setpoints: kept current by `shsts-rt set`; edit + SIGHUP also works\n"
        text += yaml.safe_dump(data, sort_keys=False)
        self._write_text(path, text)

    @staticmethod
    def _write_text(path: Path, text: str) -> None:
        path.parent.mkdir(parents=True, exist_ok=True)
        tmp = path.with_name(f".{path.name}.{os.getpid()}.tmp")
        with open(tmp, "w", encoding="utf-8") as f:
            f.write(text)
            f.flush()
            os.fsync(f.fileno())
        os.replace(tmp, path)
        dfd = os.open(path.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)


# ==================================================================== server (inside the daemon)
class OperatorServer:
    """The daemon side: runs on the control loop's event loop, so requests and ticks never race."""

    def __init__(self, loop: ControlLoop, path: str | Path, mode: int = 0o660) -> None:
        self.loop = loop
        self.path = Path(path)
        self.mode = mode
        self._server: asyncio.AbstractServer | None = None
        self.requests = 0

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
        with contextlib.suppress(FileNotFoundError):
            self.path.unlink()

    async def _handle(self, reader: asyncio.StreamReader, writer: asyncio.StreamWriter) -> None:
        try:
            while True:
                try:
                    line = await asyncio.wait_for(reader.readline(), 10.0)
                except (TimeoutError, ValueError, ConnectionError):
                    break
                if not line:
                    break
                reply = self.handle_line(line)
                writer.write((json.dumps(reply, default=_json_default) + "\n").encode())
                await writer.drain()
        except ConnectionError:
            pass
        finally:
            writer.close()
            with contextlib.suppress(Exception):
                await writer.wait_closed()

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
            return {"ok": True, "message": "status", "status": self.loop.status()}
        if _identify is not None and cmd in _identify.REQUESTS:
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
            reply = self.loop.set_mode(channel, str(value).lower(), voltage)
        elif what == "reset":
            reply = self.loop.request_reset()
        else:
            _, density = _density(self.loop)
            try:
                v = parse_quantity(what, str(value), None if unit is None else str(unit), density)
            except ValueError as exc:
                log.warning("setpoint refused", reason=str(exc))
                return {"ok": False, "message": f"refused: {exc}"}
            if what == "fuel":
                reply = self.loop.set_setpoints(fuel_lpm=v)
            elif what == "air":
                reply = self.loop.set_setpoints(air_kg_s=v)
            else:
                reply = self.loop.set_setpoints(afr=v)
        return reply.as_dict()


def _density(loop: ControlLoop) -> tuple[float, float]:
    from .config import envelope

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


def set_cli(ns: argparse.Namespace) -> int:
    """``shsts-rt set fuel 1.5 L/min`` / ``air 1.0 kg/s`` / ``afr 14.7`` / ``mode manual fuel --voltage 2``
    / ``mode auto fuel`` / ``reset plc``. 0 accepted, 2 refused (reason on stderr), 1 no daemon."""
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
    return "-" if v is None else format(v, fmt)


def format_status(st: dict[str, Any]) -> str:
    sp, m, c, q = (
        st.get("setpoints", {}),
        st.get("measurements", {}),
        st.get("commands", {}),
        st.get("quality", {}),
    )
    tm, modes = st.get("timing", {}), st.get("modes", {})
    alarms = st.get("alarms", {})
    lines = [
        f"state {st.get('state')}  tick {st.get('k')}  controller {st.get('controller')}  "
        f"link {'up' if st.get('link') else 'DOWN'}",
        f"fuel  sp {_f(sp.get('fuel_lpm'), '.4f')} L/min  "
        f"meas {_f(m.get('fuel_lpm'), '.4f')} ({q.get('fuel')})"
        f"  cmd {_f(c.get('fuel_cmd_v'), '.3f')} V  mode {modes.get('fuel')}",
        f"air   sp {_f(sp.get('air_kg_s'), '.4f')} kg/s   "
        f"meas {_f(m.get('air_kg_s'), '.4f')} ({q.get('air')})"
        f"  cmd {_f(c.get('air_cmd_v'), '.3f')} V  mode {modes.get('air')}",
        f"AFR target {_f(sp.get('afr'), 'g')}   period {_f(tm.get('period_s'), 'g')} s  "
        f"lateness {_f(tm.get('lateness_s'), '.4f')} s  tick {_f(tm.get('duration_s'), '.4f')} s  "
        f"overruns {tm.get('overruns')}  reconnects {tm.get('reconnects')}",
        "alarms: " + ("; ".join(f"{k}: {v}" for k, v in alarms.items()) if alarms else "none"),
    ]
    return "\n".join(lines)


__all__ = [
    "OperatorServer",
    "SetpointStore",
    "find_socket",
    "format_status",
    "parse_quantity",
    "request",
    "set_cli",
    "status_cli",
    "SETPOINTS_NAME",
]
