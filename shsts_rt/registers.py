"""The field-PLC register map (interfaces.md §1), defined once in ``config/plc.yaml``.

Pure encode/decode between engineering values and 16-bit register images; no pymodbus here, so the
emulator (server), the daemon's Modbus client and the in-process port all share exactly the same
float32 rounding and word order.
"""

from __future__ import annotations

import dataclasses
import itertools
import math
import struct
from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

from . import configutil
from .configutil import rng
from .paths import PLC_MAP_NAME, default_file

DEFAULT_PLC_MAP = default_file(PLC_MAP_NAME)  # the packaged config/plc.yaml

INPUT_NAMES = ("fuel_flow", "air_flow", "plc_status", "heartbeat_echo", "plc_cycle")
HOLDING_NAMES = ("fuel_cmd", "air_cmd", "heartbeat", "command_word")

# plc_status bits (IR 4)
STATUS_WATCHDOG_TRIPPED = 1 << 0
STATUS_FUEL_DRIVE_FAULT = 1 << 1
STATUS_AIR_SERVO_FAULT = 1 << 2
STATUS_LOCAL_MANUAL = 1 << 3
# command_word bits (HR 5)
CMD_REMOTE_ENABLE = 1 << 0
CMD_WATCHDOG_RESET = 1 << 1

_WIDTH = {"float32": 2, "uint16": 1, "int16": 1}


@dataclass(frozen=True)
class RegisterSpec:
    address: int = field(metadata=rng(ge=0, le=65534))
    type: Literal["float32", "uint16", "int16"]
    unit: str = ""
    scale: float = field(default=1.0, metadata=rng(gt=0))
    min: float | None = None
    max: float | None = None

    @property
    def width(self) -> int:
        return _WIDTH[self.type]

    def check(self) -> list[tuple[str, str]]:
        out = []
        if self.min is not None and self.max is not None and not self.min < self.max:
            out.append(("min", f"must be below max ({self.min} >= {self.max})"))
        if self.type == "float32" and self.scale != 1.0:
            out.append(("scale", "applies to integer types only"))
        return out


@dataclass(frozen=True)
class PlcMapConfig:
    input_registers: dict[str, RegisterSpec]
    holding_registers: dict[str, RegisterSpec]
    unit_id: int = field(default=1, metadata=rng(ge=0, le=247))
    word_order: Literal["big", "little"] = "big"

    def check(self) -> list[tuple[str, str]]:
        out: list[tuple[str, str]] = []
        for table, names in (("input_registers", INPUT_NAMES), ("holding_registers", HOLDING_NAMES)):
            regs: dict[str, RegisterSpec] = getattr(self, table)
            for name in names:
                if name not in regs:
                    out.append((f"{table}.{name}", "missing required register"))
            for name in regs:
                if name not in names:
                    out.append((f"{table}.{name}", f"unknown register (known: {', '.join(names)})"))
            spans = sorted((s.address, s.address + s.width, n) for n, s in regs.items())
            for (_a0, a1, n0), (b0, _b1, n1) in itertools.pairwise(spans):
                if b0 < a1:
                    out.append((f"{table}.{n1}.address", f"overlaps register {n0!r}"))
        return out


class RegisterMap:
    """Encode/decode whole input and holding images for the configured map."""

    def __init__(self, cfg: PlcMapConfig) -> None:
        self.cfg = cfg
        self.unit_id = cfg.unit_id
        self.inputs = cfg.input_registers
        self.holdings = cfg.holding_registers
        self.input_start, self.input_count = _span(self.inputs)
        self.holding_start, self.holding_count = _span(self.holdings)

    @classmethod
    def from_file(cls, path: str | Path = DEFAULT_PLC_MAP) -> RegisterMap:
        return cls(configutil.load(PlcMapConfig, path))

    # -- words ---------------------------------------------------------------------------------------------
    def _encode_one(self, spec: RegisterSpec, value: float) -> list[int]:
        if spec.type == "float32":
            hi, lo = struct.unpack(">HH", struct.pack(">f", float(value)))
            return [hi, lo] if self.cfg.word_order == "big" else [lo, hi]
        if not math.isfinite(value):
            raise ValueError(f"cannot encode non-finite value {value!r} as {spec.type}")
        raw = int(round(value * spec.scale))
        if spec.type == "uint16":
            if not 0 <= raw <= 0xFFFF:
                raise ValueError(f"value {value!r} does not fit uint16")
            return [raw]
        if not -0x8000 <= raw <= 0x7FFF:
            raise ValueError(f"value {value!r} does not fit int16")
        return [raw & 0xFFFF]

    def _decode_one(self, spec: RegisterSpec, words: list[int]) -> float:
        if spec.type == "float32":
            hi, lo = (words[0], words[1]) if self.cfg.word_order == "big" else (words[1], words[0])
            return float(struct.unpack(">f", struct.pack(">HH", hi & 0xFFFF, lo & 0xFFFF))[0])
        raw = words[0] & 0xFFFF
        if spec.type == "int16" and raw >= 0x8000:
            raw -= 0x10000
        return raw / spec.scale if spec.scale != 1.0 else raw

    def _encode(
        self, specs: dict[str, RegisterSpec], start: int, count: int, values: dict[str, float]
    ) -> list[int]:
        image = [0] * count
        for name, spec in specs.items():
            words = self._encode_one(spec, values.get(name, 0.0))
            image[spec.address - start : spec.address - start + spec.width] = words
        return image

    def _decode(self, specs: dict[str, RegisterSpec], start: int, regs: list[int]) -> dict[str, float]:
        return {
            name: self._decode_one(spec, list(regs[spec.address - start : spec.address - start + spec.width]))
            for name, spec in specs.items()
        }

    def encode_inputs(self, values: dict[str, float]) -> list[int]:
        return self._encode(self.inputs, self.input_start, self.input_count, values)

    def decode_inputs(self, regs: list[int]) -> dict[str, float]:
        return self._decode(self.inputs, self.input_start, regs)

    def encode_holding(self, values: dict[str, float]) -> list[int]:
        return self._encode(self.holdings, self.holding_start, self.holding_count, values)

    def decode_holding(self, regs: list[int]) -> dict[str, float]:
        return self._decode(self.holdings, self.holding_start, regs)

    def holding_violations(self, values: dict[str, float]) -> list[str]:
        """Names (with reasons) of holding values outside their configured [min, max] or non-finite."""
        bad = []
        for name, spec in self.holdings.items():
            v = values.get(name, 0.0)
            if not math.isfinite(v):
                bad.append(f"{name}={v!r} is not finite")
            elif spec.min is not None and v < spec.min:
                bad.append(f"{name}={v:g} below {spec.min:g}")
            elif spec.max is not None and v > spec.max:
                bad.append(f"{name}={v:g} above {spec.max:g}")
        return bad

    def limits(self, name: str) -> tuple[float, float]:
        spec = self.holdings[name]
        return (
            -math.inf if spec.min is None else spec.min,
            math.inf if spec.max is None else spec.max,
        )

    def replace(self, **kw: object) -> RegisterMap:
        return RegisterMap(dataclasses.replace(self.cfg, **kw))  # type: ignore[arg-type]


def _span(specs: dict[str, RegisterSpec]) -> tuple[int, int]:
    start = min(s.address for s in specs.values())
    end = max(s.address + s.width for s in specs.values())
    return start, end - start
