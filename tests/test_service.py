"""The service: systemd unit, sd_notify on a real AF_UNIX datagram socket, SIGTERM / SIGKILL of a real
`shsts-rt run` process against the emulator (lockstep, small wall period), `run --emulator` + `status`.

The subprocess tests wait on the daemon's own output lines (event-driven readline with a generous upper
bound), never on fixed sleeps.
"""

from __future__ import annotations

import asyncio
import os
import shutil
import signal
import socket
import sqlite3
import subprocess
import sys
import time
from pathlib import Path

import pytest

from shsts_rt.clock import FakeClock
from shsts_rt.daemon.app import run_daemon
from shsts_rt.daemon.config import load_daemon_config
from shsts_rt.daemon.notify import Notifier
from shsts_rt.registers import RegisterMap
from shsts_rt.sim.emulator.plc import PlcCore
from shsts_rt.sim.emulator.server import Emulator
from shsts_rt.sim.plant import Plant, load_plant_config
from shsts_rt.sim.rig import emulator_server

REPO = Path(__file__).resolve().parent.parent
UNIT = REPO / "deploy" / "shsts-rt.service"
FUEL_068 = 0.068 * 60 / 0.78


def _env() -> dict[str, str]:
    env = {
        k: v for k, v in os.environ.items() if k not in ("NOTIFY_SOCKET", "JOURNAL_STREAM", "INVOCATION_ID")
    }
    env["PYTHONUNBUFFERED"] = "1"
    return env


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_unit_file_passes_systemd_analyze_verify():
    res = subprocess.run(
        ["systemd-analyze", "verify", str(UNIT)], capture_output=True, text=True, timeout=60, cwd=UNIT.parent
    )
    assert res.returncode == 0, res.stderr
    assert "shsts-rt.service" not in res.stderr, res.stderr  # no warnings about our unit either


def _unit(path: Path) -> dict[str, dict[str, list[str]]]:
    """The unit file as {section: {key: [values, in order]}} (a key may repeat, e.g. SystemCallFilter)."""
    units: dict[str, dict[str, list[str]]] = {}
    section = None
    for raw in path.read_text().splitlines():
        line = raw.strip()
        if not line or line.startswith(("#", ";")):
            continue
        if line.startswith("[") and line.endswith("]"):
            section = units.setdefault(line[1:-1], {})
            continue
        assert section is not None and "=" in line, raw
        key, _, value = line.partition("=")
        section.setdefault(key.strip(), []).append(value.strip())
    return units


def test_unit_file_has_the_service_contract():
    unit = _unit(UNIT)
    assert set(unit) == {"Unit", "Service", "Install"}
    expected = {
        "Unit": {"StartLimitIntervalSec": "300", "StartLimitBurst": "5", "After": "network-online.target"},
        "Service": {
            "Type": "notify",
            "NotifyAccess": "main",
            "WatchdogSec": "5s",
            "Restart": "on-failure",
            "RestartSec": "2s",
            "TimeoutStopSec": "10s",
            "KillMode": "mixed",
            "User": "shsts-rt",
            "Group": "shsts-rt",
            "ProtectSystem": "strict",
            "StateDirectory": "shsts-rt",
            "RuntimeDirectory": "shsts-rt",
            "WorkingDirectory": "/var/lib/shsts-rt",
            "NoNewPrivileges": "true",
            "CapabilityBoundingSet": "",
            "IPAddressDeny": "any",
        },
        "Install": {"WantedBy": "multi-user.target"},
    }
    for section, keys in expected.items():
        for key, value in keys.items():
            assert unit[section].get(key) == [value], (section, key, unit[section].get(key))
    exec_start = unit["Service"]["ExecStart"]
    assert len(exec_start) == 1 and exec_start[0].split()[1:3] == ["/opt/shsts-rt/.venv/bin/shsts-rt", "run"]
    assert unit["Service"]["SystemCallFilter"] == ["@system-service", "~@privileged @resources"]


def _dgram(path: Path) -> socket.socket:
    s = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    s.bind(str(path))
    s.setblocking(False)
    return s


def _drain(s: socket.socket) -> list[str]:
    out = []
    while True:
        try:
            out.append(s.recv(4096).decode())
        except BlockingIOError:
            return out


def test_notifier_sends_datagrams_and_handles_abstract_names(tmp_path):
    s = _dgram(tmp_path / "notify")
    n = Notifier(str(tmp_path / "notify"))
    assert n.ready("running") and n.watchdog() and n.stopping()
    assert _drain(s) == ["READY=1\nSTATUS=running", "WATCHDOG=1", "STOPPING=1\nSTATUS=stopping"]
    a = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    name = f"shsts-rt-test-{os.getpid()}"
    a.bind("\0" + name)
    a.setblocking(False)
    assert Notifier("@" + name).watchdog()
    assert _drain(a) == ["WATCHDOG=1"]
    assert not Notifier("").watchdog()  # outside systemd: a no-op
    assert not Notifier(str(tmp_path / "gone")).watchdog()  # systemd gone: never raises


async def test_daemon_notifies_ready_watchdog_per_tick_and_stopping(tmp_path, monkeypatch):
    s = _dgram(tmp_path / "notify")
    monkeypatch.setenv("NOTIFY_SOCKET", str(tmp_path / "notify"))
    cfg = load_daemon_config()
    rc = await run_daemon(
        cfg,
        state_dir=tmp_path / "state",
        emulator=emulator_server,
        ticks=4,
        wall_period_s=1.0,
        quiet=True,
        clock=FakeClock(),
    )
    assert rc == 0
    msgs = _drain(s)
    assert msgs[0].startswith("READY=1\nSTATUS=")
    assert msgs.count("WATCHDOG=1") == 4  # one per completed tick, sent by the tick itself
    assert msgs[-1].startswith("STOPPING=1")
    assert msgs.index("WATCHDOG=1") > 0 and all(
        m.startswith("STATUS=") or m == "WATCHDOG=1" for m in msgs[1:-1]
    ), msgs


async def _start_daemon(tmp_path: Path, port: int, *extra: str) -> tuple[asyncio.subprocess.Process, Path]:
    state = tmp_path / "state"
    errlog = open(tmp_path / "stderr.log", "w")  # noqa: SIM115 - closed with the process
    proc = await asyncio.create_subprocess_exec(
        sys.executable,
        "-m",
        "shsts_rt",
        "run",
        "--plc",
        f"127.0.0.1:{port}",
        "--wall-period",
        "0.05",
        "--state-dir",
        str(state),
        "--tick-lines",
        *extra,
        stdout=asyncio.subprocess.PIPE,
        stderr=errlog,
        env=_env(),
        cwd=tmp_path,
    )
    errlog.close()
    return proc, state


async def _tick_lines(proc: asyncio.subprocess.Process, n: int, bound_s: float = 60.0) -> list[str]:
    lines: list[str] = []
    async with asyncio.timeout(bound_s):
        while len(lines) < n:
            raw = await proc.stdout.readline()  # type: ignore[union-attr]
            assert raw, "daemon exited early"
            if raw.startswith(b"k="):
                lines.append(raw.decode())
    return lines


def _running_emulator() -> Emulator:
    regmap = RegisterMap.from_file()
    plant = Plant(load_plant_config(), seed=0)
    core = PlcCore(plant, regmap, mode="lockstep", period_s=1.0)
    core.preset(*plant.settle(FUEL_068, 1.0))
    core.refresh_inputs()
    return Emulator(core, host="127.0.0.1", port=0)


async def test_sigterm_writes_the_safe_state_and_exits_0(tmp_path):
    async with _running_emulator() as emu:
        proc, _ = await _start_daemon(tmp_path, emu.port)
        try:
            await _tick_lines(proc, 5)
            assert emu.core.holding_values["fuel_cmd"] > 3.0  # it is controlling the running plant
            t = time.perf_counter()
            proc.send_signal(signal.SIGTERM)
            async with asyncio.timeout(10):
                rc = await proc.wait()
            took = time.perf_counter() - t
        finally:
            if proc.returncode is None:
                proc.kill()
                await proc.wait()
        assert rc == 0, (tmp_path / "stderr.log").read_text()
        hv = emu.core.holding_values
        assert hv["fuel_cmd"] == 0.0 and hv["air_cmd"] == 0.0
        print(f"SIGTERM -> exit 0 in {took:.3f} s")


async def test_sigkill_leaves_every_completed_tick_in_the_historian(tmp_path):
    async with _running_emulator() as emu:
        proc, state = await _start_daemon(tmp_path, emu.port)
        try:
            lines = await _tick_lines(proc, 12)
            proc.kill()  # SIGKILL: no clean-up at all
            await proc.wait()
        finally:
            if proc.returncode is None:
                proc.kill()
                await proc.wait()
    db = sqlite3.connect(state / "historian.sqlite")
    ks = [k for (k,) in db.execute("SELECT k FROM ticks ORDER BY id")]
    printed = [int(line.split()[0][2:]) for line in lines]
    # every tick printed was recorded first; the rows are the ticks 0..n-1 with no gap
    assert ks[: len(printed)] == printed
    assert ks == list(range(len(ks)))
    cols = [r[1] for r in db.execute("PRAGMA table_info(ticks)")]
    for c in (
        "time",
        "sp_fuel_lpm",
        "fuel_lpm",
        "fuel_cmd_v",
        "q_fuel",
        "alarms",
        "lateness_s",
        "c_fuel.pred",
    ):
        assert c in cols, c


def _line_with(proc: subprocess.Popen, text: str, bound: int = 400) -> str:
    for _ in range(bound):  # bounded: one line per 0.1 s tick
        line = proc.stdout.readline()  # type: ignore[union-attr]
        assert line, "daemon exited early"
        if text in line:
            return line
    raise AssertionError(f"no tick line with {text!r}")


def _cli(cwd: Path, *argv: str) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "shsts_rt", *argv],
        capture_output=True,
        text=True,
        env=_env(),
        cwd=cwd,
        timeout=60,
    )


def test_run_emulator_status_set_sighup_and_restart_with_default_paths(tmp_path):
    """The README's first command: `shsts-rt run --emulator` shows a line per tick; `status` and `set`
    (no flags, same working directory) find the daemon's socket in ./state; a change is persisted, an
    edit + SIGHUP is applied, and a restarted daemon resumes the last setpoints."""
    argv = [sys.executable, "-m", "shsts_rt", "run", "--emulator", "--wall-period", "0.1", "--tick-lines"]
    proc = subprocess.Popen(
        argv, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, env=_env(), cwd=tmp_path, text=True
    )
    try:
        first = _line_with(proc, "k=2 ")
        assert "fuel" in first and "air" in first and "L/min" in first and "kg/s" in first
        st = _cli(tmp_path, "status")
        assert st.returncode == 0, st.stderr
        assert "state normal" in st.stdout and "fuel    5.2308 L/min" in st.stdout
        assert (tmp_path / "state" / "shsts-rt.sock").exists()
        res = _cli(tmp_path, "set", "fuel", "5.0", "L/min")
        assert res.returncode == 0 and "accepted" in res.stdout, res.stderr
        _line_with(proc, "/5.0000 L/min")
        bad = _cli(tmp_path, "set", "fuel", "9", "L/min")
        assert bad.returncode == 2 and "refused" in bad.stderr
        sp_file = tmp_path / "state" / "setpoints.yaml"
        assert "fuel_lpm: 5.0" in sp_file.read_text()
        sp_file.write_text("fuel_lpm: 4.8\nair_kg_s: 1.0\nafr: 14.7\n")
        proc.send_signal(signal.SIGHUP)
        _line_with(proc, "/4.8000 L/min")
    finally:
        proc.send_signal(signal.SIGTERM)
        rc = proc.wait(timeout=20)
    assert rc == 0
    again = _cli(tmp_path, "run", "--emulator", "--wall-period", "0.02", "--ticks", "2", "--tick-lines")
    assert again.returncode == 0, again.stderr
    assert "/4.8000 L/min" in again.stdout.splitlines()[0]


def test_run_ticks_stops_cleanly_and_export_writes_csv(tmp_path):
    res = subprocess.run(
        [
            sys.executable,
            "-m",
            "shsts_rt",
            "run",
            "--emulator",
            "--ticks",
            "3",
            "--wall-period",
            "0.02",
            "--state-dir",
            str(tmp_path),
            "--tick-lines",
        ],
        capture_output=True,
        text=True,
        env=_env(),
        timeout=60,
    )
    assert res.returncode == 0, res.stderr
    assert sum(line.startswith("k=") for line in res.stdout.splitlines()) == 3
    out = tmp_path / "h.csv"
    exp = subprocess.run(
        [sys.executable, "-m", "shsts_rt", "export", "--state-dir", str(tmp_path), "--out", str(out)],
        capture_output=True,
        text=True,
        env=_env(),
        timeout=60,
    )
    assert exp.returncode == 0, exp.stderr
    rows = out.read_text().splitlines()
    assert rows[0].startswith("time_iso,time,k,state,") and len(rows) == 4


def test_bad_config_exits_2_with_the_key_path(tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("loop: {period_s: 0}\n")
    res = subprocess.run(
        [sys.executable, "-m", "shsts_rt", "run", "--config", str(bad), "--state-dir", str(tmp_path)],
        capture_output=True,
        text=True,
        env=_env(),
        timeout=60,
    )
    assert res.returncode == 2
    assert "loop.period_s" in res.stderr


def test_logs_are_json_lines_under_systemd_and_console_otherwise(monkeypatch, capsys):
    import json

    from shsts_rt.daemon import logsetup

    monkeypatch.setenv("INVOCATION_ID", "0123456789abcdef")
    logsetup.configure()
    logsetup.get_logger().warning("alarm raised", alarm="fuel_bad", reason="fuel_flow reading is nan")
    out, err = capsys.readouterr()
    assert out == ""  # never on stdout (tick lines, status --json)
    rec = json.loads(err.strip().splitlines()[-1])
    assert rec["event"] == "alarm raised" and rec["alarm"] == "fuel_bad" and rec["level"] == "warning"
    monkeypatch.delenv("INVOCATION_ID")
    monkeypatch.delenv("JOURNAL_STREAM", raising=False)
    logsetup.configure()
    logsetup.get_logger().info("state change", new="hold")
    err = capsys.readouterr().err
    assert "state change" in err and not err.lstrip().startswith("{")
