"""Response metrics, pure (plant-and-control-notes.md sec. 6). The HIL runner reuses these.

With sample period T and e = r - y after a step of size dr at t0:
IAE = sum |e| T; ISE = sum e^2 T; ITAE = sum (t - t0) |e| T; overshoot = (max y - y_final) / |dr| x 100 %
(signed by the step direction); 2 % settling time = last time |y - y_final| > 0.02 |dr|, measured from t0;
steady-state error = r - mean(y over the final window); input total variation TV = sum |u_{k+1} - u_k|.
Coordination: ratio error = (air / fuel_mass - target AFR) / target AFR, from the actual flows; its
peak (absolute, %), its IAE (% s) and the time spent below the minimum AFR (rich time, s).
Arrays are numpy, one sample per tick; ``t`` in s.
"""

from __future__ import annotations

import numpy as np

from ..units import lpm_to_kg_s


def _window(t: np.ndarray, t0: float, t1: float | None = None) -> np.ndarray:
    m = t >= t0 - 1e-9
    if t1 is not None:
        m &= t < t1 - 1e-9
    return m


def iae(
    t: np.ndarray, r: np.ndarray, y: np.ndarray, t0: float = 0.0, t1: float | None = None, T: float = 1.0
) -> float:
    m = _window(t, t0, t1)
    return float(np.sum(np.abs(r[m] - y[m])) * T)


def ise(
    t: np.ndarray, r: np.ndarray, y: np.ndarray, t0: float = 0.0, t1: float | None = None, T: float = 1.0
) -> float:
    m = _window(t, t0, t1)
    return float(np.sum((r[m] - y[m]) ** 2) * T)


def itae(
    t: np.ndarray, r: np.ndarray, y: np.ndarray, t0: float = 0.0, t1: float | None = None, T: float = 1.0
) -> float:
    m = _window(t, t0, t1)
    return float(np.sum((t[m] - t0) * np.abs(r[m] - y[m])) * T)


def final_value(t: np.ndarray, y: np.ndarray, window_s: float = 10.0) -> float:
    """Mean of y over the last ``window_s`` seconds."""
    return float(np.mean(y[t >= t[-1] - window_s + 1e-9]))


def overshoot_pct(
    t: np.ndarray, y: np.ndarray, y0: float, y_final: float, t0: float = 0.0, t1: float | None = None
) -> float:
    """Peak beyond y_final in the step's direction, % of |y_final - y0| (0 if none)."""
    dr = y_final - y0
    if dr == 0:
        return 0.0
    m = _window(t, t0, t1)
    peak = np.max(y[m] * np.sign(dr)) * np.sign(dr)
    return float(max(0.0, (peak - y_final) * np.sign(dr) / abs(dr) * 100.0))


def settling_time(
    t: np.ndarray, y: np.ndarray, y_final: float, band: float, t0: float = 0.0, t1: float | None = None
) -> float:
    """Seconds from t0 to the last sample outside |y - y_final| <= band (0 if never outside).

    Returns inf if the last sample of the window is still outside the band."""
    m = _window(t, t0, t1)
    tt, yy = t[m], y[m]
    out = np.abs(yy - y_final) > band
    if not np.any(out):
        return 0.0
    if out[-1]:
        return float("inf")
    last = int(np.nonzero(out)[0][-1])
    return float(tt[last + 1] - t0)


def steady_state_error(t: np.ndarray, r: np.ndarray, y: np.ndarray, window_s: float = 10.0) -> float:
    m = t >= t[-1] - window_s + 1e-9
    return float(np.mean(r[m] - y[m]))


def total_variation(u: np.ndarray) -> float:
    return float(np.sum(np.abs(np.diff(u))))


def ratio_error(
    fuel_lpm: np.ndarray, air_kg_s: np.ndarray, afr: float | np.ndarray, density_kg_per_l: float = 0.78
) -> np.ndarray:
    """(air / fuel mass flow - AFR) / AFR per sample (nan where there is no fuel)."""
    fuel_kg = lpm_to_kg_s(np.asarray(fuel_lpm), density_kg_per_l)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(fuel_kg > 0, np.asarray(air_kg_s) / fuel_kg, np.nan)
    return (ratio - afr) / afr


def ratio_error_peak_pct(t: np.ndarray, err: np.ndarray, t0: float = 0.0, t1: float | None = None) -> float:
    m = _window(t, t0, t1)
    return float(np.nanmax(np.abs(err[m])) * 100.0)


def ratio_error_iae(
    t: np.ndarray, err: np.ndarray, t0: float = 0.0, t1: float | None = None, T: float = 1.0
) -> float:
    """Integral of |ratio error|, % s."""
    m = _window(t, t0, t1)
    return float(np.nansum(np.abs(err[m])) * 100.0 * T)


def rich_time_s(
    fuel_lpm: np.ndarray, air_kg_s: np.ndarray, afr_min: float, density_kg_per_l: float = 0.78, T: float = 1.0
) -> float:
    """Seconds with the actual AFR below afr_min."""
    fuel_kg = lpm_to_kg_s(np.asarray(fuel_lpm), density_kg_per_l)
    rich = (fuel_kg > 0) & (np.asarray(air_kg_s) < afr_min * fuel_kg)
    return float(np.sum(rich) * T)


def dead_time_iae_bound(step: float, theta_s: float, T: float = 1.0) -> float:
    """(theta + T) |dr|: no causal controller can move a measurement before its dead time."""
    return (theta_s + T) * abs(step)


# --- added for the HIL runner (issue 5): figures the HIL scenarios check that the set above lacks -------
def steady_state_band(t: np.ndarray, r: np.ndarray, y: np.ndarray, window_s: float = 10.0) -> float:
    """max |r - y| over the final ``window_s`` seconds: the "±0.01 L/min" / "±2.5 g/s" accuracy band
    the paper quotes for its experiments (Sec. 5.2), in the channel's unit."""
    m = t >= t[-1] - window_s + 1e-9
    return float(np.max(np.abs(r[m] - y[m])))


def follow_gain(
    t: np.ndarray, follower: np.ndarray, leader: np.ndarray, t0: float = 0.0, t1: float | None = None
) -> float:
    """How much one flow follows the other's deviation: sum(a f) / sum(f^2) over [t0, t1).

    ``leader`` and ``follower`` are deviations from their setpoints, each normalised by its setpoint
    (dimensionless). The least-squares slope of follower on leader: 0 when the follower ignores the
    leader's upset, 1 when it follows exactly in proportion (the ratio then holds), negative when it
    moves the other way. nan when the leader did not move.
    """
    m = _window(t, t0, t1)
    f, a = np.asarray(leader)[m], np.asarray(follower)[m]
    den = float(np.sum(f * f))
    return float(np.sum(a * f) / den) if den > 0 else float("nan")
