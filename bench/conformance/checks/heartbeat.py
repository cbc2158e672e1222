"""Heartbeat: the producer (0x1017) and the consumer (0x1016) watching a master."""

from __future__ import annotations

import itertools
import statistics
import time

import can

from bench.conformance.checks._common import EdsFile, has, is_drive
from bench.conformance.client import Tester
from bench.conformance.registry import check
from bench.conformance.result import Result, expect, ok, skip
from protocols import cob, emcy, nmt
from protocols.cia402 import CW_FAULT_RESET, SW_FAULT, State
from protocols.nmt import NmtState

_PERIOD_MS = 50
_CONSUMER_MS = 100


def master_id(node_id: int) -> int:
    """A node id for the suite's own heartbeat, other than the node's."""
    return 0x7F if node_id != 0x7F else 0x7E


@check("heartbeat.producer_period", "Heartbeat", "producer heartbeat every 0x1017 ms")
def producer_period(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    t = Tester(bus, node_id)
    t.pre_operational()
    try:
        t.write_uint(0x1017, 0, _PERIOD_MS, 2)
        frames = t.collect(0.65, {t.hb_id})
    finally:
        t.reset_node()
    # The period is judged by the median gap, measured at this end of the bus;
    # a gap of several periods (a lost heartbeat) fails, one late beat in a
    # busy test machine does not.
    expect(len(frames) >= 7, f"{len(frames)} heartbeats in 0.65 s at {_PERIOD_MS} ms")
    expect(all(f.data == bytes([NmtState.PRE_OPERATIONAL]) for f in frames),
           f"heartbeat payloads {sorted({f.data.hex() for f in frames})}, expected 7f")
    gaps = [b.t - a.t for a, b in itertools.pairwise(frames[1:])]
    median = statistics.median(gaps)
    expect(abs(median - _PERIOD_MS / 1000) <= 0.1 * _PERIOD_MS / 1000 + 0.002,
           f"median heartbeat period {median * 1000:.1f} ms, set {_PERIOD_MS} ms")
    expect(max(gaps) < 4 * _PERIOD_MS / 1000, f"a gap of {max(gaps) * 1000:.0f} ms")
    return ok(f"{len(frames)} heartbeats, median period {median * 1000:.1f} ms "
              f"(max {max(gaps) * 1000:.1f} ms)")


@check("heartbeat.producer_off", "Heartbeat", "0x1017 = 0 stops the heartbeat")
def producer_off(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    t = Tester(bus, node_id)
    t.pre_operational()
    try:
        t.write_uint(0x1017, 0, 0, 2)
        t.collect(0.06)  # one may have been on its way
        frames = t.collect(0.3, {t.hb_id})
        expect(not frames, f"{len(frames)} heartbeats with 0x1017 = 0")
        t.write_uint(0x1017, 0, _PERIOD_MS, 2)
        expect(t.nmt_state(3 * _PERIOD_MS / 1000) is not None,
               "no heartbeat after switching it on again")
    finally:
        t.reset_node()
    return ok("silent for 0.3 s with 0x1017 = 0, back when set")


@check("heartbeat.consumer", "Heartbeat",
       "consumer 0x1016: master heartbeat lost -> EMCY 0x8130 + fault reaction")
def consumer(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    if not has(eds, 0x1016, 1):
        return skip("the EDS has no consumer heartbeat time 0x1016:1")
    t = Tester(bus, node_id)
    t.pre_operational()
    master = master_id(node_id)
    beat = cob.heartbeat_id(master)
    try:
        t.write_uint(0x1016, 1, master << 16 | _CONSUMER_MS, 4)
        t0 = last = time.monotonic()
        while last - t0 < 0.4:
            t.send(beat, nmt.encode_heartbeat(NmtState.OPERATIONAL))
            last = time.monotonic()
            t.collect(0.03)
        early = [e.error_code for e in t.emergencies_since(t0)]
        expect(emcy.HEARTBEAT_ERROR not in early, "EMCY 0x8130 while the master was alive")
        rx = t.wait_for(lambda r: r.cob_id == t.emcy_id, 1.0)
        expect(rx is not None, "no EMCY after the master's heartbeat stopped")
        assert rx is not None
        delay = rx.t - last
        error = emcy.Emergency.decode(rx.data)
        expect(error.error_code == emcy.HEARTBEAT_ERROR,
               f"EMCY 0x{error.error_code:04X}, expected 0x8130")
        expect(0.9 * _CONSUMER_MS / 1000 <= delay <= _CONSUMER_MS / 1000 + 0.15,
               f"EMCY {delay * 1000:.0f} ms after the last heartbeat ({_CONSUMER_MS} ms set)")
        expect(bool(error.error_register & emcy.ER_COMMUNICATION),
               f"error register 0x{error.error_register:02X} without the communication bit")
        expect(bool(error.error_register & emcy.ER_GENERIC),
               f"error register 0x{error.error_register:02X} without the generic error bit 0 "
               "(CiA 301: set with any error)")
        register = t.read_uint(0x1001)
        expect(register == error.error_register, f"0x1001 = 0x{register:02X}, EMCY says "
               f"0x{error.error_register:02X}")
        if has(eds, 0x1003, 1):
            expect(t.read_uint(0x1003, 1) & 0xFFFF == emcy.HEARTBEAT_ERROR,
                   "0x1003:1 does not hold 0x8130")
        if 0x6041 in eds.od and is_drive(t):
            state = t.wait_state(State.FAULT, 1.0)
            expect(state == State.FAULT, f"CiA 402 state {state.name} after the loss, not FAULT")
            t.write_uint(0x1016, 1, 0, 4)
            t.controlword(0)
            t.controlword(CW_FAULT_RESET)
            expect(not t.statusword() & SW_FAULT, "fault reset did not clear the fault")
    finally:
        t.reset_node()
    return ok(f"EMCY 0x8130 {delay * 1000:.0f} ms after the last master heartbeat, "
              f"0x1001 = 0x{register:02X}, FAULT, reset")
