"""Operator interface: `shsts-rt set/status` over the daemon's real Unix socket, persistence, SIGHUP."""

from __future__ import annotations

import asyncio
import json
import stat

import pytest

from shsts_rt import cli
from shsts_rt.control import build_controller
from shsts_rt.daemon.app import reload_setpoints
from shsts_rt.daemon.config import SetpointsFile, load_daemon_config
from shsts_rt.daemon.operator import OperatorServer, parse_quantity
from shsts_rt.sim.rig import build_rig as lockstep_rig

FUEL_068 = 0.068 * 60 / 0.78


def rig(tmp_path, **kw):
    cfg = load_daemon_config()
    return lockstep_rig(
        tmp_path, settle=(FUEL_068, 1.0), controller=build_controller(cfg.control, "nsmpc"), **kw
    )


async def shell(*argv: str) -> int:
    """Run the real CLI in a thread (it is a blocking socket client) while the daemon's loop serves."""
    return await asyncio.to_thread(cli.main, list(argv))


async def test_set_reaches_the_loop_is_persisted_and_survives_a_restart(tmp_path, capsys):
    sock = tmp_path / "op.sock"
    async with rig(tmp_path) as r:
        server = OperatorServer(r.loop, sock)
        await server.start()
        try:
            assert stat.S_IMODE(sock.stat().st_mode) == 0o660
            await r.run(3)
            assert await shell("set", "fuel", "4.9", "L/min", "--socket", str(sock)) == 0
            assert "accepted" in capsys.readouterr().out
            (rec,) = await r.run(1)
            assert rec["sp_fuel_lpm"] == pytest.approx(4.9)
            assert await shell("set", "air", "950", "g/s", "--socket", str(sock)) == 0
            (rec,) = await r.run(1)
            assert rec["sp_air_kg_s"] == pytest.approx(0.95)
            assert await shell("status", "--json", "--socket", str(sock)) == 0
            st = json.loads(_json_tail(capsys))
        finally:
            await server.close()
        assert not sock.exists()
    saved = r.store.load()
    assert (saved.fuel_lpm, saved.air_kg_s) == pytest.approx((4.9, 0.95))
    assert st["setpoints"]["fuel_lpm"] == pytest.approx(4.9)
    # a restart (new loop on the same state directory) resumes the operator's setpoints
    async with rig(tmp_path) as r2:
        assert r2.loop.ops.sp.fuel_lpm == pytest.approx(4.9)
        (rec,) = await r2.run(1)
        assert rec["sp_fuel_lpm"] == pytest.approx(4.9) and rec["sp_air_kg_s"] == pytest.approx(0.95)


def _json_tail(capsys) -> str:
    out = capsys.readouterr().out
    return out[out.index("{") :]


@pytest.mark.parametrize(
    ("argv", "reason"),
    [
        (("fuel", "7", "L/min"), "rich mixture"),  # 7 L/min with 1 kg/s: AFR 11
        (("air", "5", "kg/s"), "outside the allowed"),
        (("fuel", "abc"), "not a number"),
        (("fuel", "4", "furlongs"), "unknown fuel unit"),
        (("fuel", "2.0", "L/min"), "exceeds the allowed"),  # a 3.2 L/min step at once
        (("afr", "9"), "outside the allowed"),
        (("mode", "manual", "fuel", "--voltage", "11"), "outside"),
        (("mode", "turbo", "fuel"), "unknown mode"),
    ],
)
async def test_refused_change_leaves_everything_as_it_was(tmp_path, capsys, argv, reason):
    sock = tmp_path / "op.sock"
    async with rig(tmp_path) as r:
        server = OperatorServer(r.loop, sock)
        await server.start()
        try:
            await r.run(2)
            file_before = r.store.path.read_bytes()
            sp_before, modes_before = r.loop.ops.sp, dict(r.loop.ops.modes)
            assert await shell("set", *argv, "--socket", str(sock)) == 2
            err = capsys.readouterr().err
            assert reason in err and "refused" in err
            (rec,) = await r.run(1)
        finally:
            await server.close()
        assert r.store.path.read_bytes() == file_before
        assert r.loop.ops.sp == sp_before and r.loop.ops.modes == modes_before
        assert rec["sp_fuel_lpm"] == sp_before.fuel_lpm and rec["mode_fuel"] == "auto"


async def test_status_and_manual_mode_through_the_cli(tmp_path, capsys):
    sock = tmp_path / "op.sock"
    async with rig(tmp_path) as r:
        server = OperatorServer(r.loop, sock)
        await server.start()
        try:
            await r.run(3)
            v = r.records[-1]["fuel_cmd_v"]
            assert (
                await shell(
                    "set", "mode", "manual", "fuel", "--voltage", f"{v - 0.2:.4f}", "--socket", str(sock)
                )
                == 0
            )
            recs = await r.run(2)
            assert recs[-1]["mode_fuel"] == "manual"
            assert recs[-1]["fuel_cmd_v"] == pytest.approx(v - 0.2, abs=1e-4)
            capsys.readouterr()
            assert await shell("status", "--socket", str(sock)) == 0
            out = capsys.readouterr().out
            fuel_row = next(line for line in out.splitlines() if line.startswith("fuel "))
            assert "state normal" in out and "manual" in fuel_row
            assert await shell("set", "mode", "auto", "fuel", "--socket", str(sock)) == 0
            recs = await r.run(1)
            assert recs[-1]["mode_fuel"] == "auto"
        finally:
            await server.close()
    assert r.store.load().fuel_mode == "auto"


async def test_no_daemon_is_a_clear_error(tmp_path, capsys):
    assert await shell("status", "--socket", str(tmp_path / "nothing.sock")) == 1
    assert "no daemon is listening" in capsys.readouterr().err


async def test_sighup_reload_applies_a_good_edit_and_refuses_a_bad_one(tmp_path):
    async with rig(tmp_path) as r:
        await r.run(2)
        path = r.store.path
        path.write_text("fuel_lpm: 5.0\nair_kg_s: 1.0\nafr: 14.7\n")
        assert reload_setpoints(r.loop, r.store)
        assert r.loop.ops.sp.fuel_lpm == 5.0
        # a rich edit: refused, old setpoints kept and written back, the edit kept aside
        bad = "fuel_lpm: 6.5\nair_kg_s: 1.0\nafr: 14.7\n"
        path.write_text(bad)
        assert not reload_setpoints(r.loop, r.store)
        assert r.loop.ops.sp.fuel_lpm == 5.0
        assert r.store.load().fuel_lpm == 5.0
        assert path.with_name(path.name + ".rejected").read_text() == bad
        # a typo in a key: refused with its key path, nothing changed
        path.write_text("fuel_lmp: 5.1\nair_kg_s: 1.0\n")
        assert not reload_setpoints(r.loop, r.store)
        assert r.loop.ops.sp.fuel_lpm == 5.0
        (rec,) = await r.run(1)
        assert rec["sp_fuel_lpm"] == 5.0


def test_units():
    assert parse_quantity("fuel", "1.5", "L/min", 0.78) == 1.5
    assert parse_quantity("fuel", "90", "L/h", 0.78) == pytest.approx(1.5)
    assert parse_quantity("fuel", "0.068", "kg/s", 0.78) == pytest.approx(5.230769, rel=1e-6)
    assert parse_quantity("fuel", "68", "g/s", 0.78) == pytest.approx(5.230769, rel=1e-6)
    assert parse_quantity("air", "3600", "kg/h", 0.78) == pytest.approx(1.0)
    assert parse_quantity("afr", "14.7", None, 0.78) == 14.7
    for args in (("air", "1", "L/min"), ("fuel", "nan", None), ("afr", "14", "kg/s"), ("heat", "1", None)):
        with pytest.raises(ValueError):
            parse_quantity(args[0], args[1], args[2], 0.78)


def test_setpoints_file_rejects_rich_pairs_in_check_config(tmp_path, capsys):
    p = tmp_path / "sp.yaml"
    p.write_text("fuel_lpm: 8\nair_kg_s: 1.0\n")
    assert cli.main(["check-config", str(p)]) == 2
    assert "rich mixture" in capsys.readouterr().err
    SetpointsFile(fuel_lpm=1.0, air_kg_s=1.0)  # the dataclass itself is fine
