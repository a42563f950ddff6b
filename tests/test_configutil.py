"""The shared configuration builder: every problem, with its key path, collected in one error."""

import dataclasses
from dataclasses import dataclass, field
from typing import Literal

import pytest

from shsts_rt import configutil
from shsts_rt.configutil import ConfigError, rng


@dataclass(frozen=True)
class Inner:
    gain: float = field(default=1.0, metadata=rng(gt=0))
    mode: Literal["a", "b"] = "a"


@dataclass(frozen=True)
class Outer:
    period_s: float = field(metadata=rng(gt=0))
    inner: Inner = field(default_factory=Inner)
    centres: tuple[float, ...] = (0.0,)
    name: str | None = None
    lo: float = 0.0
    hi: float = 1.0

    def check(self):
        return [("lo", f"must be below hi ({self.lo} >= {self.hi})")] if self.lo >= self.hi else []


def test_valid_with_defaults():
    o = configutil.build(Outer, {"period_s": 1, "centres": [1, 2]})
    assert o == Outer(period_s=1.0, centres=(1.0, 2.0))
    assert isinstance(o.period_s, float)


def test_every_problem_listed_with_path():
    with pytest.raises(ConfigError) as ei:
        configutil.build(
            Outer,
            {"period": 1, "inner": {"gain": -1, "mode": "c", "extra": 1}, "centres": [1, "x"], "name": 3},
            source="f.yaml",
        )
    lines = ei.value.lines()
    assert "f.yaml: period: unknown key (did you mean 'period_s'?)" in lines
    assert "f.yaml: period_s: missing required key" in lines
    assert "f.yaml: inner.gain: must be > 0, got -1.0" in lines
    assert "f.yaml: inner.mode: must be one of 'a', 'b', got 'c'" in lines
    assert "f.yaml: inner.extra: unknown key (known keys: gain, mode)" in lines
    assert "f.yaml: centres[1]: must be a number, got 'x'" in lines
    assert "f.yaml: name: must be a string, got 3" in lines


def test_booleans_and_nan_are_not_numbers():
    with pytest.raises(ConfigError) as ei:
        configutil.build(Outer, {"period_s": True})
    assert "period_s: must be a number, got True" in str(ei.value)
    with pytest.raises(ConfigError) as ei:
        configutil.build(Outer, {"period_s": float("nan")})
    assert "period_s: must be a finite number" in str(ei.value)


def test_cross_field_check_runs_after_fields():
    with pytest.raises(ConfigError) as ei:
        configutil.build(Outer, {"period_s": 1, "lo": 2, "hi": 1})
    assert str(ei.value) == "lo: must be below hi (2.0 >= 1.0)"


def test_yaml_syntax_error_names_file_and_line(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_text("period_s: 1\ninner: {gain: 2\n")
    with pytest.raises(ConfigError) as ei:
        configutil.load(Outer, p)
    assert str(ei.value).startswith(f"{p}: <top level>: YAML syntax error at line")


def test_yaml_python_tags_are_refused(tmp_path):
    p = tmp_path / "evil.yaml"
    p.write_text("period_s: !!python/object/apply:os.system ['true']\n")
    with pytest.raises(ConfigError):
        configutil.load(Outer, p)


def test_replace_path_revalidates():
    o = configutil.build(Outer, {"period_s": 1})
    assert configutil.replace_path(o, "inner.gain", 3.0).inner.gain == 3.0
    with pytest.raises(ConfigError):
        configutil.replace_path(o, "inner.gain", -3.0)


def test_duplicate_yaml_keys_are_refused_with_line(tmp_path):
    p = tmp_path / "dup.yaml"
    p.write_text("period_s: 1\ninner:\n  gain: 1\n  gain: 2\n")
    with pytest.raises(ConfigError) as ei:
        configutil.load(Outer, p)
    assert "found duplicate key 'gain'" in str(ei.value) and "line 4" in str(ei.value)


@dataclass(frozen=True)
class WithInternal:
    a: float = 1.0
    origin: str | None = field(default=None, metadata={"internal": True})


def test_internal_fields_are_not_file_keys():
    with pytest.raises(ConfigError) as ei:
        configutil.build(WithInternal, {"origin": "x"})
    assert str(ei.value) == "origin: unknown key (known keys: a)"


def test_internal_fields_survive_replace_path_and_stay_out_of_to_dict():
    o = dataclasses.replace(configutil.build(WithInternal, {"a": 2}), origin="f.yaml")
    assert configutil.to_dict(o) == {"a": 2.0}
    o2 = configutil.replace_path(o, "a", 3.0)
    assert (o2.a, o2.origin) == (3.0, "f.yaml")
