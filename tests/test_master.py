"""The master against a drive node served in this process, on a CAN FD embedded bus.

The node is the real reactor behind :func:`drive_emulator.runner.serve`; the
only thing added is a fault at a chosen SYNC, so that the test can see when
the master learns of it with the statusword in a TPDO2 of type n.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Iterator
from pathlib import Path

import can
import pytest

from bench.controller.master import Master, MasterConfig, load_process_data
from bench.embedded_bus import BrokerConfig, BrokerProcess
from drive_emulator.axis import Axis
from drive_emulator.node import DriveNode, Frame
from drive_emulator.plant import arm_params
from drive_emulator.runner import serve
from protocols import cob, emcy
from protocols.errors import DriveError
from protocols.nmt import NmtState
from protocols.od import EDS_PATH, load_file

NODE = 1
DATA_BITRATE = 5_000_000


class FaultAtSync(DriveNode):
    """A drive that faults (EMCY 0x8130, CiA 402 fault reaction) at SYNC ``at``."""

    def __init__(self, at: int, **kwargs: object) -> None:
        super().__init__(NODE, Axis(arm_params()), record=False, **kwargs)  # type: ignore[arg-type]
        self.at = at
        self.syncs = 0

    def on_frame(self, cob_id: int, data: bytes, now_s: float | None = None) -> list[Frame]:
        before: list[Frame] = []
        if cob_id == cob.SYNC_ID and self.nmt_state == NmtState.OPERATIONAL:
            self.syncs += 1
            if self.syncs == self.at:
                before = self.raise_fault(emcy.HEARTBEAT_ERROR)
        return before + super().on_frame(cob_id, data, now_s)


class Still:
    """A law that commands no torque."""

    r_arm = 0.0

    def update(self, t_s: float, r: float, n_theta_a: float, w_m: float,
               n_acc_a: float = 0.0) -> float:
        return 0.0


@pytest.fixture(scope="module")
def channel() -> Iterator[str]:
    name = f"master{os.getpid()}"
    with BrokerProcess(BrokerConfig(channel=name, data_bitrate=DATA_BITRATE)):
        yield name


def fd_bus(channel: str) -> can.BusABC:
    return can.Bus(interface="hilbench", channel=channel, fd=True, data_bitrate=DATA_BITRATE)


def eds_with_tpdo2_type(tmp_path: Path, tt: int) -> Path:
    text = Path(EDS_PATH).read_text()
    start = text.index("[1801sub2]")
    end = text.index("\n\n", start)
    section = text[start:end]
    default = next(line for line in section.splitlines() if line.startswith("DefaultValue="))
    path = tmp_path / f"tpdo2-type{tt}.eds"
    path.write_text(text[:start] + section.replace(default, f"DefaultValue={tt}") + text[end:])
    return path


@pytest.mark.parametrize("tpdo2_type", [4, 1])
@pytest.mark.parametrize("phase", [0, 1, 2, 3])
def test_a_fault_reaches_the_master_within_the_tpdo2_period(
        channel: str, tmp_path: Path, tpdo2_type: int, phase: int) -> None:
    eds = None if tpdo2_type == 4 else eds_with_tpdo2_type(tmp_path, tpdo2_type)
    data = load_process_data(NODE, str(eds) if eds else None)
    assert data.tpdo2_every == tpdo2_type  # 4 is the EDS default
    fault_sync = 40 + phase  # after the enable sequence, counted from the NMT start
    node = FaultAtSync(fault_sync, od=load_file(eds, NODE) if eds else None)
    drive_bus, bus = fd_bus(channel), fd_bus(channel)
    stop = threading.Event()
    thread = threading.Thread(target=serve, args=(drive_bus, node),
                              kwargs={"stop": stop, "fd": True}, name="drive node")
    thread.start()
    try:
        master = Master(bus, Still(), lambda t: 0.0,
                        MasterConfig(node_id=NODE, fd=True, boot_timeout_s=10.0),
                        process_data=data)
        with pytest.raises(DriveError, match="in FAULT at cycle") as info:
            master.run(0.05)
    finally:
        stop.set()
        thread.join(timeout=5.0)
        bus.shutdown()
        drive_bus.shutdown()
    rec = master.record
    # The CiA 402 enable sequence went through the controlword, stepping on the
    # statuswords TPDO2 brought.
    assert 0 < rec.enable_cycle < fault_sync
    # The EMCY comes with the SYNC that faulted; the statusword with the first
    # TPDO2 at or after it: at most n - 1 cycles (n x 250 us) later.
    assert [(c, code) for c, code, _ in rec.emergencies] == [(fault_sync, emcy.HEARTBEAT_ERROR)]
    seen = int(str(info.value).split("at cycle ")[1].split()[0])
    assert seen == -(-fault_sync // tpdo2_type) * tpdo2_type
    assert 0 <= seen - fault_sync <= tpdo2_type - 1



class StallingDrive:
    """A drive written in plain python-can that stalls after some SYNCs on purpose.

    It boots, reports OPERATION ENABLED and answers SYNC k with TPDO1 =
    (k, -k), so the master's record shows which SYNC a sample came from, and at
    every 4th SYNC with TPDO2. After SYNC k in ``stalls`` it answers nothing
    for ``stalls[k]`` seconds, then all SYNCs since, in order, as a drive whose
    firmware was busy would.
    """

    def __init__(self, bus: can.BusABC, stalls: dict[int, float]) -> None:
        self.bus, self.stalls = bus, stalls
        self.data = load_process_data(NODE)
        self.stop = threading.Event()
        #: SYNC number -> RPDOs that came since the previous SYNC.
        self.rpdos_before_sync: dict[int, int] = {}
        self.tpdo1_sent = 0
        self.thread = threading.Thread(target=self._serve, name="stalling drive")

    def _send(self, cob_id: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False,
                                  is_fd=True, bitrate_switch=True))

    def _answer(self, sync: int) -> None:
        self._send(cob.tpdo_id(1, NODE), self.data.tpdo1.pack(sync, -sync))
        self.tpdo1_sent += 1
        if self.data.due(sync) & 2:
            self._send(cob.tpdo_id(2, NODE), self.data.tpdo2.pack(0x0027, 0))

    def _serve(self) -> None:
        import time

        syncs = rpdos = 0
        busy_until = 0.0
        backlog: list[int] = []
        while not self.stop.is_set():
            if backlog and time.perf_counter() >= busy_until:
                for sync in backlog:
                    self._answer(sync)
                backlog.clear()
            msg = self.bus.recv(timeout=0.0005)
            if msg is None:
                continue
            cid, data = msg.arbitration_id, bytes(msg.data)
            if cid == cob.NMT_ID and data[0] == 0x82:  # reset communication
                syncs = 0
                self._send(cob.heartbeat_id(NODE), b"\x00")
            elif cid == cob.rpdo_id(1, NODE):
                rpdos += 1
            elif cid == cob.SYNC_ID:
                syncs += 1
                self.rpdos_before_sync[syncs] = rpdos
                rpdos = 0
                if syncs in self.stalls:
                    busy_until = time.perf_counter() + self.stalls[syncs]
                if backlog or syncs in self.stalls:
                    backlog.append(syncs)
                else:
                    self._answer(syncs)


def test_after_a_stall_the_master_acts_on_current_samples_again(channel: str) -> None:
    from bench.controller.master import Clock

    # Long enough for scheduling jitter, and not scaled by the slack: the law's 15 Hz
    # low-pass needs a sampling rate above 30 Hz.
    ts_s = 0.025
    # After SYNC 13 the drive is busy for 2.5 cycles: SYNCs 13 and 14 get no
    # answer in their cycle, and 13, 14, 15 come together half-way through 15's.
    # After SYNC 22, 1.5 cycles: 22 is late, 22 and 23 come in 23's cycle.
    stalls = {13: 2.5 * ts_s, 22: 1.5 * ts_s}
    late = {13, 14, 22}
    drive_bus, bus = fd_bus(channel), fd_bus(channel)
    drive = StallingDrive(drive_bus, stalls)

    class Counting:
        r_arm = 0.0
        calls = 0

        def update(self, t_s: float, r: float, n_theta_a: float, w_m: float,
                   n_acc_a: float = 0.0) -> float:
            self.calls += 1
            return 0.01 * self.calls  # a new command every time the law steps

    law = Counting()
    drive.thread.start()
    try:
        master = Master(bus, law, lambda t: 0.0,
                        MasterConfig(node_id=NODE, fd=True, ts_s=ts_s, boot_timeout_s=10.0,
                                     clock=Clock.REALTIME))
        rec = master.run(30 * ts_s)
    finally:
        drive.stop.set()
        drive.thread.join(timeout=5.0)
        bus.shutdown()
        drive_bus.shutdown()
    enable = rec.enable_cycle
    assert enable == 4  # the first TPDO2 says OPERATION ENABLED
    syncs = [enable + 1 + j for j in range(len(rec.late))]  # the SYNC each cycle sent
    assert [s for s, late_ in zip(syncs, rec.late, strict=True) if late_] == sorted(late)
    assert master.late_cycles == len(late)
    used = rec.motor_counts  # cycle j computes on the sample it has at SYNC enable + j
    for j, counts in enumerate(used):
        sync = enable + j
        if sync in late:
            # Held: the last sample stays, the law does not step on it.
            assert counts == used[j - 1], f"cycle {j} took {counts} in a late cycle"
        elif sync in (15, 23):
            # A burst of answers came in this cycle: the newest queued is taken;
            # by arrival alone an older one of the burst may be (never older
            # than the burst).
            assert max(s for s in stalls if s < sync) <= counts <= sync
        else:
            # Never a sample of an earlier SYNC: no backlog of old answers
            # survives the stall (it would delay the feedback for good).
            assert counts == sync, f"cycle {j} used the sample of SYNC {counts}, not {sync}"
    rx = [f for f in rec.frames if f[1] == "rx" and f[2] == cob.tpdo_id(1, NODE)]
    assert len(rx) == drive.tpdo1_sent
    # A burst comes in order: what followed the newest one taken stayed queued
    # past its cycle and was dropped.
    assert master.stale_frames == sum(b - used[b - enable] for b in (15, 23))
    # Held: no RPDO went before the SYNC after a late cycle (the drive keeps the
    # one it latched), the command stayed, and the law stepped only on fresh samples.
    assert law.calls == len(rec.late) - len(late)
    assert [drive.rpdos_before_sync[s + 1] for s in sorted(late)] == [0] * len(late)
    assert all(drive.rpdos_before_sync[s] == 1 for s in syncs if s - 1 not in late)
    for j in range(1, len(rec.tau_cmd_nm)):
        held = enable + j in late
        assert (rec.tau_cmd_nm[j] == rec.tau_cmd_nm[j - 1]) == held, j
