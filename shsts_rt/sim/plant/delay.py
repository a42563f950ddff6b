"""Pure time delay y(t) = x(t - tau) (eqs 2 and 12) on a history of the plant's step-end samples.

Decision: the delay is applied to the samples taken at the plant's step ends. When the step dt divides
tau (the 1 s lockstep period with tau = 3 s / 1 s, or realtime sub-steps of 10 ms), t - tau falls on a
stored sample and the lookup is an exact integer shift: no interpolation error, and a step written at
tick k appears in the reading exactly tau later. Otherwise the value is interpolated linearly between
the two samples around t - tau (a second-order-accurate approximation; documented, not hidden).
Before the history starts the delay line returns its initial (settled) value.
"""

from __future__ import annotations

import bisect

_EPS = 1e-9  # s: time stamps closer than this are the same sample (t is built as t0 + k*dt sums)


class DelayLine:
    def __init__(self, delay_s: float, t0: float, value: float) -> None:
        self.delay_s = delay_s
        self.reset(t0, value)

    def reset(self, t0: float, value: float) -> None:
        """Constant history: x(t) = value for every t <= t0 (steady state)."""
        self._t: list[float] = [t0]
        self._x: list[float] = [value]
        self._initial = value

    def push(self, t: float, value: float) -> None:
        self._t.append(t)
        self._x.append(value)
        # keep only what a lookup at the newest time can need (one sample older than t - delay)
        horizon = t - self.delay_s - _EPS
        if len(self._t) > 64 and self._t[32] < horizon:
            cut = bisect.bisect_left(self._t, horizon) - 1
            if cut > 0:
                del self._t[:cut]
                del self._x[:cut]
                self._initial = self._x[0]

    def at(self, t: float) -> float:
        """x(t - delay)."""
        tq = t - self.delay_s
        ts = self._t
        if tq <= ts[0] + _EPS:
            return self._initial if tq < ts[0] - _EPS else self._x[0]
        if tq >= ts[-1] - _EPS:
            return self._x[-1]
        i = bisect.bisect_left(ts, tq - _EPS)
        if abs(ts[i] - tq) <= _EPS:
            return self._x[i]  # exact integer shift
        t0, t1 = ts[i - 1], ts[i]
        x0, x1 = self._x[i - 1], self._x[i]
        return x0 + (x1 - x0) * (tq - t0) / (t1 - t0)

    def state(self) -> tuple[list[float], list[float], float]:
        return (list(self._t), list(self._x), self._initial)

    def set_state(self, st: tuple[list[float], list[float], float]) -> None:
        self._t, self._x, self._initial = list(st[0]), list(st[1]), st[2]
