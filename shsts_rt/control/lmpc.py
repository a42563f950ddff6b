"""``lmpc``: offset-free linear MPC over both channels, the strongest peer baseline (issue 14).

What a control engineer fields today with standard tools, built on the project's one channel model:

* **Model** per channel: ``ModelConfig`` ZOH-discretised exactly as the predictor does
  (``predictor.discrete_model``), the measurement dead time as a shift register of d = delay/T samples,
  and an input-disturbance state w (V, a random walk) that enters like the command: x+ = A x + B (u + w).
  The input disturbance makes the controller offset-free on both the lag (fuel) and the integrating (air)
  channel, and it is what a +-0.1 V upset (Figs 5, 7, 8) or a gain error at one operating point looks like.
* **Estimator**: a steady-state Kalman filter per channel (``scipy.linalg.solve_discrete_are``):
  measurement noise ``model.noise_sigma``, the disturbance's random-walk step ``lmpc.*_dist_sigma_v``.
* **QP per tick** over both channels at once (decision: the first ``moves`` command increments of each
  channel, held after, and one slack), horizon ``lmpc.horizon`` ticks, on the *actual* (undelayed)
  predicted flows: tracking of each setpoint (relative errors), a move penalty, and, when the setpoints
  are at the AFR and the coordinator is enabled, a penalty on the predicted ratio error, so both flows
  move together. Hard: command range and slew on every move. Soft (one slack, heavy weight): the rich
  limit R_min x fuel <= air on every predicted tick, against the same tick's air and the air the guard
  lets it burn (the rich-command guard below lets the fuel follow the air only one or two ticks late; the
  plan respects that).
  Solver: DAQP (dual active set, ``daqp``); OSQP as an option (``lmpc.solver: osqp``). Both in the
  ``[mpc]`` extra; without it ``build_controller(cfg, "lmpc")`` raises ImportError naming the extra.
* **Safety**, identical to what every two-channel controller gets (TwoChannelController): R_min is
  ``envelope.afr_min`` or, for ``coordinator.hold_after_change_s`` after a setpoint change, the
  leaner setpoint-pair/target ratio (``transient_at_target``); the rich-command guard (:class:`RichGuard`)
  keeps its own estimators of the actual flows, independent of the MPC's filter, and caps the fuel command
  so the fuel one tick ahead stays within what both the present air and the air expected over the next
  period burn (both passes, and the air command floor where the control package has the robust flow
  bounds); a cut it asks for is never slowed by the slew limit. The cap is a bound of the QP's first
  fuel move *and* clips the result after the solve, so a rich command is impossible whatever the solver
  returns (a failed solve holds the commands).
* **Contract** (api.py): ``initialise`` puts the model at rest at the present flows and commands (lag:
  the disturbance absorbs the gain error; integrator: w = -u holds the flow still), so with the
  setpoints at the flows the first output equals the present commands; ``manual`` fixes that channel's
  moves to the operator's value (the other channel plans around it) and the filter keeps running on
  what is applied, so leaving manual is bumpless; ``track`` takes what was really written.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.linalg import solve_discrete_are

from . import limits, predictor
from .api import ControlOutput, Measurements, Setpoints, check_step_inputs, require_finite
from .config import ChannelConfig, ControlConfig, LmpcConfig, ModelConfig
from .limits import clamp, lpm_to_kg_s
from .predictor import ModelPredictor, discrete_model
from .twochannel import MIN_FLOW, RATIO_TOLERANCE  # the same "no ratio" and "at the ratio" rules

MEAS_CLIP = 1.0e4  # L/min or kg/s: the filter never sees more (a float32 register can carry 3e38)
INSTALL_HINT = "pip install 'shsts-rt[mpc]'"


def load_solver(name: str) -> Any:
    """The QP solver module, or ImportError naming the ``[mpc]`` extra."""
    try:
        if name == "osqp":
            import osqp

            return osqp
        import daqp

        return daqp
    except ImportError as exc:
        raise ImportError(
            f"controller 'lmpc' needs the {name} QP solver from the [mpc] extra: {INSTALL_HINT}"
        ) from exc


# ------------------------------------------------------------------------------------------- model
@dataclass
class ChannelModel:
    """Delay-augmented discrete model with an input disturbance: state [x (n), y(k-1..k-d), w]."""

    A: np.ndarray
    B: np.ndarray
    c_meas: np.ndarray  # the flowmeter reading (d ticks late)
    c_act: np.ndarray  # the actual flow now
    n: int  # physical states
    d: int
    kind: str
    gain: float
    K: np.ndarray  # steady-state Kalman (filter) gain

    @property
    def nx(self) -> int:
        return len(self.B)

    def rest(self, y: float, u: float) -> np.ndarray:
        """State at rest with flow y under command u (the disturbance takes up the difference)."""
        x = np.zeros(self.nx)
        if self.kind == "integrating":
            w = -u  # lags at rest: u + w = 0 holds the integrator still
            x[self.n - 1] = y
        else:
            v = y / self.gain  # every lag state settles at u + w; the output is gain x last lag
            w = v - u
            x[: self.n] = v
        x[self.n : self.n + self.d] = y
        x[-1] = w
        return x


def channel_model(model: ModelConfig, dt: float, dist_sigma_v: float, state_frac: float) -> ChannelModel:
    Ad, Bd, C = discrete_model(model, dt)
    n = len(Bd)
    d = int(round(model.delay_s / dt))
    nx = n + d + 1
    A = np.zeros((nx, nx))
    A[:n, :n] = Ad
    A[:n, -1] = Bd  # the input disturbance enters like the command
    if d > 0:
        A[n, :n] = C
        for i in range(1, d):
            A[n + i, n + i - 1] = 1.0
    A[-1, -1] = 1.0
    B = np.zeros(nx)
    B[:n] = Bd
    c_act = np.zeros(nx)
    c_act[:n] = C
    c_meas = c_act.copy() if d == 0 else np.eye(nx)[n + d - 1]
    # Kalman: the disturbance is a random walk of dist_sigma_v per tick; the physical states get a small
    # share of the measurement noise (model error); the shift register is exact
    sigma = max(model.noise_sigma, 1e-6)
    q = np.full(nx, 1e-12 * sigma**2)
    out_idx = n - 1  # the output state (last lag, or the integrator)
    scale = model.gain if model.kind == "lag" else 1.0
    q[:n] += (state_frac * sigma / scale) ** 2
    q[out_idx] += (state_frac * sigma / scale) ** 2
    q[-1] = dist_sigma_v**2
    P = solve_discrete_are(A.T, c_meas[:, None], np.diag(q), np.array([[sigma**2]]))
    K = P @ c_meas / (float(c_meas @ P @ c_meas) + sigma**2)
    return ChannelModel(A, B, c_meas, c_act, n, d, model.kind, model.gain, K)


def prediction(m: ChannelModel, horizon: int, moves: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(Phi, g, Theta): actual flow y(k+j), j = 1..horizon, = Phi x + g u_prev + Theta du, with du the
    first ``moves`` increments of the command (held after the last)."""
    Phi = np.zeros((horizon, m.nx))
    h = np.zeros(horizon)  # h[k] = c A^k B: the actual flow k + 1 ticks after a unit command pulse
    Ak = np.eye(m.nx)
    for k in range(horizon):
        h[k] = float(m.c_act @ Ak @ m.B)
        Ak = m.A @ Ak
        Phi[k] = m.c_act @ Ak  # c A^(k+1)
    S = np.concatenate([[0.0], np.cumsum(h)])  # S[k]: step response after k ticks
    g = S[1 : horizon + 1].copy()
    Theta = np.zeros((horizon, moves))
    for j in range(1, horizon + 1):
        for lm in range(min(moves, j)):
            Theta[j - 1, lm] = S[j - lm]
    return Phi, g, Theta


# -------------------------------------------------------------------------------------------- QP
def _solve(
    solver: Any,
    name: str,
    H: np.ndarray,
    f: np.ndarray,
    A: np.ndarray,
    bu: np.ndarray,
    bl: np.ndarray,
    sense: np.ndarray,
) -> tuple[np.ndarray | None, int]:
    """min 1/2 z'Hz + f'z s.t. bl <= [z; A z] <= bu (the first len(z) bounds simple). (z, iterations)."""
    if name == "osqp":
        from scipy import sparse

        nz = len(f)
        P = sparse.csc_matrix(np.triu(H))
        Afull = sparse.csc_matrix(np.vstack([np.eye(nz), A]))
        prob = solver.OSQP()
        prob.setup(
            P, f, Afull, bl, bu, verbose=False, eps_abs=1e-5, eps_rel=1e-5, max_iter=20000, polishing=True
        )
        res = prob.solve(raise_error=False)  # a failed solve is a status here (None below), not an exception
        if res.info.status_val not in (1, 2):  # solved, solved inaccurate
            return None, int(res.info.iter)
        return np.asarray(res.x, dtype=float), int(res.info.iter)
    x, _fval, flag, info = solver.solve(H, f, A, bu, bl, sense)
    if flag < 1:
        return None, int(info.get("iterations", 0))
    return np.asarray(x, dtype=float), int(info.get("iterations", 0))


class RichGuard:
    """The rig's rich-command guard exactly as TwoChannelController keeps it, with its own estimators of the
    actual flows (independent of the MPC's filter, so the MPC cannot weaken it).

    Two implementations of the same contract, whichever the control package has: the robust flow bounds
    (``predictor.FlowBounds``: an upper bound of the fuel and a lower bound of the air for every plant of
    ``envelope.*_gain_factors`` / ``*_delay_margin_s``, the guard at ``afr_min``, plus the air command
    floor) or the Smith-form estimates with ``limits.fuel_cmd_cap`` (the guard at the tick's R_min,
    capped by the smaller of the air reading and its estimate). ``air_lag`` is how many ticks the fuel
    trails the actual air under it (the QP plans with it): 1 with the bounds (the air's lower bound now),
    2 with the reading (1 s late)."""

    def __init__(self, cfg: ControlConfig) -> None:
        self.cfg = cfg
        env, dt = cfg.envelope, cfg.period_s
        bounds = getattr(predictor, "FlowBounds", None)
        self.robust = bounds is not None and hasattr(env, "fuel_gain_factors")
        if self.robust:
            assert bounds is not None
            e: Any = env
            self._fb = bounds(cfg.fuel.model, dt, e.fuel_gain_factors, e.fuel_delay_margin_s)
            self._ab = bounds(cfg.air.model, dt, e.air_gain_factors, e.air_delay_margin_s)
        else:
            self._fp = ModelPredictor(cfg.fuel.model, dt)
            self._ap = ModelPredictor(cfg.air.model, dt, trend_gain=1.0, trend_filter=0.6)
        self.air_lag = 1 if self.robust else 2
        self.fuel_hi = 0.0  # the actual fuel flow now the guard assumes (upper bound / estimate), L/min
        self.air_lo = 0.0  # the actual air flow now the guard lets the fuel burn (lower bound), kg/s

    def reset(self, meas: Measurements, uf: float, ua: float) -> None:
        if self.robust:
            self._fb.reset(meas.fuel_lpm, uf)
            self._ab.reset(meas.air_kg_s, ua)
            self.fuel_hi, self.air_lo = self._fb.upper, self._ab.guard_lower
        else:
            self._fp.reset(meas.fuel_lpm, uf)
            self._ap.reset(meas.air_kg_s, ua)
            self.fuel_hi, self.air_lo = meas.fuel_lpm, meas.air_kg_s

    def update(self, meas: Measurements, uf_prev: float, ua_prev: float) -> None:
        if self.robust:
            self.fuel_hi = self._fb.update(meas.fuel_lpm, uf_prev)[1]
            self._ab.update(meas.air_kg_s, ua_prev)
            self.air_lo = self._ab.guard_lower  # (its share of a lean upset's rate: FlowBounds._end_share)
        else:
            self.fuel_hi = self._fp.update(meas.fuel_lpm, uf_prev)
            self.air_lo = min(meas.air_kg_s, self._ap.update(meas.air_kg_s, ua_prev))

    def _cap(self, uf0: float, air: float, r_min: float) -> float:
        env = self.cfg.envelope
        if self.robust:
            return float(self._fb.max_command(getattr(limits, "fuel_limit_lpm")(env, air)))  # noqa: B009
        cap_fn = getattr(limits, "fuel_cmd_cap")  # noqa: B009 (either API: see the class doc)
        return float(cap_fn(env, uf0, self.fuel_hi, air, self.cfg.fuel.model.gain, afr_min=r_min))

    def r_guard(self, r_min: float) -> float:
        """The R_min the guard holds the fuel to: afr_min with the bounds (TwoChannelController: the head-room
        to the transient's target ratio absorbs the bounds' conservatism), the tick's R_min without."""
        return self.cfg.envelope.afr_min if self.robust else r_min

    def cap_now(self, uf0: float, r_min: float) -> float:
        """First pass: the highest fuel command whose flow one period ahead the present air burns."""
        return self._cap(uf0, self.air_lo, r_min)

    def cap_next(self, uf0: float, ua: float, r_min: float) -> float:
        """Second pass: ... the air expected over the next period under the command ``ua`` burns."""
        if self.robust:
            return self._cap(uf0, float(self._ab.next_lower(ua, guard=True)), r_min)
        return self._cap(uf0, self.air_lo + self._ap.next_delta(ua), r_min)

    def air_floor(self, uf: float) -> float:
        """The lowest air command whose flow one period ahead still burns the fuel ``uf`` makes at
        afr_min (the bounds' air command floor; -inf without the bounds, as TwoChannelController had none)."""
        if not self.robust:
            return -math.inf
        env = self.cfg.envelope
        need = lpm_to_kg_s(max(float(self._fb.next_upper(uf)), 0.0), env.fuel_density_kg_per_l) * env.afr_min
        return float(self._ab.min_command(need))


class LinearMpc:
    """Both channels in one offset-free linear MPC: a RigController (api.py)."""

    def __init__(self, name: str, cfg: ControlConfig) -> None:
        self.name = name
        self.cfg = cfg
        lc: LmpcConfig = cfg.lmpc
        self.lc = lc
        self._solver = load_solver(lc.solver)
        dt = cfg.period_s
        self.dt = dt
        self.m = {
            "fuel": channel_model(cfg.fuel.model, dt, lc.fuel_dist_sigma_v, lc.state_sigma_frac),
            "air": channel_model(cfg.air.model, dt, lc.air_dist_sigma_v, lc.state_sigma_frac),
        }
        N, M = lc.horizon, lc.moves
        self.N, self.M = N, M
        self.pred = {ch: prediction(self.m[ch], N, M) for ch in ("fuel", "air")}
        nz = 2 * M + 1
        self.nz = nz
        Tf = np.zeros((N, nz))
        Ta = np.zeros((N, nz))
        Tf[:, :M] = self.pred["fuel"][2]
        Ta[:, M : 2 * M] = self.pred["air"][2]
        self.Tf, self.Ta = Tf, Ta
        self._gram = {"ff": Tf.T @ Tf, "aa": Ta.T @ Ta, "fa": Tf.T @ Ta}
        # range rows: u_prev + cumulative increments within [u_min, u_max], per channel
        L = np.tril(np.ones((M, M)))
        self.R_range = np.zeros((2 * M, nz))
        self.R_range[:M, :M] = L
        self.R_range[M:, M : 2 * M] = L
        self.rho = cfg.envelope.fuel_density_kg_per_l
        self.guard = RichGuard(cfg)
        self.x = {ch: np.zeros(self.m[ch].nx) for ch in ("fuel", "air")}
        self.u_prev = {"fuel": 0.0, "air": 0.0}
        self.last_out = {"fuel": 0.0, "air": 0.0}
        self._sp_last: tuple[float, float, float] | None = None
        self._sp_age_s = 0.0
        self._last: dict[str, float] = {}
        self.initialised = False

    # ------------------------------------------------------------------------------------- lifecycle
    def initialise(self, sp: Setpoints, meas: Measurements, fuel_cmd_v: float, air_cmd_v: float) -> None:
        check_step_inputs(sp, meas, 1.0)
        require_finite(fuel_cmd_v=fuel_cmd_v, air_cmd_v=air_cmd_v)
        yf, ya = _clip(meas.fuel_lpm), _clip(meas.air_kg_s)
        self.x = {"fuel": self.m["fuel"].rest(yf, fuel_cmd_v), "air": self.m["air"].rest(ya, air_cmd_v)}
        self.u_prev = {"fuel": float(fuel_cmd_v), "air": float(air_cmd_v)}
        self.last_out = dict(self.u_prev)
        self.guard.reset(meas, fuel_cmd_v, air_cmd_v)
        self._sp_last = (sp.fuel_lpm, sp.air_kg_s, sp.afr)
        self._sp_age_s = 0.0
        self.initialised = True

    def track(self, fuel_cmd_v: float, air_cmd_v: float) -> None:
        require_finite(fuel_cmd_v=fuel_cmd_v, air_cmd_v=air_cmd_v)
        for ch, u in (("fuel", fuel_cmd_v), ("air", air_cmd_v)):
            if u != self.last_out[ch]:
                self.u_prev[ch] = float(u)
                self.last_out[ch] = float(u)

    # ------------------------------------------------------------------------------------------ step
    def _r_min(self, sp: Setpoints, dt: float) -> float:
        """R_min of this tick, as TwoChannelController._transient_afr_min (one envelope, every controller)."""
        key = (sp.fuel_lpm, sp.air_kg_s, sp.afr)
        if key != self._sp_last:
            self._sp_last = key
            self._sp_age_s = 0.0
        else:
            self._sp_age_s += dt
        env = self.cfg.envelope
        transient = self._sp_age_s < self.cfg.coordinator.hold_after_change_s
        if not env.transient_at_target or not transient or sp.fuel_lpm < MIN_FLOW or sp.air_kg_s < MIN_FLOW:
            return env.afr_min
        pair = sp.air_kg_s / lpm_to_kg_s(sp.fuel_lpm, self.rho)
        return max(env.afr_min, min(sp.afr, pair))

    def _at_ratio(self, sp: Setpoints) -> bool:
        if not self.cfg.coordinator.enabled or sp.fuel_lpm < MIN_FLOW or sp.air_kg_s < MIN_FLOW:
            return False
        ratio = sp.air_kg_s / (lpm_to_kg_s(sp.fuel_lpm, self.rho) * sp.afr)
        return abs(ratio - 1.0) <= RATIO_TOLERANCE

    def step(
        self, sp: Setpoints, meas: Measurements, dt: float, manual: dict[str, float] | None = None
    ) -> ControlOutput:
        manual = check_step_inputs(sp, meas, dt, manual)
        if not self.initialised:
            self.initialise(sp, meas, self.u_prev["fuel"], self.u_prev["air"])
        cf: ChannelConfig = self.cfg.fuel
        ca: ChannelConfig = self.cfg.air
        env = self.cfg.envelope
        limited: list[str] = []

        # 1 estimate: the Kalman filter with the command applied over the last period
        for ch, y in (("fuel", meas.fuel_lpm), ("air", meas.air_kg_s)):
            m = self.m[ch]
            xp = m.A @ self.x[ch] + m.B * self.u_prev[ch]
            self.x[ch] = xp + m.K * (_clip(y) - float(m.c_meas @ xp))
        self.guard.update(meas, self.u_prev["fuel"], self.u_prev["air"])
        r_min = self._r_min(sp, dt)
        coord = self._at_ratio(sp) and not manual

        # 2 the rich-command guard's first pass: a bound on the first fuel move
        uf0, ua0 = self.u_prev["fuel"], self.u_prev["air"]
        guard = self.guard
        air_lo = guard.air_lo
        cap1 = cf.u_max_v
        if env.rich_cmd_guard:
            cap1 = max(cf.u_min_v, guard.cap_now(uf0, r_min))

        # 3 the QP
        z, iters = self._qp(sp, r_min, coord, manual, cap1, air_lo)
        if z is None:
            limited.append("lmpc.qp_fallback")  # hold the commands; the clamps and the guard still act
            z = np.zeros(self.nz)
        M = self.M
        u_f = uf0 + float(z[0])
        u_a = ua0 + float(z[M])
        slack = float(z[-1])
        if slack > 1e-6:
            limited.append("lmpc.afr_soft")

        # 4 limits: range and slew (exact, whatever the solver's tolerance), the guard in
        # TwoChannelController's order: fuel within the first pass, the air above its floor for that fuel,
        # the fuel within the second pass for that air
        if "fuel" in manual:
            u_f = float(manual["fuel"])
            limited.append("fuel.manual")
        else:
            hi_f = min(cf.u_max_v, uf0 + cf.rate_v_per_s * dt)
            lo_f = max(cf.u_min_v, uf0 - cf.rate_v_per_s * dt)
            if u_f > min(hi_f, cap1) - 1e-7 and cap1 < hi_f:
                limited.append("env.fuel_cmd")
            elif abs(u_f - uf0) > 1e-7 and (u_f >= hi_f - 1e-7 or u_f <= lo_f + 1e-7):
                at_hi = u_f >= hi_f - 1e-7
                slew = (hi_f < cf.u_max_v) if at_hi else (lo_f > cf.u_min_v)
                limited.append("fuel.rate" if slew else "fuel.range")
            lo_f = min(lo_f, cap1)  # a cut the guard asks for is never slowed by the slew limit
            u_f = clamp(u_f, lo_f, min(hi_f, cap1))
        if "air" in manual:
            u_a = float(manual["air"])
            limited.append("air.manual")
        else:
            lo_a = max(ca.u_min_v, ua0 - ca.rate_v_per_s * dt)
            hi_a = min(ca.u_max_v, ua0 + ca.rate_v_per_s * dt)
            if abs(u_a - ua0) > 1e-7 and (u_a >= hi_a - 1e-7 or u_a <= lo_a + 1e-7):
                at_hi = u_a >= hi_a - 1e-7
                slew = (hi_a < ca.u_max_v) if at_hi else (lo_a > ca.u_min_v)
                limited.append("air.rate" if slew else "air.range")
            if env.rich_cmd_guard and "fuel" not in manual:
                floor = guard.air_floor(u_f)
                if floor > lo_a:
                    lo_a = min(floor, hi_a)
                    if u_a < lo_a:
                        limited.append("env.air_cmd")
            u_a = clamp(u_a, lo_a, hi_a)
        if env.rich_cmd_guard and "fuel" not in manual:
            cap2 = max(cf.u_min_v, guard.cap_next(uf0, u_a, r_min))
            if u_f > cap2:
                u_f = cap2
                if "env.fuel_cmd" not in limited:
                    limited.append("env.fuel_cmd")
            if u_f < uf0 - cf.rate_v_per_s * dt - 1e-9 and "env.fuel_cmd" not in limited:
                limited.append("env.fuel_cmd")
        self.u_prev = {"fuel": u_f, "air": u_a}
        self.last_out = dict(self.u_prev)

        comps = {
            "fuel.pred": float(self.m["fuel"].c_act @ self.x["fuel"]),
            "fuel.dist": float(self.x["fuel"][-1]),
            "fuel.ref": sp.fuel_lpm,
            "air.pred": float(self.m["air"].c_act @ self.x["air"]),
            "air.dist": float(self.x["air"][-1]),
            "air.ref": sp.air_kg_s,
            "lmpc.slack": slack,
            "lmpc.iters": float(iters),
            "coord.on": 1.0 if coord else 0.0,
            "env.r_min": r_min,
            "env.fuel_cap_v": cap1,
            "env.fuel_hi": guard.fuel_hi,
            "env.air_lo": guard.air_lo,
        }
        comps = {k: (v if math.isfinite(v) else 0.0) for k, v in comps.items()}
        self._last = comps
        return ControlOutput(u_f, u_a, comps, tuple(dict.fromkeys(limited)))

    def _qp(
        self, sp: Setpoints, r_min: float, coord: bool, manual: dict[str, float], cap1: float, air_lo: float
    ) -> tuple[np.ndarray | None, int]:
        lc, cf, ca, dt = self.lc, self.cfg.fuel, self.cfg.air, self.dt
        N, M, nz = self.N, self.M, self.nz
        uf0, ua0 = self.u_prev["fuel"], self.u_prev["air"]
        Phf, gf, _ = self.pred["fuel"]
        Pha, ga, _ = self.pred["air"]
        pf = Phf @ self.x["fuel"] + gf * uf0  # free responses (commands held)
        pa = Pha @ self.x["air"] + ga * ua0
        ya_now = float(self.m["air"].c_act @ self.x["air"])
        sf = max(sp.fuel_lpm, lc.fuel_scale_lpm)
        sa = max(sp.air_kg_s, lc.air_scale_kg_s)
        wf, wa = lc.q_fuel / sf**2, lc.q_air / sa**2
        yf_now = float(self.m["fuel"].c_act @ self.x["fuel"])
        rf_traj = _trajectory(sp.fuel_lpm, yf_now, lc.fuel_ref_tau_s, dt, N)
        ra_traj = _trajectory(sp.air_kg_s, ya_now, lc.air_ref_tau_s, dt, N)
        G = self._gram
        H = wf * G["ff"] + wa * G["aa"]
        f = wf * (self.Tf.T @ (pf - rf_traj)) + wa * (self.Ta.T @ (pa - ra_traj))
        if coord:
            k = sp.air_kg_s / sp.fuel_lpm  # the setpoint pair's own ratio: no conflict with tracking
            wr = lc.q_ratio / sa**2
            H = H + wr * (G["aa"] - k * (G["fa"] + G["fa"].T) + k * k * G["ff"])
            D = self.Ta - k * self.Tf
            f = f + wr * (D.T @ (pa - k * pf))
        mv = np.zeros(nz)
        mv[:M] = lc.r_fuel * (cf.model.gain / sf) ** 2
        mv[M : 2 * M] = lc.r_air * (ca.model.gain * dt / sa) ** 2
        mv[-1] = lc.slack_weight
        H = 2.0 * (H + np.diag(mv))
        f = 2.0 * f
        f[-1] = lc.slack_weight  # exact penalty: small violations are not cheap
        # simple bounds: slew on every move, the guard's cap on the first fuel move, slack >= 0
        rf, ra = cf.rate_v_per_s * dt, ca.rate_v_per_s * dt
        lb = np.concatenate([np.full(M, -rf), np.full(M, -ra), [0.0]])
        ub = np.concatenate([np.full(M, rf), np.full(M, ra), [1e6]])
        ub[0] = min(ub[0], cap1 - uf0)
        lb[0] = min(lb[0], ub[0])
        sense = np.zeros(nz + 2 * M, dtype=np.int32)  # the soft rows are appended below
        for i, (ch, u0) in enumerate((("fuel", uf0), ("air", ua0))):
            if ch in manual:
                lb[i * M : (i + 1) * M] = 0.0
                ub[i * M : (i + 1) * M] = 0.0
                lb[i * M] = ub[i * M] = float(manual[ch]) - u0
                sense[i * M : (i + 1) * M] = 5  # equality
        # range rows (relaxed where the present command is already outside, e.g. after manual)
        lo_r = np.concatenate([np.full(M, cf.u_min_v - uf0), np.full(M, ca.u_min_v - ua0)])
        hi_r = np.concatenate([np.full(M, cf.u_max_v - uf0), np.full(M, ca.u_max_v - ua0)])
        lo_r = np.minimum(lo_r, 0.0)
        hi_r = np.maximum(hi_r, 0.0)
        for i, ch in enumerate(("fuel", "air")):
            if ch in manual:
                lo_r[i * M : (i + 1) * M] = -1e6
                hi_r[i * M : (i + 1) * M] = 1e6
        # soft rich limit on every predicted tick: r_min x fuel_kg(j) - air(j) <= s, and the guard's limit
        # against the air it lets the fuel burn: the air ``air_lag`` ticks earlier at the guard's R_min
        # (RichGuard; for j <= lag the guard's air now, then the estimated actual air now)
        c = r_min * self.rho / 60.0
        es = np.zeros(nz)
        es[-1] = 1.0
        rows = [c * self.Tf - self.Ta - es]
        rhs = [-(c * pf - pa)]
        c = self.guard.r_guard(r_min) * self.rho / 60.0
        lag = self.guard.air_lag
        pa_lag = np.concatenate([[air_lo], [ya_now] * (lag - 1), pa[:-lag]])
        Ta_lag = np.zeros_like(self.Ta)
        Ta_lag[lag:] = self.Ta[:-lag]
        rows.append(c * self.Tf - Ta_lag - es)
        rhs.append(-(c * pf - pa_lag))
        A = np.vstack([self.R_range, *rows])
        bu = np.concatenate([ub, hi_r, *rhs])
        bl = np.concatenate([lb, lo_r, np.full(len(rows) * N, -1e30)])
        sense = np.concatenate([sense, np.zeros(len(bu) - len(sense), dtype=np.int32)])
        if not (np.all(np.isfinite(H)) and np.all(np.isfinite(f)) and np.all(np.isfinite(bu))):
            return None, 0
        z, iters = _solve(self._solver, self.lc.solver, H, f, A, bu, bl, sense)
        if z is None or not np.all(np.isfinite(z)):
            return None, iters
        return z, iters

    def components(self) -> dict[str, float]:
        return dict(self._last)


def _trajectory(sp: float, y_now: float, tau_s: float, dt: float, n: int) -> np.ndarray:
    """Predictive control's reference trajectory r(k+j), j = 1..n, from the estimated flow to sp."""
    if tau_s <= 0:
        return np.full(n, sp)
    return sp - np.exp(-dt / tau_s * np.arange(1, n + 1)) * (sp - y_now)


def _clip(y: float) -> float:
    return min(max(float(y), -MEAS_CLIP), MEAS_CLIP)
