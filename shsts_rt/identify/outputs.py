"""What ``shsts-rt identify`` writes: ``model.yaml``, ``identify.json``, ``identify.png``.

``model.yaml`` is a configuration fragment ``control: {fuel: {model: ...}, air: {model: ...}}`` (plus
``control.fuel.predictor.ar_coeffs`` when the AR coefficients are asked for): ``shsts-rt check-config``
validates it as a daemon configuration, and the daemon merges it over its ``control`` section when
``model_file:`` names it (shsts_rt/daemon/config.py) or when ``identify --apply`` loads it live.
Every file is written atomically (temporary file + fsync + rename), so a reader never sees half a file.
"""

from __future__ import annotations

import math
import os
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import numpy as np
import yaml

from ..hil.outputs import clean, write_json
from .fit import ChannelFit, Record

UNITS = {"fuel": ("fuel flow", "L/min", "L/min per V"), "air": ("air flow", "kg/s", "kg/s per s per V")}


# the envelope's gain range after identification: the fitted gain +- max(MIN_GAIN_MARGIN, 3 x its 95 %
# half-width), never wider than the unidentified default (control/config.py EnvelopeConfig)
MIN_GAIN_MARGIN = 0.05
PRIOR_GAIN_FACTORS = {"fuel": (0.7, 1.5), "air": (0.7, 1.3)}


def envelope_margins(ch: str, f: ChannelFit, period_s: float = 1.0) -> dict[str, Any]:
    """What identification tells the guard (issue 11): the rig's gain within a few per cent, so the
    envelope's gain range narrows to it (the dominant conservatism of the unidentified guard). The dead
    time is fitted in whole ticks while the rig's may lie between two, so the dead-time margin stays one
    period: the guard's hypothesis bank keeps the neighbours and fits the fraction online."""
    ci = f.ci95.get("gain", math.nan)
    m = MIN_GAIN_MARGIN if not math.isfinite(ci) or f.gain <= 0 else max(MIN_GAIN_MARGIN, 3.0 * ci / f.gain)
    lo, hi = PRIOR_GAIN_FACTORS[ch]
    return {
        f"{ch}_gain_factors": [round(max(lo, 1.0 - m), 4), round(min(hi, 1.0 + m), 4)],
        f"{ch}_delay_margin_s": float(period_s),
    }


def model_fragment(fits: Mapping[str, ChannelFit], ar_coeffs: bool = False) -> dict[str, Any]:
    control: dict[str, Any] = {}
    envelope: dict[str, Any] = {}
    for ch, f in fits.items():
        control[ch] = {"model": f.model_dict()}
        if ar_coeffs and ch == "fuel" and f.ar is not None:
            control[ch]["predictor"] = {"ar_coeffs": [float(f"{a:.6g}") for a in f.ar["coeffs"]]}
        envelope.update(envelope_margins(ch, f))
    control["envelope"] = envelope
    return {"control": control}


def atomic_write_text(path: str | Path, text: str) -> Path:
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.{os.getpid()}.tmp")
    with open(tmp, "w", encoding="utf-8") as fh:
        fh.write(text)
        fh.flush()
        os.fsync(fh.fileno())
    os.replace(tmp, p)
    try:
        dfd = os.open(p.parent, os.O_RDONLY)
        try:
            os.fsync(dfd)
        finally:
            os.close(dfd)
    except OSError:  # pragma: no cover - some file systems refuse a directory fsync
        pass
    return p


def model_yaml_text(fits: Mapping[str, ChannelFit], ar_coeffs: bool = False, source: str = "") -> str:
    head = [
        "# shsts-rt identify: fitted channel model(s), a fragment of the daemon configuration.",
        "# Validate: shsts-rt check-config THIS_FILE; use: model_file: THIS_FILE in shsts-rt.yaml,",
        "# or shsts-rt identify ... --apply (loads it into the running daemon).",
    ]
    if source:
        head.append(f"# record: {source}")
    for ch, f in fits.items():
        ci = f.ci95
        head.append(
            f"# {ch}: gain {f.gain:.5g} +- {ci.get('gain', math.nan):.2g}, dead time {f.delay_s:g} s, "
            f"lag(s) {', '.join(f'{t:.4g}' for t in f.time_constants_s)} s, validation NRMSE "
            f"{f.nrmse_validation:.3f}"
        )
    return "\n".join(head) + "\n" + yaml.safe_dump(model_fragment(fits, ar_coeffs), sort_keys=False)


def write_model_yaml(
    path: str | Path, fits: Mapping[str, ChannelFit], ar_coeffs: bool = False, source: str = ""
) -> Path:
    return atomic_write_text(path, model_yaml_text(fits, ar_coeffs, source))


def fit_summary(f: ChannelFit, rec: Record | None = None) -> dict[str, Any]:
    out: dict[str, Any] = {
        "kind": f.kind,
        "model": f.model_dict(),
        "parameters": {
            "gain": f.gain,
            "time_constants_s": list(f.time_constants_s),
            "fitted_lags": f.fitted_lags,
            "delay_s": f.delay_s,
            "dead_ticks": f.dead_ticks,
            "noise_sigma": f.noise_sigma,
        },
        "ci95_halfwidth": dict(f.ci95),
        "nrmse_validation": f.nrmse_validation,
        "nrmse_fit": f.nrmse_fit,
        "rms_validation": f.rms_validation,
        "n_fit": f.n_fit,
        "n_validation": f.n_validation,
        "reading_quantum": f.quantum,
        "dead_time_search": {str(d): c for d, c in sorted(f.dead_time_costs.items())},
        "warnings": list(f.warnings),
    }
    if f.kind == "integrating":
        out["parameters"]["u_bias_v"] = f.u_bias
        out["parameters"]["start_level"] = f.y0
    if f.ar is not None:
        out["ar"] = dict(f.ar)
    if rec is not None:
        out["record"] = {
            "source": rec.source,
            "ticks": len(rec),
            "period_s": rec.period_s,
            "command_range_v": [float(np.min(rec.u)), float(np.max(rec.u))],
        }
    return out


def write_identify_json(
    path: str | Path,
    fits: Mapping[str, ChannelFit],
    records: Mapping[str, Record],
    extra: Mapping[str, Any] | None = None,
) -> Path:
    obj: dict[str, Any] = {
        "channels": {ch: fit_summary(f, records.get(ch)) for ch, f in fits.items()},
        "definitions": {
            "nrmse": "||y - y_model|| / ||y - mean(y)|| on the validation part (0 perfect, 1 = the mean)",
            "ci95_halfwidth": "95 % confidence half-widths from the Jacobian, cov = s^2 (J^T J)^-1",
            "delay_s": "whole ticks: y(k) = C x(k - d), x(k+1) = Ad x(k) + Bd u(k), u(k) written at tick k",
        },
    }
    if extra:
        obj.update(extra)
    return write_json(path, clean(obj))


def plot_available() -> bool:
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True


PLOT_NOTICE = "identify.png not drawn: matplotlib is not installed (pip install 'shsts-rt[plot]')"


def write_plot(path: str | Path, fits: Mapping[str, ChannelFit], records: Mapping[str, Record]) -> Path:
    """Measured against the model on the validation part, one row per channel, command underneath."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    chans = [ch for ch in fits if ch in records]
    fig, axes = plt.subplots(
        2 * len(chans),
        1,
        figsize=(9, 3.6 * len(chans)),
        sharex=False,
        squeeze=False,
        gridspec_kw={"height_ratios": [3, 1] * len(chans)},
    )
    for i, ch in enumerate(chans):
        f, rec = fits[ch], records[ch]
        label, unit, gunit = UNITS.get(ch, (ch, "", ""))
        s = f.split
        t = rec.t[s:] - rec.t[0]
        ax, axu = axes[2 * i][0], axes[2 * i + 1][0]
        ax.plot(t, rec.y[s:], ".", ms=3, color="tab:blue", label="measured")
        if f.y_model is not None:
            ax.plot(t, f.y_model[s:], "-", color="tab:red", lw=1.2, label="model")
        ax.set_ylabel(f"{label}, {unit}")
        ax.set_title(
            f"{ch} (validation part): gain {f.gain:.4g} {gunit}, dead time {f.delay_s:g} s, "
            f"lag {f.time_constants_s[0]:.3g} s, NRMSE {f.nrmse_validation:.3f}",
            fontsize=9,
        )
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="best")
        axu.step(t, rec.u[s:], where="post", color="tab:gray")
        axu.set_ylabel("command, V")
        axu.set_xlabel("time since the record's start, s")
        axu.grid(alpha=0.3)
    fig.tight_layout()
    p = Path(path)
    p.parent.mkdir(parents=True, exist_ok=True)
    tmp = p.with_name(f".{p.name}.tmp.png")
    fig.savefig(tmp, dpi=110)
    plt.close(fig)
    os.replace(tmp, p)
    return p
