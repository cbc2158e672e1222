"""SYNC: the consumer, TPDO timing and sampling, when RPDO data takes effect."""

from __future__ import annotations

import time
from functools import partial

import can

from bench.conformance.checks._common import (
    COB_INVALID,
    EdsFile,
    cyclic_tpdos,
    rpdo_payload,
    setup_tpdo,
    synchronous_tpdo_with,
    tpdo_value,
)
from bench.conformance.client import Tester
from bench.conformance.registry import check
from bench.conformance.result import Result, expect, ok, skip
from protocols import cob
from protocols.cia402 import CONTROLWORD_DISABLE_VOLTAGE, CONTROLWORD_SHUTDOWN, State
from protocols.cia402 import state_from_statusword as decode_state
from protocols.nmt import NmtCommand
from protocols.od import AbortCode

_RESPONSE_S = 0.1
#: A CAN-ID outside the ones CiA 301 restricts and the predefined connection set uses.
_FREE_ID = 0x6A0
#: CAN-IDs CiA 301 restricts (NMT, LSS, SDO, heartbeat, reserved), one from each range.
RESTRICTED_SAMPLES = (0x000, 0x001, 0x07F, 0x101, 0x180, 0x581, 0x5FF, 0x601, 0x67F, 0x6E0,
                      0x6FF, 0x701, 0x77F, 0x780, 0x7FF)


@check("sync.cob_id", "SYNC", "0x1005: SYNC on 0x080, the node consumes it")
def cob_id(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    t = Tester(bus, node_id)
    t.pre_operational()
    value = t.read_uint(0x1005)
    expect(value & 0x7FF == 0x080, f"0x1005 = 0x{value:08X}")
    expect(not value & 1 << 30, f"0x1005 = 0x{value:08X}: the node would produce SYNC")
    return ok(f"0x1005 = 0x{value:08X}")


@check("sync.tpdo_on_every_sync", "SYNC", "each SYNC answered by each cyclic TPDO, in time")
def tpdo_on_every_sync(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    t = Tester(bus, node_id)
    tpdos = cyclic_tpdos(eds)
    worst = 0.0
    try:
        if tpdos:
            ids = {cob.tpdo_id(n, node_id) for n in tpdos}
        else:  # none by default: configure TPDO1 as one
            ids = {setup_tpdo(t, eds, 1, 1)}
            tpdos = [1]
        t.nmt(NmtCommand.START)
        t.drain()
        for k in range(20):
            t.sync()
            sent = time.monotonic()
            got: set[int] = set()
            while got != ids:
                rx = t.wait_for(lambda r: r.cob_id in ids, _RESPONSE_S)
                expect(rx is not None, f"SYNC {k + 1}: TPDOs {sorted(ids - got)} missing")
                assert rx is not None
                expect(rx.cob_id not in got, f"SYNC {k + 1}: 0x{rx.cob_id:03X} twice")
                got.add(rx.cob_id)
                worst = max(worst, rx.t - sent)
        extra = t.collect(0.05, ids)
        expect(not extra, f"TPDOs without SYNC: {[hex(r.cob_id) for r in extra]}")
    finally:
        t.reset_node()
    return ok(f"TPDO{'/'.join(map(str, tpdos))} once per SYNC, 20 SYNCs, "
              f"worst response {worst * 1000:.1f} ms")


@check("sync.tpdo_sampled_at_sync", "SYNC", "a TPDO on SYNC carries the values of that SYNC")
def tpdo_sampled(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    found = synchronous_tpdo_with(eds, 0x6041)
    if found is None:
        return skip("no synchronous cyclic TPDO maps the statusword 0x6041")
    n, every = found
    t = Tester(bus, node_id)
    tpdo = cob.tpdo_id(n, node_id)
    seen = []
    try:
        t.nmt(NmtCommand.START)
        t.drain()
        for cw, wanted in ((CONTROLWORD_SHUTDOWN, State.READY_TO_SWITCH_ON),
                           (CONTROLWORD_DISABLE_VOLTAGE, State.SWITCH_ON_DISABLED)):
            # Type n: the TPDO answers every n-th SYNC. Find the phase (SYNC until it
            # answers), send the n - 1 SYNCs it does not answer, then change the state
            # right before the SYNC it answers: only a TPDO sampled at that very SYNC
            # carries the new state (one sampled a SYNC earlier still has the old one).
            rx = None
            for _ in range(every):
                t.sync()
                rx = t.wait_for(lambda r: r.cob_id == tpdo, _RESPONSE_S)
                if rx is not None:
                    break
            expect(rx is not None, f"no TPDO{n} (type {every}) in {every} SYNCs")
            for _ in range(every - 1):
                t.sync()
                t.drain()
            t.controlword(cw)  # by SDO: in force before the next SYNC
            t.drain(0.0)
            t.sync()
            rx = t.wait_for(lambda r: r.cob_id == tpdo, _RESPONSE_S)
            expect(rx is not None, f"no TPDO{n} at its {every}-th SYNC (type {every})")
            assert rx is not None
            word = tpdo_value(eds, n, rx.data, 0x6041)
            assert word is not None
            expect(decode_state(word) == wanted,
                   f"TPDO{n} after the state changed carries {decode_state(word).name}")
            seen.append(wanted.name)
    finally:
        t.reset_node()
    return ok(f"TPDO{n} (type {every}) statusword followed the state: {', '.join(seen)}")


@check("sync.rpdo_at_next_sync", "SYNC", "a synchronous RPDO takes effect at the next SYNC")
def rpdo_at_next_sync(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    if not any(m.index == 0x6040 for m in eds.od.pdo_mapping(0x1600)):
        return skip("RPDO1 does not map the controlword by default")
    t = Tester(bus, node_id)
    rpdo = cob.rpdo_id(1, node_id)
    try:
        t.nmt(NmtCommand.START)
        t.drain()
        expect(t.state() == State.SWITCH_ON_DISABLED, "not SWITCH ON DISABLED at the start")
        t.send(rpdo, rpdo_payload(eds, 1, {0x6040: CONTROLWORD_SHUTDOWN}))
        before = t.state()
        expect(before == State.SWITCH_ON_DISABLED,
               f"the RPDO acted before the SYNC (state {before.name})")
        t.sync()
        t.drain()
        after = t.state()
        expect(after == State.READY_TO_SWITCH_ON, f"after the SYNC the state is {after.name}")
    finally:
        t.reset_node()
    return ok("controlword by RPDO1: no effect before the SYNC, transition 2 at it")


@check("sync.cob_id_change", "SYNC", "the node follows a new SYNC COB-ID in 0x1005")
def cob_id_change(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    t = Tester(bus, node_id)
    n = 1
    new_id = _FREE_ID
    try:
        tpdo = setup_tpdo(t, eds, n, 1)
        t.write_uint(0x1005, 0, new_id, 4)
        t.nmt(NmtCommand.START)
        t.drain()
        t.sync()
        expect(not t.collect(0.1, {tpdo}), "still answers SYNC on 0x080")
        t.sync(new_id)
        expect(t.wait_for(lambda r: r.cob_id == tpdo, _RESPONSE_S) is not None,
               f"no TPDO{n} after SYNC on 0x{new_id:03X}")
    finally:
        t.reset_node()
    return ok(f"SYNC moved to 0x{new_id:03X} and back by reset")


@check("sync.cob_id_restricted", "SYNC", "0x1005 refuses the CAN-IDs CiA 301 restricts")
def cob_id_restricted(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    if 0x1005 not in eds.od or not eds.od[0x1005][0].access.writable:
        return skip("the EDS declares 0x1005 read-only: the SYNC COB-ID is fixed")
    t = Tester(bus, node_id)
    t.pre_operational()
    accepted = []
    try:
        for restricted in RESTRICTED_SAMPLES:
            code = t.try_abort(partial(t.write_uint, 0x1005, 0, restricted, 4))
            if code != AbortCode.INVALID_VALUE:
                accepted.append(f"0x{restricted:03X}: "
                                + ("accepted" if code is None else f"abort 0x{code:08X}"))
        expect(not accepted, f"restricted SYNC CAN-IDs not refused with 0x06090030: "
               f"{', '.join(accepted)}")
        value = t.read_uint(0x1005)
        expect(value & 0x7FF == 0x080 and not value & COB_INVALID,
               f"0x1005 = 0x{value:08X} after the refused writes")
    finally:
        t.reset_node()
    return ok(f"{len(RESTRICTED_SAMPLES)} restricted CAN-IDs refused with 0x06090030, "
              "0x1005 unchanged")
