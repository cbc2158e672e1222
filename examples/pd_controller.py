#!/usr/bin/env python3
"""A PD position controller for the hilbench drive, in plain python-can.

It imports nothing from hilbench: it speaks CANopen (CiA 301 + CiA 402) on
whatever python-can bus it is given, as a user's own controller would. Run it
under the bench, which fills in the bus and the reference::

    hilbench run --controller-cmd 'python examples/pd_controller.py'

or by hand against a drive on any bus (``--interface socketcan --channel can0``).
Settings come from the flags, else from the environment the bench sets
(``HILBENCH_CAN_INTERFACE``, ``HILBENCH_CAN_CHANNEL``, ``HILBENCH_CAN_FD``,
``HILBENCH_CAN_BITRATE``, ``HILBENCH_CAN_DATA_BITRATE``, ``HILBENCH_NODE``,
``HILBENCH_REFERENCE``).

The law: torque = Kv * (Kp * (r - theta_m) - omega_m) on the motor side, with
r the arm reference times the gear ratio, theta_m from 0x6064 and omega_m its
backward difference: the Table 4 P-PI of the paper without the integral.
"""

from __future__ import annotations

import argparse
import csv
import math
import os
import struct
import sys
import time

import can

# CiA 301 predefined connection set.
NMT, SYNC = 0x000, 0x080
NMT_START, NMT_RESET_COMM = 0x01, 0x82
# CiA 402 controlwords and the statusword's state bits (mask, value).
SHUTDOWN, SWITCH_ON, ENABLE_OPERATION, DISABLE_VOLTAGE, FAULT_RESET = 0x06, 0x07, 0x0F, 0x00, 0x80
SWITCH_ON_DISABLED = (0x4F, 0x40)
READY_TO_SWITCH_ON = (0x6F, 0x21)
SWITCHED_ON = (0x6F, 0x23)
OPERATION_ENABLED = (0x6F, 0x27)
FAULT = (0x4F, 0x08)
# The drive's units (README "Test your own controller").
MOTOR_COUNTS_PER_REV = 2**17
GEAR_RATIO = 50.0
RATED_TORQUE_NM = 1.27      # 0x6071 / 0x6077 are in per mille of this
MAX_TORQUE_NM = 3.8
TPDO2_EVERY = 4             # TPDO2 (statusword, torque actual) at every 4th SYNC
TS_S = 250e-6
KP_PER_S = 25.1327          # position gain (1/s)
KV_NMS_PER_RAD = 0.0391     # velocity gain (Nm s/rad, motor side)


def is_state(statusword: int, state: tuple[int, int]) -> bool:
    mask, value = state
    return statusword & mask == value


def read_reference(path: str) -> list[tuple[float, float]]:
    """Rows (time since enable in s, arm reference in deg) of the bench's CSV."""
    with open(path, newline="") as f:
        rows = list(csv.reader(f))
    return [(float(t), float(r)) for t, r in rows[1:] if t]


class Drive:
    """The drive's process data over one bus, in lockstep."""

    def __init__(self, bus: can.BusABC, node: int, fd: bool) -> None:
        self.bus, self.node, self.fd = bus, node, fd
        self.syncs = 0          # SYNCs sent since NMT start
        self.motor = self.arm = self.statusword = 0

    def send(self, cob_id: int, data: bytes) -> None:
        self.bus.send(can.Message(arbitration_id=cob_id, data=data, is_extended_id=False,
                                  is_fd=self.fd, bitrate_switch=self.fd))

    def boot(self, timeout_s: float = 20.0) -> None:
        """Reset communication until the boot-up message comes, then start the node."""
        deadline, next_try = time.monotonic() + timeout_s, 0.0
        while time.monotonic() < deadline:
            if time.monotonic() >= next_try:
                self.send(NMT, bytes([NMT_RESET_COMM, self.node]))
                next_try = time.monotonic() + 0.5
            msg = self.bus.recv(timeout=0.1)
            if msg is not None and msg.arbitration_id == 0x700 + self.node \
                    and bytes(msg.data) == b"\x00":
                self.send(NMT, bytes([NMT_START, self.node]))
                return
        raise SystemExit(f"error: no boot-up from node {self.node} within {timeout_s:g} s")

    def cycle(self, controlword: int, torque_per_mille: int, timeout_s: float = 5.0) -> bool:
        """RPDO1 then SYNC; wait for the TPDOs that answer it. False if none came."""
        self.send(0x200 + self.node, struct.pack("<Hh", controlword, torque_per_mille))
        self.send(SYNC, b"")
        self.syncs += 1
        want = {0x180 + self.node} | ({0x280 + self.node} if self.syncs % TPDO2_EVERY == 0
                                      else set())
        deadline = time.monotonic() + timeout_s
        while want:
            msg = self.bus.recv(timeout=max(0.0, deadline - time.monotonic()))
            if msg is None:
                return False
            data = bytes(msg.data)
            if msg.arbitration_id == 0x180 + self.node:
                self.motor, self.arm = struct.unpack("<ii", data[:8])
            elif msg.arbitration_id == 0x280 + self.node:
                self.statusword, _torque_actual = struct.unpack("<Hh", data[:4])
            elif msg.arbitration_id == 0x80 + self.node and data[:2] != b"\x00\x00":
                print(f"EMCY 0x{int.from_bytes(data[:2], 'little'):04X}", file=sys.stderr)
            want.discard(msg.arbitration_id)
        return True


def main() -> int:
    env = os.environ.get
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--interface", default=env("HILBENCH_CAN_INTERFACE", "socketcan"))
    p.add_argument("--channel", default=env("HILBENCH_CAN_CHANNEL", "vcan0"))
    p.add_argument("--fd", type=int, default=int(env("HILBENCH_CAN_FD", "1")))
    p.add_argument("--bitrate", type=int, default=int(env("HILBENCH_CAN_BITRATE", "1000000")))
    p.add_argument("--data-bitrate", type=int,
                   default=int(env("HILBENCH_CAN_DATA_BITRATE", "5000000")))
    p.add_argument("--node", type=int, default=int(env("HILBENCH_NODE", "1")))
    p.add_argument("--reference", default=env("HILBENCH_REFERENCE"),
                   help="CSV time_s,arm_deg (default: $HILBENCH_REFERENCE)")
    args = p.parse_args()
    if not args.reference:
        p.error("no reference: give --reference or set HILBENCH_REFERENCE")
    reference = read_reference(args.reference)
    bus = can.Bus(interface=args.interface, channel=args.channel, fd=bool(args.fd),
                  bitrate=args.bitrate, data_bitrate=args.data_bitrate)
    try:
        return run(Drive(bus, args.node, bool(args.fd)), reference)
    finally:
        bus.shutdown()


def run(drive: Drive, reference: list[tuple[float, float]]) -> int:
    drive.boot()
    # CiA 402 enable: one step per new statusword (every 4th SYNC).
    controlword = SHUTDOWN
    for _ in range(400):
        if not drive.cycle(controlword, 0):
            print("error: the drive stopped answering during enable", file=sys.stderr)
            return 1
        if drive.syncs % TPDO2_EVERY:
            continue
        sw = drive.statusword
        if is_state(sw, FAULT):
            controlword = FAULT_RESET if controlword != FAULT_RESET else DISABLE_VOLTAGE
        elif is_state(sw, SWITCH_ON_DISABLED):
            controlword = SHUTDOWN
        elif is_state(sw, READY_TO_SWITCH_ON):
            controlword = SWITCH_ON
        elif is_state(sw, SWITCHED_ON):
            # The drive enables at the next SYNC, which is t = 0 of the reference.
            break
    else:
        print(f"error: not enabled (statusword 0x{drive.statusword:04X})", file=sys.stderr)
        return 1
    # The enable-operation RPDO goes out with the SYNC at which the drive enables:
    # from here on the samples of SYNC k pair with the reference row k.
    torque = 0
    last_motor: int | None = None
    rad_per_count = 2 * math.pi / MOTOR_COUNTS_PER_REV
    for _t, ref_deg in reference:
        if not drive.cycle(ENABLE_OPERATION, torque):
            break  # the drive ended the run
        theta_m = drive.motor * rad_per_count
        omega_m = 0.0 if last_motor is None else (drive.motor - last_motor) * rad_per_count / TS_S
        last_motor = drive.motor
        r = math.radians(ref_deg) * GEAR_RATIO
        tau = KV_NMS_PER_RAD * (KP_PER_S * (r - theta_m) - omega_m)
        tau = max(-MAX_TORQUE_NM, min(MAX_TORQUE_NM, tau))
        torque = round(1000.0 * tau / RATED_TORQUE_NM)
    return 0


if __name__ == "__main__":
    sys.exit(main())
