"""``shsts-rt`` command line (interfaces.md §3). Parses arguments and delegates; no logic here.

Each subcommand names a ``module:function`` that takes the parsed ``argparse.Namespace`` and returns the
exit code (0 ok, 2 bad configuration or arguments, 3 PLC unreachable at start, 1 anything else). The
modules are imported only when their command runs, so ``shsts-rt set`` does not pay for numpy/scipy.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

EXIT_OK, EXIT_ERROR, EXIT_CONFIG, EXIT_UNREACHABLE = 0, 1, 2, 3


def _host_port(text: str) -> tuple[str, int]:
    host, sep, port = text.rpartition(":")
    if not sep or not host or not port.isdigit() or not 0 < int(port) < 65536:
        raise argparse.ArgumentTypeError(f"expected HOST:PORT, got {text!r}")
    return host, int(port)


def _positive_float(text: str) -> float:
    try:
        v = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not v > 0:
        raise argparse.ArgumentTypeError(f"expected a positive number, got {text!r}")
    return v


def _positive_int(text: str) -> int:
    if not text.isdigit() or int(text) <= 0:
        raise argparse.ArgumentTypeError(f"expected a positive integer, got {text!r}")
    return int(text)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="shsts-rt", description=__doc__.splitlines()[0] if __doc__ else None)
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    run = sub.add_parser("run", help="the control daemon")
    run.add_argument("--config", default=None, help="daemon configuration (default config/shsts-rt.yaml)")
    run.add_argument("--plc", type=_host_port, default=None, help="PLC address HOST:PORT (overrides config)")
    run.add_argument("--emulator", action="store_true", help="start the built-in emulator on loopback")
    run.add_argument("--ticks", type=_positive_int, default=None, help="stop cleanly after N ticks")
    run.add_argument("--wall-period", type=_positive_float, default=None, help="wall-clock period, s")
    run.add_argument("--state-dir", default=None, help="state directory (setpoints, historian, socket)")
    run.add_argument("--quiet", action="store_true", help="no per-tick console line")
    run.set_defaults(handler="shsts_rt.daemon.app:run_cli")

    emu = sub.add_parser("emulator", help="the plant emulator as a Modbus/TCP server (field-PLC stand-in)")
    emu.add_argument("--host", default="127.0.0.1")
    emu.add_argument("--port", type=int, default=5020)
    emu.add_argument("--mode", choices=("realtime", "lockstep"), default="realtime")
    emu.add_argument("--config", default=None, help="plant configuration (default config/plant.yaml)")
    emu.add_argument("--plc-map", default=None, help="register map (default config/plc.yaml)")
    emu.add_argument("--seed", type=int, default=0)
    emu.set_defaults(handler="shsts_rt.emulator.server:run_cli")

    st = sub.add_parser("set", help="change a setpoint (or mode) of the running daemon")
    st.add_argument("what", help="fuel | air | afr | mode | reset")
    st.add_argument("value", help="number (mode: auto | manual; reset: plc)")
    st.add_argument("unit", nargs="?", default=None, help="L/min, kg/s, g/s, kg/h (mode: channel)")
    st.add_argument("--voltage", type=float, default=None, help="manual mode: the voltage to hold")
    st.add_argument("--socket", default=None, help="operator socket path")
    st.set_defaults(handler="shsts_rt.daemon.operator:set_cli")

    stat = sub.add_parser("status", help="live values of the running daemon")
    stat.add_argument("--json", action="store_true")
    stat.add_argument("--socket", default=None, help="operator socket path")
    stat.set_defaults(handler="shsts_rt.daemon.operator:status_cli")

    chk = sub.add_parser("check-config", help="validate a configuration file and list every problem")
    chk.add_argument("file")
    chk.set_defaults(handler="shsts_rt.daemon.config:check_config_cli")

    exp = sub.add_parser("export", help="export the historian to CSV")
    exp.add_argument("--state-dir", default=None)
    exp.add_argument("--out", default="-", help="CSV file (default stdout)")
    exp.add_argument("--since", type=float, default=None, help="only rows with time >= this (unix s)")
    exp.set_defaults(handler="shsts_rt.daemon.historian:export_cli")

    hil = sub.add_parser("hil", help="hardware-in-the-loop scenarios, benchmark and soak")
    hsub = hil.add_subparsers(dest="hil_command", required=True, metavar="HIL_COMMAND")
    hr = hsub.add_parser("run", help="run one scenario")
    hr.add_argument("scenario")
    hr.add_argument("--out", required=True)
    hr.add_argument("--controller", default=None)
    hr.add_argument("--inprocess", action="store_true", help="no socket: same register encoding in-process")
    hr.add_argument("--no-plots", action="store_true")
    hr.set_defaults(handler="shsts_rt.hil.runner:run_cli")
    hb = hsub.add_parser("bench", help="every scenario with every controller")
    hb.add_argument("--out", required=True)
    hb.add_argument("--scenarios", default=None, help="scenario folder (default hil/scenarios)")
    hb.add_argument("--no-plots", action="store_true")
    hb.set_defaults(handler="shsts_rt.hil.bench:bench_cli")
    hs = hsub.add_parser("soak", help="long lockstep run with a random fault schedule")
    hs.add_argument("--ticks", type=_positive_int, default=86400)
    hs.add_argument("--seed", type=int, default=1)
    hs.add_argument("--out", required=True)
    hs.set_defaults(handler="shsts_rt.hil.soak:soak_cli")

    bn = sub.add_parser("bench", help="timing benchmark: tick compute, lateness, Modbus cycle, memory")
    bn.add_argument("--quick", action="store_true")
    bn.add_argument("--out", required=True)
    bn.set_defaults(handler="shsts_rt.bench:bench_cli")

    from .identify.cli import add_parser as add_identify_parser  # shsts-rt identify (docs/identify.md)

    add_identify_parser(sub)
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    try:
        ns = parser.parse_args(argv)
    except SystemExit as exc:  # argparse exits 2 on bad arguments, 0 on --help
        return int(exc.code or 0)
    module_name, func_name = ns.handler.split(":")
    try:
        func = getattr(importlib.import_module(module_name), func_name)
    except (ImportError, AttributeError) as exc:
        print(f"shsts-rt {ns.command}: not available in this build ({exc})", file=sys.stderr)
        return EXIT_ERROR
    try:
        return int(func(ns))
    except KeyboardInterrupt:
        return EXIT_ERROR


if __name__ == "__main__":
    raise SystemExit(main())
