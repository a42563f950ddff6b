"""What the benchmark measures and how much of it: the keys, the targets, the plan, its error."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

REPO = Path(__file__).resolve().parent.parent.parent
EXIT_OK, EXIT_ERROR, EXIT_CONFIG = 0, 1, 2
CHILD_MARK = "SHSTS-BENCH-RESULT "
SPEED_SCENARIO = "fig3_fuel_step.yaml"

# The paper's coordinated operating point (Fig. 6: fuel 0.068 kg/s = 5.2308 L/min at 780 kg/m3, air 1.0 kg/s)
# and +-10 % on both channels at the same AFR 14.7: the compute run's setpoint schedule.
OPERATING_POINTS: tuple[tuple[float, float], ...] = (
    (5.2308, 1.0),
    (5.7539, 1.1),
    (5.2308, 1.0),
    (4.7077, 0.9),
)
SCHEDULE_EVERY = 250  # ticks between setpoint changes
LATENESS_WARMUP = 5  # start-up ticks left out of the lateness statistics (measure_lateness)

REQUIRED_KEYS = (
    "compute_p50_ms",
    "compute_p99_ms",
    "compute_max_ms",
    "lateness_p50_ms_idle",
    "lateness_p99_ms_idle",
    "lateness_p99_ms_loaded",
    "lateness_max_ms_loaded",
    "modbus_cycle_p50_ms",
    "modbus_cycle_p99_ms",
    "hil_ticks_per_s_modbus",
    "hil_ticks_per_s_inprocess",
    "rss_mb_start",
    "rss_mb_end",
)

# (key, comparison, limit): issue 7 "Must show" on the 2-core machine; rss_growth_mb <= 1 MB is this
# benchmark's reading of "no growth over the run" (the issue gives no number)
TARGETS: tuple[tuple[str, str, float], ...] = (
    ("compute_p99_ms", "<=", 1.0),
    ("lateness_p99_ms_idle", "<=", 5.0),
    ("lateness_p99_ms_loaded", "<=", 10.0),
    ("modbus_cycle_p99_ms", "<=", 2.0),
    ("hil_ticks_per_s_modbus", ">=", 300.0),
    ("rss_mb_end", "<=", 100.0),
    ("rss_growth_mb", "<=", 1.0),
)


class BenchError(Exception):
    """The benchmark could not measure something; the message is one sentence."""


@dataclass(frozen=True)
class BenchPlan:
    """How much of each section to run (``full`` or ``quick``)."""

    compute_ticks: int
    compute_warmup: int
    lateness_ticks: int
    lateness_period_s: float
    modbus_cycles: int
    modbus_warmup: int
    hil_ticks: int
    daemon_ticks: int

    @classmethod
    def full(cls) -> BenchPlan:
        return cls(10_000, 50, 600, 0.020, 5_000, 100, 3_000, 10_000)

    @classmethod
    def quick(cls) -> BenchPlan:
        return cls(300, 20, 40, 0.010, 200, 20, 40, 200)


def _daemon_config() -> Any:
    from ..daemon.config import DEFAULT_CONFIG, DaemonConfig, load_daemon_config

    return load_daemon_config() if DEFAULT_CONFIG.exists() else DaemonConfig()
