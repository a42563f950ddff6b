"""RBF neural sliding-mode controller (paper eqs 14-26) with the engineering guards a rig needs.

Symbols (units)
---------------
r, y_hat    reference and predicted output (channel unit: L/min or kg/s)
e           normalised error (r - y_hat) / e_scale (1)                                      (eq 15)
de          its rate, -(d y_hat/dt) / e_scale plus the reference trajectory's rate (1/s)     (eq 16)
s           sliding variable s = c e + de (1/s), n = 2                                      (eq 14)
c_j, b      RBF centres and width (1)                                                        (eq 18)
h_j         Gaussian activation exp(-(s - c_j)^2 / (2 b^2))                                  (eq 18)
w_j         output weights (V)                                                              (eq 19)
u           command u = u_bias + sum_j w_j h_j (V)                                           (eq 20)
eta, alpha  learning rate and momentum (inertia) coefficient                                 (eq 26)

Weight law: E = s s' (eq 21), dE/du = -s (eq 23, plant gain > 0), so dw_j = sign * s h_j (eq 25) and
w(t) = w(t-1) + eta dw + alpha (w(t-1) - w(t-2)) (eq 26). Near s = 0 that is an integral action on s,
i.e. a PI on e with K_p,eq = eta sum h_j(0)^2 / ((1 - alpha) e_scale) and tau_I,eq = 1 / c.

Engineering the paper omits (each tested in tests/test_control_rbf.py):

* ``e_scale`` normalises e and ``s_clip`` saturates s at the outer centre, so s never leaves the support
  of the Gaussians (outside it the output would collapse towards u_bias whatever the weights).
* derivative on the prediction, not on the error: for a step setpoint dr/dt is an impulse (eq 16 would
  kick the weights); the reference trajectory's own rate is kept, so tracking a ramp stays exact.
* ``u_bias``: the output of a bias neuron with a constant activation, set on (re)start and on every
  tracked difference, so start-up and auto/manual transfer are bumpless (u = the actuator's value).
* anti-windup: no weight update that would drive u further into an active limit (conditional
  integration), plus back-calculation: when the applied command differs from u, u_bias absorbs it.
* weight bound |w_j| <= w_max; ``sign`` = -1 for a reverse-acting actuator (dE/du = +s).
"""

from __future__ import annotations

import math

import numpy as np

from .config import RbfConfig


def activations(s: float, centres: np.ndarray, b: float) -> np.ndarray:
    """h_j = exp(-(s - c_j)^2 / (2 b^2)) (eq 18 with a scalar input s, eq 20)."""
    return np.exp(-((s - centres) ** 2) / (2.0 * b * b))


def rbf_output(w: np.ndarray, h: np.ndarray) -> float:
    """sum_j w_j h_j (eq 19)."""
    return float(np.dot(w, h))


def weight_update(
    w: np.ndarray, w_prev: np.ndarray, s: float, h: np.ndarray, eta: float, alpha: float, sign: int = 1
) -> np.ndarray:
    """Eqs 25-26: w(t) = w(t-1) + eta sign s h + alpha (w(t-1) - w(t-2))."""
    return w + eta * sign * s * h + alpha * (w - w_prev)


class RbfSlidingMode:
    """One channel's RBF sliding-mode law. Pure: ``step`` gets the normalised quantities and dt."""

    def __init__(self, cfg: RbfConfig) -> None:
        self.cfg = cfg
        self.centres = np.asarray(cfg.centres, dtype=float)
        self.w = np.zeros(len(self.centres))
        self.w_prev = np.zeros(len(self.centres))
        self.u_bias = 0.0
        self.s = 0.0
        self.s_raw = 0.0
        self.e = 0.0
        self.h = activations(0.0, self.centres, cfg.b)
        self.u = 0.0
        self.adapted = True

    # ---------------------------------------------------------------------------------- lifecycle
    def reset(self, u_now: float) -> None:
        """Bumpless (re)start: weights zero, u_bias = the actuator's present command."""
        self.w[:] = 0.0
        self.w_prev[:] = 0.0
        self.u_bias = float(u_now)
        self.u = float(u_now)
        self.s = self.s_raw = self.e = 0.0
        self.h = activations(0.0, self.centres, self.cfg.b)

    def shift(self, du: float) -> None:
        """Move the output by du now and keep it (the bias neuron takes it): a feed-forward step the law's
        integral then holds as its own."""
        self.u_bias += float(du)
        self.u += float(du)

    def track(self, u_applied: float) -> None:
        """Back-calculation: make the internal output equal the command actually applied."""
        self.u_bias += float(u_applied) - self.u
        self.u = float(u_applied)

    # ---------------------------------------------------------------------------------------- step
    def sliding_variable(self, e: float, de: float) -> float:
        """s = c e + de (eq 14 with n = 2), clipped to +-s_clip (inside the RBF support)."""
        self.s_raw = self.cfg.c * e + de
        return max(-self.cfg.s_clip, min(self.cfg.s_clip, self.s_raw))

    def step(
        self, e: float, de: float, u_lo: float = -math.inf, u_hi: float = math.inf, adapt: bool = True
    ) -> float:
        """One period: s from (e, de), weight update (eqs 25-26, guarded), output (eq 20 + bias).

        ``u_lo``/``u_hi`` are the limits the output will be held to (range, slew, envelope): an update
        that would push u further past one of them is skipped (anti-windup).
        """
        cfg = self.cfg
        self.e = e
        s = self.sliding_variable(e, de)
        self.s = s
        h = activations(s, self.centres, cfg.b)
        self.h = h
        w_new = weight_update(self.w, self.w_prev, s, h, cfg.eta, cfg.alpha, cfg.sign)
        np.clip(w_new, -cfg.w_max, cfg.w_max, out=w_new)
        u_new = self.u_bias + rbf_output(w_new, h)
        u_keep = self.u_bias + rbf_output(self.w, h)
        self.adapted = adapt
        if adapt and ((u_new > u_hi and u_new > u_keep) or (u_new < u_lo and u_new < u_keep)):
            self.adapted = False  # the update would wind further into a limit: hold the weights
        if self.adapted:
            self.w_prev = self.w
            self.w = w_new
            self.u = u_new
            if cfg.leak > 0:
                # consolidation: move a share of the weights into the bias neuron without changing the
                # output now (u_bias takes what those weights give at the present s)
                moved = cfg.leak * self.w
                self.u_bias += rbf_output(moved, h)
                self.w = self.w - moved
                self.w_prev = self.w_prev - moved
        else:
            self.w_prev = self.w.copy()  # no momentum carried across a frozen step
            self.u = u_keep
        return self.u

    def components(self) -> dict[str, float]:
        return {"s": self.s, "e": self.e, "wsum": float(np.sum(self.w)), "bias": self.u_bias}
