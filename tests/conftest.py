"""Shared pytest fixtures. Each area keeps its fixtures under its own prefix (emulator: ``emu_``)."""

from __future__ import annotations

from collections.abc import AsyncIterator, Callable

import pytest

from shsts_rt.plant import Plant, PlantConfig, load_plant_config
from shsts_rt.registers import RegisterMap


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
    from shsts_rt.emulator.plc import PlcCore

    def make(mode: str = "lockstep", cfg: PlantConfig | None = None, seed: int = 0, **kw: object) -> PlcCore:
        return PlcCore(Plant(cfg or emu_plant_cfg_quiet, seed=seed), emu_regmap, mode=mode, **kw)  # type: ignore[arg-type]

    return make


@pytest.fixture
async def emu_lockstep(emu_make_core) -> AsyncIterator[object]:
    """A started lockstep Emulator on 127.0.0.1 (ephemeral port), quiet plant at rest."""
    from shsts_rt.emulator.server import Emulator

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
