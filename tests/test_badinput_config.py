"""Bad configuration input (issue 6, part 3): the corpus in ``tests/badconfigs/`` (wrong types, unknown,
missing and misspelt keys, overlapping registers, inverted limits, timeout >= period, unsafe AFR limits,
YAML syntax errors, a Python-object tag), each refused with one line per problem that names the file and
the key path, by ``shsts-rt check-config`` and by ``shsts-rt run`` (which then starts nothing and writes
nothing).

Each corpus file starts with ``# expect: <key path or phrase>``: the text the first problem line must
contain after the file name.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from shsts_rt.cli import main
from shsts_rt.daemon.config import check_file, load_daemon_config

CORPUS = sorted((Path(__file__).parent / "badconfigs").glob("*.yaml"))
PWNED = Path("/tmp/shsts-rt-pwned")


def _expect(path: Path) -> str:
    first = path.read_text(encoding="utf-8").splitlines()[0]
    assert first.startswith("# expect: "), f"{path.name}: first line must be '# expect: ...'"
    return first.removeprefix("# expect: ").strip()


def test_corpus_is_big_enough_and_covers_every_kind():
    assert len(CORPUS) >= 20
    kinds = {check_file(p)[0] for p in CORPUS}
    assert {"daemon", "plc", "setpoints", "unknown"} <= kinds  # "unknown": YAML that does not even parse


@pytest.mark.parametrize("path", CORPUS, ids=lambda p: p.stem)
def test_check_config_refuses_with_one_line_naming_the_key(path, capsys):
    expect = _expect(path)
    kind, lines = check_file(path)
    assert lines, f"{path.name} was accepted"
    for line in lines:
        assert "\n" not in line and line.startswith(f"{path}: "), line
    assert expect in lines[0].removeprefix(f"{path}: "), (expect, lines)
    code = main(["check-config", str(path)])
    out, err = capsys.readouterr()
    assert code == 2 and out == ""
    err_lines = err.strip().splitlines()
    assert err_lines[: len(lines)] == lines
    assert err_lines[-1].endswith(f"{len(lines)} problem(s) in this {kind} file")
    assert not PWNED.exists()  # the !!python tag was never constructed


@pytest.mark.parametrize(
    "path", [p for p in CORPUS if check_file(p)[0] in ("daemon", "unknown")], ids=lambda p: p.stem
)
def test_run_refuses_the_same_file_and_starts_nothing(path, tmp_path, capsys):
    state = tmp_path / "state"
    code = main(["run", "--config", str(path), "--state-dir", str(state), "--ticks", "1", "--quiet"])
    err = capsys.readouterr().err
    assert code == 2
    assert _expect(path) in err and str(path) in err
    assert not state.exists()  # refused before anything was created


def test_run_with_bad_setpoints_file_refuses_and_keeps_the_file(tmp_path, capsys):
    state = tmp_path / "state"
    state.mkdir()
    bad = (Path(__file__).parent / "badconfigs" / "31_setpoints_rich_mixture.yaml").read_bytes()
    (state / "setpoints.yaml").write_bytes(bad)
    code = main(
        ["run", "--emulator", "--state-dir", str(state), "--ticks", "1", "--wall-period", "0.01", "--quiet"]
    )
    assert code == 2
    assert "rich mixture" in capsys.readouterr().err
    assert (state / "setpoints.yaml").read_bytes() == bad  # nothing the operator wrote is lost
    assert not (state / "historian.sqlite").exists()


# ------------------------------------------------------------------------------------------ the open gaps
def test_grossly_rich_envelope_minimum_is_refused(tmp_path):
    p = tmp_path / "rich.yaml"
    p.write_text(
        "control:\n  envelope:\n    afr_min: 5.0\nlimits:\n  afr_guard: 5.0\noperator:\n  afr_max: 80\n"
    )
    kind, lines = check_file(p)
    assert lines and "afr_min" in lines[0]


def test_duplicate_keys_are_refused(tmp_path):
    p = tmp_path / "dup.yaml"
    p.write_text("plc:\n  timeout_s: 0.1\n  timeout_s: 0.2\n")
    with pytest.raises(Exception, match="timeout_s"):
        load_daemon_config(p)
