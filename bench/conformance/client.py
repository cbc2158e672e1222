"""The suite's own CANopen master: just enough client to test a node, frame by frame.

:class:`Tester` speaks to one node over a python-can bus: NMT commands, SYNC,
SDO upload / download (expedited, segmented, block) with the codec of
:mod:`protocols.sdo`, raw frames for the checks that test the wire itself,
and it keeps every EMCY and heartbeat of the node it sees with its arrival
time. It is synchronous and single-threaded: frames are read while it waits
for something, so timing checks measure at the receiving end (bus and
scheduling latency included; the checks' tolerances allow for that).
"""

from __future__ import annotations

import contextlib
import time
from collections.abc import Callable
from dataclasses import dataclass

import can

from bench.conformance.result import CheckFailed
from protocols import cob, emcy, nmt, sdo
from protocols.cia402 import State, state_from_statusword
from protocols.errors import FrameDecodeError, SdoAbortedError
from protocols.nmt import NmtCommand, NmtState

#: How long the tester waits for an SDO response (s).
SDO_RESPONSE_S = 1.0
#: How long a node may take to boot after a reset (s).
BOOT_S = 5.0


@dataclass(frozen=True)
class Rx:
    """A received frame and its arrival time (``time.monotonic``)."""

    t: float
    cob_id: int
    data: bytes


class Tester:
    """A test master for node ``node_id`` on ``bus``.

    Parameters
    ----------
    bus : can.BusABC
    node_id : int
    fd : bool
        Send CAN FD frames (bit rate switch on).
    """

    def __init__(self, bus: can.BusABC, node_id: int, fd: bool = False) -> None:
        self.bus = bus
        self.node_id = cob.check_node_id(node_id)
        self.fd = fd
        self.emcy_id = cob.emcy_id(node_id)
        self.hb_id = cob.heartbeat_id(node_id)
        self.sdo_rx = cob.sdo_rx_id(node_id)
        self.sdo_tx = cob.sdo_tx_id(node_id)
        #: Every EMCY of the node seen so far: (arrival, message).
        self.emergencies: list[tuple[float, emcy.Emergency]] = []
        #: Every heartbeat / boot-up of the node seen so far: (arrival, state byte).
        self.heartbeats: list[tuple[float, int]] = []

    # -- frames ------------------------------------------------------------

    def send(self, cob_id: int, data: bytes = b"") -> None:
        """Send one frame."""
        self.bus.send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False,
                                  is_fd=self.fd, bitrate_switch=self.fd))

    def recv(self, timeout: float) -> Rx | None:
        """The next frame within ``timeout`` (s); EMCY and heartbeats are noted."""
        msg = self.bus.recv(timeout=max(0.0, timeout))
        if msg is None:
            return None
        now = time.monotonic()
        if msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id:
            return Rx(now, -1, b"")
        rx = Rx(now, msg.arbitration_id, bytes(msg.data))
        if rx.cob_id == self.emcy_id:
            with contextlib.suppress(FrameDecodeError):  # a bad EMCY is no EMCY
                self.emergencies.append((now, emcy.Emergency.decode(rx.data)))
        elif rx.cob_id == self.hb_id and len(rx.data) == 1:
            self.heartbeats.append((now, rx.data[0]))
        return rx

    def wait_for(self, predicate: Callable[[Rx], bool], timeout: float) -> Rx | None:
        """The first frame within ``timeout`` (s) that satisfies ``predicate``."""
        deadline = time.monotonic() + timeout
        while True:
            rx = self.recv(deadline - time.monotonic())
            if rx is None:
                return None
            if predicate(rx):
                return rx
            if time.monotonic() >= deadline:
                return None

    def collect(self, duration: float, cob_ids: set[int] | None = None) -> list[Rx]:
        """Every frame (of ``cob_ids``, if given) that arrives within ``duration`` (s)."""
        deadline = time.monotonic() + duration
        frames = []
        while (left := deadline - time.monotonic()) > 0:
            rx = self.recv(left)
            if rx is not None and (cob_ids is None or rx.cob_id in cob_ids):
                frames.append(rx)
        return frames

    def drain(self, quiet_s: float = 0.02, longest_s: float = 2.0) -> int:
        """Read until the bus has been quiet for ``quiet_s``, or ``longest_s`` has passed
        (a device that keeps sending, e.g. a fast heartbeat, must not hold the suite);
        returns the number of frames read."""
        end = time.monotonic() + longest_s
        n = 0
        while time.monotonic() < end and self.recv(quiet_s) is not None:
            n += 1
        return n

    # -- NMT / SYNC ----------------------------------------------------------

    def nmt(self, command: NmtCommand, node_id: int | None = None) -> None:
        """Send an NMT command (to this node unless ``node_id`` says otherwise)."""
        target = self.node_id if node_id is None else node_id
        self.send(cob.NMT_ID, nmt.encode_command(command, target))

    def reset_node(self, command: NmtCommand = NmtCommand.RESET_NODE) -> float:
        """Reset the node and wait for its boot-up message; returns its arrival time.

        Raises
        ------
        CheckFailed
            No boot-up within :data:`BOOT_S`.
        """
        self.drain(0.0)
        self.nmt(command)
        rx = self.wait_for(lambda r: r.cob_id == self.hb_id and r.data == b"\x00", BOOT_S)
        if rx is None:
            raise CheckFailed(f"no boot-up within {BOOT_S:g} s after NMT {command.name}")
        return rx.t

    def pre_operational(self) -> None:
        """Put the node into PRE-OPERATIONAL (where most checks start)."""
        self.nmt(NmtCommand.ENTER_PRE_OPERATIONAL)
        self.drain()

    def sync(self, sync_id: int = cob.SYNC_ID) -> None:
        """Send one SYNC."""
        self.send(sync_id)

    def nmt_state(self, timeout: float = 2.0) -> NmtState | None:
        """The state of the node's next heartbeat (needs the producer on)."""
        rx = self.wait_for(lambda r: r.cob_id == self.hb_id and len(r.data) == 1, timeout)
        if rx is None:
            return None
        try:
            return nmt.decode_heartbeat(rx.data)
        except FrameDecodeError:
            return None

    # -- SDO -----------------------------------------------------------------

    def sdo_raw(self, request: bytes, timeout: float = SDO_RESPONSE_S) -> bytes | None:
        """Send one SDO request frame; the node's next SDO response (None if none)."""
        self.send(self.sdo_rx, request)
        rx = self.wait_for(lambda r: r.cob_id == self.sdo_tx, timeout)
        return None if rx is None else rx.data

    def _response(self, request: bytes, what: str) -> sdo.SdoResponse:
        raw = self.sdo_raw(request)
        if raw is None:
            raise CheckFailed(f"no SDO response to {what} within {SDO_RESPONSE_S:g} s")
        try:
            response = sdo.decode_response(raw)
        except FrameDecodeError as err:
            raise CheckFailed(f"bad SDO response {raw.hex()} to {what}: {err}") from err
        if isinstance(response, sdo.Abort):
            raise response.error()
        return response

    def upload(self, index: int, sub: int = 0) -> bytes:
        """Read ``index:sub`` (expedited or segmented, as the node answers).

        Raises
        ------
        SdoAbortedError
            The node aborted.
        CheckFailed
            No or a malformed answer.
        """
        what = f"upload 0x{index:04X}:{sub:02X}"
        first = self._response(sdo.encode_upload_request(index, sub), what)
        if not isinstance(first, sdo.UploadResponse):
            raise CheckFailed(f"{what}: unexpected {first}")
        if first.expedited:
            return first.data
        data = bytearray()
        toggle = 0
        while True:
            segment = self._response(sdo.encode_upload_segment_request(toggle), what)
            if not isinstance(segment, sdo.UploadSegment) or segment.toggle != toggle:
                raise CheckFailed(f"{what}: unexpected segment {segment}")
            data += segment.data
            if segment.last:
                break
            toggle ^= 1
        if first.size is not None and len(data) != first.size:
            raise CheckFailed(f"{what}: {len(data)} bytes, {first.size} indicated")
        return bytes(data)

    def download(self, index: int, sub: int, data: bytes, segmented: bool = False) -> None:
        """Write ``data`` to ``index:sub`` (expedited up to 4 bytes unless ``segmented``).

        Raises
        ------
        SdoAbortedError
            The node aborted.
        CheckFailed
            No or a malformed answer.
        """
        what = f"download 0x{index:04X}:{sub:02X}"
        if len(data) <= 4 and data and not segmented:
            response = self._response(sdo.encode_expedited_download(index, sub, data), what)
            if not isinstance(response, sdo.DownloadResponse):
                raise CheckFailed(f"{what}: unexpected {response}")
            return
        response = self._response(sdo.encode_download_request(index, sub, len(data)), what)
        if not isinstance(response, sdo.DownloadResponse):
            raise CheckFailed(f"{what}: unexpected {response}")
        toggle = 0
        chunks = [data[i:i + 7] for i in range(0, len(data), 7)] or [b""]
        for i, chunk in enumerate(chunks):
            last = i == len(chunks) - 1
            reply = self._response(sdo.encode_download_segment(toggle, chunk, last), what)
            if not isinstance(reply, sdo.DownloadSegmentResponse) or reply.toggle != toggle:
                raise CheckFailed(f"{what}: unexpected {reply}")
            toggle ^= 1

    def block_upload(self, index: int, sub: int = 0, blksize: int = 32) -> bytes:
        """Read ``index:sub`` by SDO block upload (CRC on)."""
        what = f"block upload 0x{index:04X}:{sub:02X}"
        first = self._response(sdo.encode_block_upload_request(index, sub, blksize), what)
        if not isinstance(first, sdo.BlockUploadResponse):
            raise CheckFailed(f"{what}: unexpected {first}")
        self.send(self.sdo_rx, sdo.encode_block_upload_start())
        data = bytearray()
        while True:
            seqno = 0
            last = False
            while not last and seqno < blksize:
                rx = self.wait_for(lambda r: r.cob_id == self.sdo_tx, SDO_RESPONSE_S)
                if rx is None:
                    raise CheckFailed(f"{what}: segment {seqno + 1} missing")
                segment = sdo.decode_block_segment(rx.data)
                if segment.seqno != seqno + 1:
                    raise CheckFailed(f"{what}: segment {segment.seqno} out of sequence")
                seqno, last = segment.seqno, segment.last
                data += segment.data
            if last:
                end = self._response(sdo.encode_block_ack(seqno, blksize), what)
                if not isinstance(end, sdo.BlockEnd):
                    raise CheckFailed(f"{what}: unexpected {end}")
                payload = bytes(data[: len(data) - end.unused])
                self.send(self.sdo_rx, sdo.encode_block_upload_end())
                if first.crc and end.crc != sdo.crc16_ccitt(payload):
                    raise CheckFailed(f"{what}: CRC 0x{end.crc:04X} wrong")
                return payload
            self.send(self.sdo_rx, sdo.encode_block_ack(seqno, blksize))

    def block_download(self, index: int, sub: int, data: bytes) -> None:
        """Write ``data`` to ``index:sub`` by SDO block download (CRC on)."""
        what = f"block download 0x{index:04X}:{sub:02X}"
        first = self._response(sdo.encode_block_download_request(index, sub, len(data)), what)
        if not isinstance(first, sdo.BlockDownloadResponse):
            raise CheckFailed(f"{what}: unexpected {first}")
        chunks = [data[i:i + 7] for i in range(0, len(data), 7)] or [b""]
        done = 0
        blksize = first.blksize
        while done < len(chunks):
            block = chunks[done:done + blksize]
            for seqno, chunk in enumerate(block, 1):
                last = done + seqno == len(chunks)
                frame = sdo.encode_block_segment(seqno, chunk, last)
                if seqno < len(block):
                    self.send(self.sdo_rx, frame)
                    continue
                ack = self._response(frame, what)
                if not isinstance(ack, sdo.BlockAck):
                    raise CheckFailed(f"{what}: unexpected {ack}")
                done += ack.ackseq
                blksize = ack.blksize or blksize
        unused = (7 - len(data) % 7) % 7 if data else 7
        end = self._response(sdo.encode_block_download_end(unused, sdo.crc16_ccitt(data)), what)
        if not isinstance(end, sdo.BlockEndConfirm):
            raise CheckFailed(f"{what}: unexpected {end}")

    def abort_of(self, request: bytes) -> int | None:
        """The abort code the node answers ``request`` with (None: no abort)."""
        raw = self.sdo_raw(request)
        if raw is None:
            raise CheckFailed(f"no SDO response to {request.hex()}")
        try:
            response = sdo.decode_response(raw)
        except FrameDecodeError:
            return None
        return response.code if isinstance(response, sdo.Abort) else None

    # -- typed helpers ------------------------------------------------------

    def read_uint(self, index: int, sub: int = 0) -> int:
        """Upload and decode little-endian unsigned."""
        return int.from_bytes(self.upload(index, sub), "little")

    def read_int(self, index: int, sub: int = 0) -> int:
        """Upload and decode little-endian signed."""
        return int.from_bytes(self.upload(index, sub), "little", signed=True)

    def write_uint(self, index: int, sub: int, value: int, size: int) -> None:
        """Download ``value`` as a ``size``-byte little-endian unsigned."""
        self.download(index, sub, value.to_bytes(size, "little"))

    def write_int(self, index: int, sub: int, value: int, size: int) -> None:
        """Download ``value`` as a ``size``-byte little-endian signed."""
        self.download(index, sub, value.to_bytes(size, "little", signed=True))

    def try_abort(self, fn: Callable[[], object]) -> int | None:
        """Run an SDO access; the abort code it ended with (None if it succeeded)."""
        try:
            fn()
        except SdoAbortedError as err:
            return err.code
        return None

    # -- CiA 402 -------------------------------------------------------------

    def statusword(self) -> int:
        """0x6041 by SDO."""
        return self.read_uint(0x6041)

    def state(self) -> State:
        """The CiA 402 state by SDO."""
        return state_from_statusword(self.statusword())

    def controlword(self, value: int) -> None:
        """0x6040 by SDO."""
        self.write_uint(0x6040, 0, value, 2)

    def wait_state(self, target: State, timeout: float = 2.0, sync: bool = False) -> State:
        """Poll the state by SDO until it is ``target`` (with a SYNC per poll if
        ``sync``, so that a drive whose cycle is the SYNC gets on); returns
        the last state seen."""
        deadline = time.monotonic() + timeout
        while True:
            if sync:
                self.sync()
            state = self.state()
            if state == target or time.monotonic() >= deadline:
                return state
            time.sleep(0.005)

    def emergencies_since(self, t0: float) -> list[emcy.Emergency]:
        """The EMCY messages that arrived after ``t0``."""
        return [e for t, e in self.emergencies if t >= t0]
