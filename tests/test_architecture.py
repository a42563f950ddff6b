"""Dependency direction (architecture.md): control/ and plant/ are pure; only two places import pymodbus."""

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


def _imports(path: Path) -> set[str]:
    names = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            names.update(a.name.split(".")[0] for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            names.add("shsts_rt" if node.level else (node.module or "").split(".")[0])
    return names


def test_control_and_plant_are_pure():
    for sub in ("control", "plant"):
        for f in (PKG / sub).rglob("*.py"):
            bad = _imports(f) - PURE_ALLOWED
            assert not bad, f"{f.relative_to(PKG)} imports {sorted(bad)}"


def test_only_io_and_emulator_import_pymodbus():
    for f in PKG.rglob("*.py"):
        top = f.relative_to(PKG).parts[0]
        if "pymodbus" in _imports(f):
            assert top in PYMODBUS_ALLOWED, f"{f.relative_to(PKG)} imports pymodbus"
