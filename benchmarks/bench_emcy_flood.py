"""EMCY rate under a flood of malformed RPDOs, with and without the EMCY inhibit time.

A drive emulator process (``python -m drive_emulator --clock realtime``) on a
private embedded-bus channel is put in OPERATIONAL and flooded with RPDO1
frames one byte short (each one a PDO length error, EMCY 0x8210), as fast as
the sender can go, for ``--seconds``. Counted at the receiving end: RPDOs
sent, EMCY frames per second, and the number of errors 0x1003 recorded. Run
twice in one go: first with 0x1015 = 0 (no inhibit time: the behaviour
before 0x1015 existed, the same-run baseline), then with the EDS default.

Usage::

    python benchmarks/bench_emcy_flood.py [--seconds 2] [--inhibit 100]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path

sys.path.insert(0, os.fspath(Path(__file__).resolve().parents[1]))

from _machine import cpu_model

from bench.config import BusConfig
from bench.conformance.client import Tester
from bench.conformance.emulator import emulator
from protocols import cob
from protocols.nmt import NmtCommand

NODE = 1


def flood(t: Tester, seconds: float) -> tuple[int, int, float, int]:
    """Short RPDO1s for ``seconds``; (RPDOs sent, EMCY frames seen, time from the
    first to the last EMCY in s, 0x1003:0)."""
    t.nmt(NmtCommand.START)
    t.drain()
    rpdo = cob.rpdo_id(1, NODE)
    sent = 0
    start = time.monotonic()
    end = start + seconds
    while time.monotonic() < end:
        t.send(rpdo, b"\x06")
        sent += 1
        while t.recv(0.0) is not None:  # the tester notes every EMCY it reads
            pass
    t.nmt(NmtCommand.ENTER_PRE_OPERATIONAL)
    # The drive works off its backlog; count until the bus has been quiet a while.
    t0 = time.monotonic()
    while t.collect(0.3, {t.emcy_id}) and time.monotonic() - t0 < 30:
        pass
    seen = [e for e, _ in t.emergencies if e >= start]
    emcys = len(seen)
    span = (max(seen) - min(seen)) if len(seen) > 1 else 0.0
    return sent, emcys, span, t.read_uint(0x1003, 0)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seconds", type=float, default=2.0)
    parser.add_argument("--inhibit", type=int, default=None,
                        help="0x1015 for the second run (100 us units; default: the EDS's)")
    args = parser.parse_args()
    config = BusConfig(interface="hilbench", channel=f"emcyflood{os.getpid()}")
    print(f"CPU: {cpu_model()}, {os.cpu_count()} cores; load average before: "
          f"{' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    with emulator(config, NODE):
        bus = config.open()
        try:
            t = Tester(bus, NODE, fd=config.fd)
            t.reset_node()
            default = t.read_uint(0x1015)
            runs = [("0x1015 = 0 (no inhibit time)", 0),
                    (f"0x1015 = {args.inhibit if args.inhibit is not None else default}"
                     f" ({(args.inhibit if args.inhibit is not None else default) / 10:g} ms)",
                     args.inhibit if args.inhibit is not None else default)]
            for label, inhibit in runs:
                t.reset_node()
                t.write_uint(0x1015, 0, inhibit, 2)
                sent, emcys, span, recorded = flood(t, args.seconds)
                rate = (emcys - 1) / span if span else 0.0
                print(f"{label:30s} {sent / args.seconds:6.0f} bad RPDO/s sent -> {emcys} EMCY "
                      f"in {span:.2f} s: {rate:6.1f} EMCY/s, 0x1003:0 = {recorded}")
        finally:
            bus.shutdown()
    print(f"load average after: {' '.join(f'{x:.2f}' for x in os.getloadavg())}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
