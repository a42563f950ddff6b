"""Fit a channel model (``control.<fuel|air>.model``) and the Levinson AR coefficients from a record.

Pure computation: arrays in, a :class:`ChannelFit` out (no I/O).

Record convention (the daemon's tick record, and :class:`shsts_rt.control.predictor.ModelPredictor`)
------------------------------------------------------------------------------------------------------
Tick k reads ``y[k]`` and then writes ``u[k]``, which the actuator holds over the period k .. k+1. The
delay-free model state follows x(k+1) = Ad x(k) + Bd u(k) (exact ZOH of the ModelConfig,
:func:`shsts_rt.control.predictor.discrete_model`) and the reading is y(k) = C x(k - d) + noise with the
dead time d = ``delay_s / T`` a whole number of ticks. This is exactly the convention of the model
predictor, so the fitted ``delay_s`` is what the controllers need.

Model structures
----------------
* fuel (``lag``): y = gain * u through one or two lags. At 1 s sampling the fast 9.4 ms lag changes the
  sampled response by about 1 % of a step's first sample: it is kept fixed (at the configured value,
  default 0.0094 s) and only the dominant lag is fitted (``fuel_lags=1``, the default); ``fuel_lags=2``
  fits both (poorly conditioned; the confidence interval says so). No offset: the pump gives no flow at
  0 V (plant-and-control-notes.md sec. 8), so the static level fixes the gain, and the test signal the
  lag and the dead time.
* air (``integrating``): y = y0 + gain * integral of (u - u_bias) through the servo lag. The integrator's
  start level y0 and the input bias that holds the valve still (u_bias) are fitted with k' and the lag;
  simulating from a fitted start level uses every reading, which the differenced reading would not.

Method
------
For each candidate dead time d (default 0..10 ticks) the parameters are fitted by
``scipy.optimize.least_squares`` (output error: the model simulated over the whole record, the residual
on the first ``1 - validation`` of it after a short burn-in); the dead time kept is the one with the
smallest residual on the *validation* part (the last 30 % by default), which the fit never saw.
Confidence intervals: 95 %, from the Jacobian at the optimum, cov = s^2 (J^T J)^-1.
Noise sigma: the residual standard deviation on the fit part (dof-corrected), minus the reading's
quantisation variance q^2/12 when the record is quantised. NRMSE = ||y - y_model|| / ||y - mean(y)|| on
the validation part (0 = perfect; 1 = no better than the mean).

AR coefficients: :func:`shsts_rt.control.predictor.levinson_fit` (Yule-Walker by Levinson-Durbin,
``scipy.linalg.solve_toeplitz``) on the same readings, not de-meaned (the paper's convention); their sum is
checked against -1 (unit DC gain: a constant level is reproduced without offset).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
from scipy import optimize

from ..control.config import ModelConfig
from ..control.predictor import levinson_fit

Kind = Literal["lag", "integrating"]
CHANNEL_KIND: dict[str, Kind] = {"fuel": "lag", "air": "integrating"}
DEFAULT_FAST_LAG_S = 0.0094  # the fuel pump's fast pole (config/plant.yaml: -106.3 rad/s)
Z95 = 1.959963984540054


class FitError(ValueError):
    """The record cannot be fitted (too short, no excitation, non-finite samples); one sentence."""


@dataclass
class Record:
    """One channel's record at the tick period: ``u[k]`` written at tick k, ``y[k]`` read at tick k."""

    channel: str
    t: np.ndarray
    u: np.ndarray
    y: np.ndarray
    period_s: float = 1.0
    source: str = ""

    def __post_init__(self) -> None:
        self.t = np.asarray(self.t, dtype=float)
        self.u = np.asarray(self.u, dtype=float)
        self.y = np.asarray(self.y, dtype=float)
        if not len(self.t) == len(self.u) == len(self.y):
            raise FitError("the record's time, command and reading columns differ in length")

    def __len__(self) -> int:
        return len(self.y)


@dataclass
class ChannelFit:
    channel: str
    kind: Kind
    gain: float
    time_constants_s: tuple[float, ...]
    delay_s: float
    noise_sigma: float
    u_bias: float = 0.0  # integrating: the input that holds the flow still
    y0: float = 0.0  # integrating: the start level
    ci95: dict[str, float] = field(default_factory=dict)  # half-widths
    nrmse_validation: float = math.nan
    nrmse_fit: float = math.nan
    rms_validation: float = math.nan
    dead_time_costs: dict[int, dict[str, float]] = field(default_factory=dict)
    n_fit: int = 0
    n_validation: int = 0
    split: int = 0
    fitted_lags: int = 1
    quantum: float = 0.0
    ar: dict[str, Any] | None = None
    y_model: np.ndarray | None = None  # the simulated reading over the whole record
    warnings: list[str] = field(default_factory=list)

    @property
    def dead_ticks(self) -> int:
        return int(round(self.delay_s))

    def model(self) -> ModelConfig:
        return ModelConfig(
            kind=self.kind,
            gain=self.gain,
            time_constants_s=self.time_constants_s,
            delay_s=self.delay_s,
            noise_sigma=self.noise_sigma,
        )

    def model_dict(self) -> dict[str, Any]:
        """The ``control.<channel>.model`` mapping (rounded to meaningful digits)."""
        return {
            "kind": self.kind,
            "gain": _sig(self.gain, 5),
            "time_constants_s": [_sig(t, 4) for t in self.time_constants_s],
            "delay_s": float(self.delay_s),
            "noise_sigma": _sig(self.noise_sigma, 3),
        }


def _sig(v: float, digits: int) -> float:
    if v == 0 or not math.isfinite(v):
        return float(v)
    return float(f"{v:.{digits}g}")


# ------------------------------------------------------------------------------------------- simulation
def step_response(kind: Kind, gain: float, taus: tuple[float, ...], n: int, dt: float = 1.0) -> np.ndarray:
    """S(m), m = 0..n-1: the model's response at t = m dt to a unit step of u at t = 0.

    With a zero-order hold the sampled response to a step equals the continuous step response at the
    sample instants, so this is the exact ZOH model (the same as iterating
    :func:`shsts_rt.control.predictor.discrete_model`), in closed form: a chain of lags with distinct time
    constants has s(t)/gain = 1 - sum_i c_i exp(-t / tau_i),
    c_i = tau_i^(n-1) / prod_(j != i) (tau_i - tau_j);
    behind an integrator, s(t)/gain = t - sum_i c_i tau_i (1 - exp(-t / tau_i)). Nearly equal time constants
    are separated by 1e-4 relative (a response change far below any reading's resolution)."""
    ts = sorted((float(t) for t in taus if t > 0), reverse=True)
    for i in range(1, len(ts)):
        if ts[i - 1] - ts[i] < 1e-4 * ts[i - 1]:
            ts[i] = ts[i - 1] * (1 - 1e-4)
    t = np.arange(n) * dt
    c = [
        ti ** (len(ts) - 1) / np.prod([ti - tj for j, tj in enumerate(ts) if j != i])
        for i, ti in enumerate(ts)
    ]
    s: np.ndarray = np.ones(n) if kind == "lag" else t.astype(float)
    for ci, ti in zip(c, ts, strict=True):
        s = s - (ci * np.exp(-t / ti) if kind == "lag" else ci * ti * (1.0 - np.exp(-t / ti)))
    s[0] = 0.0
    return gain * s


def simulate(
    kind: Kind,
    gain: float,
    taus: tuple[float, ...],
    d: int,
    u: np.ndarray,
    dt: float = 1.0,
    *,
    u_bias: float = 0.0,
    y0: float = 0.0,
) -> np.ndarray:
    """The model's reading y_m(k) = C x(k - d) over the record (convention of the module docstring),
    as the superposition of the step responses of the command's moves.

    ``lag``: starts at rest under u[0] (the lags settled); ``integrating``: starts still at ``y0``, driven
    by u - u_bias from rest."""
    u = np.asarray(u, dtype=float)
    n = len(u)
    if kind == "lag":
        v = u - u[0]
        base = gain * u[0]
    else:
        v = u - u_bias
        base = y0
    dv = np.diff(v, prepend=0.0)
    w = np.convolve(dv, step_response(kind, gain, taus, n, dt))[:n] + base
    if d <= 0:
        return np.asarray(w)
    out = np.empty_like(w)
    out[:d] = w[0]
    out[d:] = w[: n - d]
    return out


def _nrmse(y: np.ndarray, ym: np.ndarray) -> float:
    den = float(np.linalg.norm(y - np.mean(y)))
    return float(np.linalg.norm(y - ym) / den) if den > 0 else math.inf


def detect_quantum(y: np.ndarray) -> float:
    """The reading's quantisation step if every sample is a multiple of 10^-n (n = 1..6), else 0."""
    y = y[np.isfinite(y)]
    if len(y) < 3:
        return 0.0
    for n in range(1, 7):
        q = 10.0**-n
        if np.all(np.abs(y / q - np.round(y / q)) < 1e-3) and len(np.unique(np.round(y / q))) > 1:
            return q
    return 0.0


# ------------------------------------------------------------------------------------------------- fit
def fit_channel(
    rec: Record,
    kind: Kind | None = None,
    *,
    delays: range | list[int] | None = None,
    validation: float = 0.3,
    burn_in: int | None = None,
    fuel_lags: int = 1,
    fixed_lag_s: float = DEFAULT_FAST_LAG_S,
    prior: ModelConfig | None = None,
    ar_order: int | None = None,
) -> ChannelFit:
    """Fit one channel (see the module docstring). ``prior`` seeds the initial guess (the configured
    model); ``ar_order`` > 0 also fits the Levinson AR coefficients on the readings."""
    kind = kind or CHANNEL_KIND.get(rec.channel, "lag")
    y, u, dt = rec.y, rec.u, rec.period_s
    if not (np.all(np.isfinite(y)) and np.all(np.isfinite(u))):
        raise FitError(f"the {rec.channel} record contains non-finite samples")
    delays = list(delays) if delays is not None else list(range(0, 11))
    if not delays or min(delays) < 0:
        raise FitError("dead-time candidates must be whole numbers of ticks >= 0")
    n = len(y)
    dmax = max(delays)
    burn = burn_in if burn_in is not None else dmax + 2
    split = int(round(n * (1.0 - validation)))
    if split - burn < 20 or n - split < 10:
        raise FitError(
            f"the {rec.channel} record is too short to fit: {n} ticks (need at least "
            f"{burn + 20 + 10} for the fit and validation parts)"
        )
    du = np.abs(np.diff(u[burn:split]))
    if not np.any(du > 1e-9):
        raise FitError(f"the {rec.channel} command never moves in the fit part: nothing to identify")
    quantum = detect_quantum(y)

    # parameter vector and its decoding
    if kind == "lag":
        prior_taus = tuple(prior.time_constants_s) if prior is not None else (0.3628, fixed_lag_s)
        fixed = tuple(t for t in prior_taus[1:2]) if fuel_lags == 1 else ()
        if fuel_lags == 1 and not fixed:
            fixed = (fixed_lag_s,)
        um = float(np.mean(u[burn:split]))
        g0 = float(np.mean(y[burn:split]) / um) if abs(um) > 1e-6 else (prior.gain if prior else 1.0)
        tau0 = [max(prior_taus[0], 0.05)] if prior_taus else [0.3]
        if fuel_lags == 2:
            tau0 = [max(prior_taus[0], 0.05), max(prior_taus[1] if len(prior_taus) > 1 else 0.01, 0.005)]
        names = ["gain"] + [f"tau{i + 1}_s" for i in range(len(tau0))]
        x0 = np.array([g0] + tau0)
        lb = np.array([1e-9] + [1e-4] * len(tau0))
        ub = np.array([np.inf] + [60.0] * len(tau0))

        def decode(p: np.ndarray) -> dict[str, Any]:
            taus = tuple(float(t) for t in p[1:]) + fixed
            return {"gain": float(p[0]), "taus": taus, "u_bias": 0.0, "y0": 0.0}

    else:
        prior_tau = prior.time_constants_s[0] if prior is not None and prior.time_constants_s else 0.5
        # initial gain from the increments against the mean-removed command (a rough LS estimate)
        dy = np.diff(y[burn:split])
        uc = u[burn : split - 1] - np.mean(u[burn : split - 1])
        g0 = float(abs(np.dot(dy, uc) / max(np.dot(uc, uc), 1e-12))) or (prior.gain if prior else 0.2)
        g0 = prior.gain if prior is not None and not (0.2 * prior.gain < g0 < 5 * prior.gain) else g0
        names = ["gain", "tau1_s", "u_bias", "y0"]
        x0 = np.array([g0, max(prior_tau, 0.05), float(np.mean(u[burn:split])), float(y[0])])
        lb = np.array([1e-9, 1e-4, -np.inf, -np.inf])
        ub = np.array([np.inf, 60.0, np.inf, np.inf])

        def decode(p: np.ndarray) -> dict[str, Any]:
            return {"gain": float(p[0]), "taus": (float(p[1]),), "u_bias": float(p[2]), "y0": float(p[3])}

    fit_sl = slice(burn, split)
    val_sl = slice(split, n)

    def sim(p: np.ndarray, d: int) -> np.ndarray:
        q = decode(p)
        return simulate(kind, q["gain"], q["taus"], d, u, dt, u_bias=q["u_bias"], y0=q["y0"])

    # Variable projection for the dead-time search: the model is linear in the gain (and, integrating, in
    # the start level and gain x bias), so for each candidate d only the lag(s) are searched and the
    # linear parameters solved by least squares inside; the kept d is then polished with every parameter
    # free (its Jacobian gives the confidence intervals).
    n_tau = len(x0) - 1 if kind == "lag" else 1
    ones = np.ones_like(u)

    def basis(taus: tuple[float, ...], d: int) -> np.ndarray:
        if kind == "lag":
            return simulate("lag", 1.0, taus, d, u, dt)[:, None]
        return np.column_stack(
            [
                ones,
                simulate("integrating", 1.0, taus, d, u, dt),
                -simulate("integrating", 1.0, taus, d, ones, dt),
            ]
        )

    def vp_resid(tp: np.ndarray, d: int) -> np.ndarray:
        A = basis(tuple(float(t) for t in tp) + (fixed if kind == "lag" else ()), d)[fit_sl]
        coef, *_ = np.linalg.lstsq(A, y[fit_sl], rcond=None)
        return A @ coef - y[fit_sl]

    def full_params(tp: np.ndarray, d: int) -> np.ndarray:
        taus = tuple(float(t) for t in tp) + (fixed if kind == "lag" else ())
        coef, *_ = np.linalg.lstsq(basis(taus, d)[fit_sl], y[fit_sl], rcond=None)
        if kind == "lag":
            return np.concatenate([[coef[0]], tp])
        g = coef[1] if abs(coef[1]) > 1e-12 else 1e-12
        return np.array([g, tp[0], coef[2] / g, coef[0]])

    best: tuple[float, int, Any] | None = None
    costs: dict[int, dict[str, float]] = {}
    for d in delays:
        try:
            r0 = optimize.least_squares(
                lambda tp, d=d: vp_resid(tp, d),
                x0[1 : 1 + n_tau],
                bounds=(lb[1 : 1 + n_tau], ub[1 : 1 + n_tau]),
            )
            pd = full_params(r0.x, d)
        except (ValueError, np.linalg.LinAlgError) as exc:  # pragma: no cover - degenerate records
            costs[d] = {"fit_rms": math.inf, "validation_rms": math.inf, "error": str(exc)}  # type: ignore[dict-item]
            continue
        ym = sim(pd, d)
        fit_rms = float(np.sqrt(np.mean((ym[fit_sl] - y[fit_sl]) ** 2)))
        val_rms = float(np.sqrt(np.mean((ym[val_sl] - y[val_sl]) ** 2)))
        costs[d] = {"fit_rms": fit_rms, "validation_rms": val_rms}
        if best is None or val_rms < best[0]:
            best = (val_rms, d, pd)
    if best is None:
        raise FitError(f"the {rec.channel} fit failed for every dead-time candidate")
    _, d, pd = best
    if kind == "lag" or pd[0] > 0:
        start = np.clip(pd, lb + 1e-12, np.where(np.isfinite(ub), ub - 1e-12, np.inf))
    else:
        start = x0
    res = optimize.least_squares(
        lambda p: sim(p, d)[fit_sl] - y[fit_sl], start, bounds=(lb, ub), x_scale="jac"
    )
    p = res.x
    q = decode(p)
    ym = sim(p, d)
    resid = ym[fit_sl] - y[fit_sl]
    dof = max(len(resid) - len(p), 1)
    s2 = float(np.dot(resid, resid) / dof)
    sigma = math.sqrt(max(s2 - quantum**2 / 12.0, 0.0))
    ci: dict[str, float] = {}
    warnings: list[str] = []
    try:
        J = res.jac
        cov = s2 * np.linalg.pinv(J.T @ J)
        for i, name in enumerate(names):
            ci[name] = float(Z95 * math.sqrt(max(cov[i, i], 0.0)))
    except (np.linalg.LinAlgError, ValueError):  # pragma: no cover
        warnings.append("the Jacobian is singular: no confidence intervals")
    ci["noise_sigma"] = float(Z95 * sigma / math.sqrt(2.0 * dof))  # chi-square, large-sample
    sorted_costs = sorted(c["validation_rms"] for c in costs.values())
    if len(sorted_costs) > 1 and sorted_costs[1] < 1.05 * sorted_costs[0]:
        warnings.append(
            "the dead-time search is not decisive (the two best candidates fit the validation part within "
            "5 %): excite the channel more (larger amplitude or a longer record)"
        )
    for name in names:
        if name.startswith("tau") and name in ci:
            idx = names.index(name)
            if name == "tau1_s" and 0.1 * abs(p[idx]) < ci[name] <= 0.5 * abs(p[idx]):
                warnings.append(
                    f"{rec.channel} dominant lag {p[idx]:.4g} s: 95 % CI "
                    f"+-{100 * ci[name] / abs(p[idx]):.0f} % "
                    "(a longer record or larger steps narrow it: the CI shrinks with the square root of the "
                    "number of steps)"
                )
            if ci[name] > 0.5 * abs(p[idx]):
                warnings.append(
                    f"{rec.channel} {name} = {p[idx]:.4g} s is poorly determined (95 % CI +-{ci[name]:.2g} s)"
                )
    if float(np.std(y[val_sl])) < 3.0 * max(sigma, quantum):
        warnings.append(
            f"the validation part (last {n - split} ticks) is hardly excited (its spread is within 3 sigma "
            "of the noise): its NRMSE measures the noise, not the model"
        )
    fit = ChannelFit(
        channel=rec.channel,
        kind=kind,
        gain=q["gain"],
        time_constants_s=tuple(q["taus"]),
        delay_s=float(d) * dt,
        noise_sigma=sigma,
        u_bias=q["u_bias"],
        y0=q["y0"],
        ci95=ci,
        nrmse_validation=_nrmse(y[val_sl], ym[val_sl]),
        nrmse_fit=_nrmse(y[fit_sl], ym[fit_sl]),
        rms_validation=float(np.sqrt(np.mean((ym[val_sl] - y[val_sl]) ** 2))),
        dead_time_costs=costs,
        n_fit=split - burn,
        n_validation=n - split,
        split=split,
        fitted_lags=len(p) - 1 if kind == "lag" else 1,
        quantum=quantum,
        y_model=ym,
        warnings=warnings,
    )
    if ar_order:
        fit.ar = fit_ar(y, ar_order)
    return fit


def fit_ar(y: np.ndarray, order: int = 6, demean: bool = False, dc_tol: float = 0.01) -> dict[str, Any]:
    """Levinson AR(order) coefficients on the readings with the DC-sum check (sum a_i = -1 within
    ``dc_tol``: a constant level is then reproduced without offset by the eq 28 predictor)."""
    try:
        a = levinson_fit(np.asarray(y, dtype=float), order, demean=demean)
    except ValueError as exc:
        raise FitError(f"Levinson-Durbin fit: {exc}") from None
    s = float(np.sum(a))
    return {
        "order": order,
        "coeffs": [float(v) for v in a],
        "sum": s,
        "dc_ok": bool(abs(1.0 + s) <= dc_tol),
        "dc_tol": dc_tol,
    }


def model_rms(rec: Record, model: ModelConfig, split: int | None = None) -> float:
    """RMS error of ``model`` simulated over ``rec`` (from index ``split`` on, default the whole record
    after a burn-in), the integrating model's start level and input bias fitted by linear least squares
    (they are operating-point facts, not model parameters). Compares a running model with a new fit."""
    d = int(round(model.delay_s / rec.period_s))
    taus = tuple(model.time_constants_s)
    start = split if split is not None else min(d + 2, len(rec) - 1)
    if model.kind == "lag":
        ym = simulate("lag", model.gain, taus, d, rec.u, rec.period_s)
    else:
        # y0 enters linearly with weight 1, u_bias with the model's response to a constant -1 input
        base = simulate("integrating", model.gain, taus, d, rec.u, rec.period_s)
        ones = np.ones_like(rec.u)
        resp = simulate("integrating", model.gain, taus, d, ones, rec.period_s, u_bias=0.0) - simulate(
            "integrating", model.gain, taus, d, 0 * ones, rec.period_s
        )
        A = np.column_stack([np.ones_like(rec.y), -resp])
        coef, *_ = np.linalg.lstsq(A[start:], rec.y[start:] - base[start:], rcond=None)
        ym = base + A @ coef
    e = rec.y[start:] - ym[start:]
    return float(np.sqrt(np.mean(e**2)))
