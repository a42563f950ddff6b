"""``shsts-rt identify``: fit the channel models and write them as configuration (docs/identify.md).

Inputs (exactly one): a historian (``INPUT`` = a ``.sqlite`` file or a state directory, or
``--state-dir DIR``), a HIL ``trend.csv`` (``INPUT``), or ``--live --channel fuel|air`` (a commissioning
test through the running daemon). Outputs in ``--out DIR``: ``model.yaml``, ``identify.json``,
``identify.png``. ``--apply`` loads the result into the running daemon (bumpless), refused when it fits
the record worse than the running model.

Exit codes: 0 done; 1 the live test aborted, the daemon is unreachable or ``--apply`` was refused (the
reason on stderr); 2 bad input (one sentence, no traceback).
"""

from __future__ import annotations

import argparse
import asyncio
import math
import sys
from collections.abc import Awaitable, Callable
from pathlib import Path
from typing import Any

from .. import configutil
from ..configutil import ConfigError

EXIT_OK, EXIT_FAILED, EXIT_BAD_INPUT = 0, 1, 2
UNITS = {"fuel": "L/min", "air": "kg/s"}


class BadInput(ValueError):
    pass


def add_parser(sub: Any) -> argparse.ArgumentParser:
    p = sub.add_parser(
        "identify",
        help="fit the channel models from recorded data or a live test",
        description="Fit each channel's model (gain, lags, dead time, noise) and the Levinson AR "
        "coefficients from the historian, a HIL trend.csv or a live commissioning test through the "
        "running daemon; write model.yaml, identify.json and identify.png, and with --apply load the "
        "model into the daemon (docs/identify.md).",
    )
    p.add_argument(
        "input", nargs="?", default=None, help="historian (.sqlite or state directory) or trend.csv"
    )
    p.add_argument("--state-dir", default=None, help="the historian in this state directory")
    p.add_argument("--live", action="store_true", help="run a commissioning test through the daemon")
    p.add_argument("--channel", choices=("fuel", "air", "both"), default=None, help="default: both")
    p.add_argument("--amplitude", type=float, default=None, help="live: test amplitude, V")
    p.add_argument("--duration", type=float, default=None, help="live: test length, s (fuel 300, air 180)")
    p.add_argument("--out", default="identify", help="output directory (default ./identify)")
    p.add_argument("--config", default=None, help="daemon configuration (the prior model)")
    p.add_argument("--ar", action="store_true", help="write the fitted AR coefficients into model.yaml")
    p.add_argument("--ar-order", type=int, default=None, help="AR order (default: the configured one)")
    p.add_argument("--max-delay", type=int, default=10, help="dead-time candidates 0..N ticks (default 10)")
    p.add_argument(
        "--validation", type=float, default=0.3, help="validation share of the record (default 0.3)"
    )
    p.add_argument("--fuel-lags", type=int, choices=(1, 2), default=1, help="fuel lags fitted (default 1)")
    p.add_argument("--last", type=int, default=None, help="only the last N ticks of the record")
    p.add_argument("--since", type=float, default=None, help="historian rows with time >= T (unix s)")
    p.add_argument("--apply", action="store_true", help="load the fitted model into the running daemon")
    p.add_argument("--socket", default=None, help="operator socket path")
    p.add_argument("--no-plot", action="store_true", help="do not draw identify.png")
    p.set_defaults(handler="shsts_rt.identify.cli:identify_cli")
    return p


def _err(msg: str) -> None:
    print(f"shsts-rt identify: {msg}", file=sys.stderr)


def _check_args(ns: argparse.Namespace) -> None:
    sources = [x for x in (ns.input, ns.state_dir, ns.live or None) if x]
    if len(sources) != 1:
        raise BadInput("give exactly one input: a historian or trend.csv path, --state-dir DIR, or --live")
    if ns.live and ns.channel not in ("fuel", "air"):
        raise BadInput("--live needs --channel fuel or --channel air (one channel at a time)")
    if not ns.live and (ns.amplitude is not None):
        raise BadInput("--amplitude applies to --live only")
    if not 0.05 <= ns.validation <= 0.6:
        raise BadInput(f"--validation must be 0.05 .. 0.6, got {ns.validation:g}")
    if not 0 <= ns.max_delay <= 60:
        raise BadInput(f"--max-delay must be 0 .. 60 ticks, got {ns.max_delay}")
    if ns.ar_order is not None and not 1 <= ns.ar_order <= 32:
        raise BadInput(f"--ar-order must be 1 .. 32, got {ns.ar_order}")
    if ns.last is not None and ns.last < 40:
        raise BadInput(f"--last must be at least 40 ticks, got {ns.last}")
    if ns.duration is not None and not (math.isfinite(ns.duration) and ns.duration > 0):
        raise BadInput(f"--duration must be a positive number of seconds, got {ns.duration:g}")


def _progress(channel: str) -> Callable[[int, int, dict[str, Any]], None]:
    tty = sys.stderr.isatty()
    key = {"fuel": ("fuel_lpm", "fuel_cmd_v"), "air": ("air_kg_s", "air_cmd_v")}[channel]

    def show(i: int, n: int, tick: dict[str, Any]) -> None:
        if not (tty or i % 10 == 0 or i == n):
            return
        y, u = tick.get(key[0]), tick.get(key[1])
        line = (
            f"identify --live {channel}: {i:4d}/{n} ticks ({100 * i / n:3.0f} %)  command "
            f"{u if u is None else f'{u:.3f}'} V  reading {y if y is None else f'{y:.4f}'} {UNITS[channel]}"
        )
        print(("\r" + line) if tty else line, end="" if tty and i < n else "\n", file=sys.stderr, flush=True)

    return show


async def _live(ns: argparse.Namespace, session: Any, wait_tick: Callable[[], Awaitable[None]] | None) -> Any:
    from .live import LiveTest, poll_wait_tick

    wt = wait_tick or poll_wait_tick(session)
    test = LiveTest(
        session,
        ns.channel,
        wt,
        amplitude_v=ns.amplitude,
        duration_s=ns.duration,
        progress=_progress(ns.channel),
    )
    return await test.run()


async def identify_async(
    ns: argparse.Namespace,
    *,
    wait_tick: Callable[[], Awaitable[None]] | None = None,
) -> int:
    """The whole command; ``wait_tick`` (tests) steps a lockstep daemon instead of polling its socket."""
    from ..control.config import ModelConfig
    from ..daemon.config import load_daemon_config
    from ..daemon.operator import find_socket
    from . import outputs
    from .fit import FitError, fit_channel
    from .live import LiveError, SocketSession
    from .records import RecordError, load_input

    try:
        _check_args(ns)
        cfg = load_daemon_config(ns.config)
    except BadInput as exc:
        _err(str(exc))
        return EXIT_BAD_INPUT
    except ConfigError as exc:
        return exc.report("shsts-rt identify: ")
    channels = ["fuel", "air"] if ns.channel in (None, "both") else [ns.channel]
    session: SocketSession | None = None
    if ns.live or ns.apply:
        session = SocketSession(find_socket(ns.socket))
    try:
        live_note: dict[str, Any] = {}
        if ns.live:
            assert session is not None
            try:
                res = await _live(ns, session, wait_tick)
            except LiveError as exc:
                _err(str(exc))
                return EXIT_BAD_INPUT
            except (TimeoutError, OSError) as exc:
                _err(f"no daemon answers on {session.path} ({exc.__class__.__name__}: {exc})")
                return EXIT_FAILED
            live_note = {
                "live": {
                    "channel": res.channel,
                    "ticks": res.ticks,
                    "u0_v": res.u0,
                    "aborted": res.aborted,
                    "handed_back": res.handed_back,
                    "hand_back": res.hand_back_message,
                    "envelope_ticks": res.envelope_ticks,
                }
            }
            if not res.handed_back:
                _err(f"WARNING: the hand-back to auto was refused: {res.hand_back_message}")
            if res.aborted:
                _err(f"live test aborted after {res.ticks} ticks: {res.aborted}; channel handed back to auto")
                return EXIT_FAILED
            records = {res.channel: res.record}
        else:
            src = ns.input if ns.input is not None else ns.state_dir
            try:
                records = load_input(
                    src, channels, since=ns.since, last_ticks=ns.last, period_s=cfg.loop.period_s
                )
            except RecordError as exc:
                _err(str(exc))
                return EXIT_BAD_INPUT
        ar_order = ns.ar_order or len(cfg.control.fuel.predictor.ar_coeffs)
        fits = {}
        for ch, rec in records.items():
            prior: ModelConfig = getattr(cfg.control, ch).model
            try:
                fits[ch] = fit_channel(
                    rec,
                    delays=range(0, ns.max_delay + 1),
                    validation=ns.validation,
                    fuel_lags=ns.fuel_lags,
                    prior=prior,
                    ar_order=ar_order if ch == "fuel" else None,
                )
            except FitError as exc:
                _err(str(exc))
                return EXIT_BAD_INPUT
        out = Path(ns.out)
        try:
            model_path = outputs.write_model_yaml(
                out / "model.yaml",
                fits,
                ar_coeffs=ns.ar,
                source=", ".join(dict.fromkeys(r.source for r in records.values())),
            )
            outputs.write_identify_json(out / "identify.json", fits, records, extra=live_note)
        except OSError as exc:
            _err(f"cannot write to {out}: {exc.strerror or exc}")
            return EXIT_BAD_INPUT
        for f in fits.values():
            print(summary_line(f))
            for w in f.warnings:
                print(f"  warning: {w}")
            if f.ar is not None and not f.ar["dc_ok"]:
                print(f"  warning: the AR coefficients sum to {f.ar['sum']:.5f}, not -1 (DC gain check)")
        if not ns.no_plot:
            if outputs.plot_available():
                outputs.write_plot(out / "identify.png", fits, records)
            else:
                print(outputs.PLOT_NOTICE, file=sys.stderr)
        print(
            f"wrote {model_path}, {out / 'identify.json'}"
            + ("" if ns.no_plot else f", {out / 'identify.png'}")
        )
        if ns.apply:
            assert session is not None
            try:
                return await apply(session, fits, records, model_path)
            except (TimeoutError, OSError) as exc:
                _err(f"--apply: no daemon answers on {session.path} ({exc.__class__.__name__}: {exc})")
                return EXIT_FAILED
        return EXIT_OK
    finally:
        if session is not None:
            await session.close()


def summary_line(f: Any) -> str:
    ci = f.ci95
    taus = ", ".join(f"{t:.4g}" for t in f.time_constants_s)
    tail = (
        f"  (fixed fast lag {f.time_constants_s[-1]:.4g} s)"
        if f.kind == "lag" and f.fitted_lags == 1 and len(f.time_constants_s) > 1
        else ""
    )
    return (
        f"{f.channel}: gain {f.gain:.5g} +- {ci.get('gain', math.nan):.2g}, dead time {f.delay_s:g} s, "
        f"lag(s) {taus} s (+- {ci.get('tau1_s', math.nan):.2g}), noise sigma {f.noise_sigma:.3g}, "
        f"validation NRMSE {f.nrmse_validation:.3f}{tail}"
    )


async def apply(session: Any, fits: dict[str, Any], records: dict[str, Any], model_path: Path) -> int:
    """Compare each channel's fit with the running model on the validation part of its record; write the
    channels that are not worse and load them (bumpless); refused (exit 1) when none is better."""
    from ..control.config import ModelConfig
    from ..daemon.config import deep_merge, load_model_fragment, model_file_path
    from . import outputs
    from .fit import model_rms

    r = await session.request({"cmd": "model"})
    if not r.get("ok"):
        _err(f"--apply: the daemon gives no running model: {r.get('message')}")
        return EXIT_FAILED
    running = r["model"]
    worse = []
    for ch, f in fits.items():
        old = configutil.build(ModelConfig, running[ch])
        rec = records[ch]
        rms_old = model_rms(rec, old, split=f.split)
        rms_new = model_rms(rec, f.model(), split=f.split)
        print(f"{ch}: validation RMS running model {rms_old:.4g}, fitted model {rms_new:.4g} {UNITS[ch]}")
        if rms_new > rms_old:
            worse.append(
                f"the fitted {ch} model fits the record worse than the running one (validation RMS "
                f"{rms_new:.4g} > {rms_old:.4g} {UNITS[ch]})"
            )
    keep = {ch: f for ch, f in fits.items() if not any(w.startswith(f"the fitted {ch} ") for w in worse)}
    if not keep:
        _err("--apply refused: " + "; ".join(worse))
        return EXIT_FAILED
    if worse:  # per channel: a channel whose fit is worse keeps its running model
        _err("--apply: not applied: " + "; ".join(worse))
    fits = keep
    target = model_path.resolve()
    frag = outputs.model_fragment(fits, ar_coeffs=False)
    if running.get("model_file") and running.get("config"):
        target = model_file_path(running["model_file"], running["config"]).resolve()
        base: dict[str, Any] = {}
        if target.exists():
            try:
                base = {"control": load_model_fragment(target)}
            except ConfigError:
                base = {}
        frag = deep_merge(base, frag)
    try:
        text = outputs.model_yaml_text(fits) if not base_present(frag, fits) else _yaml(frag)
        outputs.atomic_write_text(target, text)
    except OSError as exc:
        _err(f"--apply: cannot write {target}: {exc.strerror or exc}")
        return EXIT_FAILED
    r = await session.request({"cmd": "load-model", "path": str(target)})
    if not r.get("ok"):
        _err(f"--apply: {r.get('message')}")
        return EXIT_FAILED
    print(r.get("message"))
    return EXIT_OK


def base_present(frag: dict[str, Any], fits: dict[str, Any]) -> bool:
    """True when the fragment carries more than the fitted channels' models (merged from a model_file)."""
    ctl = frag.get("control", {})
    return set(ctl) != set(fits) or any(set(v) != {"model"} for v in ctl.values())


def _yaml(frag: dict[str, Any]) -> str:
    import yaml

    return (
        "# shsts-rt identify --apply: channel models (merged into the daemon's model_file)\n"
        + yaml.safe_dump(frag, sort_keys=False)
    )


def identify_cli(ns: argparse.Namespace) -> int:
    try:
        return asyncio.run(identify_async(ns))
    except KeyboardInterrupt:
        return EXIT_FAILED
