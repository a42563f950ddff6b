"""Dead-time predictors: the paper's Levinson AR predictor (eqs 27-28) and a model-based alternative.

Symbols
-------
y(k)        measured output at tick k (flowmeter reading; carries the dead time)
a_i         AR coefficients, paper sign convention: y_m(k) = -sum_{i=1..n} a_i y(k-i)     (eq 27)
d           prediction horizon in samples                                                  (eq 28)
P0(z)       delay-free nominal model of the channel (ZOH-discretised ModelConfig)
y_hat(k)    predicted (undelayed) output: the estimate of the flow entering the combustor now

Levinson-Durbin fit
-------------------
The Yule-Walker equations R phi = r with R_ij = r(|i-j|) are solved by ``scipy.linalg.solve_toeplitz``
(Levinson-Durbin recursion); a_i = -phi_i. *De-meaning decision*: the default is NOT to remove the mean.
The paper's coefficients sum to -1.00004 (unit DC gain), which is exactly what a Yule-Walker fit on a
non-de-meaned step response gives, and only then does the predictor reproduce a constant level (a
flow setpoint) without an offset. ``demean=True`` fits the fluctuation around the mean (the textbook
estimator, and statsmodels' default); :class:`ArPredictor` then predicts around the fitted mean.

Model-based predictor
---------------------
The AR predictor sees y only, so it can extrapolate but cannot know the input moves already on their way
through the dead time. :class:`ModelPredictor` is the Smith form y_hat(k) = y(k) + P0 (1 - z^-d) u(k),
computed as y_m(k) + [y(k) - y_m(k-d)] with the model output y_m, plus (optional, for integrating
channels) the residual's trend times the horizon: on an integrator a constant input disturbance makes
the residual y - y_m(k-d) a ramp, and a plain Smith predictor then has a steady offset (the known
Smith-on-integrator problem, Matausek & Micic 1996, paper ref 4); extrapolating the ramp over d samples
removes it.
"""

from __future__ import annotations

import dataclasses
import math
from collections import deque
from collections.abc import Sequence

import numpy as np
from scipy.linalg import expm, solve_toeplitz

from .config import ModelConfig


def noise_gate(prev: float, x: float, noise: float, sigmas: float, gain: float) -> float:
    """Amplitude-selective smoothing: a move of x from the last output beyond ``sigmas`` x ``noise`` (an
    upset's onset) is taken at once, a smaller one (the noise) is smoothed with ``gain`` per tick. With no
    noise estimate (``noise`` <= 0) every move is taken at once."""
    if noise <= 0.0 or abs(x - prev) > sigmas * noise:
        return x
    return prev + gain * (x - prev)


# ------------------------------------------------------------------------------------ Levinson-Durbin
def autocorrelation(y: np.ndarray, maxlag: int, demean: bool = False) -> np.ndarray:
    """Biased autocorrelation r(0..maxlag) = (1/N) sum y(t) y(t+lag) (the Yule-Walker estimator)."""
    y = np.asarray(y, dtype=float)
    if demean:
        y = y - y.mean()
    n = len(y)
    return np.array([np.dot(y[: n - lag], y[lag:]) / n for lag in range(maxlag + 1)])


def levinson_fit(y: np.ndarray, order: int, demean: bool = False) -> np.ndarray:
    """AR coefficients {a_i} (eq 27 sign) of order ``order`` from a record ``y`` by Levinson-Durbin.

    Raises ValueError for a record too short or without energy (r(0) = 0).
    """
    y = np.asarray(y, dtype=float)
    if order < 1:
        raise ValueError(f"AR order must be >= 1, got {order}")
    if len(y) <= order:
        raise ValueError(f"need more than {order} samples to fit an AR({order}) model, got {len(y)}")
    if not np.all(np.isfinite(y)):
        raise ValueError("the record for the Levinson-Durbin fit contains non-finite samples")
    r = autocorrelation(y, order, demean)
    if r[0] <= 0:
        raise ValueError("the record has no energy (all samples zero after de-meaning)")
    phi = solve_toeplitz(r[:order], r[1 : order + 1])  # Yule-Walker by Levinson-Durbin recursion
    return -np.asarray(phi)


def ar_predict(a: np.ndarray | tuple[float, ...], history: np.ndarray, d: int) -> float:
    """Eq 28: y_m(k+d|k), the AR model iterated d steps with predictions replacing future samples.

    ``history[0]`` is y(k), ``history[1]`` is y(k-1), ... (at least len(a) samples).
    """
    a = np.asarray(a, dtype=float)
    n = len(a)
    buf = list(np.asarray(history, dtype=float)[:n])  # newest first
    if len(buf) < n:
        raise ValueError(f"the AR({n}) predictor needs {n} past samples, got {len(buf)}")
    for _ in range(d):
        nxt = -float(np.dot(a, buf[:n]))  # eq 27 with y(k+j-i) or its prediction
        buf.insert(0, nxt)
    return buf[0]


class ArPredictor:
    """The paper's Levinson predictor: y_hat = y_m(k+d|k) (eq 28) from the measured history only."""

    def __init__(self, a: tuple[float, ...] | np.ndarray, d: int, mean: float = 0.0) -> None:
        self.a = np.asarray(a, dtype=float)
        self.d = int(d)
        self.mean = float(mean)  # the fitted mean when the coefficients came from a de-meaned record
        self._hist: deque[float] = deque(maxlen=len(self.a))

    def reset(self, y: float, u: float = 0.0) -> None:
        """Steady history y(k-i) = y for all i (bumpless: the first prediction is y itself, up to the
        AR model's DC gain)."""
        self._hist.clear()
        self._hist.extend([y - self.mean] * len(self.a))

    def update(self, y: float, u_prev: float = 0.0) -> float:  # u unused: the AR predictor sees y only
        if not self._hist:
            self.reset(y)
        self._hist.appendleft(y - self.mean)
        return ar_predict(self.a, np.array(self._hist), self.d) + self.mean

    def next_delta(self, u: float) -> float:
        return 0.0  # no input model

    def components(self) -> dict[str, float]:
        return {"resid": 0.0, "trend": 0.0}


class NoPredictor:
    """y_hat = y: the control law acts on the delayed measurement ("without predictor", Fig. 3)."""

    d = 0

    def reset(self, y: float, u: float = 0.0) -> None:
        pass

    def update(self, y: float, u_prev: float = 0.0) -> float:
        return y

    def next_delta(self, u: float) -> float:
        return 0.0

    def components(self) -> dict[str, float]:
        return {"resid": 0.0, "trend": 0.0}


# ------------------------------------------------------------------------------------ model predictor
def discrete_model(model: ModelConfig, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact ZOH discretisation (matrix exponential) of the delay-free ModelConfig.

    State: a chain of first-order lags x_1 .. x_m (x_1 driven by u), then the output: for ``lag`` the
    last lag is the output times the gain; for ``integrating`` an integrator y' = gain * x_m follows.
    Returns (Ad, Bd, C) with x(k+1) = Ad x(k) + Bd u(k), y(k) = C x(k).
    """
    taus = [t for t in model.time_constants_s if t > 0]
    m = len(taus)
    n = m + (1 if model.kind == "integrating" else 0)
    if n == 0:  # a pure gain with no dynamics: one fast state so the structure stays uniform
        taus, m, n = [1e-6], 1, 1
    A = np.zeros((n, n))
    B = np.zeros(n)
    for i, tau in enumerate(taus):
        A[i, i] = -1.0 / tau
        if i == 0:
            B[0] = 1.0 / tau
        else:
            A[i, i - 1] = 1.0 / tau
    C = np.zeros(n)
    if model.kind == "integrating":
        A[m, m - 1] = model.gain
        C[m] = 1.0
    else:
        C[m - 1] = model.gain
    M = np.zeros((n + 1, n + 1))
    M[:n, :n] = A * dt
    M[:n, n] = B * dt
    E = expm(M)
    return E[:n, :n], E[:n, n], C


MAX_DELAY_ADAPT = 4  # ticks beyond the configured dead time the model predictor keeps history for


class ModelPredictor:
    """Smith/ARX-style predictor: y_hat(k) = y(k) + y_m(k) - y_m(k-d) + g * trend * d.

    ``update(y, u_prev)`` takes the measurement at tick k and the command that was applied over the last
    period (k-1 .. k), advances the model one step and returns the estimate of the undelayed output now.
    d = round(delay_s / dt) samples. For a ``lag`` model the model state is bounded; for an
    ``integrating`` one it grows with the integral of the (disturbance-compensating) command, which in
    float64 costs nothing measurable for years of operation at these magnitudes.
    """

    def __init__(
        self,
        model: ModelConfig,
        dt: float,
        trend_gain: float = 0.0,
        trend_filter: float = 0.5,
        resid_tau_s: float = 0.0,
        trend_noise_sigmas: float = 0.0,
    ):
        self.model = model
        self.trend_noise_sigmas = trend_noise_sigmas
        # robustness filter on the model error (filtered Smith predictor, Normey-Rico & Camacho): the
        # residual y - y_m(k-d) reaches the prediction through a first-order low-pass of this time
        # constant, so a dead-time or gain error of the model (and the flowmeter noise) is corrected
        # slowly instead of being fed back at the loop's full bandwidth
        self.resid_alpha = 1.0 if resid_tau_s <= 0 else 1.0 - math.exp(-dt / resid_tau_s)
        self._resid_f = 0.0
        self.dt = dt
        self.d = int(round(model.delay_s / dt))
        self.Ad, self.Bd, self.C = discrete_model(model, dt)
        self.trend_gain = trend_gain
        self.trend_filter = trend_filter
        self.x = np.zeros(len(self.Bd))
        self.d_max = self.d + MAX_DELAY_ADAPT
        self.d_frac = 0.0  # the dead time's part beyond d ticks (set_delay)
        self.noise_sigma = 0.0  # the reading's noise sigma (the rig loop's estimate, TwoChannelController)
        self._ym: deque[float] = deque(maxlen=self.d_max + 1)
        self._resid = 0.0
        self._trend = 0.0
        self._started = False
        self._u_ss = 0.0
        self._gain_factor = 1.0

    def steady_state(self, y: float, u: float) -> None:
        """Model at rest with output y under constant input u. Lag: the states settle at u and the
        residual y - gain*u absorbs any gain error or offset. Integrating: the flow is assumed still, so u
        is the input that balances whatever disturbance there is (u_ss); the model then sees u - u_ss."""
        n = len(self.x)
        if self.model.kind == "integrating":
            self.x = np.zeros(n)  # lags at rest: the model is driven by u - u_ss (see update)
            self.x[n - 1] = y
            self._trend = 0.0  # the measured flow is flat: u is balancing an unknown disturbance
        else:
            self.x = np.full(n, u)
        ym = float(self.C @ self.x)
        self._ym.clear()
        self._ym.extend([ym] * (self.d_max + 1))
        self._resid = y - ym
        self._resid_f = self._resid
        self._started = True
        self._u_ss = u

    def reset(self, y: float, u: float = 0.0) -> None:
        self.steady_state(y, u)

    def update(self, y: float, u_prev: float) -> float:
        if not self._started:
            self.steady_state(y, u_prev)
        u_in = u_prev
        if self.model.kind == "integrating":
            # The integrating model is driven by the command *minus* the one that held the flow still at
            # the last (re)start: at rest the model output stays flat, and a steady disturbance shows up
            # as a residual ramp that the trend term extrapolates.
            u_in = u_prev - self._u_ss
        self.x = self.Ad @ self.x + self.Bd * u_in
        ym_now = float(self.C @ self.x)
        self._ym.append(ym_now)
        # y(k) - y_m(k - d), d possibly between two ticks (the reading interpolates between them)
        resid = y - self._ym_delayed()
        diff = resid - self._resid
        self._resid = resid
        self._trend = self.trend_filter * self._trend + (1.0 - self.trend_filter) * diff
        self._resid_f += self.resid_alpha * (resid - self._resid_f)
        # the trend extrapolates the residual over the dead time and over the robustness filter's lag
        # ((1 - alpha) / alpha samples on a ramp): a steady input disturbance on the integrating channel
        # then leaves no offset in the prediction (measured: 0.15 % left with the lag uncompensated)
        lag = (1.0 - self.resid_alpha) / self.resid_alpha
        return ym_now + self._resid_f + self.trend_gain * self._trend_eff() * (self.d + self.d_frac + lag)

    def _trend_eff(self) -> float:
        """The trend the prediction extrapolates, shrunk towards 0 where it is within the noise its own
        EWMA of white reading noise has (sigma_t = sigma sqrt(2 (1 - a) / (1 + a)) per tick):
        t^5 / (t^4 + b^4), b = k sigma_t, k = ``trend_noise_sigmas``. The noise the trend picks up in steady
        state does not reach the law (the prediction was 1.4-1.8 x as noisy as the reading, the
        extrapolation's share). A ramp beyond the band passes but for (b / t)^4 of itself: 0.1 V on the air
        valve at the default noise ramps the residual 11 b per tick, 0.007 % lost. Decisions, measured
        (docs/control.md "The air trend within its noise"): not a soft dead band (t - b beyond b), which
        would leave its whole band in the prediction of a steady disturbance for good (2.3 g/s); not
        t^3 / (t^2 + b^2), whose slope exceeds 1 (up to 1.125) over 1-5 b, where a hot valve's upset ramp
        sits, and which sustained an air-fuel limit cycle on three campaign draws. 0 or no noise estimate:
        the trend as it is."""
        t = self._trend
        if self.trend_noise_sigmas <= 0.0 or self.noise_sigma <= 0.0:
            return t
        a = self.trend_filter
        band = self.trend_noise_sigmas * self.noise_sigma * math.sqrt(2.0 * (1.0 - a) / (1.0 + a))
        t4 = t**4
        return t * t4 / (t4 + band**4) if t != 0.0 else 0.0

    def _ym_delayed(self) -> float:
        """y_m(k - d), d possibly between two ticks (the reading interpolates linearly between them)."""
        return (1.0 - self.d_frac) * self._ym[-1 - self.d] + self.d_frac * self._ym[-2 - self.d]

    @property
    def gain(self) -> float:
        return self.model.gain * self._gain_factor

    def set_gain(self, g: float) -> None:
        """Use gain g from now on (the rig loop's estimate, FlowBounds): the lag channel's static gain,
        the integrating channel's rate per volt. The model history is rescaled and the residual shifted
        with it, so the prediction moves only by what the new gain says about the moves still inside the
        dead time (no bump)."""
        if not g > 0:
            return
        f = g / self.gain
        if abs(f - 1.0) < 1e-9:
            return
        old_d = self._ym_delayed()
        self._ym = deque((v * f for v in self._ym), maxlen=self._ym.maxlen)
        self.C = self.C * f
        shift = old_d - self._ym_delayed()
        self._resid += shift
        self._resid_f += shift
        self._gain_factor *= f

    def set_delay(self, d: float) -> None:
        """Use a dead time of d ticks from now on (the rig loop's dead-time estimate, FlowBounds; it may
        lie between two ticks); the model history is kept long enough for any d up to the configured one
        + MAX_DELAY_ADAPT."""
        d = max(0.0, min(float(d), float(self.d_max - 1)))
        self.d = int(math.floor(d + 1e-9))
        self.d_frac = d - self.d if d - self.d > 1e-6 else 0.0

    def next_delta(self, u: float) -> float:
        """Model change of the output over the next period if u is applied now (y_hat(k+1) - y_hat(k))."""
        u_in = u - self._u_ss if self.model.kind == "integrating" else u
        return (
            float(self.C @ (self.Ad @ self.x + self.Bd * u_in))
            - float(self.C @ self.x)
            + self.trend_gain * self._trend_eff()
        )

    @property
    def residual(self) -> float:
        """The last reading less the model's output at its dead time, y(k) - y_m(k - d)."""
        return self._resid

    def components(self) -> dict[str, float]:
        return {"resid": self._resid, "trend": self._trend}


def make_predictor(
    kind: str,
    model: ModelConfig,
    dt: float,
    ar_coeffs: tuple[float, ...],
    horizon: int,
    trend_gain: float,
    trend_filter: float,
    resid_tau_s: float = 0.0,
    trend_noise_sigmas: float = 0.0,
) -> ArPredictor | ModelPredictor | NoPredictor:
    if kind == "model":
        return ModelPredictor(model, dt, trend_gain, trend_filter, resid_tau_s, trend_noise_sigmas)
    if kind == "levinson":
        return ArPredictor(ar_coeffs, horizon)
    if kind == "none":
        return NoPredictor()
    raise ValueError(f"unknown predictor kind {kind!r} (choices: model, levinson, none)")


def dc_gain(a: tuple[float, ...] | np.ndarray) -> float:
    """Steady-state gain of the AR recursion: 1 / (1 + sum a_i); infinite at sum a_i = -1."""
    s = 1.0 + float(np.sum(a))
    return math.inf if s == 0 else 1.0 / s


# ------------------------------------------------------------------------------- robust flow bounds
class FlowBounds:
    """Bounds on the *actual* flow of one channel now (and one period ahead), valid for every plant whose
    gain lies in ``gain_factors`` x the model's gain and whose measurement dead time lies within
    ``delay_margin_s`` of the model's, narrowed by what the record has shown; the lags are the model's
    (they are shorter than one period).

    The reading carries the dead time: y(k) = F(k - d). With m(k) the unit-gain model output driven by
    the applied commands, each hypothesis (d, g) gives F(k) = y(k) + g (m(k) - m(k - d)). The bounds are
    the extremes over the hypotheses *still consistent with the data*:

    * one hypothesis per candidate dead time d (whole ticks). Each keeps an exponentially weighted
      least-squares fit of the reading's increments on the model's increments d ticks earlier,
      dy(k) = g_d dm(k - d) (increments: an offset or an input bias drops out), with its residual energy;
    * adjacent pairs (d, d + 1) fit a dead time between two ticks (the reading interpolates:
      dy = a dm(k - d) + b dm(k - d - 1), a, b >= 0, gain a + b, fraction b / (a + b));
    * a hypothesis whose residual energy exceeds the best one's by more than ``reject_ratio`` (and more
      than the noise floor) is dropped (never a member of the best pair); with enough excitation the
      gain of a kept hypothesis is narrowed to g_d x (1 +- ``estimate_margin``), clipped to the prior
      range; a lag channel at still commands (and at a bumpless start) learns its static gain y / m;
    * the integrating channel adds, per hypothesis, the input-disturbance rate the reading shows beyond
      any gain of its range (learnt fast while the model is still, held while its own moves make it
      unidentifiable); the fuel guard's bound (``guard_lower``, ``next_lower(guard=True)``) takes a lean
      rate as having ended just after the last reading (``_end_share``).

    ``delay_estimate`` and ``gain_estimate()`` are what the rig loop hands to the law's predictor.

    Once the commands have been still for the longest dead time all hypotheses meet the reading, so the
    bounds cost nothing in steady state; at a start from rest (no record yet) they take the whole prior
    range, which is exactly where a pump 1.5 x the model's gain ran rich with the nominal model's
    estimate (AFR 10.9, measured). Decision (measured): with the prior range for ever, the hypotheses
    that the data had already refuted (a 4 s dead time re-adding a step the reading already showed)
    clipped the fuel law every few ticks and the fuel limit-cycled on the nominal plant.
    A noise margin of ``noise_k`` sigma widens both bounds.
    """

    LAMBDA = 0.97  # forgetting factor of the fits (~33 ticks of memory)
    REL_MARGIN = 0.005  # relative widening of both bounds: lag and noise-level errors of the model
    BIAS_FILTER = 0.6  # EWMA factor of the integrating channel's unexplained rate (as the predictor's trend)
    BIAS_HOLD = 0.97  # ... and while the model's own moves make it unidentifiable
    BIAS_STEP = 4.0  # the guard's rate: a change beyond this many sigmas of a reading increment at once
    PAIR_GAIN = 0.5  # a pair fit replaces the best single dead time when its residual is below this share
    GROWTH_CONFIRM = 1.0  # an onset's growth counts if the tick before moved the same way by these sigmas
    GROWTH_ALONE = 5.0  # ... or if the onset's own move is beyond these sigmas
    ONSET_GROWS = 2  # ticks after an onset a further move the same way is its rate still growing
    ONSET_HOLD = 3  # ticks beyond the longest dead time the fits skip after an onset (its rate's growth)
    LAG_MARGIN = 0.3  # the lag channel's first time constant is known to within this share (a1 0.7-1.3 x)
    PAIR_FRAC_MARGIN = 0.25  # the bounds take a pair's fitted fraction f as f +- this (clipped to [0, 1])
    MIN_SNR = 100.0  # weighted energy of the model's moves over the noise's to trust a fit
    MIN_INFORMATIVE = 5.0  # ... gathered over at least this many (weighted) informative ticks
    FIT_X2 = 9.0  # a fit's residual per degree of freedom beyond this many increment variances ...
    MODEL_SHARE = 0.05  # ... and beyond this share of what it explains: the fit tells nothing (_fit)

    def __init__(
        self,
        model: ModelConfig,
        dt: float,
        gain_factors: tuple[float, float],
        delay_margin_s: float,
        noise_k: float = 2.0,
        estimate_margin: float = 0.15,
        reject_ratio: float = 4.0,
    ) -> None:
        unit = ModelConfig(
            kind=model.kind, gain=1.0, time_constants_s=model.time_constants_s, delay_s=model.delay_s
        )
        self.Ad, self.Bd, self.C = discrete_model(unit, dt)
        # lag channel: the pump's lag is known to within LAG_MARGIN (its a1, 0.7-1.3 x), so the bounds
        # take the model's moves under its first time constant that much shorter and longer too (the
        # extremes of the moves; the fits and the point estimate keep the model's own)
        self._alt: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
        if model.kind == "lag" and self.LAG_MARGIN > 0 and model.time_constants_s:
            for f in (1.0 - self.LAG_MARGIN, 1.0 + self.LAG_MARGIN):
                taus = tuple(t * (f if j == 0 else 1.0) for j, t in enumerate(model.time_constants_s))
                self._alt.append(discrete_model(dataclasses.replace(unit, time_constants_s=taus), dt))
        self.kind = model.kind
        self.gain = model.gain
        self.prior_lo = model.gain * gain_factors[0]
        self.prior_hi = model.gain * gain_factors[1]
        self.estimate_margin = estimate_margin
        self.reject_ratio = reject_ratio
        d = model.delay_s / dt
        self.d_lo = max(0, int(math.floor((model.delay_s - delay_margin_s) / dt + 1e-9)))
        self.d_hi = max(
            self.d_lo, int(math.ceil((model.delay_s + delay_margin_s) / dt - 1e-9)), int(round(d))
        )
        self.d_nom = int(round(d))
        self.margin = noise_k * model.noise_sigma
        self.noise_sigma = 0.0  # the reading's present noise sigma (the rig loop's estimate; 0: none)
        # residual energy a true hypothesis collects from the reading's noise alone (increments: 2 sigma^2)
        self.noise_energy = 2.0 * max(model.noise_sigma, 1e-6) ** 2 / (1.0 - self.LAMBDA)
        self.noise_floor = 9.0 * self.noise_energy  # 3 sigma
        self._set_x(np.zeros(len(self.Bd)))
        self._m: deque[float] = deque(maxlen=self.d_hi + 3)
        self._alt_x = [np.zeros(len(b)) for _a, b, _c in self._alt]
        self._alt_m: list[deque[float]] = [deque(maxlen=self.d_hi + 3) for _ in self._alt]
        # each other lag's move over the next period is c0 + c1 u with c0 = (C A - C) x, c1 = C B
        self._alt_k = [(c @ a - c, float(c @ b)) for a, b, c in self._alt]
        self._alt_lines: list[tuple[float, float]] = [(0.0, c1) for _k, c1 in self._alt_k]
        self._c1 = float(self.C @ self.Bd)  # the model's move over the next period per volt
        # integrating channel: the travel an input upset that ends leaves, in ticks of its rate: n ticks
        # after the end, n - (the unit model's step response after n ticks) / T, the servo lag's share
        # (about its 0.37 s from the first tick on; ``_end_share``); the lag channel has no such rate
        self._end_travel = [0.0] * (self.d_hi + 2)
        if model.kind == "integrating":
            x_step = np.zeros(len(self.Bd))
            for n in range(1, self.d_hi + 2):
                x_step = self.Ad @ x_step + self.Bd
                self._end_travel[n] = n - float(self.C @ x_step) / dt
        self._u_ss = 0.0
        self._y_prev: float | None = None
        self._bias_lo = self._bias_hi = 0.0
        n = self.d_hi - self.d_lo + 1
        self._clear_rates(n)
        self.delay_estimate: float | None = None  # the record's dead time (ticks), once it shows one
        self._n_info = 0.0
        self._since_info = math.inf  # ticks since the last informative one (a move the fits can tell by)
        self._g_static: float | None = None
        self._hold = 0  # ticks the fits still skip after an upset's onset
        self._restarted = False  # the fits restarted at an onset and have not told anything since
        self._clear_fit()
        self.upper = self.lower = self.nominal = 0.0
        self.kept: list[int] = list(range(self.d_lo, self.d_hi + 1))
        # the pair fit the record prefers, (index of its shorter dead time, fraction f), or None, and the
        # pair's members kept only as its members (each alone is refuted by the record)
        self._pair: tuple[int, float] | None = None
        self._pair_only: frozenset[int] = frozenset()
        self.excited = False
        self.best_delay = self.d_nom
        self.g_ranges: list[tuple[float, float]] = [(self.prior_lo, self.prior_hi)] * n
        # the widest gain range over the kept hypotheses (reported; the guard's hold cap uses it)
        self.g_lo, self.g_hi = self.prior_lo, self.prior_hi

    def _set_x(self, x: np.ndarray) -> None:
        """The model at state x (always reassigned, never changed in place), with its output now and
        its free response over the next period, which every move over that period starts from
        (``_next_delta``: several calls a tick), and that move at the rest command (``_lines``)."""
        self.x = x
        self._cx = float(self.C @ x)
        self._ax = self.Ad @ x
        self._c0 = float(self.C @ self._ax) - self._cx  # the move over the next period at the rest command

    def _set_alt(self, j: int, x: np.ndarray, fill: int = 1) -> None:
        """Lag j of the bank at state x: its output into its history (``fill`` times) and its move over
        the next period as c0 + c1 u (``_alt_lines``)."""
        k, c1 = self._alt_k[j]
        self._alt_x[j] = x
        self._alt_m[j].extend([float(self._alt[j][2] @ x)] * fill)
        self._alt_lines[j] = (float(k @ x), c1)

    def _clear_fit(self) -> None:
        """The fits' exponentially weighted sums, empty: per hypothesis the regressor's (the model's
        increment) square, its products with the reading's increment and with the next hypothesis',
        and for the integrating channel's intercept the regressor's, the increments' and the weights'."""
        # (plain lists of floats: numpy's per-element indexing was the fit's largest cost per tick, and
        # elementwise + - * / round the same; min() of a list is exact)
        n = self.d_hi - self.d_lo + 1
        self._sxx = [0.0] * n
        self._sxy = [0.0] * n
        self._syy = [0.0] * n
        self._sx12 = [0.0] * max(0, n - 1)
        self._sx = [0.0] * n
        self._sy = 0.0
        self._sw = 0.0
        self._n_fit = 0.0  # informative ticks in these sums (weighted as they are)

    def _clear_rates(self, n: int) -> None:
        """The input-disturbance rates of the n hypotheses, at rest (zero)."""
        self._bias_rates = [0.0] * n
        self._bias_fast = [0.0] * n  # the same rates, a change beyond BIAS_STEP sigmas taken at once
        self._bias_growth = [0.0] * n  # ... and the last such change while it grew the rate (an onset)
        self._target_prev = [0.0] * n  # the last tick's unexplained increment while at rest (else 0)
        self._onset_age = [math.inf] * n  # ticks since the gate took an onset (inf: none)
        self._onset_sign = [0.0] * n  # ... and the way it moved the rate
        self._guard_rates = [0.0] * n  # per hypothesis the lower of the rate and the guard's (_fit)
        self._bias_guard = 0.0  # the lowest rate over the kept hypotheses of either (the fuel guard's)
        # the change of the rate an onset took at once this tick (else 0), the air law's (onset_step)
        self._onset_steps = [0.0] * n
        self._rest_rates = [0.0] * n  # a noise-free reading's: the rate the last onset took
        self._fed = [0.0] * n  # the rate the onset steps have stood for so far (_onset_step)

    def reset(self, y: float, u: float) -> None:
        """At rest: the commands have been u for ever (integrating: u holds the flow still). The fits are
        kept: what the record showed of the plant stays true across a bumpless restart."""
        self._u_ss = u if self.kind == "integrating" else 0.0
        self._set_x(np.zeros(len(self.Bd)) if self.kind == "integrating" else np.full(len(self.Bd), u))
        self._m.clear()
        self._m.extend([self._cx] * (self.d_hi + 3))
        for j, (_a, b, _c) in enumerate(self._alt):
            self._alt_m[j].clear()
            self._set_alt(j, np.full(len(b), u), fill=self.d_hi + 3)
        self._y_prev = y
        self._bias_lo = self._bias_hi = 0.0  # at rest: u holds the flow still
        if self.kind == "lag" and self._g_static is None and u >= self.MIN_LEVEL:
            # at rest (the bumpless start's own assumption): the reading is the steady flow of u, so the
            # static gain is known from the first tick; a restart against a running rig keeps its fuel
            g = y / u
            if 0.5 * self.prior_lo <= g <= 2.0 * self.prior_hi:
                self._g_static = g
                lo = max(self.prior_lo, g * (1.0 - self.estimate_margin))
                hi = min(self.prior_hi, g * (1.0 + self.estimate_margin))
                self.g_ranges = [(min(lo, hi), max(lo, hi))] * len(self.g_ranges)
                self.g_lo, self.g_hi = min(lo, hi), max(lo, hi)
        self._clear_rates(len(self._bias_rates))
        self.upper = y + self.margin
        self.lower = self.guard_lower = y - self.margin
        self.nominal = y

    def update(self, y: float, u_prev: float) -> tuple[float, float]:
        """The reading at tick k and the command applied over the last period -> (lower, upper) now."""
        if not self._m:
            self.reset(y, u_prev)
        self._set_x(self.Ad @ self.x + self.Bd * (u_prev - self._u_ss))
        self._m.append(self._cx)
        for j, (ad, bd, _c) in enumerate(self._alt):
            self._set_alt(j, ad @ self._alt_x[j] + bd * u_prev)
        m = list(self._m)  # oldest first; m[-1] = m(k), m[-1-d] = m(k-d)
        ms: list[Sequence[float]] = [m, *self._alt_m]  # the model and the lag bank's other lags
        self._fit(y, m)
        hi = lo = lo_g = None
        # per hypothesis still consistent with the record: its gain range, the model's move the reading
        # has not shown yet, and the input disturbance's share over that time (the guard's fast one last)
        # (the moves: one per lag of the bank, the model's first)
        hyps: list[tuple[float, float, list[float], float, float]] = []
        for i, d in enumerate(range(self.d_lo, self.d_hi + 1)):
            if d not in self.kept or i in self._pair_only:
                continue
            b = self._bias_rates[i] * d
            moves = [mj[-1] - mj[-1 - d] for mj in ms]
            hyps.append((*self.g_ranges[i], moves, b, self._end_share(self._guard_rates[i], d)))
        if self._pair is not None:
            # a dead time between two ticks, d + f: the reading interpolates, y = (1 - f) F(k - d) +
            # f F(k - d - 1), so the flow now is y + g ((1 - f) (m(k) - m(k - d)) + f (m(k) - m(k - d - 1))),
            # taken at f +- PAIR_FRAC_MARGIN (linear in f: the extremes are at the ends). Decision,
            # measured: with the pair's refuted shorter member as a hypothesis of its own, a 2.92 s fuel
            # dead time gave an upper bound at the old flow (5.14 L/min against 3.84) the tick the reading
            # began to show a 100 -> 70 % step, the air floor drove the air back up and the guard cut
            # the fuel 16 % (campaign draw seed 32, d0012)
            i0, f = self._pair
            d0 = self.d_lo + i0
            for fe in (max(0.0, f - self.PAIR_FRAC_MARGIN), min(1.0, f + self.PAIR_FRAC_MARGIN)):
                moves = [(1.0 - fe) * (mj[-1] - mj[-1 - d0]) + fe * (mj[-1] - mj[-2 - d0]) for mj in ms]
                b = (1.0 - fe) * self._bias_rates[i0] * d0 + fe * self._bias_rates[i0 + 1] * (d0 + 1)
                r0, r1 = self._guard_rates[i0], self._guard_rates[i0 + 1]
                bf = (1.0 - fe) * self._end_share(r0, d0) + fe * self._end_share(r1, d0 + 1)
                hyps.append((*self.g_ranges[i0], moves, b, bf))
        for g_lo, g_hi, moves, b, b_fast in hyps:
            up = max([g_hi * delta if delta > 0 else g_lo * delta for delta in moves])
            dn = min([g_lo * delta if delta > 0 else g_hi * delta for delta in moves])
            # integrating channel: an input disturbance moves the flow at the rate the reading shows
            # beyond the model's increments, and goes on over the d ticks the reading has not shown yet.
            # (the rate is what the hypothesis' gain range cannot explain, so a gain error is not
            # counted twice)
            up += b
            hi = up if hi is None else max(hi, up)
            lo = dn + b if lo is None else min(lo, dn + b)
            lo_g = dn + b_fast if lo_g is None else min(lo_g, dn + b_fast)
        assert hi is not None and lo is not None and lo_g is not None  # the best hypothesis is kept
        margin = self.margin + self.REL_MARGIN * abs(y)
        self.upper = y + hi + margin
        self.lower = y + lo - margin
        self.guard_lower = y + lo_g - margin
        # the point estimate: the record's gain and dead time where it has shown them, else the model's
        g = self.gain_estimate() or self.gain
        d = self.kept[0] if self.excited and len(self.kept) == 1 else self.d_nom
        self.nominal = y + g * (m[-1] - m[-1 - d])
        return self.lower, self.upper

    def _fit(self, y: float, m: list[float]) -> None:
        y_prev, self._y_prev = self._y_prev, y
        if y_prev is None:
            return
        dy = y - y_prev
        sigma = max(self.margin / 2.0, 1e-9)
        noise = max(sigma, self.noise_sigma)  # the reading's (the rig loop's estimate where larger)
        # a reading increment's noise sigma, from the rig loop's estimate (0 without one: no onset test)
        inc_sigma = math.sqrt(2.0) * noise if self.noise_sigma > 0 else 0.0
        # per kept dead time: the middle of its gain range and the model's increment this reading shows
        moves = [(0.5 * sum(self.g_ranges[d - self.d_lo]), m[-1 - d] - m[-2 - d]) for d in self.kept]
        # the model at rest under every kept dead time: only then is a reading's move no response to the
        # commands under any hypothesis still consistent with the record (an upset's onset). Under one
        # hypothesis alone it is not: a reading falling one tick after a commanded air decrease is "still"
        # under the longest dead time, whose onset rate taken at once dropped the guard's bound 0.07 kg/s
        # below the air floor's and cut the fuel 48 % under its setpoint on a 100 -> 70 % load step
        # (campaign draw seed 32, d0036: fuel 3.66 -> 1.9 L/min, measured). "Within the noise" is the
        # reading's noise as the gate takes it (the rig loop's estimate where it is larger than the
        # configured one): at the configured noise a 2 x noisy reading's own wander kept the law's
        # command moving by more than that, and the gate shut through a -0.1 V air upset on a 0.74 x
        # valve (robustness noise seed 2, d0011: the fuel guard followed at the filtered rate and the
        # mixture ran at AFR 13.7 for 4 ticks, measured)
        at_rest = all(g * abs(dm) <= 3.0 * noise for g, dm in moves)
        onset = False  # the reading took an upset's onset (a move no kept hypothesis explains, at rest)
        if self.kind == "integrating":
            # unexplained increment (model units per tick) under each hypothesis: the input disturbance's
            # rate if that dead time is the true one (under a wrong one it is the timing error, which is
            # why each hypothesis keeps its own: the bounds take the extremes over them), smoothed
            self._onset_steps = [0.0] * len(self._onset_steps)
            for i, d in enumerate(range(self.d_lo, self.d_hi + 1)):
                dm = m[-1 - d] - m[-2 - d]
                g_a, g_b = self.g_ranges[i]
                still = (g_b - g_a) * abs(dm) <= 3.0 * sigma
                if still:
                    # the model barely moved: the reading's increment is the disturbance's, whatever the
                    # gain (identifiable), learnt at the predictor's trend rate
                    target, a = dy - 0.5 * (g_a + g_b) * dm, self.BIAS_FILTER
                else:
                    # the model moved: only what no gain of the range explains is surely disturbance;
                    # the estimate follows that slowly (a disturbance persists over a few seconds)
                    lo_i, hi_i = sorted((g_a * dm, g_b * dm))
                    target, a = dy - min(max(dy, lo_i), hi_i), self.BIAS_HOLD
                self._bias_rates[i] = a * self._bias_rates[i] + (1.0 - a) * target
                # the fuel guard's rate: the same, except that an upset's onset (a change beyond BIAS_STEP
                # sigmas of the increment's noise while the model is still) is taken at once (the air
                # floor keeps the rate above: taken at once there it drove the air 15-20 % over after the
                # rich upset, measured). Without a noise estimate it is the rate above.
                fast = self._bias_fast[i]
                growth = rest_target = 0.0  # the onset's growth (_guard_rate); the target the next tick reads
                if inc_sigma <= 0.0:
                    fast = self._bias_rates[i]
                    # a noise-free reading (no noise estimate): a change of the unexplained rate at rest is
                    # an onset as it shows, beyond BIAS_STEP sigmas of the configured noise (onset_step);
                    # while the model moves the last onset's rate follows the smoothed one
                    if still and at_rest:
                        if abs(target - self._rest_rates[i]) > self.BIAS_STEP * math.sqrt(2.0) * noise:
                            self._onset_steps[i] = self._onset_step(
                                i, target, self._rest_rates[i], math.sqrt(2.0) * noise
                            )
                            self._rest_rates[i] = target
                    else:
                        self._rest_rates[i] = self._bias_rates[i]
                elif still and at_rest:
                    # ... and only while the model's own move is within the reading's noise under every kept
                    # dead time (at_rest): with a narrow
                    # fitted range `still` holds under a moving command too, and a loop's own swing (the
                    # gain or timing error of a large dm) was taken at once as an onset and cut the fuel
                    # every few ticks (smith_pi, robustness d0190: a limit cycle, air overshoot 23 %)
                    new = noise_gate(fast, target, inc_sigma, self.BIAS_STEP, 1.0 - a)
                    # an onset the gate took at once, confirmed by the tick before moving the same way
                    # by GROWTH_CONFIRM sigmas (the ramp's first, partial increment) or by its own size
                    # beyond GROWTH_ALONE sigmas (white noise: about once in 10^9 ticks): its growth
                    # counts one tick more in the guard's rate (_guard_rate). Unconfirmed, a single noise
                    # spike past the gate at rest would be doubled: it cut the fuel 9 % at a steady 50 %
                    # load (programmes campaign, ramp_step_down d0015, 48 s; 2 % with the rate alone).
                    # Without the size rule, a 2 s air reading shows nothing of an upset on the tick
                    # before the one the gate takes (programmes step_down_up: 14 rich-tick runs of 100, 5)
                    move = abs(target - fast)  # the change the gate measures
                    last = self._target_prev[i]
                    led = last * target > 0.0 and abs(last) > self.GROWTH_CONFIRM * inc_sigma
                    confirmed = led or move > self.GROWTH_ALONE * inc_sigma
                    took = move > self.BIAS_STEP * inc_sigma
                    onset = onset or took
                    # the ticks right after an onset the gate took: its rate is still growing (the servo's
                    # lag, a start within a tick), so a further move the same way is taken at once and
                    # grown too, however small; the gate's smoothing is for noise about a settled rate.
                    # Decision, measured: smoothed, the second increment of a -0.1 V air upset (-0.012
                    # against the onset's -0.007 kg/s, 3 sigma) left the guard's bound one period ahead
                    # 2.3 % above the actual air and the fuel ran a tick at AFR 13.98 (programmes
                    # step_down_up d0020, 204 s; d0093 13.83)
                    grows = (
                        not took
                        and self._onset_age[i] < self.ONSET_GROWS
                        and (target - fast) * self._onset_sign[i] > 0.0
                    )
                    if grows:
                        new = target
                    if (took and confirmed or grows) and (new - fast) * new > 0.0:
                        growth = new - fast
                    if took:
                        self._onset_age[i], self._onset_sign[i] = 0.0, math.copysign(1.0, target - fast)
                    if took and confirmed or grows:  # the ticks whose move the guard's rate counts
                        self._onset_steps[i] = self._onset_step(i, new, fast, inc_sigma)
                    fast, rest_target = new, target
                else:
                    fast = a * fast + (1.0 - a) * target
                self._onset_age[i] += 1.0
                self._bias_growth[i] = growth
                self._target_prev[i] = rest_target
                self._bias_fast[i] = fast
            self._guard_rates = [min(r, self._guard_rate(i)) for i, r in enumerate(self._bias_rates)]
            kept = [i for i, d in enumerate(range(self.d_lo, self.d_hi + 1)) if d in self.kept]
            self._bias_lo = float(min(self._bias_rates[i] for i in kept))
            self._bias_hi = float(max(self._bias_rates[i] for i in kept))
            # the next period's share, after the longest dead time (of a lean rate ~0: _end_share)
            self._bias_guard = self._end_share(min(self._guard_rates[i] for i in kept), 1, self.d_hi)
        elif inc_sigma > 0.0 and self.excited:
            # lag channel: an input upset's onset is a reading increment beyond BIAS_STEP sigmas that no
            # kept hypothesis' model move explains, the model at rest under every one of them
            onset = at_rest and min(abs(dy - g * dm) for g, dm in moves) > self.BIAS_STEP * inc_sigma
        if onset:
            # an upset's onset: the fits start afresh once it has shown under every dead time and the lag
            # (ONSET_HOLD ticks on), the integrating channel's intercept then the new rate; meanwhile the
            # ranges and the kept dead times stand. Decision, measured: fitted through it, the reading's
            # move against the law's (or the guard's) answering command read as a gain far off the
            # true one: the air's fell to the prior's lowest (d0096, below); the fuel's after the rich
            # pair's +0.1 V fell 28 % (its upper bound then credited the guard's cut at that gain and the
            # guard cut the fuel to 2.0 L/min where the air burnt 3.0 at afr_min; same draw, 226 s)
            self._clear_fit()
            self._hold = self.d_hi + self.ONSET_HOLD
            self._restarted = True
        lam = self.LAMBDA
        held = self._hold > 0  # the ticks after an onset: the fits skip the upset's rise
        self._hold = max(0, self._hold - 1)
        if not held:
            # the model's increment that shows in this reading under each dead time d
            dms = [m[-1 - d] - m[-2 - d] for d in range(self.d_lo, self.d_hi + 1)]
            dyy = dy * dy
            self._sxx = [lam * s + dm * dm for s, dm in zip(self._sxx, dms, strict=True)]
            self._sxy = [lam * s + dm * dy for s, dm in zip(self._sxy, dms, strict=True)]
            self._syy = [lam * s + dyy for s in self._syy]
            self._sx = [lam * s + dm for s, dm in zip(self._sx, dms, strict=True)]
            # adjacent pairs: a dead time between two ticks
            self._sx12 = [lam * s + d0 * d1 for s, d0, d1 in zip(self._sx12, dms[:-1], dms[1:], strict=True)]
            self._sw = lam * self._sw + 1.0
            self._sy = lam * self._sy + dy
        sxx, sxy, syy, sx12 = self._sxx, self._sxy, self._syy, self._sx12
        intercept = self.kind == "integrating" and self.noise_sigma > 0.0
        if intercept:
            # the fit with an intercept (the exponentially weighted sums centred): an input disturbance
            # moves the reading by a constant rate the model's increments do not explain, and a law that
            # holds the flow against it holds the model's increment constant off zero. Fitted without one,
            # that pair (dm constant, dy zero) reads as a gain near zero: the air's fitted range fell to
            # the prior's lowest gain, 0.6 x the true one, the bounds credited a raise of the command at
            # that gain and the air floor drove the air 19 % over its setpoint, the coordinator's fuel
            # after it (programmes campaign, ramp_step_down d0096, 240-260 s, measured).
            # Only with the rig loop's noise estimate, i.e. with the onset gate that restarts the fits at
            # an upset (above). Without it (pi, ratio) the guard's rate lags an upset's growth by the
            # trend's filter, and the collapsed gain's conservative air floor had been making up for that
            # lag: with the intercept there, pi ran a rich tick after the robustness rich upset on 15 more
            # of 200 draws (robustness.yaml: 174 -> 160 passed, measured); their fit stays as it was
            w = max(self._sw, 1e-9)  # (0 right after a fresh start of the fits: every sum is 0)
            sx, sy = self._sx, self._sy
            syy_c = sy * sy / w
            sxx = [s - x * x / w for s, x in zip(self._sxx, sx, strict=True)]
            sxy = [s - x * sy / w for s, x in zip(self._sxy, sx, strict=True)]
            syy = [s - syy_c for s in self._syy]
            sx12 = [s - x0 * x1 / w for s, x0, x1 in zip(self._sx12, sx[:-1], sx[1:], strict=True)]
        resid: list[float] = []
        gains: list[float] = []
        # a fit whose regressor has too little variation left (a centred sum of a constant increment)
        # keeps its last gain: its estimate would be the noise's
        g2, snr_energy = self.gain**2, self.MIN_SNR * self.noise_energy
        fits = [g2 * s >= snr_energy for s in sxx]
        prior_lo, prior_hi = self.prior_lo, self.prior_hi
        for s_xx, s_xy, s_yy in zip(sxx, sxy, syy, strict=True):
            g = s_xy / s_xx if s_xx > 1e-12 else self.gain
            g = min(max(g, prior_lo), prior_hi)
            gains.append(g)
            resid.append(max(0.0, s_yy - 2.0 * g * s_xy + g * g * s_xx))
        # A dead time between two ticks d and d + 1 (the reading interpolates: y = (1 - f) F(k - d) +
        # f F(k - d - 1)): a two-regressor fit per adjacent pair, a = g (1 - f), b = g f, both >= 0.
        pair_best: tuple[float, int, float, float] | None = None  # (residual, i, gain, f)
        for i in range(len(sx12)):
            s11, s22, s12 = sxx[i], sxx[i + 1], sx12[i]
            det = s11 * s22 - s12 * s12
            if det <= 1e-12 * max(s11 * s22, 1e-30):
                continue
            a = (s22 * sxy[i] - s12 * sxy[i + 1]) / det
            b = (s11 * sxy[i + 1] - s12 * sxy[i]) / det
            if a < 0 or b < 0 or a + b <= 0:
                continue
            r = syy[i] - 2 * (a * sxy[i] + b * sxy[i + 1])
            r += a * a * s11 + 2 * a * b * s12 + b * b * s22
            r = max(0.0, r)
            if pair_best is None or r < pair_best[0]:
                g = min(max(a + b, self.prior_lo), self.prior_hi)
                pair_best = (r, i, g, b / (a + b))
        best = min(resid)
        frac: tuple[int, float, float] | None = None  # (i, gain, f) when a pair fits clearly better
        if pair_best is not None and pair_best[0] < self.PAIR_GAIN * best:
            frac = (pair_best[1], pair_best[2], pair_best[3])
            best = pair_best[0]
        limit = max(self.reject_ratio * best, best + self.noise_floor)
        # a fit that the reading's noise cannot explain tells nothing of the gain: with the intercept, a
        # residual beyond FIT_X2 increment variances per degree of freedom (and beyond MODEL_SHARE of what
        # the fit explains: the model's own lag error) says the rate was not constant over the window
        # (an upset that ended while the law moved, which the onset gate cannot see). Decision, measured:
        # fitted through a +0.1 V air pulse's end on a 1.3 x valve read 2 s late, the true dead time's gain
        # came out at 0.16-0.18 (true 0.34, x2 17-31, a clean fit's 0.1-3), its range fell to (0.18, 0.21),
        # the fuel guard's air bound stood 2-3 % above the actual air and the mixture ran at AFR 13.8
        # (docs/control.md "A fit the noise cannot explain"). Such a fit narrows no range and refutes no
        # dead time; the ranges and kept dead times stand.
        consistent = [True] * len(resid)
        best_consistent = True
        if intercept:
            tol = self.FIT_X2 * 2.0 * noise * noise  # per degree of freedom (a reading increment's variance)
            share = self.MODEL_SHARE
            dof = max(self._sw - 2.0, 1.0)  # (a gain and an intercept)
            consistent = [
                r <= tol * dof + share * g * g * s for r, g, s in zip(resid, gains, sxx, strict=True)
            ]
            if frac is not None and pair_best is not None:  # (two gains and an intercept)
                i0, g = frac[0], frac[1]
                best_consistent = pair_best[0] <= tol * max(self._sw - 3.0, 1.0) + share * g * g * (
                    sxx[i0] + sxx[i0 + 1]
                )
                consistent[i0] = consistent[i0 + 1] = best_consistent
            else:
                best_consistent = consistent[resid.index(min(resid))]
        # enough excitation: the model's moves explain far more than the reading's noise could, over
        # several informative ticks (one big move fits anything); once trusted, the fits stay trusted
        # (the plant does not change while the commands are still, and the sums decay together)
        dm_nom = m[-1 - self.d_nom] - m[-2 - self.d_nom]
        tells = 25.0 * max(self.margin / 2.0, 1e-6) ** 2  # a model move 5 sigma beyond the noise, squared
        informative = self.gain**2 * dm_nom * dm_nom > tells
        self._n_info = lam * self._n_info + (1.0 if informative else 0.0)
        if not held:
            self._n_fit = lam * self._n_fit + (1.0 if informative else 0.0)
        # a move the dead-time fits can tell by: on the integrating channel a change of the model's
        # increment (a command held off the rest command ramps the model by a constant, which the reading
        # cannot tell from a steady input disturbance's ramp: after an upset the law holds exactly that)
        move = dm_nom
        if self.kind == "integrating":
            move = dm_nom - (m[-2 - self.d_nom] - m[-3 - self.d_nom])
        self._since_info = 0.0 if self.gain**2 * move * move > tells else self._since_info + 1.0
        excited = self.excited or (g2 * min(self._sxx) >= snr_energy and self._n_info >= self.MIN_INFORMATIVE)
        static = self._static_gain(y, m)
        told = any(fits) and self._n_fit >= self.MIN_INFORMATIVE
        if excited and self.excited and not told and (intercept or self._restarted):
            # no fit has variation left to tell by (with the intercept, a constant increment has none), or
            # none yet since an onset restarted them: the dead times, gains and estimate stand
            return
        self._restarted = False
        kept, ranges = [], []
        for i, d in enumerate(range(self.d_lo, self.d_hi + 1)):
            if static is not None and not excited:
                # still commands: every hypothesis agrees on the static gain y / m (lag channel)
                lo = max(self.prior_lo, static * (1.0 - self.estimate_margin))
                hi = min(self.prior_hi, static * (1.0 + self.estimate_margin))
                self.g_ranges[i] = (min(lo, hi), max(lo, hi))
            in_pair = frac is not None and i in (frac[0], frac[0] + 1)
            if excited and resid[i] > limit and not in_pair and best_consistent:
                ranges.append(self.g_ranges[i])
                continue
            if d not in self.kept and not best_consistent:  # (refuted before: stays refuted)
                ranges.append(self.g_ranges[i])
                continue
            kept.append(d)
            if excited and (fits[i] or not intercept) and consistent[i]:  # (a lag fit is refitted once told)
                g = frac[1] if in_pair and frac is not None else gains[i]
                lo = max(self.prior_lo, g * (1.0 - self.estimate_margin))
                hi = min(self.prior_hi, g * (1.0 + self.estimate_margin))
                ranges.append((min(lo, hi), max(lo, hi)))
            else:
                ranges.append(self.g_ranges[i])
        self.kept, self.g_ranges = kept, ranges
        self._pair, self._pair_only = None, frozenset()
        if excited and frac is not None:
            self._pair = (frac[0], frac[2])
            self._pair_only = frozenset(i for i in (frac[0], frac[0] + 1) if resid[i] > limit)
        was_excited = self.excited
        self.excited = excited
        # the dead time the record shows, in ticks (fractional between two ticks), or None. It moves only
        # while the last informative move is still showing under some hypothesis (d_hi - d_lo + 2 ticks):
        # long after it, the decayed sums hold the noise and a steady input disturbance's constant
        # increments, and the best fit wandered (measured: an air dead time of 1.03 s estimated at 1.98 s
        # 70 s after the last move, the prediction jumped 1.5 % and the coordinator's fuel blipped 0.6 %)
        stale = was_excited and excited and self._since_info > self.d_hi - self.d_lo + 2
        if not stale and best_consistent:  # (stale, or a fit that tells nothing: the estimate stands)
            self.best_delay = self.d_lo + resid.index(min(resid))  # (the first lowest, as np.argmin)
            if not excited:
                self.delay_estimate = None
            elif frac is not None:
                self.delay_estimate = self.d_lo + frac[0] + frac[2]
                self.best_delay = self.d_lo + frac[0] + (1 if frac[2] >= 0.5 else 0)
            else:
                self.delay_estimate = float(self.best_delay) if len(kept) == 1 else None
        used = [ranges[d - self.d_lo] for d in kept]
        self.g_lo = min(r[0] for r in used)
        self.g_hi = max(r[1] for r in used)

    def _end_share(self, rate: float, d: int, after: int = 0) -> float:
        """The fuel guard's share of an input-disturbance rate over d ticks, ``after`` ticks past the last
        reading (the d ticks the reading has not shown yet; the next period after them): a rich-side
        rate (< 0) goes on over all of them; a lean one (> 0) may have ended just after the last reading,
        which leaves only the servo lag's travel (``_end_travel``). Decision,
        measured (docs/control.md, "The end of a lean air upset"): credited over the dead time and the
        next period, a lean upset's end dropped the air by k' c (d + 1) T before the fuel could answer
        while the air law held its cancel c: 4.9 % of 1 kg/s at 0.1 V, afr_min's whole head-room under
        the target ratio (4.8 %), 16 % at 30 % load, where the paper's +0.1 V five-second pulse (Fig. 12)
        ran the mixture at AFR 13.3 with every controller that shares this guard."""
        if rate <= 0.0:
            return rate * d
        return rate * (self._end_travel[after + d] - self._end_travel[after])

    def _guard_rate(self, i: int) -> float:
        """The fuel guard's input-disturbance rate under hypothesis i: the fast rate, and on the tick a
        confirmed onset grows it, one more tick of that growth. Decision, measured: the first increments
        an upset shows are short of its rate (it began between two readings, and the servo's lag), so
        the rate taken at once left the air's guard bound 0.024 kg/s above the actual air one period
        ahead and the fuel ran a tick at AFR 13.87 after a -0.1 V air upset on a 1.76 s reading delay
        (hil/campaigns/programmes.yaml, step_down_up d0008, 204 s; 33 of its 100 draws failed so, all
        with an air delay above 1.45 s, 5 with this)."""
        return float(self._bias_fast[i] + self._bias_growth[i])

    def _onset_step(self, i: int, new: float, old: float, inc_sigma: float) -> float:
        """The part of an onset's move from rate ``old`` to ``new`` (hypothesis i) that is an upset's
        (onset_step): the new rate less what the steps since the last one already stood for (``_fed``),
        from 0 where it crossed 0; none unless the new rate is itself beyond GROWTH_ALONE (5) sigmas of a
        reading increment, and none where it reverses a rate the gate had taken beyond BIAS_STEP sigmas
        the other way (a spike's return). The law steps its command on it (the guard's bound alone on
        the gate's onsets), so a false one costs more. Decisions, measured: with the whole move, a noise
        spike the gate had taken as an onset (-7 g/s at rest on a 1.7 x noisy reading) returned as an
        onset the other way (+11 g/s, the reading's own increment +3.9 g/s) and the air law stepped
        0.055 V three ticks before a real upset (programmes step_down_up d0073: the air never settled);
        from 4 sigmas, a 4.8 sigma increment at rest (an estimate 15 % below the reading's noise) stepped
        it 0.027 V and the fuel followed the dip into a 1.25 % swing (robustness-noise-per-draw d0096)."""
        if abs(new) <= self.GROWTH_ALONE * inc_sigma or (
            old * new < 0.0 and abs(old) > self.BIAS_STEP * inc_sigma
        ):
            return 0.0
        fed, self._fed[i] = self._fed[i], new
        return new - fed if fed * new > 0.0 else new

    @property
    def onset_step(self) -> float:
        """Integrating channel: the change of the input disturbance's rate (reading units per tick) an
        upset's onset showed on this tick's reading under the best dead-time hypothesis, 0 on every other
        tick. With a noise estimate the onset gate's confirmed onsets and their growth (the moves the
        guard's rate takes at once, _guard_rate); on a noise-free reading every change of the unexplained
        rate at rest beyond BIAS_STEP sigmas of the configured noise. The air law's onset feed-forward
        (TwoChannelController._onset_kick)."""
        if self.kind != "integrating":
            return 0.0
        return self._onset_steps[self.best_delay - self.d_lo]

    def gain_estimate(self) -> float | None:
        """The plant's gain as the record shows it (the best hypothesis' fit once trusted, else the lag
        channel's static gain), or None while it shows nothing."""
        if self.excited:
            i = self.best_delay - self.d_lo
            lo, hi = self.g_ranges[i]
            return 0.5 * (lo + hi) if hi > lo else lo
        return self._g_static

    def min_command(self, need: float) -> float:
        """Lowest command whose flow one period ahead stays >= ``need`` for every kept hypothesis (a
        falling move taken at the highest gain)."""
        room = need - self.lower - self._bias_lo
        lines = self._lines()
        if any(c1 <= 0 for _c0, c1 in lines):
            return -math.inf
        return max(
            ((room / self.g_hi if room <= 0 else room / self.g_lo) - c0) / c1 + self._u_ss for c0, c1 in lines
        )

    MIN_LEVEL = 0.3  # model output (V-equivalent) below which a static-gain sample is too noisy

    def _static_gain(self, y: float, m: list[float]) -> float | None:
        """Lag channel with still commands: the reading is the steady flow of the present model output,
        so y / m is the static gain (an input offset such as Fig. 5's 0.1 V shows up as ~3 % of it,
        inside the margin). Smoothed; None while there is no sample. A scenario that starts settled (Figs
        5-8) thereby knows its gain within a few ticks; before, the prior range (1.5 x) clipped every
        coordination move of the fuel (measured: Fig. 7's ratio error 41 % against its 4 % floor)."""
        if self.kind != "lag":
            return None
        level = m[-1]  # still over the longest dead time + 2 ticks (the history keeps one tick more)
        still = m[-(self.d_hi + 2) :]
        if level >= self.MIN_LEVEL and max(still) - min(still) <= 0.01 * level + 1e-3:
            g = y / level
            if 0.5 * self.prior_lo <= g <= 2.0 * self.prior_hi:
                self._g_static = g if self._g_static is None else self._g_static + 0.3 * (g - self._g_static)
        return self._g_static

    def _next_delta(self, u: float) -> float:
        return float(self.C @ (self._ax + self.Bd * (u - self._u_ss))) - self._cx

    def _next_deltas(self, u: float) -> list[float]:
        """The model's move over the next period under u, and each other lag's of the bank (lag
        channel; for those the rest command is 0 V)."""
        return [self._next_delta(u)] + [c0 + c1 * u for c0, c1 in self._alt_lines]

    def _lines(self) -> list[tuple[float, float]]:
        """Each lag's move over the next period as c0 + c1 (u - u_ss): (c0, c1) per lag, the model's
        first (max_command / min_command solve on every one)."""
        return [(self._c0, self._c1), *self._alt_lines]

    def next_upper(self, u: float) -> float:
        up = max(self.g_hi * dl if dl > 0 else self.g_lo * dl for dl in self._next_deltas(u))
        return self.upper + up + self._bias_hi

    def next_nominal(self, u: float) -> float:
        """The point estimate (``nominal``) one period ahead under the command u."""
        return self.nominal + (self.gain_estimate() or self.gain) * self._next_delta(u)

    def next_lower(self, u: float, guard: bool = False) -> float:
        """The lower bound one period ahead under u; ``guard``: with the fuel guard's rate (an upset's
        onset taken at once, a lean one's end: ``_end_share``), never above the other."""
        move = min(self.g_lo * dl if dl > 0 else self.g_hi * dl for dl in self._next_deltas(u))
        if guard:
            return self.guard_lower + move + self._bias_guard
        return self.lower + move + self._bias_lo

    def max_command(self, limit: float) -> float:
        """Highest command whose flow one period ahead stays <= ``limit`` for every kept hypothesis (a
        rising move is taken at the highest gain; if the present move alone overshoots, the command that
        stops it soonest)."""
        # per lag of the bank: its move with u = u_ss (0 V for the lag channel) and its slope
        room = limit - self.upper - self._bias_hi
        return min(
            ((room / self.g_hi if room >= 0 else room / self.g_lo) - c0) / c1 + self._u_ss
            for c0, c1 in self._lines()
        )
