"""identify --live / --apply against the real daemon loop in lockstep with the emulator: the real
ModbusPort over loopback TCP, the real operator socket (Unix), a FakeClock; time is driven by stepping
the loop one tick per ``wait_tick`` (never a wall-clock sleep)."""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import math
from pathlib import Path

import pytest

from shsts_rt import configutil
from shsts_rt.daemon.config import load_daemon_config
from shsts_rt.daemon.logsetup import RecordingLog
from shsts_rt.daemon.operator import OperatorServer
from shsts_rt.identify.cli import add_parser, identify_async
from shsts_rt.identify.fit import fit_channel
from shsts_rt.identify.live import LiveError, LiveTest, SocketSession
from shsts_rt.sim.plant import load_plant_config
from shsts_rt.sim.rig import build_rig as lockstep_rig

FUEL_068 = 0.068 * 60 / 0.78
DENSITY = 0.78


@contextlib.asynccontextmanager
async def live_rig(tmp_path: Path, overrides: dict[str, float] | None = None, cfg=None):
    plant = load_plant_config()
    for k, v in (overrides or {}).items():
        plant = configutil.replace_path(plant, k, v)
    log = RecordingLog()
    async with lockstep_rig(
        tmp_path / "state", settle=(FUEL_068, 1.0), plant_cfg=plant, cfg=cfg, log=log
    ) as rig:
        await rig.run(25)  # settle the controller
        sock = tmp_path / "op.sock"
        server = OperatorServer(rig.loop, sock)
        await server.start()
        actual: list[tuple[float, float]] = []
        hooks: dict[int, object] = {}

        async def wait_tick() -> None:
            hook = hooks.get(rig.loop.k)
            if hook is not None:
                hook()  # type: ignore[operator]
            await rig.loop.run(ticks=1)
            actual.append(rig.core.plant.actual())

        try:
            yield rig, sock, wait_tick, actual, hooks
        finally:
            await asyncio.sleep(0)
            await server.close()


def _actual_afr_min(actual: list[tuple[float, float]]) -> float:
    return min(a / (f * DENSITY / 60.0) for f, a in actual if f > 0)


async def test_live_fuel_test_identifies_a_high_gain_pump_and_hands_back_bumplessly(tmp_path):
    async with live_rig(tmp_path, {"fuel.gain_scale": 1.3, "fuel.delay_s": 4.0}) as (rig, sock, wait, act, _):
        seen: list[int] = []
        async with SocketSession(sock) as s:
            res = await LiveTest(
                s, "fuel", wait, duration_s=150, progress=lambda i, n, t: seen.append(i)
            ).run()
        after = await rig.run(4)
    assert res.aborted is None and res.handed_back and res.ticks == 160 and seen[-1] == 150  # + 10 observed
    # the signal: around the present command, downwards by the amplitude, upwards only within the AFR room
    a = 0.2 / (1.3 * 1.553)  # the default: a 0.2 L/min flow step with the measured flow per volt
    assert min(res.record.u) == pytest.approx(res.u0 - a, rel=0.02)
    assert res.u0 < max(res.record.u) < res.u0 + a  # up: only the ~2 % the AFR target leaves
    # never a rich mixture, measured or actual (the plant state entering the combustor)
    assert _actual_afr_min(act) >= 14.0
    assert all(r["state"] == "normal" for r in rig.records)
    # back in auto, bumpless: the first auto command continues from the last test voltage
    assert after[0]["mode_fuel"] == "auto"
    assert abs(after[0]["fuel_cmd_v"] - res.record.u[-1]) < 0.05
    f = fit_channel(res.record)
    assert f.delay_s == 4.0
    assert f.gain == pytest.approx(1.3 * 1.553, rel=0.01)
    assert f.time_constants_s[0] == pytest.approx(0.3628, rel=0.15)


async def test_live_air_test_identifies_a_slow_valve_with_a_long_delay(tmp_path):
    async with live_rig(tmp_path, {"air.gain_scale": 0.75, "air.delay_s": 2.0}) as (rig, sock, wait, act, _):
        async with SocketSession(sock) as s:
            res = await LiveTest(s, "air", wait, duration_s=150).run()
        after = await rig.run(3)
    assert res.aborted is None and res.handed_back
    assert after[0]["mode_air"] == "auto" and after[0]["mode_fuel"] == "auto"  # the held fuel too
    assert _actual_afr_min(act) >= 14.0
    f = fit_channel(res.record)
    assert f.delay_s == 2.0
    assert f.gain == pytest.approx(0.75 * 0.2611, rel=0.05)
    assert f.time_constants_s[0] == pytest.approx(0.5, rel=0.15)


@pytest.mark.parametrize("event", ["setpoint", "sensor_nan", "operator_auto"])
async def test_live_test_aborts_at_once_and_hands_back(tmp_path, event):
    async with live_rig(tmp_path) as (rig, sock, wait, act, hooks):
        k_evt = rig.loop.k + 30
        if event == "setpoint":
            hooks[k_evt] = lambda: rig.loop.ops.set_setpoints(fuel_lpm=FUEL_068 - 0.2)
        elif event == "sensor_nan":
            hooks[k_evt] = lambda: setattr(rig.core.faults, "fuel", "nan")
        else:
            hooks[k_evt] = lambda: rig.loop.ops.set_mode("fuel", "auto")
        async with SocketSession(sock) as s:
            res = await LiveTest(s, "fuel", wait, duration_s=150).run()
        assert res.aborted is not None
        assert res.ticks <= 31  # the tick the event shows in ends the test (a PLC fault: its next scan)
        expected = {
            "setpoint": "setpoints were changed",
            "sensor_nan": "left normal operation",
            "operator_auto": "put back in auto",
        }[event]
        assert expected in res.aborted
        assert rig.loop.ops.modes == {"fuel": "auto", "air": "auto"}


async def test_live_preflight_refusals(tmp_path):
    async with live_rig(tmp_path) as (rig, sock, wait, act, _):
        async with SocketSession(sock) as s:
            with pytest.raises(LiveError, match="at most half the daemon's manual step limit"):
                await LiveTest(s, "fuel", wait, amplitude_v=1.5).run()
            with pytest.raises(LiveError, match="must be 60 .. 3600 ticks"):
                await LiveTest(s, "fuel", wait, duration_s=10).run()
            assert rig.loop.ops.set_mode("air", "manual").ok
            with pytest.raises(LiveError, match="air channel is in manual mode"):
                await LiveTest(s, "fuel", wait).run()
        assert rig.loop.ops.modes["fuel"] == "auto"  # nothing was touched


def _ns(tmp_path: Path, *argv: str) -> argparse.Namespace:
    p = argparse.ArgumentParser()
    add_parser(p.add_subparsers())
    return p.parse_args(["identify", *argv, "--out", str(tmp_path / "out"), "--no-plot"])


async def test_cli_live_apply_loads_the_model_bumplessly(tmp_path, capsys):
    conf = tmp_path / "shsts-rt.yaml"
    repo = Path(__file__).resolve().parent.parent
    conf.write_text(f"plc: {{map: {repo / 'config' / 'plc.yaml'}}}\nmodel_file: state/model.yaml\n")
    # the daemon's model_file does not exist yet: load the config without it, then set the key
    cfg = dataclasses.replace(
        load_daemon_config(repo / "config" / "shsts-rt.yaml"), model_file="state/model.yaml"
    )
    cfg = dataclasses.replace(cfg, source=str(conf))
    async with live_rig(tmp_path, {"fuel.gain_scale": 1.3}, cfg=cfg) as (rig, sock, wait, act, _):
        old_ctrl, old_quality = rig.loop.controller, rig.loop.quality
        ns = _ns(
            tmp_path, "--live", "--channel", "fuel", "--duration", "120", "--apply", "--socket", str(sock)
        )
        rc = await identify_async(ns, wait_tick=wait)
        out = capsys.readouterr()
        assert rc == 0, out.err
        assert (
            "loaded" in out.out
            and "re-initialised bumplessly" in out.out
            and "kept across restarts" in out.out
        )
        # the running daemon now uses the fitted model, with a new controller of the same kind
        assert rig.loop.controller is not old_ctrl and rig.loop.controller.name == "nsmpc"
        assert rig.loop.cfg.control.fuel.model.gain == pytest.approx(1.3 * 1.553, rel=0.01)
        assert rig.loop.controller.fuel.predictor.model.gain == pytest.approx(1.3 * 1.553, rel=0.01)
        assert rig.loop.quality is not old_quality  # the residual monitor is rebuilt on the new model
        u_before = rig.loop.cmd[0]
        after = await rig.run(6)
        assert all(r["state"] == "normal" for r in after)
        assert abs(after[0]["fuel_cmd_v"] - u_before) < 0.05  # bumpless re-initialisation
        # written atomically where the daemon's model_file points, and that file now loads with the config
        model_file = tmp_path / "state" / "model.yaml"
        assert configutil.load_yaml(model_file)["control"]["fuel"]["model"]["gain"] == pytest.approx(
            2.019, rel=0.01
        )
        assert load_daemon_config(conf).control.fuel.model.gain == pytest.approx(2.019, rel=0.01)
        # a second --apply from the same plant but the dead-time search cut at 1 tick: refused, unchanged
        await rig.run(30)  # settle after the re-initialisation before the next test
        ns2 = _ns(
            tmp_path,
            "--live",
            "--channel",
            "fuel",
            "--duration",
            "90",
            "--max-delay",
            "1",
            "--apply",
            "--socket",
            str(sock),
        )
        ctrl = rig.loop.controller
        rc = await identify_async(ns2, wait_tick=wait)
        err = capsys.readouterr().err
        assert rc == 1, err
        assert "--apply refused: the fitted fuel model fits the record worse than the running one" in err
        assert rig.loop.controller is ctrl


async def test_load_model_request_refusals_change_nothing(tmp_path):
    async with live_rig(tmp_path) as (rig, sock, wait, act, _):
        ctrl, cfg = rig.loop.controller, rig.loop.cfg
        bad = tmp_path / "bad.yaml"
        bad.write_text("control:\n  fuel:\n    model:\n      delay_s: -3\n")
        async with SocketSession(sock) as s:
            for path, msg in (
                ("model.yaml", "must be absolute"),
                (str(tmp_path / "missing.yaml"), "cannot read file"),
                (str(bad), "control.fuel.model.delay_s: must be >= 0"),
            ):
                r = await s.request({"cmd": "load-model", "path": path})
                assert not r["ok"] and msg in r["message"]
            r = await s.request({"cmd": "load-model", "path": str(bad), "extra": 1})
            assert not r["ok"] and "unknown field 'extra'" in r["message"]
            r = await s.request({"cmd": "model"})
            assert r["ok"] and r["model"]["fuel"]["gain"] == 1.553 and r["model"]["afr_min"] == 14.0
            r = await s.request({"cmd": "last-tick"})
            assert r["ok"] and r["tick"]["k"] == rig.loop.k - 1 and r["tick"]["state"] == "normal"
        assert rig.loop.controller is ctrl and rig.loop.cfg is cfg
        assert not math.isnan(rig.loop.cmd[0])


async def test_cli_live_abort_is_exit_1_with_the_reason(tmp_path, capsys):
    async with live_rig(tmp_path) as (rig, sock, wait, act, hooks):
        hooks[rig.loop.k + 40] = lambda: rig.loop.ops.set_setpoints(air_kg_s=1.05)
        ns = _ns(tmp_path, "--live", "--channel", "air", "--socket", str(sock))
        rc = await identify_async(ns, wait_tick=wait)
        err = capsys.readouterr().err
        assert rc == 1
        assert "live test aborted after" in err and "setpoints were changed" in err
        assert "handed back to auto" in err
        assert rig.loop.ops.modes == {"fuel": "auto", "air": "auto"}
        assert not (tmp_path / "out" / "model.yaml").exists()  # nothing fitted from a broken test


async def test_cli_live_without_a_daemon_is_exit_1(tmp_path, capsys):
    ns = _ns(tmp_path, "--live", "--channel", "fuel", "--socket", str(tmp_path / "none.sock"))
    assert await identify_async(ns) == 1
    assert "no daemon answers on" in capsys.readouterr().err


async def test_live_test_cancelled_midway_still_hands_back(tmp_path):
    """Ctrl-C (asyncio.run cancels the task): the finally block hands both channels back to auto."""
    async with live_rig(tmp_path) as (rig, sock, wait, act, hooks):
        async with SocketSession(sock) as s:
            task = asyncio.ensure_future(LiveTest(s, "air", wait).run())
            hooks[rig.loop.k + 25] = task.cancel
            with pytest.raises(asyncio.CancelledError):
                await task
            assert rig.loop.ops.modes == {"fuel": "auto", "air": "auto"}
        after = await rig.run(3)
        assert all(r["state"] == "normal" and r["mode_air"] == "auto" for r in after)
