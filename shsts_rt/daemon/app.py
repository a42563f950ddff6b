"""``shsts-rt run``: assemble the daemon (config -> port -> controller -> loop -> operator socket ->
historian -> signals -> sd_notify) and run it; tear down in reverse order (AsyncExitStack).

Signals: SIGTERM / SIGINT stop the loop after the current tick, write the safe commands once, send
``STOPPING=1`` and exit 0 (bounded: well inside 2 s). SIGHUP re-reads the daemon configuration
(:func:`reload_config`: validated; applied live where that is bumpless, the rest kept and named until a
restart), then ``setpoints.yaml``: a valid edit is applied like an operator ``set`` (same bounds, AFR,
step and rate limits); a bad one is refused, logged, kept as ``setpoints.yaml.rejected`` and the file is
rewritten with the setpoints still in force.

Exit codes (interfaces.md §3): 0 clean stop; 2 bad configuration or setpoints; 3 PLC unreachable at start
when ``plc.wait_at_start`` is false; 1 anything else.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import gc
import os
import signal
import sqlite3
import stat
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any, Literal

from ..clock import Clock, MonotonicClock
from ..configutil import ConfigError
from ..io.modbus import ModbusPort
from ..io.port import PlcPort
from ..registers import RegisterMap
from ..units import lpm_to_kg_s
from . import logsetup
from .config import (
    SETPOINTS_NAME,
    SOCKET_NAME,
    DaemonConfig,
    SetpointsFile,
    envelope,
    load_daemon_config,
    validate_setpoints,
)
from .historian import Historian
from .loop import ControlLoop
from .notify import Notifier
from .operator import OperatorServer, SetpointStore, install_exception_handler

EXIT_OK, EXIT_ERROR, EXIT_CONFIG, EXIT_UNREACHABLE = 0, 1, 2, 3
# run --emulator: (cfg, regmap, "lockstep" | "realtime") -> an async context manager whose value has .port
PlcServerFactory = Callable[[DaemonConfig, RegisterMap, Literal["lockstep", "realtime"]], Any]


def tick_line(rec: dict[str, Any], density_kg_per_l: float) -> str:
    """The readable per-tick console line of ``run`` (stdout); the AFR at the configured fuel density."""

    def f(v: Any, fmt: str) -> str:
        try:
            return format(float(v), fmt)
        except (TypeError, ValueError):
            return "-"

    afr = "-"
    try:
        fuel_kg_s = lpm_to_kg_s(float(rec["fuel_lpm"]), density_kg_per_l)
        if fuel_kg_s > 1e-4:
            afr = f"{float(rec['air_kg_s']) / fuel_kg_s:.1f}"
    except (TypeError, ValueError, KeyError):
        pass
    return (
        f"k={rec['k']:<5d} {rec['state']:<6s} "
        f"fuel {f(rec['fuel_lpm'], '7.4f')}/{f(rec['sp_fuel_lpm'], '.4f')} L/min "
        f"cmd {f(rec['fuel_cmd_v'], '6.3f')} V"
        f"{'(M)' if rec['mode_fuel'] == 'manual' else '   '} | "
        f"air {f(rec['air_kg_s'], '6.4f')}/{f(rec['sp_air_kg_s'], '.4f')} kg/s "
        f"cmd {f(rec['air_cmd_v'], '6.3f')} V"
        f"{'(M)' if rec['mode_air'] == 'manual' else '   '} | AFR {afr:>5s} | "
        f"late {1e3 * float(rec['lateness_s']):5.1f} ms | {rec['alarms'] or 'ok'}"
    )


async def run_daemon(
    cfg: DaemonConfig,
    *,
    state_dir: Path,
    plc: tuple[str, int] | None = None,
    emulator: PlcServerFactory | None = None,
    ticks: int | None = None,
    wall_period_s: float | None = None,
    quiet: bool = False,
    clock: Clock | None = None,
    port: PlcPort | None = None,
    controller: Any = None,
    ready: asyncio.Event | None = None,
    loop_out: list[ControlLoop] | None = None,
) -> int:
    """The whole daemon; the keyword arguments after ``quiet`` are for tests (a FakeClock, a port).

    ``emulator``: a factory ``(cfg, regmap, mode) -> async context manager with .port`` serving a PLC on
    127.0.0.1 for ``run --emulator`` (the CLI passes :func:`shsts_rt.sim.rig.emulator_server`: the daemon
    does not import the simulator)."""
    log = logsetup.get_logger()
    regmap = RegisterMap.from_file(cfg.plc_map_path())
    bad_dir = prepare_state_dir(state_dir)
    if bad_dir is not None:
        print(f"shsts-rt run: {bad_dir}", file=sys.stderr)
        return EXIT_CONFIG
    store = SetpointStore(state_dir / SETPOINTS_NAME, seed=cfg.setpoints_seed_path())
    try:
        sp = store.load()
    except ConfigError as exc:
        return exc.report()
    problems = validate_setpoints(cfg, sp.fuel_lpm, sp.air_kg_s, sp.afr)
    if problems:
        print(f"{store.path}: " + "; ".join(problems), file=sys.stderr)
        return EXIT_CONFIG
    if controller is None:
        from ..control import build_controller

        controller = build_controller(cfg.control, name=None)
    clock = clock or MonotonicClock()
    notifier = Notifier()
    aloop = asyncio.get_running_loop()
    async with contextlib.AsyncExitStack() as stack:
        # the state files first: a bad historian is a configuration error (exit 2), before any connection
        historian = None
        if cfg.historian.enabled:
            hist_path = state_dir / cfg.historian.file
            try:
                historian = Historian(
                    hist_path, cfg.historian.synchronous, max_size_mb=cfg.historian.max_size_mb
                )
            except (sqlite3.Error, OSError) as exc:
                print(f"shsts-rt run: historian {hist_path} cannot be opened ({exc})", file=sys.stderr)
                return EXIT_CONFIG
            stack.callback(historian.close)
        host, tcp_port = plc or (cfg.plc.host, cfg.plc.port)
        if emulator is not None and port is None:
            if not callable(emulator):
                raise TypeError(
                    "run_daemon(emulator=...) takes a PLC server factory (shsts_rt.sim.rig.emulator_server)"
                )
            mode: Literal["lockstep", "realtime"] = "lockstep" if wall_period_s is not None else "realtime"
            try:
                server_cm = emulator(cfg, regmap, mode)
            except ConfigError as exc:
                return exc.report()
            emu = await stack.enter_async_context(server_cm)
            host, tcp_port = "127.0.0.1", emu.port
            log.info("emulator started", mode=mode, host=host, port=tcp_port)
        if port is None:
            port = ModbusPort(regmap, host, tcp_port, timeout_s=cfg.plc.timeout_s)
        assert port is not None
        stack.callback(port.close)
        if not cfg.plc.wait_at_start:
            for attempt in range(cfg.plc.start_attempts):
                if await port.connect():
                    break
                if attempt + 1 < cfg.plc.start_attempts:
                    await clock.sleep_until(clock.now() + (wall_period_s or cfg.loop.period_s))
            else:
                print(
                    f"shsts-rt run: PLC at {host}:{tcp_port} unreachable after "
                    f"{cfg.plc.start_attempts} attempts",
                    file=sys.stderr,
                )
                return EXIT_UNREACHABLE
        density = envelope(cfg)[1]
        on_tick = None if quiet else (lambda rec: print(tick_line(rec, density), flush=True))
        loop = ControlLoop(
            cfg,
            port,
            controller,
            clock,
            historian,
            on_tick,
            setpoints=sp,
            persist=store.save,
            notifier=notifier,
            regmap=regmap,
            wall_period_s=wall_period_s,
            log=log,
            lockout_path=state_dir / LOCKOUT_NAME,
        )
        if loop_out is not None:
            loop_out.append(loop)
        sock_path = socket_path(cfg, state_dir)
        server = OperatorServer(loop, sock_path, cfg.operator.socket_mode)
        try:
            await server.start()
        except (RuntimeError, OSError) as exc:
            print(f"shsts-rt run: operator socket {sock_path}: {exc}", file=sys.stderr)
            return EXIT_ERROR
        stack.push_async_callback(server.close)
        stack.callback(aloop.set_exception_handler, aloop.get_exception_handler())
        install_exception_handler(aloop, log)  # EMFILE on accept: logged once, no traceback

        def on_hup() -> None:
            if cfg.source:
                reload_config(loop, cfg.source, server)  # first: stricter limits apply to the setpoints
            reload_setpoints(loop, store)

        for sig, handler in (
            (signal.SIGTERM, loop.stop),
            (signal.SIGINT, loop.stop),
            (signal.SIGHUP, on_hup),
        ):
            with contextlib.suppress(NotImplementedError, RuntimeError):
                aloop.add_signal_handler(sig, handler)
                stack.callback(aloop.remove_signal_handler, sig)
        log.info(
            "daemon started",
            plc=f"{host}:{tcp_port}",
            state_dir=str(state_dir),
            socket=str(sock_path),
            config=cfg.source or "built-in defaults",
            controller=getattr(controller, "name", "?"),
            setpoints={"fuel_lpm": sp.fuel_lpm, "air_kg_s": sp.air_kg_s, "afr": sp.afr},
        )
        notifier.ready("running" if port.connected else "waiting for PLC")
        if ready is not None:
            ready.set()
        # Move everything allocated at start-up (imports, numpy/scipy, config) out of the cyclic GC's view:
        # a generation-2 pass over it cost 11-25 ms of one tick (docs/timing.md); the tick itself makes
        # little cyclic garbage.
        gc.freeze()
        pruner = None
        if historian is not None and cfg.historian.retention_days > 0:
            pruner = aloop.create_task(retention(historian, cfg.historian, log))
        try:
            await loop.run(ticks)
        finally:
            if pruner is not None:
                pruner.cancel()
                with contextlib.suppress(asyncio.CancelledError, Exception):
                    await pruner
            await loop.shutdown()
            notifier.close()
    return EXIT_OK


STATE_DIR_MODE = 0o750
LOCKOUT_NAME = "lockout"  # present while fuel is cut by the daemon's safe state (survives a restart)


async def retention(historian: Historian, section: Any, log: Any) -> None:
    """Prune historian rows older than ``historian.retention_days``: at start, then every
    ``prune_interval_s``; in a worker thread on its own connection, never inside a tick."""
    import time

    while True:
        cutoff = time.time() - section.retention_days * 86400.0
        try:
            n = await asyncio.to_thread(historian.prune, cutoff)
            if n:
                log.info("historian pruned", rows=n, retention_days=section.retention_days)
        except (sqlite3.Error, OSError) as exc:
            log.warning("historian pruning failed", error=str(exc))
        await asyncio.sleep(section.prune_interval_s)


def prepare_state_dir(state_dir: Path) -> str | None:
    """Create the state directory if missing, set it to 0750 whatever the umask, and prove it writable
    (an exclusive probe file); one sentence naming the directory if it is not usable, else None."""
    try:
        state_dir.mkdir(parents=True, exist_ok=True, mode=STATE_DIR_MODE)
    except OSError as exc:
        return f"cannot create state directory {state_dir} ({exc.strerror or exc})"
    if not state_dir.is_dir():
        return f"state directory {state_dir} is not a directory"
    try:
        if stat.S_IMODE(state_dir.stat().st_mode) != STATE_DIR_MODE:
            os.chmod(state_dir, STATE_DIR_MODE)
    except OSError as exc:
        return f"cannot set state directory {state_dir} to mode 0750 ({exc.strerror or exc})"
    probe = state_dir / f".probe.{os.getpid()}.tmp"
    try:
        fd = os.open(probe, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
        os.close(fd)
        os.unlink(probe)
    except OSError as exc:
        return f"state directory {state_dir} is not writable ({exc.strerror or exc})"
    return None


def socket_path(cfg: DaemonConfig, state_dir: Path) -> Path:
    """operator.socket if set, else $RUNTIME_DIRECTORY/shsts-rt.sock (systemd), else
    <state_dir>/shsts-rt.sock."""
    if cfg.operator.socket:
        return Path(cfg.operator.socket)
    runtime = os.environ.get("RUNTIME_DIRECTORY")
    if runtime:
        return Path(runtime.split(":")[0]) / SOCKET_NAME
    return state_dir / SOCKET_NAME


# sections (or keys) that a running daemon cannot take over: they stay as started, named in the log
RESTART_ONLY = ("plc", "loop", "quality", "control", "state_dir")
RESTART_ONLY_KEYS = {"operator": ("socket", "socket_mode"), "historian": ("enabled", "file", "synchronous")}


def reload_config(loop: ControlLoop, path: str | Path, server: OperatorServer | None = None) -> bool:
    """SIGHUP: re-read the daemon configuration. Invalid: refused, the running one kept, the problems
    logged. Valid: fallback, limits, the operator limits, historian retention / size cap and log are
    applied at once (bumpless: nothing there moves an output); what cannot change while running (PLC
    address, period, quality models, controllers, state dir, socket, historian file) is kept and named
    in the log until a restart."""
    import dataclasses

    try:
        new = load_daemon_config(path)
    except ConfigError as exc:
        loop.log.error("daemon configuration reload refused", file=str(path), reason="; ".join(exc.lines()))
        return False
    old = loop.cfg
    kept = [name for name in RESTART_ONLY if getattr(new, name) != getattr(old, name)]
    sections: dict[str, Any] = {}
    for name in ("fallback", "limits", "operator", "historian", "log"):
        sec_new, sec_old = getattr(new, name), getattr(old, name)
        fixed = RESTART_ONLY_KEYS.get(name, ())
        for key in fixed:
            if getattr(sec_new, key) != getattr(sec_old, key):
                kept.append(f"{name}.{key}")
        sections[name] = dataclasses.replace(sec_new, **{k: getattr(sec_old, k) for k in fixed})
    applied = [name for name, sec in sections.items() if sec != getattr(old, name)]
    cfg = dataclasses.replace(old, **sections)
    loop.cfg = cfg
    loop.fb.cfg = cfg.fallback
    if loop.historian is not None and cfg.historian.max_size_mb != old.historian.max_size_mb:
        loop.historian.set_max_size_mb(cfg.historian.max_size_mb)
    if server is not None:
        server.max_connections = cfg.operator.max_connections
        server.timeout_s = cfg.operator.request_timeout_s
    if cfg.log != old.log:
        logsetup.configure(cfg.log.format, cfg.log.level)
    loop.log.info(
        "daemon configuration reloaded",
        file=str(path),
        applied=",".join(applied) or "nothing changed",
        kept_until_restart=",".join(kept) or "none",
    )
    return True


def reload_setpoints(loop: ControlLoop, store: SetpointStore) -> bool:
    """SIGHUP: apply an edited setpoints.yaml, or refuse it and keep (and rewrite) the old setpoints.

    Never raises: an unreadable, binary or invalid file, or a read-only state directory, leaves the
    setpoints in force, logs why, and keeps the refused file as ``setpoints.yaml.rejected`` where it can."""
    try:
        text = store.path.read_bytes()
    except OSError as exc:
        loop.log.error("setpoints reload failed", file=str(store.path), error=str(exc))
        return False
    try:
        new: SetpointsFile = store.load()
        reply = loop.ops.set_setpoints(new.fuel_lpm, new.air_kg_s, new.afr, source="SIGHUP")
        ok, msg = reply.ok, reply.message
        if ok:
            for ch, mode in (("fuel", new.fuel_mode), ("air", new.air_mode)):
                if loop.ops.modes[ch] != mode:
                    r = loop.ops.set_mode(ch, mode)
                    ok, msg = ok and r.ok, r.message if not r.ok else msg
    except ConfigError as exc:
        ok, msg = False, "refused: " + "; ".join(exc.lines())
    if not ok:
        kept: str | None = None
        try:
            kept = str(store.save_rejected(text))
            store.save(loop.ops.setpoints_file())
        except OSError as exc:
            loop.log.error("setpoints file not restored", file=str(store.path), error=str(exc))
        loop.log.error("setpoints reload refused", reason=msg, rejected_copy=kept)
        return False
    loop.log.info("setpoints reloaded", file=str(store.path))
    return True


def tick_lines_wanted(ns: argparse.Namespace) -> bool:
    """The per-tick console line: ``--tick-lines`` / ``--quiet`` decide; by default only on a terminal and
    never under systemd (the journal carries the JSON log lines only)."""
    if getattr(ns, "quiet", False):
        return False
    choice = getattr(ns, "tick_lines", None)
    if choice is not None:
        return bool(choice)
    try:
        tty = sys.stdout.isatty()
    except (ValueError, OSError):
        tty = False
    return tty and not logsetup.under_systemd()


def run_cli(ns: argparse.Namespace, emulator: PlcServerFactory | None = None) -> int:
    """``shsts-rt run``; ``emulator``: the PLC server factory for ``--emulator`` (the CLI's, see cli.py)."""
    from ..paths import find_config

    if ns.emulator and emulator is None:
        print(
            "shsts-rt run: --emulator given but no emulator to start (use the shsts-rt CLI)", file=sys.stderr
        )
        return EXIT_ERROR

    config_path, _how = find_config(ns.config)
    try:
        cfg = load_daemon_config(config_path)
    except ConfigError as exc:
        return exc.report()
    logsetup.configure(cfg.log.format, cfg.log.level)
    state_dir = Path(ns.state_dir) if ns.state_dir else cfg.state_path()
    bad_dir = prepare_state_dir(state_dir)
    if bad_dir is not None:
        print(f"shsts-rt run: {bad_dir}", file=sys.stderr)
        return EXIT_CONFIG
    try:
        return asyncio.run(
            run_daemon(
                cfg,
                state_dir=state_dir,
                plc=ns.plc,
                emulator=emulator if ns.emulator else None,
                ticks=ns.ticks,
                wall_period_s=ns.wall_period,
                quiet=not tick_lines_wanted(ns),
            )
        )
    except KeyboardInterrupt:
        return EXIT_OK
