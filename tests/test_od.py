"""The drive's EDS and the object dictionary (protocols.od)."""

from __future__ import annotations

import configparser
import math
import struct

import canopen
import pytest

from protocols.errors import ConfigError, SdoAbortedError
from protocols.od import (
    ABORT_TEXT,
    EDS_PATH,
    AbortCode,
    AccessType,
    DataType,
    Entry,
    MappingEntry,
    ObjectDictionary,
    ObjectType,
    decode_value,
    encode_value,
    load_default,
    load_file,
    load_string,
    pack_mapping,
    push_error_history,
    unpack_mapping,
)

NODE_ID = 5


@pytest.fixture
def od() -> ObjectDictionary:
    return load_default(NODE_ID)


def abort_code(excinfo: pytest.ExceptionInfo[SdoAbortedError]) -> int:
    return excinfo.value.code


def u16(value: int) -> bytes:
    return value.to_bytes(2, "little")


def u32(value: int) -> bytes:
    return value.to_bytes(4, "little")


# ---------------------------------------------------------------------------
# The EDS file itself


def raw_eds() -> configparser.RawConfigParser:
    parser = configparser.RawConfigParser(inline_comment_prefixes=(";",))
    parser.read(EDS_PATH, encoding="utf-8")
    return parser


def test_every_entry_section_has_a_valid_type_access_default_and_mapping() -> None:
    parser = raw_eds()
    checked = 0
    for section in parser.sections():
        if not (section[:4].isalnum() and len(section) >= 4):
            continue
        try:
            int(section[:4], 16)
        except ValueError:
            continue
        otype = int(parser.get(section, "ObjectType", fallback="0x7"), 0)
        if len(section) == 4 and otype in (ObjectType.ARRAY, ObjectType.RECORD):
            assert parser.getint(section, "SubNumber") > 0
            continue
        checked += 1
        assert int(parser.get(section, "DataType"), 0) in set(DataType), section
        assert parser.get(section, "AccessType") in {a.value for a in AccessType}, section
        assert parser.has_option(section, "DefaultValue"), section
        assert parser.get(section, "PDOMapping") in ("0", "1"), section
    assert checked > 150


def test_canopen_imports_the_eds_and_agrees_with_our_loader(od: ObjectDictionary) -> None:
    theirs = canopen.objectdictionary.import_od(str(EDS_PATH), NODE_ID)
    count = 0
    for ours in od.entries():
        obj = theirs[ours.index]
        var = obj if isinstance(obj, canopen.objectdictionary.ODVariable) else obj[ours.sub]
        count += 1
        assert var.data_type == ours.data_type, ours
        assert var.access_type == ours.access.value, ours
        assert var.pdo_mappable == ours.pdo_mappable, ours
        if ours.data_type is DataType.REAL32:
            assert isinstance(ours.default, float)
            assert var.default == pytest.approx(ours.default, rel=1e-6)
        else:
            assert var.default == ours.default, ours
        if ours.data_type.is_integer:
            assert var.min == ours.low, ours
            assert var.max == ours.high, ours
    assert count == sum(
        1 if isinstance(o, canopen.objectdictionary.ODVariable) else len(o)
        for i, o in theirs.items()
        if i >= 0x1000
    )


def test_object_lists_and_device_info(od: ObjectDictionary) -> None:
    assert od.device_info["nrofrxpdo"] == "4"
    assert od.device_info["nroftxpdo"] == "4"
    assert od.dummies == frozenset({2, 3, 4, 5, 6, 7})
    assert {0x1000, 0x1001, 0x1018} <= set(od.objects)


def test_load_file_equals_load_default() -> None:
    a, b = load_file(EDS_PATH, NODE_ID), load_default(NODE_ID)
    assert [(e.index, e.sub, e.value) for e in a.entries()] == [
        (e.index, e.sub, e.value) for e in b.entries()
    ]


@pytest.mark.parametrize(
    ("index", "sub", "value"),
    [
        (0x1000, 0, 0x00020192),
        (0x1001, 0, 0),
        (0x1003, 0, 0),
        (0x1005, 0, 0x80),
        (0x1014, 0, 0x80 + NODE_ID),
        (0x1016, 0, 1),
        (0x1016, 1, 0),
        (0x1017, 0, 100),
        (0x1018, 0, 4),
        (0x1200, 1, 0x600 + NODE_ID),
        (0x1200, 2, 0x580 + NODE_ID),
        (0x603F, 0, 0),
        (0x605A, 0, 2),
        (0x6060, 0, 10),
        (0x6061, 0, 10),
        (0x6072, 0, 2992),
        (0x6076, 0, 1270),
        (0x60E4, 0, 1),
        (0x6502, 0, (1 << 7) | (1 << 8) | (1 << 9) | (1 << 16)),
        (0x2000, 0, 0),
        (0x2002, 1, 1 << 17),
        (0x2002, 2, 1 << 20),
        (0x2020, 0, 0),
    ],
)
def test_defaults(od: ObjectDictionary, index: int, sub: int, value: int) -> None:
    assert od.get(index, sub) == value


def test_gain_defaults_are_table_4(od: ObjectDictionary) -> None:
    assert od.get(0x2010, 1) == pytest.approx(25.1327, rel=1e-6)
    assert od.get(0x2010, 2) == pytest.approx(0.0391, rel=1e-6)
    assert od.get(0x2010, 3) == pytest.approx(0.03, rel=1e-6)
    assert od.entry(0x2003).data_type is DataType.REAL32


def test_strings_need_segmented_upload(od: ObjectDictionary) -> None:
    for index in (0x1008, 0x1009, 0x100A):
        assert od.entry(index).data_type is DataType.VISIBLE_STRING
        assert len(od.read(index)) > 4
    assert od.entry(0x2021).access is AccessType.RW
    assert od.entry(0x2022).data_type is DataType.DOMAIN
    assert od.entry(0x2020).access is AccessType.WO


def test_default_pdo_maps_match_design(od: ObjectDictionary) -> None:
    assert od.pdo_mapping(0x1600) == [MappingEntry(0x6040, 0, 16), MappingEntry(0x6071, 0, 16)]
    assert od.pdo_mapping(0x1A00) == [MappingEntry(0x6064, 0, 32), MappingEntry(0x60E4, 1, 32)]
    assert od.pdo_mapping(0x1A01) == [MappingEntry(0x6041, 0, 16), MappingEntry(0x6077, 0, 16)]
    for index in (0x1601, 0x1602, 0x1603, 0x1A02, 0x1A03):
        assert od.pdo_mapping(index) == []
    for index in (0x1600, 0x1601, 0x1602, 0x1603, 0x1A00, 0x1A01, 0x1A02, 0x1A03):
        assert len(od[index].entries) == 9


def test_default_pdo_communication(od: ObjectDictionary) -> None:
    valid = 1 << 31
    assert od.get(0x1400, 1) == 0x200 + NODE_ID
    assert od.get(0x1401, 1) == valid | (0x300 + NODE_ID)
    assert od.get(0x1402, 1) == valid | (0x400 + NODE_ID)
    assert od.get(0x1403, 1) == valid | (0x500 + NODE_ID)
    assert od.get(0x1800, 1) == 0x180 + NODE_ID
    assert od.get(0x1801, 1) == 0x280 + NODE_ID
    assert od.get(0x1802, 1) == valid | (0x380 + NODE_ID)
    assert od.get(0x1803, 1) == valid | (0x480 + NODE_ID)
    for index in (0x1400, 0x1800):
        assert od.get(index, 2) == 1
    assert od.get(0x1801, 2) == 4  # statusword + torque actual at every 4th SYNC
    for index in range(0x1800, 0x1804):
        assert od.get(index, 3) == 0
        assert od.get(index, 5) == 0


def test_pdo_layout_builds_the_default_pdos(od: ObjectDictionary) -> None:
    from protocols import pdo

    assert pdo.build_map(od.pdo_layout(0x1600)) == pdo.RPDO1_DEFAULT
    assert pdo.build_map(od.pdo_layout(0x1A00)) == pdo.TPDO1_DEFAULT
    assert pdo.build_map(od.pdo_layout(0x1A01)) == pdo.TPDO2_DEFAULT


def test_pdo_layout_of_a_dummy(od: ObjectDictionary) -> None:
    od.write(0x1401, 1, u32((1 << 31) | 0x305))
    od.write(0x1601, 1, u32(0x00030010))  # INTEGER16 dummy
    od.write(0x1601, 0, b"\x01")
    assert od.pdo_layout(0x1601) == [(0x0003, 0, 16, True)]


def test_default_mappings_are_valid_objects(od: ObjectDictionary) -> None:
    for index in (0x1600, 0x1A00, 0x1A01):
        for mapped in od.pdo_mapping(index):
            entry = od.entry(mapped.index, mapped.sub)
            assert entry.pdo_mappable
            assert entry.bit_length == mapped.bits


@pytest.mark.parametrize("node_id", [1, 42, 127])
def test_node_id_substitution(node_id: int) -> None:
    od = load_default(node_id)
    assert od.node_id == node_id
    assert od.get(0x1014) == 0x80 + node_id
    assert od.get(0x1800, 1) == 0x180 + node_id
    assert od.get(0x1403, 1) == (1 << 31) | (0x500 + node_id)


@pytest.mark.parametrize("node_id", [0, 128, -1, True, "5"])
def test_bad_node_id(node_id: object) -> None:
    with pytest.raises(ConfigError):
        load_default(node_id)  # type: ignore[arg-type]


# ---------------------------------------------------------------------------
# Data types


def test_data_type_sizes_and_struct_codes() -> None:
    for data_type in DataType:
        code = data_type.struct_code
        if code is not None:
            assert struct.calcsize(code) == data_type.size
    assert DataType.INTEGER24.size == 3
    assert DataType.INTEGER24.int_range == (-(1 << 23), (1 << 23) - 1)
    assert DataType.UNSIGNED64.int_range == (0, (1 << 64) - 1)
    assert DataType.VISIBLE_STRING.size is None
    assert DataType.REAL32.int_range is None


@pytest.mark.parametrize(
    ("data_type", "value", "wire"),
    [
        (DataType.BOOLEAN, True, b"\x01"),
        (DataType.INTEGER8, -2, b"\xfe"),
        (DataType.INTEGER16, -300, struct.pack("<h", -300)),
        (DataType.INTEGER24, -2, b"\xfe\xff\xff"),
        (DataType.INTEGER32, -(1 << 31), b"\x00\x00\x00\x80"),
        (DataType.UNSIGNED8, 255, b"\xff"),
        (DataType.UNSIGNED16, 2992, b"\xb0\x0b"),
        (DataType.UNSIGNED48, 1 << 40, b"\x00\x00\x00\x00\x00\x01"),
        (DataType.UNSIGNED64, (1 << 64) - 1, b"\xff" * 8),
        (DataType.REAL32, 0.5, struct.pack("<f", 0.5)),
        (DataType.REAL64, 0.1, struct.pack("<d", 0.1)),
        (DataType.VISIBLE_STRING, "abc", b"abc"),
        (DataType.UNICODE_STRING, "ä", "ä".encode("utf-16-le")),
        (DataType.OCTET_STRING, b"\x00\x01", b"\x00\x01"),
        (DataType.DOMAIN, b"", b""),
        (DataType.TIME_OF_DAY, bytes(6), bytes(6)),
    ],
)
def test_encode_decode(data_type: DataType, value: object, wire: bytes) -> None:
    assert encode_value(data_type, value) == wire  # type: ignore[arg-type]
    assert decode_value(data_type, wire) == value


@pytest.mark.parametrize(
    ("data_type", "value"),
    [
        (DataType.UNSIGNED8, 256),
        (DataType.UNSIGNED8, -1),
        (DataType.INTEGER16, 1 << 15),
        (DataType.INTEGER32, 1.5),
        (DataType.REAL32, 1e39),
        (DataType.REAL32, "x"),
        (DataType.VISIBLE_STRING, "tab\t"),
        (DataType.VISIBLE_STRING, b"abc"),
        (DataType.DOMAIN, "abc"),
        (DataType.TIME_OF_DAY, bytes(5)),
        (DataType.BOOLEAN, 2),
    ],
)
def test_encode_refuses(data_type: DataType, value: object) -> None:
    with pytest.raises(ValueError):
        encode_value(data_type, value)  # type: ignore[arg-type]


def test_mapping_pack_unpack() -> None:
    assert pack_mapping(0x60E4, 1, 32) == 0x60E40120
    assert unpack_mapping(0x60E40120) == MappingEntry(0x60E4, 1, 32)
    with pytest.raises(ValueError):
        pack_mapping(0x10000, 0, 8)


# ---------------------------------------------------------------------------
# Abort codes


CIA301_CODES = {
    0x05030000, 0x05040000, 0x05040001, 0x05040002, 0x05040003, 0x05040004, 0x05040005,
    0x06010000, 0x06010001, 0x06010002, 0x06020000, 0x06040041, 0x06040042, 0x06040043,
    0x06040047, 0x06060000, 0x06070010, 0x06070012, 0x06070013, 0x06090011, 0x06090030,
    0x06090031, 0x06090032, 0x06090036, 0x060A0023, 0x08000000, 0x08000020, 0x08000021,
    0x08000022, 0x08000023, 0x08000024,
}  # fmt: skip


def test_abort_table_is_complete() -> None:
    assert set(ABORT_TEXT) == CIA301_CODES == {int(code) for code in AbortCode}
    assert all(text and text[0].isupper() for text in ABORT_TEXT.values())


# ---------------------------------------------------------------------------
# External access: read / write


@pytest.mark.parametrize(
    ("index", "sub", "code"),
    [
        (0x4000, 0, 0x06020000),
        (0x1018, 5, 0x06090011),
        (0x6040, 1, 0x06090011),
        (0x2020, 0, 0x06010001),
    ],
)
def test_read_aborts(od: ObjectDictionary, index: int, sub: int, code: int) -> None:
    with pytest.raises(SdoAbortedError) as excinfo:
        od.read(index, sub)
    assert abort_code(excinfo) == code


@pytest.mark.parametrize(
    ("index", "sub", "data", "code"),
    [
        (0x4000, 0, b"\x00", 0x06020000),
        (0x1018, 9, u32(0), 0x06090011),
        (0x1000, 0, u32(0), 0x06010002),
        (0x1008, 0, b"name", 0x06010002),
        (0x6041, 0, u16(0), 0x06010002),
        (0x6040, 0, u32(0), 0x06070012),
        (0x6040, 0, b"\x00", 0x06070013),
        (0x2021, 0, b"x" * 5000, 0x06070012),
        (0x2021, 0, b"bad\x00", 0x06090030),
        (0x6072, 0, u16(3001), 0x06090031),
        (0x2000, 0, b"\x03", 0x06090031),
        (0x605D, 0, u16(0), 0x06090032),
        (0x2001, 0, u32(100001), 0x06090031),
        (0x2002, 1, u32(0), 0x06090032),
        (0x2003, 0, struct.pack("<f", -0.5), 0x06090032),
        (0x2003, 0, struct.pack("<f", 4.0), 0x06090031),
        (0x2003, 0, struct.pack("<f", math.nan), 0x06090030),
        (0x2010, 3, struct.pack("<f", 0.0), 0x06090032),
        (0x1003, 0, b"\x01", 0x06090030),
        (0x1600, 0, b"\x09", 0x06090031),
    ],
)
def test_write_aborts(od: ObjectDictionary, index: int, sub: int, data: bytes, code: int) -> None:
    before = od.get(index, sub) if index in od and sub in od[index] else None
    with pytest.raises(SdoAbortedError) as excinfo:
        od.write(index, sub, data)
    assert abort_code(excinfo) == code
    if before is not None:
        assert od.get(index, sub) == before or (isinstance(before, float) and math.isnan(before))


def test_write_within_limits(od: ObjectDictionary) -> None:
    od.write(0x6072, 0, u16(3000))
    od.write(0x2000, 0, b"\x02")
    od.write(0x605D, 0, u16(4))
    od.write(0x2003, 0, struct.pack("<f", 0.25))
    od.write(0x2021, 0, b"x" * 4096)
    od.write(0x2022, 0, bytes(range(256)))
    od.write(0x2020, 0, u32(0xDEADBEEF))
    assert od.get(0x6072) == 3000
    assert od.get(0x2000) == 2
    assert od.get(0x2003) == 0.25
    assert od.get(0x2020) == 0xDEADBEEF
    assert od.read(0x2022) == bytes(range(256))


def test_check_access_false_is_the_device_path(od: ObjectDictionary) -> None:
    od.write(0x6041, 0, u16(0x0237), check_access=False)
    assert od.get(0x6041) == 0x0237
    assert od.read(0x2020, check_access=False) == u32(0)


def test_get_set_bypass_access_and_limits(od: ObjectDictionary) -> None:
    od.set(0x6064, 0, -123456)
    assert od.read(0x6064) == struct.pack("<i", -123456)
    od.set(0x1000, 0, 0x1234)
    assert od.get(0x1000) == 0x1234
    od.set(0x2003, 0, 0.1)
    assert od.get(0x2003) == struct.unpack("<f", struct.pack("<f", 0.1))[0]
    with pytest.raises(ValueError):
        od.set(0x6064, 0, 1 << 31)
    with pytest.raises(SdoAbortedError):
        od.set(0x4000, 0, 1)


def test_reset_restores_defaults(od: ObjectDictionary) -> None:
    od.write(0x1017, 0, u16(50))
    od.write(0x2000, 0, b"\x01")
    od.reset(0x1000, 0x1FFF)
    assert od.get(0x1017) == 100
    assert od.get(0x2000) == 1
    od.reset()
    assert od.get(0x2000) == 0


def test_copy_is_independent(od: ObjectDictionary) -> None:
    clone = od.copy()
    clone.write(0x2000, 0, b"\x02")
    assert od.get(0x2000) == 0
    assert clone.get(0x2000) == 2


# ---------------------------------------------------------------------------
# Hooks


def test_read_hook_makes_an_entry_live(od: ObjectDictionary) -> None:
    counts = iter([10, -20])
    od.on_read(0x6064, 0, lambda entry: next(counts))
    assert od.read(0x6064) == struct.pack("<i", 10)
    assert od.read(0x6064) == struct.pack("<i", -20)
    assert od.get(0x6064) == 0  # get is the stored value, hooks are for the network
    od.on_read(0x6064, 0, None)
    assert od.read(0x6064) == struct.pack("<i", 0)


def test_read_hook_with_a_bad_value_is_a_general_error(od: ObjectDictionary) -> None:
    od.on_read(0x6077, 0, lambda entry: 1 << 20)
    with pytest.raises(SdoAbortedError) as excinfo:
        od.read(0x6077)
    assert abort_code(excinfo) == 0x08000000


def test_read_hook_may_abort(od: ObjectDictionary) -> None:
    def no_data(entry: Entry) -> int:
        raise SdoAbortedError(0x08000024)

    od.on_read(0x60E4, None, no_data)
    with pytest.raises(SdoAbortedError) as excinfo:
        od.read(0x60E4, 1)
    assert abort_code(excinfo) == 0x08000024


def test_write_hook_sees_new_and_old_value(od: ObjectDictionary) -> None:
    seen: list[tuple[int, int, object, object]] = []
    od.on_write(
        0x6040, 0, lambda entry, old: seen.append((entry.index, entry.sub, entry.value, old))
    )
    od.write(0x6040, 0, u16(0x06))
    od.write(0x6040, 0, u16(0x0F))
    assert seen == [(0x6040, 0, 0x06, 0), (0x6040, 0, 0x0F, 0x06)]
    od.set(0x6040, 0, 0)
    assert len(seen) == 2  # set() is the device's own access: no hook


def test_write_hook_abort_restores_the_old_value(od: ObjectDictionary) -> None:
    def forbid(entry: Entry, old: object) -> None:
        raise SdoAbortedError(0x08000022)

    od.on_write(range(0x2000, 0x2100), None, forbid)
    with pytest.raises(SdoAbortedError) as excinfo:
        od.write(0x2010, 2, struct.pack("<f", 1.0))
    assert abort_code(excinfo) == 0x08000022
    assert od.get(0x2010, 2) == pytest.approx(0.0391)
    with pytest.raises(SdoAbortedError):
        od.write(0x2000, 0, b"\x01")
    assert od.get(0x2000) == 0
    od.on_write(range(0x2000, 0x2100), None, None)
    od.write(0x2000, 0, b"\x01")
    assert od.get(0x2000) == 1


def test_sub_specific_hook_wins(od: ObjectDictionary) -> None:
    od.on_read(0x2002, None, lambda entry: 7)
    od.on_read(0x2002, 2, lambda entry: 9)
    assert od.read(0x2002, 1) == u32(7)
    assert od.read(0x2002, 2) == u32(9)


@pytest.mark.parametrize(
    ("index", "sub"), [(0x4000, 0), (0x6040, 3), (range(0x3000, 0x3100), None)]
)
def test_hook_on_missing_object(od: ObjectDictionary, index: int | range, sub: int | None) -> None:
    with pytest.raises(ConfigError):
        od.on_read(index, sub, lambda entry: 0)
    with pytest.raises(ConfigError):
        od.on_write(index, sub, lambda entry, old: None)


# ---------------------------------------------------------------------------
# CiA 301 rules: PDO communication and mapping, error history


def disable_pdo(od: ObjectDictionary, comm: int) -> None:
    cob = od.get(comm, 1)
    assert isinstance(cob, int)
    od.write(comm, 1, u32(cob | (1 << 31)))


def test_remap_tpdo_with_the_cia301_procedure(od: ObjectDictionary) -> None:
    with pytest.raises(SdoAbortedError) as excinfo:
        od.write(0x1A00, 0, b"\x00")
    assert abort_code(excinfo) == 0x06010000  # the PDO is valid
    disable_pdo(od, 0x1800)
    with pytest.raises(SdoAbortedError) as excinfo:
        od.write(0x1A00, 1, u32(0x60410010))
    assert abort_code(excinfo) == 0x06010000  # sub0 is not 0
    od.write(0x1A00, 0, b"\x00")
    od.write(0x1A00, 1, u32(0x60410010))
    od.write(0x1A00, 2, u32(0x606C0020))
    od.write(0x1A00, 3, u32(0x60770010))
    od.write(0x1A00, 0, b"\x03")
    od.write(0x1800, 1, u32(0x180 + NODE_ID))
    assert od.pdo_mapping(0x1A00) == [
        MappingEntry(0x6041, 0, 16),
        MappingEntry(0x606C, 0, 32),
        MappingEntry(0x6077, 0, 16),
    ]


@pytest.mark.parametrize(
    ("map_index", "value", "code"),
    [
        (0x1A00, 0x65020020, 0x06040041),  # supported drive modes: not mappable
        (0x1A00, 0x40000020, 0x06040041),  # no such object
        (0x1A00, 0x60410020, 0x06040041),  # wrong bit length
        (0x1A00, 0x60410048, 0x06040042),  # longer than a PDO
        (0x1A00, 0x00050008, 0x06040041),  # dummies are for RPDOs only
        (0x1600, 0x60410010, 0x06040041),  # statusword is read-only: not in an RPDO
        (0x1600, 0x00070021, 0x06040041),  # dummy with the wrong length
    ],
)
def test_bad_mapping_entries(od: ObjectDictionary, map_index: int, value: int, code: int) -> None:
    disable_pdo(od, map_index - 0x200)
    od.write(map_index, 0, b"\x00")
    with pytest.raises(SdoAbortedError) as excinfo:
        od.write(map_index, 1, u32(value))
    assert abort_code(excinfo) == code


def test_mapping_count_checks_the_total_length(od: ObjectDictionary) -> None:
    disable_pdo(od, 0x1800)
    od.write(0x1A00, 0, b"\x00")
    od.write(0x1A00, 3, u32(0x60410010))  # 32 + 32 + 16 bits
    with pytest.raises(SdoAbortedError) as excinfo:
        od.write(0x1A00, 0, b"\x03")
    assert abort_code(excinfo) == 0x06040042
    with pytest.raises(SdoAbortedError) as excinfo:
        od.write(0x1A00, 0, b"\x04")  # entry 4 is empty
    assert abort_code(excinfo) == 0x06040041
    od.write(0x1A00, 0, b"\x02")
    assert od.pdo_mapping(0x1A00)[1] == MappingEntry(0x60E4, 1, 32)


def test_rpdo_dummy_mapping(od: ObjectDictionary) -> None:
    disable_pdo(od, 0x1400)
    od.write(0x1600, 0, b"\x00")
    od.write(0x1600, 1, u32(0x00060010))  # UNSIGNED16 dummy instead of the controlword
    od.write(0x1600, 0, b"\x02")
    assert od.pdo_mapping(0x1600)[0] == MappingEntry(0x0006, 0, 16)


def test_pdo_cob_id_rules(od: ObjectDictionary) -> None:
    with pytest.raises(SdoAbortedError) as excinfo:
        od.write(0x1800, 1, u32(0x190))  # new CAN-ID while valid
    assert abort_code(excinfo) == 0x06090030
    with pytest.raises(SdoAbortedError) as excinfo:
        od.write(0x1800, 1, u32((1 << 29) | 0x185))  # 29-bit identifier
    assert abort_code(excinfo) == 0x06090030
    od.write(0x1800, 1, u32((1 << 31) | 0x190))  # invalidate and change at once is fine
    od.write(0x1800, 1, u32(0x190))
    assert od.get(0x1800, 1) == 0x190
    od.write(0x1800, 1, u32((1 << 30) | 0x190))  # the RTR bit is not part of the CAN-ID


@pytest.mark.parametrize(
    ("index", "value", "ok"),
    [(0x1400, 0, True), (0x1400, 240, True), (0x1400, 241, False), (0x1400, 252, False),
     (0x1400, 254, True), (0x1800, 251, False), (0x1800, 252, True), (0x1800, 255, True)],
)  # fmt: skip
def test_transmission_types(od: ObjectDictionary, index: int, value: int, ok: bool) -> None:
    if ok:
        od.write(index, 2, bytes([value]))
        assert od.get(index, 2) == value
    else:
        with pytest.raises(SdoAbortedError) as excinfo:
            od.write(index, 2, bytes([value]))
        assert abort_code(excinfo) == 0x06090030


def test_error_history(od: ObjectDictionary) -> None:
    with pytest.raises(SdoAbortedError) as excinfo:
        od.read(0x1003, 1)
    assert abort_code(excinfo) == 0x08000024
    for code in range(1, 11):
        push_error_history(od, 0x1000 + code)
    assert od.get(0x1003, 0) == 8
    assert od.read(0x1003, 1) == u32(0x100A)  # newest first
    assert od.get(0x1003, 8) == 0x1003
    od.write(0x1003, 0, b"\x00")
    assert od.get(0x1003, 0) == 0
    assert od.get(0x1003, 1) == 0


# ---------------------------------------------------------------------------
# Loader


MINIMAL = """
[MandatoryObjects]
SupportedObjects=2
1=0x1000
2=0x1018

[1000]
ParameterName=Device type
DataType=0x0007
AccessType=ro
DefaultValue=0x00020192
PDOMapping=0

[1018]
ParameterName=Identity
ObjectType=0x9
SubNumber=2

[1018sub0]
ParameterName=Highest sub-index supported
DataType=0x0005
AccessType=ro
DefaultValue=1

[1018Sub1]
ParameterName=Vendor-ID
DataType=0x0007
AccessType=ro
DefaultValue=0x180+$NODEID
"""


def extra(body: str, index: str = "2000") -> str:
    return MINIMAL.replace("SupportedObjects=2\n", f"SupportedObjects=3\n3=0x{index}\n") + body


def test_minimal_eds() -> None:
    od = load_string(MINIMAL, 3)
    assert od.get(0x1018, 1) == 0x183  # 0x180+$NODEID, sub in mixed case
    assert od.entry(0x1000).pdo_mappable is False
    assert od[0x1018].object_type is ObjectType.RECORD


@pytest.mark.parametrize(
    ("data_type", "raw", "value"),
    [
        ("0x0003", "0xFFFF", -1),  # hexadecimal of a signed type: two's complement
        ("0x0003", "-5", -5),
        ("0x0005", "010", 8),  # CiA 306: a leading 0 is octal
        ("0x0005", "", 0),
        ("0x0008", "1.5", 1.5),
        ("0x0001", "1", True),
        ("0x000A", "00ff", b"\x00\xff"),
        ("0x000B", "ä", "ä"),
    ],
)
def test_value_syntax(data_type: str, raw: str, value: object) -> None:
    od = load_string(
        extra(f"[2000]\nDataType={data_type}\nAccessType=rw\nDefaultValue={raw}\n"), NODE_ID
    )
    assert od.get(0x2000) == value


def test_parameter_value_wins_over_default() -> None:
    od = load_string(
        extra("[2000]\nDataType=0x0005\nAccessType=rw\nDefaultValue=1\nParameterValue=2\n"),
        NODE_ID,
    )
    assert od.get(0x2000) == 2
    assert od.entry(0x2000).default == 2


def test_unicode_string_odd_length() -> None:
    od = load_string(extra("[2000]\nDataType=0x000B\nAccessType=rw\nDefaultValue=ab\n"), NODE_ID)
    with pytest.raises(SdoAbortedError) as excinfo:
        od.write(0x2000, 0, b"abc")
    assert abort_code(excinfo) == 0x06070010
    od.write(0x2000, 0, "xy".encode("utf-16-le"))
    assert od.get(0x2000) == "xy"


@pytest.mark.parametrize(
    "body",
    [
        "[2000]\nDataType=0x0042\nAccessType=rw\nDefaultValue=0\n",
        "[2000]\nDataType=0x0005\nAccessType=readwrite\nDefaultValue=0\n",
        "[2000]\nAccessType=rw\nDefaultValue=0\n",
        "[2000]\nDataType=0x0005\nAccessType=rw\nDefaultValue=300\n",
        "[2000]\nDataType=0x0005\nAccessType=rw\nDefaultValue=zz\n",
        "[2000]\nDataType=0x0005\nAccessType=rw\nLowLimit=5\nHighLimit=1\nDefaultValue=3\n",
        "[2000]\nDataType=0x0005\nAccessType=rw\nHighLimit=2\nDefaultValue=3\n",
        "[2000]\nDataType=0x000F\nAccessType=rw\nDefaultValue=\nPDOMapping=1\n",
        "[2000]\nDataType=0x0009\nAccessType=rw\nLowLimit=1\nDefaultValue=x\n",
        "[2000]\nObjectType=0x8\nSubNumber=2\n[2000sub0]\nDataType=0x0005\nAccessType=ro\n"
        "DefaultValue=1\n",
        "[2000]\nObjectType=0x8\nSubNumber=1\n[2000sub1]\nDataType=0x0005\nAccessType=ro\n"
        "DefaultValue=1\n",
        "[2000]\nObjectType=0x8\nCompactSubObj=2\n",
        "[2000]\nObjectType=0x3\n",
        "[2000sub1]\nDataType=0x0005\nAccessType=ro\nDefaultValue=1\n",
        "[3000]\nDataType=0x0005\nAccessType=ro\nDefaultValue=1\n",
        "[1000]\nDataType=0x0005\nAccessType=ro\nDefaultValue=1\n",
        "[2000]\nDataType=0x0005\nDataType=0x0006\nAccessType=ro\nDefaultValue=1\n",
    ],
)
def test_bad_eds(body: str) -> None:
    with pytest.raises(ConfigError):
        load_string(extra(body), NODE_ID)


def test_load_file_missing(tmp_path: object) -> None:
    with pytest.raises(ConfigError):
        load_file("/nonexistent/drive.eds", NODE_ID)
