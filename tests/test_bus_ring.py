"""The embedded bus's ring data path: order, loss, back-pressure, faults, trust.

Brokers run with ``data_path="ring"``; senders and stopped readers are real
processes (small programs given to ``python -c``), the other readers buses
in this process. Every test runs on both of the ring's cores, the compiled
one and the pure-Python one (``$HILBENCH_RING_CORE``). A bus opened with
``data_path="socket"`` and a client that speaks the wire protocol by hand
stand for clients of the socket protocol.
"""

from __future__ import annotations

import json
import os
import signal
import socket
import stat
import struct
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import can
import pytest

from bench.embedded_bus import (
    Broker,
    BrokerConfig,
    BrokerProcess,
    BusOffError,
    EmbeddedBusInitError,
    EmbeddedBusTimeoutError,
    FaultConfig,
    FaultRule,
    bus_off,
    bus_on,
    bus_stats,
    set_faults,
)
from bench.embedded_bus import framing as fr
from bench.embedded_bus import ring as rg
from bench.lifeline import child_env
from protocols.errors import ConfigError
from tests.procs import LinePeer

CH = "r"

#: A process that sends N frames with its sequence number, after a line on stdin.
_SENDER = """
import struct, sys, can
rt, n, cob = sys.argv[1], int(sys.argv[2]), int(sys.argv[3], 0)
bus = can.Bus(interface="hilbench", channel="r", runtime_dir=rt, data_path="ring",
              autostart=False)
print("ready", bus.data_path, flush=True)
sys.stdin.readline()
for k in range(n):
    if k % 3 == 2:
        bus.send_frames([(cob, struct.pack("<I", k - 1)), (cob, struct.pack("<I", k))])
    elif k % 3 == 0 or k == n - 1:
        bus.send(can.Message(arbitration_id=cob, data=struct.pack("<I", k),
                             is_extended_id=False))
print("sent", flush=True)
sys.stdin.readline()
bus.shutdown()
"""

#: A process that reads until 0x7FF and prints the count and whether each
#: identifier's sequence numbers came in order without a gap.
_READER = """
import struct, sys, can
rt = sys.argv[1]
bus = can.Bus(interface="hilbench", channel="r", runtime_dir=rt, data_path="ring",
              autostart=False)
print("ready", bus.data_path, flush=True)
seen, count, ok = {}, 0, True
while True:
    msg = bus.recv(30.0)
    if msg is None:
        print("timeout", count, flush=True)
        sys.exit(1)
    if msg.arbitration_id == 0x7FF:
        break
    (k,) = struct.unpack_from("<I", msg.data)
    ok &= k == seen.get(msg.arbitration_id, -1) + 1
    seen[msg.arbitration_id] = k
    count += 1
print("done", count, "ordered" if ok else "DISORDER", flush=True)
bus.shutdown()
"""


class Proc(LinePeer):
    """A ``python -c`` program, driven by lines on stdin / stdout."""

    def __init__(self, code: str, *args: str) -> None:
        super().__init__([sys.executable, "-c", code, *args], env=child_env())


@pytest.fixture(autouse=True, params=["c", "python"])
def core(request: pytest.FixtureRequest, monkeypatch: pytest.MonkeyPatch) -> str:
    """Every test on both of the ring's cores (inherited by the peer processes)."""
    if request.param == "c" and rg.load_core() is None:
        pytest.skip("the ring's compiled core is not built (tools/bootstrap builds it)")
    monkeypatch.setenv(rg.ENV_CORE, request.param)
    return str(request.param)


@pytest.fixture
def rt() -> Iterator[str]:
    with tempfile.TemporaryDirectory(prefix="hbr-") as d:
        yield d


@pytest.fixture
def procs() -> Iterator[Callable[..., Proc]]:
    made: list[Proc] = []

    def make(code: str, *args: str) -> Proc:
        made.append(Proc(code, *args))
        return made[-1]

    yield make
    for p in made:
        p.close()


@pytest.fixture
def buses(rt: str, core: str) -> Iterator[Callable[..., can.BusABC]]:
    opened: list[can.BusABC] = []

    def make(**kw: Any) -> can.BusABC:
        kw.setdefault("data_path", "ring")
        bus = can.Bus(interface="hilbench", channel=CH, runtime_dir=rt, autostart=False, **kw)
        opened.append(bus)
        if bus.data_path == "ring":  # type: ignore[attr-defined]
            assert bus.ring_core == core  # type: ignore[attr-defined]
        return bus

    yield make
    for bus in opened:
        bus.shutdown()


def _broker(rt: str, **kw: Any) -> BrokerProcess:
    return BrokerProcess(BrokerConfig(channel=CH, runtime_dir=rt, data_path="ring", **kw))


def _msg(cob: int, data: bytes = b"") -> can.Message:
    return can.Message(arbitration_id=cob, data=data, is_extended_id=False)


def _drain(bus: can.BusABC, n: int, timeout: float = 20.0) -> list[can.Message]:
    out: list[can.Message] = []
    deadline = time.monotonic() + timeout
    while len(out) < n:
        msg = bus.recv(max(deadline - time.monotonic(), 0.0))
        assert msg is not None, f"got {len(out)} of {n} frames"
        out.append(msg)
    return out


def _seq(msgs: list[can.Message]) -> list[tuple[int, int]]:
    return [(m.arbitration_id, struct.unpack_from("<I", m.data)[0]) for m in msgs]


def _in_order(seq: list[tuple[int, int]], cob: int, n: int) -> bool:
    return [k for c, k in seq if c == cob] == list(range(n))


def test_three_readers_see_one_order_of_two_concurrent_senders(
        rt: str, procs: Callable[..., Proc], buses: Callable[..., can.BusABC]) -> None:
    n = 3000
    with _broker(rt):
        readers = [buses(), buses(), buses(data_path="socket")]
        assert [r.data_path for r in readers] == ["ring", "ring", "socket"]  # type: ignore[attr-defined]
        senders = [procs(_SENDER, rt, str(n), "0x181"), procs(_SENDER, rt, str(n), "0x281")]
        assert [s.line() for s in senders] == ["ready ring", "ready ring"]
        for s in senders:
            s.tell()
        seqs = [_seq(_drain(r, 2 * n)) for r in readers]
        assert [s.line() for s in senders] == ["sent", "sent"]
        # One bus order, the same for every reader, ring or socket; each
        # sender's frames in their order, none lost.
        assert seqs[0] == seqs[1] == seqs[2]
        assert _in_order(seqs[0], 0x181, n) and _in_order(seqs[0], 0x281, n)
        assert all(r.recv(0.05) is None for r in readers)
        stats = bus_stats(CH, rt)
        assert stats.data_path == "ring" and stats.frames == 2 * n


def test_a_stopped_reader_lags_loses_nothing_and_holds_nobody_up(
        rt: str, procs: Callable[..., Proc], buses: Callable[..., can.BusABC]) -> None:
    n = 20_000
    with _broker(rt):
        stopped = procs(_READER, rt)
        assert stopped.line() == "ready ring"
        os.kill(stopped.proc.pid, signal.SIGSTOP)
        try:
            tx, live = buses(), buses()
            for k in range(n):
                tx.send(_msg(0x181 + k % 2, struct.pack("<I", k // 2)), timeout=5.0)
            # The live reader has everything while the stopped one holds none.
            got = _seq(_drain(live, n))
            assert _in_order(got, 0x181, n // 2) and _in_order(got, 0x182, n // 2)
            lag = {c.data_path: c.queued_bytes for c in bus_stats(CH, rt).clients
                   if c.pid == stopped.proc.pid}
            assert lag == {"ring": n * fr.RECORD_SIZE}
        finally:
            os.kill(stopped.proc.pid, signal.SIGCONT)
        tx.send(_msg(0x7FF))
        assert stopped.line().split() == ["done", str(n), "ordered"]


def test_back_pressure_at_the_ring_bound_then_delivery_in_order(
        rt: str, procs: Callable[..., Proc], buses: Callable[..., can.BusABC]) -> None:
    with _broker(rt, ring_records=1024):
        stopped = procs(_READER, rt)
        assert stopped.line() == "ready ring"
        os.kill(stopped.proc.pid, signal.SIGSTOP)
        try:
            tx = buses()
            n = 0
            with pytest.raises(EmbeddedBusTimeoutError, match="back-pressure"):
                for n in range(10_000):
                    tx.send(_msg(0x181, struct.pack("<I", n)), timeout=0.3)
            # The bound is the ring: the stopped reader's 1024 unread records.
            assert n == 1024
        finally:
            os.kill(stopped.proc.pid, signal.SIGCONT)
        tx.send(_msg(0x7FF), timeout=10.0)
        # The frame that timed out is not on the bus; all before it are.
        assert stopped.line().split() == ["done", str(n), "ordered"]


def test_a_killed_reader_is_dropped_and_no_longer_holds_the_ring(
        rt: str, procs: Callable[..., Proc], buses: Callable[..., can.BusABC]) -> None:
    with _broker(rt, ring_records=1024):
        dead = procs(_READER, rt)
        assert dead.line() == "ready ring"
        dead.proc.kill()
        dead.proc.wait(10)
        tx, rx = buses(), buses()
        got: list[tuple[int, int]] = []
        for k in range(3000):
            tx.send(_msg(0x181, struct.pack("<I", k)), timeout=5.0)
            if k % 500 == 499:
                got += _seq(_drain(rx, 500))
        # Three times the ring's capacity went by the dead reader's slot.
        assert _in_order(got, 0x181, 3000)
        assert not any(c.pid == dead.proc.pid for c in bus_stats(CH, rt).clients)


def test_a_corrupt_record_in_the_ring_is_skipped_and_counted(
        rt: str, buses: Callable[..., can.BusABC]) -> None:
    with _broker(rt):
        rx = buses(fd=True)
        ring = rg.Ring.open(rg.ring_path(Path(rt), CH))
        try:
            good = fr.RECORD.pack(time.time(), 0x181, 0, 2, 77, b"ok")
            bad = [
                fr.RECORD.pack(time.time(), 0x182, 0, 200, 77, b""),        # classic, 200 bytes
                fr.RECORD.pack(time.time(), 0x183, fr.FLAG_FD, 9, 77, b""),  # FD length 9
                fr.RECORD.pack(time.time(), 0x184, fr.FLAG_NOTICE, 0, 0, b""),  # a "notice"
                fr.RECORD.pack(time.time(), 0x900, 0, 1, 77, b"x"),        # 12-bit standard id
            ]
            ring.lock()
            try:
                ring.publish(b"".join([*bad, good]), -1)
            finally:
                ring.unlock()
        finally:
            ring.close()
        msg = rx.recv(5.0)
        assert msg is not None and (msg.arbitration_id, bytes(msg.data)) == (0x181, b"ok")
        assert rx.recv(0.05) is None
        assert rx.ring_bad_records == 4  # type: ignore[attr-defined]
        stats = bus_stats(CH, rt)
        assert stats.ring_bad_records == 4 and stats.frames == 1


def test_fault_rules_switch_the_path_without_reordering_or_loss(
        rt: str, buses: Callable[..., can.BusABC]) -> None:
    n = 6000
    with _broker(rt):
        tx, rx = buses(), buses()
        errors: list[BaseException] = []

        def send() -> None:
            try:
                for k in range(n):
                    tx.send(_msg(0x181, struct.pack("<I", k)), timeout=10.0)
            except BaseException as err:  # reported by the test below
                errors.append(err)

        thread = threading.Thread(target=send)
        thread.start()
        # Rules for an identifier nobody sends: every frame goes through the
        # broker while they are set, and straight into the ring when not.
        for k in range(8):
            set_faults(CH, FaultConfig((FaultRule(0x7AA, "drop"),) if k % 2 == 0 else ()),
                       runtime_dir=rt)
            time.sleep(0.02)
        set_faults(CH, FaultConfig(), runtime_dir=rt)
        got = _seq(_drain(rx, n, timeout=60.0))
        thread.join(30)
        assert not errors
        assert _in_order(got, 0x181, n)
        # And a rule that hits works on this path: the broker drops the frames.
        set_faults(CH, FaultConfig((FaultRule(0x181, "drop"),)), runtime_dir=rt)
        tx.send(_msg(0x181, b"gone"))
        tx.send(_msg(0x182, b"kept"))
        assert [m.arbitration_id for m in _drain(rx, 1)] == [0x182]
        assert bus_stats(CH, rt).faults["drop"] == 1


def test_a_node_that_is_bus_off_may_not_send_and_hears_nothing(
        rt: str, buses: Callable[..., can.BusABC]) -> None:
    with _broker(rt):
        node, other = buses(node_name="victim", receive_error_frames=True), buses()
        bus_off(CH, "victim", runtime_dir=rt)
        with pytest.raises(BusOffError):
            node.send(_msg(0x181))
        assert node.state == can.BusState.ERROR
        other.send(_msg(0x181, b"a"))
        msg = node.recv(1.0)
        assert msg is not None and msg.is_error_frame  # the bus-off error frame, not 0x181
        assert node.recv(0.1) is None
        bus_on(CH, "victim", runtime_dir=rt)
        assert node.state == can.BusState.ACTIVE
        node.send(_msg(0x183, b"b"))
        assert [m.arbitration_id for m in _drain(other, 1)] == [0x183]


def test_a_client_of_the_old_protocol_and_a_ring_client_hear_each_other(
        rt: str, buses: Callable[..., can.BusABC]) -> None:
    with _broker(rt):
        ring_bus = buses()
        raw = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        raw.settimeout(5.0)
        raw.connect(os.fspath(fr.socket_path(Path(rt), CH)))
        # A hello as clients wrote it before the ring existed: no data_path.
        raw.sendall(fr.encode_line({"op": "hello", "version": fr.PROTOCOL_VERSION,
                                    "name": "old", "pid": os.getpid()}))
        line, rest = fr.read_line(raw, time.monotonic() + 5.0)
        welcome = json.loads(line)
        assert welcome["ok"] and "ring" not in welcome
        raw.sendall(fr.RECORD.pack(time.time(), 0x2AA, 0, 3, welcome["client"], b"old"))
        msg = ring_bus.recv(5.0)
        assert msg is not None and (msg.arbitration_id, bytes(msg.data)) == (0x2AA, b"old")
        ring_bus.send(_msg(0x155, b"new"))
        data = rest
        while len(data) < fr.RECORD_SIZE:
            data += raw.recv(4096)
        _, cid, _, length, src = fr.HEADER.unpack_from(data, 0)
        assert (cid, data[16 : 16 + length], src) == (0x155, b"new", ring_bus.client_id)  # type: ignore[attr-defined]
        raw.close()


def test_the_ring_file_is_private_and_checked(rt: str, buses: Callable[..., can.BusABC]) -> None:
    with _broker(rt):
        bus = buses()
        path = rg.ring_path(Path(rt), CH)
        st = path.lstat()
        assert stat.S_ISREG(st.st_mode) and stat.S_IMODE(st.st_mode) == 0o600
        assert st.st_uid == os.getuid()
        wake = rg.wake_path(Path(rt), CH, bus.client_id)  # type: ignore[attr-defined]
        assert stat.S_IMODE(wake.lstat().st_mode) == 0o600
        # A ring that others could read or write is refused, with the reason.
        os.chmod(path, 0o644)
        with pytest.raises(EmbeddedBusInitError, match="mode 0644"):
            buses()
        os.chmod(path, 0o600)
        assert buses().data_path == "ring"  # type: ignore[attr-defined]
    assert not path.exists() and not wake.exists()


def test_a_ring_broker_refuses_a_directory_others_can_write(tmp_path: Path) -> None:
    shared = tmp_path / "shared"
    shared.mkdir()
    os.chmod(shared, 0o777)
    with pytest.raises(ConfigError, match="writable by group or others"):
        Broker(BrokerConfig(channel=CH, runtime_dir=os.fspath(shared), data_path="ring"))
    assert not (shared / f"{CH}.ring").exists()
