import math
import numpy as np
import pytest
from test_faults_sensor import _spy, _drive, REL_FUEL_068, RATIO_AIR

def afr(rig):
    f, a = rig.core.plant.actual()
    return a / (f * 0.78 / 60) if f > 0.05 else math.inf

async def test_m_hold(rel_rig):
    spy = _spy()
    async with rel_rig(controller=spy) as (rig, _, log):
        await _drive(rig, spy, 10, fp=False)
        rig.core.faults.air_offset = 0.25
        await _drive(rig, spy, 1, fp=False)
        rig.core.faults.fuel = "nan"
        a0 = rig.core.plant.actual()[1]
        t = await _drive(rig, spy, 3, fp=False)
        print("MEAS hold: air", a0, "->", rig.core.plant.actual()[1], "afr", afr(rig), [ (r["fuel_cmd_v"], r["air_cmd_v"], r["limited"]) for r,_,_ in t])

async def test_m_frozen_air(rel_rig):
    spy = _spy()
    async with rel_rig(controller=spy) as (rig, _, log):
        await _drive(rig, spy, 10, fp=False)
        sp = REL_FUEL_068 - 0.8
        rig.loop.set_setpoints(fuel_lpm=sp, air_kg_s=sp * RATIO_AIR)
        await _drive(rig, spy, 4, fp=False)
        rig.core.faults.air = "freeze"
        m = math.inf
        for i in range(30):
            ((r, _, _),) = await _drive(rig, spy, 1, fp=False)
            m = min(m, afr(rig))
            if r["q_air"] == "BAD":
                print("MEAS frozen air: BAD after", i, "ticks; min AFR", m, rig.loop.status()["alarms"].get("air_bad"))
                break
        for i in range(10):
            await _drive(rig, spy, 1, fp=False); m = min(m, afr(rig))
        print("MEAS frozen air: min AFR incl. 10 ticks after", m)

@pytest.mark.parametrize("ch,off", [("fuel",-1.0),("fuel",-0.5),("fuel",0.5),("fuel",-0.35),("fuel",-0.25),("air",0.25),("air",0.15),("air",-0.15),("air",0.1),("air",0.05),("air",-0.05)])
async def test_m_offset(rel_rig, ch, off):
    spy = _spy()
    async with rel_rig(controller=spy) as (rig, _, log):
        await _drive(rig, spy, 10, fp=False)
        setattr(rig.core.faults, f"{ch}_offset", off)
        m = math.inf; det=None
        for i in range(40):
            ((r, _, _),) = await _drive(rig, spy, 1, fp=False)
            m = min(m, afr(rig))
            if det is None and r[f"q_{ch}"] == "BAD": det = i
        print(f"MEAS offset {ch} {off:+}: detected at {det}, min actual AFR {m:.2f}")

async def test_m_drift(rel_rig):
    spy = _spy()
    async with rel_rig(controller=spy) as (rig, _, log):
        await _drive(rig, spy, 10, fp=False)
        m = math.inf; det=None
        for i in range(40):
            rig.core.faults.fuel_offset = -0.05 * (i + 1)
            ((r, _, _),) = await _drive(rig, spy, 1, fp=False)
            m = min(m, afr(rig))
            if det is None and r["q_fuel"] == "BAD": det = i; print("MEAS drift reason", rig.loop.status()["alarms"].get("fuel_bad"))
        print(f"MEAS drift -0.05/tick: detected at {det}, min actual AFR {m:.2f}")

@pytest.mark.parametrize("sigma", [1.0, 0.5, 0.3, 0.2, 0.1])
async def test_m_noise(rel_rig, sigma):
    spy = _spy()
    async with rel_rig(controller=spy) as (rig, _, log):
        await _drive(rig, spy, 10, fp=False)
        rng = np.random.default_rng(1); det=None
        for i in range(20):
            rig.core.faults.fuel_offset = rng.normal(0, sigma)
            ((r, _, _),) = await _drive(rig, spy, 1, fp=False)
            if det is None and r["q_fuel"] == "BAD": det = i; print("MEAS noise reason", rig.loop.status()["alarms"].get("fuel_bad"))
        print(f"MEAS noise sigma {sigma}: detected at {det}")
