"""The NSMPC channel law (section 3.1): one channel = dead-time predictor + reference trajectory + RBF
sliding mode (:class:`NsmpcChannel`); :class:`PredictedChannel` is the predictor-and-reference part the PI
baselines share (baselines.py). The two channels, coordinator and envelope around them are
:class:`shsts_rt.control.TwoChannelController`.
"""

from __future__ import annotations

import math

from .config import ChannelConfig
from .predictor import (
    make_predictor,
)
from .rbf_smc import RbfSlidingMode


class ReferenceTrajectory:
    """First-order reference r(k+1) = r(k) + (1 - exp(-dt/tau)) (sp - r(k)); tau = 0: r = sp.

    Predictive control's usual reference trajectory: it is how the no-overshoot claim is met on the
    integrating air channel (an integral-type law on a step setpoint overshoots there)."""

    def __init__(self, tau_s: float) -> None:
        self.tau_s = tau_s
        self.r: float | None = None
        self.rate = 0.0

    def reset(self, value: float) -> None:
        self.r = value
        self.rate = 0.0

    def step(self, sp: float, dt: float) -> float:
        if self.r is None or self.tau_s <= 0:
            self.rate = 0.0 if self.r is None else (sp - self.r) / dt if self.tau_s > 0 else 0.0
            self.r = sp
            return sp
        k = 1.0 - math.exp(-dt / self.tau_s)
        new = self.r + k * (sp - self.r)
        self.rate = (new - self.r) / dt
        self.r = new
        return new


class PredictedChannel:
    """What every channel law shares (NSMPC here, the PI baselines in baselines.py): the dead-time
    predictor, the reference trajectory, the prediction y_hat and the last command u."""

    def __init__(
        self,
        name: str,
        cfg: ChannelConfig,
        dt: float,
        predictor: str,
        ref_tau_s: float,
        trend_noise_sigmas: float = 0.0,
    ) -> None:
        self.name = name
        self.cfg = cfg
        p = cfg.predictor
        self.predictor = make_predictor(
            predictor,
            cfg.model,
            dt,
            p.ar_coeffs,
            p.ar_horizon,
            p.trend_gain,
            p.trend_filter,
            p.resid_tau_s,
            trend_noise_sigmas,
        )
        self.traj = ReferenceTrajectory(ref_tau_s)
        self.y_hat = 0.0
        self.u = 0.0

    def reset(self, y: float, u: float, sp: float) -> None:
        self.predictor.reset(y, u)
        self.traj.reset(y if self.traj.tau_s > 0 else sp)
        self.y_hat = y
        self.u = u

    def predict(self, y: float, u_prev: float) -> float:
        self.y_hat = self.predictor.update(y, u_prev)
        return self.y_hat

    def reference(self, sp: float, dt: float) -> float:
        return self.traj.step(sp, dt)


class NsmpcChannel(PredictedChannel):
    """Predictor + RBF sliding-mode law for one channel (eqs 14-28)."""

    def __init__(self, name: str, cfg: ChannelConfig, dt: float, predictor: str | None = None) -> None:
        # the trend's shrinkage within its noise is the NSMPC channel's (ModelPredictor._trend_eff); the PI
        # baselines keep the predictor they were measured with: on smith_pi's faster air loop it turned a
        # campaign draw into a 115 % air overshoot (robustness-seed7 d0160, measured)
        super().__init__(
            name, cfg, dt, predictor or cfg.predictor.kind, cfg.ref_tau_s, cfg.predictor.trend_noise_sigmas
        )
        self.law = RbfSlidingMode(cfg.rbf)
        self.y_hat_prev: float | None = None
        self.gain_ratio = 1.0  # the record's plant gain / the model's (TwoChannelController._adapt_delays)

    def reset(self, y: float, u: float, sp: float) -> None:
        super().reset(y, u, sp)
        self.law.reset(u)
        self.y_hat_prev = None

    def control(
        self, ref: float, dt: float, lo: float, hi: float, adapt: bool = True, ref_rate: float = 0.0
    ) -> float:
        """RBF-SMC on e = (ref - y_hat)/e_scale, de = (ref_rate - dy_hat/dt)/e_scale; the scale follows
        the plant gain the record shows (``gain_ratio``, set by the rig loop), so the loop gain of the law
        stays the one it was tuned for on a rig whose gain differs from the model's."""
        sc = self.cfg.rbf.e_scale * self.gain_ratio
        dy = 0.0 if self.y_hat_prev is None else (self.y_hat - self.y_hat_prev) / dt
        self.y_hat_prev = self.y_hat
        e = (ref - self.y_hat) / sc
        de = (ref_rate - dy) / sc
        return self.law.step(e, de, lo, hi, adapt)

    def track(self, u: float) -> None:
        self.law.track(u)
        self.u = u

    def components(self) -> dict[str, float]:
        c = {"pred": self.y_hat, "ref": self.traj.r if self.traj.r is not None else 0.0}
        c.update(self.law.components())
        c.update(self.predictor.components())
        return c
