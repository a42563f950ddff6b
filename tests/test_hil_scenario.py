"""HIL scenario files: every shipped scenario loads; a bad one is refused with every problem's key path."""

from __future__ import annotations

from pathlib import Path

import pytest

from shsts_rt.configutil import ConfigError
from shsts_rt.hil.scenario import METRIC_KEYS, load_scenario, scenario_paths

PAPER_FIGURES = {"Fig. 3", "Fig. 4", "Fig. 5", "Fig. 6", "Fig. 7", "Fig. 8", "Fig. 10", "Fig. 11", "Fig. 12"}


def _write(tmp_path: Path, name: str, text: str) -> Path:
    p = tmp_path / f"{name}.yaml"
    p.write_text(text)
    return p


def test_every_paper_figure_has_a_scenario_named_after_it():
    scenarios = [load_scenario(p) for p in scenario_paths()]
    assert {s.figure for s in scenarios} == PAPER_FIGURES
    for s in scenarios:
        number = s.figure.split()[-1]
        assert s.name.startswith(f"fig{number}_"), s.name
        assert s.checks, f"{s.name} has no acceptance checks"
        assert all(c.metric in METRIC_KEYS for c in s.checks)


def test_scenarios_are_listed_in_figure_order():
    names = [p.stem for p in scenario_paths()]
    numbers = [int(n.split("_")[0][3:]) for n in names]
    assert numbers == sorted(numbers)


def test_bad_scenario_lists_every_problem_with_its_key(tmp_path):
    p = _write(
        tmp_path,
        "figx",
        """
duration_s: -5
setpoints:
  - {t_s: 3, fuel_lpm: -1}
disturbances: [{channel: oil, t_s: 1, offset_v: 0.1}]
checks:
  - {metric: fuel.overshot_pct, max: 1}
  - {metric: fuel.iae}
controller: fancy
runz: []
""",
    )
    with pytest.raises(ConfigError) as ei:
        load_scenario(p)
    text = str(ei.value)
    for fragment in (
        "runz: unknown key",
        "duration_s: must be > 0",
        "setpoints[0].fuel_lpm: must be >= 0",
        "disturbances[0].channel: must be one of 'fuel', 'air'",
        "checks[0].metric: unknown metric 'fuel.overshot_pct' (did you mean 'fuel.overshoot_pct'?)",
        "checks[1]: has no limit",
        "controller: unknown controller 'fancy'",
    ):
        assert fragment in text, f"{fragment!r} missing from:\n{text}"
    assert all(line.startswith(str(p)) for line in ei.value.lines())


def test_cross_field_rules(tmp_path):
    p = _write(
        tmp_path,
        "figy",
        """
name: something_else
duration_s: 50
setpoints:
  - {t_s: 0, fuel_lpm: 1.0, air_kg_s: 1.0}
  - {t_s: 60, fuel_lpm: 2.0}
runs: [{name: a}, {name: a}]
checks:
  - {metric: fuel.iae, run: b, max: 1}
  - {metric: coordination.rich_time_s, max: 0}
""",
    )
    with pytest.raises(ConfigError) as ei:
        load_scenario(p)
    text = str(ei.value)
    for fragment in (
        "name: must equal the file name 'figy'",
        "setpoints[1].t_s: is at or after the end of the run",
        "runs[1].name: duplicate run name 'a'",
        "checks[0].run: unknown run 'b'",
        "checks[1].metric: is a coordination metric",
    ):
        assert fragment in text, f"{fragment!r} missing from:\n{text}"


def test_misspelt_plant_and_control_overrides_are_reported_before_running(tmp_path):
    p = _write(
        tmp_path,
        "figz",
        """
duration_s: 50
setpoints: [{t_s: 0, fuel_lpm: 1.0, air_kg_s: 1.0}]
plant: {fuel.a1_scael: 1.2, fuel.a1_scale: 50}
runs:
  - {name: main, control: {coordinator.enabld: false, fuel.rbf.eta: -1}}
checks: [{metric: fuel.iae, max: 1}]
""",
    )
    with pytest.raises(ConfigError) as ei:
        load_scenario(p)
    text = str(ei.value)
    for fragment in (
        "plant.fuel.a1_scael: unknown key",
        "plant.fuel.a1_scale: must be <= 10",
        "runs[0].control.coordinator.enabld: unknown key",
        "runs[0].control.fuel.rbf.eta: must be > 0",
    ):
        assert fragment in text, f"{fragment!r} missing from:\n{text}"


def test_yaml_syntax_error_names_the_line(tmp_path):
    p = _write(tmp_path, "figs", "duration_s: 10\nsetpoints: [\n")
    with pytest.raises(ConfigError) as ei:
        load_scenario(p)
    assert "YAML syntax error at line" in str(ei.value)
