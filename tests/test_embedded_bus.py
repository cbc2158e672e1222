"""The embedded bus: delivery between real processes, the bus model, faults.

Peers run as real OS processes: this file doubles as their program
(``python tests/test_embedded_bus.py ROLE ...``, see ``_role_main``), so the
roles are plain code next to the tests that use them. Every test gets its own
runtime directory; brokers are owned by a fixture or, when started on demand,
waited for until they exit by themselves.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import signal
import struct
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import can
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from bench.embedded_bus import (
    BrokerConfig,
    BrokerProcess,
    BrokerRunningError,
    BusOffError,
    EmbeddedBusError,
    EmbeddedBusTimeoutError,
    FaultConfig,
    FaultRule,
    bus_off,
    bus_on,
    bus_stats,
    error_frame_bits,
    frame_bits,
    inject_error_frame,
    ping,
    reset_stats,
    set_faults,
)
from bench.embedded_bus.broker import arbitrate
from bench.embedded_bus.framing import RECORD
from bench.embedded_bus.wire import crc15
from protocols.errors import BusError, BusTimeoutError, HilBenchError
from tests.procs import LinePeer

CH = "t"
HERE = Path(__file__).resolve()
ROOT = HERE.parents[1]


# -- peer processes ---------------------------------------------------------


def _open(rt: str, **kw: Any) -> can.BusABC:
    return can.Bus(interface="hilbench", channel=CH, runtime_dir=rt, **kw)


def _role_sender(rt: str, n: str, ident: str, pace: str = "0") -> None:
    """Send n frames 0..n-1 (seq in the first 4 bytes), then print 'sent'."""
    count, cob, every = int(n), int(ident, 0), int(pace)
    with _open(rt) as bus:
        print("ready", flush=True)
        sys.stdin.readline()
        for k in range(count):
            bus.send(_msg(cob, struct.pack("<I", k)))
            if every and k % every == every - 1:
                time.sleep(0.005)
        print("sent", flush=True)
        sys.stdin.readline()


def _role_receiver(rt: str) -> None:
    """Receive until 0x7FF; print count, per-id order check and a digest."""
    seen: dict[int, int] = {}
    digest = hashlib.sha256()
    count = 0
    ok = True
    with _open(rt) as bus:
        print("ready", flush=True)
        while True:
            msg = bus.recv(20.0)
            if msg is None:
                print("timeout", count, flush=True)
                return
            if msg.arbitration_id == 0x7FF:
                break
            (k,) = struct.unpack_from("<I", msg.data)
            ok &= k == seen.get(msg.arbitration_id, -1) + 1
            seen[msg.arbitration_id] = k
            digest.update(struct.pack("<HI", msg.arbitration_id, k))
            count += 1
    print("done", count, "ordered" if ok else "DISORDER", digest.hexdigest(), flush=True)


def _role_hold(rt: str, idle: str) -> None:
    """Open a bus (starting a broker if needed), print its pid, wait for stdin."""
    with _open(rt, broker_idle_s=float(idle)) as bus:
        print("pid", bus.broker_pid, flush=True)  # type: ignore[attr-defined]
        sys.stdin.readline()


ROLES: dict[str, Callable[..., None]] = {
    "sender": _role_sender,
    "receiver": _role_receiver,
    "hold": _role_hold,
}


def _role_main(argv: list[str]) -> None:
    ROLES[argv[0]](*argv[1:])


class Peer(LinePeer):
    """A role running in a child process, driven by lines on stdin / stdout."""

    def __init__(self, *args: str) -> None:
        # Run as a script, this file finds the repository's packages on PYTHONPATH.
        super().__init__([sys.executable, os.fspath(HERE), *args], cwd=ROOT,
                         env={**os.environ, "PYTHONPATH": os.pathsep.join(
                             filter(None, (os.fspath(ROOT), os.environ.get("PYTHONPATH"))))})


# -- fixtures ---------------------------------------------------------------


@pytest.fixture
def rt() -> Iterator[str]:
    """A private runtime directory, short enough for AF_UNIX paths."""
    d = tempfile.mkdtemp(prefix="hbt-")
    yield d
    shutil.rmtree(d, ignore_errors=True)


@pytest.fixture
def peers() -> Iterator[Callable[..., Peer]]:
    made: list[Peer] = []

    def make(*args: str) -> Peer:
        peer = Peer(*args)
        made.append(peer)
        return peer

    yield make
    for peer in made:
        peer.close()


@pytest.fixture
def broker(rt: str) -> Iterator[BrokerProcess]:
    with BrokerProcess(BrokerConfig(channel=CH, runtime_dir=rt)) as b:
        yield b


@pytest.fixture
def buses(rt: str, broker: BrokerProcess) -> Iterator[Callable[..., can.BusABC]]:
    """Open buses on the fixture's broker; all are shut down afterwards."""
    made: list[can.BusABC] = []

    def make(**kw: object) -> can.BusABC:
        bus = _open(rt, autostart=False, **kw)
        made.append(bus)
        return bus

    yield make
    for bus in made:
        bus.shutdown()


def _msg(ident: int, data: bytes = b"", **kw: Any) -> can.Message:
    return can.Message(arbitration_id=ident, is_extended_id=False, data=data, **kw)


def _recv_all(bus: can.BusABC, expect: int = 0, quiet_s: float = 0.1) -> list[can.Message]:
    """Frames until the bus stays quiet for ``quiet_s``; the first ``expect``
    ones may take up to 5 s (a loaded machine), extra ones are caught too."""
    out: list[can.Message] = []
    while (msg := bus.recv(5.0 if len(out) < expect else quiet_s)) is not None:
        out.append(msg)
    return out


def _recv_n(bus: can.BusABC, n: int) -> list[can.Message]:
    """Exactly the next ``n`` frames."""
    out: list[can.Message] = []
    for _ in range(n):
        msg = bus.recv(5.0)
        assert msg is not None, f"got {len(out)} of {n} frames"
        out.append(msg)
    return out


def _state_within(pid: int, states: str, within_s: float) -> bool:
    """True once ``pid`` is in one of ``states`` (``/proc`` state letters) or gone."""
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        try:
            with open(f"/proc/{pid}/stat") as f:
                if f.read().rsplit(")", 1)[1].split()[0] in states:
                    return True
        except FileNotFoundError:
            return True
        time.sleep(0.01)
    return False


def _gone(pid: int, within_s: float) -> bool:
    """True once ``pid`` has exited (a zombie counts as exited)."""
    return _state_within(pid, "ZX", within_s)


# -- wire model: hand-computed frames --------------------------------------


def test_all_dominant_base_frame_is_53_bits() -> None:
    # ID 0x000, DLC 0. Stuffed region SOF ID[11] RTR IDE r0 DLC[4] = 19 zero
    # bits, CRC-15 of zeros = 0 (register starts at 0): 34 zeros. A stuff bit
    # (1) follows every 5th zero, and each stuff bit starts a run of its own:
    # floor(34 / 5) = 6 stuff bits. 34 + 6 + CRCdel ACK ACKdel EOF[7] (10)
    # + intermission (3) = 53.
    assert crc15(0, 19) == 0
    fb = frame_bits(0x000)
    assert (fb.nominal_bits, fb.data_bits, fb.stuff_bits) == (53, 0, 6)
    assert frame_bits(0x000, interframe=False).bits == 50


def test_sync_frame_is_51_bits() -> None:
    # SYNC: ID 0x080 = 000 1000 0000, DLC 0. SOF ID RTR IDE r0 DLC =
    #   0 0001000 0000 000 0000                      (19 bits, one 1 at bit 5)
    # The message polynomial is x^14, so CRC = x^(14+15) mod g(x), g = 0x4599
    # (the long division below): 0x1C05 = 001 1100 0000 0101. Stream:
    #   0000 1 | 00000000000000 00 | 111 0000000 101
    # The 16 zeros from ID bit 3 into the CRC take 3 stuff bits (after the
    # 5th, 10th, 15th), the CRC's 7 zeros one more: 4. Total 34 + 4 + 10 + 3.
    poly = 1 << 15 | 0x4599
    rem = 1 << 29
    for shift in range(29 - 15, -1, -1):
        if rem >> (shift + 15) & 1:
            rem ^= poly << shift
    assert rem == 0x1C05 == crc15(0b0000100000000000000, 19)
    fb = frame_bits(0x080)
    assert (fb.bits, fb.stuff_bits) == (51, 4)


def test_worst_case_matches_the_classic_bounds() -> None:
    # Davis et al. (2007): a base frame with n bytes has at most
    # 47 + 8n + floor((34 + 8n - 1) / 4) bits, an extended one
    # 67 + 8n + floor((54 + 8n - 1) / 4): 135 and 160 bits for 8 bytes.
    assert frame_bits(0x7FF, bytes(8), stuffing="worst").bits == 135
    assert frame_bits(0x1FFFFFFF, bytes(8), extended=True, stuffing="worst").bits == 160
    for n in range(9):
        assert frame_bits(1, bytes(n), stuffing="worst").bits == 47 + 8 * n + (33 + 8 * n) // 4


def test_remote_frame_has_dlc_but_no_data() -> None:
    # RTR with DLC 8: control field carries 1000, no data field.
    fb = frame_bits(0x000, remote=True, dlc=8)
    ref = _classic_reference(0x000, b"", extended=False, rtr=1, dlc=8)
    assert fb.bits == ref
    assert frame_bits(0x000, remote=True, dlc=8).bits < frame_bits(0x000, bytes(8)).bits


def test_fd_frame_without_brs() -> None:
    # CAN FD base frame, ID 0, 0 bytes. Dynamic region SOF ID[11] RRS IDE
    # (14 zeros) FDF=1 res BRS ESI DLC[4] (7 zeros) = 22 bits: stuff bits
    # after zeros 5 and 10, then 4 zeros + FDF; then 7 zeros: one after the
    # 5th -> 3 dynamic. CRC field: SC[4] + CRC-17 with 6 fixed stuff bits = 27.
    # Total 22 + 3 + 27 + 10 + 3 = 65.
    fb = frame_bits(0x000, b"", fd=True)
    assert (fb.nominal_bits, fb.data_bits, fb.stuff_bits) == (65, 0, 9)
    # More than 16 bytes: CRC-21 and 7 fixed stuff bits, 4 + 1 bits more.
    long, short = frame_bits(0, b"\x55" * 20, fd=True), frame_bits(0, b"\x55" * 16, fd=True)
    assert long.bits - short.bits == 32 + 4 + 1


def test_fd_frame_with_brs_splits_phases() -> None:
    # With BRS the data phase runs from ESI to the CRC delimiter: ESI DLC[4]
    # data[8n] + its stuff bits + SC[4] CRC[17] fixed stuff[6] + CRCdel.
    fb = frame_bits(0x123, bytes(range(8)), fd=True, brs=True)
    ref_nominal, ref_data = _fd_reference(0x123, bytes(range(8)), brs=True)
    assert (fb.nominal_bits, fb.data_bits) == (ref_nominal, ref_data)
    assert fb.duration_s(1_000_000, 4_000_000) == pytest.approx(ref_nominal / 1e6 + ref_data / 4e6)


def test_frame_bits_rejects_impossible_frames() -> None:
    with pytest.raises(ValueError, match="valid lengths"):
        frame_bits(1, bytes(10), fd=True)
    with pytest.raises(ValueError, match="at most 8"):
        frame_bits(1, bytes(9))
    with pytest.raises(ValueError, match="remote"):
        frame_bits(1, fd=True, remote=True)
    with pytest.raises(ValueError, match="out of range"):
        frame_bits(0x800)
    assert error_frame_bits().bits == 17


# Independent bit-by-bit references for the property tests.


def _bits(value: int, n: int) -> list[int]:
    return [(value >> (n - 1 - i)) & 1 for i in range(n)]


def _stuff_reference(bits: list[int], stuff_after_last: bool) -> int:
    count, run, last = 0, 0, -1
    for i, b in enumerate(bits):
        run = run + 1 if b == last else 1
        last = b
        if run == 5 and (stuff_after_last or i < len(bits) - 1):
            count, last, run = count + 1, 1 - b, 1
    return count


def _crc_reference(bits: list[int]) -> int:
    reg = 0
    for b in bits:
        nxt = b ^ (reg >> 14) & 1
        reg = (reg << 1) & 0x7FFF
        if nxt:
            reg ^= 0x4599
    return reg


def _classic_reference(ident: int, data: bytes, extended: bool, rtr: int, dlc: int) -> int:
    b = [0]
    if extended:
        b += [*_bits(ident >> 18, 11), 1, 1, *_bits(ident & 0x3FFFF, 18), rtr, 0, 0]
    else:
        b += [*_bits(ident, 11), rtr, 0, 0]
    b += _bits(dlc, 4)
    for byte in data:
        b += _bits(byte, 8)
    b += _bits(_crc_reference(b), 15)
    return len(b) + _stuff_reference(b, stuff_after_last=True) + 10 + 3


def _fd_reference(
    ident: int, data: bytes, brs: bool, extended: bool = False, esi: bool = False
) -> tuple[int, int]:
    """(nominal, data-phase) bits, stuffing each bit and tracking its phase."""
    lengths = (0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64)
    arb = [0]
    if extended:
        arb += [*_bits(ident >> 18, 11), 1, 1, *_bits(ident & 0x3FFFF, 18), 0]
    else:
        arb += [*_bits(ident, 11), 0, 0]
    arb += [1, 0, int(brs)]
    rest = [int(esi), *_bits(lengths.index(len(data)), 4)]
    for byte in data:
        rest += _bits(byte, 8)
    nominal = data_phase = 0
    run, last = 0, -1
    stream = [(b, False) for b in arb] + [(b, brs) for b in rest]
    for i, (b, fast) in enumerate(stream):
        run = run + 1 if b == last else 1
        last = b
        nominal, data_phase = (nominal, data_phase + 1) if fast else (nominal + 1, data_phase)
        if run == 5 and i < len(stream) - 1:
            # The stuff bit is sent after this bit: after BRS it is fast.
            after_switch = brs and i >= len(arb) - 1
            nominal, data_phase = (
                (nominal, data_phase + 1) if after_switch else (nominal + 1, data_phase)
            )
            last, run = 1 - b, 1
    crc_field = 4 + (17 if len(data) <= 16 else 21) + (6 if len(data) <= 16 else 7)
    if brs:
        return nominal + 12, data_phase + crc_field + 1
    return nominal + crc_field + 13, 0


@settings(max_examples=400, deadline=None)
@given(
    extended=st.booleans(),
    remote=st.booleans(),
    ident=st.integers(0, (1 << 29) - 1),
    data=st.binary(max_size=8) | st.sampled_from([bytes(8), b"\xff" * 8, b"\x0f\xf0" * 4]),
)
def test_classic_bits_match_bitwise_reference(
    extended: bool, remote: bool, ident: int, data: bytes
) -> None:
    ident &= (1 << 29) - 1 if extended else 0x7FF
    dlc = len(data)
    payload = b"" if remote else data
    fb = frame_bits(ident, payload, extended=extended, remote=remote, dlc=dlc)
    assert fb.bits == _classic_reference(ident, payload, extended, int(remote), dlc)
    worst = frame_bits(ident, payload, extended=extended, remote=remote, dlc=dlc, stuffing="worst")
    assert worst.bits >= fb.bits


@settings(max_examples=300, deadline=None)
@given(
    extended=st.booleans(),
    brs=st.booleans(),
    esi=st.booleans(),
    ident=st.integers(0, (1 << 29) - 1),
    size=st.sampled_from((0, 1, 5, 8, 12, 16, 20, 32, 64)),
    fill=st.sampled_from((None, 0x00, 0xFF, 0xF0)),
    seed=st.binary(min_size=64, max_size=64),
)
def test_fd_bits_match_bitwise_reference(
    extended: bool, brs: bool, esi: bool, ident: int, size: int, fill: int | None, seed: bytes
) -> None:
    ident &= (1 << 29) - 1 if extended else 0x7FF
    data = seed[:size] if fill is None else bytes([fill]) * size
    fb = frame_bits(ident, data, extended=extended, fd=True, brs=brs, esi=esi)
    assert (fb.nominal_bits, fb.data_bits) == _fd_reference(ident, data, brs, extended, esi)
    worst = frame_bits(ident, data, extended=extended, fd=True, brs=brs, esi=esi, stuffing="worst")
    assert worst.bits >= fb.bits


def test_arbitration_lowest_id_first_fifo_per_node() -> None:
    def rec(ident: int, extended: bool = False, remote: bool = False) -> bytes:
        cid = ident | (0x8000_0000 if extended else 0) | (0x4000_0000 if remote else 0)
        return RECORD.pack(0.0, cid, 0, 0, 0, b"")

    a = [rec(0x300), rec(0x100)]  # node A: its 0x100 waits behind its 0x300
    b = [rec(0x200)]
    c = [rec(0x300, remote=True), rec(0x300 << 18, extended=True)]
    order = [struct.unpack_from("<I", r, 8)[0] for r in arbitrate([a, b, c])]
    # 0x200 beats 0x300; A's data frame 0x300 beats C's remote 0x300; then
    # A's 0x100 beats C's remote 0x300, which beats the extended frame with
    # the same base identifier.
    assert order == [0x200, 0x300, 0x100, 0x4000_0300, 0x8000_0000 | 0x300 << 18]


# -- delivery between processes --------------------------------------------


def test_entry_point_and_cross_process_delivery(
    rt: str, broker: BrokerProcess, peers: Callable[..., Peer]
) -> None:
    r1 = peers("receiver", rt)
    r2 = peers("receiver", rt)
    s = peers("sender", rt, "200", "0x181")
    for p in (r1, r2, s):
        assert p.line() == "ready"
    s.tell()
    assert s.line() == "sent"
    with _open(rt) as bus:
        assert type(bus).__name__ == "EmbeddedBus"
        bus.send(_msg(0x7FF))
    d1, d2 = r1.line().split(), r2.line().split()
    assert d1[:3] == ["done", "200", "ordered"]
    assert d1 == d2


def test_total_order_under_load_two_senders_100k(
    rt: str, broker: BrokerProcess, peers: Callable[..., Peer]
) -> None:
    receivers = [peers("receiver", rt), peers("receiver", rt)]
    senders = [peers("sender", rt, "50000", "0x181"), peers("sender", rt, "50000", "0x281")]
    for p in receivers + senders:
        assert p.line() == "ready"
    for s in senders:
        s.tell()
    for s in senders:
        assert s.line(60) == "sent"
    with _open(rt) as bus:
        bus.send(_msg(0x7FF))
    results = [r.line(60).split() for r in receivers]
    assert results[0][:3] == ["done", "100000", "ordered"]
    # Same digest: both receivers saw one and the same interleaving.
    assert results[0] == results[1]
    stats = bus_stats(CH, rt)
    assert stats.per_id[(0x181, False)].frames == 50000
    assert stats.per_id[(0x281, False)].frames == 50000


def test_sigstopped_receiver_loses_nothing_and_stalls_nobody(
    rt: str, broker: BrokerProcess, buses: Callable[..., can.BusABC], peers: Callable[..., Peer]
) -> None:
    stopped = peers("receiver", rt)
    assert stopped.line() == "ready"
    tx, live = buses(), buses()
    os.kill(stopped.proc.pid, signal.SIGSTOP)
    try:
        n = 0
        t_end = time.monotonic() + 1.0
        while time.monotonic() < t_end:
            for _ in range(500):
                tx.send(_msg(0x181, struct.pack("<I", n)))
                n += 1
            # The live receiver keeps up while the other one is stopped.
            got = [live.recv(1.0) for _ in range(500)]
            last = got[-1]
            assert all(m is not None for m in got) and last is not None
            assert struct.unpack_from("<I", last.data)[0] == n - 1
        queued = {c.name: c.queued_bytes for c in bus_stats(CH, rt).clients}
        assert max(queued.values()) > 100_000, "the broker should be holding the backlog"
    finally:
        os.kill(stopped.proc.pid, signal.SIGCONT)
    tx.send(_msg(0x7FF))
    assert stopped.line(30).split()[:3] == ["done", str(n), "ordered"]


def test_back_pressure_beyond_the_queue_bound(rt: str, peers: Callable[..., Peer]) -> None:
    config = BrokerConfig(channel=CH, runtime_dir=rt, max_queue_bytes=80 * 2000)
    with BrokerProcess(config):
        stopped = peers("receiver", rt)
        assert stopped.line() == "ready"
        os.kill(stopped.proc.pid, signal.SIGSTOP)
        with _open(rt, autostart=False) as tx:
            n = 0
            with pytest.raises(EmbeddedBusTimeoutError) as info:
                for n in range(100_000):
                    tx.send(_msg(0x181, struct.pack("<I", n)), timeout=0.5)
            assert isinstance(info.value, BusTimeoutError)
            assert isinstance(info.value, can.CanTimeoutError)
            assert 2000 <= n < 10_000
            os.kill(stopped.proc.pid, signal.SIGCONT)
            tx.send(_msg(0x7FF), timeout=10.0)
            # Frame n timed out before any byte left: it is not on the bus.
            assert stopped.line(30).split()[:3] == ["done", str(n), "ordered"]


def test_filters_in_broker_and_runtime_change(buses: Callable[..., can.BusABC]) -> None:
    tx = buses()
    rx = buses(can_filters=[{"can_id": 0x180, "can_mask": 0x780, "extended": False}])
    for ident in (0x181, 0x201, 0x182, 0x080):
        tx.send(_msg(ident))
    tx.send(can.Message(arbitration_id=0x181, is_extended_id=True))
    assert [m.arbitration_id for m in _recv_all(rx, 2)] == [0x181, 0x182]
    rx.set_filters([{"can_id": 0x080, "can_mask": 0x7FF}])
    tx.send(_msg(0x181))
    tx.send(_msg(0x080))
    assert [m.arbitration_id for m in _recv_all(rx, 1)] == [0x080]
    rx.set_filters(None)
    tx.send(_msg(0x201))
    assert [m.arbitration_id for m in _recv_all(rx, 1)] == [0x201]


def test_receive_own_messages(buses: Callable[..., can.BusABC]) -> None:
    echo = buses(receive_own_messages=True)
    quiet = buses()
    echo.send(_msg(0x100, b"\x01"))
    quiet.send(_msg(0x101, b"\x02"))
    got = _recv_all(echo, 2)
    assert [(m.arbitration_id, m.is_rx) for m in got] == [(0x100, False), (0x101, True)]
    assert all(m.channel == CH and m.timestamp > 0 for m in got)
    assert [m.arbitration_id for m in _recv_all(quiet, 1)] == [0x100]


def test_can_fd(buses: Callable[..., can.BusABC], rt: str) -> None:
    fd_tx, fd_rx, classic = buses(fd=True), buses(fd=True), buses()
    payload = bytes(range(64))
    fd_tx.send(_msg(0x123, payload, is_fd=True, bitrate_switch=True))
    fd_tx.send(_msg(0x124, b"\x01"))
    got = _recv_all(fd_rx, 2)
    assert [(m.arbitration_id, m.is_fd, m.bitrate_switch) for m in got] == [
        (0x123, True, True),
        (0x124, False, False),
    ]
    assert got[0].data == payload
    # Like SocketCAN, a classical bus does not receive CAN FD frames.
    assert [m.arbitration_id for m in _recv_all(classic, 1)] == [0x124]
    with pytest.raises(EmbeddedBusError, match="fd=True") as info:
        classic.send(can.Message(arbitration_id=1, data=bytes(12), is_fd=True))
    assert isinstance(info.value, can.CanOperationError)
    with pytest.raises(EmbeddedBusError, match="10 data bytes"):
        fd_tx.send(can.Message(arbitration_id=1, data=bytes(10), is_fd=True))
    stats = bus_stats(CH, rt)
    ref = frame_bits(0x123, payload, fd=True, brs=True)
    assert stats.per_id[(0x123, False)].bits == ref.bits


def test_remote_and_extended_frames(buses: Callable[..., can.BusABC]) -> None:
    tx, rx = buses(), buses()
    tx.send(can.Message(arbitration_id=0x1ABCDEF, is_extended_id=True, data=b"xy"))
    tx.send(can.Message(arbitration_id=0x701, is_extended_id=False, is_remote_frame=True, dlc=1))
    ext, rtr = _recv_all(rx, 2)
    assert (ext.arbitration_id, ext.is_extended_id, bytes(ext.data)) == (0x1ABCDEF, True, b"xy")
    assert (rtr.arbitration_id, rtr.is_remote_frame, rtr.dlc, len(rtr.data)) == (0x701, True, 1, 0)


def test_stats_per_sync_cycle(buses: Callable[..., can.BusABC], rt: str) -> None:
    controller, drive = buses(), buses()
    controller.send(_msg(0x000, b"\x01\x00"))  # NMT start, before any SYNC
    assert drive.recv(1) is not None
    cycle_bits = []
    for k in range(10):
        rpdo = _msg(0x201, struct.pack("<Hh", 0x0F, k * 100))
        tpdo1 = _msg(0x181, struct.pack("<ii", k * 1000, -k))
        tpdo2 = _msg(0x281, struct.pack("<Hh", 0x0237, k))
        controller.send(rpdo)
        controller.send(_msg(0x080))
        assert [m.arbitration_id for m in _recv_n(drive, 2)] == [0x201, 0x080]
        drive.send(tpdo1)
        drive.send(tpdo2)
        _recv_n(controller, 2)
        cycle_bits.append(
            sum(frame_bits(m.arbitration_id, bytes(m.data)).bits for m in (tpdo1, tpdo2))
        )
        cycle_bits[-1] += frame_bits(0x080).bits
        if k:
            cycle_bits[-2] += frame_bits(0x201, bytes(rpdo.data)).bits
        else:
            pre = frame_bits(0x000, b"\x01\x00").bits + frame_bits(0x201, bytes(rpdo.data)).bits
    stats = bus_stats(CH, rt)
    # Cycle k = SYNC k .. before SYNC k+1; the last one is still open.
    assert stats.pre_sync.frames == 2 and stats.pre_sync.bits == pre
    assert stats.cycle_frames.tolist() == [4] * 9
    assert stats.cycle_bits.tolist() == cycle_bits[:9]
    assert stats.cycles[0] == (4, cycle_bits[0])
    assert stats.current is not None and stats.current.frames == 3
    assert stats.frames == 2 + 9 * 4 + 3
    assert stats.per_id[(0x080, False)].frames == 10
    # At 1 Mbit/s these four frames need ~0.34 ms: they do not fit 250 us.
    assert stats.load(250e-6).min() > 1.0
    assert stats.overruns(250e-6) == list(range(9))
    assert stats.overruns(500e-6) == []
    since = bus_stats(CH, rt, since_cycle=7)
    assert since.first_cycle == 7 and since.cycle_frames.tolist() == [4, 4]
    reset_stats(CH, rt)
    assert bus_stats(CH, rt).frames == 0


def test_arbitration_of_frames_pending_together(
    broker: BrokerProcess, buses: Callable[..., can.BusABC]
) -> None:
    # Frames wait in the broker's sockets only on the socket path; on the ring
    # the order in which senders take its lock is the bus order.
    a, b, rx = buses(data_path="socket"), buses(data_path="socket"), buses(data_path="socket")
    os.kill(broker.pid, signal.SIGSTOP)
    try:
        assert _state_within(broker.pid, "T", 5.0), "broker did not stop"
        # Both nodes' frames wait in their sockets, as in their TX FIFOs.
        a.send(_msg(0x300))
        a.send(_msg(0x100))
        b.send(_msg(0x200))
        time.sleep(0.05)
    finally:
        os.kill(broker.pid, signal.SIGCONT)
    assert [m.arbitration_id for m in _recv_all(rx, 3)] == [0x200, 0x300, 0x100]


# -- lifetime ---------------------------------------------------------------


def test_started_on_demand_race_safe_and_exits_when_idle(
    rt: str, peers: Callable[..., Peer]
) -> None:
    holders = [peers("hold", rt, "0.3") for _ in range(3)]
    pids = {int(h.line().split()[1]) for h in holders}
    assert len(pids) == 1, "three processes starting at once must share one broker"
    (pid,) = pids
    assert ping(CH, rt) == pid
    for h in holders:
        h.tell()
        h.proc.wait(10)
    assert _gone(pid, 5.0), "the broker should exit once idle"
    assert sorted(os.listdir(rt)) == [], "socket, lock and log go with the broker"
    # And a new one comes up on demand again.
    with _open(rt, broker_idle_s=0.2) as bus:
        new_pid = bus.broker_pid  # type: ignore[attr-defined]
        assert new_pid != pid
    assert _gone(new_pid, 5.0)


def test_broker_death_is_a_bus_error_not_a_hang(rt: str) -> None:
    proc = BrokerProcess(BrokerConfig(channel=CH, runtime_dir=rt)).start()
    try:
        bus = _open(rt, autostart=False)
        bus.send(_msg(0x1))
        os.kill(proc.pid, signal.SIGKILL)
        t0 = time.monotonic()
        with pytest.raises(BusError, match=r"broker \(pid \d+\) is gone") as info:
            bus.recv(5.0)
        assert time.monotonic() - t0 < 2.0
        assert isinstance(info.value, HilBenchError) and isinstance(info.value, can.CanError)
        with pytest.raises(BusError, match="gone"):
            bus.send(_msg(0x1))
        bus.shutdown()
        bus.shutdown()  # idempotent
    finally:
        proc.stop()
    with pytest.raises(BusError, match="no embedded bus broker"):
        _open(rt, autostart=False, connect_timeout_s=0.5)


def test_peer_death_does_not_disturb_the_others(
    rt: str, buses: Callable[..., can.BusABC], peers: Callable[..., Peer]
) -> None:
    victim = peers("receiver", rt)
    assert victim.line() == "ready"
    tx, rx = buses(), buses()
    for k in range(1000):
        tx.send(_msg(0x181, struct.pack("<I", k)))
        if k == 300:
            victim.proc.kill()
    got = [rx.recv(2.0) for _ in range(1000)]
    assert [struct.unpack_from("<I", m.data)[0] for m in got if m is not None] == list(range(1000))
    victim.proc.wait(5)
    deadline = time.monotonic() + 5.0
    while len(bus_stats(CH, rt).clients) != 2 and time.monotonic() < deadline:
        time.sleep(0.02)  # the broker sees the dead peer's end of stream
    assert len(bus_stats(CH, rt).clients) == 2


def test_owned_broker_and_command_line(rt: str) -> None:
    out = subprocess.run(
        [sys.executable, "-m", "bench.embedded_bus", "--help"],
        capture_output=True,
        text=True,
        cwd=ROOT,
        check=True,
    )
    assert "--channel" in out.stdout and "--idle-exit" in out.stdout
    with BrokerProcess(BrokerConfig(channel=CH, runtime_dir=rt)) as owned:
        assert ping(CH, rt) == owned.pid
        with pytest.raises(BrokerRunningError):
            BrokerProcess(BrokerConfig(channel=CH, runtime_dir=rt)).start()
        second = subprocess.run(
            [sys.executable, "-m", "bench.embedded_bus", "--channel", CH, "--dir", rt],
            capture_output=True,
            text=True,
            cwd=ROOT,
            timeout=20,
        )
        assert second.returncode == 3 and "already serves" in second.stderr
        with _open(rt, autostart=False, bitrate=1_000_000):
            pass
        with pytest.raises(BusError, match="runs at 1000000 bit/s"):
            _open(rt, autostart=False, bitrate=500_000)
    assert not (Path(rt) / f"{CH}.sock").exists()


def test_detect_available_configs(
    broker: BrokerProcess, rt: str, monkeypatch: pytest.MonkeyPatch
) -> None:
    monkeypatch.setenv("HILBENCH_BUS_DIR", rt)
    configs = can.detect_available_configs(interfaces=["hilbench"])
    assert {"interface": "hilbench", "channel": CH} in configs


# -- faults -----------------------------------------------------------------


def test_fault_drop_delay_corrupt_error(buses: Callable[..., can.BusABC], rt: str) -> None:
    tx, rx = buses(), buses(receive_error_frames=True)
    set_faults(
        CH,
        FaultConfig(
            (
                FaultRule(0x201, "delay", delay_frames=1),
                FaultRule(0x202, "drop"),
                FaultRule(0x181, "corrupt", bit=0),
                FaultRule(0x182, "error"),
            )
        ),
        rt,
    )
    tx.send(_msg(0x201, b"\x01"))
    tx.send(_msg(0x080))
    tx.send(_msg(0x202, b"\x02"))
    tx.send(_msg(0x181, b"\x01\x02"))
    tx.send(_msg(0x182, b"\x03"))
    got = [(m.arbitration_id, m.is_error_frame, bytes(m.data)) for m in _recv_all(rx, 5)]
    assert got[:3] == [(0x080, False, b""), (0x201, False, b"\x01"), (0x181, False, b"\x81\x02")]
    assert got[3][1] is True  # the error frame that destroyed 0x182 ...
    assert got[4] == (0x182, False, b"\x03")  # ... which was retransmitted
    stats = bus_stats(CH, rt)
    assert stats.faults == {"drop": 1, "delay": 1, "corrupt": 1, "error": 1, "bus_off": 0}
    assert stats.error_frames == 1
    set_faults(CH, FaultConfig(), rt)
    tx.send(_msg(0x202))
    assert [m.arbitration_id for m in _recv_all(rx, 1)] == [0x202]


def test_fault_probability_is_seeded(buses: Callable[..., can.BusABC], rt: str) -> None:
    tx, rx = buses(), buses()

    def run() -> list[int]:
        set_faults(CH, FaultConfig((FaultRule(0x181, "drop", probability=0.3),), seed=7), rt)
        for k in range(200):
            tx.send(_msg(0x181, struct.pack("<I", k)))
        tx.send(_msg(0x7FF))
        got = []
        while (msg := _recv_n(rx, 1)[0]).arbitration_id != 0x7FF:
            got.append(struct.unpack_from("<I", msg.data)[0])
        return got

    first, second = run(), run()
    assert first == second
    assert 100 < len(first) < 180


def test_bus_off_and_error_frame_injection(buses: Callable[..., can.BusABC], rt: str) -> None:
    node = buses(node_name="drive1", receive_error_frames=True)
    other = buses(receive_error_frames=True)
    bus_off(CH, "drive1", runtime_dir=rt)
    other.send(_msg(0x100))
    notice = node.recv(1.0)
    assert notice is not None and notice.is_error_frame and notice.arbitration_id == 0x40
    assert node.recv(0.2) is None  # bus-off: deaf ...
    assert node.state == can.BusState.ERROR
    with pytest.raises(BusOffError):  # ... and mute
        node.send(_msg(0x181))
    assert [m.arbitration_id for m in _recv_all(other)] == []
    bus_on(CH, "drive1", runtime_dir=rt)
    assert node.state == can.BusState.ACTIVE
    node.send(_msg(0x181))
    assert [m.arbitration_id for m in _recv_all(other, 1)] == [0x181]
    inject_error_frame(CH, runtime_dir=rt)
    err = other.recv(1.0)
    assert err is not None and err.is_error_frame
    assert bus_stats(CH, rt).error_frames == 1


if __name__ == "__main__":
    _role_main(sys.argv[1:])
