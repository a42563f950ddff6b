"""Load generators: CPU burners, SCHED_FIFO, the emulator in its own process, the daemon child."""

from __future__ import annotations

import asyncio
import contextlib
import dataclasses
import json
import os
import selectors
import subprocess
import sys
import tempfile
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from .plan import CHILD_MARK, EXIT_ERROR, EXIT_OK, OPERATING_POINTS, REPO, BenchError, _daemon_config
from .probes import _SamplingPort, rss_mb

_BURNER = (
    "import os, sys, time\n"
    # an ordinary process whatever the benchmark runs at (nice, policy are inherited across fork)
    "try:\n"
    "    os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))\n"
    "    os.setpriority(os.PRIO_PROCESS, 0, 0)\n"
    "except (AttributeError, OSError):\n"
    "    pass\n"
    "end = time.monotonic() + float(sys.argv[1])\n"
    "print('burning', flush=True)\n"
    "x = 0\n"
    "while time.monotonic() < end:\n"
    "    for _ in range(10000):\n"
    "        x += 1\n"
)


@contextlib.contextmanager
def cpu_burners(n: int, max_s: float) -> Iterator[list[subprocess.Popen[str]]]:
    """``n`` busy-looping Python processes, each bounded to ``max_s`` by itself; killed on exit."""
    procs: list[subprocess.Popen[str]] = []
    try:
        for _ in range(n):
            procs.append(
                subprocess.Popen(
                    [sys.executable, "-c", _BURNER, str(max_s)],
                    stdout=subprocess.PIPE,
                    stderr=subprocess.DEVNULL,
                    text=True,
                )
            )
        for p in procs:  # wait (bounded) until each is really in its loop
            _read_line(p, timeout_s=10.0, what="CPU burner")
        yield procs
    finally:
        for p in procs:
            if p.poll() is None:
                p.kill()
        for p in procs:
            with contextlib.suppress(subprocess.TimeoutExpired):
                p.wait(timeout=5.0)
            if p.stdout is not None:
                p.stdout.close()


@contextlib.contextmanager
def realtime_policy(priority: int = 10) -> Iterator[int]:
    """This process in SCHED_FIFO at ``priority`` for the block (yields the priority), then back to
    SCHED_OTHER; yields 0 (and changes nothing) where that is not permitted (no CAP_SYS_NICE, not Linux)."""
    try:
        before = os.sched_getscheduler(0)
        old = os.sched_getparam(0)
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError):
        yield 0
        return
    try:
        yield priority
    finally:
        os.sched_setscheduler(0, before, old)


# ================================================================================================ emulator
def _read_line(proc: subprocess.Popen[str], timeout_s: float, what: str) -> str:
    """The next stdout line of a child, waiting at most ``timeout_s`` (start-up of a subprocess)."""
    assert proc.stdout is not None
    sel = selectors.DefaultSelector()
    sel.register(proc.stdout, selectors.EVENT_READ)
    try:
        if not sel.select(timeout_s):
            raise BenchError(f"{what} (pid {proc.pid}) printed nothing within {timeout_s:g} s")
        line = proc.stdout.readline()
    finally:
        sel.close()
    if not line:
        raise BenchError(f"{what} (pid {proc.pid}) exited with code {proc.wait()} before it started")
    return line.strip()


@dataclass
class EmulatorProcess:
    proc: subprocess.Popen[str]
    mode: str
    stderr_path: Path
    host: str = ""
    port: int = 0

    def wait_listening(self, timeout_s: float = 30.0) -> None:
        """Parse ``listening on HOST:PORT`` (interfaces.md §3) from the child's stdout."""
        line = _read_line(self.proc, timeout_s, f"shsts-rt emulator --mode {self.mode}")
        head, _, hp = line.rpartition(" ")
        host, _, port = hp.rpartition(":")
        if head != "listening on" or not port.isdigit():
            raise BenchError(f"shsts-rt emulator printed {line!r} instead of 'listening on HOST:PORT'")
        self.host, self.port = host, int(port)

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.terminate()
            try:
                self.proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=5.0)
        if self.proc.stdout is not None:
            self.proc.stdout.close()


def start_emulator(mode: str, work: Path) -> EmulatorProcess:
    """``shsts-rt emulator --host 127.0.0.1 --port 0 --mode MODE`` as a separate process (not waited on)."""
    err = work / f"emulator-{mode}.stderr"
    with err.open("w") as fh:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "shsts_rt",
                "emulator",
                "--host",
                "127.0.0.1",
                "--port",
                "0",
                "--mode",
                mode,
            ],
            stdout=subprocess.PIPE,
            stderr=fh,
            text=True,
            cwd=str(REPO),
        )
    return EmulatorProcess(proc, mode, err)


async def _daemon_child(host: str, port: int, ticks: int, state_dir: Path) -> dict[str, Any]:
    from ..clock import FakeClock
    from ..daemon import logsetup
    from ..daemon.app import run_daemon
    from ..daemon.config import SETPOINTS_NAME, SetpointsFile
    from ..daemon.operator import SetpointStore
    from ..io.modbus import ModbusPort
    from ..registers import RegisterMap

    logsetup.configure("auto", "error")  # the state transitions of a cold start are not benchmark output
    cfg = dataclasses.replace(_daemon_config(), state_dir=str(state_dir))
    f0, a0 = OPERATING_POINTS[0]
    SetpointStore(state_dir / SETPOINTS_NAME).save(SetpointsFile(fuel_lpm=f0, air_kg_s=a0, afr=14.7))
    regmap = RegisterMap.from_file(cfg.plc_map_path())
    loops: list[Any] = []
    sp = _SamplingPort(
        ModbusPort(regmap, host, port, timeout_s=cfg.plc.timeout_s), ticks, max(1, ticks // 10), loops
    )
    rss_before = rss_mb()
    rc = await run_daemon(
        cfg,
        state_dir=state_dir,
        plc=(host, port),
        ticks=ticks,
        quiet=True,
        clock=FakeClock(1000.0),
        port=sp,  # type: ignore[arg-type]
        loop_out=loops,
    )
    if rc != 0 or sp.writes < ticks:
        raise BenchError(f"the daemon exited with code {rc} after {sp.writes} of {ticks} writes")
    rss = [v for _, v in sp.samples]
    half = next(v for k, v in sp.samples if k >= ticks // 2)
    return {
        "rss_mb_before_start": rss_before,
        "rss_mb_start": rss[0],
        "rss_mb_end": rss[-1],
        "rss_mb_peak": max(rss),
        "rss_growth_mb": rss[-1] - half,
        "rss_samples": sp.samples,
        "daemon_ticks": ticks,
        "daemon_ticks_per_s_modbus_separate": (ticks - 1) / (sp.t_last - sp.t_first),
        "daemon_states": sp.states,
    }


def _child_main(argv: Sequence[str]) -> int:
    """``python -m shsts_rt.bench --daemon-child HOST PORT TICKS STATE_DIR`` (used by the benchmark only)."""
    host, port, ticks, state_dir = argv[0], int(argv[1]), int(argv[2]), Path(argv[3])
    try:
        res = asyncio.run(_daemon_child(host, port, ticks, state_dir))
    except BenchError as exc:
        print(f"daemon child: {exc}", file=sys.stderr)
        return EXIT_ERROR
    print(CHILD_MARK + json.dumps(res), flush=True)
    return EXIT_OK


def run_daemon_child(emu: EmulatorProcess, ticks: int, work: Path) -> dict[str, Any]:
    state = Path(tempfile.mkdtemp(prefix="d", dir=work))  # short: the operator socket lives here
    err = work / "daemon-child.stderr"
    with err.open("w") as fh:
        try:
            proc = subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "shsts_rt.bench",
                    "--daemon-child",
                    emu.host,
                    str(emu.port),
                    str(ticks),
                    str(state),
                ],
                stdout=subprocess.PIPE,
                stderr=fh,
                text=True,
                cwd=str(REPO),
                timeout=600,
                check=False,
            )
        except subprocess.TimeoutExpired:
            raise BenchError(f"the daemon memory run did not finish {ticks} ticks within 600 s") from None
    for line in proc.stdout.splitlines():
        if line.startswith(CHILD_MARK):
            return json.loads(line[len(CHILD_MARK) :])  # type: ignore[no-any-return]
    tail = (err.read_text(errors="replace").strip().splitlines() or ["no output"])[-1]
    raise BenchError(f"the daemon memory run exited with code {proc.returncode}: {tail}")
