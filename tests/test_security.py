"""Security (issue 6, part 5): nothing listens beyond loopback unless configured, the operator socket is
owner/group only, the daemon writes only the mapped holding registers and only in range (even when its
controller goes mad), YAML is read with ``yaml.safe_load`` only, and the systemd unit is sandboxed
(``systemd-analyze security`` exposure score).
"""

from __future__ import annotations

import ast
import asyncio
import inspect
import math
import os
import re
import shutil
import socket
import stat
import struct
import subprocess
from pathlib import Path

import pytest

from shsts_rt.cli import build_parser
from shsts_rt.clock import FakeClock
from shsts_rt.control.api import ControlOutput
from shsts_rt.daemon.app import run_daemon
from shsts_rt.daemon.config import load_daemon_config
from shsts_rt.registers import RegisterMap
from shsts_rt.sim.emulator.plc import PlcCore
from shsts_rt.sim.emulator.server import Emulator
from shsts_rt.sim.plant import Plant, load_plant_config
from shsts_rt.sim.rig import emulator_server

REPO = Path(__file__).resolve().parent.parent
PKG = REPO / "shsts_rt"
UNIT = REPO / "deploy" / "shsts-rt.service"


def listening_tcp_sockets() -> list[tuple[str, int]]:
    """(address, port) of every TCP socket in LISTEN state owned by this process (via /proc)."""
    inodes = set()
    for fd in os.listdir("/proc/self/fd"):
        try:
            target = os.readlink(f"/proc/self/fd/{fd}")
        except OSError:
            continue
        m = re.fullmatch(r"socket:\[(\d+)\]", target)
        if m:
            inodes.add(m.group(1))
    out = []
    for table, v6 in (("/proc/net/tcp", False), ("/proc/net/tcp6", True)):
        try:
            lines = Path(table).read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            f = line.split()
            local, st, inode = f[1], f[3], f[9]
            if st != "0A" or inode not in inodes:  # 0A = LISTEN
                continue
            addr_hex, port_hex = local.split(":")
            raw = bytes.fromhex(addr_hex)
            if v6:
                raw = b"".join(raw[i : i + 4][::-1] for i in range(0, 16, 4))
                addr = socket.inet_ntop(socket.AF_INET6, raw)
            else:
                addr = socket.inet_ntop(socket.AF_INET, raw[::-1])
            out.append((addr, int(port_hex, 16)))
    return out


def _loopback(addr: str) -> bool:
    return addr.startswith("127.") or addr == "::1"


pytestmark = pytest.mark.skipif(not Path("/proc/self/fd").exists(), reason="needs Linux /proc")


# ------------------------------------------------------------------------------------------- listening
def test_emulator_defaults_to_loopback():
    assert inspect.signature(Emulator.__init__).parameters["host"].default == "127.0.0.1"
    assert build_parser().parse_args(["emulator"]).host == "127.0.0.1"
    assert load_daemon_config().plc.host == "127.0.0.1"


async def test_a_started_emulator_listens_on_loopback_only():
    core = PlcCore(Plant(load_plant_config(), seed=0), RegisterMap.from_file(), mode="lockstep")
    before = set(listening_tcp_sockets())
    async with Emulator(core, port=0) as emu:
        new = set(listening_tcp_sockets()) - before
        assert new, "the emulator's listener was not found in /proc/net/tcp"
        assert all(_loopback(a) for a, _ in new), new
        assert any(p == emu.port for _, p in new)


async def test_daemon_with_emulator_listens_only_on_loopback_and_socket_is_0660(tmp_path):
    """``shsts-rt run --emulator``: every TCP listener of the process is on loopback, the operator interface
    is a Unix socket with mode 0660 even under a permissive umask, and no TCP port is opened for it."""
    cfg = load_daemon_config()
    state = tmp_path / "s"
    state.mkdir()
    (state / "setpoints.yaml").write_text("fuel_lpm: 0.0\nair_kg_s: 0.0\nafr: 14.7\n")
    seen: dict[str, object] = {}
    loops: list = []

    def on_tick(rec):
        seen.setdefault("listeners", listening_tcp_sockets())
        sock = state / "shsts-rt.sock"
        seen.setdefault("mode", stat.S_IMODE(os.stat(sock).st_mode))
        seen.setdefault("is_socket", stat.S_ISSOCK(os.stat(sock).st_mode))

    before = set(listening_tcp_sockets())
    old = os.umask(0)  # the daemon must not rely on a strict umask
    try:
        ready = asyncio.Event()
        task = asyncio.get_running_loop().create_task(
            run_daemon(
                cfg,
                state_dir=state,
                emulator=emulator_server,
                ticks=5,
                wall_period_s=1.0,
                quiet=True,
                clock=FakeClock(),
                ready=ready,
                loop_out=loops,
            )
        )
        await asyncio.wait_for(ready.wait(), 10)
        loops[0].on_tick = on_tick
        assert await asyncio.wait_for(task, 20) == 0
    finally:
        os.umask(old)
    listeners = set(seen["listeners"]) - before
    assert listeners and all(_loopback(a) for a, _ in listeners), listeners
    assert len(listeners) == 1  # the in-process emulator only: the operator interface is not TCP
    assert seen["is_socket"] and seen["mode"] == 0o660, oct(seen["mode"])
    assert loops[0].port.host == "127.0.0.1"


# ------------------------------------------------------------------------------------------- what is written
class MadController:
    """A controller gone wrong: absurd, negative, non-finite outputs in turn."""

    name = "mad"
    OUTPUTS = [
        (1e6, 1e6),
        (-1e6, -1e6),
        (math.nan, 0.0),
        (0.0, math.inf),
        (11.0, -10.5),
        (-0.1, 10.1),
        (5.0, 0.0),
        (math.inf, -math.inf),
        (9.99, -9.99),
        (3.0, 0.1),
    ]

    def __init__(self) -> None:
        self.i = 0

    def initialise(self, sp, meas, fuel_cmd_v, air_cmd_v) -> None:
        pass

    def step(self, sp, meas, dt, manual=None) -> ControlOutput:
        f, a = self.OUTPUTS[self.i % len(self.OUTPUTS)]
        self.i += 1
        return ControlOutput(f, a)

    def track(self, fuel_cmd_v, air_cmd_v) -> None:
        pass


async def test_daemon_writes_only_mapped_holding_registers_within_range(rel_rig):
    """Every request the daemon puts on the wire (seen by the proxy): FC3/FC4 reads of the mapped blocks
    and FC16 writes of exactly HR 0-5, every value in its range, even with a controller returning 1e6 V,
    -1e6 V, NaN and inf; the PLC never has to reject a write."""
    async with rel_rig(proxy=True, controller=MadController()) as (rig, proxy, log):
        recs = []
        for _ in range(40):
            (rec,) = await rig.run(1)
            recs.append(rec)
            if rec["state"] != "normal":  # after the NaN hold: let it recover and continue
                rig.loop.ops.request_reset()
        rm = rig.core.regmap
        frames = list(proxy.requests)
    assert frames and set(proxy.function_codes) <= {3, 4, 16}, dict(proxy.function_codes)
    writes = 0
    for f in frames:
        unit, fc = f[6], f[7]
        assert unit == rm.unit_id
        address, count = struct.unpack(">HH", f[8:12])
        if fc == 4:
            assert (address, count) == (rm.input_start, rm.input_count)
        elif fc == 3:
            assert (address, count) == (rm.holding_start, rm.holding_count)
        else:
            writes += 1
            assert (address, count) == (rm.holding_start, rm.holding_count)
            regs = list(struct.unpack(f">{count}H", f[13 : 13 + 2 * count]))
            values = rm.decode_holding(regs)
            assert not rm.holding_violations(values), values
    assert writes >= 20
    assert not any("write_refused" in r["alarms"] for r in recs)
    limited = ",".join(r["limited"] for r in recs)
    assert "fuel_range" in limited and "air_range" in limited  # the clamp acted, visibly
    assert any("controller_error" in r["alarms"] for r in recs)  # NaN/inf was caught, not written


# ------------------------------------------------------------------------------------------- code rules
UNSAFE_YAML = {
    "load",
    "load_all",
    "full_load",
    "full_load_all",
    "unsafe_load",
    "unsafe_load_all",
    "Loader",
    "UnsafeLoader",
    "FullLoader",
}


def test_yaml_safe_load_only_and_no_eval_or_pickle():
    problems = []
    for f in PKG.rglob("*.py"):
        tree = ast.parse(f.read_text(encoding="utf-8"))
        for node in ast.walk(tree):
            if (
                isinstance(node, ast.Attribute)
                and isinstance(node.value, ast.Name)
                and node.value.id == "yaml"
                and node.attr in UNSAFE_YAML
            ):
                problems.append(f"{f.relative_to(REPO)}:{node.lineno}: yaml.{node.attr}")
            if isinstance(node, ast.keyword) and node.arg == "Loader":
                problems.append(f"{f.relative_to(REPO)}:{node.lineno}: Loader=")
            if (
                isinstance(node, ast.Call)
                and isinstance(node.func, ast.Name)
                and node.func.id in ("eval", "exec")
            ):
                problems.append(f"{f.relative_to(REPO)}:{node.lineno}: {node.func.id}()")
            if isinstance(node, ast.Import | ast.ImportFrom):
                names = [a.name for a in node.names] + [getattr(node, "module", None) or ""]
                if any(n.split(".")[0] in ("pickle", "marshal", "shelve") for n in names):
                    problems.append(f"{f.relative_to(REPO)}:{node.lineno}: imports pickle/marshal/shelve")
    assert not problems, problems
    uses = sum("yaml.safe_load" in f.read_text() for f in PKG.rglob("*.py"))
    assert uses >= 1  # the rule is not vacuous: YAML is read, and safely


# ------------------------------------------------------------------------------------------- systemd unit
def _unit() -> dict[str, list[str]]:
    out: dict[str, list[str]] = {}
    for line in UNIT.read_text().splitlines():
        line = line.strip()
        if not line or line.startswith(("#", "[")) or "=" not in line:
            continue
        k, v = line.split("=", 1)
        out.setdefault(k, []).append(v)
    return out


def test_unit_is_sandboxed_and_unprivileged():
    u = _unit()
    assert u["User"] != ["root"] and u.get("User")
    for key, want in {
        "NoNewPrivileges": "true",
        "ProtectSystem": "strict",
        "ProtectHome": "true",
        "PrivateTmp": "true",
        "PrivateDevices": "true",
        "RestrictSUIDSGID": "true",
        "MemoryDenyWriteExecute": "true",
        "Type": "notify",
        "NotifyAccess": "main",
        "UMask": "0027",
        "RuntimeDirectoryMode": "0750",
    }.items():
        assert u.get(key) == [want], (key, u.get(key))
    assert u["CapabilityBoundingSet"] == [""]
    assert set(u["RestrictAddressFamilies"][0].split()) == {"AF_UNIX", "AF_INET", "AF_INET6"}
    assert "WatchdogSec" in u and "Restart" in u


@pytest.mark.skipif(shutil.which("systemd-analyze") is None, reason="systemd-analyze not installed")
def test_systemd_analyze_security_score():
    """``systemd-analyze security --offline=true deploy/shsts-rt.service``: exposure <= 2.0 (systemd's
    scale: 0 best, 10 worst; below 2 is labelled "OK"). The measured figure is in docs/reliability.md."""
    try:
        res = subprocess.run(
            ["systemd-analyze", "security", "--offline=true", str(UNIT)],
            capture_output=True,
            text=True,
            timeout=120,
            check=False,
        )
    except subprocess.TimeoutExpired:
        pytest.skip("systemd-analyze did not finish")
    m = re.search(r"Overall exposure level for \S+: ([0-9.]+)", res.stdout + res.stderr)
    if m is None:
        pytest.skip(f"systemd-analyze gave no score here: {(res.stderr or res.stdout)[-200:]}")
    assert float(m.group(1)) <= 2.0, res.stdout[-2000:]
