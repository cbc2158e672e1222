"""The drive emulator as a process on the embedded bus, driven by a bare python-can client."""

from __future__ import annotations

import signal
import subprocess
import sys
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from bench.embedded_bus import BrokerConfig, BrokerProcess
from bench.records import load_record
from protocols import cia402, emcy, pdo
from protocols.cia402 import State

ROOT = Path(__file__).resolve().parents[1]


class Drive:
    """A drive emulator process on a private embedded bus, and a client bus."""

    def __init__(self, tmp_path: Path) -> None:
        self.channel = "drvtest"
        self.record = tmp_path / "drive.rec"
        self.broker = BrokerProcess(BrokerConfig(channel=self.channel, runtime_dir=str(tmp_path)))
        self.broker.start()
        # A classic CAN client, so the drive is told classic CAN too (its default is FD).
        self.bus = can.Bus(interface="hilbench", channel=self.channel)
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "drive_emulator", "--interface", "hilbench", "--channel",
             self.channel, "--no-fd", "--record", str(self.record)], cwd=ROOT,
            stderr=subprocess.PIPE)

    def stop(self) -> int:
        """SIGTERM the drive; return its exit code."""
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
        self.proc.communicate(timeout=20)
        return self.proc.returncode

    def close(self) -> None:
        self.stop()
        self.bus.shutdown()
        self.broker.stop()


@pytest.fixture
def drive(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Iterator[Drive]:
    monkeypatch.setenv("HILBENCH_BUS_DIR", str(tmp_path))
    d = Drive(tmp_path)
    try:
        yield d
    finally:
        d.close()


def boot(bus: can.BusABC) -> None:
    """Reset the node until its boot-up arrives (it may still be starting), then start it."""
    for _ in range(100):
        send(bus, 0x000, bytes((0x82, 1)))
        msg = bus.recv(timeout=0.5)
        while msg is not None and msg.arbitration_id != 0x701:
            msg = bus.recv(timeout=0.5)
        if msg is not None:
            assert bytes(msg.data) == b"\x00"
            send(bus, 0x000, bytes((0x01, 1)))
            return
    pytest.fail("drive never booted")


def send(bus: can.BusABC, cob_id: int, data: bytes = b"") -> None:
    bus.send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False))


def wait_for(bus: can.BusABC, cob_id: int, timeout: float = 20.0) -> can.Message:
    while True:
        msg = bus.recv(timeout=timeout)
        assert msg is not None, f"no frame 0x{cob_id:03X}"
        if msg.arbitration_id == cob_id:
            return msg


def sync(bus: can.BusABC) -> None:
    """One SYNC, answered by TPDO1 (encoder counts) as every SYNC is."""
    send(bus, 0x080)
    wait_for(bus, 0x181)


def sync_status(bus: can.BusABC) -> State:
    # TPDO2 (statusword) answers every 4th SYNC counted from the NMT start (EDS
    # default), so each call sends four; the last one's TPDO2 follows its TPDO1.
    for _ in range(4):
        sync(bus)
    msg = wait_for(bus, 0x281)
    return cia402.state_from_statusword(pdo.TPDO2_DEFAULT.unpack(bytes(msg.data))[0])


def test_bad_frames_leave_the_drive_running_and_defined(drive: Drive) -> None:
    bus = drive.bus
    boot(bus)
    assert sync_status(bus) == State.SWITCH_ON_DISABLED
    # An RPDO of the wrong length: EMCY 0x8210, state unchanged.
    send(bus, 0x201, b"\x06\x00\x00")
    e = emcy.Emergency.decode(bytes(wait_for(bus, 0x081).data))
    assert e.error_code == emcy.PDO_LENGTH
    # Unknown COB-IDs, garbage NMT, an extended frame, a remote frame: ignored.
    send(bus, 0x123, b"\xff" * 8)
    send(bus, 0x000, b"\x99")
    bus.send(can.Message(arbitration_id=0x201, data=bytes(4), is_extended_id=True))
    bus.send(can.Message(arbitration_id=0x201, is_remote_frame=True, dlc=4,
                         is_extended_id=False))
    # A controlword that is no valid command in this state: ignored, state defined.
    send(bus, 0x201, pdo.RPDO1_DEFAULT.pack(0x000F, 0))
    assert sync_status(bus) == State.SWITCH_ON_DISABLED
    # And the drive still works: the enable sequence goes through.
    for cw in (0x06, 0x07, 0x0F):
        send(bus, 0x201, pdo.RPDO1_DEFAULT.pack(cw, 0))
        state = sync_status(bus)
    assert state == State.OPERATION_ENABLED
    assert drive.proc.poll() is None


def test_drive_writes_its_record_on_sigterm(drive: Drive) -> None:
    boot(drive.bus)
    for _ in range(5):
        sync(drive.bus)
    assert drive.stop() == 0
    with load_record(drive.record) as data:
        assert len(data["time_s"]) == 5
        assert data["time_s"][-1] == pytest.approx(5 * 250e-6)
