"""The canopen library as an independent client of the emulator, over real processes.

The drive emulator runs as its own process (``--clock realtime``, as any
CANopen tool expects of a drive) on a private embedded-bus channel; this
process talks to it only through ``canopen.Network.connect(interface=
"hilbench")``: canopen's SDO client, its PDO configuration, its CiA 402
state machine with its own default timeouts.
"""

from __future__ import annotations

import logging
import os
import threading
import time
from collections.abc import Iterator

import canopen
import pytest
from canopen.profiles.p402 import BaseNode402

from bench.config import BusConfig
from bench.conformance.emulator import emulator
from protocols.od import EDS_PATH

NODE = 5


@pytest.fixture(scope="module")
def channel(tmp_path_factory: pytest.TempPathFactory) -> Iterator[str]:
    name = f"canopen{os.getpid()}"
    log = tmp_path_factory.mktemp("canopen") / "drive.log"
    with emulator(BusConfig(channel=name), NODE, log_path=log):
        yield name


@pytest.fixture
def network(channel: str) -> Iterator[canopen.Network]:
    net = canopen.Network()
    # The bench's default bus is CAN FD: canopen opens it so through python-can
    # and sends classic frames on it, as a classic CANopen tool on an FD bus does.
    net.connect(interface="hilbench", channel=channel, fd=True)
    try:
        yield net
    finally:
        net.sync.stop()
        net.disconnect()


def reset(node: canopen.RemoteNode) -> None:
    """Reset the node and wait for its boot-up (canopen's own NMT API).

    The callback is in place before the command: the emulator boots faster
    than ``wait_for_bootup`` would start listening.
    """
    booted = threading.Event()

    def on_heartbeat(state: int) -> None:
        if state == 0:
            booted.set()

    node.nmt.add_heartbeat_callback(on_heartbeat)
    node.nmt.state = "RESET"
    assert booted.wait(5.0), "no boot-up after NMT reset"
    node.nmt.wait_for_heartbeat(2.0)
    assert node.nmt.state == "PRE-OPERATIONAL"


def test_remote_node_reads_and_writes_by_sdo(network: canopen.Network) -> None:
    node = network.add_node(NODE, str(EDS_PATH))
    reset(node)
    assert node.sdo[0x1000].raw == 0x00020192
    assert node.sdo["Manufacturer device name"].raw == "hilbench CiA 402 servo drive emulator"
    assert node.sdo["Identity object"]["Vendor-ID"].raw == 0x48494C42
    assert node.sdo[0x2010][2].raw == pytest.approx(0.0391, rel=1e-6)  # Table 4 Kvp
    # Writes, read back through canopen's own typing of the EDS.
    node.sdo["Producer heartbeat time"].raw = 250
    assert node.sdo[0x1017].raw == 250
    node.sdo["Load case"].raw = 2  # 10 kg: allowed while the power stage is off
    assert node.sdo[0x2000].raw == 2
    node.sdo[0x2021].raw = "a string written by canopen, segmented"
    assert node.sdo[0x2021].raw == "a string written by canopen, segmented"
    with pytest.raises(canopen.SdoAbortedError) as err:
        node.sdo[0x1000].raw = 1
    assert err.value.code == 0x06010002
    with pytest.raises(canopen.SdoAbortedError) as err:
        node.sdo[0x6072].raw = 3001
    assert err.value.code == 0x06090031
    reset(node)  # reset node restores the power-on values
    assert node.sdo[0x2000].raw == 0 and node.sdo[0x1017].raw == 100


def test_remote_node_reconfigures_and_receives_pdos(network: canopen.Network) -> None:
    node = network.add_node(NODE, str(EDS_PATH))
    reset(node)
    node.tpdo.read()
    node.rpdo.read()
    assert [v.index for v in node.tpdo[1].map] == [0x6064, 0x60E4]
    # TPDO1: statusword + mode display, every SYNC; TPDO3 (disabled by
    # default): velocity actual, event-driven every 20 ms. canopen's save()
    # follows the CiA 301 procedure the node insists on.
    node.tpdo[1].clear()
    node.tpdo[1].add_variable(0x6041)
    node.tpdo[1].add_variable(0x6061)
    node.tpdo[1].trans_type = 1
    node.tpdo[3].clear()
    node.tpdo[3].add_variable(0x606C)
    node.tpdo[3].trans_type = 255
    node.tpdo[3].event_timer = 20
    node.tpdo[3].enabled = True
    node.tpdo.save()
    node.nmt.state = "OPERATIONAL"
    network.sync.transmit()
    assert node.tpdo[1].wait_for_reception(1.0) is not None
    assert node.tpdo[1]["Statusword"].raw & 0x4F == 0x40  # SWITCH ON DISABLED
    assert node.tpdo[1][0x6061].raw == 10
    assert len(node.tpdo[1].data) == 3
    assert node.tpdo[3].wait_for_reception(1.0) is not None  # no SYNC needed
    assert node.tpdo[3][0x606C].raw == 0
    # The new mapping survives until reset; reading it back gives what was saved.
    node.nmt.state = "PRE-OPERATIONAL"
    node.tpdo.read()
    assert [v.index for v in node.tpdo[1].map] == [0x6041, 0x6061]
    assert node.tpdo[3].enabled and node.tpdo[3].event_timer == 20
    reset(node)
    node.tpdo.read()
    assert [v.index for v in node.tpdo[1].map] == [0x6064, 0x60E4]


@pytest.fixture
def drive(network: canopen.Network) -> Iterator[BaseNode402]:
    node = BaseNode402(NODE, str(EDS_PATH))
    network.add_node(node)
    reset(node)
    try:
        yield node
    finally:
        node.pdo.stop()


def test_base_node_402_enables_and_switches_modes(
    drive: BaseNode402, network: canopen.Network, caplog: pytest.LogCaptureFixture
) -> None:
    # Mode display in a TPDO, so that canopen confirms mode switches from
    # PDOs rather than SDO polling.
    drive.tpdo.read()
    drive.tpdo[3].clear()
    drive.tpdo[3].add_variable(0x6061)
    drive.tpdo[3].trans_type = 1
    drive.tpdo[3].enabled = True
    drive.tpdo.save()
    drive.setup_402_state_machine()  # reads the PDO configuration by SDO
    drive.nmt.state = "OPERATIONAL"
    network.sync.start(0.01)
    drive.rpdo[1].start(0.01)  # controlword + target torque, cyclic
    assert drive.check_statusword() & 0x4F == 0x40
    assert drive.state == "SWITCH ON DISABLED"
    start = time.monotonic()
    drive.state = "OPERATION ENABLED"  # canopen walks 2, 3, 4 in its own timeouts
    assert drive.state == "OPERATION ENABLED"
    assert time.monotonic() - start < BaseNode402.TIMEOUT_SWITCH_STATE_FINAL
    with caplog.at_level(logging.WARNING, logger="canopen"):
        for mode in ("CYCLIC SYNCHRONOUS VELOCITY", "CYCLIC SYNCHRONOUS POSITION",
                     "CYCLIC SYNCHRONOUS TORQUE"):
            drive.op_mode = mode  # canopen swallows a timeout as a warning...
            assert drive.op_mode == mode  # ... so check it took
    assert not [r for r in caplog.records if "Timeout" in r.getMessage()]
    drive.check_statusword()
    assert drive.state == "OPERATION ENABLED"
    drive.state = "SWITCH ON DISABLED"
    assert drive.state == "SWITCH ON DISABLED"


def test_base_node_402_sees_emcy_and_resets_the_fault(
    drive: BaseNode402, network: canopen.Network
) -> None:
    drive.setup_402_state_machine()
    drive.nmt.state = "OPERATIONAL"
    network.sync.start(0.01)
    # Heartbeat consumer on a master (node 0x7F) that beats once, then dies.
    drive.sdo[0x1016][1].raw = 0x7F << 16 | 50
    drive.emcy.reset()
    network.send_message(0x77F, bytes([0x05]))
    error = drive.emcy.wait(0x8130, timeout=2.0)
    assert error is not None and error.register & 0x10
    deadline = time.monotonic() + 1.0
    while not drive.is_faulted() and time.monotonic() < deadline:
        drive.check_statusword()
    assert drive.state == "FAULT"
    assert drive.sdo[0x1001].raw == error.register
    assert drive.sdo[0x1003][1].raw & 0xFFFF == 0x8130
    drive.sdo[0x1016][1].raw = 0
    # Fault reset by canopen's own sequence (transition 15, then on to enabled).
    drive.rpdo[1].start(0.01)
    drive.state = "SWITCH ON DISABLED"
    assert drive.state == "SWITCH ON DISABLED"
    assert drive.emcy.active == []  # the node sent EMCY 0x0000 (error reset)
    assert drive.sdo[0x1001].raw == 0
