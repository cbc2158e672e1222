"""What the checks share: picking objects from the EDS, PDO payloads, SYNC pacing,
the profile (0x1000), and setting up the PDOs a check needs by the CiA 301 procedure."""

from __future__ import annotations

from collections.abc import Iterator

from bench.conformance.client import Tester
from bench.conformance.registry import EdsFile
from bench.conformance.result import CheckFailed
from protocols import cob, pdo
from protocols.od import Entry, encode_value

#: CiA 402 (drives and motion control) in the low 16 bits of 0x1000.
PROFILE_CIA402 = 402
#: Bit 31 of a PDO (or EMCY) COB-ID: the object is not valid.
COB_INVALID = 1 << 31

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


def profile(t: Tester) -> int:
    """The device profile number the node reports (0x1000 bits 0-15)."""
    return t.read_uint(0x1000) & 0xFFFF


def is_drive(t: Tester) -> bool:
    """The node says it is a CiA 402 drive (0x1000)."""
    return profile(t) == PROFILE_CIA402


def _mappable(eds: EdsFile, tpdo: bool) -> list[Entry]:
    return [e for e in entries(eds)
            if e.pdo_mappable and e.data_type.size is not None and e.data_type.size <= 4
            and (e.access.readable if tpdo else e.access.writable)
            and e.index not in COMMANDS and e.index >= 0x1000]


def tpdo_object(eds: EdsFile) -> Entry:
    """A readable mappable object of the EDS to put into a TPDO the check configures
    (the error register 0x1001 first: every device has it)."""
    found = _mappable(eds, tpdo=True)
    if not found:
        raise CheckFailed("the EDS has no readable PDO-mappable object")
    return next((e for e in found if e.index == 0x1001), found[0])


def rpdo_object(eds: EdsFile) -> Entry | None:
    """A writable mappable object of the EDS outside the CiA 402 commands (None if none)."""
    found = _mappable(eds, tpdo=False)
    return found[0] if found else None


def has_pdo(eds: EdsFile, tpdo: bool, number: int) -> bool:
    """The EDS declares the communication and mapping objects of that PDO."""
    comm, mapping = (0x1800, 0x1A00) if tpdo else (0x1400, 0x1600)
    return comm + number - 1 in eds.od and mapping + number - 1 in eds.od


def remap(t: Tester, comm: int, mapping: int, objects: list[tuple[int, int, int]],
          transmission_type: int | None = None, cob_id: int | None = None) -> int:
    """Configure one PDO by the CiA 301 procedure; returns its (valid) COB-ID.

    Disable (COB-ID bit 31), clear the count, write the entries, set the
    count, set the transmission type, enable -- what a configuration tool
    does, in that order. The CAN-ID is the one the PDO has (``cob_id`` if
    given, the predefined connection set's if it has none).
    """
    current = t.read_uint(comm, 1)
    if cob_id is None:
        cob_id = current & 0x7FF
        if not cob_id:
            base = 0x180 if comm >= 0x1800 else 0x200
            number = comm - (0x1800 if comm >= 0x1800 else 0x1400)
            cob_id = base + 0x100 * number + t.node_id
    if not current & COB_INVALID:
        t.write_uint(comm, 1, current | COB_INVALID, 4)
    t.write_uint(mapping, 0, 0, 1)
    for sub, (index, isub, bits) in enumerate(objects, 1):
        t.write_uint(mapping, sub, index << 16 | isub << 8 | bits, 4)
    t.write_uint(mapping, 0, len(objects), 1)
    if transmission_type is not None:
        t.write_uint(comm, 2, transmission_type, 1)
    t.write_uint(comm, 1, cob_id, 4)
    return cob_id


def setup_tpdo(t: Tester, eds: EdsFile, number: int = 1, transmission_type: int = 1,
               objects: list[tuple[int, int, int]] | None = None) -> int:
    """Make TPDO ``number`` valid with ``objects`` (default: one readable mappable
    object of the EDS) and ``transmission_type``, in PRE-OPERATIONAL; returns its
    COB-ID. The caller ends with a reset node, which restores the configuration."""
    if not has_pdo(eds, True, number):
        raise CheckFailed(f"the EDS has no TPDO{number}")
    if objects is None:
        e = tpdo_object(eds)
        objects = [(e.index, e.sub, 8 * size_of(e))]
    t.pre_operational()
    return remap(t, 0x1800 + number - 1, 0x1A00 + number - 1, objects, transmission_type)


def setup_rpdo(t: Tester, eds: EdsFile, number: int = 1,
               objects: list[tuple[int, int, int]] | None = None) -> tuple[int, int]:
    """Make RPDO ``number`` valid (synchronous, type 1) with ``objects`` (default: one
    writable mappable object of the EDS); returns (COB-ID, mapped length in bytes)."""
    if not has_pdo(eds, False, number):
        raise CheckFailed(f"the EDS has no RPDO{number}")
    if objects is None:
        e = rpdo_object(eds)
        if e is None:
            raise CheckFailed("the EDS has no writable PDO-mappable object")
        objects = [(e.index, e.sub, 8 * size_of(e))]
    t.pre_operational()
    cob_id = remap(t, 0x1400 + number - 1, 0x1600 + number - 1, objects, 1)
    return cob_id, sum(bits for *_, bits in objects) // 8


__all__ = [
    "COB_INVALID",
    "COMMANDS",
    "COMM_AREA",
    "PROFILE_CIA402",
    "EdsFile",
    "absent_index",
    "application_setting",
    "cyclic_tpdos",
    "encode",
    "entries",
    "has",
    "has_pdo",
    "i",
    "is_drive",
    "limited_entry",
    "long_readable",
    "missing_sub",
    "pdo_map",
    "profile",
    "remap",
    "rpdo_object",
    "rpdo_payload",
    "setup_rpdo",
    "setup_tpdo",
    "size_of",
    "sync_cycles",
    "synchronous_tpdo_with",
    "tpdo_object",
    "tpdo_value",
    "tpdo_with",
    "u",
    "writable_variable",
]
