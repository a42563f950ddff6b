"""Where shsts-rt finds its files; the one place default paths are computed.

Packaged defaults: ``config/*.yaml`` ships as the package ``shsts_rt.defaults`` and ``hil/scenarios/*.yaml``
as ``shsts_rt.scenarios`` (pyproject.toml maps the folders, they are not copied), read with
:mod:`importlib.resources`, so an installed wheel finds them from any working directory.

Daemon configuration search order (:func:`find_config`): ``--config``, ``$SHSTS_RT_CONFIG``,
``/etc/shsts-rt/shsts-rt.yaml``, the packaged default. Every other file (register map ``plc.map``, plant
``emulator.plant``, setpoints seed ``operator.setpoints_seed``) is a key of that file, relative to it, and
defaults to the packaged copy (:func:`relative_to_config`).
"""

from __future__ import annotations

import atexit
import contextlib
import importlib.resources
import os
from pathlib import Path

DEFAULTS_PACKAGE = "shsts_rt.defaults"
SCENARIOS_PACKAGE = "shsts_rt.scenarios"
CONFIG_ENV = "SHSTS_RT_CONFIG"
ETC_CONFIG = Path("/etc/shsts-rt/shsts-rt.yaml")
SERVICE_STATE_DIR = Path("/var/lib/shsts-rt")
SERVICE_RUNTIME_DIR = Path("/run/shsts-rt")

CONFIG_NAME = "shsts-rt.yaml"
PLC_MAP_NAME = "plc.yaml"
PLANT_NAME = "plant.yaml"
SETPOINTS_SEED_NAME = "setpoints.yaml"
DEFAULT_FILES = (CONFIG_NAME, PLC_MAP_NAME, PLANT_NAME, SETPOINTS_SEED_NAME)

_extracted = contextlib.ExitStack()  # only used if the package is not on a file system (a zip)
atexit.register(_extracted.close)


def _package_dir(package: str) -> Path:
    res = importlib.resources.files(package)
    if isinstance(res, Path):
        return res
    return Path(_extracted.enter_context(importlib.resources.as_file(res)))  # pragma: no cover


def defaults_dir() -> Path:
    """The folder of the packaged default configuration files."""
    return _package_dir(DEFAULTS_PACKAGE)


def default_file(name: str) -> Path:
    """One packaged default: ``shsts-rt.yaml``, ``plc.yaml``, ``plant.yaml`` or ``setpoints.yaml``."""
    return defaults_dir() / name


def scenario_dir() -> Path:
    """The folder of the packaged HIL scenarios (the paper's figures)."""
    return _package_dir(SCENARIOS_PACKAGE)


def scenario_names(folder: Path | None = None) -> list[str]:
    d = folder or scenario_dir()
    return sorted(p.stem for p in d.glob("*.yaml"))


def scenario_folders(folder: Path | None = None) -> list[str]:
    """The packaged scenario folders beside the paper's (``control``, ``programmes``, ``robustness``)."""
    d = folder or scenario_dir()
    return sorted(p.name for p in d.iterdir() if p.is_dir() and any(p.glob("*.yaml")))


def resolve_scenario(text: str) -> Path:
    """A scenario given as a path (``my/step.yaml``) or by name (``fig3_fuel_step``, or one of a packaged
    folder: ``robustness/nominal``, ``programmes/step_down_up``).

    An existing file wins; a relative name of at most one folder is looked up among the packaged
    scenarios. Raises FileNotFoundError with one sentence listing the known names and folders."""
    p = Path(text)
    if p.is_file():
        return p
    if not p.is_absolute() and len(p.parts) <= 2 and ".." not in p.parts and p.suffix in ("", ".yaml"):
        packaged = scenario_dir() / p.parent / (p.stem + ".yaml")
        if packaged.is_file():
            return packaged
    folders = ", ".join(f"{f}/<name>" for f in scenario_folders())
    raise FileNotFoundError(
        f"scenario {text!r} is neither a file nor a packaged scenario (known: {', '.join(scenario_names())}; "
        f"and in folders: {folders})"
    )


def find_config(explicit: str | os.PathLike[str] | None = None) -> tuple[Path, str]:
    """(the daemon configuration file, how it was found): ``--config``, ``$SHSTS_RT_CONFIG``,
    ``/etc/shsts-rt/shsts-rt.yaml``, the packaged default."""
    if explicit:
        return Path(explicit), "--config"
    env = os.environ.get(CONFIG_ENV)
    if env:
        return Path(env), f"${CONFIG_ENV}"
    if ETC_CONFIG.is_file():
        return ETC_CONFIG, str(ETC_CONFIG)
    return default_file(CONFIG_NAME), "packaged default"


def relative_to_config(value: str, config_file: str | os.PathLike[str] | None, default_name: str) -> Path:
    """A file key of the daemon configuration: "" = the packaged ``default_name``; a relative path is
    relative to the configuration file's folder."""
    if not value:
        return default_file(default_name)
    p = Path(value).expanduser()
    if not p.is_absolute() and config_file:
        p = Path(config_file).resolve().parent / p
    return p


# -- shsts-rt init-config DIR ------------------------------------------------------------------------------
# In the written shsts-rt.yaml these keys point at the copies beside it, so editing /etc/shsts-rt/plc.yaml
# is what the daemon reads (the packaged files say "" = the packaged copy).
_FILE_KEYS = (
    ('  map: ""', PLC_MAP_NAME),
    ('  setpoints_seed: ""', SETPOINTS_SEED_NAME),
    ('  plant: ""', PLANT_NAME),
)


def default_text(name: str, *, local_copies: bool = False) -> str:
    """The packaged default file ``name`` as text; ``local_copies``: file keys point beside the file."""
    text = default_file(name).read_text(encoding="utf-8")
    if local_copies and name == CONFIG_NAME:
        lines = text.splitlines(keepends=True)
        for i, line in enumerate(lines):
            for prefix, target in _FILE_KEYS:
                if line.startswith(prefix):
                    rest = line[len(prefix) :]
                    comment = rest.strip()
                    column = len(line) - len(rest.lstrip())  # keep the comment where it was
                    new = f"{prefix[:-2]}{target}"
                    lines[i] = f"{new:<{max(column, len(new) + 1)}}{comment}\n" if comment else new + "\n"
        text = "".join(lines)
    return text


def init_config(folder: str | os.PathLike[str], *, force: bool = False) -> list[tuple[Path, str]]:
    """Write the packaged defaults (commented) into ``folder``; existing files are kept unless ``force``.
    Returns (path, "written" | "kept") per file."""
    from . import __version__

    d = Path(folder)
    d.mkdir(parents=True, exist_ok=True)
    done: list[tuple[Path, str]] = []
    for name in DEFAULT_FILES:
        target = d / name
        if target.exists() and not force:
            done.append((target, "kept"))
            continue
        header = f"# written by `shsts-rt init-config` from the defaults of shsts-rt {__version__}\n"
        tmp = target.with_name(f".{name}.tmp")
        tmp.write_text(header + default_text(name, local_copies=True), encoding="utf-8")
        os.replace(tmp, target)
        done.append((target, "written"))
    return done


def init_config_cli(ns: object) -> int:
    """``shsts-rt init-config DIR [--force]``: 0 done, 1 the folder cannot be written."""
    import sys

    folder = ns.dir  # type: ignore[attr-defined]
    try:
        done = init_config(folder, force=bool(getattr(ns, "force", False)))
    except OSError as exc:
        print(f"shsts-rt init-config: cannot write into {folder}: {exc.strerror or exc}", file=sys.stderr)
        return 1
    for path, what in done:
        note = " (exists; --force overwrites)" if what == "kept" else ""
        print(f"{what} {path}{note}")
    print(f"next: set plc.host/plc.port in {Path(folder) / CONFIG_NAME}, then `shsts-rt check-config` it")
    return 0


__all__ = [
    "CONFIG_ENV",
    "DEFAULT_FILES",
    "ETC_CONFIG",
    "default_file",
    "defaults_dir",
    "find_config",
    "init_config",
    "relative_to_config",
    "resolve_scenario",
    "scenario_dir",
    "scenario_folders",
    "scenario_names",
]
