"""NMT: boot-up, the states and what each allows, the two resets."""

from __future__ import annotations

import can

from bench.conformance.checks._common import (
    EdsFile,
    application_setting,
    encode,
    setup_tpdo,
    u,
    writable_variable,
)
from bench.conformance.client import SDO_RESPONSE_S, Tester
from bench.conformance.registry import check
from bench.conformance.result import Result, expect, ok
from protocols import sdo
from protocols.nmt import NmtCommand, NmtState
from protocols.od import Entry

_FAST_HEARTBEAT_MS = 50


def _with_heartbeat(t: Tester) -> None:
    # The heartbeat shows the NMT state; a fast one keeps the check short.
    t.write_uint(0x1017, 0, _FAST_HEARTBEAT_MS, 2)


def _state_after(t: Tester, command: NmtCommand) -> NmtState | None:
    t.nmt(command)
    t.drain(0.0)
    # The first heartbeat may have left before the command took effect.
    t.nmt_state(0.5)
    return t.nmt_state(0.5)


@check("nmt.boot_up", "NMT", "boot-up message after reset, then PRE-OPERATIONAL")
def boot_up(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    t = Tester(bus, node_id)
    t.reset_node()
    # 0x1017 is back at its default: with it off, switch it on to see the state.
    if t.read_uint(0x1017) == 0:
        _with_heartbeat(t)
    state = t.nmt_state(2.0)
    expect(state == NmtState.PRE_OPERATIONAL, f"heartbeat after boot-up says {state!r}")
    return ok(f"boot-up 0x00 on 0x{t.hb_id:03X}, then heartbeats in PRE-OPERATIONAL")


@check("nmt.states", "NMT", "start, stop, pre-operational as the heartbeat reports them")
def states(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    t = Tester(bus, node_id)
    t.pre_operational()
    _with_heartbeat(t)
    seen = []
    try:
        for command, wanted in ((NmtCommand.START, NmtState.OPERATIONAL),
                                (NmtCommand.STOP, NmtState.STOPPED),
                                (NmtCommand.START, NmtState.OPERATIONAL),
                                (NmtCommand.ENTER_PRE_OPERATIONAL, NmtState.PRE_OPERATIONAL),
                                (NmtCommand.STOP, NmtState.STOPPED),
                                (NmtCommand.ENTER_PRE_OPERATIONAL, NmtState.PRE_OPERATIONAL)):
            state = _state_after(t, command)
            expect(state == wanted, f"after NMT {command.name} the heartbeat says {state!r}")
            seen.append(wanted.name)
    finally:
        t.reset_node()
    return ok(" -> ".join(seen))


@check("nmt.stopped_no_sdo", "NMT", "no SDO answer in STOPPED, answers again after")
def stopped_no_sdo(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    t = Tester(bus, node_id)
    t.pre_operational()
    try:
        t.nmt(NmtCommand.STOP)
        t.drain()
        answer = t.sdo_raw(sdo.encode_upload_request(0x1000, 0), timeout=0.3)
        expect(answer is None, f"the node answered an SDO in STOPPED: {answer!r}")
        t.pre_operational()
        answer = t.sdo_raw(sdo.encode_upload_request(0x1000, 0), timeout=SDO_RESPONSE_S)
        expect(answer is not None, "no SDO answer in PRE-OPERATIONAL after STOPPED")
    finally:
        t.reset_node()
    return ok("silent in STOPPED, served in PRE-OPERATIONAL")


@check("nmt.pdo_only_operational", "NMT", "PDOs only in OPERATIONAL")
def pdo_only_operational(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    t = Tester(bus, node_id)
    counts = {}
    try:
        tpdo_ids = {setup_tpdo(t, eds, 1, 1)}
        for command in (NmtCommand.ENTER_PRE_OPERATIONAL, NmtCommand.START, NmtCommand.STOP):
            t.nmt(command)
            t.drain()
            t.sync()
            t.sync()
            counts[command.name] = len(t.collect(0.15, tpdo_ids))
    finally:
        t.reset_node()
    expect(counts["ENTER_PRE_OPERATIONAL"] == 0, f"TPDOs in PRE-OPERATIONAL: {counts}")
    expect(counts["STOP"] == 0, f"TPDOs in STOPPED: {counts}")
    expect(counts["START"] > 0, f"no TPDO on SYNC in OPERATIONAL: {counts}")
    return ok(f"TPDOs after two SYNCs: {counts}")


@check("nmt.addressing", "NMT", "commands for other nodes are ignored, broadcasts obeyed")
def addressing(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    t = Tester(bus, node_id)
    t.pre_operational()
    _with_heartbeat(t)
    other = node_id % 127 + 1
    try:
        t.nmt(NmtCommand.START, other)
        t.drain(0.0)
        t.nmt_state(0.5)
        state = t.nmt_state(0.5)
        expect(state == NmtState.PRE_OPERATIONAL, f"START for node {other} moved it: {state!r}")
        t.nmt(NmtCommand.START, 0)
        t.drain(0.0)
        t.nmt_state(0.5)
        state = t.nmt_state(0.5)
        expect(state == NmtState.OPERATIONAL, f"broadcast START: {state!r}")
    finally:
        t.reset_node()
    return ok(f"ignored START for node {other}, obeyed START for all")


@check("nmt.reset_communication", "NMT", "reset communication: 0x1000-0x1FFF to defaults only")
def reset_communication(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    t = Tester(bus, node_id)
    t.pre_operational()
    setting = application_setting(eds)
    default_hb = eds.od.get(0x1017)
    assert isinstance(default_hb, int)
    try:
        t.write_uint(0x1017, 0, default_hb + 7, 2)
        if setting is not None:
            entry, value = setting
            t.download(entry.index, entry.sub, encode(entry, value))
        text = _write_variable(t, eds)
        t.reset_node(NmtCommand.RESET_COMMUNICATION)
        hb = t.read_uint(0x1017)
        expect(hb == default_hb, f"0x1017 = {hb} after reset communication, default {default_hb}")
        kept = ""
        if setting is not None:
            entry, value = setting
            back = t.upload(entry.index, entry.sub)
            expect(back == encode(entry, value),
                   f"reset communication changed application object 0x{entry.index:04X}")
            kept = f"; application object 0x{entry.index:04X} kept"
        if text is not None:
            entry, written = text
            back = t.upload(entry.index, entry.sub)
            expect(back == written,
                   f"reset communication changed application object 0x{entry.index:04X}")
            kept += f"; 0x{entry.index:04X} kept"
    finally:
        t.reset_node()
    return ok(f"0x1017 back to {default_hb}{kept}")


@check("nmt.reset_node", "NMT", "reset node: communication and application to defaults")
def reset_node(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    t = Tester(bus, node_id)
    t.pre_operational()
    setting = application_setting(eds)
    default_hb = eds.od.get(0x1017)
    assert isinstance(default_hb, int)
    t.download(0x1017, 0, u(default_hb + 7, 2))
    if setting is not None:
        entry, value = setting
        t.download(entry.index, entry.sub, encode(entry, value))
    text = _write_variable(t, eds)
    t.reset_node()
    hb = t.read_uint(0x1017)
    expect(hb == default_hb, f"0x1017 = {hb} after reset node, default {default_hb}")
    restored = ""
    if setting is not None:
        entry, _ = setting
        back = t.upload(entry.index, entry.sub)
        expect(back == encode(entry, entry.default),
               f"0x{entry.index:04X} = {back.hex()} after reset node, default {entry.default!r}")
        restored = f" and 0x{entry.index:04X} = {entry.default!r}"
    if text is not None:
        entry, _ = text
        back = t.upload(entry.index, entry.sub)
        expect(back == encode(entry, entry.default),
               f"0x{entry.index:04X} = {back!r} after reset node, default {entry.default!r}")
        restored += f" and 0x{entry.index:04X}"
    return ok(f"0x1017 = {default_hb}{restored} after reset node")


def _write_variable(t: Tester, eds: EdsFile) -> tuple[Entry, bytes] | None:
    """Write a read-write string / domain of the application area (one the SDO
    checks write too) to something other than its default, when the EDS has
    one: the resets must treat it like any other application object."""
    entry = writable_variable(eds)
    if entry is None:
        return None
    written = b"nmt reset probe"
    if written == encode(entry, entry.default):
        written = written.upper()
    t.download(entry.index, entry.sub, written)
    return entry, written
