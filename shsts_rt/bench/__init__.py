"""``shsts-rt bench [--quick] --out DIR``: the timing benchmark (issue 7).

Measures, the same way every time, the figures that tell whether the service is sound on a rig PC, and
writes ``DIR/timing.json`` (flat keys + ``machine``) and ``DIR/timing.md`` (the same as a table, with the
targets of issue 7 and whether each was met):

Sections, and how each is measured:

* **compute**: the daemon's own tick, :meth:`shsts_rt.daemon.loop.ControlLoop.tick` (quality checks, both
  NSMPC channels + the fuzzy-PI coordinator in ``controller.step``, the daemon's limits and AFR guard,
  ``controller.track``, the tick record, alarm bookkeeping), timed with ``perf_counter`` around each call
  *minus* the time spent inside the port (PLC I/O; in lockstep the port's write also steps the plant) and
  inside the historian (SQLite). Both are wrapped in timing proxies, so the code timed is exactly the code
  the daemon runs, not a re-implementation. In-process lockstep plant, with a setpoint schedule (+-10 % on
  both channels every 250 ticks) so the controllers see transients. The same ticks' CPU time
  (``time.thread_time``) is reported too: it tells a slow computation from a preempted one.
* **lateness**: the real :class:`ControlLoop` on :class:`~shsts_rt.clock.MonotonicClock` at a shortened
  wall period (20 ms; the algorithms keep their 1 s ``dt``) against the lockstep PLC program in-process;
  lateness = tick start - its absolute deadline ``t0 + k*T`` (the loop's own ``lateness_s``), after
  ``LATENESS_WARMUP`` start-up ticks. Idle; with one CPU-burning subprocess; with one burner per core; and
  that again with the loop in SCHED_FIFO (the measured remedy; only where the policy may be set). The
  benchmark starts and kills the burners, and each also stops itself after a bound, so a killed benchmark
  cannot leave them running.
* **Modbus cycle**: :class:`shsts_rt.io.modbus.ModbusPort` (the daemon's client code: FC4 read + FC16 write
  of the whole holding image, reply checks, register encoding) against ``shsts-rt emulator`` started as a
  separate process on 127.0.0.1 port 0. Realtime emulator: the field-PLC case (a write only stores);
  the lockstep one also steps the plant on every write (``*_lockstep``).
* **HIL throughput**: ``shsts-rt hil run``'s code path (:func:`shsts_rt.hil.runner.arun_scenario`, the
  Fig. 3 scenario stretched to N ticks, first run only) over loopback Modbus and in-process.
* **daemon memory**: the whole daemon (:func:`shsts_rt.daemon.app.run_daemon`: historian, operator socket,
  notifier) in a fresh Python process on a FakeClock, against a separate ``shsts-rt emulator --mode
  lockstep`` process; VmRSS of that process after its first tick and every 10 % of the run (10,000 ticks).
  Its ticks/s are reported as ``daemon_ticks_per_s_modbus_separate``.
* **other load**: for every section, how many cores processes outside the benchmark kept busy
  (``/proc/stat`` minus this process and its children), because a shared machine cannot be made quiet,
  only described. The emulator processes start only after the in-process sections, so their start-up
  does not compete with compute and lateness.

Decisions (the issue leaves them open):

* compute excludes I/O and the historian, because both are outside the computation and have their own
  rows (Modbus cycle, ``historian_p99_ms``); a tick's total wall time is ``compute + io + historian``.
* lateness is measured at 20 ms, not 1 s, so that 600 ticks take 12 s: the scheduling error of an
  absolute-deadline ``asyncio.sleep`` does not depend on the period length (reliability-and-safety.md §7),
  and at 20 ms the tick's own work (~1-2 ms incl. plant step) is a larger share of the period than at 1 s,
  i.e. the shortened period is the harder case.
* "loaded" is one burner (the issue's wording: *a* CPU-burning process); ``*_loaded_all`` adds one burner
  per core, the worst case for a 2-core rig PC.
* memory growth is judged on the second half of the run (``rss_growth_mb`` = RSS at the end - RSS at 50 %):
  the first few thousand ticks fill the historian's bounded SQLite page cache (with the historian off, RSS
  is flat from tick ~2,000; docs/timing.md), which is a one-off rise, not a leak.

``--quick`` runs every section with small counts (seconds; CI), so the command cannot rot. Its figures are
not the ones to quote: ``docs/timing.md`` quotes a full run.

Modules: :mod:`.plan` (keys, targets, the plan), :mod:`.probes` (percentiles, memory, CPU, the timing
proxies), :mod:`.load` (CPU burners, SCHED_FIFO, the emulator and the daemon in their own processes),
:mod:`.measures` (the sections), :mod:`.report` (the whole run, timing.json/timing.md, the command).
"""

from .load import EmulatorProcess, cpu_burners, realtime_policy, run_daemon_child, start_emulator
from .measures import measure_compute, measure_hil, measure_lateness, measure_modbus_cycle
from .plan import (
    OPERATING_POINTS,
    REQUIRED_KEYS,
    TARGETS,
    BenchError,
    BenchPlan,
)
from .probes import ForeignLoad, _children_cpu_s, machine_info, rss_mb, stats_ms
from .report import bench_cli, run_bench, timing_markdown

__all__ = [
    "OPERATING_POINTS",
    "REQUIRED_KEYS",
    "TARGETS",
    "BenchError",
    "BenchPlan",
    "EmulatorProcess",
    "ForeignLoad",
    "_children_cpu_s",
    "bench_cli",
    "cpu_burners",
    "machine_info",
    "measure_compute",
    "measure_hil",
    "measure_lateness",
    "measure_modbus_cycle",
    "realtime_policy",
    "rss_mb",
    "run_bench",
    "run_daemon_child",
    "start_emulator",
    "stats_ms",
    "timing_markdown",
]
