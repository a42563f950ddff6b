"""sim/: one fault vocabulary (sim/faults.py) for scenarios and soak, one rig builder (sim/rig.py), and the
CLI wiring that keeps the daemon free of the simulator (run --emulator, check-config on a plant file)."""

from __future__ import annotations

import dataclasses
from types import SimpleNamespace

import pytest

from shsts_rt import cli
from shsts_rt.configutil import ConfigError
from shsts_rt.hil import soak
from shsts_rt.hil.scenario import FaultSpec, load_scenario
from shsts_rt.sim import faults
from shsts_rt.sim.faults import FAULT_NAMES, LINK_FAULTS, clear_fault, fault_problem, start_fault
from shsts_rt.sim.rig import build_plc, build_rig

REL_FUEL_068 = 0.068 * 60 / 0.78


class Recorder:
    """Stands in for the emulator and the proxy: records every call (name, args, kwargs)."""

    def __init__(self) -> None:
        self.calls: list[tuple[str, tuple[object, ...], dict[str, object]]] = []

    def __getattr__(self, name: str):
        def call(*args: object, **kw: object):
            self.calls.append((name, args, kw))

            async def done() -> None:
                return None

            return done() if name in ("restart", "stop", "start", "set_listening") else None

        return call


def _fake_rig(proxy: bool = True) -> SimpleNamespace:
    return SimpleNamespace(emu=Recorder(), proxy=Recorder() if proxy else None, core=Recorder())


# (name, value, fc) -> the call on the emulator (e) or the proxy (p) when started, and when cleared
CASES = [
    ("drop_connections", None, None, ("e", "drop_connections", (), {}), None),
    ("silent", None, None, ("e", "set_silent", (True,), {}), ("e", "set_silent", (False,), {})),
    ("delay", None, None, ("e", "set_delay", (0.5,), {}), ("e", "set_delay", (0.0,), {})),
    ("delay", 0.2, None, ("e", "set_delay", (0.2,), {}), ("e", "set_delay", (0.0,), {})),
    (
        "exception",
        None,
        None,
        ("e", "set_exception", (4,), {"fc": None}),
        ("e", "set_exception", (None,), {"fc": None}),
    ),
    (
        "exception",
        6,
        16,
        ("e", "set_exception", (6,), {"fc": 16}),
        ("e", "set_exception", (None,), {"fc": 16}),
    ),
    ("restart", None, None, ("e", "restart", (), {"keep_state": True}), None),
    ("reboot", None, None, ("e", "restart", (), {"keep_state": False}), None),
    ("outage", None, None, ("e", "stop", (), {}), ("e", "start", (), {})),
    ("refuse", None, None, ("p", "set_listening", (False,), {}), ("p", "set_listening", (True,), {})),
    ("reset", None, 4, ("p", "arm", ("reset",), {"fcs": {4}, "delay_s": 0.0}), ("p", "arm", ("pass",), {})),
    (
        "stale",
        None,
        None,
        ("p", "arm", ("stale",), {"fcs": None, "delay_s": 0.0}),
        ("p", "arm", ("pass",), {}),
    ),
    (
        "delay_reply",
        0.3,
        16,
        ("p", "arm", ("delay_reply",), {"fcs": {16}, "delay_s": 0.3}),
        ("p", "arm", ("pass",), {}),
    ),
]


@pytest.mark.parametrize("name,value,fc,started,cleared", CASES, ids=[f"{c[0]}-{c[1]}-{c[2]}" for c in CASES])
async def test_each_fault_name_drives_one_call(name, value, fc, started, cleared):
    rig = _fake_rig()
    await start_fault(rig, name, value=value, fc=fc)
    where = {"e": rig.emu, "p": rig.proxy}
    assert where[started[0]].calls == [started[1:]]
    other = rig.proxy if started[0] == "e" else rig.emu
    assert other.calls == []
    where[started[0]].calls.clear()
    await clear_fault(rig, name, fc=fc)
    if cleared is None:
        assert LINK_FAULTS[name].momentary and rig.emu.calls == rig.proxy.calls == []
    else:
        assert where[cleared[0]].calls == [cleared[1:]]
    if name == "outage":
        assert rig.core.calls == [("reboot", (), {})]  # it comes back rebooted


def test_every_name_is_covered_and_every_proxy_mode_has_a_name():
    assert {c[0] for c in CASES} | {"hold", "delay_request", "truncate", "wrong_fc", "short_reply"} == set(
        FAULT_NAMES
    )
    assert set(faults.PROXY_MODES) - {"pass"} <= set(FAULT_NAMES)


@pytest.mark.parametrize(
    "name,proxy,problem",
    [
        ("silent", False, None),
        ("reset", True, None),
        ("reset", False, "fault 'reset' needs the fault proxy"),
        ("silence", True, "unknown fault 'silence' (one of drop_connections, silent,"),
    ],
)
def test_fault_problem(name, proxy, problem):
    got = fault_problem(name, proxy=proxy)
    assert got == problem if problem is None else got.startswith(problem)


async def test_a_fault_the_rig_cannot_make_is_refused_in_one_sentence():
    with pytest.raises(ValueError, match="fault 'truncate' needs the fault proxy"):
        await start_fault(_fake_rig(proxy=False), "truncate")
    rig = SimpleNamespace(emu=None, proxy=None, core=Recorder())
    with pytest.raises(ValueError, match="needs the Modbus path"):
        await start_fault(rig, "silent")


def test_the_soak_link_classes_are_names_of_the_vocabulary():
    assert set(soak.LINK_CLASSES) <= set(soak.FAULT_CLASSES)
    for cls, (name, _value, _fc) in soak.LINK_CLASSES.items():
        assert name in LINK_FAULTS, cls
    assert soak.LINK_CLASSES["exception_write"] == ("exception", None, 16)


def test_a_scenario_fault_kind_is_checked_against_the_vocabulary(tmp_path):
    assert FaultSpec(t_s=1.0, kind="stale", fc=4).check() == []
    f = tmp_path / "s.yaml"
    f.write_text(
        "duration_s: 20\ninitial: {fuel_lpm: 5.23, air_kg_s: 1.0}\n"
        "setpoints: [{t_s: 0, fuel_lpm: 5.23, air_kg_s: 1.0, afr: 14.7}]\n"
        "faults: [{t_s: 5, kind: drop_conections}, {t_s: 6, kind: exception, value: 6, fc: 0}]\n"
    )
    with pytest.raises(ConfigError) as e:
        load_scenario(f)
    paths = {p.path: p.message for p in e.value.problems}
    assert paths["faults[0].kind"].startswith("unknown fault 'drop_conections'")
    assert "faults[1].fc" in paths


# -- the rig -------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("transport", ["tcp", "inprocess", "proxy"])
async def test_build_rig_runs_the_loop_on_every_transport(tmp_path, transport):
    async with build_rig(tmp_path, transport=transport, settle=(REL_FUEL_068, 1.0)) as rig:
        recs = await rig.run(5)
        assert (rig.emu is None) == (transport == "inprocess")
        assert (rig.proxy is None) == (transport != "proxy")
        assert rig.loop.port is rig.port and rig.historian is not None and rig.store is not None
    assert [r["state"] for r in recs] == ["normal"] * 5
    assert all(r["link"] for r in recs)
    assert abs(float(recs[-1]["fuel_lpm"]) - REL_FUEL_068) < 0.05


async def test_tcp_and_inprocess_rigs_give_the_same_ticks(tmp_path):
    out = {}
    for transport in ("tcp", "inprocess"):
        async with build_rig(tmp_path / transport, transport=transport, settle=(REL_FUEL_068, 1.0)) as rig:
            recs = await rig.run(8)
        out[transport] = [(r["fuel_lpm"], r["air_kg_s"], r["fuel_cmd_v"], r["air_cmd_v"]) for r in recs]
    assert out["tcp"] == out["inprocess"]


async def test_a_proxy_fault_by_name_is_seen_and_cleared(tmp_path):
    cfg = None
    async with build_rig(tmp_path, transport="proxy", settle=(REL_FUEL_068, 1.0)) as rig:
        cfg = rig.cfg
        await rig.run(3)
        await start_fault(rig, "refuse")
        rig.proxy.drop_all()
        down = await rig.run(2)
        await clear_fault(rig, "refuse")
        up = await rig.run(3)
    assert cfg is not None
    assert not down[-1]["link"]
    assert up[-1]["link"]


def test_build_rig_refuses_an_unknown_transport_and_a_rig_without_setpoints():
    import asyncio

    async def enter(**kw):
        async with build_rig(**kw):
            pass

    with pytest.raises(ValueError, match="transport must be one of tcp, inprocess, proxy, got 'udp'"):
        asyncio.run(enter(transport="udp"))
    with pytest.raises(ValueError, match="needs setpoints"):
        asyncio.run(enter(transport="inprocess"))


def test_build_plc_boot_orders_differ_only_in_the_boot_scan(emu_regmap, emu_plant_cfg_quiet):
    at_rest_then_settled = build_plc(emu_regmap, plant_cfg=emu_plant_cfg_quiet, settle=(REL_FUEL_068, 1.0))
    boot_settled = build_plc(
        emu_regmap, plant_cfg=emu_plant_cfg_quiet, settle=(REL_FUEL_068, 1.0), boot_settled=True
    )
    a, b = at_rest_then_settled.input_values, boot_settled.input_values
    assert a["fuel_flow"] == pytest.approx(REL_FUEL_068, abs=1e-3) and a["air_flow"] == pytest.approx(
        1.0, abs=1e-3
    )
    assert b["fuel_flow"] == pytest.approx(a["fuel_flow"]) and b["air_flow"] == pytest.approx(a["air_flow"])
    assert a["plc_cycle"] == b["plc_cycle"] + 1  # one scan more: the one after settling
    assert at_rest_then_settled.holding_values == boot_settled.holding_values


# -- the CLI wiring ------------------------------------------------------------------------------------------
def test_check_config_validates_a_plant_file_with_the_simulators_schema(tmp_path, capsys):
    from shsts_rt.daemon.config import check_file

    assert cli.main(["check-config", "config/plant.yaml"]) == 0
    bad = tmp_path / "plant.yaml"
    bad.write_text("fuel: {rho_kg_m3: -1}\nair: {}\n")
    assert cli.main(["check-config", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "fuel.rho_kg_m3" in err and "problem(s) in this plant file" in err
    kind, lines = check_file(bad)  # the daemon alone has no plant schema, and says so
    assert kind == "plant" and len(lines) == 1 and "shsts-rt check-config" in lines[0]


async def test_run_daemon_takes_an_emulator_factory_not_a_flag(tmp_path):
    from shsts_rt.daemon.app import run_daemon
    from shsts_rt.daemon.config import load_daemon_config

    cfg = dataclasses.replace(load_daemon_config(), state_dir=str(tmp_path))
    with pytest.raises(TypeError, match="takes a PLC server factory"):
        await run_daemon(cfg, state_dir=tmp_path, emulator=True, ticks=1, quiet=True)  # type: ignore[arg-type]
