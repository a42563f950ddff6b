"""Controller configuration: every parameter of the control stack as a frozen, self-validating dataclass.

The daemon embeds :class:`ControlConfig` as the ``control:`` section of ``config/shsts-rt.yaml``; build it
with :func:`load_control_config` / :func:`shsts_rt.configutil.build` so every problem carries its key path.

Defaults: the paper's values where it gives them (RBF m = 5, centres [-3, -1.5, 0, 1.5, 3], b = 2;
Levinson order 6, 5 steps ahead, the fuel AR coefficients; fuzzy Delta-K domains), and measured choices
where it does not (eta, alpha, c, error scales, reference trajectory, base PI gains of the coordinator,
limits). The reason for each choice is in ``docs/control.md``; the numbers come from ``shsts-rt hil bench``
(the paper's scenarios and ``hil/scenarios/control/``, the ablations).

Fuel and air need different defaults for the same kind of block, so each block has a fuel and an air
subclass that only overrides defaults: a partial YAML section (``fuel: {rbf: {eta: 0.1}}``) keeps the
channel's other defaults.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from .. import configutil
from ..configutil import rng

PAPER_FUEL_AR = (-1.1159, 0.0826, 0.0237, 0.0068, 0.0019, 0.00086)  # Sec. 4.2, eq 27 sign convention
PAPER_CENTRES = (-3.0, -1.5, 0.0, 1.5, 3.0)  # printed "[-3, -1.5, 0, 1.53]": a typo for 1.5, 3
CONTROLLER_NAMES = ("nsmpc", "nsmpc_nopred", "pi", "smith_pi", "ratio", "lmpc")
ControllerName = Literal["nsmpc", "nsmpc_nopred", "pi", "smith_pi", "ratio", "lmpc"]


# --------------------------------------------------------------------------------------------- models
@dataclass(frozen=True)
class ModelConfig:
    """Nominal delay-free plant model a channel's predictor, feed-forward and SIMC tuning use.

    ``kind = "lag"``: y/u = gain / prod(tau_i s + 1) (fuel: eq 1 factored, gain in L/min per V).
    ``kind = "integrating"``: y/u = gain / (s prod(tau_i s + 1)) (air: eq 11 with the 812 rad/s
    hydraulic mode dropped, gain k' in kg/s per s per V).
    ``delay_s`` is the measurement dead time (eq 2 tau, eq 12 tau_1).
    ``noise_sigma`` is the flowmeter's noise standard deviation (L/min or kg/s): the channel's state
    estimator and residual monitor read it (``shsts-rt identify`` fits it from the residuals).
    This is the one model of the channel: the controllers, predictor, envelope, guard and residual monitor
    all read it.
    """

    kind: Literal["lag", "integrating"] = "lag"
    gain: float = field(default=1.553, metadata=rng(gt=0))
    time_constants_s: tuple[float, ...] = (0.3628, 0.00940)
    delay_s: float = field(default=3.0, metadata=rng(ge=0, le=60))
    noise_sigma: float = field(default=0.003, metadata=rng(ge=0))

    def check(self) -> list[tuple[str, str]]:
        if any(not t >= 0 for t in self.time_constants_s):
            return [("time_constants_s", "every time constant must be >= 0")]
        if len(self.time_constants_s) > 4:
            return [("time_constants_s", "at most 4 time constants")]
        return []


@dataclass(frozen=True)
class FuelModelConfig(ModelConfig):
    # eq 1 with Table 2, p2* = 1.34 MPa, K_f = 5 Hz/V, K_int = 0.2995 (the plant's defaults):
    # static gain b0/a0 = 1.553 L/min per V, poles -2.756 and -106.3 rad/s
    kind: Literal["lag", "integrating"] = "lag"
    gain: float = field(default=1.553, metadata=rng(gt=0))
    time_constants_s: tuple[float, ...] = (0.3628, 0.00940)
    delay_s: float = field(default=3.0, metadata=rng(ge=0, le=60))
    noise_sigma: float = field(default=0.003, metadata=rng(ge=0))  # L/min (config/plant.yaml sensors)


@dataclass(frozen=True)
class AirModelConfig(ModelConfig):
    # eq 11 with Table 3 and the choked-flow K_s3 (109.9): k' = 0.261 kg/s^2 per V, servo lag 0.5 s
    kind: Literal["lag", "integrating"] = "integrating"
    gain: float = field(default=0.2611, metadata=rng(gt=0))
    time_constants_s: tuple[float, ...] = (0.5,)
    delay_s: float = field(default=1.0, metadata=rng(ge=0, le=60))
    noise_sigma: float = field(default=0.0008, metadata=rng(ge=0))  # kg/s (config/plant.yaml sensors)


# ----------------------------------------------------------------------------------------- predictor
@dataclass(frozen=True)
class PredictorConfig:
    """Dead-time predictor (eqs 27-28 and the model-based alternative).

    ``kind``: ``model`` (Smith/ARX form: y + P0(1 - z^-d) u plus the residual's trend, see
    predictor.ModelPredictor), ``levinson`` (the paper's AR extrapolation of y alone, eq 28), or ``none``.
    ``ar_coeffs`` / ``ar_horizon`` are the Levinson predictor's {a_i} and d; ``trend_gain`` scales the
    residual-trend extrapolation of the model predictor (1: a constant input disturbance on an
    integrating channel is predicted exactly; 0: plain Smith predictor) and ``trend_filter`` is the
    EWMA factor of that trend (0..1, larger is smoother).
    """

    kind: Literal["model", "levinson", "none"] = "model"
    ar_coeffs: tuple[float, ...] = PAPER_FUEL_AR
    ar_horizon: int = field(default=5, metadata=rng(ge=1, le=50))
    trend_gain: float = field(default=0.0, metadata=rng(ge=0, le=2))
    trend_filter: float = field(default=0.5, metadata=rng(ge=0, lt=1))
    resid_tau_s: float = field(default=0.0, metadata=rng(ge=0, le=600))
    # the trend is shrunk towards 0 where it is within this many sigmas of the noise it picks up from the
    # reading (ModelPredictor._trend_eff); 0: off
    trend_noise_sigmas: float = field(default=0.0, metadata=rng(ge=0, le=20))

    def check(self) -> list[tuple[str, str]]:
        if not 1 <= len(self.ar_coeffs) <= 32:
            return [("ar_coeffs", f"must have 1..32 coefficients, got {len(self.ar_coeffs)}")]
        return []


@dataclass(frozen=True)
class FuelPredictorConfig(PredictorConfig):
    trend_gain: float = field(default=0.0, metadata=rng(ge=0, le=2))
    # robustness filter on the model error (decision, measured with the robustness scenarios: fuel dead
    # time 2 s / 4 s against the model's 3 s overshot 15 % and never settled unfiltered; 4 s also keeps
    # Fig. 10's noisy band inside +-0.01 L/min, 2-3 s did not on seed 10)
    resid_tau_s: float = field(default=4.0, metadata=rng(ge=0, le=600))


@dataclass(frozen=True)
class AirPredictorConfig(PredictorConfig):
    trend_gain: float = field(default=1.0, metadata=rng(ge=0, le=2))
    trend_filter: float = field(default=0.6, metadata=rng(ge=0, lt=1))
    # 4 sigma: the project's line between noise and a move (the guard's onset rate, the coordinator's
    # NOISE_STEP). Measured (Fig. 11, seeds 1-30, pass count; Fig. 7 ratio IAE % s): off 20, 23.04; 3 26,
    # 23.04; 4 26, 23.04 (docs/control.md "The air trend within its noise")
    trend_noise_sigmas: float = field(default=4.0, metadata=rng(ge=0, le=20))
    # a short robustness filter (0.35 s): with the dead-time estimate (nsmpc._adapt_delays) doing the
    # main work against a 2 s air reading, longer filters only slowed the rejection of an air upset
    # (Fig. 7 in-process: ratio-error integral 0.33 / 0.41 / 0.55 of uncoordinated at 0.25 / 0.35 / 0.5 s)
    # while 0 s let one draw in 40 of the robustness campaign overshoot the air 5.1 % (measured,
    # /work/rob/mc.py-style draws; see docs/control.md "Robustness")
    resid_tau_s: float = field(default=0.35, metadata=rng(ge=0, le=600))


# ------------------------------------------------------------------------------------------- RBF-SMC
@dataclass(frozen=True)
class RbfConfig:
    """RBF neural sliding-mode law, eqs 14-26.

    s = c e + de/dt (eq 14, n = 2) on the normalised error e = (r - y_hat) / e_scale; h_j Gaussian
    (eq 18) with ``centres`` and width ``b``; u = u_bias + sum w_j h_j (eq 20 plus the bumpless bias);
    w(t) = w(t-1) + eta s h + alpha (w(t-1) - w(t-2)) (eqs 25-26). ``s_clip`` keeps s inside the
    support of the centres, ``w_max`` bounds every weight, ``sign`` = -1 for a reverse-acting actuator.
    """

    centres: tuple[float, ...] = PAPER_CENTRES
    b: float = field(default=2.0, metadata=rng(gt=0))
    eta: float = field(default=0.1, metadata=rng(gt=0, le=10))
    alpha: float = field(default=0.0, metadata=rng(ge=0, lt=1))
    c: float = field(default=1.0, metadata=rng(gt=0, le=100))
    e_scale: float = field(default=1.0, metadata=rng(gt=0))
    s_clip: float = field(default=3.0, metadata=rng(gt=0))
    w_max: float = field(default=20.0, metadata=rng(gt=0))
    leak: float = field(
        default=0.5, metadata=rng(ge=0, le=1)
    )  # share of the weights moved into u_bias per tick
    sign: Literal[1, -1] = 1

    def check(self) -> list[tuple[str, str]]:
        if len(self.centres) < 1:
            return [("centres", "needs at least one centre")]
        if list(self.centres) != sorted(self.centres):
            return [("centres", "must be in increasing order")]
        return []


@dataclass(frozen=True)
class FuelRbfConfig(RbfConfig):
    eta: float = field(default=0.055, metadata=rng(gt=0, le=10))
    c: float = field(default=6.0, metadata=rng(gt=0, le=100))
    e_scale: float = field(default=2.0, metadata=rng(gt=0))


@dataclass(frozen=True)
class AirRbfConfig(RbfConfig):
    eta: float = field(default=0.08, metadata=rng(gt=0, le=10))
    c: float = field(default=0.1, metadata=rng(gt=0, le=100))
    e_scale: float = field(default=0.1, metadata=rng(gt=0))


# ------------------------------------------------------------------------------------------- channel
@dataclass(frozen=True)
class ChannelConfig:
    """One channel: model, predictor, RBF law, reference trajectory, command limits."""

    model: ModelConfig = field(default_factory=ModelConfig)
    predictor: PredictorConfig = field(default_factory=PredictorConfig)
    rbf: RbfConfig = field(default_factory=RbfConfig)
    ref_tau_s: float = field(default=0.0, metadata=rng(ge=0, le=600))  # 0: no reference trajectory
    # lag channel (the fuel), NSMPC with the model predictor: a step of the demand is fed forward as the
    # static inverse at the highest gain the envelope's bounds admit, and the law's reference takes out
    # the part of it still in flight (TwoChannelController._command); False: the law alone answers a step
    setpoint_ff: bool = True
    # with setpoint_ff: the demand step's first period carries a lead pulse that brings the delay-free
    # model to the step's steady state in one period (the lag's one-period deadbeat), taken back on the
    # next tick; inside the slew, range and rich-command guard limits (TwoChannelController._command)
    setpoint_lead: bool = True
    # integrating channel (the air), NSMPC: when an upset has carried the predicted flow above its reference
    # in steady state, the law's reference restarts from the prediction and returns along the channel's
    # own reference trajectory (ref_tau_s) with its velocity feed-forward, as predictive control's
    # trajectory does (TwoChannelController.step); False: the sliding surface alone (1/c) sets the return
    disturbance_recovery: bool = True
    # integrating channel (the air), NSMPC: on the lean side (an upset raising the flow), in steady state,
    # the input disturbance an upset's onset shows (FlowBounds.onset_step, on the ticks its onset is taken)
    # steps the law's bias at once by its inverse at the valve's gain, instead of leaving the law's integral
    # to find it over the next ticks (TwoChannelController._onset_kick); False: the law alone
    onset_feedforward: bool = True
    u_min_v: float = 0.0
    u_max_v: float = 10.0
    rate_v_per_s: float = field(default=5.0, metadata=rng(gt=0))  # command slew limit

    def check(self) -> list[tuple[str, str]]:
        if not self.u_min_v < self.u_max_v:
            return [("u_max_v", f"must be above u_min_v ({self.u_max_v} <= {self.u_min_v})")]
        return []


@dataclass(frozen=True)
class FuelChannelConfig(ChannelConfig):
    model: FuelModelConfig = field(default_factory=FuelModelConfig)
    predictor: FuelPredictorConfig = field(default_factory=FuelPredictorConfig)
    rbf: FuelRbfConfig = field(default_factory=FuelRbfConfig)
    ref_tau_s: float = field(default=0.0, metadata=rng(ge=0, le=600))
    u_min_v: float = 0.0
    u_max_v: float = 10.0
    rate_v_per_s: float = field(default=5.0, metadata=rng(gt=0))


@dataclass(frozen=True)
class AirChannelConfig(ChannelConfig):
    model: AirModelConfig = field(default_factory=AirModelConfig)
    predictor: AirPredictorConfig = field(default_factory=AirPredictorConfig)
    rbf: AirRbfConfig = field(default_factory=AirRbfConfig)
    # 6 s (was 4 s): with the valve gain 1.3 x the model's or the reading 2 s late, the 4 s trajectory's
    # velocity feed-forward overshot the air 5-30 %; 6 s keeps it <= 4 % over the robustness range
    ref_tau_s: float = field(default=6.0, metadata=rng(ge=0, le=600))
    u_min_v: float = -10.0
    u_max_v: float = 10.0
    rate_v_per_s: float = field(default=20.0, metadata=rng(gt=0))


# --------------------------------------------------------------------------------------- coordinator
@dataclass(frozen=True)
class CoordinatorConfig:
    """Fuzzy-PI cross-coupling coordinator (Sec. 3.2, Fig. 2, Table 1).

    Synchronisation error e_sync = delta_air - delta_fuel, the deviations of the estimated actual flows
    from their setpoints, each normalised by its setpoint. Fuzzy inputs E = e_sync / e_range and
    EC = (de_sync/dt) / ec_range, both clipped to (-1, 1). Outputs Delta-K_p, Delta-K_I (domains from
    the paper) are added to the base gains kp0/ki0 (ours). The fuel setpoint is corrected by
    +(K_p e + K_I int e) (fuel follows air), the air setpoint by -(...) (air follows fuel).
    """

    enabled: bool = True
    fuzzy: bool = True  # False: fixed gains kp0/ki0 (the ablation)
    kp0_fuel: float = field(default=1.0, metadata=rng(ge=0, le=100))
    ki0_fuel: float = field(default=0.0, metadata=rng(ge=0, le=100))
    kp0_air: float = field(default=0.5, metadata=rng(ge=0, le=100))
    ki0_air: float = field(default=0.0, metadata=rng(ge=0, le=100))
    dkp_fuel: float = field(default=0.02, metadata=rng(ge=0))  # paper: fuel Delta-K_p on (-0.02, 0.02)
    dki_fuel: float = field(default=0.05, metadata=rng(ge=0))  # paper: fuel Delta-K_I on (-0.05, 0.05)
    dkp_air: float = field(default=0.05, metadata=rng(ge=0))  # paper: air Delta-K_p on (-0.05, 0.05)
    dki_air: float = field(default=0.01, metadata=rng(ge=0))  # paper: air Delta-K_I on (-0.01, 0.01)
    e_range: float = field(default=0.1, metadata=rng(gt=0))  # e_sync that maps to E = 1
    ec_range: float = field(default=0.05, metadata=rng(gt=0))  # per second, maps to EC = 1
    deadband: float = field(default=0.0, metadata=rng(ge=0, le=0.5))  # relative deviation not followed
    # ... and at least this many of the followed reading's estimated relative noise sigmas (coupling._db;
    # 6, was 4: the robustness campaign's fuel-sigma check failed in 17 of 200 draws at 4, measured)
    # 9 since 2026-12-22 (third session): the followed deviation is the *predicted* air, whose noise is
    # 1.4-1.8 x the reading's (the predictor's trend extrapolation), so 9 reading sigmas are ~6 of it;
    # at 6 the fuel followed single-tick dips of the noisy prediction (independent-noise campaign: 13 of
    # 200 draws failed the fuel-sigma check, 0 at 9)
    deadband_sigmas: float = field(default=9.0, metadata=rng(ge=0, le=20))
    # ... and the air's following of the fuel's expected deviation: that one is not extrapolated (Fig. 8's
    # air does not follow its fuel upset at all at 9)
    fuel_deadband_sigmas: float = field(default=6.0, metadata=rng(ge=0, le=20))
    follow_filter: float = field(default=0.0, metadata=rng(ge=0, lt=1))  # EWMA factor on the followed air dev
    hold_after_change_s: float = field(
        default=20.0, metadata=rng(ge=0, le=3600)
    )  # off after a setpoint change
    follow: Literal["own", "total"] = (
        "own"  # what the fuel follows: the air's own upset or its total deviation
    )
    # "own" net of the air select's lift: the air the select raised to what the fuel needs (F R_min) is the
    # fuel's doing, not an upset of the air, and followed it closed a loop fuel -> select -> air -> fuel of
    # gain R_min / target (0.95) that held a hot pump's fuel +15 % for a minute after a rich upset
    # (TwoChannelController.step; docs/control.md "The select's lift is not the air's upset")
    follow_net_of_select: bool = True
    self_weight: float = field(default=0.0, metadata=rng(ge=0, le=1))  # weight of own_i in the P terms
    lead_s: float = field(default=0.0, metadata=rng(ge=0, le=10))  # extrapolate the deviations this far
    max_corr: float = field(default=0.15, metadata=rng(ge=0, le=1))  # |correction| / setpoint bound
    # engages after hold_after_change_s only once both flows are this close (relative) to their references
    engage_band: float = field(default=0.01, metadata=rng(gt=0, le=1))
    grid_points: int = field(default=201, metadata=rng(ge=21, le=5001))  # defuzzification grid


# ------------------------------------------------------------------------------------------ envelope
KEROSENE_STOICH_AFR = 14.7  # stoichiometric air/fuel mass ratio of kerosene (Jet A ~14.7; the paper's 14.7)
AFR_MIN_FLOOR_LAMBDA = 0.95  # afr_min may allow at most 5 % rich of stoichiometric (lambda 0.95): 13.965


@dataclass(frozen=True)
class EnvelopeConfig:
    """Combustion cross-limiting (reliability-and-safety.md sec. 4).

    ``afr_min`` (R_min of the selects fuel_ref = min(D_f, A / R_min), air_ref = max(D_a, F R_min)):
    default 14.0 = 14.7 / 1.05, i.e. lambda 14.0 / 14.7 = 0.952: the selects let the mixture be up to
    ~5 % *richer* than the target (not "never richer than lambda 1.05", which an earlier docstring said:
    that would be AFR 15.4). It is the head-room the coordinator and setpoint transients use; the rig
    loop still aims at the target, and the textbook form R_min = target was measured (docs/control.md,
    "AFR minimum"): with afr_min = 14.7 an unseen +0.1 V fuel upset (Fig. 8; the flowmeter hides it for
    3 s) is below 14.7 for 5-6 s whatever any causal controller does, and the Fig. 7 fuel follows the air
    less (peak 4.49 % against the 3.98 % causality floor), so 14.0 stays the default.

    Validation (decision): ``afr_target`` <= 80 and >= 14.7 (stoichiometric kerosene: a rich *target* is
    never allowed); ``AFR_MIN_FLOOR_LAMBDA * KEROSENE_STOICH_AFR`` (13.965) <= afr_min <= afr_target.
    The floor: lambda 0.95 is the richest transient a cross-limit may let through (CO and soot rise
    steeply below it, and the daemon's measured-AFR guard ``limits.afr_guard`` 13.5 must stay below
    afr_min as the last line); an absolute floor, not a fraction of the target, so a lean target with a
    wide margin (target 20, afr_min 16) stays allowed. afr_min above the target would make every
    setpoint pair at the target a rich request and keep the fuel below its setpoint.
    ``afr_target`` only validates afr_min here; the loop follows the operator's AFR setpoint, which the
    daemon checks against afr_min.
    ``afr_max`` (optional) adds the lean limits of double cross-limiting; the rich limit wins.
    ``rich_cmd_guard`` also caps the fuel *command* so that the model-predicted fuel flow one tick ahead
    cannot exceed measured air / afr_min (the selects alone bound only setpoints).
    ``transient_at_target``: for 20 s after a setpoint change (``coordinator.hold_after_change_s``) the
    selects and the command guard use min(AFR setpoint, the setpoint pair's own AFR) instead of afr_min
    when that is leaner (Fig. 6 ran 2.5 % rich of 14.7 without it; TwoChannelController._transient_afr_min).
    ``air_leads``: in such a transient with the air's reference rising, from a rig at rest, the air's
    command goes first and the fuel follows the air expected one period ahead under it (its select the
    air's estimate, its guard the air's lower bound) instead of the air reading; false: the fuel always
    first, after the air reading (Fig. 6 ran 18.6 % lean that way, 0.9 % with it; TwoChannelController.step;
    not lmpc, whose guard keeps the old order: docs/control.md "Fig. 6: the air leads").
    """

    afr_min: float = field(default=14.0, metadata=rng(gt=0))
    afr_target: float = field(default=KEROSENE_STOICH_AFR, metadata=rng(ge=KEROSENE_STOICH_AFR, le=80))
    afr_max: float | None = None
    fuel_density_kg_per_l: float = field(default=0.78, metadata=rng(gt=0, le=2))
    rich_cmd_guard: bool = True
    transient_at_target: bool = (
        True  # setpoint transients cross-limit at the target ratio (TwoChannelController)
    )
    air_leads: bool = True  # a rising transient: the air's command first, the fuel after its bound
    # the plants the guard and the air floor must hold for (predictor.FlowBounds): gain factors of the
    # channel model's gain and the dead-time margin either side of the model's (a rig is never its model)
    fuel_gain_factors: tuple[float, float] = (0.7, 1.5)
    fuel_delay_margin_s: float = field(default=1.0, metadata=rng(ge=0, le=30))
    air_gain_factors: tuple[float, float] = (0.7, 1.3)
    air_delay_margin_s: float = field(default=1.0, metadata=rng(ge=0, le=30))

    def check(self) -> list[tuple[str, str]]:
        out: list[tuple[str, str]] = []
        floor = AFR_MIN_FLOOR_LAMBDA * KEROSENE_STOICH_AFR
        if not self.afr_min >= floor - 1e-9:
            out.append(
                (
                    "afr_min",
                    f"{self.afr_min:g} allows a fuel-rich mixture: must be >= {floor:.3f} (lambda "
                    f"{AFR_MIN_FLOOR_LAMBDA:g} of stoichiometric kerosene, AFR {KEROSENE_STOICH_AFR:g})",
                )
            )
        elif not self.afr_min <= self.afr_target:
            out.append(("afr_min", f"must not exceed afr_target ({self.afr_min:g} > {self.afr_target:g})"))
        for key in ("fuel_gain_factors", "air_gain_factors"):
            lo, hi = getattr(self, key)
            if not 0 < lo <= 1.0 <= hi <= 10:
                out.append(
                    (key, f"must be [low, high] with 0 < low <= 1 <= high <= 10, got [{lo:g}, {hi:g}]")
                )
        if self.afr_max is not None and not self.afr_max > self.afr_min:
            out.append(("afr_max", f"must be above afr_min ({self.afr_max} <= {self.afr_min})"))
        return out


# ------------------------------------------------------------------------------------------ baselines
@dataclass(frozen=True)
class BaselineConfig:
    """SIMC tuning (Skogestad 2003) of the PI baselines: tau_c = tau_c_factor * theta_eff.

    theta_eff = measurement delay + half a sample (zero-order hold) + the fast time constants (half rule
    simplified: every time constant but the largest). For the Smith-predictor PI the remaining delay is
    half a sample plus one (the hold and the computation).
    """

    tau_c_factor: float = field(default=1.0, metadata=rng(gt=0, le=10))
    # the air setpoint through this reference trajectory; None: the NSMPC air channel's (air.ref_tau_s),
    # so the bench compares feedback laws (issue 14 "fair baselines"); 0: plain PI (step setpoint)
    air_ref_tau_s: float | None = field(default=None, metadata=rng(ge=0, le=600))
    # two-degree-of-freedom on the air: NSMPC's feed-forward of the reference trajectory's velocity / k'
    # (baselines.PiChannel); False: the plain feedback-only loop
    feedforward: bool = True


# ------------------------------------------------------------------------------------------------ lmpc
@dataclass(frozen=True)
class LmpcConfig:
    """Offset-free linear MPC baseline (control/lmpc.py; docs/control.md "Linear MPC baseline").

    Model: the channels' ModelConfig, ZOH-discretised, delay-augmented (a shift register per dead-time
    sample) and extended by an input-disturbance state per channel (V). Steady-state Kalman filter:
    measurement noise ``model.noise_sigma``, the disturbance a random walk of ``*_dist_sigma_v`` per tick,
    the model states ``state_sigma_frac`` x noise_sigma. Cost per predicted tick on the actual
    (undelayed) flows, each error relative to its setpoint (at least ``*_scale``): ``q_fuel``, ``q_air``
    tracking, ``q_ratio`` on (air - afr x fuel) / air (only when the setpoints are at the AFR and the
    coordinator is enabled), the tracked reference being predictive control's trajectory from the
    estimated actual flow to the setpoint, r(k+j) = sp - exp(-j T / tau) (sp - y_hat(k)), ``*_ref_tau_s``
    (0: the setpoint); move penalty ``r_*`` on the flow change one move makes relative to the
    setpoint; the rich limit afr_min x fuel <= air (the guard's R_min, also against last tick's air) as a
    soft constraint with one slack (``slack_weight``). ``solver``: daqp (default) or osqp.
    """

    horizon: int = field(default=25, metadata=rng(ge=2, le=200))  # prediction horizon, ticks
    moves: int = field(default=6, metadata=rng(ge=1, le=50))  # control horizon, moves per channel
    q_fuel: float = field(default=1.0, metadata=rng(ge=0))
    q_air: float = field(default=1.0, metadata=rng(ge=0))
    q_ratio: float = field(default=200.0, metadata=rng(ge=0))
    r_fuel: float = field(default=0.1, metadata=rng(ge=0))
    r_air: float = field(default=20.0, metadata=rng(ge=0))
    fuel_ref_tau_s: float = field(default=0.0, metadata=rng(ge=0, le=600))  # 0: the setpoint itself
    air_ref_tau_s: float = field(default=3.0, metadata=rng(ge=0, le=600))
    fuel_scale_lpm: float = field(default=1.0, metadata=rng(gt=0))
    air_scale_kg_s: float = field(default=0.5, metadata=rng(gt=0))
    fuel_dist_sigma_v: float = field(default=0.0005, metadata=rng(gt=0))
    air_dist_sigma_v: float = field(default=0.03, metadata=rng(gt=0))
    state_sigma_frac: float = field(default=0.1, metadata=rng(ge=0))
    slack_weight: float = field(default=1.0e4, metadata=rng(gt=0))
    solver: Literal["daqp", "osqp"] = "daqp"

    def check(self) -> list[tuple[str, str]]:
        if not self.moves <= self.horizon:
            return [("moves", f"must not exceed horizon ({self.moves} > {self.horizon})")]
        return []


# ------------------------------------------------------------------------------------------- control
@dataclass(frozen=True)
class ControlConfig:
    """The ``control:`` section of config/shsts-rt.yaml."""

    default: ControllerName = "nsmpc"
    period_s: float = field(default=1.0, metadata=rng(gt=0, le=60))  # nominal control period
    fuel: FuelChannelConfig = field(default_factory=FuelChannelConfig)
    air: AirChannelConfig = field(default_factory=AirChannelConfig)
    coordinator: CoordinatorConfig = field(default_factory=CoordinatorConfig)
    envelope: EnvelopeConfig = field(default_factory=EnvelopeConfig)
    baselines: BaselineConfig = field(default_factory=BaselineConfig)
    lmpc: LmpcConfig = field(default_factory=LmpcConfig)


def identified(cfg: ControlConfig, gain_margin: float = 0.05) -> ControlConfig:
    """``cfg`` as after identification on a rig that is its model: the envelope's model uncertainty
    narrowed to +-``gain_margin`` on both gains and exact dead times (what ``shsts-rt identify --apply``
    writes, within its confidence intervals). The paper's figures are simulations of a controller that
    knows its plant, so they run with it; the default configuration stays unidentified."""
    g = (1.0 - gain_margin, 1.0 + gain_margin)
    env = dataclasses.replace(
        cfg.envelope, fuel_gain_factors=g, air_gain_factors=g, fuel_delay_margin_s=0.0, air_delay_margin_s=0.0
    )
    return dataclasses.replace(cfg, envelope=env)


def build_control_config(data: dict[str, Any] | None = None, source: str | None = None) -> ControlConfig:
    """``control:`` mapping -> ControlConfig (ConfigError with key paths on any problem)."""
    return configutil.build(ControlConfig, {} if data is None else data, source=source, path="control")


def load_control_config(path: str | Path) -> ControlConfig:
    """A YAML file holding a ``control:`` section (or only the section's contents)."""
    data = configutil.load_yaml(path) or {}
    if isinstance(data, dict) and "control" in data:
        data = data["control"] or {}
    return build_control_config(data, source=str(path))
