"""The two-channel controller behind every controller name (``build_controller``): two channel laws (NSMPC,
:mod:`.nsmpc`; PI, Smith-PI, ratio, :mod:`.baselines`) + coordinator + safety envelope behind the
RigController contract (api.py). Its own module since issue 10 (it was ``TwoChannelController``).

One tick of :class:`TwoChannelController` (all controllers share it; only the channel laws differ):

1. guard: every input finite (InputError otherwise), setpoints >= 0, AFR > 0, dt > 0
2. predict: each channel's predictor takes its measurement and the command applied over the last period
3. demands: the operator's setpoints (``ratio`` mode: air demand = fuel demand x AFR, the ratio station)
   through each channel's reference trajectory r_i
4. coordinate (coordinated mode only, see below): relative corrections corr_f, corr_a of the references
5. envelope: cross-limiting selects on the references with the *measured* flows
6. control, fuel first: each channel's law -> command, plus the feed-forward of the coordinator's
   correction (fuel: static inverse (ref - r)/gain; air: a one-period velocity pulse), so following
   does not wait for the loops' integral action; the air correction is computed after the fuel command
   (the air follows the fuel deviation expected over the next period). On the fuel the same static
   inverse follows the envelope's select while it moves with the measured air, but not the jump of
   ref - r a setpoint step causes (re-based, see ``_command``: it cut the fuel at Fig. 6's step)
7. limits: slew, range, rich-command guard; each that acts is named in ``limited``. Steps 5-7 run fuel
   first, except in a rising setpoint transient from rest (``envelope.air_leads``): there the air's
   command goes first and the fuel follows the air expected one period ahead under it (see ``step``)
8. the channels are told the applied commands (anti-windup, bumpless)

Coordinated mode (decision; the paper does not say how two operator setpoints and a ratio combine): the
coordinator runs when both setpoints are positive, their ratio is the target AFR within
``RATIO_TOLERANCE`` and the setpoints have not changed for ``coordinator.hold_after_change_s`` (the
paper's 0.068 kg/s = 5.23 L/min and 1.0 kg/s at 14.7). Each channel then tracks its own setpoint and
the coordinator corrects both references so each flow follows the other's upset.
With setpoints not in the ratio (a single-channel test, light-off) there is no ratio to hold: the channels
run independently, always inside the envelope. During a setpoint change each loop's tracking error
would look like an upset to the coordinator, which then fought the change (measured: a ratio-consistent
step 4 -> 5.23 L/min with the coordinator on at once dipped both flows and spent 1 s rich); there the
cross-limiting selects govern the ratio ("air leads on increase, fuel leads on decrease").
"""

from __future__ import annotations

import bisect
import math
from collections import deque
from typing import Literal, Protocol

import numpy as np

from .api import ControlOutput, Measurements, Setpoints, check_step_inputs, require_finite
from .config import ChannelConfig, ControlConfig, EnvelopeConfig
from .coupling import FuzzyPiCoordinator
from .limits import clamp, cross_limit, fuel_limit_lpm, lpm_to_kg_s
from .nsmpc import NsmpcChannel, ReferenceTrajectory
from .predictor import (
    ArPredictor,
    FlowBounds,
    ModelPredictor,
    NoPredictor,
    discrete_model,
)

MIN_FLOW = 1e-3  # L/min or kg/s: below this there is no ratio to coordinate (light-off, purge)
DELAY_DEADBAND = 0.2  # ticks: the predictor takes a new dead-time estimate only beyond this change
GAIN_DEADBAND = 0.03  # relative: ... and a new gain estimate
# the overshoot (share of a fed-forward demand step) the law may spend on the bounds' hottest pump by
# closing the gain margin before the reading shows the step: issue 14's Fig. 3 tolerance (<= 1 %)
FF_OVERSHOOT_BUDGET = 0.01
FF_LEAD_MAX = 0.25  # the lead pulse's cap, per unit of the step (_ff_lead)
RMIN_RELAX_PER_S = 0.02  # AFR units per second: 14.7 -> 14.0 in 35 s
RATIO_TOLERANCE = 0.10  # |sp_air / (sp_fuel_kg * AFR) - 1| below which the coordinated mode is on


def bounds_at_rest(env: EnvelopeConfig, afr_sp: float, fuel: FlowBounds, air: FlowBounds) -> bool:
    """Both flows running and both bounds tight (their width within the mixture's head-room between
    afr_min and the AFR setpoint ``afr_sp``): the record has shown the plant, so the air's bound one
    period ahead may lead the fuel (``envelope.air_leads``, TwoChannelController.step).
    Not at a start from cold or mid-transient, where the bounds still hold the prior ranges or a move's
    spread. Decision, measured: with the air leading a start from 0 on robustness combined_rich (every
    plant parameter at its range's edge, 2 x noise) the fuel's bound was exceeded at tick 12 and smith_pi
    ran one tick at AFR 13.94; the air's bound *now*, rising, had hidden that."""
    room = 1.0 - env.afr_min / max(afr_sp, env.afr_min)
    return all(b.nominal >= MIN_FLOW and b.upper - b.lower <= room * b.nominal for b in (fuel, air))


class ReadingNoise:
    """A reading's noise sigma from its model residual's second differences (r(k) - 2 r(k-1) + r(k-2):
    an offset and a ramp, i.e. an input disturbance on the integrating channel, drop out; white noise
    gives 6 sigma^2): an EWMA of their squares over ~30 ticks (FILTER), divided by its weight so far
    (unbiased from the first ticks), each square winsorised at 3 sigma of a robust scale, the median of
    the magnitudes over the last WINDOW ticks (1.4826 / sqrt(6) x it for white noise). Decision, measured
    (docs/control.md "The onset gate's noise"): the EWMA from 0 was (1 - 0.97^n) of the variance for ~60
    ticks and the guard's onset gate took 2-3 sigma increments as upsets at start-up (7 % fuel cuts at a
    steady 30 % load); divided by its weight with the clip at its own 3 sigma it took a start-up's model
    errors at full weight (5-10 x the noise for 20 s); the median alone is unbiased and robust but twice
    as noisy (the campaign's programmes 293 -> 269 of 300 passed)."""

    FILTER = 0.97  # EWMA factor of the estimate (about 30 ticks)
    WINDOW = 61  # ticks of second differences whose median scales the winsorisation
    MEDIAN_MIN = 10  # ... once it has this many (before: the model's noise as a floor)

    def __init__(self, model_sigma: float) -> None:
        self.model_sigma = model_sigma  # the model's configured noise: the scale's floor at first
        self._resid: deque[float] = deque(maxlen=3)
        self._mags: deque[float] = deque(maxlen=self.WINDOW)  # |second difference|, oldest first
        self._ranked: list[float] = []  # the same, in order (the median)
        self._sum = 0.0  # the EWMA of the winsorised squares / 6
        self._weight = 0.0  # ... and its weight so far

    @property
    def sigma(self) -> float:
        return math.sqrt(self._sum / self._weight) if self._weight > 0 else 0.0

    def update(self, resid: float) -> None:
        hist = self._resid
        hist.append(resid)
        if len(hist) < 3:
            return
        d2 = hist[2] - 2.0 * hist[1] + hist[0]
        mags, ranked = self._mags, self._ranked
        if len(mags) == mags.maxlen:
            del ranked[bisect.bisect_left(ranked, mags[0])]
        mags.append(abs(d2))
        bisect.insort(ranked, abs(d2))
        # winsorised at 3 sigma of the robust scale: the one-tick kink an input disturbance makes at its
        # onset is not noise (measured: Fig. 7's onset alone widened the dead band to 0.7 % for 30 s and
        # the fuel stopped following the air early), nor a start-up's model error
        n = len(ranked)
        scale = 0.5 * (ranked[(n - 1) // 2] + ranked[n // 2]) / 0.6745  # the median
        if len(mags) < self.MEDIAN_MIN:
            scale = max(scale, math.sqrt(6.0) * self.model_sigma)
        clip = 3.0 * scale
        d2 = max(-clip, min(clip, d2))
        a = self.FILTER
        self._sum = a * self._sum + (1.0 - a) * d2 * d2 / 6.0
        self._weight = a * self._weight + (1.0 - a)


class ChannelLaw(Protocol):
    """What TwoChannelController needs from a channel (NsmpcChannel, baselines.PiChannel)."""

    traj: ReferenceTrajectory
    predictor: ArPredictor | ModelPredictor | NoPredictor

    def reset(self, y: float, u: float, sp: float) -> None: ...
    def predict(self, y: float, u_prev: float) -> float: ...
    def reference(self, sp: float, dt: float) -> float: ...
    def control(
        self, ref: float, dt: float, lo: float, hi: float, adapt: bool = True, ref_rate: float = 0.0
    ) -> float: ...
    def track(self, u: float) -> None: ...
    def components(self) -> dict[str, float]: ...


class TwoChannelController:
    """Both channels, the coordinator and the envelope: a RigController (api.py)."""

    def __init__(
        self,
        name: str,
        cfg: ControlConfig,
        fuel: ChannelLaw,
        air: ChannelLaw,
        coordinated: bool = True,
        mode: Literal["independent", "ratio"] = "independent",
        feedforward: bool = True,
    ) -> None:
        self.name = name
        self.cfg = cfg
        self.fuel = fuel
        self.air = air
        self.coordinator = FuzzyPiCoordinator(cfg.coordinator) if coordinated else None
        self.mode = mode
        self.feedforward = feedforward
        self.u_prev = {"fuel": 0.0, "air": 0.0}
        self.last_out = {"fuel": 0.0, "air": 0.0}
        self.corr = (0.0, 0.0)
        self.ff = {"fuel": 0.0, "air": 0.0}  # feed-forward share of the last command, V
        self._env_acted = False
        self._dev_prev: tuple[float, float] | None = None
        self._air_lift = 0.0
        self._shift_prev = {"fuel": 0.0, "air": 0.0}
        self._base_prev: dict[str, float | None] = {"fuel": None, "air": None}  # last tick's base_ref
        self._last_ref: dict[str, float | None] = {"fuel": None, "air": None}  # last tick's reference
        self._u_before = {"fuel": 0.0, "air": 0.0}  # the command's level before this tick (no lead pulse)
        self._rec = 0.0  # the air law's recovery offset above its reference, kg/s (_recovery)
        self._sp_last: tuple[float, float, float] | None = None
        self._sp_age_s = 0.0
        self._engaged = False  # the coordinator has engaged since the last setpoint change
        self._gain_est = {"fuel": cfg.fuel.model.gain, "air": cfg.air.model.gain}  # the record's estimate
        self._shift_gain = {"fuel": 1.0, "air": 1.0}  # the record's gain / the model's, for the shift model
        # each reading's noise estimate from its model residual (_track_noise)
        self._noise = {ch: ReadingNoise(getattr(cfg, ch).model.noise_sigma) for ch in ("fuel", "air")}
        self._shift_model = {
            ch: discrete_model(getattr(cfg, ch).model, cfg.period_s) for ch in ("fuel", "air")
        }
        self._reset_shift_models()
        # the rich-command guard and the air floor keep their own bounds on the actual flows, independent
        # of the law's predictor (a controller without one must not weaken them) and valid over the
        # envelope's plant ranges (a rig is never its model: predictor.FlowBounds)
        env = cfg.envelope
        self._fuel_bounds = FlowBounds(
            cfg.fuel.model, cfg.period_s, env.fuel_gain_factors, env.fuel_delay_margin_s
        )
        self._air_bounds = FlowBounds(
            cfg.air.model, cfg.period_s, env.air_gain_factors, env.air_delay_margin_s
        )
        self._reset_ff()
        self._fuel_hi = 0.0  # upper bound of the actual fuel flow now, L/min
        self._air_lo = 0.0  # lower bound of the actual air flow now, kg/s
        self.initialised = False
        self.coord_on = False
        self._r_min = cfg.envelope.afr_min
        self._air_leads = False  # this tick's command order (step, 5-7)
        self._lead_ok = False  # the bounds were tight at the last setpoint change (bounds_at_rest)

    # ------------------------------------------------------------------------------------- lifecycle
    def initialise(self, sp: Setpoints, meas: Measurements, fuel_cmd_v: float, air_cmd_v: float) -> None:
        check_step_inputs(sp, meas, 1.0)
        require_finite(fuel_cmd_v=fuel_cmd_v, air_cmd_v=air_cmd_v)
        fd, ad = self._demands(sp)
        self.fuel.reset(meas.fuel_lpm, fuel_cmd_v, fd)
        self.air.reset(meas.air_kg_s, air_cmd_v, ad)
        if self.coordinator is not None:
            self.coordinator.reset()
        self.u_prev = {"fuel": float(fuel_cmd_v), "air": float(air_cmd_v)}
        self.last_out = dict(self.u_prev)
        self.corr = (0.0, 0.0)
        self.ff = {"fuel": 0.0, "air": 0.0}
        self._env_acted = False
        self._dev_prev = None
        self._air_lift = 0.0  # the air select's lift as the air realises it (step, follow_net_of_select)
        self._shift_prev = {"fuel": 0.0, "air": 0.0}
        self._base_prev = {"fuel": None, "air": None}
        self._last_ref = {"fuel": meas.fuel_lpm, "air": meas.air_kg_s}  # the flows the commands hold
        self._rec = 0.0
        self._sp_last = (sp.fuel_lpm, sp.air_kg_s, sp.afr)
        self._sp_age_s = 0.0
        self._engaged = False
        self._lead_ok = False  # a start's own setpoints are no change from rest
        self._reset_shift_models()
        self._reset_ff()
        self._fuel_bounds.reset(meas.fuel_lpm, fuel_cmd_v)
        self._air_bounds.reset(meas.air_kg_s, air_cmd_v)
        self._fuel_hi = self._fuel_bounds.upper
        self._air_lo = self._air_bounds.guard_lower
        self.initialised = True

    def track(self, fuel_cmd_v: float, air_cmd_v: float) -> None:
        require_finite(fuel_cmd_v=fuel_cmd_v, air_cmd_v=air_cmd_v)
        for ch, u in (("fuel", fuel_cmd_v), ("air", air_cmd_v)):
            if u != self.last_out[ch]:
                getattr(self, ch).track(u - self.ff[ch])
                self.u_prev[ch] = float(u)
                self.last_out[ch] = float(u)

    def _reset_shift_models(self) -> None:
        self._shift_x = {ch: np.zeros(len(m[1])) for ch, m in self._shift_model.items()}
        self._realised = {"fuel": 0.0, "air": 0.0}  # flow moved by the coordination feed-forward so far

    def _track_noise(self) -> None:
        """Each reading's noise sigma from its model predictor's residual (ReadingNoise); a channel
        without a model predictor keeps 0."""
        for ch in ("fuel", "air"):
            pred = getattr(self, ch).predictor
            if isinstance(pred, ModelPredictor):
                self._noise[ch].update(pred.residual)

    @property
    def _air_noise(self) -> float:
        """The air reading's estimated noise sigma, kg/s (ReadingNoise; 0 before any estimate)."""
        return self._noise["air"].sigma

    @property
    def _fuel_noise(self) -> float:
        """... and the fuel reading's, L/min."""
        return self._noise["fuel"].sigma

    def _adapt_delays(self) -> None:
        """The law's predictor takes the dead time the record shows: when the bounds' hypothesis bank has
        rejected every candidate but one (FlowBounds: a fit of the reading's increments on the model's,
        per candidate dead time), that one. Decision, measured: an air reading 2 s late against the
        model's 1 s overshot the air 10-30 % and a 4 s fuel dead time against 3 s overshot the fuel
        whatever the filter; the record tells the dead time within a few moves."""
        for ch, bounds in (("fuel", self._fuel_bounds), ("air", self._air_bounds)):
            pred = getattr(self, ch).predictor
            # with a dead band: an estimate that moves with the noise must not move the prediction (the
            # model's history re-read at another delay each tick is noise passed into the command)
            d_est = bounds.delay_estimate
            if (
                isinstance(pred, ModelPredictor)
                and d_est is not None
                and abs(d_est - (pred.d + pred.d_frac)) > DELAY_DEADBAND
            ):
                pred.set_delay(d_est)
            # the gain likewise (the fuel pump's K is an assumption: 1.553 L/min/V loaded, 2.0 unloaded;
            # the air valve's k' varies 0.7-1.3 x over the rigs of the range); the feed-forward's inverse
            # (the lag's static one, the integrating channel's velocity one) uses the same estimate.
            # The integrating channel's estimate exists once its fit is trusted (``excited``). Decision,
            # measured (docs/control.md "The air law's predictor takes the valve's gain"): with the
            # model's gain the air law's observer read a 1.2-1.3 x valve's stronger response to its own
            # counter-command as a moving disturbance, undershot after a +0.1 V upset and swung 1.0-1.6
            # % 10-30 s later (7 of the 100 low-load programme draws, 0 with the estimate)
            g = bounds.gain_estimate()
            if g is not None and abs(g / self._gain_est[ch] - 1.0) > GAIN_DEADBAND:
                self._gain_est[ch] = g
                if isinstance(pred, ModelPredictor):
                    pred.set_gain(g)
            # the coordination shift model's gain too (both channels): with the nominal gain on a 1.34 x
            # pump it under-counted what the coordination had moved, so the fuel's "own" upset looked
            # positive, the air followed it up, the fuel followed the air: both ran 15 % over their
            # setpoints at start-up (measured, robustness campaign draw 35)
            if g is not None and bounds.excited:
                model_gain = getattr(self.cfg, ch).model.gain
                self._shift_gain[ch] = min(max(g / model_gain, 0.5), 2.0)
                law = getattr(self, ch)
                # only ever de-tuned (a weaker plant keeps the tuned scale: normalised the other way, a
                # 0.7 x pump's fuel oscillated 1.2 %, measured with hil/scenarios/robustness/fuel_gain_low)
                ratio = max(1.0, self._shift_gain[ch])
                if hasattr(law, "gain_ratio") and abs(ratio / law.gain_ratio - 1.0) > GAIN_DEADBAND:
                    law.gain_ratio = ratio

    # ------------------------------------------------------------------------------------------ step

    def _demands(self, sp: Setpoints) -> tuple[float, float]:
        if self.mode == "ratio":
            return sp.fuel_lpm, lpm_to_kg_s(sp.fuel_lpm, self.cfg.envelope.fuel_density_kg_per_l) * sp.afr
        return sp.fuel_lpm, sp.air_kg_s

    def _coordinated(self, sp: Setpoints, fd: float, ad: float, dt: float) -> bool:
        key = (sp.fuel_lpm, sp.air_kg_s, sp.afr)
        if key != self._sp_last:
            self._sp_last = key
            self._sp_age_s = 0.0
            self._engaged = False
            self._lead_ok = bounds_at_rest(self.cfg.envelope, sp.afr, self._fuel_bounds, self._air_bounds)
        else:
            self._sp_age_s += dt
        if self._transient:
            return False  # a setpoint transient is the envelope's business
        if self.coordinator is None or fd < MIN_FLOW or ad < MIN_FLOW:
            return False
        rf, ra = self.fuel.traj.r, self.air.traj.r
        if rf is None or ra is None or rf < MIN_FLOW or ra < MIN_FLOW:
            return False
        ratio = ad / (lpm_to_kg_s(fd, self.cfg.envelope.fuel_density_kg_per_l) * sp.afr)
        if abs(ratio - 1.0) > RATIO_TOLERANCE:
            return False
        if not self._engaged:
            # Engage only once the transient is over: both flows (predicted) inside engage_band of their
            # references and no envelope select acting. Decision, measured: engaged by the clock alone
            # (20 s after a change) while a slow plant still had the fuel held by the envelope, the
            # coordinator read that deficit as an upset, pulled the air down to follow it, the envelope
            # lowered the fuel further: a limit cycle of +-0.5 L/min that never settled. Once engaged it
            # stays on until the next setpoint change (an upset is exactly what it is for).
            band = self.cfg.coordinator.engage_band
            f_dev = abs(self.fuel.y_hat / rf - 1.0) if hasattr(self.fuel, "y_hat") else 0.0
            a_dev = abs(self.air.y_hat / ra - 1.0) if hasattr(self.air, "y_hat") else 0.0
            self._engaged = f_dev <= band and a_dev <= band and not self._env_acted
        return self._engaged

    @property
    def _transient(self) -> bool:
        """A setpoint transient: within ``coordinator.hold_after_change_s`` of the last setpoint change or
        the start (the coordinator off, the selects at the target ratio, the air leading a rise)."""
        return self._sp_age_s < self.cfg.coordinator.hold_after_change_s

    def _transient_afr_min(self, sp: Setpoints, fd: float, ad: float) -> float:
        """R_min of this tick's selects and command guard: ``envelope.afr_min``, except during a setpoint
        transient (the ``coordinator.hold_after_change_s`` = 20 s after a setpoint change or the start,
        whether or not a coordinator is configured): there the leaner of afr_min and min(AFR target,
        the setpoint pair's own AFR). Steady state (upsets, Figs 7/8, the uncoordinated references)
        keeps afr_min, so the baselines' and the coordinator's steady-state figures do not move.

        Decision (measured, docs/control.md): the afr_min head-room (14.0 = 5 % rich of 14.7) is for the
        coordinator's corrections and the upsets it rejects in steady state. In a transient it let the
        fuel reach its setpoint while the air (4 s trajectory) still lagged: Fig. 6's 65 -> 100 % step
        ran 2.5 % rich of 14.7 (AFR 14.33) for several seconds. With the target ratio governing the
        transient the fuel waits for the measured air at the setpoint ratio (rich peak 0). The setpoint
        pair's own AFR bounds it so a lean AFR target with a richer (still >= afr_min) pair cannot hold
        the fuel below its setpoint for ever; only ever leaner than afr_min."""
        env = self.cfg.envelope
        if (
            not env.transient_at_target
            or self.coord_on
            or not self._transient
            or fd < MIN_FLOW
            or ad < MIN_FLOW
        ):
            return env.afr_min
        pair = ad / lpm_to_kg_s(fd, env.fuel_density_kg_per_l)
        return max(env.afr_min, min(sp.afr, pair))

    def _recovery(
        self, sp: Setpoints, a_hat: float, a_ref: float, dt: float, manual: dict[str, float]
    ) -> tuple[float, float]:
        """The air law's offset above its reference and the offset's rate (``disturbance_recovery``).

        In steady state (no setpoint transient, no manual) an upset that carried the predicted air above
        its reference (the lean side) restarts the law's reference from the prediction (less the reading's
        3-sigma noise), and the offset returns to 0 along the channel's own reference trajectory (ref_tau_s)
        with its velocity feed-forward: the return is driven by the model, not left to the sliding surface's
        1/c (10 s). Only above the reference: below it the air is short of what the fuel needs and the
        full law and the selects bring it back. Returns (0, 0) when off."""
        ccfg = self.cfg.air
        tau = ccfg.ref_tau_s
        if (
            not ccfg.disturbance_recovery
            or tau <= 0
            or ccfg.model.kind != "integrating"
            or not isinstance(self.air, NsmpcChannel)
            or not isinstance(self.air.predictor, ModelPredictor)
            or self._transient
            or manual
        ):
            self._rec = 0.0
            return 0.0, 0.0
        prev = self._rec
        rec = prev * math.exp(-dt / tau)
        rate = (rec - prev) / dt
        dev = a_hat - a_ref - 3.0 * self._air_noise
        if dev > rec and not self._env_acted:
            # re-based: the trajectory restarts from the prediction; not while a select acts (there the
            # flows are the envelope's business, and the excursion is often the loops' own overshoot
            # returning from a rich-side upset, which re-based was no longer braked: measured, the
            # robustness air_gain_high upset overshot the air 6.0 % against 4.6 %)
            rec = dev
        self._rec = rec
        return rec, rate

    # the share of an onset's rate the air law's bias takes at once (_onset_kick); its integral the rest
    ONSET_SHARE = 0.5

    def _onset_kick(self, ch: str, obj: ChannelLaw, dt: float) -> None:
        """The integrating channel's onset feed-forward (``onset_feedforward``): on the ticks the air's
        bounds take an upset's onset (FlowBounds.onset_step: the change of the unexplained rate, reading
        units per tick), the law's bias steps by that input disturbance's inverse at the valve's gain the
        record shows (-step / (k' T), V), and the law's integral holds it from then on.

        Decision, measured (docs/control.md "The air upset's onset"): the law found Fig. 7's +0.1 V upset
        over four ticks through its integral (-0.02, -0.06, -0.10, -0.12 V) while the air rose to 7.2 %
        and came back into its 2 % band 9 s after the onset (8 s once the fuel guard took a lean upset's
        end); stepped at the onset by the whole move the air is back in 7 s without that guard's reserve
        but 11 s with it (the law's integral on top over-cancels: -0.233 V against the upset's 0.1 V), by
        half of it (ONSET_SHARE) in 7 s, the peak 5.9 % against 7.2 % (docs/control.md "A fit the noise
        cannot explain"). A level
        from the predictor's trend or the residual's last increment instead (a disturbance observer
        added to the command every tick) met 7 s as well but fed the trend's noise and the model's own
        error into the valve on every tick: the programmes campaign lost 13 to 57 of its 300 draws (fuel
        limit cycles after the rich pair, noise transfer). Lean side only (the step lowers the command),
        as the recovery (_recovery): below its reference the air is short of what the fuel needs, and the
        envelope's selects and guard bring it back; stepped there too, the rich pair's air came back
        with the select's lift above its reference and the fuel followed it into a limit cycle (programmes
        ramp_step_down, 6-9 more draws failed). At half, the programmes campaign fails the same 8 of 300
        draws as without it, the four robustness campaigns none of 200 each. Not in a setpoint transient
        (the reading's moves are the loop's own)."""
        if (
            ch != "air"
            or not self.cfg.air.onset_feedforward
            or not isinstance(obj, NsmpcChannel)
            or self._transient
        ):
            return
        kick = -self.ONSET_SHARE * self._air_bounds.onset_step / (dt * self._gain_est[ch])
        if kick < 0.0:
            obj.law.shift(kick)

    def _ref_prev(self, ch: str, ref: float) -> float:
        prev = self._last_ref[ch]
        return ref if prev is None else prev

    def _reset_ff(self) -> None:
        """The demand feed-forward's state, empty (construction and every bumpless initialise)."""
        # the demand step's feed-forward (lag channel, ``ChannelConfig.setpoint_ff``): z = the state the
        # channel model still has to travel to the steady state of the fed-forward moves (x_ss - x), so
        # C z is the flow of those moves the prediction does not show yet
        self._ff_z: dict[str, np.ndarray | None] = {"fuel": None, "air": None}
        self._ff_inflight = {"fuel": 0.0, "air": 0.0}
        self._ff_step = {"fuel": 0.0, "air": 0.0}  # this tick's fed-forward step, V (as applied)
        self._ff_planned = {"fuel": 0.0, "air": 0.0}
        # the gain margin of the fed-forward moves held out of the law's reference until the reading can
        # show them (_ff_law_ref): {"held": flow, "age": ticks, "release": ticks, "y0", "ymd0"} or None
        self._ff_hold: dict[str, dict[str, float] | None] = {"fuel": None, "air": None}
        self._ff_moved = {"fuel": 0.0, "air": 0.0}  # set by _ff_release every tick before it is read
        self._ff_pulse = {"fuel": 0.0, "air": 0.0}  # the lead pulse in the last period's command, V

    def _ff_law_ref(
        self,
        ch: str,
        obj: ChannelLaw,
        ref: float,
        step: float,
        release: float,
        dt: float,
        y: float,
        follow: float = 0.0,
    ) -> tuple[float, float]:
        """The law's reference with the demand feed-forward still in flight taken out (ref - C z), and its
        rate (how fast the prediction moves with the moves fed forward), so the law answers only what the
        feed-forward leaves: the gain margin and the plant's error."""
        pred = obj.predictor
        assert isinstance(pred, ModelPredictor)
        z = self._ff_z[ch]
        if z is None:
            z = np.zeros(len(pred.Bd))
        # one period of the channel model since the last tick; the last command's lead pulse (above the
        # level the moves hold) took its Bd share of the way: w = G u - x, w' = Ad w - Bd pulse
        z = pred.Ad @ z - pred.Bd * self._ff_pulse[ch]
        before = float(pred.C @ z)
        if step + release + follow != 0.0:
            # follow: the envelope feed-forward's move this tick while the fuel follows the leading air
            # (step: air_leads), in flight like the demand's (the law does not answer it a second time)
            # but no part of the demand step's hold (_ff_held) or of what the limits take back (_ff_settle)
            z = z + self._ff_gain(pred) * (step + release + follow)
        self._ff_z[ch] = z
        self._ff_step[ch] = self._ff_planned[ch] = step + release
        inflight = float(pred.C @ z)
        rate = (self._ff_inflight[ch] - before) / dt
        self._ff_inflight[ch] = inflight
        return ref - inflight - self._ff_held(ch, pred, ref, step, y), rate

    def _ff_release(self, ch: str, pred: ModelPredictor, y: float) -> float:
        """The gain margin of the fed-forward moves (the part of the demand's move the feed-forward at the
        bounds' highest gain leaves to the law), held out of the law's reference until the reading can
        show the moves (the dead time + 1 tick): closing it before is trusting the model's gain, which on
        a pump hotter than the model overshoots. At the release the reading's rise against the model's
        tells the gain; a hotter one than the model's goes to the predictor (and the feed-forward's static
        inverse) at once, before the bounds' fit has the 5 informative ticks it needs, so the law closes
        the rest of the margin on the plant's gain. A reading that rose less than the model's (a colder
        pump or a later reading: the two are not told apart in one move) changes nothing."""
        hold = self._ff_hold[ch]
        self._ff_moved[ch] = 0.0  # how far a new gain moved this tick's prediction (the law got the old)
        if hold is not None:
            hold["age"] += 1
            u = self.u_prev[ch] - self._ff_pulse[ch]  # the command's level over the last period
            if hold["age"] == 1:
                hold["u1"] = u  # the command the step left (the law's part of the margin included)
            hold["u_dev"] = max(hold.get("u_dev", 0.0), abs(u - hold["u1"]))
            if hold["age"] >= hold["release"]:
                self._ff_hold[ch] = None
                dym = pred._ym_delayed() - hold["ymd0"]
                dy = y - hold["y0"]
                noise = max(self._fuel_noise, pred.model.noise_sigma)
                # one move, the commands still since (else the law has answered a reading that showed the
                # step earlier than the model's dead time, and the ratio mixes two commands)
                still = hold["u_dev"] <= 0.05 * abs(hold["du"]) + 1e-6
                if still and abs(dym) > max(10.0 * noise, 0.5 * abs(hold["dr"])) and dy * dym > 0:
                    bounds = self._fuel_bounds if ch == "fuel" else self._air_bounds
                    g_old = pred.gain
                    # not capped at the bounds' g_hi: a hotter gain only lowers the fuel the law asks
                    g = min(g_old * dy / dym, 2.0 * bounds.prior_hi)
                    if g < g_old * (1.0 - GAIN_DEADBAND):
                        # the reading rose less than the model: a colder pump, a later reading or a slower
                        # pump (a1), not told apart in one move; the law closes the margin on the record
                        return 0.0
                    if g > g_old * (1.0 + GAIN_DEADBAND):
                        before = float(pred.C @ pred.x) + pred._resid_f
                        pred.set_gain(g)
                        # the new gain explains the reading's rise: the robustness filter's lag behind the
                        # raw residual was that gain error (kept, the prediction would sit below the reading
                        # by it and the law would close the margin a second time)
                        pred._resid_f = pred._resid
                        self._ff_moved[ch] = float(pred.C @ pred.x) + pred._resid_f - before
                        self._gain_est[ch] = g
                    # the held margin is fed forward now, at the gain the reading has shown, less what
                    # the moves already made deliver beyond the old gain's word
                    rest = float(hold["held"]) - (pred.gain - g_old) * float(hold["du"])
                    return rest / pred.gain if rest * float(hold["held"]) > 0 else 0.0
        return 0.0

    def _ff_held(self, ch: str, pred: ModelPredictor, ref: float, step: float, y: float) -> float:
        """A demand step fed forward this tick starts (or extends) the hold of its gain margin
        (_ff_release); returns what the law's reference leaves out."""
        hold = self._ff_hold[ch]
        if step != 0.0:
            dr = ref - self._ref_prev(ch, ref)
            # the margin less what the law may close at once: x more of the model's flow is x g_hi / g on
            # the hottest pump, so FF_OVERSHOOT_BUDGET dr g / g_hi of it overshoots by the budget at most
            margin = dr - pred.gain * step
            allow = FF_OVERSHOOT_BUDGET * pred.gain * step
            held = margin - allow if abs(margin) > abs(allow) else 0.0
            release = math.ceil(pred.d + pred.d_frac - 1e-9) + 1
            if hold is None:
                ymd0 = pred._ym_delayed()
                hold = {"held": held, "age": 0, "release": release, "y0": y, "ymd0": ymd0}
                hold.update(dr=dr, du=step)
            else:
                hold.update(
                    held=hold["held"] + held, age=0, release=release, dr=hold["dr"] + dr, du=hold["du"] + step
                )
            self._ff_hold[ch] = hold
        return self._ff_moved[ch] + (0.0 if hold is None else hold["held"])

    @staticmethod
    def _ff_lead(pred: ModelPredictor) -> float:
        """The lead pulse per volt of a step: one period of (1 + lead) u brings the delay-free channel
        model from rest to the steady state of u (C G = (1 + lead) C Bd; exact for a first-order lag, the
        fuel pump's 0.36 s pole with the 9 ms one beside it). Capped at FF_LEAD_MAX: on a pump faster than
        the model the pulse overshoots the moves' level by up to the lead for one period."""
        y1 = float(pred.C @ pred.Bd)
        y_ss = float(pred.C @ TwoChannelController._ff_gain(pred))
        if y1 <= 0.0 or y_ss <= y1:
            return 0.0
        return min(y_ss / y1 - 1.0, FF_LEAD_MAX)

    @staticmethod
    def _ff_gain(pred: ModelPredictor) -> np.ndarray:
        """(I - Ad)^-1 Bd: the steady state one volt of the channel model settles to."""
        n = len(pred.Bd)
        return np.asarray(np.linalg.solve(np.eye(n) - pred.Ad, pred.Bd), dtype=float)

    def _ff_settle(self, ch: str, obj: ChannelLaw, du: float) -> None:
        """Limits (slew, range, the rich-command guard) may have taken part of the fed-forward step back:
        the in-flight state counts only the part of it the command really made."""
        planned = self._ff_planned[ch]
        z = self._ff_z[ch]
        if planned == 0.0 or z is None:
            return
        applied = min(planned, max(du, 0.0)) if planned > 0 else max(planned, min(du, 0.0))
        if applied != self._ff_step[ch]:
            pred = obj.predictor
            assert isinstance(pred, ModelPredictor)
            hold = self._ff_hold[ch]
            if hold is not None:  # the part of the step taken back is the law's again
                hold["held"] += pred.gain * (self._ff_step[ch] - applied)
                hold["du"] -= self._ff_step[ch] - applied
            self._ff_z[ch] = z + self._ff_gain(pred) * (applied - self._ff_step[ch])
            self._ff_step[ch] = applied
            self._ff_inflight[ch] = float(pred.C @ self._ff_z[ch])

    def _command(
        self,
        ch: str,
        obj: ChannelLaw,
        ref: float,
        base_ref: float,
        rate_ref: float,
        y_hat: float,
        meas: Measurements,
        dt: float,
        manual: dict[str, float],
        limited: list[str],
        coord_shift: float = 0.0,
        cap_air: float | None = None,
    ) -> float:
        """One channel's command: law (+ feed-forward) inside slew, range and the rich-command guard.
        ``cap_air``: the air flow the fuel's guard takes (default: the air's lower bound now)."""
        ccfg: ChannelConfig = getattr(self.cfg, ch)
        env = self.cfg.envelope
        u_prev = self.u_prev[ch]
        u_level_prev = u_prev - self._ff_pulse[ch]  # the law's level: the last lead pulse taken back
        self._u_before[ch] = u_level_prev
        lo = max(ccfg.u_min_v, u_prev - ccfg.rate_v_per_s * dt)
        hi = min(ccfg.u_max_v, u_prev + ccfg.rate_v_per_s * dt)
        cap_hi = hi
        air_floor = -math.inf
        if ch == "fuel" and env.rich_cmd_guard:
            # the highest command whose fuel flow one period ahead stays within what the air (its lower
            # bound now) burns at R_min, for every plant of the envelope's ranges
            # (at afr_min, not at the transient's target ratio: the selects keep the nominal plant at the
            # target; the guard is the hard limit, and the head-room between the two absorbs the bounds'
            # transient conservatism, which at the target ratio cut the fuel every few ticks of a load
            # step and limit-cycled the fuel loop, measured)
            a_cap = self._air_lo if cap_air is None else cap_air
            cap = self._fuel_bounds.max_command(fuel_limit_lpm(env, a_cap))
            cap_hi = max(ccfg.u_min_v, min(hi, cap))
            # a cut the rich-command guard asks for is never slowed by the slew limit (fuel leads on a
            # decrease): the lower slew bound yields to the cap
            lo = min(lo, cap_hi)
        if ch == "air" and env.rich_cmd_guard and "fuel" not in manual and not self._air_leads:
            # (not while the air leads: the fuel's guard after the air command then holds the mixture
            # alone; a floor from last tick's fuel command and the fuel's upper bound drove the air up 31 %
            # when a slow pump's reading widened that bound mid-step, robustness fuel_a1_high, measured)
            # the air's side of the same guard: the air may not fall faster than the fuel (its upper bound
            # one period ahead, after this tick's fuel command) allows at afr_min ("fuel leads on a
            # decrease", on the commands). Decision, measured: without it the air law's rejection of
            # Fig. 7's upset drove the air's lower bound below the setpoint and the fuel guard then had
            # to cut the fuel the coordinator had just raised (ratio error 21 % lean against the 4 %
            # floor); with it the air comes down only as fast as the fuel can follow
            f_next = self._fuel_bounds.next_upper(self.u_prev["fuel"])
            need = lpm_to_kg_s(max(f_next, 0.0), env.fuel_density_kg_per_l) * env.afr_min
            air_floor = self._air_bounds.min_command(need)
            if air_floor > lo:
                lo = min(air_floor, hi)
        sp_ff = (
            self.feedforward
            and ccfg.setpoint_ff
            and ccfg.model.kind == "lag"
            and isinstance(obj, NsmpcChannel)
            and isinstance(obj.predictor, ModelPredictor)
        )
        self._ff_step[ch] = self._ff_planned[ch] = 0.0
        if ch in manual:
            u = float(manual[ch])
            self.ff[ch] = 0.0
            self._ff_z[ch] = None
            self._ff_inflight[ch] = 0.0
            self._ff_hold[ch] = None
            self._ff_pulse[ch] = 0.0
            obj.control(ref, dt, lo, cap_hi, adapt=False, ref_rate=rate_ref)
            limited.append(f"{ch}.manual")
        else:
            ff = 0.0
            law_ref = ref
            law_rate = rate_ref
            pulse = 0.0
            if self.feedforward and ccfg.model.kind == "lag":
                ff = (ref - base_ref) / self._gain_est[ch]  # static inverse of the coordinator/envelope shift
                step = 0.0
                release = 0.0
                if sp_ff:
                    assert isinstance(obj.predictor, ModelPredictor)
                    release = self._ff_release(ch, obj.predictor, meas.fuel_lpm)
                moved = self._base_prev[ch] is None or base_ref != self._base_prev[ch]  # None: the start
                if sp_ff and moved and (ref == base_ref or self._air_leads):
                    # the demand moved and is this tick's reference (no select or correction holds it): feed
                    # the move forward as its static inverse at the highest gain the bounds admit (never an
                    # overshoot from the feed-forward on any plant of the envelope's range; the law takes
                    # the rest). While a select holds the reference its own feed-forward above governs, as
                    # before (measured: fed forward under the select too, the robustness ramps moved by
                    # 0.02 V and nothing else), except while the fuel follows the leading air: there the
                    # select's first move is the step's (Fig. 6's first tick: 3.7 % lean without it)
                    bounds = self._fuel_bounds if ch == "fuel" else self._air_bounds
                    g_ff = max(self._gain_est[ch], bounds.g_hi)
                    step = (ref - self._ref_prev(ch, ref)) / g_ff
                rebased = self._base_prev[ch] is not None and base_ref != self._base_prev[ch]
                if rebased:
                    # The operator's demand moved (a setpoint step): the envelope's shift ref - base_ref
                    # jumps by -delta(base_ref) with no change of the limit itself. Fed forward, that jump
                    # cut the fuel by 1.07 V at Fig. 6's ratio-consistent step (fuel 3.4 -> 1.94 L/min,
                    # 93 % lean) while the limit had *risen*. Re-base the law's bias so this tick's ff
                    # level change is not applied: the envelope's feed-forward follows moves of the limit
                    # (the measured air), never moves of the demand, which the law itself tracks.
                    # Only increments of ff reach the command (track(u - ff) puts each level into the
                    # bias), so re-basing here loses nothing later. With a fuel reference trajectory
                    # (ref_tau_s > 0) base_ref moves every tick of a transient and the envelope's
                    # feed-forward then rests until it settles (the rich-command guard still acts).
                    obj.track(u_level_prev - ff + step + release)
                elif step != 0.0 or release != 0.0:
                    # the start or a released margin: the law's output now + the step
                    obj.track(u_level_prev - self.ff[ch] + step + release)
                if sp_ff:
                    follow = ff - self.ff[ch] if self._air_leads and not rebased else 0.0
                    law_ref, law_rate = self._ff_law_ref(
                        ch, obj, ref, step, release, dt, meas.fuel_lpm, follow
                    )
                    if ccfg.setpoint_lead and step != 0.0 and ref == base_ref and not self._air_leads:
                        # the plain demand step (no select, correction or leading air): the lag's
                        # one-period deadbeat on top, taken back on the next tick (_ff_lead)
                        assert isinstance(obj.predictor, ModelPredictor)
                        pulse = self._ff_lead(obj.predictor) * step
            elif self.feedforward:
                # integrating: the velocity the reference trajectory asks for, plus the one-period velocity
                # pulse that moves the flow by this tick's change of the coordinator's shift (not the
                # envelope's: its selects use readings up to 3 s old and must not be chased that hard)
                step_shift = coord_shift - self._shift_prev[ch]
                ff = (rate_ref + step_shift / dt) / self._gain_est[ch]
                self._shift_prev[ch] = coord_shift
                law_ref = (
                    ref - step_shift
                )  # the pulse moves the flow by step_shift; the law follows a tick later
                self._onset_kick(ch, obj, dt)
            # the law works on the command without the feed-forward (its bias absorbs the difference)
            u = obj.control(law_ref, dt, lo - ff, cap_hi - ff, ref_rate=law_rate) + ff
            if u > cap_hi:
                limited.append(
                    "env.fuel_cmd" if cap_hi < hi else f"{ch}.rate" if hi < ccfg.u_max_v else f"{ch}.range"
                )
            elif u < lo:
                limited.append(
                    "env.fuel_cmd"
                    if lo == cap_hi < u_prev - ccfg.rate_v_per_s * dt
                    else "env.air_cmd"
                    if lo == air_floor
                    else f"{ch}.rate"
                    if lo > ccfg.u_min_v
                    else f"{ch}.range"
                )
            u = clamp(u, lo, cap_hi)
            self._ff_settle(ch, obj, u - u_level_prev)
            u_level = u
            if pulse != 0.0:  # within the same limits: the guard's cap holds for the pulse too
                u = clamp(u + pulse, lo, cap_hi)
            self._ff_pulse[ch] = u - u_level
            self.ff[ch] = ff
            # the coordination part of the feed-forward drives the shift model (see _realised)
            ff_coord = ff - (
                rate_ref / self._gain_est[ch]
                if ccfg.model.kind == "integrating"
                else (ref - base_ref - coord_shift) / self._gain_est[ch]
            )
            Ad, Bd, C = self._shift_model[ch]
            self._shift_x[ch] = Ad @ self._shift_x[ch] + Bd * ff_coord
            self._realised[ch] = float(C @ self._shift_x[ch]) * self._shift_gain[ch]
        obj.track(u - self._ff_pulse[ch] - self.ff[ch])
        self.u_prev[ch] = u
        self.last_out[ch] = u
        self._base_prev[ch] = base_ref
        self._last_ref[ch] = ref
        return u

    def step(
        self, sp: Setpoints, meas: Measurements, dt: float, manual: dict[str, float] | None = None
    ) -> ControlOutput:
        manual = check_step_inputs(sp, meas, dt, manual)
        if not self.initialised:
            self.initialise(sp, meas, self.u_prev["fuel"], self.u_prev["air"])
        fuel, air = self.fuel, self.air
        env = self.cfg.envelope
        limited: list[str] = []

        # 2 predict (with the command applied over the last period)
        f_hat = fuel.predict(meas.fuel_lpm, self.u_prev["fuel"])
        self._fuel_bounds.noise_sigma = self._fuel_noise  # (the onset test's noise: FlowBounds._fit)
        self._fuel_hi = self._fuel_bounds.update(meas.fuel_lpm, self.u_prev["fuel"])[1]
        self._air_bounds.noise_sigma = self._air_noise
        self._air_bounds.update(meas.air_kg_s, self.u_prev["air"])
        self._air_lo = self._air_bounds.guard_lower  # the fuel guard's: an upset's onset at once
        self._adapt_delays()
        self._track_noise()
        # the envelope's selects: the smaller of the air reading and its lower bound (a falling air is
        # seen before the late reading shows it; only ever tightens the fuel select)
        air_sel = min(meas.air_kg_s, self._air_bounds.nominal)
        if isinstance(air.predictor, ModelPredictor):
            air.predictor.noise_sigma = self._air_noise
        a_hat = air.predict(meas.air_kg_s, self.u_prev["air"])

        # 3 demands and reference trajectories
        fd, ad = self._demands(sp)
        fr = fuel.reference(fd, dt)
        ar = air.reference(ad, dt)

        # 4 coordinator (coordinated mode): e_sync, fuzzy gains, integral
        co = self.coordinator
        self.coord_on = self._coordinated(sp, fd, ad, dt) and not manual
        # R_min tightens at once but relaxes at most RMIN_RELAX_PER_S: when a setpoint transient ends the
        # selects open from the target ratio to afr_min as a ramp, not a step (decision, measured: the
        # step of the fuel select, 1.5 % of the flow at Fig. 6's end of transient, kicked the fuel law
        # to a 2.5 % overshoot of the step)
        r_new = self._transient_afr_min(sp, fd, ad)
        self._r_min = max(r_new, self._r_min - RMIN_RELAX_PER_S * dt) if self.initialised else r_new
        corr_f = corr_a = 0.0
        dev_a_lead = 0.0
        if co is not None and self.coord_on:
            dev_f, dev_a = f_hat / fr - 1.0, a_hat / ar - 1.0
            if self.cfg.coordinator.follow == "own":
                # the air's own upset: its deviation minus what the coordinator's shifts have moved so far
                # (a model of the channel driven by the coordination feed-forward alone)
                dev_a = (a_hat - self._realised["air"]) / ar - 1.0
                if self.cfg.coordinator.follow_net_of_select:
                    # ... and net of what the air select's lift has moved so far (air_stage): the select
                    # raised the air to what the fuel burns, the fuel's doing (follow_net_of_select)
                    dev_a -= self._air_lift / ar
            # lead: this tick's fuel command acts over the next period while the air keeps moving, so the
            # fuel follows the air deviation extrapolated lead_s ahead from the prediction's last change
            dev_a_lead = dev_a
            if self._dev_prev is not None:
                dev_a_lead = dev_a + self.cfg.coordinator.lead_s / dt * (dev_a - self._dev_prev[1])
            self._dev_prev = (dev_f, dev_a)
            co.set_noise(self._air_noise / ar, self._fuel_noise / fr)
            co.begin(f_hat / fr - 1.0, a_hat / ar - 1.0 + dev_a_lead - dev_a, dt, freeze=self._env_acted)
            corr_f = co.fuel_correction(dev_a_lead, (f_hat - self._realised["fuel"]) / fr - 1.0)
        elif co is not None:
            co.reset()
            self._dev_prev = None
            self._air_lift = 0.0  # engaged again only once both flows are near their references

        # 5-7 the envelope's selects and the two commands, in the order of the cross-limiting principle:
        # "fuel leads on a decrease, air leads on an increase". Normally the fuel goes first (its select
        # takes the air reading, the coordinator's air correction follows the fuel command expected over
        # the next period, the air's side of the guard follows this tick's fuel command). In a setpoint
        # transient whose air reference rises (air_leads) the air's command goes first, and the fuel
        # follows the air expected one period ahead under that command: its select takes the air's point
        # estimate (at R_min: the nominal plant at the target ratio), its guard the air's lower bound (at
        # afr_min: every plant of the envelope's ranges), instead of the air reading (a period late) and
        # the air's bound now; the air's side of the guard rests (the fuel's guard after the air command
        # holds the mixture alone). Decision, measured (docs/control.md, "Fig. 6: the air leads"): with the
        # fuel after the air reading the actual fuel trailed the actual air by two ticks and Fig. 6's
        # matched step ran 18.6 % lean (0.9 % now). The bound is the one the guard trusts already
        # (FlowBounds), so the mixture is held as before: the fuel one period ahead within what the air one
        # period ahead burns at afr_min.
        # (the transient: the coordinator's hold window after a setpoint change, as _transient_afr_min; the
        # trajectory's rate alone stays above 0 for ~150 ticks of its geometric approach, and an upset long
        # after a step then met the air-first order: measured, pi's air_delay_2s recovery 20 -> 29 s)
        air_leads = (
            env.rich_cmd_guard
            and env.air_leads
            and self._transient
            and self._lead_ok
            and not self.coord_on
            and not manual
            and air.traj.rate > 0.0
        )
        self._air_leads = air_leads
        lim_f: list[str] = []
        lim_a: list[str] = []
        refs = {"fuel": fr, "air": ar}  # each select's reference, for the record

        def fuel_stage(a_sel: float, cap_air: float | None) -> tuple[float, list[str]]:
            f_ref, _, acted = cross_limit(
                env, fr * (1.0 + corr_f), ar, meas.fuel_lpm, a_sel, afr_min=self._r_min
            )
            u = self._command(
                "fuel",
                fuel,
                f_ref,
                fr,
                0.0,
                f_hat,
                meas,
                dt,
                manual,
                lim_f,
                coord_shift=fr * corr_f,
                cap_air=cap_air,
            )
            refs["fuel"] = f_ref
            return u, [a for a in acted if a.startswith("env.fuel")]

        def air_stage(corr_a: float, r_min: float) -> tuple[float, list[str]]:
            # air floor: from the larger of the measured fuel and the model's estimate of the actual fuel
            # (the reading is 3 s late; taking the larger only ever raises the floor, i.e. leaner). Not the
            # upper bound: a floor that moves with the bound's transient conservatism closed a loop air
            # floor -> air bound -> fuel cap that limit-cycled (measured); the fuel cap already holds the
            # mixture over the whole plant range, the floor is the second line
            f_floor = max(meas.fuel_lpm, self._fuel_bounds.nominal)
            _, a_ref, acted = cross_limit(env, fr, ar * (1.0 + corr_a), f_floor, meas.air_kg_s, afr_min=r_min)
            rec, rec_rate = self._recovery(sp, a_hat, a_ref, dt, manual)
            u = self._command(
                "air",
                air,
                a_ref + rec,
                ar,
                air.traj.rate + rec_rate,
                a_hat,
                meas,
                dt,
                manual,
                lim_a,
                coord_shift=ar * corr_a,
            )
            refs["air"] = a_ref
            if self.coord_on:
                # the select's lift above the coordinated reference, as the air realises it: the law closes
                # a reference step along its sliding surface s = c e + de = 0, i.e. with time constant 1/c
                # (10 s). The lift itself taken off at once oscillated (the air had not risen yet, the fuel
                # followed it down, the lift went; measured on campaign draw d0069); 3 and 6 s did as well
                # as 10 s on the four draws it mended. Only while coordinated, from 0 at each engagement
                # (both flows are then within engage_band of their references): carried over from the
                # start-up's selects it biased the followed air low and the fuel oscillated 1.08 % after
                # the start (robustness combined_rich seed 4, measured; docs/control.md)
                lift = max(0.0, a_ref - ar * (1.0 + corr_a))
                # the select holds the air up to its lifted reference at most: what the prediction stands
                # above it (beyond the reading's 3-sigma noise) is the air's own excursion, not the lift's
                # (Fig. 7: the air coming down from its upset above the lifted reference; ratio IAE 24.1 ->
                # 22.3 % s with this, the campaign's draws as before, measured)
                lift = max(0.0, lift - max(0.0, a_hat - a_ref - 3.0 * self._air_noise))
                self._air_lift += (1.0 - math.exp(-dt * self.cfg.air.rbf.c)) * (lift - self._air_lift)
            return u, [a for a in acted if a.startswith("env.air")]

        if air_leads:
            # the coordinator is off in a transient: no air correction. The air's select at afr_min, not at
            # the transient's R_min: the air leads and the fuel follows it at R_min; an air select at R_min
            # then followed the fuel back (the fuel's estimate x 14.7 above the air's own trajectory), a
            # loop that overshot Fig. 6's air 2.6 % and its fuel 4.1 % (measured)
            u_a, acted_a = air_stage(0.0, env.afr_min)
            # the select keeps the nominal plant at R_min (the air's point estimate one period ahead), the
            # guard every plant of the ranges at afr_min (the air's lower bound one period ahead)
            a_nom = self._air_bounds.next_nominal(u_a)
            u_f, acted_f = fuel_stage(max(air_sel, a_nom), self._air_bounds.next_lower(u_a, guard=True))
        else:
            u_f, acted_f = fuel_stage(air_sel, None)
            # the air follows the fuel deviation expected over the next period, after this fuel command
            if co is not None and self.coord_on:
                f_next = f_hat + fuel.predictor.next_delta(u_f)
                # the fuel's *own* expected deviation (without the shift it was told to make to follow the
                # air): following the total would close a loop air -> fuel -> air that amplifies every upset
                corr_a = co.air_correction(
                    f_next / (fr * (1.0 + corr_f)) - 1.0, (a_hat - self._realised["air"]) / ar - 1.0
                )
            u_a, acted_a = air_stage(corr_a, self._r_min)
        self.corr = (corr_f, corr_a)
        acted_all = acted_f + acted_a
        limited += lim_f + lim_a  # fuel's limits first, whichever went first
        # second pass of the rich-command guard, now that the air command is known: the fuel over the next
        # period must stay within what the air *expected* over that period burns at afr_min
        if env.rich_cmd_guard and "fuel" not in manual:
            a_next = self._air_bounds.next_lower(u_a, guard=True)
            cap2 = self._fuel_bounds.max_command(fuel_limit_lpm(env, a_next))
            lo_f = self.cfg.fuel.u_min_v  # as in the first pass: the slew limit never slows this cut
            if u_f > max(lo_f, cap2):
                # the cut takes the lead pulse first, then the level the law tracks
                level = min(u_f - self._ff_pulse["fuel"], max(lo_f, cap2))
                u_f = max(lo_f, cap2)
                self._ff_pulse["fuel"] = u_f - level
                limited.append("env.fuel_cmd")
                fuel.track(level - self.ff["fuel"])
                self._ff_settle("fuel", fuel, level - self._u_before["fuel"])
                self.u_prev["fuel"] = self.last_out["fuel"] = u_f
        limited[:0] = acted_all
        self._env_acted = bool(acted_all)
        out = {"fuel": u_f, "air": u_a}

        comps: dict[str, float] = {}
        for ch, obj in (("fuel", fuel), ("air", air)):
            for k, v in obj.components().items():
                comps[f"{ch}.{k}"] = float(v)
        last = co.last if (co is not None and self.coord_on) else {}
        for k in ("e_sync", "kp_f", "ki_f", "kp_a", "ki_a", "fuel_corr", "air_corr"):
            comps[f"coord.{k}"] = float(last.get(k, 0.0))
        comps["coord.on"] = 1.0 if self.coord_on else 0.0
        comps["coord.dev_a_lead"] = dev_a_lead
        comps["coord.air_lift"] = self._air_lift
        comps["env.fuel_sp"] = refs["fuel"]
        comps["env.air_sp"] = refs["air"]
        comps["env.air_leads"] = 1.0 if air_leads else 0.0
        comps["env.fuel_hi"] = self._fuel_hi
        comps["env.fuel_nom"] = self._fuel_bounds.nominal
        comps["env.air_lo"] = self._air_lo
        comps["env.fuel_gain_hi"] = self._fuel_bounds.g_hi
        comps["env.fuel_gain"] = self._fuel_bounds.gain_estimate() or 0.0  # 0: not learnt yet
        comps["coord.air_noise"] = self._air_noise
        comps["coord.fuel_noise"] = self._fuel_noise
        comps["env.fuel_delays"] = float(sum(2**d for d in self._fuel_bounds.kept))
        comps["env.air_delays"] = float(sum(2**d for d in self._air_bounds.kept))
        for ch, obj in (("fuel", fuel), ("air", air)):
            pred = obj.predictor
            comps[f"{ch}.d"] = float(getattr(pred, "d", 0)) + float(getattr(pred, "d_frac", 0.0))
        return ControlOutput(out["fuel"], out["air"], comps, tuple(dict.fromkeys(limited)))
