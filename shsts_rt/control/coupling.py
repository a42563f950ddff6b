"""Fuzzy-PI cross-coupling coordinator (paper Sec. 3.2, Fig. 2, Table 1).

Symbols (units)
---------------
dev_f, dev_a       relative deviations of the predicted (undelayed) fuel / air flows from the channels'
                   uncorrected references (1)
own_f, own_a       the same minus what the coordinator's own shifts have moved so far: each channel's own
                   upset (1)
e_sync             synchronisation error dev_a - dev_f (1); with setpoints in the target ratio this is the
                   paper's "fuel x 14.7 against air" error, to first order the relative AFR error
E, EC              fuzzy inputs e_sync / e_range and (d e_sync / dt) / ec_range, clipped to (-1, 1)
K_p, K_I           K_p0 + Delta-K_p, K_I0 + Delta-K_I per channel (Delta-K from Table 1, paper domains)
corr_f, corr_a     relative reference corrections: fuel_ref = r_f (1 + corr_f), air_ref = r_a (1 + corr_a)

Law (decisions; the paper gives neither the allocation nor Fig. 2's text):

    corr_f = K_p,f (own_a_lead - w own_f) + K_I,f I      the fuel follows the air's own upset (Fig. 7)
    corr_a = K_p,a (own_f_next - w own_a) - K_I,a I      the air follows the fuel's own upset (Fig. 8)
    I = int e_sync dt

* Each flow follows the *other's own upset*, not its total deviation: following the total closes a loop
  air -> fuel -> air (``follow: total`` is kept as the ablation). The symmetric cross-coupling's
  self-terms (weight w) and the base integral gains are parameters but default to 0: each channel's loop
  already returns its own flow to its setpoint, and with them the fuel over-corrected a fuel upset. The
  fuzzy Delta-K from Table 1 still act on K_p and (through max(0, Delta-K_I)) on K_I. The measured
  effect of each of these choices is in docs/control.md (the ablation scenarios, hil/scenarios/control/).
* own_a can be led by ``lead_s`` (default 0: measured no better);
  own_f_next is the fuel's expected deviation over the next period *after* this tick's fuel command (the
  fuel loop removes most of an upset within one period, and the air should not chase what is gone).
* Corrections act on the channel references with feed-forward (fuel: static inverse; air: a one-period
  velocity pulse), so the loops do not fight them; bounded by +-max_corr; the integral is frozen
  whenever the safety envelope limited a reference (anti-windup).
"""

from __future__ import annotations

import math

from .config import CoordinatorConfig
from .fuzzy import mamdani
from .predictor import noise_gate

INTEGRAL_LEAK_S = 30.0  # s: the synchronisation error's integral forgets with this time constant
NOISE_STEP = 3.0  # sigmas: a change of the followed air deviation beyond this is an upset, followed at once
SMALL_STEP_GAIN = 0.3  # ... a smaller one is smoothed with this gain per tick


class FuzzyPiCoordinator:
    def __init__(self, cfg: CoordinatorConfig) -> None:
        self.cfg = cfg
        self.reset()

    def reset(self) -> None:
        self._gains = (self.cfg.kp0_fuel, self.cfg.ki0_fuel, self.cfg.kp0_air, self.cfg.ki0_air)
        self.integral = 0.0
        self._dev_a_f: float | None = None
        self._dev_a_s: float | None = None
        self.e_prev: float | None = None
        self.last: dict[str, float] = dict.fromkeys(
            ("e_sync", "ec", "kp_f", "ki_f", "kp_a", "ki_a", "fuel_corr", "air_corr"), 0.0
        )

    def gains(self, E: float, EC: float) -> tuple[float, float, float, float]:
        """(K_p,f, K_I,f, K_p,a, K_I,a): base gains plus the fuzzy Delta-K (Table 1, paper domains)."""
        c = self.cfg
        if not c.fuzzy:
            return c.kp0_fuel, c.ki0_fuel, c.kp0_air, c.ki0_air
        # one inference for the four gains: the output domains differ only in scale, and with the labels
        # and the grid scaled alike the centroid scales too, mamdani(E, EC, R) = R * mamdani(E, EC, 1)
        # (to rounding; tests/test_control_fuzzy.py). Four inferences were ~45 % of the tick's computation
        # (cProfile of 1,500 in-process ticks), and the bench's compute p99 was over its 1 ms target
        u = mamdani(E, EC, 1.0, c.grid_points)
        return (
            max(0.0, c.kp0_fuel + c.dkp_fuel * u),
            max(0.0, c.ki0_fuel + c.dki_fuel * u),
            max(0.0, c.kp0_air + c.dkp_air * u),
            max(0.0, c.ki0_air + c.dki_air * u),
        )

    def begin(self, dev_f: float, dev_a: float, dt: float, freeze: bool = False) -> None:
        """Start a period: e_sync = dev_a - dev_f, its rate, the fuzzy gains and the integral.

        dev_i: the predicted flow's relative deviation from the channel's uncorrected reference.
        ``freeze`` holds the integral (the envelope acted last period)."""
        c = self.cfg
        e = dev_a - dev_f  # e_sync: the predicted relative ratio error
        ec = 0.0 if self.e_prev is None else (e - self.e_prev) / dt
        self.e_prev = e
        E = max(-1.0, min(1.0, e / c.e_range))
        EC = max(-1.0, min(1.0, ec / c.ec_range))
        self._gains = self.gains(E, EC)
        if not freeze:
            # integrated beyond the noise's dead band and forgotten over INTEGRAL_LEAK_S. Decision,
            # measured: the plain integral kept a standing -13 % s from an upset's transient, and the fuzzy
            # Delta-K_I (its inputs are noisy) multiplied it into a correction that flickered with the air
            # reading's noise (actual fuel sigma 2-4 x the PI baseline's after an upset)
            self.integral = self.integral * max(0.0, 1.0 - dt / INTEGRAL_LEAK_S) + self._db(e) * dt
        ki_max = max(self._gains[1], self._gains[3], 1e-12)
        lim = c.max_corr / ki_max  # the integral's share alone cannot exceed the correction bound
        self.integral = max(-lim, min(lim, self.integral))
        kp_f, ki_f, kp_a, ki_a = self._gains
        self.last.update({"e_sync": e, "ec": ec, "kp_f": kp_f, "ki_f": ki_f, "kp_a": kp_a, "ki_a": ki_a})

    def set_noise(self, rel_sigma: float, fuel_rel_sigma: float = 0.0) -> None:
        """The air (and fuel) readings' present noise, relative to their references (the rig loop
        estimates it): each followed deviation's dead band widens to ``deadband_sigmas`` of its noise."""
        self._noise = max(0.0, rel_sigma)
        self._fuel_noise = max(0.0, fuel_rel_sigma)

    def _db(self, x: float, noise: float | None = None, sigmas: float | None = None) -> float:
        """Soft dead band on the followed air deviation: within +-max(deadband, deadband_sigmas x the air
        reading's estimated relative noise) the fuel does not follow. Decision, measured: a fixed band
        either let the air reading's noise into the fuel (actual fuel sigma 0.0074 L/min against the PI
        baseline's 0.0012 at band 0) or delayed the following of a real upset on a noise-free reading
        (Fig. 7 missed its causality floor at band 0.004); a band from the noise the reading shows does
        neither."""
        n = getattr(self, "_noise", 0.0) if noise is None else noise
        d = max(self.cfg.deadband, (self.cfg.deadband_sigmas if sigmas is None else sigmas) * n)
        return 0.0 if abs(x) <= d else x - math.copysign(d, x)

    def fuel_correction(self, dev_a: float, own_f: float) -> float:
        # noise-adaptive smoothing of the followed air deviation: a move beyond NOISE_STEP sigmas of the
        # air estimate's noise (an upset) is followed at once, a smaller one (noise) at SMALL_STEP_GAIN.
        # Decision, measured: the dead band alone let the noise through 1:1 whenever the air sat just
        # beyond it (actual fuel sigma above 2 x the PI baseline's in 40 % of the robustness draws); on a
        # noise-free reading (Figs 7, 8) nothing changes
        noise = getattr(self, "_noise", 0.0)
        prev = self._dev_a_s
        if prev is not None:
            dev_a = noise_gate(prev, dev_a, noise, NOISE_STEP, SMALL_STEP_GAIN)
        self._dev_a_s = dev_a
        if self.cfg.follow_filter > 0:  # EWMA against the air reading's noise (the fuel would follow it)
            a = self.cfg.follow_filter
            self._dev_a_f = dev_a if self._dev_a_f is None else a * self._dev_a_f + (1 - a) * dev_a
            dev_a = self._dev_a_f
        """corr_f = K_p,f (dev_a - w own_f) + K_I,f I: the fuel follows the air's (led) deviation."""
        kp_f, ki_f, _, _ = self._gains
        c = self.cfg
        corr = max(
            -c.max_corr,
            min(c.max_corr, kp_f * (self._db(dev_a) - c.self_weight * own_f) + ki_f * self.integral),
        )
        self.last["fuel_corr"] = corr
        return corr

    def air_correction(self, dev_f_next: float, own_a: float) -> float:
        """corr_a = K_p,a (dev_f - w own_a) - K_I,a I: the air follows the fuel's deviation expected over
        the next period (after this tick's fuel command)."""
        _, _, kp_a, ki_a = self._gains
        c = self.cfg
        # the fuel's expected deviation beyond its own reading's noise band (the air followed the fuel
        # reading's noise otherwise: half the robustness draws' excess fuel sigma came back that way)
        dev_f_next = self._db(dev_f_next, getattr(self, "_fuel_noise", 0.0), self.cfg.fuel_deadband_sigmas)
        corr = max(
            -c.max_corr, min(c.max_corr, kp_a * (dev_f_next - c.self_weight * own_a) - ki_a * self.integral)
        )
        self.last["air_corr"] = corr
        return corr
