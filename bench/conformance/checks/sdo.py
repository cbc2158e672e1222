"""SDO: transfers of every kind and each abort code of CiA 301 the drive must give."""

from __future__ import annotations

import time

import can

from bench.conformance.checks._common import (
    EdsFile,
    absent_index,
    encode,
    i,
    limited_entry,
    long_readable,
    missing_sub,
    setup_tpdo,
    size_of,
    tpdo_object,
    u,
    writable_variable,
)
from bench.conformance.client import Tester
from bench.conformance.registry import check
from bench.conformance.result import CheckFailed, Result, expect, fail, ok, skip
from protocols import sdo
from protocols.errors import FrameDecodeError
from protocols.nmt import NmtCommand
from protocols.od import ABORT_TEXT, AbortCode

_HEARTBEAT = 0x1017  # rw UNSIGNED16 in every CiA 301 device: the SDO guinea pig
_TIMEOUT_WAIT_S = 5.0


def _tester(bus: can.BusABC, node_id: int) -> Tester:
    t = Tester(bus, node_id)
    t.pre_operational()
    return t


def _expect_abort(code: int | None, wanted: int, what: str) -> Result:
    if code == wanted:
        return ok(f"{what}: abort 0x{wanted:08X} ({ABORT_TEXT[wanted]})")
    if code is None:
        return fail(f"{what}: no abort, expected 0x{wanted:08X}")
    return fail(f"{what}: abort 0x{code:08X} ({ABORT_TEXT.get(code, '?')}), "
                f"expected 0x{wanted:08X}")


@check("sdo.expedited", "SDO", "expedited download and upload")
def expedited(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    t = _tester(bus, node_id)
    old = t.upload(_HEARTBEAT)
    expect(len(old) == 2, f"0x1017 upload gave {len(old)} bytes")
    try:
        t.download(_HEARTBEAT, 0, u(777, 2))
        back = t.read_uint(_HEARTBEAT)
        expect(back == 777, f"wrote 777 to 0x1017, read back {back}")
    finally:
        t.download(_HEARTBEAT, 0, old)
    return ok("0x1017 written and read back by expedited transfers")


@check("sdo.segmented_upload", "SDO", "segmented upload")
def segmented_upload(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    e = long_readable(eds)
    if e is None:
        return skip("the EDS has no readable entry longer than 4 bytes")
    t = _tester(bus, node_id)
    data = t.upload(e.index, e.sub)
    expect(len(data) > 4, f"0x{e.index:04X} came in {len(data)} bytes")
    if e.access.value == "const":
        expect(data == encode(e, e.default), f"0x{e.index:04X} = {data!r}, EDS {e.default!r}")
    return ok(f"0x{e.index:04X}:{e.sub:02X} read in {len(data)} bytes: {data[:24]!r}")


@check("sdo.segmented_download", "SDO", "segmented download")
def segmented_download(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    t = _tester(bus, node_id)
    e = writable_variable(eds)
    if e is None:
        # Any object may go segmented, also a 2-byte one.
        old = t.upload(_HEARTBEAT)
        try:
            t.download(_HEARTBEAT, 0, u(555, 2), segmented=True)
            expect(t.read_uint(_HEARTBEAT) == 555, "segmented write of 0x1017 not stored")
        finally:
            t.download(_HEARTBEAT, 0, old)
        return ok("0x1017 written by a segmented transfer")
    old = t.upload(e.index, e.sub)
    text = b"conformance: segmented download of more than one segment"
    try:
        t.download(e.index, e.sub, text)
        back = t.upload(e.index, e.sub)
        expect(back == text, f"0x{e.index:04X} read back as {back!r}")
    finally:
        t.download(e.index, e.sub, old)
    return ok(f"{len(text)} bytes to 0x{e.index:04X}:{e.sub:02X} and back")


def _block_supported(t: Tester, index: int, sub: int) -> bool:
    raw = t.sdo_raw(sdo.encode_block_upload_request(index, sub, 16))
    try:
        response = sdo.decode_response(raw) if raw is not None else None
    except FrameDecodeError:
        response = None
    t.send(t.sdo_rx, sdo.encode_abort(index, sub, AbortCode.GENERAL_ERROR))
    t.drain()
    return isinstance(response, sdo.BlockUploadResponse)


@check("sdo.block_upload", "SDO", "block upload (CRC)")
def block_upload(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    e = long_readable(eds)
    if e is None:
        return skip("the EDS has no readable entry longer than 4 bytes")
    t = _tester(bus, node_id)
    if not _block_supported(t, e.index, e.sub):
        return skip("the node does not offer block transfer")
    by_block = t.block_upload(e.index, e.sub, blksize=4)
    by_segments = t.upload(e.index, e.sub)
    expect(by_block == by_segments, f"block {by_block!r} != segmented {by_segments!r}")
    return ok(f"0x{e.index:04X}:{e.sub:02X}: {len(by_block)} bytes in blocks of 4 segments")


@check("sdo.block_download", "SDO", "block download (CRC)")
def block_download(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    e = writable_variable(eds)
    if e is None:
        return skip("the EDS has no writable entry of variable size")
    t = _tester(bus, node_id)
    if not _block_supported(t, e.index, e.sub):
        return skip("the node does not offer block transfer")
    old = t.upload(e.index, e.sub)
    payload = b"block transfer " * 20 if e.data_type.name == "VISIBLE_STRING" else bytes(
        range(256)) * 2
    try:
        t.block_download(e.index, e.sub, payload)
        back = t.upload(e.index, e.sub)
        expect(back == payload, f"read back {len(back)} bytes, wrote {len(payload)}")
    finally:
        t.download(e.index, e.sub, old)
    return ok(f"{len(payload)} bytes to 0x{e.index:04X}:{e.sub:02X} by block download")


@check("sdo.abort.object_does_not_exist", "SDO", "abort 0x06020000: object does not exist")
def abort_object(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    t = _tester(bus, node_id)
    index = absent_index(eds, range(0x2000, 0x6000))
    code = t.abort_of(sdo.encode_upload_request(index, 0))
    return _expect_abort(code, AbortCode.OBJECT_DOES_NOT_EXIST, f"upload 0x{index:04X}")


@check("sdo.abort.sub_index_does_not_exist", "SDO", "abort 0x06090011: sub-index does not exist")
def abort_sub(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    found = missing_sub(eds)
    if found is None:
        return skip("no ARRAY / RECORD with room for a missing sub-index")
    t = _tester(bus, node_id)
    code = t.abort_of(sdo.encode_upload_request(*found))
    return _expect_abort(code, AbortCode.SUB_INDEX_DOES_NOT_EXIST,
                         f"upload 0x{found[0]:04X}:{found[1]:02X}")


@check("sdo.abort.write_read_only", "SDO", "abort 0x06010002: write to a read-only object")
def abort_read_only(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    t = _tester(bus, node_id)
    code = t.abort_of(sdo.encode_expedited_download(0x1000, 0, u(0, 4)))
    return _expect_abort(code, AbortCode.WRITE_OF_READ_ONLY, "download 0x1000")


@check("sdo.abort.read_write_only", "SDO", "abort 0x06010001: read of a write-only object")
def abort_write_only(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    target = next((e for e in eds.od.entries() if not e.access.readable), None)
    if target is None:
        return skip("the EDS has no write-only entry")
    t = _tester(bus, node_id)
    code = t.abort_of(sdo.encode_upload_request(target.index, target.sub))
    return _expect_abort(code, AbortCode.READ_OF_WRITE_ONLY,
                         f"upload 0x{target.index:04X}:{target.sub:02X}")


@check("sdo.abort.length_mismatch", "SDO",
       "abort 0x06070010 (or 0x06070013): fewer bytes than indicated")
def abort_length_mismatch(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    # Segmented download that indicates 2 bytes and then sends 1. CiA 301 has
    # two codes for it: 0x06070010 (length does not match) and the more precise
    # 0x06070013 (length too low); either passes.
    t = _tester(bus, node_id)
    first = t.sdo_raw(sdo.encode_download_request(_HEARTBEAT, 0, 2))
    expect(first is not None and isinstance(sdo.decode_response(first), sdo.DownloadResponse),
           f"initiate of a segmented download of 0x1017 answered {first!r}")
    code = t.abort_of(sdo.encode_download_segment(0, b"\x05", last=True))
    wanted = AbortCode.LENGTH_TOO_LOW if code == AbortCode.LENGTH_TOO_LOW \
        else AbortCode.LENGTH_MISMATCH
    return _expect_abort(code, wanted, "2 bytes indicated, 1 sent")


# Data of the wrong length for the object's type: CiA 301 has the precise codes
# 0x06070012 (too high) / 0x06070013 (too low) and the general 0x06070010 (length of
# service parameter does not match), which covers both; either passes, as for
# sdo.abort.length_mismatch.


def _length_codes(code: int | None, precise: AbortCode) -> AbortCode:
    return AbortCode.LENGTH_MISMATCH if code == AbortCode.LENGTH_MISMATCH else precise


@check("sdo.abort.length_too_high", "SDO",
       "abort 0x06070012 (or 0x06070010): data too long")
def abort_too_long(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    t = _tester(bus, node_id)
    code = t.abort_of(sdo.encode_expedited_download(_HEARTBEAT, 0, u(100, 4)))
    return _expect_abort(code, _length_codes(code, AbortCode.LENGTH_TOO_HIGH),
                         "4 bytes to UNSIGNED16 0x1017")


@check("sdo.abort.length_too_low", "SDO",
       "abort 0x06070013 (or 0x06070010): data too short")
def abort_too_short(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    t = _tester(bus, node_id)
    code = t.abort_of(sdo.encode_expedited_download(_HEARTBEAT, 0, b"\x64"))
    return _expect_abort(code, _length_codes(code, AbortCode.LENGTH_TOO_LOW),
                         "1 byte to UNSIGNED16 0x1017")


@check("sdo.abort.invalid_value", "SDO", "abort 0x06090030: invalid value")
def abort_invalid(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    # Transmission types 241-251 are reserved (CiA 301).
    t = _tester(bus, node_id)
    code = t.abort_of(sdo.encode_expedited_download(0x1800, 2, b"\xf5"))
    return _expect_abort(code, AbortCode.INVALID_VALUE, "TPDO1 transmission type 245")


@check("sdo.abort.value_too_high", "SDO", "abort 0x06090031: value too high")
def abort_high(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    e = limited_entry(eds, high=True)
    if e is None:
        return skip("the EDS has no writable integer with a HighLimit")
    assert isinstance(e.high, int)
    t = _tester(bus, node_id)
    data = (i if e.data_type.is_signed else u)(e.high + 1, size_of(e))
    code = t.abort_of(sdo.encode_expedited_download(e.index, e.sub, data))
    return _expect_abort(code, AbortCode.VALUE_TOO_HIGH,
                         f"0x{e.index:04X}:{e.sub:02X} = {e.high + 1} (HighLimit {e.high})")


@check("sdo.abort.value_too_low", "SDO", "abort 0x06090032: value too low")
def abort_low(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    e = limited_entry(eds, high=False)
    if e is None:
        return skip("the EDS has no writable integer with a LowLimit")
    assert isinstance(e.low, int)
    t = _tester(bus, node_id)
    data = (i if e.data_type.is_signed else u)(e.low - 1, size_of(e))
    code = t.abort_of(sdo.encode_expedited_download(e.index, e.sub, data))
    return _expect_abort(code, AbortCode.VALUE_TOO_LOW,
                         f"0x{e.index:04X}:{e.sub:02X} = {e.low - 1} (LowLimit {e.low})")


def _mappable(eds: EdsFile, tpdo: bool, bits: int) -> list[tuple[int, int]]:
    return [(e.index, e.sub) for e in eds.od.entries()
            if e.pdo_mappable and e.bit_length == bits
            and (e.access.readable if tpdo else e.access.writable)]


def _open_tpdo1_mapping(t: Tester) -> int:
    """Invalidate TPDO1 and clear its mapping count; returns the COB-ID it had."""
    cob_id = t.read_uint(0x1800, 1)
    t.write_uint(0x1800, 1, cob_id | 1 << 31, 4)
    t.write_uint(0x1A00, 0, 0, 1)
    return cob_id


@check("sdo.abort.not_mappable", "SDO", "abort 0x06040041: object cannot be mapped")
def abort_not_mappable(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    t = _tester(bus, node_id)
    try:
        _open_tpdo1_mapping(t)
        code = t.abort_of(sdo.encode_expedited_download(0x1A00, 1, u(0x10000020, 4)))
        return _expect_abort(code, AbortCode.OBJECT_NOT_MAPPABLE,
                             "map 0x1000 (device type) into TPDO1")
    finally:
        t.reset_node()


@check("sdo.abort.mapping_too_long", "SDO", "abort 0x06040042: mapping exceeds the PDO length")
def abort_mapping_too_long(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    objects = _mappable(eds, tpdo=True, bits=32)
    if len(objects) < 3:
        return skip("fewer than three mappable 32-bit objects")
    t = _tester(bus, node_id)
    try:
        _open_tpdo1_mapping(t)
        for sub, (index, isub) in enumerate(objects[:3], 1):
            t.write_uint(0x1A00, sub, index << 16 | isub << 8 | 32, 4)
        code = t.abort_of(sdo.encode_expedited_download(0x1A00, 0, b"\x03"))
        return _expect_abort(code, AbortCode.MAPPING_TOO_LONG, "three 32-bit objects in TPDO1")
    finally:
        t.reset_node()


@check("sdo.abort.invalid_command", "SDO", "abort 0x05040001: invalid command specifier")
def abort_command(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    t = _tester(bus, node_id)
    code = t.abort_of(bytes([0xE0, 0x00, 0x10, 0x00, 0, 0, 0, 0]))
    first = _expect_abort(code, AbortCode.COMMAND_SPECIFIER_INVALID, "command specifier 7")
    if not first.passed:
        return first
    # A segment request with no transfer in progress is no valid command either.
    code = t.abort_of(sdo.encode_upload_segment_request(0))
    second = _expect_abort(code, AbortCode.COMMAND_SPECIFIER_INVALID,
                           "upload segment without a transfer")
    return second if not second.passed else ok(first.reason + "; " + second.reason)


@check("sdo.abort.toggle_bit", "SDO", "abort 0x05030000: toggle bit not alternated")
def abort_toggle(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    e = long_readable(eds)
    if e is None:
        return skip("the EDS has no entry that needs a segmented upload")
    t = _tester(bus, node_id)
    first = t.sdo_raw(sdo.encode_upload_request(e.index, e.sub))
    expect(first is not None, "no answer to the initiate upload")
    code = t.abort_of(sdo.encode_upload_segment_request(1))  # the first must be 0
    return _expect_abort(code, AbortCode.TOGGLE_BIT_NOT_ALTERNATED,
                         f"first segment of 0x{e.index:04X} with toggle 1")


@check("sdo.abort.timeout", "SDO", "abort 0x05040000: SDO protocol timed out")
def abort_timeout(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    e = long_readable(eds)
    if e is None:
        return skip("the EDS has no entry that needs a segmented upload")
    t = _tester(bus, node_id)
    first = t.sdo_raw(sdo.encode_upload_request(e.index, e.sub))
    expect(first is not None, "no answer to the initiate upload")
    t0 = time.monotonic()
    rx = t.wait_for(lambda r: r.cob_id == t.sdo_tx, _TIMEOUT_WAIT_S)
    if rx is None:
        return fail(f"no abort within {_TIMEOUT_WAIT_S:g} s of silence")
    elapsed = time.monotonic() - t0
    try:
        response = sdo.decode_response(rx.data)
    except FrameDecodeError as err:
        raise CheckFailed(f"bad frame {rx.data.hex()}") from err
    code = response.code if isinstance(response, sdo.Abort) else None
    result = _expect_abort(code, AbortCode.SDO_PROTOCOL_TIMED_OUT,
                           f"segmented upload left silent, after {elapsed:.2f} s")
    return result


@check("sdo.abort.crc", "SDO", "abort 0x05040004: block download with a wrong CRC")
def abort_crc(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    e = writable_variable(eds)
    if e is None:
        return skip("the EDS has no writable entry of variable size")
    t = _tester(bus, node_id)
    if not _block_supported(t, e.index, e.sub):
        return skip("the node does not offer block transfer")
    old = t.upload(e.index, e.sub)
    payload = b"crc?"
    right = sdo.crc16_ccitt(payload)
    try:
        raw = t.sdo_raw(sdo.encode_block_download_request(e.index, e.sub, len(payload)))
        expect(raw is not None, "no answer to the initiate block download")
        assert raw is not None
        first = sdo.decode_response(raw)
        expect(isinstance(first, sdo.BlockDownloadResponse),
               f"initiate block download answered {first}")
        assert isinstance(first, sdo.BlockDownloadResponse)
        if not first.crc:
            t.send(t.sdo_rx, sdo.encode_abort(e.index, e.sub, AbortCode.GENERAL_ERROR))
            return skip("the node does not use CRC in block downloads")
        ack = t.sdo_raw(sdo.encode_block_segment(1, payload, last=True))
        expect(ack is not None and isinstance(sdo.decode_response(ack), sdo.BlockAck),
               f"the one-segment block answered {ack!r}")
        code = t.abort_of(sdo.encode_block_download_end(7 - len(payload), right ^ 0xFFFF))
        return _expect_abort(code, AbortCode.CRC_ERROR,
                             f"{len(payload)} bytes to 0x{e.index:04X}:{e.sub:02X} ended with "
                             f"CRC 0x{right ^ 0xFFFF:04X} (right: 0x{right:04X})")
    finally:
        t.download(e.index, e.sub, old)


@check("sdo.abort.device_state", "SDO",
       "PDO remapping in OPERATIONAL: done, or refused with 0x08000022")
def abort_state(bus: can.BusABC, node_id: int, eds: EdsFile) -> Result:
    # CiA 301 allows remapping an invalid PDO in OPERATIONAL where the device
    # supports it; a device that does not refuses with 0x08000022 (the device
    # state). Either passes; a refusal with another code, or a mapping that is
    # accepted but not in use once the PDO is valid again, fails.
    t = _tester(bus, node_id)
    try:
        cob_id = setup_tpdo(t, eds, 1, 1)
        e = tpdo_object(eds)
        t.nmt(NmtCommand.START)
        t.drain()
        t.write_uint(0x1800, 1, cob_id | 1 << 31, 4)
        code = t.abort_of(sdo.encode_expedited_download(0x1A00, 0, b"\x00"))
        if code is not None:
            return _expect_abort(code, AbortCode.CANNOT_STORE_DEVICE_STATE,
                                 "TPDO1 mapping written in OPERATIONAL (refused)")
        bits = 8 * size_of(e)
        for sub, count in ((1, None), (2, None), (0, 2)):
            data = u(e.index << 16 | e.sub << 8 | bits, 4) if count is None else u(count, 1)
            code = t.abort_of(sdo.encode_expedited_download(0x1A00, sub, data))
            expect(code is None, f"remapping in OPERATIONAL began, then 0x1A00:{sub:02X} "
                   f"answered abort 0x{code or 0:08X}")
        t.write_uint(0x1800, 1, cob_id, 4)
        t.sync()
        rx = t.wait_for(lambda r: r.cob_id == cob_id, 0.2)
        expect(rx is not None, "no TPDO1 after remapping it in OPERATIONAL")
        assert rx is not None
        expect(len(rx.data) == 2 * bits // 8,
               f"TPDO1 remapped in OPERATIONAL to {2 * bits // 8} bytes carries {len(rx.data)}")
        return ok(f"TPDO1 remapped in OPERATIONAL (allowed): {len(rx.data)} bytes after SYNC")
    finally:
        t.reset_node()
