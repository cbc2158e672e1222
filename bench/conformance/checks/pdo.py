"""PDOs: the CiA 301 remapping procedure, transmission types, inhibit time, event timer."""

from __future__ import annotations

import itertools
import statistics
import time
from functools import partial

import can

from bench.config import timing_slack
from bench.conformance.checks._common import (
    COB_INVALID,
    EdsFile,
    encode,
    entries,
    has_pdo,
    is_drive,
    remap,
    rpdo_object,
    setup_tpdo,
    size_of,
)
from bench.conformance.client import Tester
from bench.conformance.registry import check
from bench.conformance.result import Result, expect, ok, skip
from protocols import cob, emcy
from protocols.cia402 import (
    CONTROLWORD_DISABLE_VOLTAGE,
    CONTROLWORD_SHUTDOWN,
    State,
    state_from_statusword,
)
from protocols.nmt import NmtCommand
from protocols.od import AbortCode

_RESPONSE_S = 0.1


@check("pdo.default_mapping", "PDO", "PDO parameters read back as the EDS defaults")
def default_mapping(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    t = Tester(bus, node_id)
    t.reset_node()
    count = 0
    for e in entries(eds):
        if 0x1400 <= e.index < 0x1C00 and e.access.readable:
            data = t.upload(e.index, e.sub)
            expect(data == encode(e, e.default),
                   f"0x{e.index:04X}:{e.sub:02X} = {data.hex()}, EDS {encode(e, e.default).hex()}")
            count += 1
    return ok(f"{count} PDO parameters as in the EDS")


@check("pdo.remap_tpdo", "PDO", "TPDO1 remapped by the CiA 301 procedure carries the new map")
def remap_tpdo(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    if not (0x6041 in eds.od and 0x6061 in eds.od):
        return skip("no statusword 0x6041 / mode display 0x6061 to map")
    t = Tester(bus, node_id)
    t.pre_operational()
    try:
        cob_id = remap(t, 0x1800, 0x1A00, [(0x6041, 0, 16), (0x6061, 0, 8)], 1)
        t.nmt(NmtCommand.START)
        t.drain()
        t.sync()
        rx = t.wait_for(lambda r: r.cob_id == cob_id, _RESPONSE_S)
        expect(rx is not None, "no TPDO1 after SYNC")
        assert rx is not None
        expect(len(rx.data) == 3, f"TPDO1 has {len(rx.data)} bytes, mapped 3")
        word = int.from_bytes(rx.data[:2], "little")
        mode = int.from_bytes(rx.data[2:], "little", signed=True)
        expect(word == t.statusword(), f"statusword 0x{word:04X} in TPDO1 differs from 0x6041")
        expect(mode == t.read_int(0x6061), f"mode {mode} in TPDO1 differs from 0x6061")
    finally:
        t.reset_node()
    return ok(f"TPDO1 = 0x6041 + 0x6061: {rx.data.hex()}")


@check("pdo.remap_rpdo", "PDO", "RPDO1 remapped by the CiA 301 procedure is obeyed")
def remap_rpdo(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    t = Tester(bus, node_id)
    t.pre_operational()
    if not has_pdo(eds, False, 1):
        return skip("the EDS has no RPDO1")
    if not is_drive(t):
        return _remap_rpdo_generic(t, eds)
    try:
        cob_id = remap(t, 0x1400, 0x1600, [(0x6040, 0, 16)], 1)
        t.nmt(NmtCommand.START)
        t.drain()
        t.send(cob_id, CONTROLWORD_SHUTDOWN.to_bytes(2, "little"))
        t.sync()
        t.drain()
        state = t.state()
        expect(state == State.READY_TO_SWITCH_ON, f"2-byte RPDO1 shutdown: {state.name}")
        t0 = time.monotonic()
        t.send(cob_id, bytes(4))  # the old 4-byte layout is now the wrong length
        rx = t.wait_for(lambda r: r.cob_id == t.emcy_id, 0.5)
        expect(rx is not None, "no EMCY for a 4-byte RPDO mapped to 2 bytes")
        codes = [e.error_code for e in t.emergencies_since(t0)]
        expect(emcy.PDO_LENGTH in codes, f"EMCY {codes}, expected 0x8210")
        t.send(cob_id, CONTROLWORD_DISABLE_VOLTAGE.to_bytes(2, "little"))
        t.sync()
        t.drain()
        expect(t.state() == State.SWITCH_ON_DISABLED, "2-byte RPDO1 disable voltage ignored")
    finally:
        t.reset_node()
    return ok("RPDO1 = 0x6040 drives transitions 2 and 7; 4 bytes answered by EMCY 0x8210")


def _remap_rpdo_generic(t: Tester, eds: EdsFile) -> Result:
    """RPDO1 mapped to one writable object of the EDS: its value arrives at the SYNC."""
    e = rpdo_object(eds)
    if e is None:
        return skip("the EDS has no writable PDO-mappable object for RPDO1")
    size = size_of(e)
    old = t.upload(e.index, e.sub)
    value = int.from_bytes(old, "little") ^ 0x5A
    try:
        cob_id = remap(t, 0x1400, 0x1600, [(e.index, e.sub, 8 * size)], 1)
        t.nmt(NmtCommand.START)
        t.drain()
        t.send(cob_id, value.to_bytes(size, "little"))
        t.sync()
        t.drain()
        back = t.read_uint(e.index, e.sub)
        expect(back == value, f"0x{e.index:04X}:{e.sub:02X} = 0x{back:X} after RPDO1 "
               f"carried 0x{value:X}")
    finally:
        t.reset_node()
    return ok(f"RPDO1 = 0x{e.index:04X}:{e.sub:02X}: value 0x{value:X} stored at the SYNC")


@check("pdo.transmission_type_n", "PDO", "transmission type 3: TPDO at every third SYNC")
def every_third(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    t = Tester(bus, node_id)
    pattern = []
    try:
        tpdo = setup_tpdo(t, eds, 1, 3)
        t.nmt(NmtCommand.START)
        t.drain()
        for _ in range(12):
            t.sync()
            pattern.append(len(t.collect(0.03, {tpdo})))
    finally:
        t.reset_node()
    expect(sum(pattern) == 4, f"{sum(pattern)} TPDO1 in 12 SYNCs: {pattern}")
    hits = [k for k, n in enumerate(pattern) if n]
    expect(all(b - a == 3 for a, b in itertools.pairwise(hits)),
           f"TPDO1 after SYNCs {[h + 1 for h in hits]}")
    return ok(f"TPDO1 after SYNCs {[h + 1 for h in hits]}")


@check("pdo.transmission_type_0", "PDO", "transmission type 0: at SYNC, only when changed")
def acyclic_sync(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    if not any(m.index == 0x6041 for m in eds.od.pdo_mapping(0x1A01)):
        return skip("TPDO2 does not map the statusword by default")
    t = Tester(bus, node_id)
    t.pre_operational()
    tpdo = cob.tpdo_id(2, node_id)
    try:
        t.write_uint(0x1801, 2, 0, 1)
        t.nmt(NmtCommand.START)
        t.drain()
        for _ in range(2):  # the first SYNC may send the initial value
            t.sync()
            t.collect(0.03)
        t.sync()
        quiet = t.collect(0.05, {tpdo})
        expect(not quiet, f"TPDO2 sent {len(quiet)} times with no change")
        t.controlword(CONTROLWORD_SHUTDOWN)
        expect(not t.collect(0.05, {tpdo}), "TPDO2 sent on the change before the SYNC")
        t.sync()
        changed = t.collect(0.05, {tpdo})
        expect(len(changed) == 1, f"{len(changed)} TPDO2 at the SYNC after the change")
    finally:
        t.reset_node()
    return ok("TPDO2 silent while unchanged, once at the SYNC after the change")


@check("pdo.event_timer", "PDO", "transmission type 255 with event timer 50 ms")
def event_timer(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    if 5 not in eds.od[0x1800]:
        return skip("TPDO1 has no event timer (0x1800:5)")
    t = Tester(bus, node_id)
    try:
        tpdo = setup_tpdo(t, eds, 1, 255)
        t.write_uint(0x1800, 5, 50, 2)
        t.nmt(NmtCommand.START)
        frames = t.collect(0.6, {tpdo})
    finally:
        t.reset_node()
    expect(len(frames) >= 7, f"{len(frames)} TPDO1 in 0.6 s with a 50 ms event timer")
    gaps = [b.t - a.t for a, b in itertools.pairwise(frames[1:])]
    median = statistics.median(gaps) if gaps else 0.0
    expect(0.04 <= median <= 0.065, f"median gap {median * 1000:.1f} ms")
    return ok(f"{len(frames)} TPDO1 in 0.6 s without SYNC, median gap {median * 1000:.1f} ms")


@check("pdo.inhibit_time", "PDO", "transmission type 254 with inhibit time 100 ms")
def inhibit_time(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    if 3 not in eds.od[0x1801] or not any(m.index == 0x6041
                                           for m in eds.od.pdo_mapping(0x1A01)):
        return skip("TPDO2 has no inhibit time or does not map the statusword")
    t = Tester(bus, node_id)
    t.pre_operational()
    tpdo = cob.tpdo_id(2, node_id)
    try:
        cob_id = t.read_uint(0x1801, 1)
        t.write_uint(0x1801, 1, cob_id | COB_INVALID, 4)  # inhibit time only while invalid
        t.write_uint(0x1801, 2, 254, 1)
        t.write_uint(0x1801, 3, 1000, 2)  # 100 us units
        t.write_uint(0x1801, 1, cob_id, 4)
        t.nmt(NmtCommand.START)
        t.collect(0.15, {tpdo})  # the initial transmission and its inhibit time
        t.controlword(CONTROLWORD_SHUTDOWN)
        first = t.wait_for(lambda r: r.cob_id == tpdo, 0.1)
        expect(first is not None, "no TPDO2 on a change of the statusword")
        assert first is not None
        t.controlword(CONTROLWORD_DISABLE_VOLTAGE)
        second = t.wait_for(lambda r: r.cob_id == tpdo, 0.3)
        expect(second is not None, "the second change was never sent")
        assert second is not None
        gap = second.t - first.t
        # Receive timestamps jitter by scheduling; allow for it on slow machines.
        jitter_s = 0.01 * timing_slack()
        expect(gap >= 0.1 - jitter_s, f"second TPDO2 {gap * 1000:.1f} ms after the first "
               f"(inhibit time 100 ms, measurement jitter allowed {jitter_s * 1000:.0f} ms)")
        word = int.from_bytes(second.data[:2], "little")
        expect(state_from_statusword(word) == State.SWITCH_ON_DISABLED,
               "the delayed TPDO2 does not carry the latest value")
    finally:
        t.reset_node()
    return ok(f"change inside the inhibit time sent {gap * 1000:.0f} ms after the first")


@check("pdo.cob_id_rules", "PDO", "restricted or clashing PDO COB-IDs are refused")
def cob_id_rules(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    t = Tester(bus, node_id)
    free = 0x680 + node_id % 0x60  # outside the restricted and the predefined CAN-IDs
    try:
        # A valid PDO's identifier cannot change (CiA 301).
        cob_id = setup_tpdo(t, eds, 1, 1)
        code = t.try_abort(lambda: t.write_uint(0x1800, 1, free, 4))
        expect(code == AbortCode.INVALID_VALUE,
               f"changing a valid TPDO1 COB-ID: {'accepted' if code is None else hex(code)}")
        # Invalid, with a mapping: a restricted CAN-ID is the only reason left to refuse.
        t.write_uint(0x1800, 1, cob_id | COB_INVALID, 4)
        for restricted in (0x700 + node_id, 0x600 + node_id, 0x000, 0x07F):
            code = t.try_abort(partial(t.write_uint, 0x1800, 1, restricted, 4))
            expect(code == AbortCode.INVALID_VALUE,
                   f"TPDO1 on 0x{restricted:03X}: {'accepted' if code is None else hex(code)}")
        code = t.try_abort(partial(t.write_uint, 0x1800, 1, free, 4))
        expect(code is None, f"TPDO1 (mapped, invalid) refused the free CAN-ID 0x{free:03X}: "
               f"abort 0x{code or 0:08X}: the refusals above prove nothing")
    finally:
        t.reset_node()
    return ok("COB-ID of a valid PDO fixed; restricted CAN-IDs refused (0x06090030), "
              f"a free one (0x{free:03X}) taken")


@check("pdo.map_only_when_invalid", "PDO",
       "the mapping of a valid PDO cannot change, its entries only with the count at 0")
def map_only_when_invalid(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    t = Tester(bus, node_id)
    try:
        setup_tpdo(t, eds, 1, 1)
        code = t.try_abort(lambda: t.write_uint(0x1A00, 0, 0, 1))
        expect(code is not None, "mapping count of a valid TPDO1 written")
        # CiA 301 procedure, step 2: with the PDO invalid, the entries still
        # change only after the count was set to 0.
        count = t.read_uint(0x1A00, 0)
        if count:
            entry = t.read_uint(0x1A00, 1)
            cob_id = t.read_uint(0x1800, 1)
            t.write_uint(0x1800, 1, cob_id | COB_INVALID, 4)
            entry_code = t.try_abort(lambda: t.write_uint(0x1A00, 1, entry, 4))
            expect(entry_code is not None,
                   f"0x1A00:01 written with the PDO invalid but 0x1A00:00 = {count}")
    finally:
        t.reset_node()
    more = "" if not count else (
        f"; entry with count {count} refused with abort 0x{entry_code:08X}")
    return ok(f"count of a valid PDO refused with abort 0x{code:08X}{more}")

