"""identify: the inputs (historian written by the real daemon loop over Modbus/TCP, HIL trend.csv), the
outputs (model.yaml that check-config validates and the daemon loads, identify.json, identify.png) and
bad input (one sentence, exit 2, no traceback)."""

from __future__ import annotations

import asyncio
import json
import sqlite3
from pathlib import Path

import numpy as np
import pytest

from shsts_rt import configutil
from shsts_rt.cli import main
from shsts_rt.clock import FakeClock
from shsts_rt.configutil import ConfigError
from shsts_rt.daemon.config import check_file, load_daemon_config
from shsts_rt.daemon.logsetup import RecordingLog
from shsts_rt.identify.fit import Record, fit_channel, simulate
from shsts_rt.identify.live import air_pattern, fuel_pattern
from shsts_rt.identify.outputs import write_model_yaml
from shsts_rt.identify.records import load_historian, records_from_rows
from shsts_rt.sim.plant import load_plant_config
from shsts_rt.sim.rig import build_rig as lockstep_rig
from shsts_rt.sim.rig import emulator_server

REPO = Path(__file__).resolve().parent.parent
FUEL_068 = 0.068 * 60 / 0.78


async def _excited_historian(state: Path, plant_cfg) -> None:
    """The real daemon loop (NSMPC, ModbusPort over loopback, FakeClock, historian) with both channels
    driven through manual mode: fuel PRBS downwards (never richer), air doublets (up first)."""
    async with lockstep_rig(state, settle=(FUEL_068, 1.0), plant_cfg=plant_cfg, log=RecordingLog()) as rig:
        await rig.run(12)
        u0f, u0a = rig.loop.cmd
        pf, pa = fuel_pattern(160), air_pattern(160)
        for i in range(160):
            assert rig.loop.ops.set_mode("fuel", "manual", u0f - 0.15 * (pf[i] > 0)).ok
            assert rig.loop.ops.set_mode("air", "manual", u0a + 0.06 * pa[i]).ok
            await rig.run(1)
        assert {r["state"] for r in rig.records} == {"normal"}


def test_historian_to_model_yaml_json_png(tmp_path, capsys):
    plant = configutil.replace_path(load_plant_config(), "fuel.gain_scale", 1.2)
    state = tmp_path / "state"
    asyncio.run(_excited_historian(state, plant))
    out = tmp_path / "id"
    assert main(["identify", str(state), "--out", str(out), "--ar"]) == 0
    printed = capsys.readouterr().out
    assert "fuel: gain" in printed and "air: gain" in printed
    # model.yaml: a configuration fragment check-config validates, with the fitted numbers
    assert check_file(out / "model.yaml") == ("daemon", [])
    frag = configutil.load_yaml(out / "model.yaml")
    fm, am = frag["control"]["fuel"]["model"], frag["control"]["air"]["model"]
    assert fm["kind"] == "lag" and fm["delay_s"] == 3.0
    assert fm["gain"] == pytest.approx(1.2 * 1.553, rel=0.01)
    assert am["kind"] == "integrating" and am["delay_s"] == 1.0
    assert am["gain"] == pytest.approx(0.2611, rel=0.05)
    assert len(frag["control"]["fuel"]["predictor"]["ar_coeffs"]) == 6
    # identify.json: parameters, intervals, validation NRMSE, the dead-time search
    js = json.loads((out / "identify.json").read_text())
    fj = js["channels"]["fuel"]
    assert fj["parameters"]["dead_ticks"] == 3 and set(fj["dead_time_search"]) == {str(d) for d in range(11)}
    assert fj["ci95_halfwidth"]["gain"] > 0 and 0 <= fj["nrmse_validation"] < 0.2
    assert fj["n_validation"] > 40 and fj["ar"]["dc_ok"]
    assert (out / "identify.png").stat().st_size > 10_000
    # the same from --state-dir and from the .sqlite itself, restricted to the last 120 ticks
    out2 = tmp_path / "id2"
    assert (
        main(["identify", "--state-dir", str(state), "--channel", "fuel", "--out", str(out2), "--no-plot"])
        == 0
    )
    frag2 = configutil.load_yaml(out2 / "model.yaml")["control"]
    assert set(frag2) == {"fuel", "envelope"}
    # identification narrows the guard's gain range to the fit (never wider than the default prior)
    lo, hi = frag2["envelope"]["fuel_gain_factors"]
    assert 0.7 <= lo < 1.0 < hi <= 1.5 and hi - lo < 0.8 and frag2["envelope"]["fuel_delay_margin_s"] == 1.0
    recs = load_historian(state / "historian.sqlite", ["fuel"], last_ticks=120)
    assert len(recs["fuel"]) == 120


def test_hil_trend_csv_input(tmp_path):
    run = tmp_path / "fig10"
    scen = REPO / "hil" / "scenarios" / "fig10_fuel_step_experiment.yaml"
    main(["hil", "run", str(scen), "--out", str(run), "--no-plots", "--inprocess"])
    out = tmp_path / "id"
    assert (
        main(["identify", str(run / "trend.csv"), "--channel", "fuel", "--out", str(out), "--no-plot"]) == 0
    )
    fj = json.loads((out / "identify.json").read_text())["channels"]["fuel"]
    assert fj["parameters"]["dead_ticks"] == 3
    assert fj["parameters"]["gain"] == pytest.approx(1.553, rel=0.01)


def test_records_take_the_longest_run_of_usable_ticks():
    rows = []
    for k in range(100):
        ok = not 30 <= k < 33  # three BAD ticks break the record
        rows.append(
            {
                "k": k,
                "t": float(k),
                "fuel_lpm": 1.0 if ok else float("nan"),
                "fuel_cmd_v": 0.6,
                "q_fuel": "GOOD" if ok else "BAD",
                "written": 1,
                "link": 1,
            }
        )
    rows[80]["written"] = 0  # a refused write also breaks it
    r = records_from_rows(rows, ["fuel"])["fuel"]
    assert len(r) == 47 and r.t[0] == 33.0 and r.t[-1] == 79.0
    del rows[50]  # a missing tick number (a gap) too
    r = records_from_rows(rows, ["fuel"])["fuel"]
    assert len(r) == 30 and r.t[0] == 0.0


def _fit_fragment(tmp_path: Path, gain: float = 1.91) -> Path:
    n = 150
    u = 3 + 0.2 * fuel_pattern(n)
    f = fit_channel(Record("fuel", np.arange(n), u, simulate("lag", gain, (0.33, 0.0094), 3, u)))
    return write_model_yaml(tmp_path / "model.yaml", {"fuel": f})


async def test_model_file_is_merged_and_the_daemon_runs_with_it(tmp_path):
    from shsts_rt.daemon.app import run_daemon

    frag = _fit_fragment(tmp_path)
    conf = tmp_path / "shsts-rt.yaml"
    conf.write_text(f"plc: {{map: {REPO / 'config' / 'plc.yaml'}}}\nmodel_file: model.yaml\n")
    assert check_file(conf) == ("daemon", [])
    cfg = load_daemon_config(conf)
    assert cfg.control.fuel.model.gain == pytest.approx(1.91, rel=1e-3)
    assert cfg.control.air.model == load_daemon_config().control.air.model  # untouched channel
    loops: list = []
    rc = await run_daemon(
        cfg,
        state_dir=tmp_path / "state",
        emulator=emulator_server,
        ticks=3,
        wall_period_s=1.0,
        clock=FakeClock(),
        quiet=True,
        loop_out=loops,
    )
    assert rc == 0 and loops[0].k == 3
    assert loops[0].controller.fuel.predictor.model.gain == pytest.approx(1.91, rel=1e-3)
    # a bad fragment is reported with its own file and key path; nothing half-loaded
    frag.write_text("control:\n  fuel:\n    model:\n      gain: -1\n")
    with pytest.raises(ConfigError) as e:
        load_daemon_config(conf)
    assert "model.yaml: control.fuel.model.gain: must be > 0" in str(e.value)
    frag.write_text("control: {}\nplc: {}\n")
    with pytest.raises(ConfigError, match="exactly one mapping"):
        load_daemon_config(conf)
    frag.unlink()
    with pytest.raises(ConfigError, match="cannot read file"):
        load_daemon_config(conf)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        ([], "give exactly one input"),
        (["a.csv", "--state-dir", "x"], "give exactly one input"),
        (["--live"], "--live needs --channel fuel or --channel air"),
        (["{tmp}/nothing.csv"], "cannot read"),
        (["{tmp}/nothing.sqlite"], "no historian at"),
        (["{tmp}"], "no historian at"),
        (["{tmp}/x.txt"], "expected a historian"),
        (["{tmp}/bad.csv"], "is not a HIL trend.csv"),
        (["{tmp}/empty.sqlite"], "is not a shsts-rt historian"),
        (["{tmp}/junk.sqlite"], "cannot read the historian"),
        (["{tmp}/short.csv"], "too short to fit"),
        (["{tmp}/short.csv", "--validation", "0.9"], "--validation must be"),
        (["{tmp}/short.csv", "--amplitude", "0.1"], "--amplitude applies to --live only"),
    ],
)
def test_bad_input_is_one_sentence_exit_2(tmp_path, capsys, argv, message):
    (tmp_path / "x.txt").write_text("hello\n")
    (tmp_path / "bad.csv").write_text("a,b\n1,2\n")
    sqlite3.connect(tmp_path / "empty.sqlite").close()
    (tmp_path / "junk.sqlite").write_bytes(b"not a database at all" * 100)
    lines = ["k,t_s,fuel_lpm,fuel_cmd_v,air_kg_s,air_cmd_v"]
    lines += [f"{k},{k},{1.0 + 0.01 * (k % 3)},{0.6 + 0.01 * (k % 2)},1.0,0.0" for k in range(20)]
    (tmp_path / "short.csv").write_text("\n".join(lines) + "\n")
    rc = main(["identify", *[a.format(tmp=tmp_path) for a in argv], "--out", str(tmp_path / "o")])
    err = capsys.readouterr().err
    assert rc == 2
    assert message in err
    assert "Traceback" not in err and len(err.strip().splitlines()) == 1
