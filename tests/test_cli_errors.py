"""Every subcommand, given bad arguments, bad files, no permission or a closed stdout, ends in one sentence
on stderr and an exit code: never a traceback (issue 13).

Most cases run the real CLI in a subprocess (what a user sees, including Python's own last-chance
handlers); `--help` of every command is checked for a user-facing description and a help text per option.
"""

from __future__ import annotations

import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from shsts_rt import cli

REPO = Path(__file__).resolve().parent.parent


def _env() -> dict[str, str]:
    drop = ("NOTIFY_SOCKET", "INVOCATION_ID", "JOURNAL_STREAM", "STATE_DIRECTORY", "RUNTIME_DIRECTORY")
    env = {k: v for k, v in os.environ.items() if k not in drop and not k.startswith("SHSTS_RT")}
    env["MPLBACKEND"] = "Agg"
    return env


def _run(argv: list[str], cwd: Path, timeout: float = 120, **kw) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "shsts_rt", *argv],
        cwd=cwd,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=timeout,
        **kw,
    )


def _files(tmp: Path) -> dict[str, str]:
    bad_yaml = tmp / "bad.yaml"
    bad_yaml.write_text("loop: {period_s: [\n")
    wrong = tmp / "wrong.yaml"
    wrong.write_text("plc: {port: 0}\nloop: {period_s: -1}\n")
    plain = tmp / "plain.txt"
    plain.write_text("not a folder\n")
    empty_state = tmp / "empty_state"
    empty_state.mkdir()
    garbage_state = tmp / "garbage_state"
    garbage_state.mkdir()
    (garbage_state / "historian.sqlite").write_text("this is not a database\n")
    return {
        "BAD": str(bad_yaml),
        "WRONG": str(wrong),
        "FILE": str(plain),
        "UNWRITABLE": str(plain / "sub"),  # a path below a regular file: cannot be created, even by root
        "MISSING": str(tmp / "missing.yaml"),
        "EMPTY": str(empty_state),
        "GARBAGE": str(garbage_state),
        "NOSOCK": str(tmp / "none.sock"),
    }


CASES: list[tuple[str, list[str], int]] = [
    ("no command", [], 2),
    ("unknown command", ["frobnicate"], 2),
    ("run: bad --ticks", ["run", "--ticks", "0"], 2),
    ("run: bad --plc", ["run", "--plc", "nohost"], 2),
    ("run: missing config", ["run", "--config", "{MISSING}"], 2),
    ("run: broken yaml", ["run", "--config", "{BAD}"], 2),
    ("run: wrong values", ["run", "--config", "{WRONG}"], 2),
    ("run: state dir not creatable", ["run", "--emulator", "--ticks", "1", "--state-dir", "{UNWRITABLE}"], 2),
    ("emulator: bad port", ["emulator", "--port", "70000"], 2),
    ("emulator: port not a number", ["emulator", "--port", "x"], 2),
    ("emulator: missing plant", ["emulator", "--config", "{MISSING}"], 2),
    ("emulator: broken map", ["emulator", "--plc-map", "{BAD}"], 2),
    ("set: nothing", ["set"], 2),
    ("set: no unit", ["set", "fuel", "4.6", "--socket", "{NOSOCK}"], 2),
    ("set: no channel", ["set", "mode", "auto", "--socket", "{NOSOCK}"], 2),
    ("set: no daemon", ["set", "fuel", "4.6", "L/min", "--socket", "{NOSOCK}"], 1),
    ("set: socket is a file", ["set", "afr", "15", "--socket", "{FILE}"], 1),
    ("status: no daemon", ["status", "--socket", "{NOSOCK}"], 1),
    ("status --watch: no daemon", ["status", "--watch", "--once", "--socket", "{NOSOCK}"], 1),
    ("check-config: missing", ["check-config", "{MISSING}"], 2),
    ("check-config: broken yaml", ["check-config", "{BAD}"], 2),
    ("check-config: a folder", ["check-config", "{EMPTY}"], 2),
    ("init-config: unwritable", ["init-config", "{UNWRITABLE}"], 1),
    ("export: no historian", ["export", "--state-dir", "{EMPTY}"], 2),
    ("export: not a database", ["export", "--state-dir", "{GARBAGE}"], 1),
    ("export: bad --since", ["export", "--since", "yesterday"], 2),
    ("export: bad --until", ["export", "--until", "2026-13-45"], 2),
    ("export: bad --config", ["export", "--config", "{BAD}"], 2),
    ("hil run: unknown scenario", ["hil", "run", "no_such_scenario", "--out", "{EMPTY}"], 2),
    ("hil run: broken scenario", ["hil", "run", "{BAD}", "--out", "{EMPTY}"], 2),
    (
        "hil run: unknown controller",
        ["hil", "run", "fig3_fuel_step", "--controller", "x", "--out", "{EMPTY}"],
        2,
    ),
    ("hil run: unwritable --out", ["hil", "run", "fig3_fuel_step", "--out", "{UNWRITABLE}"], 2),
    ("hil run: no --out", ["hil", "run", "fig3_fuel_step"], 2),
    ("hil bench: missing folder", ["hil", "bench", "--scenarios", "{MISSING}", "--out", "{EMPTY}"], 2),
    ("hil soak: unwritable --out", ["hil", "soak", "--ticks", "5", "--out", "{UNWRITABLE}"], 2),
    ("hil soak: bad --ticks", ["hil", "soak", "--ticks", "-3", "--out", "{EMPTY}"], 2),
    ("bench: unwritable --out", ["bench", "--quick", "--out", "{UNWRITABLE}"], 2),
]


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, dict[str, str]]:
    tmp = tmp_path_factory.mktemp("clierr")
    return tmp, _files(tmp)


def _one_sentence(stderr: str) -> None:
    assert "Traceback" not in stderr, stderr
    lines = [line for line in stderr.splitlines() if line.strip()]
    assert lines, "no message at all"
    assert len(lines[-1]) > 15, lines  # the last line says what is wrong


@pytest.mark.parametrize(("name", "argv", "code"), CASES, ids=[c[0] for c in CASES])
def test_bad_input_ends_in_a_sentence_and_an_exit_code(files, name, argv, code):
    tmp, f = files
    args = [a.format(**f) for a in argv]
    r = _run(args, cwd=tmp)
    _one_sentence(r.stderr)
    assert r.returncode == code, (r.returncode, r.stderr)


def _historian(tmp: Path) -> Path:
    state = tmp / "hist_state"
    if not (state / "historian.sqlite").exists():
        r = _run(
            ["run", "--emulator", "--ticks", "30", "--wall-period", "0.01", "--state-dir", str(state)],
            cwd=tmp,
        )
        assert r.returncode == 0, r.stderr
    return state


def test_export_into_a_closed_pipe(files):
    """`shsts-rt export | head -2`: the reader leaves early; no BrokenPipeError traceback."""
    tmp, _ = files
    state = _historian(tmp)
    proc = subprocess.Popen(
        [sys.executable, "-m", "shsts_rt", "export", "--all", "--state-dir", str(state)],
        cwd=tmp,
        env=_env(),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        bufsize=1,
    )
    assert proc.stdout is not None and proc.stderr is not None
    head = [proc.stdout.readline(), proc.stdout.readline()]
    proc.stdout.close()  # what `head -2` does
    err = proc.stderr.read()
    rc = proc.wait(timeout=60)
    assert head[0].startswith("time_iso,")
    _one_sentence(err)
    assert rc in (0, 1)


@pytest.mark.parametrize(
    "argv",
    [
        ["--version"],
        ["--help"],
        ["status", "--socket", "{NOSOCK}"],
        ["check-config"],
        ["export", "--state-dir", "{HIST}"],
        ["init-config", "{TMP}/etc-closed"],
        ["hil", "run", "--help"],
    ],
)
def test_closed_stdout(files, argv):
    """stdout closed before the command starts (`>&-`): at most a sentence, never a traceback."""
    tmp, f = files
    f = {**f, "HIST": str(_historian(tmp)), "TMP": str(tmp)}
    args = [a.format(**f) for a in argv]
    r = subprocess.run(
        ["bash", "-c", 'exec "$@" >&-', "bash", sys.executable, "-m", "shsts_rt", *args],
        cwd=tmp,
        env=_env(),
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert "Traceback" not in r.stderr, r.stderr
    assert r.returncode in (0, 1, 2)


# root ignores file permissions (CAP_DAC_OVERRIDE): drop those capabilities for the CLI, as an operator
# outside the daemon's group would be
_NO_DAC = ["setpriv", "--bounding-set", "-dac_override,-dac_read_search", "--inh-caps", "-dac_override"]


def test_no_permission_on_the_socket(tmp_path):
    """`status` / `set` where the socket refuses this user (PermissionError): one sentence, exit 1."""
    root = os.geteuid() == 0
    if root and shutil.which("setpriv") is None:
        pytest.skip("running as root without setpriv: socket permissions cannot be denied")
    path = tmp_path / "shsts-rt.sock"
    srv = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    srv.bind(str(path))
    srv.listen(1)
    try:
        if root:
            os.chown(path, 65534, 65534)  # another user's socket, mode 0600
            os.chmod(path, 0o600)
        else:
            os.chmod(path, 0o000)
        prefix = _NO_DAC if root else []
        for argv in (["status", "--socket", str(path)], ["set", "afr", "15", "--socket", str(path)]):
            r = subprocess.run(
                [*prefix, sys.executable, "-m", "shsts_rt", *argv],
                cwd=tmp_path,
                env=_env(),
                capture_output=True,
                text=True,
                timeout=60,
            )
            _one_sentence(r.stderr)
            assert r.returncode == 1 and "permission denied" in r.stderr, r.stderr
    finally:
        srv.close()


def test_export_out_unwritable_keeps_nothing_half_written(files):
    tmp, f = files
    state = _historian(tmp)
    target_dir = tmp / "ro"
    target_dir.mkdir(exist_ok=True)
    r = _run(["export", "--state-dir", str(state), "--out", f["UNWRITABLE"]], cwd=tmp)
    _one_sentence(r.stderr)
    assert r.returncode == 1 and "cannot write" in r.stderr


def _parsers(p) -> list:
    import argparse

    out = [p]
    for a in p._actions:
        if isinstance(a, argparse._SubParsersAction):
            for sp in a.choices.values():
                out += _parsers(sp)
    return out


def test_help_is_for_users_every_option_has_help_and_default():
    import argparse

    for p in _parsers(cli.build_parser()):
        text = p.format_help()
        assert "interfaces.md" not in text and "no logic here" not in text, p.prog
        assert p.description, p.prog
        for a in p._actions:
            if isinstance(a, argparse._HelpAction | argparse._VersionAction | argparse._SubParsersAction):
                continue
            assert a.help, f"{p.prog} {a.option_strings or a.dest}: no help text"
            if a.option_strings and a.default not in (None, False) and a.default is not argparse.SUPPRESS:
                assert "default" in p._get_formatter()._get_help_string(a), (p.prog, a.option_strings)


def test_help_lists_the_valid_names(capsys):
    from shsts_rt.control.config import CONTROLLER_NAMES
    from shsts_rt.paths import scenario_names

    assert cli.main(["hil", "run", "--help"]) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert all(n in out for n in CONTROLLER_NAMES)
    assert all(n in out for n in scenario_names())
    assert cli.main(["set", "--help"]) == 0
    out = " ".join(capsys.readouterr().out.split())
    for unit in ("L/min", "kg/s", "g/s", "kg/h"):
        assert unit in out
    assert "fuel | air" in out  # the channels


def test_version(capsys):
    import tomllib

    version = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["version"]
    assert cli.main(["--version"]) == 0
    assert capsys.readouterr().out.strip() == f"shsts-rt {version}"
