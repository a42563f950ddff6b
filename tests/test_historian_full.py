"""The historian when storage runs out (issue 12): a size-capped database (and, where it can be mounted, a
small real tmpfs) fills up while the loop runs: one alarm, control goes on, rows queued and retried with a
back-off, every row written once space returns, the WAL checkpointed and truncated. Retention prunes old
rows in a thread, outside the tick."""

from __future__ import annotations

import asyncio
import contextlib
import os
import subprocess
import time

import pytest
from conftest import REL_FUEL_068, RecordingLog, rel_historian_rows

from shsts_rt.daemon.historian import Historian
from shsts_rt.sim.rig import build_rig as lockstep_rig


def _alarm_events(log, name="historian"):
    raised = [kw for kw in log.named("alarm raised") if kw.get("alarm") == name]
    cleared = [kw for kw in log.named("alarm cleared") if kw.get("alarm") == name]
    return raised, cleared


async def test_size_capped_database_full_one_alarm_control_goes_on_nothing_lost(tmp_path):
    log = RecordingLog()
    async with lockstep_rig(tmp_path, settle=(REL_FUEL_068, 1.0), log=log) as rig:
        await rig.run(20)
        hist = rig.historian
        pages = int(hist.db.execute("PRAGMA page_count").fetchone()[0])
        page = int(hist.db.execute("PRAGMA page_size").fetchone()[0])
        hist.set_max_size_mb(pages * page / (1 << 20))  # full from the next page on
        recs = await rig.run(150)
        assert all(r["state"] == "normal" for r in recs)  # control continues
        assert hist.fault is not None and hist.pending > 0
        assert "historian" in rig.loop.ops.status()["alarms"]
        raised, cleared = _alarm_events(log)
        assert len(raised) == 1 and not cleared  # one alarm, not one per tick
        assert hist.failures <= 12, hist.failures  # retried with a back-off (1, 2, 4 ... 60 ticks)
        wal_full = os.path.getsize(f"{hist.path}-wal")
        hist.set_max_size_mb(0)  # space returns
        waited = 0
        while not hist.recoveries and waited < 70:
            await rig.run(1)
            waited += 1
        assert waited <= 61  # the back-off never exceeds 60 ticks
        assert hist.fault is None and hist.pending == 0 and hist.recoveries == 1
        assert os.path.getsize(f"{hist.path}-wal") == 0 < wal_full  # checkpoint(TRUNCATE) on recovery
        await rig.run(2)
        raised, cleared = _alarm_events(log)
        assert len(raised) == 1 and len(cleared) == 1
        ks = [r["k"] for r in rel_historian_rows(rig)]
        assert ks == list(range(rig.loop.k))  # every tick once, in order: nothing lost, nothing doubled
        assert hist.dropped == 0
        assert rig.loop.ops.status()["historian"]["fault"] is None


async def test_a_long_outage_drops_only_beyond_the_bounded_queue(tmp_path):
    hist = Historian(tmp_path / "h.sqlite", queue_max=50, backoff_max=8)
    hist.record({"k": 0, "time": 0.0})
    hist.set_max_size_mb(int(hist.db.execute("PRAGMA page_count").fetchone()[0]) * 4096 / (1 << 20))
    for k in range(1, 400):
        hist.record({"k": k, "time": float(k), "pad": "x" * 2000})
    written_before = hist.rows
    assert hist.pending == 50 and hist.dropped == 399 - 50 - (written_before - 1)  # bounded memory
    hist.set_max_size_mb(0)
    hist.record({"k": 400, "time": 400.0})
    for k in range(401, 420):
        hist.record({"k": k, "time": float(k)})
    hist.close()
    from shsts_rt.daemon.historian import read_rows

    cols, rows = read_rows(tmp_path / "h.sqlite")
    ks = [r[cols.index("k")] for r in rows]
    assert ks == sorted(set(ks)) and ks[-1] == 419
    assert len(ks) == 420 - hist.dropped  # everything but the dropped rows, each once


@contextlib.contextmanager
def small_tmpfs(path, size="1m"):
    path.mkdir()
    r = subprocess.run(
        ["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(path)], capture_output=True
    )
    if r.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {r.stderr.decode().strip()}")
    try:
        yield path
    finally:
        subprocess.run(["umount", "-l", str(path)], check=False)


async def test_a_real_full_disk(tmp_path):
    log = RecordingLog()
    with small_tmpfs(tmp_path / "disk", "1m") as disk:
        state = disk / "state"
        async with lockstep_rig(state, settle=(REL_FUEL_068, 1.0), log=log) as rig:
            await rig.run(5)
            filler = disk / "filler"
            with open(filler, "wb", buffering=0) as f:  # fill the disk
                for chunk in (65536, 512):
                    with contextlib.suppress(OSError):
                        while True:
                            f.write(b"\0" * chunk)
            recs = await rig.run(120)
            assert all(r["state"] == "normal" for r in recs)
            hist = rig.historian
            assert hist.fault is not None and "full" in hist.fault
            raised, _ = _alarm_events(log)
            assert len(raised) == 1
            filler.unlink()  # space returns
            for _ in range(70):
                await rig.run(1)
                if hist.recoveries:
                    break
            assert hist.fault is None and hist.pending == 0
            assert os.path.getsize(f"{hist.path}-wal") == 0  # checkpoint(TRUNCATE) on recovery
            await rig.run(2)
            ks = [r["k"] for r in rel_historian_rows(rig)]
            assert ks == list(range(rig.loop.k))


async def test_retention_prunes_old_rows_in_a_thread_while_the_loop_ticks(tmp_path):
    async with lockstep_rig(tmp_path, settle=(REL_FUEL_068, 1.0)) as rig:
        await rig.run(5)
        hist = rig.historian
        old = time.time() - 40 * 86400
        hist.db.execute("BEGIN")
        for i in range(20000):  # 40-day-old rows
            hist.db.execute('INSERT INTO ticks ("k", "time") VALUES (?, ?)', (-1, old + i))
        hist.db.execute("COMMIT")
        prune = asyncio.ensure_future(asyncio.to_thread(hist.prune, time.time() - 30 * 86400, 500))
        worst = 0.0
        while not prune.done():
            t = time.perf_counter()
            (rec,) = await rig.run(1)
            worst = max(worst, time.perf_counter() - t)
            assert rec["state"] == "normal"
        assert await prune == 20000 and hist.pruned == 20000
        await rig.run(3)
        rows = rel_historian_rows(rig)
        assert all(r["k"] != -1 for r in rows)
        assert [r["k"] for r in rows] == list(range(rig.loop.k))  # no tick row lost while pruning
        assert worst < 0.5


def test_pruning_a_new_historian_before_its_first_row_is_no_error(tmp_path):
    """The daemon prunes at start, before the first tick has written a row (and so the ``time`` column):
    that is nothing to prune, not an sqlite error logged as "historian pruning failed"."""
    hist = Historian(tmp_path / "new.sqlite")
    try:
        assert hist.prune(time.time()) == 0
        hist.record({"time": 1.0, "t": 0.0, "k": 0})
        assert hist.prune(2.0) == 1  # once rows exist, pruning works as before
    finally:
        hist.close()
