"""Dependency direction (architecture.md): control/ and plant/ are pure; control/ and units.py do not import
the daemon, the emulator, the I/O or the HIL harness; only two places import pymodbus."""

import ast
import sys
from pathlib import Path

PKG = Path(__file__).resolve().parent.parent / "shsts_rt"
# control/ and plant/: numpy, scipy, shsts_rt and the standard library, minus anything that does I/O
# or concurrency (the loop owns those).
IO_MODULES = {
    "asyncio",
    "socket",
    "selectors",
    "subprocess",
    "threading",
    "signal",
    "sqlite3",
    "select",
    "multiprocessing",
    "time",
}
QP_SOLVERS = {"daqp", "osqp"}  # the lmpc baseline's (the [mpc] extra): pure computation, no I/O
PURE_ALLOWED = ({"numpy", "scipy", "shsts_rt", "yaml"} | QP_SOLVERS | set(sys.stdlib_module_names)) - (
    IO_MODULES
)
PYMODBUS_ALLOWED = {"io", "emulator"}  # the Modbus port and the emulator server
# what the controllers and the units module must not import from the package (the rig side of it)
NOT_BELOW_CONTROL = {"daemon", "emulator", "io", "hil"}


def _imports(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            names.add("shsts_rt" if node.level else (node.module or "").split(".")[0])
    return names


def _package_imports(path: Path) -> set[str]:
    """The shsts_rt subpackages/modules ``path`` imports (first component below shsts_rt), relative and
    absolute, at module level or inside functions."""
    here = ["shsts_rt", *path.relative_to(PKG).with_suffix("").parts]
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            full = [a.name.split(".") for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = here[: -node.level] if node.level else []
            mod = base + (node.module.split(".") if node.module else [])
            full = [mod + [a.name] for a in node.names] if not node.module else [mod]
        else:
            continue
        names.update(parts[1] for parts in full if len(parts) > 1 and parts[0] == "shsts_rt")
    return names


def test_control_and_plant_are_pure():
    for sub in ("control", "plant"):
        for f in (PKG / sub).rglob("*.py"):
            bad = _imports(f) - PURE_ALLOWED
            assert not bad, f"{f.relative_to(PKG)} imports {sorted(bad)}"
    bad = _imports(PKG / "units.py") - PURE_ALLOWED
    assert not bad, f"units.py imports {sorted(bad)}"


def test_control_and_units_do_not_import_the_rig_side():
    files = [*(PKG / "control").rglob("*.py"), PKG / "units.py"]
    assert len(files) > 5
    for f in files:
        bad = _package_imports(f) & NOT_BELOW_CONTROL
        assert not bad, f"{f.relative_to(PKG)} imports shsts_rt.{sorted(bad)}"


def test_the_package_import_resolver_sees_every_form(tmp_path, monkeypatch):
    monkeypatch.setattr(sys.modules[__name__], "PKG", tmp_path)
    f = tmp_path / "control" / "x.py"
    f.parent.mkdir()
    f.write_text(
        "import shsts_rt.io.port\n"
        "from shsts_rt.emulator import plc\n"
        "from ..daemon.config import afr_of\n"
        "from .. import registers\n"
        "from .limits import clamp\n"
        "from ..units import afr_of as a\n"
        "import numpy\n"
        "def f():\n    from ..hil import runner\n"
    )
    assert _package_imports(f) == {"io", "emulator", "daemon", "registers", "control", "units", "hil"}


def test_only_io_and_emulator_import_pymodbus():
    for f in PKG.rglob("*.py"):
        top = f.relative_to(PKG).parts[0]
        if "pymodbus" in _imports(f):
            assert top in PYMODBUS_ALLOWED, f"{f.relative_to(PKG)} imports pymodbus"
