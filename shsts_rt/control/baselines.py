"""Baselines behind the same RigController interface: what a test engineer would otherwise use.

* ``pi``: one PI loop per channel on the measured flow, SIMC-tuned (Skogestad 2003) from the nominal
  channel model, inside the same cross-limiting envelope. No coordinator.
* ``smith_pi``: the same PI acting on the model-based prediction (Smith form y + P0(1 - z^-d) u, the
  predictor NSMPC uses), SIMC-tuned for the delay the predictor leaves (the hold's half sample plus the
  fast lags).
* ``ratio``: classic cross-limited ratio control: the operator sets fuel; the ratio station sets the air
  demand to fuel x AFR; PI loops on the measurements; "air leads on increase, fuel leads on decrease" by
  the selects.
* Two degrees of freedom (issue 14, "fair baselines"): every PI baseline gets NSMPC's reference
  trajectories and feed-forward (``baselines.feedforward``, ``baselines.air_ref_tau_s``), so a step
  setpoint on the integrating air channel does not measure the missing reference filter (~27 % overshoot
  of the plain PI) instead of the feedback law. ``feedforward: false`` with ``air_ref_tau_s: 0`` gives the
  plain loops back (docs/control.md "Fair baselines").
* ``lmpc``: offset-free linear MPC (control/lmpc.py), the strongest peer.
* ``nsmpc_nopred``: NSMPC with its predictor removed (the law acts on the delayed measurement; Fig. 3),
  same parameters otherwise (built in ``shsts_rt.control.build_controller``).

SIMC rules (plant-and-control-notes.md sec. 5), tau_c = tau_c_factor x theta:
  first order + delay  k e^{-theta s}/(tau1 s + 1): K_c = tau1 / (k (tau_c + theta)),
                       tau_I = min(tau1, 4 (tau_c + theta))
  integrating + delay  k' e^{-theta s}/s:           K_c = 1 / (k' (tau_c + theta)), tau_I = 4 (tau_c + theta)
theta = delay + T/2 (zero-order hold) + the lags that are not the dominant one (lag model: every lag but
the largest; integrating model: every lag). tau_c is floored at one sample T: SIMC's continuous-time rule
does not hold for a closed loop faster than the sampling (with the Smith predictor theta is only ~0.5 s,
and tau_c = 0.5 s at T = 1 s gave 25 % overshoot on the fuel step). PI in velocity form: clamping the
output is then its own anti-windup, and (re)starting from the actuator's value is bumpless.
"""

from __future__ import annotations

from collections import deque

from .config import ChannelConfig, ControlConfig, ModelConfig
from .nsmpc import PredictedChannel


def simc_pi(
    model: ModelConfig, dt: float, tau_c_factor: float = 1.0, predicted: bool = False
) -> tuple[float, float]:
    """(K_c, tau_I) by SIMC. ``predicted``: the delay is compensated by a Smith predictor."""
    lags = sorted((t for t in model.time_constants_s if t > 0), reverse=True)
    delay = 0.0 if predicted else model.delay_s
    if model.kind == "integrating":
        theta = delay + dt / 2 + sum(lags)
        tau_c = max(tau_c_factor * theta, dt)
        return 1.0 / (model.gain * (tau_c + theta)), 4.0 * (tau_c + theta)
    tau1 = lags[0] if lags else 0.0
    theta = delay + dt / 2 + sum(lags[1:])
    tau_c = max(tau_c_factor * theta, dt)
    kc = tau1 / (model.gain * (tau_c + theta)) if tau1 > 0 else 0.0
    tau_i = min(tau1, 4.0 * (tau_c + theta)) if tau1 > 0 else 0.0
    if kc == 0.0:  # a pure gain: integral-only control, K_I = 1 / (k (tau_c + theta))
        return 0.0, -1.0 / (model.gain * (tau_c + theta))
    return kc, tau_i


class PiChannel(PredictedChannel):
    """Velocity-form PI on the measurement or on the model prediction."""

    def __init__(
        self,
        name: str,
        cfg: ChannelConfig,
        dt: float,
        smith: bool,
        tau_c_factor: float,
        ref_tau_s: float = 0.0,
        ref_delay: int = 0,
        velocity_ff: bool = False,
    ) -> None:
        super().__init__(name, cfg, dt, "model" if smith else "none", ref_tau_s)
        kc, tau_i = simc_pi(cfg.model, dt, tau_c_factor, predicted=smith)
        self.kc = kc
        self.ki = -tau_i if tau_i < 0 else (kc / tau_i if tau_i > 0 else 0.0)  # integral gain, V/(unit s)
        self.e_prev: float | None = None
        self.e = 0.0
        # Two-degree-of-freedom on the delayed measurement (plain PI with a trajectory feed-forward): the
        # feed-forward moves the flow along the reference now, the reading shows it ref_delay ticks later,
        # so the feedback compares the reading with the reference as it was then (without the delay the
        # integral winds up over every trajectory: 14.6 % overshoot on the 0.8 -> 1.0 kg/s air step,
        # against 24 % for the plain loop on a step setpoint)
        self._refs: deque[float] = deque(maxlen=ref_delay + 1)
        # NSMPC's air feed-forward (TwoChannelController, integrating channel): the velocity the reference
        # trajectory asks for, ref_rate / k'; the PI's velocity-form state u excludes it (track subtracts it)
        self.velocity_ff = velocity_ff and cfg.model.kind == "integrating"
        self.ff = 0.0

    def reset(self, y: float, u: float, sp: float) -> None:
        super().reset(y, u, sp)
        self.e_prev = None
        self._refs.clear()
        self.ff = 0.0

    def control(
        self, ref: float, dt: float, lo: float, hi: float, adapt: bool = True, ref_rate: float = 0.0
    ) -> float:
        if self._refs.maxlen and self._refs.maxlen > 1:
            if not self._refs:
                self._refs.extend([self.traj.r if self.traj.r is not None else ref] * self._refs.maxlen)
            self._refs.append(ref)
            ref = self._refs[0]
        e = ref - self.y_hat
        self.e = e
        de = 0.0 if self.e_prev is None else e - self.e_prev
        self.e_prev = e
        if not adapt:
            self.ff = 0.0
            return self.u
        self.ff = ref_rate / self.cfg.model.gain if self.velocity_ff else 0.0
        self.u = self.u + self.kc * de + self.ki * dt * e
        return self.u + self.ff

    def track(self, u: float) -> None:
        self.u = u - self.ff  # velocity form: the next increment starts from what was applied

    def components(self) -> dict[str, float]:
        c = {
            "pred": self.y_hat,
            "ref": self.traj.r if self.traj.r is not None else 0.0,
            "e": self.e,
            "kc": self.kc,
            "ki": self.ki,
            "ff": self.ff,
        }
        c.update(self.predictor.components())
        return c


def pi_channels(cfg: ControlConfig, smith: bool) -> tuple[PiChannel, PiChannel]:
    """The two PI channels. Fair baselines (issue 14): by default the air setpoint goes through the NSMPC
    air channel's reference trajectory (``baselines.air_ref_tau_s`` None -> ``air.ref_tau_s``) with its
    velocity feed-forward (``baselines.feedforward``), so the bench compares the feedback laws, not a
    missing reference filter. The fuel loop is the plain PI as before (NSMPC's fuel has no trajectory;
    its static-inverse feed-forward of the envelope's shift was measured on the baselines and not kept:
    Fig. 6 Smith-PI fuel overshoot 1.18 % against 0, docs/control.md "Fair baselines")."""
    b = cfg.baselines
    air_tau = cfg.air.ref_tau_s if b.air_ref_tau_s is None else b.air_ref_tau_s
    dt = cfg.period_s

    def delay(ch: ChannelConfig, tau: float) -> int:
        # the plain PI on a channel whose trajectory is fed forward (the integrating air) compares the
        # reading with the reference delayed by SIMC's effective dead time theta = delay + T/2 + lags
        # (2 ticks on the air: 0.00 % overshoot; the bare 1 s delay left 4.7 %); the Smith PI acts on the
        # prediction and needs no delay
        ff = b.feedforward and tau > 0 and ch.model.kind == "integrating" and not smith
        return int(round((ch.model.delay_s + sum(ch.model.time_constants_s) + dt / 2) / dt)) if ff else 0

    return (
        PiChannel("fuel", cfg.fuel, dt, smith, b.tau_c_factor),
        PiChannel("air", cfg.air, dt, smith, b.tau_c_factor, air_tau, delay(cfg.air, air_tau), b.feedforward),
    )
