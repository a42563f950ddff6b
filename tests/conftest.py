"""Shared pytest fixtures. Each area keeps its fixtures under its own prefix (emulator: ``emu_``)."""

from __future__ import annotations

import subprocess
import sys
import sysconfig
import venv
from collections.abc import AsyncIterator, Callable
from pathlib import Path

import pytest

from shsts_rt.registers import RegisterMap
from shsts_rt.sim.plant import Plant, PlantConfig, load_plant_config

REPO = Path(__file__).resolve().parent.parent


# -- the wheel (test_wheel, test_install) -------------------------------------------------------------
@pytest.fixture(scope="session")
def built_wheel(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The shsts_rt wheel, built once per session and offline (``--no-build-isolation``: the test venv's
    setuptools, ``--no-deps``)."""
    dist = tmp_path_factory.mktemp("dist")
    build = subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "-q",
            "--no-deps",
            "--no-build-isolation",
            "-w",
            str(dist),
            str(REPO),
        ],
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert build.returncode == 0, build.stderr
    (whl,) = dist.glob("shsts_rt-*.whl")
    return whl


def offline_venv(env_dir: Path, *, with_pip: bool) -> Path:
    """A fresh venv at ``env_dir`` that sees the test venv's dependencies through a ``.pth`` line (not a site
    dir, so the test venv's editable finder for shsts_rt is not loaded there). Returns its python."""
    venv.EnvBuilder(with_pip=with_pip, symlinks=True).create(env_dir)
    py = env_dir / "bin" / "python"
    purelib = subprocess.run(
        [str(py), "-c", "import sysconfig; print(sysconfig.get_paths()['purelib'])"],
        capture_output=True,
        text=True,
        check=True,
    ).stdout.strip()
    (Path(purelib) / "_test_deps.pth").write_text(sysconfig.get_paths()["purelib"] + "\n", encoding="utf-8")
    return py


# -- emulator / plant (issue 2) ------------------------------------------------------------------------------
@pytest.fixture(scope="session")
def emu_regmap() -> RegisterMap:
    """The default register map (config/plc.yaml)."""
    return RegisterMap.from_file()


@pytest.fixture(scope="session")
def emu_plant_cfg_quiet() -> PlantConfig:
    """config/plant.yaml with sensor noise and quantisation off (exact readings)."""
    return load_plant_config().without_noise()


@pytest.fixture
def emu_make_core(emu_regmap, emu_plant_cfg_quiet) -> Callable[..., object]:
    """Factory: ``emu_make_core(mode="lockstep", cfg=None, seed=0, **plc_kwargs) -> PlcCore``."""
    from shsts_rt.sim.emulator.plc import PlcCore

    def make(mode: str = "lockstep", cfg: PlantConfig | None = None, seed: int = 0, **kw: object) -> PlcCore:
        return PlcCore(Plant(cfg or emu_plant_cfg_quiet, seed=seed), emu_regmap, mode=mode, **kw)  # type: ignore[arg-type]

    return make


@pytest.fixture
async def emu_lockstep(emu_make_core) -> AsyncIterator[object]:
    """A started lockstep Emulator on 127.0.0.1 (ephemeral port), quiet plant at rest."""
    from shsts_rt.sim.emulator.server import Emulator

    emu = Emulator(emu_make_core("lockstep"), host="127.0.0.1", port=0)
    await emu.start()
    try:
        yield emu
    finally:
        await emu.stop()


@pytest.fixture
async def emu_client(emu_lockstep) -> AsyncIterator[object]:
    """A pymodbus AsyncModbusTcpClient connected to ``emu_lockstep`` (timeout 0.5 s, retries 0)."""
    from pymodbus.client import AsyncModbusTcpClient

    client = AsyncModbusTcpClient(
        "127.0.0.1", port=emu_lockstep.port, timeout=0.5, retries=0, reconnect_delay=0
    )
    assert await client.connect()
    try:
        yield client
    finally:
        client.close()


# -- reliability / fault injection (issue 6) -------------------------------------------------------------
REL_FUEL_068 = 0.068 * 60 / 0.78  # 0.068 kg/s of kerosene at 780 kg/m3 = 5.2308 L/min (paper Fig. 6)


class RecordingLog:
    """A duck-typed logger for ControlLoop (``log=``): keeps every event so tests can assert on the log."""

    def __init__(self) -> None:
        self.events: list[tuple[str, str, dict[str, object]]] = []

    def _add(self, level: str, event: str, **kw: object) -> None:
        self.events.append((level, event, kw))

    def debug(self, event: str, **kw: object) -> None:
        self._add("debug", event, **kw)

    def info(self, event: str, **kw: object) -> None:
        self._add("info", event, **kw)

    def warning(self, event: str, **kw: object) -> None:
        self._add("warning", event, **kw)

    def error(self, event: str, **kw: object) -> None:
        self._add("error", event, **kw)

    def named(self, event: str) -> list[dict[str, object]]:
        return [kw for _, e, kw in self.events if e == event]


def rel_historian_rows(rig: object) -> list[dict[str, object]]:
    """Every historian row of a rig, oldest first, as dicts (read-only SQLite connection)."""
    from shsts_rt.daemon.historian import read_rows

    cols, rows = read_rows(rig.historian.path)  # type: ignore[attr-defined]
    return [dict(zip(cols, r, strict=True)) for r in rows]


@pytest.fixture
def rel_rig(tmp_path):
    """Factory: ``async with rel_rig(proxy=False, timeout_s=0.25, settle=..., cfg=None, **kw) as (rig, proxy,
    log)``: the daemon's lockstep rig (real NSMPC, real ModbusPort over loopback, FakeClock, historian) with a
    RecordingLog, and optionally (``build_rig(transport="proxy")``) a :class:`shsts_rt.sim.faults.FaultProxy`
    between the port and the emulator."""
    import contextlib
    import dataclasses

    from shsts_rt.control import build_controller
    from shsts_rt.daemon.config import load_daemon_config
    from shsts_rt.sim.rig import build_rig

    counter = iter(range(1000))

    @contextlib.asynccontextmanager
    async def make(
        *,
        proxy: bool = False,
        timeout_s: float = 0.25,
        settle=(REL_FUEL_068, 1.0),
        cfg=None,
        controller=None,
        **kw,
    ):
        cfg = cfg or load_daemon_config()
        cfg = dataclasses.replace(cfg, plc=dataclasses.replace(cfg.plc, timeout_s=timeout_s))
        log = RecordingLog()
        ctrl = controller if controller is not None else build_controller(cfg.control, "nsmpc")
        sub = tmp_path / f"rig{next(counter)}"
        transport = "proxy" if proxy else kw.pop("transport", "tcp")
        async with build_rig(
            sub, transport=transport, settle=settle, cfg=cfg, log=log, controller=ctrl, **kw
        ) as rig:
            yield rig, rig.proxy, log

    return make
