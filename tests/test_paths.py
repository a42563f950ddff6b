"""Default paths (shsts_rt/paths.py): packaged defaults, the configuration search order, file keys
relative to the configuration file, scenarios by name or path."""

from __future__ import annotations

import sqlite3
from pathlib import Path

import pytest

from shsts_rt import cli, paths
from shsts_rt.daemon.config import load_daemon_config

REPO = Path(__file__).resolve().parent.parent


def test_packaged_defaults_are_the_repository_folders_not_copies():
    # editable install: the package data *is* config/ and hil/scenarios/ (mapped, not duplicated)
    assert paths.defaults_dir().resolve() == (REPO / "config").resolve()
    assert paths.scenario_dir().resolve() == (REPO / "hil" / "scenarios").resolve()
    for name in paths.DEFAULT_FILES:
        assert paths.default_file(name).is_file()


def test_config_search_order(monkeypatch, tmp_path):
    etc = tmp_path / "etc.yaml"
    env = tmp_path / "env.yaml"
    monkeypatch.setattr(paths, "ETC_CONFIG", etc)
    monkeypatch.delenv(paths.CONFIG_ENV, raising=False)
    assert paths.find_config(None) == (paths.default_file("shsts-rt.yaml"), "packaged default")
    etc.write_text("{}\n")
    assert paths.find_config(None) == (etc, str(etc))
    monkeypatch.setenv(paths.CONFIG_ENV, str(env))
    assert paths.find_config(None) == (env, "$SHSTS_RT_CONFIG")
    assert paths.find_config("x.yaml") == (Path("x.yaml"), "--config")


def test_file_keys_are_relative_to_the_config_file(tmp_path):
    d = tmp_path / "site"
    d.mkdir()
    (d / "my-plc.yaml").write_text(paths.default_file("plc.yaml").read_text())
    (d / "seed.yaml").write_text("fuel_lpm: 4.0\nair_kg_s: 1.0\nafr: 14.7\n")
    cfg_file = d / "shsts-rt.yaml"
    cfg_file.write_text("plc: {map: my-plc.yaml}\noperator: {setpoints_seed: seed.yaml}\n")
    cfg = load_daemon_config(cfg_file)
    assert cfg.plc_map_path() == d / "my-plc.yaml"
    assert cfg.setpoints_seed_path() == d / "seed.yaml"
    assert cfg.plant_path() == paths.default_file("plant.yaml")  # "" = the packaged copy
    # the daemon starts from that seed
    state = tmp_path / "state"
    argv = ["run", "--config", str(cfg_file), "--emulator", "--ticks", "2", "--wall-period", "0.01"]
    assert cli.main([*argv, "--state-dir", str(state)]) == 0
    row = sqlite3.connect(state / "historian.sqlite").execute("SELECT sp_fuel_lpm FROM ticks").fetchone()
    assert row[0] == pytest.approx(4.0)


def test_missing_file_key_is_a_config_problem(tmp_path):
    f = tmp_path / "c.yaml"
    f.write_text("operator: {setpoints_seed: nope.yaml}\nemulator: {plant: /no/plant.yaml}\n")
    with pytest.raises(Exception) as e:
        load_daemon_config(f)
    text = str(e.value)
    assert "operator.setpoints_seed: file not found" in text and "emulator.plant: file not found" in text


def test_scenario_by_name_or_path(tmp_path):
    assert paths.resolve_scenario("fig3_fuel_step") == paths.scenario_dir() / "fig3_fuel_step.yaml"
    assert paths.resolve_scenario("fig3_fuel_step.yaml") == paths.scenario_dir() / "fig3_fuel_step.yaml"
    own = tmp_path / "mine.yaml"
    own.write_text("x: 1\n")
    assert paths.resolve_scenario(str(own)) == own
    with pytest.raises(FileNotFoundError, match="known: .*fig3_fuel_step.*programmes/<name>"):
        paths.resolve_scenario("fig99")
    # a packaged folder's scenario by its folder and name (hil run robustness/nominal)
    d = paths.scenario_dir()
    assert paths.resolve_scenario("robustness/nominal") == d / "robustness" / "nominal.yaml"
    assert paths.resolve_scenario("programmes/step_down_up.yaml") == d / "programmes" / "step_down_up.yaml"
    assert {"control", "programmes", "robustness"} <= set(paths.scenario_folders())
    for bad in ("../robustness/nominal", "robustness/x/nominal", "robustness/missing"):
        with pytest.raises(FileNotFoundError, match="neither a file nor a packaged scenario"):
            paths.resolve_scenario(bad)
