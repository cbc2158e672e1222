"""A master that breaks the contract on purpose, in plain python-can (no hilbench imports).

``bad_master.py MODE``: ``no_nmt`` sends SYNC without ever starting the node,
``no_enable`` starts it but never enables, ``hang`` stops answering mid-run
(and writes its pid to ``$HILBENCH_OUT/master.pid``), ``abuse`` puts 20
extra frames on the bus every cycle and an RPDO1 one byte long now and then.
The bus and the reference come from the environment the bench sets; the
lockstep cycle is the example controller's.
"""

from __future__ import annotations

import os
import sys
import time
from pathlib import Path

import can

sys.path.insert(0, str(Path(__file__).resolve().parents[2] / "examples"))
from pd_controller import (
    ENABLE_OPERATION,
    SHUTDOWN,
    SWITCH_ON,
    SWITCHED_ON,
    SYNC,
    Drive,
    is_state,
    read_reference,
)


def main(mode: str) -> int:
    env = os.environ
    fd = env["HILBENCH_CAN_FD"] == "1"
    bus = can.Bus(interface=env["HILBENCH_CAN_INTERFACE"], channel=env["HILBENCH_CAN_CHANNEL"],
                  fd=fd)
    drive = Drive(bus, int(env["HILBENCH_NODE"]), fd)
    rows = read_reference(env["HILBENCH_REFERENCE"])
    try:
        if mode == "no_nmt":
            for _ in range(40):
                drive.send(SYNC, b"")
                time.sleep(0.002)
            return 0
        drive.boot()
        if mode == "no_enable":
            for _ in range(200):
                drive.cycle(0, 0)
            return 0
        controlword = SHUTDOWN
        while not is_state(drive.statusword, SWITCHED_ON):
            drive.cycle(controlword, 0)
            controlword = SWITCH_ON if drive.statusword & 0x6F == 0x21 else SHUTDOWN
        for k in range(len(rows)):
            if mode == "hang" and k == 100:
                (Path(env["HILBENCH_OUT"]) / "master.pid").write_text(str(os.getpid()))
                time.sleep(600)
            if mode == "abuse":
                for i in range(20):
                    drive.send(0x7E0, bytes([i]))
            if mode == "abuse" and k % 50 == 10:
                drive.send(0x200 + drive.node, b"\x0f")
            if not drive.cycle(ENABLE_OPERATION, 0):
                break
        return 0
    finally:
        bus.shutdown()


if __name__ == "__main__":
    sys.exit(main(sys.argv[1]))
