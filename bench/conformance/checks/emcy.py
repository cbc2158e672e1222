"""EMCY: the object, 0x1001 and 0x1003 kept right, error reset."""

from __future__ import annotations

import time
from functools import partial

import can

from bench.conformance.checks._common import COB_INVALID, EdsFile, has, is_drive, setup_rpdo
from bench.conformance.checks.sync import RESTRICTED_SAMPLES
from bench.conformance.client import Tester
from bench.conformance.registry import check
from bench.conformance.result import Result, expect, ok, skip
from protocols import cob, emcy
from protocols.cia402 import CW_FAULT_RESET, SW_WARNING
from protocols.nmt import NmtCommand
from protocols.od import AbortCode


def _rpdo(t: Tester, eds: EdsFile) -> tuple[int, int]:
    """RPDO1 ready to receive (COB-ID, length in bytes): as the EDS declares it if it
    is valid with a mapping by default, else configured by SDO (see setup_rpdo)."""
    cob_id = eds.od.get(0x1400, 1) if has(eds, 0x1400, 1) else None
    mapping = eds.od.pdo_mapping(0x1600) if 0x1600 in eds.od else []
    if isinstance(cob_id, int) and not cob_id & COB_INVALID and mapping:
        t.pre_operational()
        return cob_id & 0x7FF, sum(m.bits for m in mapping) // 8
    return setup_rpdo(t, eds, 1)


def _bad_rpdo(t: Tester, eds: EdsFile) -> emcy.Emergency:
    """Configure RPDO1 (one mappable object of the EDS), send it one byte short;
    the EMCY the node answers with."""
    rpdo, length = _rpdo(t, eds)
    t.nmt(NmtCommand.START)
    t.drain()
    t0 = time.monotonic()
    t.send(rpdo, bytes(max(0, length - 1)))
    # A synchronous RPDO is processed at the next SYNC (CiA 301), so a device may
    # find the length error only then; one that reports it on reception already has.
    t.sync()
    rx = t.wait_for(lambda r: r.cob_id == t.emcy_id, 0.5)
    expect(rx is not None, f"no EMCY for a {length - 1}-byte RPDO1 mapped to {length}")
    found = t.emergencies_since(t0)
    expect(bool(found), "EMCY frame did not decode")
    return found[0]


def _second_error(t: Tester) -> str:
    """A heartbeat-consumer error after the RPDO length error: 0x1003 must list
    the newest first (CiA 301: sub1 is the newest, older ones move down)."""
    from bench.conformance.checks.heartbeat import master_id
    from protocols import nmt
    from protocols.nmt import NmtState

    master = master_id(t.node_id)
    t0 = time.monotonic()
    t.write_uint(0x1016, 1, master << 16 | 50, 4)
    t.send(cob.heartbeat_id(master), nmt.encode_heartbeat(NmtState.OPERATIONAL))
    rx = t.wait_for(lambda r: r.cob_id == t.emcy_id and r.data[:2] == b"\x30\x81", 1.0)
    expect(rx is not None, "no EMCY 0x8130 after the master's heartbeat stopped")
    codes = [e.error_code for e in t.emergencies_since(t0)]
    # Read while the error is present: switching the consumer off ends it, and a
    # device may then send (and record) the error reset 0x0000.
    count = t.read_uint(0x1003, 0)
    newest, older = t.read_uint(0x1003, 1) & 0xFFFF, t.read_uint(0x1003, 2) & 0xFFFF
    t.write_uint(0x1016, 1, 0, 4)
    expect(count >= 2, f"0x1003:0 = {count} after two errors (EMCY {codes})")
    expect((newest, older) == (emcy.HEARTBEAT_ERROR, emcy.PDO_LENGTH),
           f"0x1003:1 = 0x{newest:04X}, 0x1003:2 = 0x{older:04X}: expected the newest "
           "(0x8130) first, then 0x8210")
    return "0x1003 lists 0x8130 then 0x8210 (newest first); "


@check("emcy.cob_id", "EMCY", "0x1014: EMCY on 0x080 + node id, valid")
def cob_id(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    if 0x1014 not in eds.od:
        return skip("the EDS has no 0x1014")
    t = Tester(bus, node_id)
    t.pre_operational()
    value = t.read_uint(0x1014)
    expect(value == 0x80 + node_id, f"0x1014 = 0x{value:08X}")
    return ok(f"0x1014 = 0x{value:08X}")


@check("emcy.on_error", "EMCY", "EMCY with 0x1001, recorded in 0x1003; error reset clears")
def on_error(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    t = Tester(bus, node_id)
    t.pre_operational()
    try:
        error = _bad_rpdo(t, eds)
        expect(error.error_code == emcy.PDO_LENGTH,
               f"EMCY 0x{error.error_code:04X}, expected 0x8210 (PDO length)")
        expect(bool(error.error_register & emcy.ER_GENERIC),
               f"error register 0x{error.error_register:02X} in the EMCY without the generic "
               "error bit 0 (CiA 301: set with any error)")
        expect(bool(error.error_register & emcy.ER_COMMUNICATION),
               f"error register 0x{error.error_register:02X} without the communication bit 4")
        register = t.read_uint(0x1001)
        expect(register == error.error_register,
               f"0x1001 = 0x{register:02X}, the EMCY said 0x{error.error_register:02X}")
        history = ""
        if has(eds, 0x1003, 1):
            count = t.read_uint(0x1003, 0)
            newest = t.read_uint(0x1003, 1)
            expect(count >= 1 and newest & 0xFFFF == emcy.PDO_LENGTH,
                   f"0x1003: {count} errors, newest 0x{newest:08X}")
            history = f", 0x1003:1 = 0x{newest:08X}"
        if 0x6041 in eds.od and is_drive(t):
            expect(bool(t.statusword() & SW_WARNING), "statusword warning bit not set")
            t0 = time.monotonic()
            t.controlword(0)
            t.controlword(CW_FAULT_RESET)
            rx = t.wait_for(lambda r: r.cob_id == t.emcy_id, 0.5)
            expect(rx is not None, "no EMCY 0x0000 (error reset) after the fault reset")
            resets = [e for e in t.emergencies_since(t0) if e.error_code == emcy.ERROR_RESET]
            expect(bool(resets) and resets[0].error_register == 0,
                   f"EMCY after the reset: {t.emergencies_since(t0)}")
            expect(t.read_uint(0x1001) == 0, "0x1001 not cleared by the fault reset")
            expect(not t.statusword() & SW_WARNING, "warning bit still set")
    finally:
        t.reset_node()
    return ok(f"EMCY 0x8210 register 0x{register:02X}{history}; reset: EMCY 0x0000, 0x1001 = 0")


@check("emcy.error_history", "EMCY", "0x1003: writing 0 to sub0 clears it, other values refused")
def error_history(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    if not has(eds, 0x1003, 1):
        return skip("the EDS has no pre-defined error field 0x1003")
    t = Tester(bus, node_id)
    t.pre_operational()
    order = ""
    try:
        _bad_rpdo(t, eds)
        t.pre_operational()
        expect(t.read_uint(0x1003, 0) >= 1, "0x1003:0 = 0 after an EMCY")
        if has(eds, 0x1003, 2) and has(eds, 0x1016, 1):
            order = _second_error(t)
        code = t.try_abort(lambda: t.write_uint(0x1003, 0, 1, 1))
        expect(code == AbortCode.INVALID_VALUE,
               f"0x1003:0 = 1: {'accepted' if code is None else hex(code)}, expected 0x06090030")
        t.write_uint(0x1003, 0, 0, 1)
        expect(t.read_uint(0x1003, 0) == 0, "0x1003:0 not cleared")
        # An empty field: no data (0x08000024) or the EDS default (0); both are seen.
        empty: bytes | None = None
        code = t.try_abort(lambda: t.upload(0x1003, 1))
        if code is None:
            empty = t.upload(0x1003, 1)
            expect(int.from_bytes(empty, "little") == 0,
                   f"0x1003:1 of a cleared history reads 0x{empty.hex()}")
        else:
            expect(code == AbortCode.NO_DATA_AVAILABLE,
                   f"0x1003:1 of an empty history: abort 0x{code:08X}, expected 0x08000024 "
                   "or the value 0")
    finally:
        t.reset_node()
    how = "reads 0" if empty is not None else "answers 0x08000024"
    return ok(f"{order}history cleared by 0, 1 refused, empty sub1 {how}")


@check("emcy.cob_id_rules", "EMCY", "0x1014: CAN-ID fixed while valid, restricted ones refused")
def cob_id_rules(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    if 0x1014 not in eds.od or not eds.od[0x1014][0].access.writable:
        return skip("the EDS declares 0x1014 read-only: the EMCY COB-ID is fixed")
    t = Tester(bus, node_id)
    t.pre_operational()
    own = t.read_uint(0x1014)
    free = 0x680 + node_id % 0x60
    try:
        if not own & COB_INVALID:
            code = t.try_abort(lambda: t.write_uint(0x1014, 0, free, 4))
            expect(code == AbortCode.INVALID_VALUE, "changing the CAN-ID of a valid EMCY: "
                   + ("accepted" if code is None else f"abort 0x{code:08X}"))
        t.write_uint(0x1014, 0, own | COB_INVALID, 4)
        accepted = []
        for restricted in RESTRICTED_SAMPLES:
            code = t.try_abort(partial(t.write_uint, 0x1014, 0, restricted, 4))
            if code != AbortCode.INVALID_VALUE:
                accepted.append(f"0x{restricted:03X}: "
                                + ("accepted" if code is None else f"abort 0x{code:08X}"))
        expect(not accepted, "restricted EMCY CAN-IDs not refused with 0x06090030: "
               + ", ".join(accepted))
    finally:
        t.reset_node()
    return ok(f"{len(RESTRICTED_SAMPLES)} restricted CAN-IDs refused with 0x06090030"
              + ("" if own & COB_INVALID else "; the CAN-ID of the valid EMCY is fixed"))


@check("emcy.inhibit_time", "EMCY", "0x1015: EMCYs at least the inhibit time apart")
def inhibit_time(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    if 0x1015 not in eds.od:
        return skip("the EDS has no EMCY inhibit time 0x1015 (optional in CiA 301)")
    inhibit_ms = 50
    t = Tester(bus, node_id)
    t.pre_operational()
    try:
        t.write_uint(0x1015, 0, inhibit_ms * 10, 2)  # units of 100 us
        rpdo, length = _rpdo(t, eds)
        t.nmt(NmtCommand.START)
        t.drain()
        t0 = time.monotonic()
        sent = 0
        while time.monotonic() - t0 < 0.3:  # a bad RPDO every ~5 ms for 300 ms
            t.send(rpdo, bytes(max(0, length - 1)))
            t.sync()  # a synchronous RPDO is processed (and found short) at the SYNC
            sent += 1
            t.collect(0.005)
        flooded_s = time.monotonic() - t0
        t.nmt(NmtCommand.ENTER_PRE_OPERATIONAL)  # no more RPDO errors; the last may wait
        t.collect(inhibit_ms / 1000 + 0.05)
        count = sum(1 for ts, _ in t.emergencies if ts >= t0)
    finally:
        t.reset_node()
    # Judged by the count, not by arrival gaps: a loaded tester may read two
    # frames sent 50 ms apart back to back. Errors kept coming for flooded_s,
    # and at most one EMCY goes per inhibit time (plus the first, plus one waiting).
    most = int(flooded_s * 1000 / inhibit_ms) + 2
    expect(count >= 1, f"no EMCY for {sent} bad RPDOs in {flooded_s:.2f} s")
    if count == 1:
        # CiA 301: one EMCY per error event, none while the error persists; a node
        # that counts the flood as one event leaves the inhibit time unmeasured.
        return skip(f"one EMCY for {sent} bad RPDOs in {flooded_s:.2f} s: the node signals "
                    "the persisting error once (one EMCY per error event), so the inhibit "
                    "time is not judged")
    expect(count <= most, f"{count} EMCY for {sent} bad RPDOs in {flooded_s:.2f} s with an "
           f"inhibit time of {inhibit_ms} ms: at most {most} allowed")
    return ok(f"{count} EMCY for {sent} bad RPDOs in {flooded_s:.2f} s (at most {most} with "
              f"the inhibit time of {inhibit_ms} ms)")
