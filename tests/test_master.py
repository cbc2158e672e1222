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
