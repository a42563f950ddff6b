"""deploy/install.sh into a temporary root, then the installed daemon started the way the unit starts it
(its ExecStart, Environment, WorkingDirectory, StateDirectory/RuntimeDirectory as STATE_DIRECTORY /
RUNTIME_DIRECTORY, a NOTIFY_SOCKET this test reads, INVOCATION_ID as under systemd) against the installed
emulator: READY=1, ticks (WATCHDOG=1 per tick), `status` over the socket, JSON-only log lines, no per-tick
console line, SIGTERM -> STOPPING=1 and exit 0. Then uninstall.sh.

Offline: the wheel is built with --no-build-isolation and installed with PIP_NO_INDEX/PIP_NO_DEPS into a
venv created beforehand (install.sh reuses an existing venv) that sees the test venv's dependencies via a
.pth line.
Run as the current user (a temporary root has no service user; install.sh --root skips creating it).
"""

from __future__ import annotations

import json
import os
import selectors
import shutil
import signal
import socket
import subprocess
import time
from pathlib import Path

import pytest
from conftest import offline_venv

REPO = Path(__file__).resolve().parent.parent
INSTALL = REPO / "deploy" / "install.sh"
UNINSTALL = REPO / "deploy" / "uninstall.sh"

pytestmark = pytest.mark.skipif(shutil.which("bash") is None, reason="needs bash")


def _clean_env() -> dict[str, str]:
    drop = ("PYTHON", "SHSTS_RT", "VIRTUAL_ENV", "NOTIFY_SOCKET", "INVOCATION_ID", "JOURNAL_STREAM")
    env = {k: v for k, v in os.environ.items() if not k.startswith(drop)}
    env.pop("STATE_DIRECTORY", None)
    env.pop("RUNTIME_DIRECTORY", None)
    return env


def _unit(root: Path) -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in (root / "etc/systemd/system/shsts-rt.service").read_text().splitlines():
        if "=" in line and not line.startswith("#"):
            k, v = line.split("=", 1)
            out.setdefault(k.strip(), []).append(v.strip())
    return out


@pytest.fixture(scope="module")
def installed(tmp_path_factory: pytest.TempPathFactory, built_wheel: Path) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("install")
    whl = built_wheel
    root = tmp / "root"
    offline_venv(root / "opt/shsts-rt/.venv", with_pip=True)
    env = _clean_env() | {"PIP_NO_INDEX": "1", "PIP_NO_DEPS": "1"}
    cmd = ["bash", str(INSTALL), "--root", str(root), "--source", str(whl)]
    first = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert first.returncode == 0, first.stdout + first.stderr
    # the operator edits the configuration; a second run (an upgrade) must keep the edit
    cfg = root / "etc/shsts-rt/shsts-rt.yaml"
    cfg.write_text(cfg.read_text().replace("  port: 5020", "  port: 5999", 1))
    second = subprocess.run(cmd, env=env, capture_output=True, text=True, timeout=300)
    assert second.returncode == 0, second.stdout + second.stderr
    return {"root": root, "tmp": tmp, "first": first, "second": second}  # type: ignore[dict-item]


def test_install_lays_out_the_files_and_is_idempotent(installed):
    root = installed["root"]
    assert (root / "opt/shsts-rt/.venv/bin/shsts-rt").is_file()
    assert os.readlink(root / "usr/local/bin/shsts-rt") == "/opt/shsts-rt/.venv/bin/shsts-rt"
    assert (root / "etc/systemd/system/shsts-rt.service").read_bytes() == (
        REPO / "deploy/shsts-rt.service"
    ).read_bytes()
    names = sorted(p.name for p in (root / "etc/shsts-rt").iterdir())
    assert names == ["plant.yaml", "plc.yaml", "setpoints.yaml", "shsts-rt.yaml"]
    assert "  port: 5999" in (root / "etc/shsts-rt/shsts-rt.yaml").read_text()  # kept on the second run
    assert installed["second"].stdout.count("kept ") == 4  # type: ignore[attr-defined]
    assert "Traceback" not in installed["first"].stderr + installed["second"].stderr  # type: ignore[attr-defined]


def _readline(proc: subprocess.Popen[str], timeout: float) -> str:
    sel = selectors.DefaultSelector()
    assert proc.stdout is not None
    sel.register(proc.stdout, selectors.EVENT_READ)
    if sel.select(timeout=timeout):
        return proc.stdout.readline()
    return ""


def _datagrams(sock: socket.socket, until: float) -> list[dict[str, str]]:
    out = []
    while time.monotonic() < until:
        sock.settimeout(max(0.01, until - time.monotonic()))
        try:
            data = sock.recv(4096).decode()
        except TimeoutError:
            break
        out.append(dict(line.split("=", 1) for line in data.splitlines() if "=" in line))
        if "READY" in out[-1] or "STOPPING" in out[-1]:
            break
    return out


def test_installed_daemon_starts_like_the_unit_and_stops_on_sigterm(installed):
    root, tmp = installed["root"], installed["tmp"]
    venv_bin = root / "opt/shsts-rt/.venv/bin"
    emu = subprocess.Popen(
        [str(venv_bin / "shsts-rt"), "emulator", "--port", "0"],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        env=_clean_env(),
    )
    try:
        line = _readline(emu, 30)
        assert line.startswith("listening on 127.0.0.1:"), line
        port = int(line.rsplit(":", 1)[1])
        cfg = root / "etc/shsts-rt/shsts-rt.yaml"
        cfg.write_text(cfg.read_text().replace("  port: 5999", f"  port: {port}", 1))

        unit = _unit(root)
        argv = unit["ExecStart"][0].split()
        # the unit's paths, inside the temporary root
        argv = [str(root) + a if a.startswith(("/opt/", "/etc/")) else a for a in argv]
        state = root / "var/lib" / unit["StateDirectory"][0]
        runtime = root / "run" / unit["RuntimeDirectory"][0]
        for d in (state, runtime):
            d.mkdir(parents=True, exist_ok=True)
        assert unit["WorkingDirectory"] == ["/var/lib/shsts-rt"]
        notify_path = tmp / "notify.sock"
        notify = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        notify.bind(str(notify_path))
        env = _clean_env() | {
            "STATE_DIRECTORY": str(state),
            "RUNTIME_DIRECTORY": str(runtime),
            "NOTIFY_SOCKET": str(notify_path),
            "INVOCATION_ID": "0123456789abcdef0123456789abcdef",
        }
        for e in unit.get("Environment", []):
            k, v = e.split("=", 1)
            env[k] = v
        daemon = subprocess.Popen(
            argv, cwd=state, env=env, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
        )
        try:
            msgs = _datagrams(notify, time.monotonic() + 30)
            assert msgs and msgs[-1].get("READY") == "1", (msgs, daemon.poll())
            # ticks: one WATCHDOG=1 at the end of every completed tick
            watchdogs = 0
            deadline = time.monotonic() + 20
            while watchdogs < 3 and time.monotonic() < deadline:
                notify.settimeout(deadline - time.monotonic())
                try:
                    if b"WATCHDOG=1" in notify.recv(4096):
                        watchdogs += 1
                except TimeoutError:
                    break
            assert watchdogs >= 3
            st = subprocess.run(
                [str(venv_bin / "shsts-rt"), "status", "--json"],
                env=_clean_env() | {"RUNTIME_DIRECTORY": str(runtime)},
                capture_output=True,
                text=True,
                timeout=30,
            )
            assert st.returncode == 0, st.stderr
            status = json.loads(st.stdout)
            assert status["k"] >= 2 and status["link"] is True
            daemon.send_signal(signal.SIGTERM)
            out, err = daemon.communicate(timeout=15)
        finally:
            if daemon.poll() is None:
                daemon.kill()
                daemon.wait()
        assert daemon.returncode == 0, err
        rest = _datagrams(notify, time.monotonic() + 2)
        assert any(m.get("STOPPING") == "1" for m in rest)
        notify.close()
        assert out == ""  # no per-tick console line under systemd
        lines = [ln for ln in err.splitlines() if ln.strip()]
        assert lines, "the daemon logged nothing"
        for ln in lines:
            json.loads(ln)  # the journal carries JSON lines only
        assert any(json.loads(ln).get("event") == "daemon started" for ln in lines)
        assert (state / "historian.sqlite").is_file()
    finally:
        emu.terminate()
        emu.wait(timeout=10)


def test_uninstall_keeps_configuration_unless_purged(installed, tmp_path):
    root = tmp_path / "root"
    shutil.copytree(installed["root"], root, symlinks=True)
    r = subprocess.run(
        ["bash", str(UNINSTALL), "--root", str(root)], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0, r.stderr
    assert not (root / "opt/shsts-rt").exists()
    assert not (root / "usr/local/bin/shsts-rt").is_symlink()
    assert not (root / "etc/systemd/system/shsts-rt.service").exists()
    assert (root / "etc/shsts-rt/shsts-rt.yaml").is_file()
    r = subprocess.run(
        ["bash", str(UNINSTALL), "--root", str(root), "--purge"], capture_output=True, text=True, timeout=60
    )
    assert r.returncode == 0, r.stderr
    assert not (root / "etc/shsts-rt").exists()
