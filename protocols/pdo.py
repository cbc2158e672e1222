"""Process data objects: mapping entries and the pack / unpack of PDO payloads.

A PDO map is the list of objects a PDO carries, in order (CiA 301 0x1600 /
0x1A00 sub-entries: ``index << 16 | subindex << 8 | bit length``). This module
turns a map into a compiled little-endian layout so that packing the default
PDOs costs one ``struct`` call.
"""

from __future__ import annotations

import struct
from collections.abc import Sequence
from dataclasses import dataclass, field

from protocols.errors import FrameDecodeError
from protocols.od import ObjectDictionary

_CODES = {(8, False): "B", (8, True): "b", (16, False): "H", (16, True): "h",
          (32, False): "I", (32, True): "i", (64, False): "Q", (64, True): "q"}


@dataclass(frozen=True)
class MappedObject:
    """One object in a PDO map."""

    index: int
    subindex: int
    bits: int
    signed: bool

    @property
    def mapping_value(self) -> int:
        """The 32-bit value written to a mapping parameter sub-entry."""
        return self.index << 16 | self.subindex << 8 | self.bits


@dataclass(frozen=True)
class PdoMap:
    """An ordered PDO map and its compiled layout."""

    entries: tuple[MappedObject, ...]
    _struct: struct.Struct = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        try:
            codes = "".join(_CODES[(e.bits, e.signed)] for e in self.entries)
        except KeyError as err:
            raise ValueError(f"unsupported mapped object size in {self.entries}") from err
        layout = struct.Struct("<" + codes)
        if layout.size > 8:
            raise ValueError(f"PDO map of {layout.size} bytes exceeds 8")
        object.__setattr__(self, "_struct", layout)

    @property
    def size(self) -> int:
        """Payload length in bytes."""
        return self._struct.size

    @property
    def codec(self) -> struct.Struct:
        """The compiled layout: its ``pack`` / ``unpack`` without :meth:`unpack`'s
        length check (for a caller that compiles its own plan)."""
        return self._struct

    def pack(self, *values: int) -> bytes:
        """Pack one value per entry into the payload."""
        return self._struct.pack(*values)

    def unpack(self, data: bytes | bytearray) -> tuple[int, ...]:
        """Unpack a payload into one value per entry.

        Raises
        ------
        FrameDecodeError
            If the payload length does not match the map.
        """
        if len(data) != self._struct.size:
            raise FrameDecodeError(f"PDO of {len(data)} bytes, map needs {self._struct.size}")
        return self._struct.unpack(data)


def build_map(entries: Sequence[tuple[int, int, int, bool]]) -> PdoMap:
    """Build a map from (index, subindex, bits, signed) tuples."""
    return PdoMap(tuple(MappedObject(*e) for e in entries))


def from_od(od: ObjectDictionary, map_index: int) -> PdoMap:
    """The mapping in force of ``map_index`` (0x1600-0x17FF, 0x1A00-0x1BFF), compiled.

    With a freshly loaded EDS that is the default mapping, e.g. for a master
    that wants to know the drive's process data from the EDS.

    Raises
    ------
    ValueError
        The mapping has an object this module cannot pack.
    """
    return build_map(od.pdo_layout(map_index))


# Default process data (DESIGN: "Units and default process data").
CONTROLWORD = MappedObject(0x6040, 0, 16, False)
TARGET_TORQUE = MappedObject(0x6071, 0, 16, True)
POSITION_ACTUAL = MappedObject(0x6064, 0, 32, True)
ARM_POSITION_ACTUAL = MappedObject(0x60E4, 1, 32, True)
STATUSWORD = MappedObject(0x6041, 0, 16, False)
TORQUE_ACTUAL = MappedObject(0x6077, 0, 16, True)

RPDO1_DEFAULT = PdoMap((CONTROLWORD, TARGET_TORQUE))
TPDO1_DEFAULT = PdoMap((POSITION_ACTUAL, ARM_POSITION_ACTUAL))
TPDO2_DEFAULT = PdoMap((STATUSWORD, TORQUE_ACTUAL))
