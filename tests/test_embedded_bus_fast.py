"""The embedded bus's hot-path helpers: ``send_frames`` and the receive timeout.

``send_frames`` must put on the bus exactly what ``send_batch`` of the same
frames as ``can.Message`` does (checked by a receiver that sees both), refuse
what ``send`` refuses, and keep order with other sends; a receive with a
timeout must still never give up early, however the kernel timeout is kept
between receives.
"""

from __future__ import annotations

import shutil
import tempfile
import time
from collections.abc import Callable, Iterator

import can
import pytest

from bench.embedded_bus import BrokerConfig, BrokerProcess, BusOffError, EmbeddedBusError, bus_off

CH = "fast0"


@pytest.fixture
def buses() -> Iterator[tuple[str, Callable[..., can.BusABC]]]:
    """A private broker; opened buses are shut down afterwards."""
    rt = tempfile.mkdtemp(prefix="hbf-")
    made: list[can.BusABC] = []

    def make(**kw: object) -> can.BusABC:
        bus = can.Bus(interface="hilbench", channel=CH, runtime_dir=rt, autostart=False, **kw)
        made.append(bus)
        return bus

    try:
        with BrokerProcess(BrokerConfig(channel=CH, runtime_dir=rt, data_bitrate=5_000_000)):
            yield rt, make
            for bus in made:
                bus.shutdown()
    finally:
        shutil.rmtree(rt, ignore_errors=True)


def _fields(msg: can.Message) -> tuple[object, ...]:
    return (msg.arbitration_id, bytes(msg.data), msg.dlc, msg.is_fd, msg.bitrate_switch,
            msg.is_extended_id, msg.is_remote_frame, msg.is_rx)


def _recv_n(bus: can.BusABC, n: int) -> list[can.Message]:
    out = []
    for _ in range(n):
        msg = bus.recv(5.0)
        assert msg is not None, f"got {len(out)} of {n} frames"
        out.append(msg)
    return out


@pytest.mark.parametrize("fd", [False, True])
def test_send_frames_puts_the_same_frames_as_send_batch(
        buses: tuple[str, Callable[..., can.BusABC]], fd: bool) -> None:
    _, make = buses
    tx, rx = make(fd=fd), make(fd=fd)
    frames = [(0x201, bytes([1, 2, 3, 4])), (0x080, b""), (0x7FF, bytes(range(8)))]
    if fd:
        frames.append((0x281, bytes(range(64))))
    tx.send_frames(frames, fd)
    tx.send_batch([can.Message(arbitration_id=c, data=d, is_extended_id=False, is_fd=fd,
                               bitrate_switch=fd) for c, d in frames])
    tx.send_frames([(0x181, b"\x09")], fd)  # one frame: its own record, in order
    got = _recv_n(rx, 2 * len(frames) + 1)
    fast, batch, last = got[:len(frames)], got[len(frames):-1], got[-1]
    assert [_fields(m) for m in fast] == [_fields(m) for m in batch]
    assert [(m.arbitration_id, bytes(m.data)) for m in fast] == frames
    assert all(m.is_fd == fd and m.bitrate_switch == fd for m in fast)
    assert (last.arbitration_id, bytes(last.data)) == (0x181, b"\x09")
    assert rx.recv(0.05) is None


def test_send_frames_refuses_what_send_refuses(
        buses: tuple[str, Callable[..., can.BusABC]]) -> None:
    rt, make = buses
    classic, fd_bus, rx = make(), make(fd=True), make(fd=True)
    with pytest.raises(EmbeddedBusError, match="out of range"):
        classic.send_frames([(0x800, b"")])
    with pytest.raises(EmbeddedBusError, match="at most 8 bytes"):
        classic.send_frames([(0x100, bytes(9))])
    with pytest.raises(EmbeddedBusError, match="without fd=True"):
        classic.send_frames([(0x100, b"")], fd=True)
    with pytest.raises(EmbeddedBusError, match="invalid CAN FD frame: 9"):
        fd_bus.send_frames([(0x100, bytes(9))], fd=True)
    # A refused batch sends none of its frames, not even the good ones before.
    with pytest.raises(EmbeddedBusError):
        fd_bus.send_frames([(0x100, b"\x01"), (0x100, bytes(65))], fd=True)
    assert rx.recv(0.1) is None
    victim = make(node_name="offnode")
    bus_off(CH, "offnode", runtime_dir=rt)
    deadline = time.monotonic() + 5.0
    with pytest.raises(BusOffError):
        while time.monotonic() < deadline:  # bus-off once the node read the notice
            victim.recv(0.05)
            victim.send_frames([(0x100, b"")])
            time.sleep(0.01)


def test_receive_timeout_is_never_cut_short(buses: tuple[str, Callable[..., can.BusABC]]) -> None:
    _, make = buses
    bus = make()
    # The second timeout is a little shorter and keeps the kernel's from the first,
    # which is shorter than it asks: the receive must still wait it out.
    for timeout in (0.08, 0.07, 0.06, 0.003, 0.08):
        t0 = time.monotonic()
        assert bus.recv(timeout) is None
        assert time.monotonic() - t0 >= timeout
    # A frame that comes while a receive waits is taken at once.
    other = make()
    other.send(can.Message(arbitration_id=0x123, data=b"\x01", is_extended_id=False))
    t0 = time.monotonic()
    msg = bus.recv(2.0)
    assert msg is not None and msg.arbitration_id == 0x123
    assert time.monotonic() - t0 < 1.0
