"""Lockstep loop speed over the embedded bus, against a raw python-can ping-pong.

Figures, all measured in the same run on the same machine:

* **floor**: two plain processes (the second one a small program that imports
  nothing from hilbench) exchanging the same four frames per cycle as 80-byte
  records (the embedded bus's frame size), one message per side per cycle, over
  a ``SOCK_SEQPACKET`` socketpair: what two Python processes on this machine
  can do at all, with no bus model and no CANopen.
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

Printed: cycles/s, simulated seconds per wall second at Ts = 250 us, each
figure's ratio to the floor, and bench / raw (the share of the raw rate the
bench keeps). Targets: bench >= 0.25 x floor, bench + telemetry >= 0.2 x floor.
Also the CPU and ``uptime``: on a shared machine the figures say how loaded it was.

(c) also gets the CPU time per cycle of the controller, the drive and the broker:
on a loaded machine the figure that says what a change to the data path bought.

(b), (c) and (d) are measured on each data path of the embedded bus asked for
(``--paths``, default ``socket,ring-py,ring-c``, interleaved in the same run):
through the broker's sockets (``socket``), and through the shared ring with the
broker off the frames' path (``BrokerConfig(data_path="ring")``), its clients on
the pure-Python core (``ring-py``) or the compiled one (``ring-c``), or on
whichever the processes pick by default (``ring``); see
``$HILBENCH_RING_CORE`` in ``bench/embedded_bus/ring.py``.

Usage: python benchmarks/bench_lockstep.py [--cycles N] [--repeat K] [--only-bench]
       [--paths socket,ring-py,ring-c]
"""

from __future__ import annotations

import argparse
import contextlib
import json
import multiprocessing as mp
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import can

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _machine import cpu_model  # noqa: E402

from bench.config import BusConfig  # noqa: E402
from bench.embedded_bus import BrokerConfig, BrokerProcess  # noqa: E402
from bench.embedded_bus.ring import ENV_CORE, load_core  # noqa: E402
from bench.lifeline import child_env  # noqa: E402
from bench.records import load_record  # noqa: E402
from bench.runner import RecordingPlan, Scenario, execute  # noqa: E402

TS_S = 250e-6
#: Data paths: the broker's sockets; the ring on the default / Python / C core.
PATHS = ("socket", "ring", "ring-py", "ring-c")


def ring_core(path: str) -> None:
    """Set ``$HILBENCH_RING_CORE`` for the processes of a measurement on ``path``."""
    core = {"ring-py": "python", "ring-c": "c"}.get(path)
    if core is None:
        os.environ.pop(ENV_CORE, None)
    else:
        os.environ[ENV_CORE] = core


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


#: The floor's other side: answers each 160-byte message (RPDO1 + SYNC) with one
#: 160-byte message (TPDO1 + TPDO2). Plain Python, no hilbench.
_FLOOR_PEER = """
import socket, sys
s = socket.socket(fileno=int(sys.argv[1]))
reply = bytes(160)
while True:
    m = s.recv(4096)
    if not m:
        break
    s.send(reply)
"""


def floor_cycles_per_s(cycles: int) -> float:
    """Two processes, one 2-record message each way per cycle, in cycles per second."""
    a, b = socket.socketpair(socket.AF_UNIX, socket.SOCK_SEQPACKET)
    peer = subprocess.Popen([sys.executable, "-c", _FLOOR_PEER, str(b.fileno())],
                            pass_fds=[b.fileno()], env=child_env())
    b.close()
    msg = bytes(160)
    try:
        for _ in range(200):  # warm-up
            a.send(msg)
            a.recv(4096)
        t0 = time.perf_counter()
        for _ in range(cycles):
            a.send(msg)
            a.recv(4096)
        dt = time.perf_counter() - t0
    finally:
        a.close()
        peer.wait(10)
    return cycles / dt


def uptime() -> str:
    """``uptime``'s load averages."""
    return subprocess.run(["uptime"], capture_output=True, text=True, check=False).stdout.strip()


def raw_cycles_per_s(channel: str, cycles: int) -> float:
    """The 4-frame cycle with bare python-can, in cycles per second."""
    ctx = mp.get_context("spawn")
    ready = ctx.Event()
    child = ctx.Process(target=_responder, args=(channel, cycles + 200, ready))
    child.start()
    bus = can.Bus(interface="hilbench", channel=channel)
    if not ready.wait(300):  # a spawned interpreter starts slowly on a loaded machine
        raise TimeoutError("responder did not start")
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


def _cpu_s(pid: int) -> float:
    """User + system CPU time of process ``pid`` so far (s), from /proc."""
    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


#: CPU time per cycle (us) of (c)'s processes, one dict per measurement.
CpuPerCycle = dict[str, float]


def bench_cycles_per_s(channel: str, cycles: int, workdir: Path, telemetry: bool,
                       broker_pid: int, cpu: list[CpuPerCycle] | None = None) -> float:
    """The real drive + controller processes, in control cycles per second.

    With ``cpu``, appends the CPU time per cycle of the controller's and the
    drive's loops (their own counters) and of the broker (/proc, over the whole
    run: start-up and shut-down included, so a little high). Unlike the rates,
    these hardly depend on what else the machine is doing.
    """
    # Classic CAN like the raw ping-pong and the broker above, so that the figures
    # stay comparable with earlier runs; lockstep speed does not depend on wire time.
    bus = BusConfig(channel=channel, fd=False)
    out = workdir / f"run-{time.monotonic_ns()}"
    broker0 = _cpu_s(broker_pid)
    execute(Scenario(duration_s=cycles * TS_S), bus, out,
            recording=RecordingPlan(telemetry=telemetry, recorder=telemetry))
    broker_s = _cpu_s(broker_pid) - broker0
    with load_record(out / "controller.rec") as ctrl:
        n = len(ctrl["time_s"])
        rate = float(n / float(ctrl["loop_wall_s"]))
    if cpu is not None:
        ctrl_meta = json.loads(json.loads((out / "controller.rec/meta.json").read_text())
                               ["meta_json"])
        drive_meta = json.loads(json.loads((out / "drive.rec/meta.json").read_text())
                                ["stats_json"])
        cpu.append({"controller": float(ctrl_meta["loop_timing"]["loop_thread_cpu_us"]),
                    "drive": float(drive_meta["serve_cpu"]["loop_thread_cpu_s"]) * 1e6 / n,
                    "broker": broker_s * 1e6 / n})
    return rate


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print its figures."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cycles", type=int, default=20_000, help="cycles per measurement")
    p.add_argument("--repeat", type=int, default=3, help="measurements of each (median kept)")
    p.add_argument("--only-bench", action="store_true",
                   help="measure only (c), with its CPU per cycle (quicker; no ratios)")
    p.add_argument("--paths", default="socket,ring-py,ring-c",
                   help="data paths of the embedded bus to measure, comma separated"
                   f" ({', '.join(PATHS)}; default socket,ring-py,ring-c)")
    args = p.parse_args(argv)
    paths = [x.strip() for x in args.paths.split(",") if x.strip()]
    if not paths or any(x not in PATHS for x in paths):
        p.error(f"--paths {args.paths!r}: use some of {', '.join(PATHS)}")
    if any(x == "ring-c" for x in paths) and load_core() is None:
        p.error("--paths ring-c: the ring's compiled core is not built (run tools/bootstrap)")
    floor: list[float] = []
    raw: dict[str, list[float]] = {x: [] for x in paths}
    bench: dict[str, list[float]] = {x: [] for x in paths}
    tele: dict[str, list[float]] = {x: [] for x in paths}
    cpu: dict[str, list[CpuPerCycle]] = {x: [] for x in paths}
    load_before = uptime()
    with contextlib.ExitStack() as stack:
        tmp = stack.enter_context(tempfile.TemporaryDirectory())
        brokers = {x: stack.enter_context(BrokerProcess(BrokerConfig(
            channel=f"benchlock{os.getpid()}{x}", data_path=x.split("-")[0])))
            for x in paths}
        for _ in range(args.repeat):
            # Interleaved, so drift of the machine hits all alike.
            if not args.only_bench:
                floor.append(floor_cycles_per_s(args.cycles))
            for x, broker in brokers.items():
                channel = broker.config.channel
                ring_core(x)
                if not args.only_bench:
                    raw[x].append(raw_cycles_per_s(channel, args.cycles))
                bench[x].append(bench_cycles_per_s(channel, args.cycles, Path(tmp), False,
                                                   broker.pid, cpu[x]))
                if not args.only_bench:
                    tele[x].append(bench_cycles_per_s(channel, args.cycles, Path(tmp), True,
                                                      broker.pid))
    print(f"CPU: {cpu_model()}")
    print(f"load before: {load_before}")
    print(f"load after : {uptime()}")
    for x in paths:
        for part in ("controller", "drive", "broker"):
            each = [c[part] for c in cpu[x]]
            print(f"(c) {x:6s} CPU per cycle, {part:10s}: {statistics.median(each):6.1f} us"
                  f" median ({', '.join(f'{v:.1f}' for v in each)})")
        total = [sum(c.values()) for c in cpu[x]]
        print(f"(c) {x:6s} CPU per cycle, all three: {statistics.median(total):6.1f} us median")
    if args.only_bench:
        for x in paths:
            print(f"(c) {x:6s} bench lockstep loop: {statistics.median(bench[x]):8.0f} cycles/s"
                  f" median ({[round(v) for v in bench[x]]})")
        return 0
    f = statistics.median(floor)
    print(f"(a) floor: socketpair, 2 procs        : {f:8.0f} cycles/s  ({f * TS_S:5.2f} x real"
          f" time)  1.000 x floor  ({[round(v) for v in floor]})")
    for x in paths:
        r, b, t = (statistics.median(raw[x]), statistics.median(bench[x]),
                   statistics.median(tele[x]))
        for name, v, each in (("(b) raw python-can 4-frame", r, raw[x]),
                              ("(c) bench lockstep loop   ", b, bench[x]),
                              ("(d) bench + telemetry + rec.", t, tele[x])):
            print(f"{name:28s} {x:6s}: {v:8.0f} cycles/s  ({v * TS_S:5.2f} x real time)"
                  f"  {v / f:5.3f} x floor  ({[round(e) for e in each]})")
        print(f"{x:6s} bench / raw: {b / r:5.2f}, bench+telemetry / raw: {t / r:5.2f};"
              f" target (c) >= 0.25 x floor {'met' if b >= 0.25 * f else 'NOT met'},"
              f" (d) >= 0.20 x floor {'met' if t >= 0.2 * f else 'NOT met'}")
    print(f"(median of {args.repeat})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
