"""Dependency direction (architecture.md): control/ and sim/plant/ are pure; control/ and units.py do not
import the daemon, the simulator's rig side, the I/O or the HIL harness; the daemon and the I/O never import
the simulator (sim/); only io/ and sim/emulator/ import pymodbus; the hil/ modules import each other
without a cycle."""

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
PYMODBUS_ALLOWED = {("io",), ("sim", "emulator")}  # the Modbus port and the emulator server
# what the controllers and the units module must not import from the package (the rig side of it)
NOT_BELOW_CONTROL = {"daemon", "sim", "io", "hil"}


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
    for sub in ("control", "sim/plant"):
        for f in (PKG / sub).rglob("*.py"):
            bad = _imports(f) - PURE_ALLOWED
            assert not bad, f"{f.relative_to(PKG)} imports {sorted(bad)}"
    bad = _imports(PKG / "units.py") - PURE_ALLOWED
    assert not bad, f"units.py imports {sorted(bad)}"


def _module_imports(path: Path) -> set[str]:
    """Every shsts_rt module ``path`` imports, dotted (``shsts_rt.sim.plant.config``), relative and absolute,
    at module level or inside functions; ``from X import name`` counts as X.name when that is a module."""
    here = ["shsts_rt", *path.relative_to(PKG).with_suffix("").parts]
    out = set()
    for node in ast.walk(ast.parse(path.read_text())):
        if isinstance(node, ast.Import):
            out.update(a.name for a in node.names if a.name.split(".")[0] == "shsts_rt")
        elif isinstance(node, ast.ImportFrom):
            base = here[: -node.level] if node.level else []
            mod = base + (node.module.split(".") if node.module else [])
            if not mod or mod[0] != "shsts_rt":
                continue
            out.add(".".join(mod))
            for a in node.names:
                sub = PKG.joinpath(*mod[1:], a.name)
                if sub.with_suffix(".py").exists() or (sub / "__init__.py").exists():
                    out.add(".".join([*mod, a.name]))
    return out


def _under(mod: str, prefix: str) -> bool:
    return mod == prefix or mod.startswith(prefix + ".")


def test_control_and_units_do_not_import_the_rig_side():
    files = [*(PKG / "control").rglob("*.py"), PKG / "units.py"]
    assert len(files) > 5
    for f in files:
        bad = {
            m for m in _module_imports(f) if any(_under(m, f"shsts_rt.{sub}") for sub in NOT_BELOW_CONTROL)
        }
        assert not bad, f"{f.relative_to(PKG)} imports {sorted(bad)}"


# every hil/ import, build <-> scenario included, must stay acyclic (limit_text lives in evaluate.py, so
# plots.py no longer imports runner.py)
KNOWN_HIL_CYCLE_EDGES: set[tuple[str, str]] = set()  # none left
# the packages that never import the simulator (sim/); identify/bench.py is the identification's own bench
# on a simulated rig, the rest of identify/ works on recorded data
SIM_FREE = ("daemon", "io", "identify")
SIM_ALLOWED = {"identify/bench.py"}


def test_daemon_io_and_identify_never_import_the_simulator():
    files = [f for sub in SIM_FREE for f in (PKG / sub).rglob("*.py")]
    files = [f for f in files if f.relative_to(PKG).as_posix() not in SIM_ALLOWED]
    assert len(files) > 10
    for f in files:
        bad = {m for m in _module_imports(f) if _under(m, "shsts_rt.sim")}
        assert not bad, f"{f.relative_to(PKG)} imports {sorted(bad)}"


def test_the_simulator_check_sees_a_lazy_import(tmp_path, monkeypatch):
    monkeypatch.setattr(sys.modules[__name__], "PKG", tmp_path)
    (tmp_path / "daemon").mkdir()
    f = tmp_path / "daemon" / "app.py"
    f.write_text("def run():\n    from ..sim.emulator.server import Emulator\n")
    assert "shsts_rt.sim.emulator.server" in _module_imports(f)


def test_the_hil_modules_import_each_other_without_a_cycle():
    hil = {f"shsts_rt.hil.{f.stem}": f for f in (PKG / "hil").glob("*.py") if f.stem != "__init__"}
    graph = {name: {m for m in _module_imports(f) if m in hil and m != name} for name, f in hil.items()}
    for a, b in KNOWN_HIL_CYCLE_EDGES:
        graph.get(a, set()).discard(b)
    assert "shsts_rt.hil.build" not in graph.get("shsts_rt.hil.scenario", set())
    done: set[str] = set()

    def visit(node: str, path: list[str]) -> None:
        if node in path:
            raise AssertionError("import cycle: " + " -> ".join([*path[path.index(node) :], node]))
        if node in done:
            return
        for nxt in sorted(graph[node]):
            visit(nxt, [*path, node])
        done.add(node)

    for name in sorted(graph):
        visit(name, [])
    assert len(graph) > 5


def test_the_cycle_check_sees_a_cycle(tmp_path, monkeypatch):
    monkeypatch.setattr(sys.modules[__name__], "PKG", tmp_path)
    (tmp_path / "hil").mkdir()
    (tmp_path / "hil" / "a.py").write_text("from . import b\n")
    (tmp_path / "hil" / "b.py").write_text("def f():\n    from .a import x\n")
    for n in "cdef":
        (tmp_path / "hil" / f"{n}.py").write_text("")
    try:
        test_the_hil_modules_import_each_other_without_a_cycle()
    except AssertionError as exc:
        assert "shsts_rt.hil.a -> shsts_rt.hil.b -> shsts_rt.hil.a" in str(exc)
    else:
        raise AssertionError("the a <-> b cycle was not found")
    assert _module_imports(tmp_path / "hil" / "a.py") == {"shsts_rt.hil", "shsts_rt.hil.b"}


def test_the_package_import_resolver_sees_every_form(tmp_path, monkeypatch):
    monkeypatch.setattr(sys.modules[__name__], "PKG", tmp_path)
    f = tmp_path / "control" / "x.py"
    f.parent.mkdir()
    f.write_text(
        "import shsts_rt.io.port\n"
        "from shsts_rt.sim.emulator import plc\n"
        "from ..daemon.config import afr_of\n"
        "from .. import registers\n"
        "from .limits import clamp\n"
        "from ..units import afr_of as a\n"
        "import numpy\n"
        "def f():\n    from ..hil import runner\n"
    )
    assert _package_imports(f) == {"io", "sim", "daemon", "registers", "control", "units", "hil"}


def test_only_io_and_sim_emulator_import_pymodbus():
    for f in PKG.rglob("*.py"):
        parts = f.relative_to(PKG).parts
        if "pymodbus" in _imports(f):
            assert any(parts[: len(a)] == a for a in PYMODBUS_ALLOWED), (
                f"{f.relative_to(PKG)} imports pymodbus"
            )
