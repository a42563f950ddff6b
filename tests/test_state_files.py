"""State files (issue 12): modes set explicitly whatever the umask, exclusive no-follow temp files, and bad
state (binary setpoints, a read-only or missing state directory) handled with one sentence, never a
traceback. A read-only directory is made with ``chattr +i`` (which binds root too); skipped where the
filesystem or the capabilities do not allow it."""

from __future__ import annotations

import asyncio
import contextlib
import os
import stat
import subprocess
from pathlib import Path

import pytest
from conftest import REL_FUEL_068, RecordingLog

from shsts_rt.clock import FakeClock
from shsts_rt.daemon.app import reload_setpoints, run_daemon
from shsts_rt.daemon.config import load_daemon_config
from shsts_rt.daemon.operator import SetpointStore
from shsts_rt.sim.rig import build_rig as lockstep_rig
from shsts_rt.sim.rig import emulator_server


def _mode(p: Path) -> int:
    return stat.S_IMODE(os.lstat(p).st_mode)


@contextlib.contextmanager
def immutable(path: Path):
    """The directory cannot be written, not even by root, while inside."""
    r = subprocess.run(["chattr", "+i", str(path)], capture_output=True, text=True)
    if r.returncode != 0:
        pytest.skip(f"chattr +i not possible here: {r.stderr.strip()}")
    try:
        yield
    finally:
        subprocess.run(["chattr", "-i", str(path)], check=True)


@contextlib.contextmanager
def umask(value: int):
    old = os.umask(value)
    try:
        yield
    finally:
        os.umask(old)


async def _run(state: Path, ticks: int = 3, on_ready=None) -> int:
    cfg = load_daemon_config()
    loops: list = []
    ready = asyncio.Event()
    task = asyncio.get_running_loop().create_task(
        run_daemon(
            cfg,
            state_dir=state,
            emulator=emulator_server,
            ticks=ticks,
            wall_period_s=1.0,
            quiet=True,
            clock=FakeClock(),
            ready=ready,
            loop_out=loops,
        )
    )
    waiter = asyncio.ensure_future(ready.wait())
    await asyncio.wait({task, waiter}, timeout=20, return_when="FIRST_COMPLETED")
    waiter.cancel()
    if ready.is_set() and on_ready is not None:
        on_ready(loops[0])
    return await asyncio.wait_for(task, 20)


@pytest.mark.parametrize("mask", [0o000, 0o022, 0o077])
async def test_modes_whatever_the_umask(tmp_path, mask):
    state = tmp_path / "state"
    seen = {}

    def on_ready(loop):
        def on_tick(rec):
            seen.setdefault("socket", _mode(state / "shsts-rt.sock"))
            if rec["k"] == 0:
                assert loop.ops.set_setpoints().ok  # an operator change writes setpoints.yaml

        loop.on_tick = on_tick

    with umask(mask):
        assert await _run(state, on_ready=on_ready) == 0
    assert _mode(state) == 0o750
    assert _mode(state / "setpoints.yaml") == 0o640
    assert _mode(state / "historian.sqlite") == 0o640
    wal = state / "historian.sqlite-wal"
    assert not wal.exists() or _mode(wal) == 0o640
    assert seen["socket"] == 0o660
    assert not list(state.glob(".*.tmp"))  # no temp file left behind


async def test_an_existing_wide_state_dir_is_tightened(tmp_path):
    state = tmp_path / "state"
    state.mkdir()
    os.chmod(state, 0o777)
    (state / "setpoints.yaml").write_text("fuel_lpm: 0.0\nair_kg_s: 0.0\n")
    assert await _run(state) == 0
    assert _mode(state) == 0o750


def test_atomic_write_never_follows_a_planted_symlink(tmp_path, monkeypatch):
    state = tmp_path / "state"
    state.mkdir()
    victim = tmp_path / "victim"
    victim.write_text("precious\n")
    store = SetpointStore(state / "setpoints.yaml")
    pid = os.getpid()
    # the old fixed name and the first random name the writer will draw: both planted symlinks
    names = iter(["aaaaaaaa", "bbbbbbbb"])
    monkeypatch.setattr("shsts_rt.daemon.operator.secrets.token_hex", lambda n: next(names))
    for name in (f".setpoints.yaml.{pid}.tmp", f".setpoints.yaml.{pid}.aaaaaaaa.tmp"):
        (state / name).symlink_to(victim)
    from shsts_rt.daemon.config import SetpointsFile

    store.save(SetpointsFile(fuel_lpm=1.0, air_kg_s=1.0))
    assert victim.read_text() == "precious\n"  # nothing written through a symlink
    assert store.load().fuel_lpm == 1.0 and _mode(store.path) == 0o640
    assert (state / f".setpoints.yaml.{pid}.aaaaaaaa.tmp").is_symlink()  # left alone


@pytest.mark.parametrize("content", [b"\xff\xfe\x00\x01\x89PNG\r\n", b"fuel_lpm: 1.0\x00\x00\nair_kg_s: 1\n"])
async def test_binary_setpoints_at_start_exit_2_with_one_sentence(tmp_path, capfd, content):
    state = tmp_path / "state"
    state.mkdir()
    (state / "setpoints.yaml").write_bytes(content)
    assert await _run(state) == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "setpoints.yaml" in err[0] and "Traceback" not in err[0], err


async def test_missing_state_dir_is_created(tmp_path):
    state = tmp_path / "a" / "b" / "state"
    assert await _run(state) == 0
    assert _mode(state) == 0o750


async def test_read_only_state_dir_at_start_exits_2_with_one_sentence(tmp_path, capfd):
    state = tmp_path / "state"
    state.mkdir(mode=0o750)
    os.chmod(state, 0o750)
    with immutable(state):
        rc = await _run(state)
    err = capfd.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and str(state) in err[0] and "not writable" in err[0], err


async def test_sigterm_exits_0_even_when_the_socket_cannot_be_unlinked(tmp_path, capfd):
    state = tmp_path / "state"

    def on_ready(loop):
        def on_tick(rec):
            if rec["k"] == 1:
                subprocess.run(["chattr", "+i", str(state)], check=False)
                loop.stop()  # what SIGTERM does

        loop.on_tick = on_tick

    if subprocess.run(["chattr", "-i", str(tmp_path)], capture_output=True).returncode != 0:
        pytest.skip("chattr not possible here")
    try:
        rc = await _run(state, ticks=10, on_ready=on_ready)
    finally:
        subprocess.run(["chattr", "-i", str(state)], check=False)
    assert rc == 0
    assert (state / "shsts-rt.sock").exists()  # it could not be removed ...
    assert "Traceback" not in capfd.readouterr().err  # ... and that is logged, not raised


async def test_sighup_with_a_binary_file_keeps_the_setpoints_and_a_rejected_copy(tmp_path):
    log = RecordingLog()
    async with lockstep_rig(tmp_path / "s", settle=(REL_FUEL_068, 1.0), log=log) as rig:
        await rig.run(2)
        before = rig.loop.ops.sp
        garbage = b"\x00\x9f\x92\x96 not yaml \xff"
        rig.store.path.write_bytes(garbage)
        assert reload_setpoints(rig.loop, rig.store) is False
        assert rig.loop.ops.sp == before
        rejected = rig.store.path.with_name("setpoints.yaml.rejected")
        assert rejected.read_bytes() == garbage and _mode(rejected) == 0o640
        assert rig.store.load().fuel_lpm == before.fuel_lpm  # the file holds the setpoints in force again
        assert log.named("setpoints reload refused")
        await rig.run(1)  # and the loop goes on


async def test_sighup_in_a_read_only_state_dir_keeps_the_setpoints(tmp_path):
    log = RecordingLog()
    async with lockstep_rig(tmp_path / "s", settle=(REL_FUEL_068, 1.0), log=log, historian=False) as rig:
        await rig.run(2)
        before = rig.loop.ops.sp
        rig.store.path.write_text("fuel_lpm: 99\nair_kg_s: 1.0\n")  # out of range: refused
        with immutable(rig.store.path.parent):
            assert reload_setpoints(rig.loop, rig.store) is False
        assert rig.loop.ops.sp == before
        assert log.named("setpoints file not restored") and log.named("setpoints reload refused")


async def test_an_unreadable_historian_at_start_exits_2_with_one_sentence(tmp_path, capfd):
    state = tmp_path / "state"
    state.mkdir()
    (state / "historian.sqlite").write_bytes(b"this is not an SQLite database, just junk" * 100)
    assert await _run(state) == 2
    err = capfd.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "historian.sqlite" in err[0] and "Traceback" not in err[0], err
