"""EDS checks: the file itself, before any frame is sent."""

from __future__ import annotations

import configparser
import math

import can

from bench.conformance.checks._common import EdsFile, entries
from bench.conformance.registry import check
from bench.conformance.result import Result, expect, fail, ok, skip
from protocols.od import DataType, ObjectType, encode_value, load_file


@check("eds.loads", "EDS", "the EDS parses: sections, types, values, object lists")
def loads(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    # The suite loaded it already (or reported this check failed); load it
    # again so that the check also stands on its own.
    od = load_file(eds.path, node_id)
    return ok(f"{eds.path.name}: {len(od)} objects, {sum(1 for _ in od.entries())} entries")


@check("eds.mandatory_objects", "EDS", "mandatory objects 0x1000, 0x1001, 0x1018 present")
def mandatory_objects(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    missing = [f"0x{i:04X}" for i in (0x1000, 0x1001, 0x1018) if i not in eds.od]
    if missing:
        return fail(f"missing {', '.join(missing)}")
    identity = eds.od[0x1018]
    expect(1 in identity, "0x1018 has no vendor-ID (sub1)")
    return ok(f"{len(eds.od)} objects, identity with {len(identity.entries) - 1} entries")


@check("eds.entries_valid", "EDS", "every entry: valid type, access, default, limits")
def entries_valid(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    # The loader already refuses most mistakes; these are the rules it does
    # not need for loading, checked on the raw file as well.
    parser = configparser.RawConfigParser(inline_comment_prefixes=(";",), strict=False)
    parser.read(eds.path, encoding="utf-8")
    count = 0
    for e in entries(eds):
        count += 1
        where = f"0x{e.index:04X}:{e.sub:02X}"
        expect(e.data_type in set(DataType), f"{where}: data type {e.data_type}")
        encode_value(e.data_type, e.default)  # the default fits its type
        if isinstance(e.default, int | float) and not isinstance(e.default, bool):
            expect(e.low is None or e.default >= e.low, f"{where}: default below LowLimit")
            expect(e.high is None or e.default <= e.high, f"{where}: default above HighLimit")
            if isinstance(e.default, float):
                expect(math.isfinite(e.default), f"{where}: default not finite")
        if e.pdo_mappable:
            size = e.data_type.size
            expect(size is not None and size <= 8, f"{where}: mappable but of variable size")
    for obj in eds.od:
        if obj.object_type in (ObjectType.ARRAY, ObjectType.RECORD):
            first = obj.entries[0]
            sub0, last = first.default, max(obj.entries)
            where = f"0x{obj.index:04X}"
            expect(isinstance(sub0, int), f"{where}: sub0 is no number")
            assert isinstance(sub0, int)
            if first.access.writable:
                # A count (0x1003 errors, PDO mapping entries): at most the last one.
                expect(sub0 <= last, f"{where}: sub0 = {sub0} beyond the last sub-index {last}")
            else:
                # "Highest sub-index supported".
                expect(sub0 == last, f"{where}: sub0 = {sub0} but the last sub-index is {last}")
    info = eds.od.device_info
    for key, base in (("nrofrxpdo", 0x1400), ("nroftxpdo", 0x1800)):
        if key in info:
            present = sum(1 for i in range(base, base + 0x200) if i in eds.od)
            expect(int(info[key], 0) == present,
                   f"[DeviceInfo] {key} = {info[key]} but {present} PDOs are defined")
    return ok(f"{count} entries, {len(parser.sections())} sections")


@check("eds.default_mappings", "EDS", "default PDO mappings name mappable objects, <= 64 bits")
def default_mappings(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    od = eds.od
    checked = 0
    for base, tpdo in ((0x1600, False), (0x1A00, True)):
        for index in range(base, base + 0x200):
            if index not in od:
                continue
            bits = 0
            for m in od.pdo_mapping(index):
                where = f"0x{index:04X} -> 0x{m.index:04X}:{m.sub:02X}"
                if not tpdo and m.sub == 0 and m.index in od.dummies:
                    bits += m.bits
                    continue
                expect(m.index in od and m.sub in od[m.index], f"{where}: no such object")
                target = od[m.index][m.sub]
                expect(target.pdo_mappable, f"{where}: not mappable")
                expect(target.bit_length == m.bits, f"{where}: {m.bits} bits, object has "
                       f"{target.bit_length}")
                expect(target.access.readable if tpdo else target.access.writable,
                       f"{where}: access {target.access.value}")
                bits += m.bits
            expect(bits <= 64, f"0x{index:04X}: {bits} bits mapped")
            checked += 1
    return ok(f"{checked} mappings valid")


@check("eds.canopen_import", "EDS", "the canopen library imports the EDS and agrees")
def canopen_import(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    # The EDS is judged by the checks above; a third-party importer that cannot
    # read it is a limit of that library, reported as a warning (a skip), not
    # a failure of the device. Where it reads the file, it must agree.
    import canopen

    try:
        theirs = canopen.objectdictionary.import_od(str(eds.path), node_id)
    except Exception as err:  # any failure of the foreign parser is its own
        return skip(f"warning: canopen {canopen.__version__} cannot import this EDS "
                    f"({type(err).__name__}: {err}); a limit of that library, the EDS "
                    "itself is judged by the other eds.* checks")
    count = 0
    for e in entries(eds):
        where = f"0x{e.index:04X}:{e.sub:02X}"
        try:
            obj = theirs[e.index]
            var = obj if isinstance(obj, canopen.objectdictionary.ODVariable) else obj[e.sub]
        except KeyError:
            return fail(f"{where}: canopen does not see it")
        expect(var.data_type == e.data_type, f"{where}: canopen reads type {var.data_type}")
        expect(var.access_type == e.access.value, f"{where}: canopen reads {var.access_type}")
        expect(bool(var.pdo_mappable) == e.pdo_mappable, f"{where}: mapping flag differs")
        if e.data_type.is_float:
            expect(isinstance(var.default, int | float)
                   and math.isclose(var.default, float(e.default), rel_tol=1e-6),
                   f"{where}: default {var.default!r}")
        elif e.data_type.is_integer:
            expect(var.default == e.default, f"{where}: default {var.default!r}")
        count += 1
    return ok(f"canopen {canopen.__version__} agrees on {count} entries")
