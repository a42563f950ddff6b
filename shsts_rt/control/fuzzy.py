"""Fuzzy inference for the cross-coupling coordinator (Sec. 3.2, Table 1).

Choices where the paper is silent (documented in docs/control.md):

* Seven labels NB, NM, NS, ZO, PS, PM, PB; triangular membership functions with uniform spacing on the
  normalised inputs' domain (-1, 1) (peaks at -1, -2/3, ..., 1, each reaching zero at its neighbours'
  peaks; NB and PB are half-triangles at the domain ends). The output labels are the same triangles on
  the output domain (-D, D).
* Table 1 read with rows = E (the synchronisation error) and columns = Delta-E (its rate), the usual
  layout of such tables; the printed header "Delta-E E \\" is garbled.
* Mamdani inference: AND = min, implication = min (clipping), aggregation = max, centroid
  defuzzification of the aggregate sampled on a uniform grid of the output domain (exact trapezoid
  moments between grid points). scikit-fuzzy's ``control`` module does the same
  and is the independent check in the tests (tests/test_control_fuzzy.py).
* Inputs are clipped to the domain before fuzzification.
"""

from __future__ import annotations

import functools

import numpy as np

LABELS = ("NB", "NM", "NS", "ZO", "PS", "PM", "PB")

# Table 1: RULES[i][j] = output label for E = LABELS[i] (row), Delta-E = LABELS[j] (column)
RULES: tuple[tuple[str, ...], ...] = (
    ("NB", "NB", "NM", "NM", "NS", "ZO", "ZO"),
    ("NB", "NB", "NM", "NS", "NS", "ZO", "ZO"),
    ("NB", "NM", "NS", "NS", "ZO", "PS", "PS"),
    ("NM", "NM", "NS", "ZO", "PS", "PM", "PM"),
    ("NM", "NS", "ZO", "PS", "PS", "PM", "PB"),
    ("ZO", "ZO", "PS", "PS", "PM", "PB", "PB"),
    ("ZO", "ZO", "PS", "PM", "PM", "PB", "PB"),
)
_RULE_IDX = np.array([[LABELS.index(lbl) for lbl in row] for row in RULES])
# _RULE_MASK[k, i, j]: rule (i, j) concludes output label k (aggregation = max over those rules)
_RULE_MASK = _RULE_IDX[None, :, :] == np.arange(len(LABELS))[:, None, None]


def label_peaks(lo: float = -1.0, hi: float = 1.0) -> np.ndarray:
    """Peaks of the seven uniformly spaced triangles on [lo, hi]."""
    return np.linspace(lo, hi, len(LABELS))


_PEAKS_IN = label_peaks()  # the inputs' (fixed domain: built once, not on every call)
_PEAKS_IN.setflags(write=False)


def tri_memberships(x: float | np.ndarray, peaks: np.ndarray) -> np.ndarray:
    """Membership of x in each triangle; shape (7,) for a scalar, (7, len(x)) for an array.

    Triangle k rises linearly from peak k-1 to peak k and falls to peak k+1 (end labels: half triangles,
    zero outside the domain side they do not cover, as skfuzzy.trimf([a, a, b]) gives)."""
    x = np.asarray(x, dtype=float)
    step = peaks[1] - peaks[0]
    mu = np.maximum(0.0, 1.0 - np.abs(x[None, ...] - peaks.reshape((-1,) + (1,) * x.ndim)) / step)
    return mu


def mamdani(e: float, de: float, out_range: float, grid_points: int = 201) -> float:
    """Table 1 Mamdani inference with centroid defuzzification; inputs on (-1, 1), output on +-out_range."""
    e = min(1.0, max(-1.0, e))
    de = min(1.0, max(-1.0, de))
    peaks_in = _PEAKS_IN
    mu_e = tri_memberships(e, peaks_in)
    mu_de = tri_memberships(de, peaks_in)
    firing = np.minimum(mu_e[:, None], mu_de[None, :])  # AND = min, rule (i, j)
    # aggregated strength per output label: max over the rules that conclude it
    strength = np.where(_RULE_MASK, firing[None, :, :], 0.0).max(axis=(1, 2))
    grid, mu_out = _output_grid(out_range, grid_points)
    agg = np.max(np.minimum(mu_out, strength[:, None]), axis=0)  # min implication, max aggregation
    return centroid(grid, agg)


@functools.lru_cache(maxsize=16)
def _output_grid(out_range: float, grid_points: int) -> tuple[np.ndarray, np.ndarray]:
    """The output domain's sample grid and its (7, G) label memberships: built once per domain (the
    coordinator calls mamdani four times a tick with two fixed domains; rebuilding these was ~60 % of
    the tick's computation, measured by the timing benchmark)."""
    grid = np.linspace(-out_range, out_range, grid_points)
    mu_out = tri_memberships(grid, label_peaks(-out_range, out_range))
    grid.setflags(write=False)
    mu_out.setflags(write=False)
    return grid, mu_out


def centroid(x: np.ndarray, mu: np.ndarray) -> float:
    """Centroid of the piecewise-linear function through (x_i, mu_i): exact trapezoid areas and moments."""
    y0, y1 = mu[:-1], mu[1:]
    dx = np.diff(x)
    area = 0.5 * (y0 + y1) * dx
    total = float(np.sum(area))
    if total <= 0.0:
        return 0.0
    with np.errstate(invalid="ignore", divide="ignore"):
        xc = np.where(y0 + y1 > 0, x[:-1] + dx * (y0 + 2.0 * y1) / (3.0 * (y0 + y1)), 0.0)
    return float(np.sum(area * xc) / total)
