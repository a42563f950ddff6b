"""Register map: encode/decode round trips, word order, range checks, map validation."""

import math
import struct

import pytest

from shsts_rt import configutil
from shsts_rt.configutil import ConfigError
from shsts_rt.registers import DEFAULT_PLC_MAP, PlcMapConfig, RegisterMap


def test_default_map_layout_matches_interfaces_md():
    m = RegisterMap.from_file(DEFAULT_PLC_MAP)
    assert (m.input_start, m.input_count) == (0, 7)
    assert (m.holding_start, m.holding_count) == (0, 6)
    assert m.unit_id == 1
    assert m.limits("fuel_cmd") == (0.0, 10.0)
    assert m.limits("air_cmd") == (-10.0, 10.0)


def test_float32_abcd_words_match_pymodbus_reference():
    m = RegisterMap.from_file()
    # pymodbus-3.16.md §3.4: [2.5, -1.0] -> [16416, 0, 49024, 0]
    regs = m.encode_holding({"fuel_cmd": 2.5, "air_cmd": -1.0, "heartbeat": 41, "command_word": 1})
    assert regs == [16416, 0, 49024, 0, 41, 1]
    assert m.decode_holding(regs) == {"fuel_cmd": 2.5, "air_cmd": -1.0, "heartbeat": 41, "command_word": 1}


def test_little_word_order_swaps_words_only():
    m = RegisterMap.from_file().replace(word_order="little")
    regs = m.encode_inputs({"fuel_flow": 230.1})
    assert regs[0:2] == [6554, 17254]  # pymodbus-3.16.md §3.4 CDAB example
    assert m.decode_inputs(regs)["fuel_flow"] == pytest.approx(230.1, rel=1e-7)


def test_roundtrip_is_float32_rounding():
    m = RegisterMap.from_file()
    v = 1.2345678901
    out = m.decode_inputs(m.encode_inputs({"air_flow": v}))["air_flow"]
    assert out == struct.unpack(">f", struct.pack(">f", v))[0]
    assert out != v


def test_nan_survives_encoding_so_quality_checks_can_see_it():
    m = RegisterMap.from_file()
    assert math.isnan(m.decode_inputs(m.encode_inputs({"fuel_flow": math.nan}))["fuel_flow"])


def test_holding_violations_name_the_register():
    m = RegisterMap.from_file()
    bad = m.holding_violations({"fuel_cmd": 10.5, "air_cmd": -11.0, "heartbeat": 0, "command_word": 0})
    assert any(b.startswith("fuel_cmd") for b in bad) and any(b.startswith("air_cmd") for b in bad)
    assert m.holding_violations({"fuel_cmd": 10.0, "air_cmd": -10.0}) == []
    assert m.holding_violations({"fuel_cmd": math.nan}) == ["fuel_cmd=nan is not finite"]


def test_scaled_integer_register():
    data = configutil.to_dict(RegisterMap.from_file().cfg)
    data["input_registers"]["fuel_flow"] = {"address": 0, "type": "int16", "scale": 100.0}
    data["input_registers"]["air_flow"] = {"address": 1, "type": "uint16", "scale": 1000.0}
    m = RegisterMap(configutil.build(PlcMapConfig, data))
    regs = m.encode_inputs({"fuel_flow": -1.23, "air_flow": 0.987})
    assert regs[0] == (-123) & 0xFFFF and regs[1] == 987
    d = m.decode_inputs(regs)
    assert d["fuel_flow"] == pytest.approx(-1.23) and d["air_flow"] == pytest.approx(0.987)


def test_overlapping_and_missing_registers_are_refused_with_key_paths():
    data = configutil.to_dict(RegisterMap.from_file().cfg)
    data["holding_registers"]["air_cmd"]["address"] = 1  # overlaps fuel_cmd (0..1)
    del data["input_registers"]["plc_cycle"]
    with pytest.raises(ConfigError) as ei:
        configutil.build(PlcMapConfig, data, source="plc.yaml")
    text = str(ei.value)
    assert "plc.yaml: holding_registers.air_cmd.address: overlaps register 'fuel_cmd'" in text
    assert "input_registers.plc_cycle: missing required register" in text
    data = configutil.to_dict(RegisterMap.from_file().cfg)
    data["holding_registers"]["fuel_cmd"]["min"] = 5.0
    data["holding_registers"]["fuel_cmd"]["max"] = 1.0
    with pytest.raises(ConfigError) as ei:
        configutil.build(PlcMapConfig, data)
    assert "holding_registers.fuel_cmd.min: must be below max" in str(ei.value)
