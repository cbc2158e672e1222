"""Lockstep loop speed over the embedded bus, against a raw python-can ping-pong.

Figures, all measured in the same run on the same bus:

* **raw**: two processes doing nothing but the bench's frame pattern with
  python-can: A sends RPDO1 (4 bytes) + SYNC, B answers with TPDO1 (8 bytes) +
  TPDO2 (4 bytes). This is the floor the bus and python-can set (the bench
  itself now sends TPDO2 at every 4th SYNC only, so it moves fewer frames).
* **bench**: the real thing, ``drive_emulator`` and ``bench.controller`` as
  separate processes (plant integration, CiA 402, control law, per-cycle
  records), exactly as ``hilbench run`` starts them, without telemetry
  (``hilbench run --no-telemetry``): the loop itself.
* **bench + telemetry**: the same with the Zenoh publishers and the recorder
  process, as ``hilbench run`` does by default.

Printed: cycles/s, simulated seconds per wall second at Ts = 250 us, and
bench / raw (the share of the raw rate the bench keeps; 1 - it is the bench's
own overhead). Target: bench >= 2x real time (8,000 cycles/s).

Usage: python benchmarks/bench_lockstep.py [--cycles N] [--repeat K]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

import can

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.config import BusConfig  # noqa: E402
from bench.embedded_bus import BrokerConfig, BrokerProcess  # noqa: E402
from bench.records import load_record  # noqa: E402
from bench.runner import RecordingPlan, Scenario, execute  # noqa: E402

TS_S = 250e-6


def _responder(channel: str, cycles: int, ready: mp.synchronize.Event) -> None:
    bus = can.Bus(interface="hilbench", channel=channel)
    tpdo1 = can.Message(arbitration_id=0x181, data=bytes(8), is_extended_id=False)
    tpdo2 = can.Message(arbitration_id=0x281, data=bytes(4), is_extended_id=False)
    ready.set()
    seen = 0
    while seen < cycles:
        msg = bus.recv(timeout=10)
        if msg is None:
            break
        if msg.arbitration_id == 0x080:
            bus.send(tpdo1)
            bus.send(tpdo2)
            seen += 1
    bus.shutdown()


def raw_cycles_per_s(channel: str, cycles: int) -> float:
    """The 4-frame cycle with bare python-can, in cycles per second."""
    ctx = mp.get_context("spawn")
    ready = ctx.Event()
    child = ctx.Process(target=_responder, args=(channel, cycles + 200, ready))
    child.start()
    bus = can.Bus(interface="hilbench", channel=channel)
    ready.wait(10)
    rpdo = can.Message(arbitration_id=0x201, data=bytes(4), is_extended_id=False)
    sync = can.Message(arbitration_id=0x080, is_extended_id=False)

    def one() -> None:
        bus.send(rpdo)
        bus.send(sync)
        got = 0
        while got < 2:
            if bus.recv(timeout=10) is None:
                raise TimeoutError("responder silent")
            got += 1

    for _ in range(200):  # warm-up
        one()
    t0 = time.perf_counter()
    for _ in range(cycles):
        one()
    dt = time.perf_counter() - t0
    bus.shutdown()
    child.join(10)
    return cycles / dt


def bench_cycles_per_s(channel: str, cycles: int, workdir: Path, telemetry: bool) -> float:
    """The real drive + controller processes, in control cycles per second."""
    # Classic CAN like the raw ping-pong and the broker above, so that the figures
    # stay comparable with earlier runs; lockstep speed does not depend on wire time.
    bus = BusConfig(channel=channel, fd=False)
    out = workdir / f"run-{time.monotonic_ns()}"
    execute(Scenario(duration_s=cycles * TS_S), bus, out,
            recording=RecordingPlan(telemetry=telemetry, recorder=telemetry))
    with load_record(out / "controller.rec") as ctrl:
        return float(len(ctrl["time_s"]) / float(ctrl["loop_wall_s"]))


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print its figures."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cycles", type=int, default=20_000, help="cycles per measurement")
    p.add_argument("--repeat", type=int, default=3, help="measurements of each (median kept)")
    args = p.parse_args(argv)
    channel = f"benchlock{os.getpid()}"
    raw, bench, tele = [], [], []
    with tempfile.TemporaryDirectory() as tmp, BrokerProcess(BrokerConfig(channel=channel)):
        for _ in range(args.repeat):
            # Interleaved, so drift of the machine hits all alike.
            raw.append(raw_cycles_per_s(channel, args.cycles))
            bench.append(bench_cycles_per_s(channel, args.cycles, Path(tmp), False))
            tele.append(bench_cycles_per_s(channel, args.cycles, Path(tmp), True))
    r, b, t = statistics.median(raw), statistics.median(bench), statistics.median(tele)
    print(f"raw python-can 4-frame cycle : {r:8.0f} cycles/s  ({r * TS_S:.2f} x real time)")
    print(f"bench lockstep loop          : {b:8.0f} cycles/s  ({b * TS_S:.2f} x real time)")
    print(f"bench + telemetry + recorder : {t:8.0f} cycles/s  ({t * TS_S:.2f} x real time)")
    print(f"bench / raw                  : {b / r:8.2f}")
    print(f"bench+telemetry / raw        : {t / r:8.2f}")
    print(f"target 8000 cycles/s (loop)  : {'met' if b >= 8000 else 'NOT met'}")
    print(f"(median of {args.repeat}; raw {[round(x) for x in raw]}, "
          f"bench {[round(x) for x in bench]}, with telemetry {[round(x) for x in tele]})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
