"""NSMPC: one channel = dead-time predictor + RBF sliding mode; the rig = two channels + coordinator +
safety envelope behind the RigController contract (api.py).

One tick of :class:`RigLoop` (all controllers share it; only the channel laws differ):

1. guard: every input finite (InputError otherwise), setpoints >= 0, AFR > 0, dt > 0
2. predict: each channel's predictor takes its measurement and the command applied over the last period
3. demands: the operator's setpoints (``ratio`` mode: air demand = fuel demand x AFR, the ratio station)
   through each channel's reference trajectory r_i
4. coordinate (coordinated mode only, see below): relative corrections corr_f, corr_a of the references
5. envelope: cross-limiting selects on the references with the *measured* flows
6. control: each channel's law -> command; fuel also gets the static feed-forward (ref - r)/gain of its
   correction, so following the air does not wait for the loop's integral action
7. limits: slew, range, rich-command guard; each that acts is named in ``limited``
8. the channels are told the applied commands (anti-windup, bumpless)

Coordinated mode (decision; the paper does not say how two operator setpoints and a ratio combine): the
coordinator runs when both setpoints are positive and their ratio is the target AFR within
``ratio_tolerance`` (the paper's 0.068 kg/s = 5.23 L/min and 1.0 kg/s at 14.7). Each channel then tracks
its own setpoint and the coordinator corrects both references so each flow follows the other's upset.
With setpoints not in the ratio (a single-channel test, light-off) there is no ratio to hold: the channels
run independently, always inside the envelope.
"""

from __future__ import annotations

import math
from typing import Literal

from .api import ControlOutput, InputError, Measurements, Setpoints, require_finite
from .config import ChannelConfig, ControlConfig
from .coupling import FuzzyPiCoordinator
from .limits import clamp, cross_limit, fuel_cmd_cap, lpm_to_kg_s
from .predictor import make_predictor
from .rbf_smc import RbfSlidingMode

RATIO_TOLERANCE = 0.10  # |sp_air / (sp_fuel_kg * AFR) - 1| below which the coordinated mode is on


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


class NsmpcChannel:
    """Predictor + RBF sliding-mode law for one channel (eqs 14-28)."""

    def __init__(self, name: str, cfg: ChannelConfig, dt: float, predictor: str | None = None) -> None:
        self.name = name
        self.cfg = cfg
        p = cfg.predictor
        self.predictor = make_predictor(predictor or p.kind, cfg.model, dt, p.ar_coeffs, p.ar_horizon,
                                        p.trend_gain, p.trend_filter)
        self.law = RbfSlidingMode(cfg.rbf)
        self.traj = ReferenceTrajectory(cfg.ref_tau_s)
        self.y_hat = 0.0
        self.y_hat_prev: float | None = None
        self.u = 0.0

    def reset(self, y: float, u: float, sp: float) -> None:
        self.predictor.reset(y, u) if hasattr(self.predictor, "steady_state") else self.predictor.reset(y)
        self.law.reset(u)
        self.traj.reset(y if self.cfg.ref_tau_s > 0 else sp)
        self.y_hat = y
        self.y_hat_prev = None
        self.u = u

    def predict(self, y: float, u_prev: float) -> float:
        self.y_hat = self.predictor.update(y, u_prev)
        return self.y_hat

    def reference(self, sp: float, dt: float) -> float:
        return self.traj.step(sp, dt)

    def control(self, ref: float, dt: float, lo: float, hi: float, adapt: bool = True,
                ref_rate: float = 0.0) -> float:
        """RBF-SMC on e = (ref - y_hat)/e_scale, de = (ref_rate - dy_hat/dt)/e_scale."""
        sc = self.cfg.rbf.e_scale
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


class RigLoop:
    """Both channels, the coordinator and the envelope: a RigController (api.py)."""

    def __init__(self, name: str, cfg: ControlConfig, fuel: object, air: object,
                 coordinated: bool = True, mode: Literal["independent", "ratio"] = "independent",
                 feedforward: bool = True) -> None:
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
        self.initialised = False
        self.coord_on = False

    # ------------------------------------------------------------------------------------- lifecycle
    def initialise(self, sp: Setpoints, meas: Measurements, fuel_cmd_v: float, air_cmd_v: float) -> None:
        self._check(sp, meas, 1.0)
        require_finite(fuel_cmd_v=fuel_cmd_v, air_cmd_v=air_cmd_v)
        fd, ad = self._demands(sp)
        self.fuel.reset(meas.fuel_lpm, fuel_cmd_v, fd)  # type: ignore[attr-defined]
        self.air.reset(meas.air_kg_s, air_cmd_v, ad)  # type: ignore[attr-defined]
        if self.coordinator is not None:
            self.coordinator.reset()
        self.u_prev = {"fuel": float(fuel_cmd_v), "air": float(air_cmd_v)}
        self.last_out = dict(self.u_prev)
        self.corr = (0.0, 0.0)
        self.ff = {"fuel": 0.0, "air": 0.0}
        self._env_acted = False
        self.initialised = True

    def track(self, fuel_cmd_v: float, air_cmd_v: float) -> None:
        require_finite(fuel_cmd_v=fuel_cmd_v, air_cmd_v=air_cmd_v)
        for ch, u in (("fuel", fuel_cmd_v), ("air", air_cmd_v)):
            if u != self.last_out[ch]:
                getattr(self, ch).track(u - self.ff[ch])
                self.u_prev[ch] = float(u)
                self.last_out[ch] = float(u)

    # ------------------------------------------------------------------------------------------ step
    def _check(self, sp: Setpoints, meas: Measurements, dt: float) -> None:
        require_finite(fuel_lpm_setpoint=sp.fuel_lpm, air_kg_s_setpoint=sp.air_kg_s, afr=sp.afr,
                       fuel_lpm_measured=meas.fuel_lpm, air_kg_s_measured=meas.air_kg_s, dt=dt)
        if sp.fuel_lpm < 0 or sp.air_kg_s < 0:
            raise InputError(f"setpoints must be >= 0, got fuel {sp.fuel_lpm} L/min, air {sp.air_kg_s} kg/s")
        if sp.afr <= 0:
            raise InputError(f"afr must be > 0, got {sp.afr}")
        if dt <= 0:
            raise InputError(f"dt must be > 0 s, got {dt}")

    def _demands(self, sp: Setpoints) -> tuple[float, float]:
        if self.mode == "ratio":
            return sp.fuel_lpm, lpm_to_kg_s(sp.fuel_lpm, self.cfg.envelope.fuel_density_kg_per_l) * sp.afr
        return sp.fuel_lpm, sp.air_kg_s

    def _coordinated(self, sp: Setpoints, fd: float, ad: float) -> bool:
        if self.coordinator is None or fd <= 0 or ad <= 0:
            return False
        ratio = ad / (lpm_to_kg_s(fd, self.cfg.envelope.fuel_density_kg_per_l) * sp.afr)
        return abs(ratio - 1.0) <= RATIO_TOLERANCE

    def step(self, sp: Setpoints, meas: Measurements, dt: float,
             manual: dict[str, float] | None = None) -> ControlOutput:
        self._check(sp, meas, dt)
        manual = dict(manual or {})
        for ch, v in manual.items():
            if ch not in ("fuel", "air"):
                raise InputError(f"manual channel must be 'fuel' or 'air', got {ch!r}")
            require_finite(**{f"manual_{ch}_v": v})
        if not self.initialised:
            self.initialise(sp, meas, self.u_prev["fuel"], self.u_prev["air"])
        fuel, air = self.fuel, self.air
        env = self.cfg.envelope
        limited: list[str] = []

        # 2 predict (with the command applied over the last period)
        f_hat = fuel.predict(meas.fuel_lpm, self.u_prev["fuel"])  # type: ignore[attr-defined]
        a_hat = air.predict(meas.air_kg_s, self.u_prev["air"])  # type: ignore[attr-defined]

        # 3 demands and reference trajectories
        fd, ad = self._demands(sp)
        fr = fuel.reference(fd, dt)  # type: ignore[attr-defined]
        ar = air.reference(ad, dt)  # type: ignore[attr-defined]

        # 4 coordinator: deviations of the predicted flows from the references the loops were tracking
        corr_f = corr_a = 0.0
        self.coord_on = self._coordinated(sp, fd, ad) and not manual
        if self.coordinator is not None:
            if self.coord_on:
                pf, pa = self.corr
                corr_f, corr_a = self.coordinator.step(
                    f_hat - fr * pf, a_hat - ar * pa, fr, ar, dt, freeze=self._env_acted)
            else:
                self.coordinator.reset()
        self.corr = (corr_f, corr_a)
        f_dem = fr * (1.0 + corr_f)
        a_dem = ar * (1.0 + corr_a)

        # 5 envelope (measured flows)
        f_ref, a_ref, acted = cross_limit(env, f_dem, a_dem, meas.fuel_lpm, meas.air_kg_s)
        limited += acted
        self._env_acted = bool(acted)

        # 6-7 control and limits
        out: dict[str, float] = {}
        for ch, obj, ref, rate_ref in (("fuel", fuel, f_ref, 0.0), ("air", air, a_ref, air.traj.rate)):  # type: ignore[attr-defined]
            ccfg: ChannelConfig = getattr(self.cfg, ch)
            u_prev = self.u_prev[ch]
            lo = max(ccfg.u_min_v, u_prev - ccfg.rate_v_per_s * dt)
            hi = min(ccfg.u_max_v, u_prev + ccfg.rate_v_per_s * dt)
            if ch == "fuel" and env.rich_cmd_guard:
                cap = fuel_cmd_cap(env, u_prev, f_hat, meas.air_kg_s, ccfg.model.gain)
                cap_hi = max(lo, min(hi, cap))
            else:
                cap_hi = hi
            if ch in manual:
                u = float(manual[ch])
                self.ff[ch] = 0.0
                obj.control(ref, dt, lo, cap_hi, adapt=False, ref_rate=rate_ref)  # type: ignore[attr-defined]
                limited.append(f"{ch}.manual")
            else:
                ff = 0.0
                if self.feedforward and ccfg.model.kind == "lag":
                    ff = (ref - (fr if ch == "fuel" else ar)) / ccfg.model.gain  # static inverse of the shift
                elif self.feedforward:
                    ff = rate_ref / ccfg.model.gain  # integrating: the velocity the trajectory asks for
                # the law works on the command without the feed-forward: its bias absorbs the change
                u_law = obj.control(ref, dt, lo - ff, cap_hi - ff, ref_rate=rate_ref)  # type: ignore[attr-defined]
                u = u_law + ff
                if u > cap_hi:
                    limited.append("env.fuel_cmd" if cap_hi < hi else
                                   f"{ch}.rate" if hi < ccfg.u_max_v else f"{ch}.range")
                elif u < lo:
                    limited.append(f"{ch}.rate" if lo > ccfg.u_min_v else f"{ch}.range")
                u = clamp(u, lo, cap_hi)
                self.ff[ch] = ff
            obj.track(u - self.ff[ch])  # type: ignore[attr-defined]
            out[ch] = u
            self.u_prev[ch] = u
            self.last_out[ch] = u

        comps: dict[str, float] = {}
        for ch, obj in (("fuel", fuel), ("air", air)):
            for k, v in obj.components().items():  # type: ignore[attr-defined]
                comps[f"{ch}.{k}"] = float(v)
        co = self.coordinator.last if (self.coordinator is not None and self.coord_on) else {}
        for k in ("e_sync", "kp_f", "ki_f", "kp_a", "ki_a", "fuel_corr", "air_corr"):
            comps[f"coord.{k}"] = float(co.get(k, 0.0))
        comps["coord.on"] = 1.0 if self.coord_on else 0.0
        comps["env.fuel_sp"] = f_ref
        comps["env.air_sp"] = a_ref
        return ControlOutput(out["fuel"], out["air"], comps, tuple(dict.fromkeys(limited)))
