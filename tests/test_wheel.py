"""The built wheel works on its own: installed (not editable) into a fresh venv and run from an empty
directory, every packaged default (daemon configuration, register map, plant, setpoints seed, scenarios)
is found inside the package.

No network: the wheel is built with the test venv's setuptools (``--no-build-isolation``), installed with
``--no-deps --no-index``, and the fresh venv sees the test venv's dependencies through a ``.pth`` line
(not a site dir, so the test venv's editable finder for shsts_rt is not loaded there).
"""

from __future__ import annotations

import os
import selectors
import subprocess
import sys
import time
import tomllib
import zipfile
from pathlib import Path

import pytest
from conftest import offline_venv

REPO = Path(__file__).resolve().parent.parent


def _listed_packages() -> set[str]:
    data = tomllib.loads((REPO / "pyproject.toml").read_text(encoding="utf-8"))
    return set(data["tool"]["setuptools"]["packages"])


def test_every_source_package_is_listed_in_pyproject():
    """pyproject lists packages explicitly (two of them are mapped folders): a new subpackage must be added
    there or the wheel silently lacks it."""
    found = {".".join(p.parent.relative_to(REPO).parts) for p in (REPO / "shsts_rt").rglob("__init__.py")}
    missing = found - _listed_packages()
    assert not missing, f"add to [tool.setuptools] packages in pyproject.toml: {sorted(missing)}"


@pytest.fixture(scope="module")
def wheel_env(tmp_path_factory: pytest.TempPathFactory, built_wheel: Path) -> dict[str, Path]:
    tmp = tmp_path_factory.mktemp("wheel")
    whl = built_wheel
    env_dir = tmp / "venv"
    py = offline_venv(env_dir, with_pip=False)
    inst = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "--python",
            str(py),
            "install",
            "-q",
            "--no-deps",
            "--no-index",
            str(whl),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert inst.returncode == 0, inst.stderr
    empty = tmp / "empty"
    empty.mkdir()
    return {"whl": whl, "bin": env_dir / "bin", "py": py, "cwd": empty, "tmp": tmp}


def _env(w: dict[str, Path]) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "SHSTS_RT", "VIRTUAL_ENV"))}
    for k in ("STATE_DIRECTORY", "RUNTIME_DIRECTORY", "NOTIFY_SOCKET", "INVOCATION_ID", "JOURNAL_STREAM"):
        env.pop(k, None)
    env["PATH"] = f"{w['bin']}:{env.get('PATH', '/usr/bin:/bin')}"
    env["MPLBACKEND"] = "Agg"
    return env


def _run(w: dict[str, Path], *args: str, timeout: float = 120) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [str(w["bin"] / "shsts-rt"), *args],
        cwd=w["cwd"],
        env=_env(w),
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def test_wheel_carries_the_defaults_and_every_module(wheel_env):
    names = set(zipfile.ZipFile(wheel_env["whl"]).namelist())
    for f in ("shsts-rt.yaml", "plc.yaml", "plant.yaml", "setpoints.yaml"):
        assert f"shsts_rt/defaults/{f}" in names
    scenarios = REPO / "hil" / "scenarios"
    for sc in scenarios.rglob("*.yaml"):  # subfolders too (robustness/, control/)
        assert f"shsts_rt/scenarios/{sc.relative_to(scenarios).as_posix()}" in names
    for py in (REPO / "shsts_rt").rglob("*.py"):
        assert py.relative_to(REPO).as_posix() in names


def test_installed_package_is_the_wheel_not_the_source_tree(wheel_env):
    out = subprocess.run(
        [
            str(wheel_env["py"]),
            "-c",
            "import shsts_rt.paths as p; print(p.defaults_dir()); print(p.scenario_dir())",
        ],
        cwd=wheel_env["cwd"],
        env=_env(wheel_env),
        capture_output=True,
        text=True,
        check=True,
    ).stdout.split()
    venv_dir = str(wheel_env["bin"].parent)
    assert all(line.startswith(venv_dir) for line in out), out
    assert not any(str(REPO) in line for line in out)


def test_version(wheel_env):
    r = _run(wheel_env, "--version")
    assert r.returncode == 0, r.stderr
    version = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["version"]
    assert r.stdout.strip() == f"shsts-rt {version}"


def test_run_emulator_from_an_empty_directory(wheel_env):
    r = _run(wheel_env, "run", "--emulator", "--ticks", "5", "--wall-period", "0.05")
    assert r.returncode == 0, r.stderr
    assert "Traceback" not in r.stderr
    assert "stopped" in r.stderr and "ticks=5" in r.stderr
    assert r.stdout == ""  # stdout is not a terminal: no per-tick lines unless --tick-lines
    assert (wheel_env["cwd"] / "state" / "historian.sqlite").is_file()


def test_emulator_listens(wheel_env):
    proc = subprocess.Popen(
        [str(wheel_env["bin"] / "shsts-rt"), "emulator", "--port", "0"],
        cwd=wheel_env["cwd"],
        env=_env(wheel_env),
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        sel = selectors.DefaultSelector()
        assert proc.stdout is not None
        sel.register(proc.stdout, selectors.EVENT_READ)
        deadline = time.monotonic() + 30
        line = ""
        while not line and time.monotonic() < deadline:
            if sel.select(timeout=deadline - time.monotonic()):
                line = proc.stdout.readline()
        assert line.startswith("listening on 127.0.0.1:"), (line, proc.poll())
    finally:
        proc.terminate()
        rc = proc.wait(timeout=10)
    assert rc == 0
    assert proc.stderr is not None and "Traceback" not in proc.stderr.read()


def test_hil_run_named_scenario(wheel_env):
    out = wheel_env["tmp"] / "hil"
    r = _run(wheel_env, "hil", "run", "fig3_fuel_step", "--out", str(out), timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
    assert (out / "metrics.json").is_file() and (out / "trend.csv").is_file()
    assert list(out.glob("*.png"))


def test_init_config_writes_copies_that_validate(wheel_env):
    etc = wheel_env["tmp"] / "etc"
    r = _run(wheel_env, "init-config", str(etc))
    assert r.returncode == 0, r.stderr
    assert sorted(p.name for p in etc.iterdir()) == [
        "plant.yaml",
        "plc.yaml",
        "setpoints.yaml",
        "shsts-rt.yaml",
    ]
    text = (etc / "shsts-rt.yaml").read_text()
    assert "  map: plc.yaml" in text and "  plant: plant.yaml" in text and text.count("#") > 20
    r = _run(wheel_env, "check-config", str(etc / "shsts-rt.yaml"))
    assert r.returncode == 0, r.stderr
    again = _run(wheel_env, "init-config", str(etc))
    assert again.returncode == 0 and again.stdout.count("kept") == 4
