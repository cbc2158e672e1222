"""CPU cost of the embedded bus's per-cycle calls in one process, old way against new.

On a machine loaded by other work the rates and even the CPU per cycle of
whole runs (``bench_lockstep.py``) spread by tens of percent from run to run,
so a change worth a few microseconds per cycle cannot be seen there. This
measures the calls themselves, interleaved in one process, in this thread's CPU
time (``time.thread_time``):

* **send, messages**: what the drive and the master did per burst: build
  ``can.Message`` objects, ``send_batch`` them (2 frames, like RPDO1 + SYNC);
* **send, frames**: ``send_frames`` of the same ``(cob_id, data)`` pairs;
* **recv, changing timeout**: a receive whose timeout shrinks a little every
  call (a master waiting for "what is left of the cycle"), a frame already
  waiting each time, with the kernel timeout re-set on every change (the old
  way, forced) and kept (the new way).

A second bus of the same broker drains what is sent; both belong to this process.

Usage: python benchmarks/bench_bus_hotpath.py [--calls N] [--repeat K]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import can

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.embedded_bus import BrokerConfig, BrokerProcess  # noqa: E402
from bench.embedded_bus.interface import EmbeddedBus  # noqa: E402

FRAMES = [(0x201, bytes(4)), (0x080, b"")]


def _cpu_us(fn: Callable[[], None], calls: int) -> float:
    t0 = time.thread_time()
    for _ in range(calls):
        fn()
    return (time.thread_time() - t0) * 1e6 / calls


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print its figures."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--calls", type=int, default=20_000, help="calls per measurement")
    p.add_argument("--repeat", type=int, default=5, help="measurements of each (median kept)")
    args = p.parse_args(argv)
    rt = tempfile.mkdtemp(prefix="hbh-")
    ch = f"hot{os.getpid()}"
    with BrokerProcess(BrokerConfig(channel=ch, runtime_dir=rt, data_bitrate=5_000_000)):
        tx = EmbeddedBus(channel=ch, runtime_dir=rt, autostart=False, fd=True)
        rx = EmbeddedBus(channel=ch, runtime_dir=rt, autostart=False, fd=True)
        stop = threading.Event()

        def drain() -> None:
            while not stop.is_set():
                rx.recv(0.05)

        drainer = threading.Thread(target=drain, daemon=True)
        drainer.start()

        def old_send() -> None:
            tx.send_batch([can.Message(arbitration_id=c, data=d, is_extended_id=False,
                                       is_fd=True, bitrate_switch=True) for c, d in FRAMES])

        def new_send() -> None:
            tx.send_frames(FRAMES, True)

        figures: dict[str, list[float]] = {"send, messages": [], "send, frames": [],
                                           "recv, timeout re-set": [], "recv, timeout kept": []}
        for _ in range(args.repeat):
            figures["send, messages"].append(_cpu_us(old_send, args.calls))
            figures["send, frames"].append(_cpu_us(new_send, args.calls))
        stop.set()
        drainer.join()
        # Receives with a frame waiting each time: a loopback bus of our own.
        me = EmbeddedBus(channel=ch, runtime_dir=rt, autostart=False, receive_own_messages=True)
        ping = can.Message(arbitration_id=0x181, data=bytes(8), is_extended_id=False)
        left = [0.5]

        def recv_once(force: bool) -> None:
            me.send(ping)
            left[0] = left[0] - 1e-6 if left[0] > 0.3 else 0.5
            if force:
                me._rcvtimeo = None  # what every changed timeout did before
            if me.recv(left[0]) is None:
                raise TimeoutError("own frame did not come back")

        for _ in range(args.repeat):
            figures["recv, timeout re-set"].append(
                _cpu_us(lambda: recv_once(True), args.calls // 4))
            figures["recv, timeout kept"].append(
                _cpu_us(lambda: recv_once(False), args.calls // 4))
        for bus in (tx, rx, me):
            bus.shutdown()
    print(f"load: {os.getloadavg()}")
    for name, xs in figures.items():
        print(f"{name:22s}: {statistics.median(xs):6.2f} us CPU per call median"
              f" ({', '.join(f'{x:.2f}' for x in xs)})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
