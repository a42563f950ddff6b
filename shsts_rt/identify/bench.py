"""Identification accuracy and predictor comparison on emulator plants drawn from the robustness ranges.

``python -m shsts_rt.identify.bench [--draws N] [--seed S] [--out DIR]`` writes ``identify-bench.json``
and ``identify-bench.md``.

Per draw (uniform, seeded): fuel gain 0.7-1.5x, air gain 0.7-1.3x, fuel a1 0.7-1.3x, fuel dead time
2, 3 or 4 s, air reading delay 1 or 2 s (whole ticks: "dead time exact" is defined for those), sensor
noise 1-2x (both flowmeters). For each draw the shipping daemon loop (default configuration, NSMPC)
runs in lockstep with the emulator over Modbus/TCP loopback, settled at 0.068 kg/s fuel / 1.0 kg/s air;
``identify --live`` (:class:`shsts_rt.identify.live.LiveTest` through the real operator socket, default
amplitude, 180 s) tests the fuel channel, then the air channel, and each record is fitted.

Truth: the fuel static gain b0/a0 and the dominant pole of eq 1 with the drawn a1; the air integrator
gain k' (eq 10, choked; the operating point is choked) and the servo lag T_v; the drawn delays.
Checks (issue 11): gain within +-5 %, dead time exact, dominant lag within +-15 %.

Predictors (on the fuel test records, the validation part, target the reading d ticks ahead, i.e. the
flow entering the combustor now): none (y itself), the paper's printed AR coefficients, AR coefficients
fitted by Levinson-Durbin on the record's fit part, the model predictor with the nominal model and with
the fitted one (Smith form, :class:`shsts_rt.control.predictor.ModelPredictor`); also one step ahead.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import dataclasses
import json
import math
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from .. import configutil
from ..control.config import PAPER_FUEL_AR, ModelConfig
from ..control.predictor import ArPredictor, ModelPredictor
from ..units import kg_s_to_lpm, lpm_to_kg_s
from .fit import ChannelFit, Record, fit_ar, fit_channel, simulate

FUEL_068 = kg_s_to_lpm(0.068, 0.78)  # 0.068 kg/s of kerosene at 780 kg/m3 (the paper's operating point)
RANGES = {
    "fuel.gain_scale": (0.7, 1.5),
    "air.gain_scale": (0.7, 1.3),
    "fuel.a1_scale": (0.7, 1.3),
}
FUEL_DELAYS = (2.0, 3.0, 4.0)
AIR_DELAYS = (1.0, 2.0)
NOISE = (1.0, 2.0)
LIMITS = {"gain_pct": 5.0, "lag_pct": 15.0}


def draw(rng: np.random.Generator) -> dict[str, float]:
    d = {k: float(rng.uniform(*r)) for k, r in RANGES.items()}
    d["fuel.delay_s"] = float(rng.choice(FUEL_DELAYS))
    d["air.delay_s"] = float(rng.choice(AIR_DELAYS))
    d["noise_scale"] = float(rng.uniform(*NOISE))
    return d


def plant_for(d: dict[str, float]) -> Any:
    from ..sim.plant import load_plant_config

    cfg = load_plant_config()
    for k, v in d.items():
        if k != "noise_scale":
            cfg = configutil.replace_path(cfg, k, v)
    s = d.get("noise_scale", 1.0)
    cfg = configutil.replace_path(cfg, "sensors.fuel_sigma_lpm", cfg.sensors.fuel_sigma_lpm * s)
    return configutil.replace_path(cfg, "sensors.air_sigma_kg_s", cfg.sensors.air_sigma_kg_s * s)


def truth(plant_cfg: Any) -> dict[str, dict[str, float]]:
    from ..sim.plant import Plant

    p = Plant(plant_cfg, seed=0)
    c = p.fuel_coefficients
    poles = np.roots([c.a2, c.a1, c.a0])
    return {
        "fuel": {
            "gain": float(p.fuel_static_gain_lpm_per_v),
            "lag_s": float(1.0 / np.min(np.abs(poles))),
            "delay_s": float(plant_cfg.fuel.delay_s),
        },
        "air": {
            "gain": float(p.air_integrator_gain),
            "lag_s": float(plant_cfg.air.T_v_s),
            "delay_s": float(plant_cfg.air.delay_s),
        },
    }


async def live_records(
    plant_cfg: Any, seed: int, duration_s: float | None, state: Path, cfg: Any, preidentify: bool = True
) -> dict[str, Any]:
    """The commissioning sequence on one rig: (1) closed-loop setpoint steps in auto (fuel down and back,
    then air up and back: the lean side first), both channels identified from the loop's records and
    loaded with ``identify --apply``'s code path (compared with the running model first); (2)
    ``identify --live`` on the fuel, then the air. {channel: LiveResult}.

    Step (1) is needed (a) on a pump weaker than the model: the daemon refuses manual mode at the present
    fuel command when the *model's* flow for it would be rich (``ControlLoop._manual_fuel_rich`` uses
    control.fuel.model.gain), which is the case below about 0.95x of the model gain; (b) with a 2 s air
    delay and a high valve gain the default loop cycles (issue 11) and its mixture dips rich, so the
    live test's preflight (AFR at least 3 % leaner than afr_min) refuses to start."""
    import io

    from ..daemon.logsetup import RecordingLog
    from ..daemon.operator import OperatorServer
    from ..sim.rig import build_rig
    from .cli import apply
    from .live import LiveTest, SocketSession
    from .outputs import write_model_yaml
    from .records import records_from_rows

    out: dict[str, Any] = {}
    log = RecordingLog()
    async with build_rig(
        state, settle=(FUEL_068, 1.0), plant_cfg=plant_cfg, plant_seed=seed, cfg=cfg, log=log
    ) as rig:
        await rig.run(30)
        server = OperatorServer(rig.loop, state / "op.sock")
        await server.start()

        async def wait_tick() -> None:
            await rig.loop.run(ticks=1)

        try:
            async with SocketSession(state / "op.sock") as s:
                if preidentify:
                    k0 = len(rig.records)
                    for fuel, air in (
                        (FUEL_068 - 0.4, 1.0),
                        (FUEL_068, 1.0),
                        (FUEL_068, 1.05),
                        (FUEL_068, 1.0),
                    ):
                        rig.loop.ops.set_setpoints(fuel_lpm=fuel, air_kg_s=air)  # lean side first, then back
                        await rig.run(45)
                    try:
                        recs = records_from_rows(rig.records[k0:], ["fuel", "air"])
                        pre = {ch: fit_channel(recs[ch], prior=getattr(cfg.control, ch).model) for ch in recs}
                        path = write_model_yaml(state / "model.yaml", pre)
                        buf = io.StringIO()
                        with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf):
                            rc = await apply(s, pre, recs, path)
                        out["pre"] = {
                            **{f"{ch}_gain": f.gain for ch, f in pre.items()},
                            **{f"{ch}_delay_s": f.delay_s for ch, f in pre.items()},
                            "applied": rc == 0,
                            "message": buf.getvalue().strip().splitlines()[-1:],
                        }
                    except Exception as exc:  # recorded, the live tests still run
                        out["pre"] = {"error": str(exc)}
                for ch in ("fuel", "air"):
                    await settle(rig)  # back to steady state between the tests
                    try:
                        out[ch] = await LiveTest(s, ch, wait_tick, duration_s=duration_s).run()
                    except Exception as exc:  # a preflight refusal (daemon not normal, ...): recorded
                        out[ch] = exc
            out["states"] = sorted({r["state"] for r in rig.records})
            out["alarms"] = [
                {"tick": e.get("tick"), "alarm": e.get("alarm"), "reason": e.get("reason")}
                for e in log.events
                if e.get("event") == "alarm raised"
            ][:20]
        finally:
            await asyncio.sleep(0)
            await server.close()
    return out


async def settle(rig: Any, max_ticks: int = 150, within: float = 0.01, run_ticks: int = 10) -> int:
    """Run the loop until the measured AFR has been within ``within`` of its target for ``run_ticks``
    ticks in a row (at most ``max_ticks``, at least 20); the ticks it took."""
    from ..daemon.config import envelope

    density = envelope(rig.loop.cfg)[1]
    inside = 0
    for n in range(1, max_ticks + 1):
        r = (await rig.run(1))[0]
        fuel_kg_s = lpm_to_kg_s(float(r["fuel_lpm"]), density)
        ok = (
            r["state"] == "normal"
            and fuel_kg_s > 0
            and abs(float(r["air_kg_s"]) / fuel_kg_s / float(r["sp_afr"]) - 1.0) < within
        )
        inside = inside + 1 if ok else 0
        if n >= 20 and inside >= run_ticks:
            return n
    return max_ticks


def _pct(a: float, b: float) -> float:
    return 100.0 * (a - b) / b


def score(fit: ChannelFit, tr: dict[str, float]) -> dict[str, Any]:
    g = _pct(fit.gain, tr["gain"])
    lag = _pct(fit.time_constants_s[0], tr["lag_s"])
    ok = {
        "gain": abs(g) <= LIMITS["gain_pct"],
        "delay": fit.delay_s == tr["delay_s"],
        "lag": abs(lag) <= LIMITS["lag_pct"],
    }
    return {
        "gain": fit.gain,
        "gain_err_pct": g,
        "lag_s": fit.time_constants_s[0],
        "lag_err_pct": lag,
        "delay_s": fit.delay_s,
        "noise_sigma": fit.noise_sigma,
        "nrmse_validation": fit.nrmse_validation,
        "ci95_gain": fit.ci95.get("gain"),
        "ci95_lag": fit.ci95.get("tau1_s"),
        "pass": ok,
        "passed": all(ok.values()),
    }


PREDICTORS = ("none", "ar_paper", "ar_paper_h5", "ar_fitted", "model_nominal", "model_fitted")


def predictor_errors(rec: Record, fit: ChannelFit, d: int, nominal: ModelConfig) -> dict[str, Any]:
    """RMS prediction errors of the fuel reading on the validation part of ``rec`` (each predictor run over
    the whole record, so its state is warm).

    ``dead_time``: the target is y(k + d), d the plant's dead time (the flow entering the combustor now,
    what the controller's predictor stands in for): none (y(k)); the paper's AR coefficients with horizon
    d and with the printed horizon 5 (the configuration's ar_horizon); AR coefficients fitted by
    Levinson-Durbin on the record's fit part, horizon d; the model predictor (Smith form,
    ModelPredictor) with the nominal model (its 3 s delay) and with the fitted model.
    ``one_step``: the target is y(k + 1): the AR predictors with horizon 1; the model predictors as
    y(k) + the model's own next increment of the (delayed) reading."""
    y, u = rec.y, rec.u
    split = fit.split
    ar_fit = fit_ar(y[:split], len(PAPER_FUEL_AR))["coeffs"]
    out: dict[str, Any] = {"ar_fitted_coeffs": ar_fit, "ar_fitted_sum": float(np.sum(ar_fit))}
    fitted = fit.model()
    for h_name, h in (("dead_time", d), ("one_step", 1)):
        preds: dict[str, np.ndarray] = {"none": y.copy()}
        ars = {"ar_paper": (PAPER_FUEL_AR, h), "ar_fitted": (ar_fit, h)}
        if h_name == "dead_time":
            ars["ar_paper_h5"] = (PAPER_FUEL_AR, 5)
        for name, (coeffs, hz) in ars.items():
            p = ArPredictor(coeffs, hz)
            p.reset(y[0])
            preds[name] = np.array([p.update(v) for v in y])
        for name, m in (("model_nominal", nominal), ("model_fitted", fitted)):
            if h_name == "dead_time":
                mp = ModelPredictor(m, rec.period_s)
                mp.reset(y[0], u[0])
                preds[name] = np.array([mp.update(y[k], u[k - 1] if k else u[0]) for k in range(len(y))])
            else:
                dm = int(round(m.delay_s / rec.period_s))
                sim = simulate("lag", m.gain, tuple(m.time_constants_s), dm, u, rec.period_s)
                nxt = np.append(sim[1:], sim[-1])
                preds[name] = y + (nxt - sim)
        idx = np.arange(max(split, 10), len(y) - h)
        target = y[idx + h]
        out[h_name] = {name: float(np.sqrt(np.mean((v[idx] - target) ** 2))) for name, v in preds.items()}
        out[h_name]["horizon"] = h
    return out


ACCEPTANCE: dict[
    str, dict[str, Any]
] = {  # issue 11 / the controller issue: nominal acceptance limits of the step responses
    "fuel": {"initial": {"fuel_lpm": 1.0, "air_kg_s": 1.0}, "step": {"fuel_lpm": 1.5}, "settle_s": 20.0},
    "air": {"initial": {"fuel_lpm": 1.0, "air_kg_s": 0.8}, "step": {"air_kg_s": 1.0}, "settle_s": 30.0},
}


def acceptance(d: dict[str, float], fits: dict[str, ChannelFit], tmp: Path) -> dict[str, Any]:
    """The Fig. 10 / Fig. 11 steps (fuel 1 -> 1.5 L/min, air 0.8 -> 1.0 kg/s, sensor noise on) on the
    drawn plant through the HIL runner (the shipping loop, Modbus/TCP), with the default model and with
    the identified one (``control.<ch>.model`` overridden): overshoot <= 1 %, settling <= 20 s / 30 s.
    The runner uses the shipping daemon configuration (a scenario overrides ``control`` only), so the
    quality checks are on here whatever the bench's ``--no-residual-check``."""
    import yaml

    from ..hil.runner import run_scenario

    plant = {k: v for k, v in d.items() if k != "noise_scale"}
    plant["sensors.noise"] = True
    plant["sensors.fuel_sigma_lpm"] = 0.003 * d.get("noise_scale", 1.0)
    plant["sensors.air_sigma_kg_s"] = 0.0008 * d.get("noise_scale", 1.0)
    ctl: dict[str, Any] = {}
    for ch, f in fits.items():
        for k, v in f.model_dict().items():
            ctl[f"{ch}.model.{k}"] = v
    out: dict[str, Any] = {}
    for ch, a in ACCEPTANCE.items():
        sc = {
            "title": f"identify bench: {ch} step after --apply",
            "duration_s": 100,
            "seed": 3,
            "initial": a["initial"],
            "setpoints": [{"t_s": 0, **a["initial"], "afr": 14.7}, {"t_s": 10, **a["step"]}],
            "plant": plant,
            "metrics": {"step_signal": "noise_free_reading"},
            "runs": [{"name": "identified", "control": ctl}, {"name": "default_model"}],
            "checks": [
                {"metric": f"{ch}.overshoot_pct", "max": 1.0, "run": r}
                for r in ("identified", "default_model")
            ]
            + [
                {"metric": f"{ch}.settling_time_s", "max": a["settle_s"], "run": r}
                for r in ("identified", "default_model")
            ],
        }
        path = tmp / f"accept_{ch}.yaml"
        path.write_text(yaml.safe_dump(sc, sort_keys=False))
        try:
            res = run_scenario(path)
        except Exception as exc:  # a scenario the runner refuses: recorded
            out[ch] = {"error": str(exc)}
            continue
        rows: dict[str, Any] = {}
        for c in res.checks:
            key = c["metric"].split(".")[-1]
            run = str(c.get("run"))
            rows.setdefault(run, {})[key] = c["value"]
            rows[run][key + "_ok"] = c["passed"]
        for r in rows.values():
            r["passed"] = all(v for k, v in r.items() if k.endswith("_ok"))
        out[ch] = rows
    return out


def bench_config(residual_check: bool = True) -> Any:
    from ..daemon.config import load_daemon_config

    cfg = load_daemon_config()
    if not residual_check:
        cfg = dataclasses.replace(cfg, quality=dataclasses.replace(cfg.quality, residual_check=False))
    return cfg


def run(
    draws: int,
    seed: int,
    duration_s: float | None,
    progress: bool = True,
    residual_check: bool = True,
    preidentify: bool = True,
    with_acceptance: bool = True,
) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    cfg = bench_config(residual_check)
    nominal = _fuel_nominal()
    results = []
    t0 = time.perf_counter()
    for i in range(draws):
        d = draw(rng)
        pc = plant_for(d)
        tr = truth(pc)
        with tempfile.TemporaryDirectory(prefix="idb", dir="/tmp") as tmp:
            live = asyncio.run(live_records(pc, seed + i, duration_s, Path(tmp), cfg, preidentify))
            fitted: dict[str, ChannelFit] = {}
            for ch in ("fuel", "air"):
                res = live.get(ch)
                if res is not None and not isinstance(res, Exception) and not res.aborted:
                    fitted[ch] = fit_channel(res.record, ar_order=6 if ch == "fuel" else None)
            accept = acceptance(d, fitted, Path(tmp)) if with_acceptance and fitted else None
        entry: dict[str, Any] = {
            "draw": d,
            "truth": tr,
            "states": live.get("states"),
            "pre": live.get("pre"),
            "alarms": live.get("alarms"),
        }
        for ch in ("fuel", "air"):
            res = live.get(ch)
            if isinstance(res, Exception) or res is None:
                entry[ch] = {"error": str(res), "passed": False}
                continue
            if res.aborted:
                entry[ch] = {"aborted": res.aborted, "ticks": res.ticks, "passed": False}
                continue
            fit = fitted[ch]
            entry[ch] = score(fit, tr[ch])
            entry[ch]["envelope_ticks"] = res.envelope_ticks
            if ch == "fuel":
                entry["predictors"] = predictor_errors(res.record, fit, int(tr["fuel"]["delay_s"]), nominal)
        entry["acceptance"] = accept
        results.append(entry)
        if progress:
            print(
                f"draw {i + 1}/{draws}: fuel {_word(entry['fuel'])}; air {_word(entry['air'])}",
                file=sys.stderr,
                flush=True,
            )
    return {
        "draws": draws,
        "seed": seed,
        "duration_s": duration_s,
        "wall_s": time.perf_counter() - t0,
        "residual_check": residual_check,
        "preidentify": preidentify,
        "limits": LIMITS,
        "results": results,
        "summary": summarise(results),
    }


def _word(e: dict[str, Any]) -> str:
    if e.get("passed"):
        return "pass"
    return "FAIL " + str(e.get("aborted") or e.get("error") or e.get("pass"))[:100]


def _fuel_nominal() -> ModelConfig:
    from ..control.config import FuelModelConfig

    f = FuelModelConfig()
    return ModelConfig(
        kind=f.kind,
        gain=f.gain,
        time_constants_s=f.time_constants_s,
        delay_s=f.delay_s,
        noise_sigma=f.noise_sigma,
    )


def summarise(results: list[dict[str, Any]]) -> dict[str, Any]:
    s: dict[str, Any] = {}
    for ch in ("fuel", "air"):
        rows = [r[ch] for r in results]
        done = [x for x in rows if "gain_err_pct" in x]
        s[ch] = {
            "runs": len(rows),
            "completed": len(done),
            "aborted": [x.get("aborted") or x.get("error") for x in rows if "gain_err_pct" not in x],
            "passed": sum(1 for x in done if x["passed"]),
            "gain_ok": sum(1 for x in done if x["pass"]["gain"]),
            "delay_ok": sum(1 for x in done if x["pass"]["delay"]),
            "lag_ok": sum(1 for x in done if x["pass"]["lag"]),
            "gain_err_pct_max_abs": max((abs(x["gain_err_pct"]) for x in done), default=math.nan),
            "gain_err_pct_p95_abs": float(np.percentile([abs(x["gain_err_pct"]) for x in done], 95))
            if done
            else math.nan,
            "lag_err_pct_max_abs": max((abs(x["lag_err_pct"]) for x in done), default=math.nan),
            "lag_err_pct_p95_abs": float(np.percentile([abs(x["lag_err_pct"]) for x in done], 95))
            if done
            else math.nan,
        }
    acc: dict[str, Any] = {}
    for ch in ("fuel", "air"):
        for run in ("identified", "default_model"):
            rows = [
                r["acceptance"][ch][run]
                for r in results
                if r.get("acceptance") and run in (r["acceptance"].get(ch) or {})
            ]
            if rows:
                acc[f"{ch}.{run}"] = {
                    "runs": len(rows),
                    "passed": sum(1 for x in rows if x.get("passed")),
                    "overshoot_pct_max": max(float(x.get("overshoot_pct") or 0.0) for x in rows),
                    "settling_time_s_max": max(
                        (float(x["settling_time_s"]) for x in rows if x.get("settling_time_s") is not None),
                        default=math.nan,
                    ),
                    "settling_none": sum(1 for x in rows if x.get("settling_time_s") is None),
                }
    s["acceptance"] = acc
    preds = [r["predictors"] for r in results if "predictors" in r]
    if preds:
        s["predictors"] = {
            h: {
                name: float(np.median([p[h][name] for p in preds]))
                for name in preds[0][h]
                if name != "horizon"
            }
            for h in ("dead_time", "one_step")
        }
        s["predictors"]["ar_fitted_sum_range"] = [
            float(min(p["ar_fitted_sum"] for p in preds)),
            float(max(p["ar_fitted_sum"] for p in preds)),
        ]
    return s


def command(obj: dict[str, Any]) -> str:
    c = f"python -m shsts_rt.identify.bench --draws {obj['draws']} --seed {obj['seed']}"
    if obj["duration_s"] is not None:
        c += f" --duration {obj['duration_s']:g}"
    if not obj["residual_check"]:
        c += " --no-residual-check"
    if not obj["preidentify"]:
        c += " --no-preidentify"
    return c


def _dur(d: float | None) -> str:
    return "fuel 300 s / air 180 s" if d is None else f"{d:g} s"


def markdown(obj: dict[str, Any]) -> str:
    s = obj["summary"]
    lines = [
        "# identify --live accuracy on emulator plants",
        "",
        f"{obj['draws']} draws (seed {obj['seed']}), {_dur(obj['duration_s'])} per test, "
        f"{obj['wall_s']:.0f} s wall. Command: `{command(obj)}`.",
        "",
        "| channel | completed | passed all | gain +-5 % | dead time exact | lag +-15 % "
        "| max abs gain err | p95 | max abs lag err | p95 |",
        "|---|---|---|---|---|---|---|---|---|---|",
    ]
    for ch in ("fuel", "air"):
        c = s[ch]
        lines.append(
            f"| {ch} | {c['completed']}/{c['runs']} | {c['passed']} | {c['gain_ok']} | {c['delay_ok']} | "
            f"{c['lag_ok']} | {c['gain_err_pct_max_abs']:.2f} % | {c['gain_err_pct_p95_abs']:.2f} % | "
            f"{c['lag_err_pct_max_abs']:.1f} % | {c['lag_err_pct_p95_abs']:.1f} % |"
        )
    for ch in ("fuel", "air"):
        for a in s[ch]["aborted"]:
            lines.append(f"\n- {ch} test not completed: {a}")
    if s.get("acceptance"):
        lines += [
            "",
            "## Step acceptance after --apply (Fig. 10 fuel 1 -> 1.5 L/min, Fig. 11 air 0.8 -> 1.0 kg/s)",
            "",
            "Limits: overshoot <= 1 %; 2 % settling <= 20 s (fuel) / 30 s (air); on the drawn plant, NSMPC,",
            "with the identified model and with the default one.",
            "",
            "| step | model | passed | max overshoot | max settling | never settled |",
            "|---|---|---|---|---|---|",
        ]
        for key, a in s["acceptance"].items():
            ch, run = key.split(".")
            lines.append(
                f"| {ch} | {run.replace('_', ' ')} | {a['passed']}/{a['runs']} "
                f"| {a['overshoot_pct_max']:.2f} % | "
                f"{a['settling_time_s_max']:.0f} s | {a['settling_none']} |"
            )
    if "predictors" in s:
        p = s["predictors"]
        lines += [
            "",
            "## Fuel predictors (median RMS over the draws, L/min; validation part of the fuel test record)",
            "",
            "| target | none (y) | AR paper, horizon d | AR paper, horizon 5 (printed) "
            "| AR fitted (Levinson) "
            "| model, nominal | model, fitted |",
            "|---|---|---|---|---|---|---|",
        ]
        for h, label in (
            ("dead_time", "d ticks ahead (d = the plant's dead time)"),
            ("one_step", "one tick ahead"),
        ):
            q = p[h]
            lines.append(
                f"| {label} | {q['none']:.4f} | {q['ar_paper']:.4f} | "
                + (f"{q['ar_paper_h5']:.4f}" if "ar_paper_h5" in q else "-")
                + f" | {q['ar_fitted']:.4f} | {q['model_nominal']:.4f} | {q['model_fitted']:.4f} |"
            )
        lo, hi = p["ar_fitted_sum_range"]
        lines.append(f"\nFitted AR coefficient sums: {lo:.5f} .. {hi:.5f} (paper: {sum(PAPER_FUEL_AR):.5f}).")
    return "\n".join(lines) + "\n"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m shsts_rt.identify.bench")
    ap.add_argument("--draws", type=int, default=40)
    ap.add_argument("--seed", type=int, default=11)
    ap.add_argument("--duration", type=float, default=None, help="per test, s (default: fuel 300, air 180)")
    ap.add_argument("--out", default="identify-bench")
    ap.add_argument("--no-residual-check", action="store_true", help="quality.residual_check off")
    ap.add_argument("--no-preidentify", action="store_true", help="no closed-loop step + --apply first")
    ns = ap.parse_args(argv)
    if ns.draws < 1:
        print("python -m shsts_rt.identify.bench: --draws must be at least 1", file=sys.stderr)
        return 2
    obj = run(
        ns.draws,
        ns.seed,
        ns.duration,
        residual_check=not ns.no_residual_check,
        preidentify=not ns.no_preidentify,
    )
    out = Path(ns.out)
    out.mkdir(parents=True, exist_ok=True)
    from ..hil.outputs import clean

    (out / "identify-bench.json").write_text(json.dumps(clean(obj), indent=1) + "\n")
    (out / "identify-bench.md").write_text(markdown(obj))
    print(markdown(obj))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
