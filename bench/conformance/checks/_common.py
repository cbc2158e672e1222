"""What the checks share: picking objects from the EDS, PDO payloads, SYNC pacing."""

from __future__ import annotations

from collections.abc import Iterator

from bench.conformance.client import Tester
from bench.conformance.registry import EdsFile
from bench.conformance.result import CheckFailed
from protocols import cob, pdo
from protocols.od import Entry, encode_value

#: Objects a check must not write as a side effect (commands and targets).
COMMANDS = frozenset({0x6040, 0x6060, 0x6071, 0x607A, 0x60FF})
COMM_AREA = range(0x1000, 0x2000)


def entries(eds: EdsFile) -> Iterator[Entry]:
    """Every entry of the EDS, by index and sub-index."""
    return eds.od.entries()


def has(eds: EdsFile, index: int, sub: int = 0) -> bool:
    """The EDS defines ``index:sub``."""
    return index in eds.od and sub in eds.od[index]


def absent_index(eds: EdsFile, candidates: range = range(0x1000, 0x10000)) -> int:
    """An index the EDS does not define (the first gap in ``candidates``)."""
    for index in candidates:
        if index not in eds.od:
            return index
    raise CheckFailed("the EDS defines every index: no absent object to test with")


def missing_sub(eds: EdsFile) -> tuple[int, int] | None:
    """(index, sub) of a sub-index beyond the last one of an ARRAY / RECORD."""
    for obj in eds.od:
        if len(obj.entries) > 1 and max(obj.entries) < 0xFF:
            return obj.index, max(obj.entries) + 1
    return None


def long_readable(eds: EdsFile) -> Entry | None:
    """A readable entry whose default is longer than 4 bytes (needs segmented upload)."""
    for e in entries(eds):
        if e.access.readable and len(encode_value(e.data_type, e.default)) > 4:
            return e
    return None


def writable_variable(eds: EdsFile) -> Entry | None:
    """A read-write entry of variable size (string, domain) outside the comm area."""
    for e in entries(eds):
        if (e.data_type.size is None and e.access.value == "rw"
                and e.index not in COMM_AREA):
            return e
    return None


def limited_entry(eds: EdsFile, high: bool) -> Entry | None:
    """A read-write integer entry with a limit inside its type's range (outside
    the comm area and the commands), for the out-of-range aborts."""
    for e in entries(eds):
        if (e.access.value != "rw" or not e.data_type.is_integer or e.index in COMM_AREA
                or e.index in COMMANDS):
            continue
        low, top = e.data_type.int_range or (0, 0)
        if high and isinstance(e.high, int) and e.high < top:
            return e
        if not high and isinstance(e.low, int) and e.low > low:
            return e
    return None


def application_setting(eds: EdsFile) -> tuple[Entry, int] | None:
    """A read-write integer setting in 0x6000-0x9FFF and a valid value other
    than its default (to see what the resets restore)."""
    for e in entries(eds):
        if (0x6000 <= e.index <= 0x9FFF and e.access.value == "rw" and e.data_type.is_integer
                and e.index not in COMMANDS and not e.pdo_mappable
                and isinstance(e.default, int)):
            low, high = e.data_type.int_range or (0, 0)
            low = e.low if isinstance(e.low, int) else low
            high = e.high if isinstance(e.high, int) else high
            for value in (e.default + 1, e.default - 1):
                if low <= value <= high:
                    return e, value
    return None


def encode(e: Entry, value: object) -> bytes:
    """The wire form of ``value`` for ``e``."""
    return encode_value(e.data_type, value)  # type: ignore[arg-type]


def pdo_map(eds: EdsFile, map_index: int) -> pdo.PdoMap:
    """The (default) mapping of a PDO as the EDS gives it."""
    return pdo.from_od(eds.od, map_index)


def rpdo_payload(eds: EdsFile, number: int, values: dict[int, int]) -> bytes:
    """An RPDO of the EDS's default mapping with ``values`` by index (0 elsewhere)."""
    layout = pdo_map(eds, 0x1600 + number - 1)
    return layout.pack(*(values.get(e.index, 0) for e in layout.entries))


def tpdo_value(eds: EdsFile, number: int, data: bytes, index: int, sub: int = 0) -> int | None:
    """The value of ``index:sub`` in a TPDO of the EDS's default mapping (None if unmapped)."""
    layout = pdo_map(eds, 0x1A00 + number - 1)
    values = layout.unpack(data)
    for e, v in zip(layout.entries, values, strict=True):
        if (e.index, e.subindex) == (index, sub):
            return v
    return None


def cyclic_tpdos(eds: EdsFile) -> list[int]:
    """The TPDOs (numbers) valid by default with transmission type 1 (every SYNC)."""
    found = []
    for n in range(1, 513):
        comm = 0x1800 + n - 1
        if comm not in eds.od:
            break
        cob_id = eds.od.get(comm, 1)
        if isinstance(cob_id, int) and not cob_id & 1 << 31 and eds.od.get(comm, 2) == 1:
            found.append(n)
    return found


def synchronous_tpdo_with(eds: EdsFile, index: int, sub: int = 0) -> tuple[int, int] | None:
    """(number, transmission type) of a default-valid synchronous cyclic TPDO
    (types 1-240: every n-th SYNC) that maps ``index:sub``, type 1 first."""
    found = []
    for n in range(1, 513):
        comm = 0x1800 + n - 1
        if comm not in eds.od:
            break
        cob_id, tt = eds.od.get(comm, 1), eds.od.get(comm, 2)
        if (isinstance(cob_id, int) and not cob_id & 1 << 31 and isinstance(tt, int)
                and 1 <= tt <= 240
                and any((m.index, m.sub) == (index, sub)
                        for m in eds.od.pdo_mapping(0x1A00 + n - 1))):
            found.append((tt, n))
    return (min(found)[1], min(found)[0]) if found else None


def tpdo_with(eds: EdsFile, index: int, sub: int = 0) -> int | None:
    """The number of a default-valid TPDO of transmission type 1 that maps ``index:sub``."""
    for n in cyclic_tpdos(eds):
        if any((m.index, m.sub) == (index, sub) for m in eds.od.pdo_mapping(0x1A00 + n - 1)):
            return n
    return None


def sync_cycles(t: Tester, count: int, wait_s: float = 0.05) -> None:
    """``count`` SYNCs, each after the node answered the last one (its TPDO1) or
    ``wait_s`` passed: the fastest pace the node keeps up with."""
    tpdo1 = cob.tpdo_id(1, t.node_id)
    for _ in range(count):
        t.sync()
        t.wait_for(lambda r: r.cob_id == tpdo1, wait_s)


def u(value: int, size: int) -> bytes:
    """``value`` as ``size`` little-endian bytes (unsigned)."""
    return value.to_bytes(size, "little")


def i(value: int, size: int) -> bytes:
    """``value`` as ``size`` little-endian bytes (signed)."""
    return value.to_bytes(size, "little", signed=True)


def size_of(e: Entry) -> int:
    """Size in bytes of a fixed-size entry."""
    if e.data_type.size is None:
        raise CheckFailed(f"0x{e.index:04X}:{e.sub:02X} has no fixed size")
    return e.data_type.size


__all__ = [
    "COMMANDS",
    "COMM_AREA",
    "EdsFile",
    "absent_index",
    "application_setting",
    "cyclic_tpdos",
    "encode",
    "entries",
    "has",
    "i",
    "limited_entry",
    "long_readable",
    "missing_sub",
    "pdo_map",
    "rpdo_payload",
    "size_of",
    "sync_cycles",
    "synchronous_tpdo_with",
    "tpdo_value",
    "tpdo_with",
    "u",
    "writable_variable",
]
