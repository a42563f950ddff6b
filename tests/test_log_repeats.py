"""Logs (issue 12): a message repeated every tick is logged once, on every change, and then summarised
("repeated N times in 60 s") instead of one line per tick."""

from __future__ import annotations

from conftest import REL_FUEL_068, RecordingLog

from shsts_rt.daemon.logsetup import Deduplicator
from shsts_rt.daemon.operator import OperatorServer
from shsts_rt.sim.rig import build_rig as lockstep_rig


def test_a_repeated_message_is_summarised_per_window():
    rec = RecordingLog()
    t = [0.0]
    log = Deduplicator(rec, now=lambda: t[0])
    for _ in range(180):  # 180 ticks of the same alarm flapping: raised and cleared every tick
        log.warning("alarm raised", alarm="historian", reason="disk full", tick=int(t[0]))
        log.info("alarm cleared", alarm="historian", tick=int(t[0]))
        log.flush()
        t[0] += 1.0
    t[0] += 60.0
    log.flush()  # the last window has passed: its summary is written too
    raised = [e for _, e, _ in rec.events if e.startswith("alarm raised")]
    assert raised[0] == "alarm raised" and len(raised) <= 7, raised
    summaries = [kw for _, e, kw in rec.events if e == "alarm raised (repeated 59 times in 60 s)"]
    assert summaries and summaries[0]["alarm"] == "historian"
    total = raised.count("alarm raised") + sum(
        int(kw["repeated"]) for _, e, kw in rec.events if "repeated" in e and e.startswith("alarm raised")
    )
    assert total == 180  # every occurrence is accounted for: written or counted
    assert len(rec.events) < 0.05 * 360


def test_a_changed_message_is_logged_at_once():
    rec = RecordingLog()
    log = Deduplicator(rec, now=lambda: 0.0)
    log.warning("setpoint refused", reason="fuel 99 is outside")
    log.warning("setpoint refused", reason="fuel 99 is outside")
    log.warning("setpoint refused", reason="air 9 is outside")
    log.warning("state change", new="safe", reason="x")  # never held back
    log.warning("state change", new="safe", reason="x")
    assert [kw.get("reason") for _, _, kw in rec.events] == [
        "fuel 99 is outside",
        "air 9 is outside",
        "x",
        "x",
    ]
    assert log.suppressed == 1


async def test_an_operator_script_refused_every_tick_does_not_flood_the_log(tmp_path):
    rec = RecordingLog()
    async with lockstep_rig(tmp_path, settle=(REL_FUEL_068, 1.0), log=rec) as rig:
        server = OperatorServer(rig.loop, tmp_path / "unused.sock")
        for _ in range(150):
            reply = server.handle({"cmd": "set", "what": "fuel", "value": "99"})
            assert not reply["ok"]
            await rig.run(1)
        lines = [e for _, e, _ in rec.events if e.startswith("setpoint refused")]
        assert lines[0] == "setpoint refused"
        assert 2 <= len(lines) <= 6, lines
        assert any("repeated" in e and "in 60 s" in e for e in lines)
