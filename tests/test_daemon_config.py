"""Daemon configuration, check-config, historian storage."""

from __future__ import annotations

import csv
import io
import math
import sqlite3

from shsts_rt import cli
from shsts_rt.daemon.config import load_daemon_config
from shsts_rt.daemon.historian import Historian, export_csv


def test_shipped_files_are_valid(capsys):
    for f in ("config/shsts-rt.yaml", "config/setpoints.yaml", "config/plc.yaml"):
        assert cli.main(["check-config", f]) == 0, capsys.readouterr().err
    cfg = load_daemon_config()
    assert cfg.loop.period_s == cfg.control.period_s == 1.0
    assert 3 * cfg.plc.timeout_s < cfg.loop.tick_budget * cfg.loop.period_s


def test_check_config_lists_every_problem_with_its_key_path(tmp_path, capsys):
    p = tmp_path / "bad.yaml"
    p.write_text(
        "plc: {port: 0, timeout_s: 0.5}\n"
        "loop: {period_s: 1.0}\n"
        "quality: {fuel_range_lpm: [5, 1]}\n"
        "fallback: {hold_tiks: 3}\n"
        "operator: {socket_mode: 0666}\n"
        "control: {fuel: {rbf: {eta: -1}}}\n"
    )
    assert cli.main(["check-config", str(p)]) == 2
    err = capsys.readouterr().err
    for key in (
        "plc.port",
        "quality.fuel_range_lpm",
        "fallback.hold_tiks",
        "operator.socket_mode",
        "control.fuel.rbf.eta",
    ):
        assert f"{p}: {key}" in err, (key, err)
    p.write_text("plc: {timeout_s: 0.5}\n")  # valid fields, but 3 x 0.5 s does not fit in 0.8 x 1 s
    assert cli.main(["check-config", str(p)]) == 2
    assert "plc.timeout_s" in capsys.readouterr().err
    p.write_text("plc: [unclosed\n")
    assert cli.main(["check-config", str(p)]) == 2
    assert "YAML syntax error at line" in capsys.readouterr().err


def test_historian_adds_columns_keeps_nan_and_exports(tmp_path):
    h = Historian(tmp_path / "h.sqlite")
    h.record({"time": 10.0, "k": 0, "fuel_lpm": 1.0, "q_fuel": "GOOD"})
    h.record({"time": 11.0, "k": 1, "fuel_lpm": math.nan, "q_fuel": "BAD", "c_new": 2.5, "link": True})
    mode = h.db.execute("PRAGMA journal_mode").fetchone()[0]
    h.close()
    assert mode == "wal"
    db = sqlite3.connect(tmp_path / "h.sqlite")
    rows = db.execute("SELECT k, fuel_lpm, c_new, link FROM ticks ORDER BY id").fetchall()
    assert rows == [(0, 1.0, None, None), (1, "nan", 2.5, 1)]
    out = io.StringIO()
    assert export_csv(tmp_path / "h.sqlite", out, since=10.5) == 1
    rec = list(csv.DictReader(io.StringIO(out.getvalue())))
    assert rec[0]["k"] == "1" and rec[0]["q_fuel"] == "BAD"
