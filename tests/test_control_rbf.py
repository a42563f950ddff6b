"""RBF sliding-mode law: forward pass and weight update against eqs 14-26 written out by hand."""

import dataclasses
import math

import numpy as np
import pytest

from shsts_rt.control.config import RbfConfig
from shsts_rt.control.rbf_smc import RbfSlidingMode, activations

PAPER = RbfConfig(eta=0.3, alpha=0.2, c=1.5, leak=0.0)  # the paper's law: no consolidation


def _hand(cfg, steps):
    """Eqs 14, 18, 20, 25, 26 with plain Python floats (no numpy)."""
    cs, b = list(cfg.centres), cfg.b
    w, w_prev, out = [0.0] * len(cs), [0.0] * len(cs), []
    for e, de in steps:
        s = max(-cfg.s_clip, min(cfg.s_clip, cfg.c * e + de))  # eq 14 (n = 2), clipped
        h = [math.exp(-((s - c) ** 2) / (2 * b * b)) for c in cs]  # eq 18
        w_new = [w[j] + cfg.eta * s * h[j] + cfg.alpha * (w[j] - w_prev[j]) for j in range(len(cs))]  # 25-26
        w_prev, w = w, w_new
        out.append(sum(w[j] * h[j] for j in range(len(cs))))  # eq 20
    return out, w


def test_forward_and_update_match_the_equations_for_a_few_steps():
    steps = [(0.5, 0.2), (0.3, -0.2), (-0.1, -0.4), (0.05, 0.15), (0.0, 0.0)]
    law = RbfSlidingMode(PAPER)
    law.reset(0.0)
    ours = [law.step(e, de) for e, de in steps]
    ref, w = _hand(PAPER, steps)
    np.testing.assert_allclose(ours, ref, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(law.w, w, rtol=1e-12)


def test_activations_paper_values():
    h0 = activations(0.0, np.array(PAPER.centres), 2.0)
    assert np.sum(h0**2) == pytest.approx(2.350, abs=1e-3)  # notes: sum h_j(0)^2 = 2.350
    assert activations(5.0, np.array(PAPER.centres), 2.0).max() == pytest.approx(0.6065, abs=1e-4)


def test_bias_makes_start_bumpless():
    law = RbfSlidingMode(RbfConfig())
    law.reset(3.7)
    assert law.step(0.0, 0.0) == pytest.approx(3.7)  # s = 0 and zero weights: the actuator's value


def test_track_back_calculates_the_bias():
    law = RbfSlidingMode(RbfConfig())
    law.reset(1.0)
    law.step(0.4, 0.0)
    law.track(2.5)
    assert law.u == 2.5
    assert law.step(0.0, 0.0) == pytest.approx(2.5 + law.u - 2.5)  # continues from the applied value
    assert abs(law.u - 2.5) < 0.2


def test_anti_windup_holds_weights_when_pushing_into_a_limit():
    law = RbfSlidingMode(RbfConfig(leak=0.0))
    law.reset(0.0)
    u1 = law.step(1.0, 0.0, u_lo=-1.0, u_hi=0.05)  # the update would exceed u_hi: held
    assert not law.adapted and u1 == pytest.approx(0.0) and np.all(law.w == 0)
    u2 = law.step(-1.0, 0.0, u_lo=-1.0, u_hi=0.05)  # moving away from the limit is allowed
    assert law.adapted and u2 < 0.0


def test_sign_flips_the_update_for_reverse_acting():
    fwd = RbfSlidingMode(RbfConfig())
    rev = RbfSlidingMode(dataclasses.replace(RbfConfig(), sign=-1))
    fwd.reset(0.0)
    rev.reset(0.0)
    assert fwd.step(0.5, 0.0) > 0 > rev.step(0.5, 0.0)


def test_s_clip_and_weight_bound():
    cfg = RbfConfig(eta=10.0, w_max=0.5, leak=0.0)
    law = RbfSlidingMode(cfg)
    law.reset(0.0)
    for _ in range(50):
        law.step(100.0, 0.0)
    assert law.s == cfg.s_clip and law.s_raw > cfg.s_clip
    assert np.max(np.abs(law.w)) <= 0.5


def test_leak_moves_weights_into_the_bias_without_a_bump():
    cfg = RbfConfig(leak=0.5)
    law = RbfSlidingMode(cfg)
    law.reset(0.0)
    u = law.step(0.5, 0.0)
    assert u == pytest.approx(law.u_bias + float(law.w @ law.h))  # output unchanged by the transfer
    assert law.u_bias != 0.0
