"""Operator setpoints (issue 12): the step limit is a rate as well (operator.max_*_rate_*_per_min over the
last 60 s of loop time), and a step of exactly the limit is accepted despite float rounding."""

from __future__ import annotations

import dataclasses

from shsts_rt.daemon.config import SetpointsFile, load_daemon_config
from shsts_rt.daemon.operator import OperatorServer
from shsts_rt.sim.rig import build_rig as lockstep_rig


async def test_a_step_of_exactly_the_limit_is_accepted(tmp_path):
    sp = SetpointsFile(fuel_lpm=3.2308, air_kg_s=1.0)
    async with lockstep_rig(tmp_path, settle=(3.2308, 1.0), setpoints=sp) as rig:
        await rig.run(2)
        assert rig.cfg.operator.max_fuel_step_lpm < 5.2308 - 3.2308  # 2.0000000000000004
        reply = rig.loop.ops.set_setpoints(fuel_lpm=5.2308)
        assert reply.ok, reply.message
        assert not rig.loop.ops.set_setpoints(fuel_lpm=7.2308 + 1e-6, air_kg_s=1.5).ok  # just past: refused


async def test_quick_requests_cannot_walk_the_fuel_past_the_rate(tmp_path):
    sp = SetpointsFile(fuel_lpm=8.0, air_kg_s=1.8)
    async with lockstep_rig(tmp_path, settle=(8.0, 1.8), setpoints=sp) as rig:
        await rig.run(2)
        server = OperatorServer(rig.loop, tmp_path / "unused.sock")
        rate = rig.cfg.operator.max_fuel_rate_lpm_per_min
        assert rate == 4.0
        # five requests in one tick, each within the per-change step: only the first two fit in 4 L/min
        replies = [server.handle({"cmd": "set", "what": "fuel", "value": str(v)}) for v in (6, 4, 3, 2, 1)]
        assert [r["ok"] for r in replies] == [True, True, False, False, False]
        assert "per minute" in replies[2]["message"] and "\n" not in replies[2]["message"]
        assert rig.loop.ops.sp.fuel_lpm == 4.0
        assert rig.store.load().fuel_lpm == 4.0  # the refused ones changed nothing on disk
        await rig.run(59)
        assert not rig.loop.ops.set_setpoints(fuel_lpm=3.0).ok  # 59 s later: still inside the minute
        await rig.run(2)
        assert rig.loop.ops.set_setpoints(fuel_lpm=3.0).ok  # the first changes have left the window


async def test_air_rate_and_a_configured_rate(tmp_path):
    cfg = load_daemon_config()
    cfg = dataclasses.replace(cfg, operator=dataclasses.replace(cfg.operator, max_air_rate_kg_s_per_min=0.6))
    sp = SetpointsFile(fuel_lpm=2.0, air_kg_s=1.8)
    async with lockstep_rig(tmp_path, settle=(2.0, 1.8), setpoints=sp, cfg=cfg) as rig:
        await rig.run(2)
        assert rig.loop.ops.set_setpoints(air_kg_s=1.4).ok
        assert rig.loop.ops.set_setpoints(air_kg_s=1.6).ok  # 0.4 + 0.2 = 0.6: exactly the rate
        reply = rig.loop.ops.set_setpoints(air_kg_s=1.5)
        assert not reply.ok and "0.6 kg/s per minute" in reply.message
