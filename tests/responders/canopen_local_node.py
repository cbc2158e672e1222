#!/usr/bin/env python3
"""A CANopen device built on the canopen library's ``LocalNode``, loaded with an EDS.

It imports nothing from hilbench: the library's object dictionary, SDO
server, NMT slave, heartbeat producer, PDO maps and EMCY producer, plus the
glue a device needs that ``LocalNode`` leaves to its user, all of it on
python-can's bus (``can.Bus(interface=..., channel=...)``):

- boot-up: at start, and after NMT *reset node* / *reset communication*
  (``LocalNode`` changes its state on a reset but never boots again), each
  through the library's own ``NmtSlave.send_command``, which sends the boot-up
  and starts the heartbeat per 0x1017 on INITIALISING -> PRE-OPERATIONAL;
- the resets restore the power-on values (the EDS defaults): reset node all
  of them, reset communication those of 0x1000-0x1FFF;
- STOPPED answers no SDO and sends no PDO;
- PDOs only in OPERATIONAL, with the library's ``PdoMap`` classes read from
  the dictionary (``tpdo.read()`` / ``rpdo.read()``): a TPDO of transmission
  type 1-240 is sent at every n-th SYNC with the values of the mapped objects
  at that SYNC; an RPDO is written into the dictionary on reception (type
  254 / 255) or at the next SYNC (0-240); an RPDO of the wrong length gives
  EMCY 0x8210 with the error register (0x1001) bits 0 and 4 set;
- the SYNC COB-ID 0x1005 is followed when it changes.

Everything else is the library's as it is (which SDO abort codes it sends,
what it accepts), which is what the conformance suite judges. Runs until
SIGTERM / SIGINT, or until its parent process is gone (it polls the parent's
pid, so it never outlives the program that started it)::

    python tests/responders/canopen_local_node.py --interface socketcan \\
        --channel vcan0 --node 5 --eds tests/responders/io_device.eds
"""

from __future__ import annotations

import argparse
import contextlib
import logging
import os
import signal
import struct
import sys
import threading
from pathlib import Path
from typing import Any

import canopen
from canopen.sdo import SdoAbortedError

EDS = Path(__file__).with_name("io_device.eds")
NMT_START, NMT_STOP, NMT_PRE_OP, NMT_RESET_NODE, NMT_RESET_COMM = 0x01, 0x02, 0x80, 0x81, 0x82
OPERATIONAL, STOPPED = 5, 4
EMCY_PDO_LENGTH = 0x8210
ERR_GENERIC, ERR_COMMUNICATION = 0x01, 0x10


class Device:
    """A ``LocalNode`` with the glue of a device around it."""

    def __init__(self, network: canopen.Network, node_id: int, eds: Path) -> None:
        self.network = network
        self.node = canopen.LocalNode(node_id, str(eds))
        network.add_node(self.node)
        self.lock = threading.RLock()
        self.sync_cob_id = 0x080
        self.sync_count: dict[int, int] = {}   # TPDO number -> SYNCs since its last send
        self.pending: dict[int, bytes] = {}     # RPDO number -> data latched for the next SYNC
        self.pdo_dirty = True
        # Between the library's SDO server and the bus: no SDO in STOPPED.
        network.unsubscribe(self.node.sdo.rx_cobid, self.node.sdo.on_request)
        network.subscribe(self.node.sdo.rx_cobid, self._on_sdo)
        # After the library's own NMT handler (subscribed first) has set the state.
        network.subscribe(0x000, self._on_nmt)
        network.subscribe(self.sync_cob_id, self._on_sync)
        self.node.add_write_callback(self._on_write)

    # -- NMT -------------------------------------------------------------
    def boot(self) -> None:
        """INITIALISING (boot-up message) then PRE-OPERATIONAL (heartbeat per 0x1017)."""
        with self.lock:
            self._stop_pdos()
            self.node.nmt.send_command(NMT_RESET_NODE)
            self.node.nmt.send_command(NMT_PRE_OP)

    def _on_nmt(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if len(data) != 2 or data[1] not in (0, self.node.id):
            return
        command = data[0]
        with self.lock:
            if command == NMT_RESET_NODE:
                self.node.data_store.clear()
            elif command == NMT_RESET_COMM:
                for index in [i for i in self.node.data_store if 0x1000 <= i <= 0x1FFF]:
                    del self.node.data_store[index]
            if command in (NMT_RESET_NODE, NMT_RESET_COMM):
                self._follow_sync_cob_id()
                self.boot()
            elif command == NMT_START:
                self.pdo_dirty = True
                self._refresh_pdos()
            elif command in (NMT_STOP, NMT_PRE_OP):
                self._stop_pdos()

    def _on_sdo(self, can_id: int, data: bytearray, timestamp: float) -> None:
        if self.node.nmt._state == STOPPED:
            return
        with self.lock:
            self.node.sdo.on_request(can_id, data, timestamp)

    def _on_write(self, index: int, subindex: int, od: Any, data: bytes) -> None:
        # Called before the library stores the value: act on it after the store.
        if 0x1400 <= index <= 0x1BFF:
            self.pdo_dirty = True
        if index == 0x1005:
            threading.Timer(0.0, self._follow_sync_cob_id).start()

    def _follow_sync_cob_id(self) -> None:
        with self.lock:
            cob_id = self.node.sdo[0x1005].raw & 0x7FF
            if cob_id != self.sync_cob_id:
                self.network.unsubscribe(self.sync_cob_id, self._on_sync)
                self.sync_cob_id = cob_id
                self.network.subscribe(cob_id, self._on_sync)

    # -- PDO -------------------------------------------------------------
    def _stop_pdos(self) -> None:
        for m in self.node.rpdo.map.values():
            if m.enabled and m.cob_id:
                self.network.unsubscribe(m.cob_id)
        for m in self.node.rpdo.map.values():
            m.enabled = False
        self.pending.clear()
        self.sync_count.clear()
        self.pdo_dirty = True

    def _refresh_pdos(self) -> None:
        """Re-read the PDO configuration from the dictionary (after a change)."""
        if not self.pdo_dirty or self.node.nmt._state != OPERATIONAL:
            return
        self._stop_pdos()
        self.pdo_dirty = False
        for m in self.node.tpdo.map.values():
            try:
                m.read()
            except (SdoAbortedError, KeyError):
                m.enabled = False
        for number, m in self.node.rpdo.map.items():
            try:
                m.read()   # subscribes the PdoMap's own on_message if valid
            except (SdoAbortedError, KeyError):
                m.enabled = False
                continue
            if m.enabled:
                # Beside the PdoMap's own on_message, which keeps the last frame in m.data.
                self.network.subscribe(m.cob_id, self._rpdo_handler(number, m))

    def _rpdo_handler(self, number: int, m: canopen.pdo.PdoMap) -> Any:
        def on_rpdo(can_id: int, data: bytearray, timestamp: float) -> None:
            with self.lock:
                if self.node.nmt._state != OPERATIONAL:
                    return
                if 8 * len(data) != m.length:   # m.length: the mapped bits
                    self._emcy(EMCY_PDO_LENGTH, ERR_GENERIC | ERR_COMMUNICATION)
                    return
                if m.trans_type is not None and m.trans_type <= 240:
                    self.pending[number] = bytes(data)
                else:
                    self._apply_rpdo(m, bytes(data))
        return on_rpdo

    def _apply_rpdo(self, m: canopen.pdo.PdoMap, data: bytes) -> None:
        m.data = bytearray(data)
        for var in m.map:
            with contextlib.suppress(SdoAbortedError):   # a PDO cannot answer with an abort
                self.node.set_data(var.index, var.subindex, var.get_data(), check_writable=True)

    def _on_sync(self, can_id: int, data: bytearray, timestamp: float) -> None:
        with self.lock:
            if self.node.nmt._state != OPERATIONAL:
                return
            self._refresh_pdos()
            for number, payload in sorted(self.pending.items()):
                self._apply_rpdo(self.node.rpdo.map[number], payload)
            self.pending.clear()
            for number, m in self.node.tpdo.map.items():
                if not m.enabled or m.trans_type is None or not 1 <= m.trans_type <= 240:
                    continue
                count = self.sync_count.get(number, 0) + 1
                if count < m.trans_type:
                    self.sync_count[number] = count
                    continue
                self.sync_count[number] = 0
                for var in m.map:
                    var.set_data(self.node.get_data(var.index, var.subindex))
                m.transmit()

    # -- EMCY ------------------------------------------------------------
    def _emcy(self, code: int, register_bits: int) -> None:
        register = self.node.sdo[0x1001].raw | register_bits
        self.node.data_store.setdefault(0x1001, {})[0] = struct.pack("<B", register)
        self.node.emcy.send(code, register)


def main(argv: list[str] | None = None) -> int:
    env = os.environ.get
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--interface", default=env("HILBENCH_CAN_INTERFACE", "socketcan"))
    p.add_argument("--channel", default=env("HILBENCH_CAN_CHANNEL", "vcan0"))
    p.add_argument("--bitrate", type=int, default=int(env("HILBENCH_CAN_BITRATE", "1000000")))
    p.add_argument("--node", type=int, default=5, help="node id (default: %(default)s)")
    p.add_argument("--eds", type=Path, default=EDS, help="the EDS (default: io_device.eds)")
    p.add_argument("--parent-pid", type=int, default=os.getppid(),
                   help="exit when this process is gone (default: the parent)")
    args = p.parse_args(argv)
    if not 1 <= args.node <= 127:
        p.error(f"node id {args.node} outside 1..127")
    if not args.eds.is_file():
        p.error(f"no EDS at {args.eds}")
    logging.basicConfig(level=logging.WARNING, stream=sys.stderr)

    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    signal.signal(signal.SIGINT, lambda *_: stop.set())
    network = canopen.Network()
    network.connect(interface=args.interface, channel=args.channel, bitrate=args.bitrate)
    try:
        device = Device(network, args.node, args.eds)
        device.boot()
        print(f"canopen LocalNode {canopen.__version__}: node {args.node} on "
              f"{args.interface}:{args.channel}", file=sys.stderr, flush=True)
        while not stop.wait(0.2):
            if os.getppid() != args.parent_pid:
                break
    finally:
        network.disconnect()
    return 0


if __name__ == "__main__":
    sys.exit(main())
