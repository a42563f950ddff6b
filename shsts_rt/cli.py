"""``shsts-rt`` command line (interfaces.md §3): parses arguments and delegates to the command's module.

Each subcommand names a ``module:function`` that takes the parsed ``argparse.Namespace`` and returns the
exit code (0 ok, 2 bad configuration or arguments, 3 PLC unreachable at start, 1 anything else). The
modules are imported only when their command runs, so ``shsts-rt set`` does not pay for numpy/scipy.
:func:`main` turns what a command did not catch (a closed stdout, a permission error, a bug) into one
sentence on stderr and an exit code: the user never sees a traceback (``SHSTS_RT_DEBUG=1`` shows it).
"""

from __future__ import annotations

import argparse
import contextlib
import importlib
import os
import sys
import textwrap
from collections.abc import Sequence

EXIT_OK, EXIT_ERROR, EXIT_CONFIG, EXIT_UNREACHABLE = 0, 1, 2, 3

DESCRIPTION = (
    "Real-time fuel/air flow control of the SHSTS combustion rig: reads the flowmeters from the rig PLC "
    "over Modbus/TCP every second, runs the controllers and writes the drive voltages back."
)
EPILOG = """\
configuration: --config FILE, else $SHSTS_RT_CONFIG, else /etc/shsts-rt/shsts-rt.yaml, else the packaged
default (`shsts-rt init-config DIR` writes editable copies).
exit codes: 0 ok, 1 failed, 2 bad configuration or arguments, 3 PLC unreachable at start.
`shsts-rt COMMAND --help` describes one command."""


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


class _Formatter(argparse.RawDescriptionHelpFormatter):
    """Shows the default of every option that has one (not the None / False of flags)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if (
            "%(default)" not in text
            and "default" not in text
            and action.default not in (None, False, argparse.SUPPRESS)
            and action.option_strings
        ):
            text += " (default: %(default)s)"
        return text


def _wrap(text: str) -> str:
    return textwrap.fill(text, 100)


def _names(what: str) -> str:
    """Valid names for the help texts; cheap lookups only (no numpy import for `set --help`)."""
    try:
        if what == "controllers":
            from .control.config import CONTROLLER_NAMES

            return ", ".join(CONTROLLER_NAMES)
        if what == "scenarios":
            from .paths import scenario_folders, scenario_names

            folders = ", ".join(f"{f}/<name>" for f in scenario_folders())
            return ", ".join(scenario_names()) + f"; or in a folder: {folders}"
    except Exception:  # help must print even from a broken install
        return "?"
    return "?"


FUEL_UNITS = "L/min, L/h, kg/s, g/s, kg/h, kg/min"
AIR_UNITS = "kg/s, g/s, kg/h, kg/min"


def build_parser(full_help: bool = True) -> argparse.ArgumentParser:
    """The argument parser; ``full_help`` False skips the name look-ups only the help texts need."""
    controllers = _names("controllers") if full_help else "see --help"
    scenarios = _names("scenarios") if full_help else "see --help"
    fmt = _Formatter
    p = argparse.ArgumentParser(
        prog="shsts-rt", description=_wrap(DESCRIPTION), epilog=EPILOG, formatter_class=fmt
    )
    p.add_argument("--version", action="version", version=f"%(prog)s {_version()}")
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    def cmd(name: str, help_text: str, description: str | None = None) -> argparse.ArgumentParser:
        return sub.add_parser(
            name, help=help_text, description=_wrap(description or help_text), formatter_class=fmt
        )

    run = cmd(
        "run",
        "run the control daemon (systemd runs this; --emulator for a demo without a rig)",
        "Run the control daemon: one control tick per period against the PLC, operator socket, historian.",
    )
    run.add_argument(
        "--config",
        default=None,
        metavar="FILE",
        help="daemon configuration (default: $SHSTS_RT_CONFIG, /etc/shsts-rt/shsts-rt.yaml, packaged)",
    )
    run.add_argument(
        "--plc",
        type=_host_port,
        default=None,
        metavar="HOST:PORT",
        help="PLC address (default: plc.host:port)",
    )
    run.add_argument(
        "--emulator", action="store_true", help="start the built-in plant emulator and control it"
    )
    run.add_argument(
        "--ticks", type=_positive_int, default=None, metavar="N", help="stop cleanly after N ticks"
    )
    run.add_argument(
        "--wall-period",
        type=_positive_float,
        default=None,
        metavar="S",
        help="wall-clock seconds per tick, for fast lockstep runs (default: loop.period_s)",
    )
    run.add_argument(
        "--state-dir",
        default=None,
        metavar="DIR",
        help="setpoints, historian and socket (default: state_dir, $STATE_DIRECTORY, ./state)",
    )
    run.add_argument(
        "--tick-lines",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="one readable line per tick on stdout (default: on a terminal only, never under systemd)",
    )
    run.add_argument("--quiet", action="store_true", help="no per-tick line (same as --no-tick-lines)")
    run.set_defaults(handler="shsts_rt.cli:run_cli")

    emu = cmd("emulator", "serve the plant emulator over Modbus/TCP (a stand-in for the rig PLC)")
    emu.add_argument("--host", default="127.0.0.1", help="address to listen on")
    emu.add_argument("--port", type=int, default=5020, help="TCP port; 0 picks a free one")
    emu.add_argument(
        "--mode",
        choices=("realtime", "lockstep"),
        default="realtime",
        help="realtime: plant follows the wall clock; lockstep: one period per heartbeat write",
    )
    emu.add_argument(
        "--config", default=None, metavar="FILE", help="plant model (default: packaged plant.yaml)"
    )
    emu.add_argument(
        "--plc-map", default=None, metavar="FILE", help="register map (default: packaged plc.yaml)"
    )
    emu.add_argument("--seed", type=int, default=0, help="random seed of the flowmeter noise")
    emu.set_defaults(handler="shsts_rt.sim.emulator.server:run_cli")

    st = cmd(
        "set",
        "change a setpoint or mode of the running daemon",
        "Change a setpoint or mode of the running daemon. Examples: `set fuel 1.5 L/min`, "
        "`set air 1.0 kg/s`, `set afr 14.7`, `set mode manual fuel --voltage 2`, `set mode auto fuel`, "
        "`set reset plc`, `set resume` (re-admit fuel after the daemon's safe state / lockout).",
    )
    st.add_argument("what", metavar="WHAT", help="fuel | air | afr | mode | reset | resume")
    st.add_argument(
        "value", nargs="?", default=None, metavar="VALUE", help="a number; mode: auto | manual; reset: plc"
    )
    st.add_argument(
        "unit",
        nargs="?",
        default=None,
        metavar="UNIT",
        help=f"required for fuel ({FUEL_UNITS}) and air ({AIR_UNITS}); for mode: the channel fuel | air",
    )
    st.add_argument(
        "--voltage", type=float, default=None, metavar="V", help="manual mode: the voltage to hold"
    )
    st.add_argument(
        "--socket", default=None, metavar="PATH", help="operator socket (default: found as status)"
    )
    st.set_defaults(handler="shsts_rt.daemon.operator:set_cli")

    stat = cmd(
        "status",
        "show the running daemon: setpoints, measured values, outputs, alarms",
        "Show the running daemon. The socket is --socket, else $SHSTS_RT_SOCKET, $RUNTIME_DIRECTORY, "
        "$STATE_DIRECTORY, ./state, /run/shsts-rt.",
    )
    stat.add_argument("--json", action="store_true", help="the raw status object as JSON")
    stat.add_argument(
        "--watch", action="store_true", help="refresh every tick with a trend of fuel, air, AFR"
    )
    stat.add_argument("--once", action="store_true", help="with --watch: draw one frame and exit")
    stat.add_argument(
        "--socket", default=None, metavar="PATH", help="operator socket (default: found as above)"
    )
    stat.set_defaults(handler="shsts_rt.daemon.operator:status_cli")

    chk = cmd(
        "check-config",
        "validate a configuration file and list every problem",
        "Validate a daemon configuration, register map, plant or setpoints file; every problem with its key.",
    )
    chk.add_argument(
        "file",
        nargs="?",
        default=None,
        metavar="FILE",
        help="the file (default: the daemon configuration `run` would use)",
    )
    chk.set_defaults(handler="shsts_rt.cli:check_config_cli")

    ini = cmd(
        "init-config",
        "write editable, commented copies of the default configuration files into a folder",
        "Write shsts-rt.yaml, plc.yaml, plant.yaml and setpoints.yaml (the packaged defaults, commented) "
        "into DIR, e.g. /etc/shsts-rt; existing files are kept.",
    )
    ini.add_argument("dir", metavar="DIR", help="target folder (created if missing)")
    ini.add_argument("--force", action="store_true", help="overwrite files that exist")
    ini.set_defaults(handler="shsts_rt.paths:init_config_cli")

    exp = cmd(
        "export",
        "write the historian (one row per tick) as CSV",
        "Write the historian as CSV: the operator columns (docs/daemon.md has the legend), --all for "
        "every controller internal.",
    )
    exp.add_argument(
        "--state-dir",
        default=None,
        metavar="DIR",
        help="state directory (default: $STATE_DIRECTORY, the configuration's, /var/lib/shsts-rt, ./state)",
    )
    exp.add_argument(
        "--config", default=None, metavar="FILE", help="daemon configuration to take state_dir from"
    )
    exp.add_argument("--out", default="-", metavar="FILE", help="CSV file; - is stdout")
    exp.add_argument("--since", default=None, metavar="TIME", help="from this time: ISO 8601 or Unix seconds")
    exp.add_argument(
        "--until", default=None, metavar="TIME", help="before this time: ISO 8601 or Unix seconds"
    )
    exp.add_argument("--all", action="store_true", help="every column, including controller internals")
    exp.set_defaults(handler="shsts_rt.daemon.historian:export_cli")

    hil = cmd("hil", "hardware-in-the-loop tests against the emulator: scenarios, benchmark, soak")
    hsub = hil.add_subparsers(dest="hil_command", required=True, metavar="HIL_COMMAND")

    def hcmd(name: str, help_text: str) -> argparse.ArgumentParser:
        return hsub.add_parser(name, help=help_text, description=help_text, formatter_class=fmt)

    hr = hcmd("run", "run one scenario; writes metrics.json, trend.csv and plots")
    hr.add_argument("scenario", metavar="SCENARIO", help=f"a scenario file, or a packaged name: {scenarios}")
    hr.add_argument("--out", required=True, metavar="DIR", help="output folder (required)")
    hr.add_argument(
        "--controller", default=None, metavar="NAME", help=f"{controllers} (default: the scenario's)"
    )
    hr.add_argument("--inprocess", action="store_true", help="no socket: same register encoding in-process")
    hr.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    hr.set_defaults(handler="shsts_rt.hil.runner:run_cli")
    hb = hcmd("bench", "every scenario with every controller; bench.json and bench.md")
    hb.add_argument("--out", required=True, metavar="DIR", help="output folder (required)")
    hb.add_argument(
        "--scenarios", default=None, metavar="DIR", help="scenario folder (default: the packaged ones)"
    )
    hb.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    hb.add_argument(
        "--robustness",
        default=None,
        metavar="DIR",
        help="robustness folder (default: <scenarios>/robustness)",
    )
    hb.add_argument("--no-robustness", action="store_true", help="skip the robustness rows")
    hb.add_argument(
        "--seeds",
        type=int,
        default=10,
        metavar="N",
        help="noisy scenarios over seeds 1..N (0: single seed; default 10)",
    )
    hb.add_argument(
        "--workers",
        type=_positive_int,
        default=None,
        metavar="N",
        help="processes for the seed runs (default: CPUs)",
    )
    hb.set_defaults(handler="shsts_rt.hil.bench:bench_cli")
    hc = hcmd(
        "campaign", "Monte Carlo: scenarios x controllers x plant draws x seeds; campaign.json/.md/.png"
    )
    hc.add_argument("spec", metavar="SPEC", help="campaign spec YAML (e.g. hil/campaigns/robustness.yaml)")
    hc.add_argument("--out", required=True, metavar="DIR", help="output folder (required; resumable)")
    hc.add_argument(
        "--workers", type=_positive_int, default=None, metavar="N", help="process pool size (default: CPUs)"
    )
    hc.add_argument(
        "--scheduler",
        default=None,
        metavar="ADDRESS",
        help="Dask scheduler address (pip install '.[campaign]')",
    )
    hc.add_argument(
        "--draws",
        type=_positive_int,
        default=None,
        metavar="N",
        help="the spec's first N draws (default: all)",
    )
    hc.add_argument(
        "--controllers", default=None, metavar="A,B", help="override the spec's controllers (comma-separated)"
    )
    hc.add_argument("--no-plots", action="store_true", help="skip the failure PNG")
    hc.set_defaults(handler="shsts_rt.hil.campaign:campaign_cli")
    hp = hcmd("pulses", "the air-pulse matrix: does a lean air upset that ends run the mixture rich?")
    hp.add_argument("--out", required=True, metavar="DIR", help="output folder (required)")
    hp.add_argument(
        "--controllers",
        default="nsmpc",
        metavar="A,B",
        help=f"comma-separated: {controllers} (default nsmpc)",
    )
    hp.add_argument(
        "--seeds", type=_positive_int, default=2, metavar="N", help="noise seeds 1..N (default 2)"
    )
    hp.add_argument(
        "--workers", type=_positive_int, default=None, metavar="N", help="process pool size (default: CPUs)"
    )
    hp.set_defaults(handler="shsts_rt.hil.pulses:pulses_cli")
    hs = hcmd("soak", "long lockstep run of the daemon with a random fault schedule")
    hs.add_argument("--ticks", type=_positive_int, default=86400, help="ticks to run (86400 = one day)")
    hs.add_argument("--seed", type=int, default=1, help="seed of the fault schedule")
    hs.add_argument("--out", required=True, metavar="DIR", help="output folder (required)")
    hs.set_defaults(handler="shsts_rt.hil.soak:soak_cli")

    bn = cmd("bench", "timing benchmark: tick compute time, lateness, Modbus cycle, memory")
    bn.add_argument("--quick", action="store_true", help="short runs (a minute instead of several)")
    bn.add_argument("--out", required=True, metavar="DIR", help="output folder (required)")
    bn.set_defaults(handler="shsts_rt.bench:bench_cli")

    from .identify.cli import add_parser as add_identify_parser  # shsts-rt identify (docs/identify.md)

    add_identify_parser(sub)
    return p


def _version() -> str:
    try:
        from importlib.metadata import version

        return version("shsts-rt")
    except Exception:
        from . import __version__

        return __version__


def _stdout_gone() -> None:
    """stdout was closed by the reader (``| head``): point it at /dev/null so the exit flush is quiet."""
    try:
        devnull = os.open(os.devnull, os.O_WRONLY)
        os.dup2(devnull, sys.stdout.fileno())
    except (OSError, ValueError, AttributeError):
        pass


def _say(command: str, text: str) -> None:
    with contextlib.suppress(OSError, ValueError, AttributeError):
        print(f"shsts-rt {command}: {text}", file=sys.stderr, flush=True)


# -- the wiring between the daemon and the simulator (the daemon never imports shsts_rt.sim) ----------------
def run_cli(ns: argparse.Namespace) -> int:
    """``shsts-rt run``: the daemon; with ``--emulator`` it starts the simulator's PLC server first."""
    from .daemon.app import run_cli as run_daemon_cli

    if not ns.emulator:
        return int(run_daemon_cli(ns))
    from .sim.rig import emulator_server

    return int(run_daemon_cli(ns, emulator_server))


def check_config_cli(ns: argparse.Namespace) -> int:
    """``shsts-rt check-config``: the daemon's check, with the simulator's plant schema for plant files."""
    from .daemon.config import check_config_cli as check
    from .sim.plant.config import PlantConfig

    return int(check(ns, {"plant": PlantConfig}))


def main(argv: Sequence[str] | None = None) -> int:
    args = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser(full_help=any(a in ("-h", "--help") for a in args))
    try:
        ns = parser.parse_args(args)
    except SystemExit as exc:  # argparse exits 2 on bad arguments, 0 on --help / --version
        return int(exc.code or 0)
    command = ns.command + (f" {ns.hil_command}" if getattr(ns, "hil_command", None) else "")
    module_name, func_name = ns.handler.split(":")
    try:
        func = getattr(importlib.import_module(module_name), func_name)
    except (ImportError, AttributeError) as exc:
        _say(command, f"not available in this build ({exc})")
        return EXIT_ERROR
    try:
        code = int(func(ns))
        if sys.stdout is not None:
            sys.stdout.flush()
        return code
    except KeyboardInterrupt:
        return EXIT_ERROR
    except BrokenPipeError:
        _stdout_gone()
        _say(command, "the output was closed before everything was written")
        return EXIT_ERROR
    except PermissionError as exc:
        _say(command, f"permission denied: {exc.filename or exc}")
        return EXIT_ERROR
    except OSError as exc:
        where = f"{exc.filename}: " if exc.filename else ""
        _say(command, f"{where}{exc.strerror or exc}")
        return EXIT_ERROR
    except Exception as exc:  # a bug: still one sentence; the traceback on request
        if os.environ.get("SHSTS_RT_DEBUG"):
            raise
        _say(command, f"internal error {type(exc).__name__}: {exc} (SHSTS_RT_DEBUG=1 shows the traceback)")
        return EXIT_ERROR


if __name__ == "__main__":
    raise SystemExit(main())
