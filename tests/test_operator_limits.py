"""The operator socket under abuse (issue 12): a connection cap with a one-line refusal, per-request read and
write timeouts (an idle client or one that never reads is dropped), a 1,100-connection flood that does not
cost the tick its deadline, and EMFILE on accept logged once without a traceback."""

from __future__ import annotations

import asyncio
import contextlib
import json
import os
import resource
import subprocess
import sys
import time

import pytest
from conftest import REL_FUEL_068, RecordingLog

from shsts_rt.daemon.operator import OperatorServer, install_exception_handler
from shsts_rt.sim.rig import build_rig as lockstep_rig

STATUS = b'{"cmd": "status"}\n'


@contextlib.asynccontextmanager
async def served(tmp_path, **kw):
    log = RecordingLog()
    async with lockstep_rig(tmp_path / "s", settle=(REL_FUEL_068, 1.0), log=log) as rig:
        await rig.run(2)
        server = OperatorServer(rig.loop, tmp_path / "op.sock", 0o660, **kw)
        await server.start()
        try:
            yield rig, server, log
        finally:
            await server.close()


async def _ask(path, payload=STATUS):
    reader, writer = await asyncio.open_unix_connection(str(path))
    writer.write(payload)
    await writer.drain()
    line = await asyncio.wait_for(reader.readline(), 5)
    return reader, writer, json.loads(line) if line else None


async def test_connection_cap_refuses_with_one_line_and_frees_up(tmp_path):
    async with served(tmp_path, max_connections=4) as (rig, server, log):
        held = []
        for _ in range(4):
            r, w, reply = await _ask(server.path)
            assert reply["ok"]
            held.append((r, w))
        assert server.active == 4
        r, w, reply = await _ask(server.path)
        assert reply is not None and not reply["ok"] and "4 operator connections" in reply["message"]
        assert await asyncio.wait_for(r.read(), 5) == b""  # and closed: no descriptor held for it
        w.close()
        assert server.refused == 1 and log.named("operator connection refused")
        held[0][1].close()
        await asyncio.wait_for(held[0][0].read(), 5)
        for _ in range(100):  # let the server see the close (no wall-clock sleep: just loop turns)
            if server.active < 4:
                break
            await asyncio.sleep(0)
        _, w, reply = await _ask(server.path)
        assert reply["ok"]
        for _, wr in held[1:] + [(None, w)]:
            wr.close()


async def test_an_idle_client_is_dropped_after_the_request_timeout(tmp_path):
    async with served(tmp_path, timeout_s=0.05) as (rig, server, log):
        reader, writer = await asyncio.open_unix_connection(str(server.path))
        t = time.perf_counter()
        assert await asyncio.wait_for(reader.read(), 5) == b""  # the daemon hung up
        assert time.perf_counter() - t < 2.0
        assert server.timeouts == 1 and server.active == 0
        writer.close()


async def test_a_client_that_never_reads_is_dropped(tmp_path):
    async with served(tmp_path, timeout_s=0.05) as (rig, server, log):
        reader, writer = await asyncio.open_unix_connection(str(server.path))
        writer.write(STATUS * 5000)  # ~5 MB of replies that it never reads
        with contextlib.suppress(ConnectionError):
            await writer.drain()
        for _ in range(2000):
            if server.timeouts:
                break
            await asyncio.sleep(0.001)
        assert server.timeouts == 1 and server.active == 0
        writer.close()
        _, w, reply = await _ask(server.path)  # and the daemon serves the next operator
        assert reply["ok"]
        w.close()


async def test_a_flood_of_1100_connections_keeps_the_tick_on_time(tmp_path):
    async with served(tmp_path) as (rig, server, log):
        conns = []
        worst = 0.0
        for i in range(1100):
            with contextlib.suppress(ConnectionError, OSError):
                conns.append(await asyncio.open_unix_connection(str(server.path)))
            if i % 100 == 0:
                t = time.perf_counter()
                (rec,) = await rig.run(1)
                worst = max(worst, time.perf_counter() - t)
                assert rec["state"] == "normal"
        await asyncio.sleep(0)
        assert server.active <= server.max_connections
        assert server.refused >= 1100 - server.max_connections - 50
        t = time.perf_counter()
        await rig.run(3)
        worst = max(worst, (time.perf_counter() - t) / 3)
        # `status` still answers during the flood (idle connections get dropped or refused)
        for _, w in conns:
            w.close()
        await asyncio.sleep(0)
        for _ in range(200):
            if server.active < server.max_connections:
                break
            await asyncio.sleep(0.001)
        _, w, reply = await _ask(server.path)
        assert reply["ok"] and reply["status"]["state"] == "normal"
        w.close()
        print(f"1100-connection flood: worst tick {1e3 * worst:.1f} ms wall, refused {server.refused}")
        assert worst < 0.5 * rig.loop.period_s
        assert len(log.named("operator connection refused")) <= 3  # logged once (and per 1000), not each


CLIENT = """
import socket, sys
path = sys.argv[1]
sys.stdin.readline()
socks = []
for _ in range(6):
    s = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    s.connect(path)
    socks.append(s)
print("connected", flush=True)
sys.stdin.readline()
"""


@pytest.mark.skipif(sys.platform != "linux", reason="Linux /proc/self/fd")
async def test_emfile_on_accept_is_logged_once_without_a_traceback(tmp_path, capfd):
    async with served(tmp_path) as (rig, server, log):
        aloop = asyncio.get_running_loop()
        old_handler = aloop.get_exception_handler()
        install_exception_handler(aloop, log)
        proc = subprocess.Popen(
            [sys.executable, "-c", CLIENT, str(server.path)],
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            text=True,
        )
        soft, hard = resource.getrlimit(resource.RLIMIT_NOFILE)
        try:
            used = len(os.listdir("/proc/self/fd"))
            resource.setrlimit(resource.RLIMIT_NOFILE, (used + 1, hard))  # room for one accept at most
            proc.stdin.write("go\n")
            proc.stdin.flush()
            for _ in range(5000):  # event-driven: until the accept has failed (bounded)
                if log.named("operator socket out of file descriptors: not accepting for a while"):
                    break
                await asyncio.sleep(0.001)
        finally:
            resource.setrlimit(resource.RLIMIT_NOFILE, (soft, hard))
            aloop.set_exception_handler(old_handler)
        try:
            events = log.named("operator socket out of file descriptors: not accepting for a while")
            assert len(events) == 1, events
            assert "Too many open files" in str(events[0]["error"])
            assert "Traceback" not in capfd.readouterr().err
            (rec,) = await rig.run(1)  # the loop goes on
            assert rec["state"] == "normal"
        finally:
            proc.stdin.write("bye\n")
            proc.stdin.flush()
            proc.wait(10)
