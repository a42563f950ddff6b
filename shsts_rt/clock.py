"""Clocks. The loop asks a Clock for the time and to sleep until an absolute deadline, so tests and
lockstep HIL drive time instead of sleeping on the wall clock."""

from __future__ import annotations

import asyncio
import time
from typing import Protocol


class Clock(Protocol):
    def now(self) -> float:
        """Monotonic seconds."""
        ...

    async def sleep_until(self, deadline: float) -> None:
        """Return once now() >= deadline (or at once if it already is)."""
        ...


class MonotonicClock:
    """The real clock: asyncio's loop.time() is time.monotonic()."""

    def now(self) -> float:
        return time.monotonic()

    async def sleep_until(self, deadline: float) -> None:
        delay = deadline - time.monotonic()
        if delay > 0:
            await asyncio.sleep(delay)


class FakeClock:
    """A clock that jumps to each deadline at once: the loop runs as fast as its I/O allows.

    ``advance(dt)`` lets a test add time (e.g. to simulate an overrun inside a tick)."""

    def __init__(self, start: float = 0.0) -> None:
        self.t = start

    def now(self) -> float:
        return self.t

    def advance(self, dt: float) -> None:
        self.t += dt

    async def sleep_until(self, deadline: float) -> None:
        if deadline > self.t:
            self.t = deadline
        await asyncio.sleep(0)  # yield to the loop like a real sleep would
