"""The embedded bus's data paths, socket and ring (Python and C core), in a bare ping-pong.

Two processes: A sends RPDO1 + SYNC with one ``send_frames`` and reads the two
answers, B answers each SYNC with TPDO1 + TPDO2 in one ``send_frames``. Per path -- the
broker's sockets, the ring with both sides on the pure-Python core
(``ring-py``), the ring with both on the compiled core (``ring-c``) --
(interleaved, ``--repeat`` times): wall time per cycle, and the CPU per cycle of
each side's thread, split into user and system time for A. The CPU model and
``uptime`` go with the figures: on a shared machine they say how loaded it was.

Usage: python benchmarks/bench_bus_paths.py [--cycles N] [--repeat K]
"""

from __future__ import annotations

import argparse
import multiprocessing as mp
import os
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import can

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _machine import cpu_model  # noqa: E402

from bench.embedded_bus import BrokerConfig, BrokerProcess  # noqa: E402
from bench.embedded_bus.ring import ENV_CORE, load_core  # noqa: E402

WARMUP = 200


def _responder(channel: str, cycles: int, ready: Any, out: Any) -> None:
    bus = can.Bus(interface="hilbench", channel=channel)
    ready.set()
    t0 = 0.0
    for i in range(cycles):
        while True:
            msg = bus.recv(10)
            if msg is None:
                bus.shutdown()
                return
            if msg.arbitration_id == 0x080:
                break
        if i == WARMUP:
            t0 = time.thread_time()
        bus.send_frames([(0x181, bytes(8)), (0x281, bytes(4))])  # type: ignore[attr-defined]
    out.put((time.thread_time() - t0) / (cycles - WARMUP) * 1e6)
    bus.shutdown()


def one(path: str, cycles: int) -> dict[str, float]:
    """One ping-pong on ``path``: wall, CPU (A user / system, B) per cycle in us."""
    ctx = mp.get_context("spawn")
    channel = f"bpath{os.getpid()}{path}"
    core = {"ring-py": "python", "ring-c": "c"}.get(path)
    if core is None:
        os.environ.pop(ENV_CORE, None)
    else:
        os.environ[ENV_CORE] = core  # both sides: the responder inherits it
    with BrokerProcess(BrokerConfig(channel=channel, data_path=path.split("-")[0])):
        ready, out = ctx.Event(), ctx.Queue()
        peer = ctx.Process(target=_responder, args=(channel, cycles, ready, out))
        peer.start()
        bus = can.Bus(interface="hilbench", channel=channel)
        if core is not None:
            assert bus.ring_core == core  # type: ignore[attr-defined]
        if not ready.wait(300):
            raise TimeoutError("responder did not start")
        for i in range(cycles):
            if i == WARMUP:
                t0, w0, o0 = time.thread_time(), time.perf_counter(), os.times()
            bus.send_frames([(0x201, bytes(4)), (0x080, b"")])  # type: ignore[attr-defined]
            for _ in range(2):
                if bus.recv(10) is None:
                    raise TimeoutError("responder silent")
        n = cycles - WARMUP
        o1 = os.times()
        row = {"wall_us": (time.perf_counter() - w0) / n * 1e6,
               "a_cpu_us": (time.thread_time() - t0) / n * 1e6,
               "a_user_us": (o1.user - o0.user) / n * 1e6,
               "a_sys_us": (o1.system - o0.system) / n * 1e6,
               "b_cpu_us": float(out.get(timeout=60))}
        peer.join(30)
        bus.shutdown()
    return row


def main(argv: list[str] | None = None) -> int:
    """Run the ping-pong on both paths and print the figures."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cycles", type=int, default=5000, help="cycles per measurement")
    p.add_argument("--repeat", type=int, default=2, help="measurements per path")
    p.add_argument("--paths", default="socket,ring-py,ring-c",
                   help="comma separated, of socket, ring-py, ring-c (default all three)")
    args = p.parse_args(argv)
    paths = [x.strip() for x in args.paths.split(",") if x.strip()]
    if not paths or any(x not in ("socket", "ring-py", "ring-c") for x in paths):
        p.error(f"--paths {args.paths!r}: use some of socket, ring-py, ring-c")
    if "ring-c" in paths and load_core() is None:
        p.error("--paths ring-c: the ring's compiled core is not built (run tools/bootstrap)")
    if args.cycles <= WARMUP:
        p.error(f"--cycles must exceed the {WARMUP} warm-up cycles")
    up = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    print(f"CPU: {cpu_model()}; {up}")
    for _ in range(args.repeat):
        for path in paths:
            r = one(path, args.cycles)
            print(f"{path:7s}: wall {r['wall_us']:6.1f} us/cycle; CPU per cycle A"
                  f" {r['a_cpu_us']:5.1f}"
                  f" (user {r['a_user_us']:4.1f}, system {r['a_sys_us']:4.1f}), B"
                  f" {r['b_cpu_us']:5.1f} us", flush=True)
    up = subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()
    print(f"after: {up}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
