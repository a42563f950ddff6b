"""Typed configuration loading: YAML (``yaml.safe_load`` only) into frozen dataclasses.

Every configuration object in shsts-rt (plant, register map, controllers, daemon, HIL scenarios) is a
frozen dataclass built by :func:`build`. The builder walks the dataclass's type hints, so one piece of
code gives every file the same behaviour:

* unknown keys, missing keys, wrong types, non-finite numbers and out-of-range values are all reported;
* every problem carries its key path (``controllers.fuel.eta``) and the file it came from;
* all problems are collected before raising, so ``shsts-rt check-config`` can list them in one go.

Range limits are given as field metadata: ``field(default=1.0, metadata=rng(ge=0, lt=10))``.
Cross-field rules go in a ``check(self) -> list[tuple[str, str]]`` method on the dataclass that returns
``(relative_key, message)`` pairs; it runs only when the fields themselves were valid.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import sys
import types
import typing
from collections.abc import Mapping
from pathlib import Path
from typing import Any, Literal, TypeVar, get_args, get_origin, get_type_hints

import yaml

T = TypeVar("T")


@dataclasses.dataclass(frozen=True)
class Problem:
    path: str
    message: str

    def __str__(self) -> str:
        return f"{self.path or '<top level>'}: {self.message}"


class ConfigError(ValueError):
    """One or more configuration problems, each with its key path."""

    def __init__(self, problems: list[Problem], source: str | None = None) -> None:
        self.problems = list(problems)
        self.source = source
        super().__init__(self.__str__())

    def lines(self) -> list[str]:
        prefix = f"{self.source}: " if self.source else ""
        return [f"{prefix}{p}" for p in self.problems]

    def __str__(self) -> str:
        return "\n".join(self.lines())

    def report(self, prefix: str = "") -> int:
        """Print every problem to stderr, one line each; return exit code 2 (bad configuration)."""
        for line in self.lines():
            print(f"{prefix}{line}", file=sys.stderr)
        return 2


def rng(
    *, ge: float | None = None, gt: float | None = None, le: float | None = None, lt: float | None = None
) -> dict[str, float]:
    """Field metadata for a numeric range: ``field(default=..., metadata=rng(ge=0, le=10))``."""
    return {k: v for k, v in {"ge": ge, "gt": gt, "le": le, "lt": lt}.items() if v is not None}


class _UniqueKeyLoader(yaml.SafeLoader):
    """``yaml.SafeLoader`` that refuses duplicate mapping keys (plain safe_load keeps the last silently,
    so an operator's earlier value would be lost without a word)."""

    def construct_mapping(self, node: yaml.MappingNode, deep: bool = False) -> dict[Any, Any]:
        seen: dict[Any, Any] = {}
        for key_node, _ in node.value:
            key = self.construct_object(key_node, deep=deep)  # type: ignore[no-untyped-call]
            if key in seen:
                raise yaml.constructor.ConstructorError(
                    "while constructing a mapping",
                    node.start_mark,
                    f"found duplicate key {key!r}",
                    key_node.start_mark,
                )
            seen[key] = True
        return super().construct_mapping(node, deep=deep)


def safe_load(text: str) -> Any:
    """``yaml.safe_load`` semantics (no Python tags), but duplicate keys are an error."""
    loader = _UniqueKeyLoader(text)  # what yaml.safe_load does, with the duplicate-key check added
    try:
        return loader.get_single_data()
    finally:
        loader.dispose()  # type: ignore[no-untyped-call]


def load_yaml(path: str | Path) -> Any:
    """Read a YAML file with :func:`safe_load`; syntax errors become a ConfigError with the line."""
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except OSError as exc:
        raise ConfigError([Problem("", f"cannot read file ({exc.strerror or exc})")], str(p)) from exc
    try:
        return safe_load(text)
    except yaml.YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f"line {mark.line + 1}, column {mark.column + 1}: " if mark is not None else ""
        problem = getattr(exc, "problem", None) or str(exc)
        raise ConfigError([Problem("", f"YAML syntax error at {where}{problem}")], str(p)) from exc


def load(cls: type[T], path: str | Path) -> T:
    """Load and validate a YAML file into dataclass ``cls``."""
    data = load_yaml(path)
    return build(cls, {} if data is None else data, source=str(path))


def build(cls: type[T], data: Any, *, source: str | None = None, path: str = "") -> T:
    """Validate ``data`` against dataclass ``cls``; raise ConfigError listing every problem."""
    problems: list[Problem] = []
    result = _convert(cls, data, path, problems)
    if problems:
        raise ConfigError(problems, source)
    return typing.cast(T, result)


def to_dict(obj: Any) -> Any:
    """Dataclass -> plain YAML-able structure (tuples become lists)."""
    if dataclasses.is_dataclass(obj) and not isinstance(obj, type):
        return {
            f.name: to_dict(getattr(obj, f.name))
            for f in dataclasses.fields(obj)
            if not f.metadata.get("internal")  # set by code, not a file key (see _convert_dataclass)
        }
    if isinstance(obj, tuple | list):
        return [to_dict(v) for v in obj]
    if isinstance(obj, dict):
        return {k: to_dict(v) for k, v in obj.items()}
    return obj


def replace_path(obj: T, dotted: str, value: Any) -> T:
    """Return a copy of a (nested) frozen dataclass with ``a.b.c`` replaced by ``value`` (revalidated)."""
    data = to_dict(obj)
    node = data
    keys = dotted.split(".")
    for k in keys[:-1]:
        node = node[k]
    node[keys[-1]] = value
    new = build(type(obj), data)
    fields = dataclasses.fields(obj)  # type: ignore[arg-type]
    internal = {f.name: getattr(obj, f.name) for f in fields if f.metadata.get("internal")}
    return dataclasses.replace(new, **internal) if internal else new  # type: ignore[type-var]


def _join(path: str, key: str | int) -> str:
    if isinstance(key, int):
        return f"{path}[{key}]"
    return f"{path}.{key}" if path else key


def _typename(tp: Any) -> str:
    names = {float: "a number", int: "an integer", bool: "true or false", str: "a string"}
    if tp in names:
        return names[tp]
    if dataclasses.is_dataclass(tp):
        return "a mapping"
    origin = get_origin(tp)
    if origin in (tuple, list):
        return "a list"
    if origin in (dict, Mapping):
        return "a mapping"
    if origin is Literal:
        return "one of " + ", ".join(repr(a) for a in get_args(tp))
    return getattr(tp, "__name__", str(tp))


def _convert(tp: Any, value: Any, path: str, problems: list[Problem]) -> Any:
    origin = get_origin(tp)
    if origin in (typing.Union, types.UnionType):
        args = get_args(tp)
        if value is None and type(None) in args:
            return None
        inner = [a for a in args if a is not type(None)]
        if len(inner) == 1:
            return _convert(inner[0], value, path, problems)
        for a in inner:
            trial: list[Problem] = []
            out = _convert(a, value, path, trial)
            if not trial:
                return out
        problems.append(Problem(path, f"must be {' or '.join(_typename(a) for a in inner)}, got {value!r}"))
        return None
    if dataclasses.is_dataclass(tp):
        return _convert_dataclass(tp, value, path, problems)
    if origin is Literal:
        if value not in get_args(tp):
            problems.append(Problem(path, f"must be {_typename(tp)}, got {value!r}"))
        return value
    if tp is bool:
        if not isinstance(value, bool):
            problems.append(Problem(path, f"must be true or false, got {value!r}"))
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            problems.append(Problem(path, f"must be an integer, got {value!r}"))
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, int | float):
            problems.append(Problem(path, f"must be a number, got {value!r}"))
            return value
        if not math.isfinite(value):
            problems.append(Problem(path, f"must be a finite number, got {value!r}"))
        return float(value)
    if tp is str:
        if not isinstance(value, str):
            problems.append(Problem(path, f"must be a string, got {value!r}"))
        return value
    if origin in (tuple, list):
        if not isinstance(value, list | tuple):
            problems.append(Problem(path, f"must be a list, got {value!r}"))
            return value
        args = get_args(tp)
        if origin is tuple and args and args[-1] is not Ellipsis:
            if len(value) != len(args):
                problems.append(Problem(path, f"must have {len(args)} entries, got {len(value)}"))
                return tuple(value)
            pairs = enumerate(zip(args, value, strict=True))
            return tuple(_convert(a, v, _join(path, i), problems) for i, (a, v) in pairs)
        item = args[0] if args else Any
        out = [_convert(item, v, _join(path, i), problems) for i, v in enumerate(value)]
        return tuple(out) if origin is tuple else out
    if origin in (dict, Mapping):
        if not isinstance(value, dict):
            problems.append(Problem(path, f"must be a mapping, got {_short(value)}"))
            return value
        ktp, vtp = get_args(tp) or (Any, Any)
        return {k: _convert(vtp, v, _join(path, str(k)), problems) for k, v in value.items()}
    return value  # Any


def _convert_dataclass(cls: Any, value: Any, path: str, problems: list[Problem]) -> Any:
    if not isinstance(value, dict):
        problems.append(Problem(path, f"must be a mapping, got {_short(value)}"))
        return None
    hints = get_type_hints(cls)
    # fields marked metadata={"internal": True} are set by code (e.g. the file a config came from), never
    # by the file itself
    fields = {f.name: f for f in dataclasses.fields(cls) if f.init and not f.metadata.get("internal")}
    start = len(problems)
    moved: dict[str, str] = getattr(cls, "MOVED_KEYS", {})  # retired key -> where its value lives now
    for key in value:
        if key in moved:
            problems.append(Problem(_join(path, str(key)), f"this key has moved: set {moved[key]} instead"))
        elif key not in fields:
            close = difflib.get_close_matches(str(key), list(fields), n=1, cutoff=0.75)
            hint = f" (did you mean {close[0]!r}?)" if close else f" (known keys: {', '.join(fields)})"
            problems.append(Problem(_join(path, str(key)), f"unknown key{hint}"))
    kwargs: dict[str, Any] = {}
    for name, f in fields.items():
        sub = _join(path, name)
        if name not in value:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                problems.append(Problem(sub, "missing required key"))
            elif dataclasses.is_dataclass(hints[name]) and f.default_factory is not dataclasses.MISSING:
                kwargs[name] = f.default_factory()
            continue
        before = len(problems)
        v = _convert(hints[name], value[name], sub, problems)
        if len(problems) == before and isinstance(v, int | float) and not isinstance(v, bool):
            _check_range(v, f.metadata, sub, problems)
        kwargs[name] = v
    if len(problems) > start:
        return None
    try:
        obj = cls(**kwargs)
    except (TypeError, ValueError) as exc:
        problems.append(Problem(path, str(exc)))
        return None
    check = getattr(obj, "check", None)
    if callable(check):
        for key, message in check():
            problems.append(Problem(_join(path, key) if key else path, message))
    return obj


def _short(value: Any, limit: int = 60) -> str:
    """repr of a value, cut short: a whole non-YAML file read as one string must not fill the screen."""
    text = repr(value)
    return text if len(text) <= limit else f"{text[: limit - 5]}...{text[-1]} ({len(text)} characters)"


def _check_range(v: float, meta: Mapping[str, Any], path: str, problems: list[Problem]) -> None:
    if "ge" in meta and not v >= meta["ge"]:
        problems.append(Problem(path, f"must be >= {meta['ge']}, got {v}"))
    if "gt" in meta and not v > meta["gt"]:
        problems.append(Problem(path, f"must be > {meta['gt']}, got {v}"))
    if "le" in meta and not v <= meta["le"]:
        problems.append(Problem(path, f"must be <= {meta['le']}, got {v}"))
    if "lt" in meta and not v < meta["lt"]:
        problems.append(Problem(path, f"must be < {meta['lt']}, got {v}"))
