"""Input quality (reliability-and-safety.md §2 and §5.4): each flowmeter reading is GOOD or BAD with a reason.

Checks, in order, per channel (fuel L/min, air kg/s):

1. **finite** (``math.isfinite``): NaN / inf are BAD at once;
2. **in range**: the flowmeter span with margin (``quality.*_range_*``);
3. **fresh**: ``plc_cycle`` must move; unchanged for ``stale_ticks`` consecutive ticks marks *every*
   input BAD (stale data from a hung PLC program or a frozen gateway);
4. **plausible rate**: ``|y_k - y_last_good| / (n T)`` above the configured maximum is a spike;
   one sample is rejected (BAD), and the reference stays the last GOOD value;
5. **stuck**: a bit-identical value for ``stuck_ticks`` ticks while that channel's command had moved by
   at least ``stuck_min_cmd_change_v`` in total over ``stuck_ticks`` ticks that lie ``*_dead_ticks`` earlier
   (a live plant answers a moving input after its dead time; a frozen transmitter never does). The dead
   time matters: without it a plant started from rest (fuel reads exactly 0 L/min for the flowmeter's
   3 s) was flagged stuck in the first seconds of ``run --emulator``. A plant at rest with a constant
   command is not flagged. Once flagged,
   the channel stays BAD until the reading moves (else holding the command would "clear" it).

A BAD reading is never used as a measurement: the loop then does not call ``controller.step`` (adaptation
and predictor history stay frozen) and holds, then drives the safe state (see ``loop.py``).
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass, field

from .config import QualitySection

GOOD, BAD = "GOOD", "BAD"


@dataclass
class ChannelQuality:
    name: str
    unit: str
    lo: float
    hi: float
    max_rate: float
    stuck_ticks: int
    stuck_min_cmd_change_v: float
    dead_ticks: int = 0  # ticks before a command change can show in this reading (dead time + lag)
    last_good: float | None = None
    ticks_since_good: int = 0
    stuck_at: float | None = None  # latched once detected: BAD until the reading moves again
    history: deque[tuple[float, float]] = field(default_factory=deque)  # (value, command) pairs

    def check(self, y: float, cmd_v: float | None, period_s: float) -> str | None:
        """Return None if GOOD, else the reason (one short phrase)."""
        self.history.append((y, math.nan if cmd_v is None else cmd_v))
        while len(self.history) > self.stuck_ticks + self.dead_ticks:
            self.history.popleft()
        reason = self._reason(y, period_s)
        if reason is None:
            self.last_good = y
            self.ticks_since_good = 0
        else:
            self.ticks_since_good += 1
        return reason

    def _reason(self, y: float, period_s: float) -> str | None:
        if not math.isfinite(y):
            return f"{self.name} reading is {y!r}"
        if not self.lo <= y <= self.hi:
            return f"{self.name} reading {y:g} {self.unit} outside {self.lo:g} .. {self.hi:g}"
        if self.last_good is not None:
            dt = period_s * (self.ticks_since_good + 1)
            rate = abs(y - self.last_good) / dt
            if rate > self.max_rate:
                return f"{self.name} changed at {rate:.3g} {self.unit}/s (> {self.max_rate:g}): implausible"
        if self.stuck_at is not None:
            if y == self.stuck_at:
                return f"{self.name} reading stuck at {y:g} {self.unit} (latched until it moves)"
            self.stuck_at = None
        if len(self.history) >= self.stuck_ticks + self.dead_ticks:
            # the commands old enough that their effect must show in the latest stuck_ticks readings
            hist = list(self.history)
            values = [v for v, _ in hist[self.dead_ticks :]]
            cmds = [c for _, c in hist[: self.stuck_ticks]]
            if all(v == values[0] for v in values) and all(math.isfinite(c) for c in cmds):
                moved = sum(abs(b - a) for a, b in zip(cmds, cmds[1:], strict=False))
                if moved >= self.stuck_min_cmd_change_v:
                    self.stuck_at = y
                    return (
                        f"{self.name} reading stuck at {y:g} {self.unit} for {len(values)} ticks "
                        f"while its command moved {moved:.2f} V"
                    )
        return None

    def reset_reference(self) -> None:
        """Forget the rate reference (after a long outage the plant may have moved legitimately)."""
        self.last_good = None
        self.ticks_since_good = 0
        self.history.clear()
        self.stuck_at = None


class InputQuality:
    """Quality of the two flowmeters and of the PLC data as a whole (freshness via ``plc_cycle``)."""

    def __init__(self, cfg: QualitySection) -> None:
        self.cfg = cfg
        self.fuel = ChannelQuality(
            "fuel_flow",
            "L/min",
            *cfg.fuel_range_lpm,
            cfg.fuel_max_rate_lpm_s,
            cfg.stuck_ticks,
            cfg.stuck_min_cmd_change_v,
            dead_ticks=cfg.fuel_dead_ticks,
        )
        self.air = ChannelQuality(
            "air_flow",
            "kg/s",
            *cfg.air_range_kg_s,
            cfg.air_max_rate_kg_s_s,
            cfg.stuck_ticks,
            cfg.stuck_min_cmd_change_v,
            dead_ticks=cfg.air_dead_ticks,
        )
        self._last_cycle: float | None = None
        self.cycle_unchanged = 0

    def assess(
        self, inputs: dict[str, float], last_cmd: tuple[float, float] | None, period_s: float
    ) -> dict[str, str | None]:
        """Reasons per channel (None = GOOD) plus ``stale`` for the PLC data as a whole."""
        cycle = inputs.get("plc_cycle")
        if self._last_cycle is not None and cycle == self._last_cycle:
            self.cycle_unchanged += 1
        else:
            self.cycle_unchanged = 0
        self._last_cycle = cycle
        stale = (
            f"plc_cycle frozen at {cycle:g} for {self.cycle_unchanged} ticks: stale data"
            if cycle is not None and self.cycle_unchanged >= self.cfg.stale_ticks
            else None
        )
        fuel_cmd, air_cmd = last_cmd if last_cmd is not None else (None, None)
        fuel = self.fuel.check(inputs.get("fuel_flow", math.nan), fuel_cmd, period_s)
        air = self.air.check(inputs.get("air_flow", math.nan), air_cmd, period_s)
        if stale:
            fuel = fuel or stale
            air = air or stale
        return {"fuel": fuel, "air": air, "stale": stale}

    def reset_reference(self) -> None:
        self.fuel.reset_reference()
        self.air.reset_reference()
        self._last_cycle = None
        self.cycle_unchanged = 0
