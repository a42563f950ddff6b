"""SIGHUP re-reads the daemon configuration (issue 12): validated; fallback, limits, operator limits,
historian retention and log applied at once; the PLC address, period, models and controllers kept (and
named in the log) until a restart; an invalid file is refused and the running configuration kept."""

from __future__ import annotations

from pathlib import Path

import yaml
from conftest import REL_FUEL_068, RecordingLog

from shsts_rt.daemon.app import reload_config
from shsts_rt.daemon.config import load_daemon_config
from shsts_rt.daemon.operator import OperatorServer
from shsts_rt.sim.rig import build_rig as lockstep_rig

REPO = Path(__file__).resolve().parent.parent


def _write(path: Path, data: dict) -> None:
    path.write_text(yaml.safe_dump(data, sort_keys=False))


async def test_sighup_applies_what_it_can_and_names_the_rest(tmp_path):
    src = yaml.safe_load((REPO / "config" / "shsts-rt.yaml").read_text())
    src["plc"]["map"] = str(REPO / "config" / "plc.yaml")
    conf = tmp_path / "shsts-rt.yaml"
    _write(conf, src)
    cfg = load_daemon_config(conf)
    log = RecordingLog()
    async with lockstep_rig(tmp_path / "s", settle=(REL_FUEL_068, 1.0), cfg=cfg, log=log) as rig:
        server = OperatorServer(rig.loop, tmp_path / "unused.sock")
        await rig.run(3)
        src["operator"]["max_fuel_step_lpm"] = 0.5
        src["operator"]["max_connections"] = 4
        src["fallback"]["hold_ticks"] = 1
        src["plc"]["port"] = 6001  # cannot change while running
        _write(conf, src)
        assert reload_config(rig.loop, conf, server)
        assert rig.loop.cfg.operator.max_fuel_step_lpm == 0.5 and server.max_connections == 4
        assert rig.loop.cfg.plc.port == cfg.plc.port  # kept until a restart
        (event,) = log.named("daemon configuration reloaded")
        assert "plc" in event["kept_until_restart"] and "operator" in event["applied"]
        reply = rig.loop.ops.set_setpoints(fuel_lpm=REL_FUEL_068 - 1.0)
        assert not reply.ok and "0.5 L/min per change" in reply.message  # the stricter limit is in force
        rig.core.faults.fuel = "nan"
        recs = await rig.run(4)
        states = [r["state"] for r in recs]
        assert states[states.index("hold") :][:2] == ["hold", "safe"], states  # hold_ticks 1 applied
        assert recs[-1]["written"]  # bumpless: the loop never stopped writing


async def test_sighup_with_an_invalid_configuration_keeps_the_running_one(tmp_path):
    src = yaml.safe_load((REPO / "config" / "shsts-rt.yaml").read_text())
    src["plc"]["map"] = str(REPO / "config" / "plc.yaml")
    conf = tmp_path / "shsts-rt.yaml"
    _write(conf, src)
    cfg = load_daemon_config(conf)
    log = RecordingLog()
    async with lockstep_rig(tmp_path / "s", settle=(REL_FUEL_068, 1.0), cfg=cfg, log=log) as rig:
        await rig.run(2)
        conf.write_text("operator: {max_fuel_step_lpm: lots}\n")
        assert not reload_config(rig.loop, conf)
        assert rig.loop.cfg == rig.cfg  # unchanged
        (event,) = log.named("daemon configuration reload refused")
        assert "operator.max_fuel_step_lpm" in event["reason"]
        (rec,) = await rig.run(1)
        assert rec["state"] == "normal"
