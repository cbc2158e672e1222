"""Cycles per second of the two-link drives, against the single-axis drive, in one run.

Measured in this process, without a bus (the reactors' cost alone), each the
median and best of ``--repeat`` runs of ``--cycles``:

1. ``single-axis``: one :class:`DriveNode` on the three-mass arm (CST,
   250 us), an RPDO and a SYNC per cycle -- the baseline;
2. ``two-link plant``: :class:`TwoLinkArm` alone, one cycle of 1 ms (RK4 on
   the sub-steps the electrical part needs);
3. ``two-link drives``: :class:`TwoLinkDrives` (nodes 1 and 2 and the plant),
   two RPDOs and a SYNC per cycle.

The bench loop over the bus (processes, broker, master) is in the
``cycles_per_s`` of a run's ``metrics.json``. The CPU model and the load
(``uptime``) are printed with the figures: on a shared machine they matter.

Usage::

    python benchmarks/bench_two_link.py [--cycles 2000] [--repeat 5]
"""

from __future__ import annotations

import argparse
import os
import statistics
import struct
import time
from collections.abc import Callable

from _machine import cpu_model

from drive_emulator.axis import Axis
from drive_emulator.node import DriveNode
from drive_emulator.plant import arm_params
from drive_emulator.two_link import TwoLinkArm, load_params
from drive_emulator.two_link_node import TwoLinkDrives
from protocols import cob, nmt
from protocols.nmt import NmtCommand


def _enable(on_frame: Callable[[int, bytes], object], nodes: tuple[int, ...]) -> None:
    on_frame(cob.NMT_ID, nmt.encode_command(NmtCommand.START, 0))
    for cw in (0x06, 0x07, 0x0F):
        for n in nodes:
            on_frame(cob.rpdo_id(1, n), struct.pack("<Hh", cw, 0))
        on_frame(cob.SYNC_ID, b"")


def single_axis(cycles: int) -> float:
    node = DriveNode(1, Axis(arm_params()), record=False)
    node.boot()
    _enable(node.on_frame, (1,))
    rpdo = (cob.rpdo_id(1, 1), struct.pack("<Hh", 0x0F, 100))
    t = time.perf_counter()
    for _ in range(cycles):
        node.on_frame(*rpdo)
        node.on_frame(cob.SYNC_ID, b"")
    return cycles / (time.perf_counter() - t)


def two_link_plant(cycles: int) -> float:
    arm = TwoLinkArm(load_params(), 1e-3)
    t = time.perf_counter()
    for _ in range(cycles):
        arm.cycle((20.0, 10.0))
    return cycles / (time.perf_counter() - t)


def two_link_drives(cycles: int) -> float:
    drives = TwoLinkDrives(load_params(), record=False)
    drives.boot()
    _enable(drives.on_frame, (1, 2))
    frames = [(cob.rpdo_id(1, n), struct.pack("<Hh", 0x0F, 2000)) for n in (1, 2)]
    t = time.perf_counter()
    for _ in range(cycles):
        for f in frames:
            drives.on_frame(*f)
        drives.on_frame(cob.SYNC_ID, b"")
    return cycles / (time.perf_counter() - t)


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--cycles", type=int, default=2000)
    p.add_argument("--repeat", type=int, default=5)
    args = p.parse_args()
    print(f"CPU: {cpu_model()} ({os.cpu_count()} cores); load before: {os.getloadavg()}")
    for name, fn in (("single-axis drive (baseline)", single_axis),
                     ("two-link plant", two_link_plant),
                     ("two-link drives (2 nodes + plant)", two_link_drives)):
        rates = [fn(args.cycles) for _ in range(args.repeat)]
        print(f"{name:36} median {statistics.median(rates):8.0f} cycles/s, "
              f"best {max(rates):8.0f}")
    print(f"load after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
