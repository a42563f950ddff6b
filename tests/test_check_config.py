"""check-config: cross-field rules run on everything that parsed, beside the field errors (one run lists
every problem); the control period is given once (loop.period_s; control.period_s follows it)."""

from __future__ import annotations

import pytest

from shsts_rt import cli
from shsts_rt.configutil import ConfigError
from shsts_rt.daemon.config import load_daemon_config


def test_field_and_cross_field_problems_in_one_run(tmp_path, capsys):
    f = tmp_path / "d.yaml"
    f.write_text("plc: {port: 0, timeout_s: 0.5}\nlimits: {afr_guard: 14.5}\nquality: {stale_ticks: x}\n")
    assert cli.main(["check-config", str(f)]) == 2
    err = capsys.readouterr().err
    assert "plc.port: must be > 0" in err  # field errors ...
    assert "quality.stale_ticks: must be an integer" in err
    assert "plc.timeout_s: connect + read" in err  # ... and the cross-field rules, at once
    assert "limits.afr_guard: must not exceed control.envelope.afr_min" in err
    assert err.strip().splitlines()[-1].endswith("4 problem(s) in this daemon file")


def test_cross_rule_on_a_broken_field_is_not_reported_twice(tmp_path):
    f = tmp_path / "d.yaml"
    f.write_text("plc: {timeout_s: abc}\n")
    with pytest.raises(ConfigError) as e:
        load_daemon_config(f)
    assert [p.path for p in e.value.problems] == ["plc.timeout_s"]


def test_period_is_given_once(tmp_path):
    f = tmp_path / "d.yaml"
    f.write_text("loop: {period_s: 1.0}\ncontrol: {period_s: 2.0}\n")
    with pytest.raises(ConfigError) as e:
        load_daemon_config(f)
    (p,) = e.value.problems
    assert p.path == "control.period_s"
    assert "given once, as loop.period_s" in p.message and "set loop.period_s: 2.0" in p.message
    g = tmp_path / "g.yaml"
    g.write_text("loop: {period_s: 2.0, tick_budget: 0.8}\n")
    cfg = load_daemon_config(g)
    assert cfg.control.period_s == cfg.loop.period_s == 2.0  # derived


def test_check_config_without_a_file_checks_what_run_would_use(monkeypatch, tmp_path, capsys):
    f = tmp_path / "site.yaml"
    f.write_text("plc: {host: 192.168.10.5}\n")
    monkeypatch.setenv("SHSTS_RT_CONFIG", str(f))
    assert cli.main(["check-config"]) == 0
    out = capsys.readouterr().out
    assert f"checking {f} ($SHSTS_RT_CONFIG)" in out and "valid daemon configuration" in out
