"""Timing of ``hilbench replay bus`` against python-can's own player loop, same trace, same bus.

The trace is a recording of the default run (RPDO1 + SYNC + TPDO1 every
250 us cycle, TPDO2 every 4th: 3.25 frames per cycle), made by running the
bench for ``--seconds`` of simulated time (or ``--trace FILE``). It is
played at ``--speed 1`` onto one embedded bus with a receiver process
draining it, alternately by

* **hilbench**: :func:`bench.replay.bus.play` (absolute deadlines, sleep then
  a short spin, a cycle's frames in one ``send_batch``), and
* **python-can**: ``can.io.player.MessageSync`` feeding ``bus.send``, the
  loop of ``python -m can.player``,

both measured the same way: per frame |sent - scheduled| (sent = when the
send call returned) and the drift of the last frame. Printed per run and as
medians; the machine's CPU model and load average go with the figures.

With ``--golden`` it times instead what CI does with each golden recording
(``tests/test_golden.py``): read it, replay it drive-side, and controller-side
(in-process, or the external program for a recording made with
``--controller-cmd``), wall and CPU seconds of this process per check, beside
the same run's time to read the file alone (the baseline every check pays).

Usage: python benchmarks/bench_replay.py [--seconds 10] [--trace FILE] [--repeat 3]
       python benchmarks/bench_replay.py --golden [--repeat 3]
"""

from __future__ import annotations

import argparse
import json
import multiprocessing as mp
import os
import statistics
import sys
import tempfile
from pathlib import Path
from typing import Any

import can

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _machine import cpu_model  # noqa: E402

from bench.config import BusConfig  # noqa: E402
from bench.embedded_bus import BrokerConfig, BrokerProcess  # noqa: E402
from bench.replay import bus as replay  # noqa: E402
from bench.replay.trace import read_trace  # noqa: E402
from bench.runner import Scenario, run  # noqa: E402


def _drain(channel: str, runtime_dir: str, ready: Any, stop: Any) -> None:
    bus = can.Bus(interface="hilbench", channel=channel, runtime_dir=runtime_dir, fd=True)
    ready.set()
    while bus.recv(timeout=0.1) is not None or not stop.is_set():
        pass
    bus.shutdown()


def make_trace(seconds: float, out: Path) -> Path:
    bus = BusConfig(channel=f"benchrec{os.getpid()}")
    result = run(Scenario(duration_s=seconds), bus, out)
    if result.exit_code != 0:
        raise SystemExit(f"the recording run failed: {result.error}")
    return out / "recording.mcap"


def _timed(fn: Any) -> tuple[float, float]:
    import time

    w, c = time.perf_counter(), time.process_time()
    fn()
    return time.perf_counter() - w, time.process_time() - c


def golden_checks(repeat: int, json_path: Path | None) -> int:
    """Wall / CPU seconds of each golden recording's CI checks; the medians of ``repeat``."""
    from bench.replay.controller import replay_controller
    from bench.replay.drive import DriveSetup, replay_drive
    from bench.replay.golden import load_manifest
    from bench.replay.program import replay_program

    os.chdir(ROOT)  # the manifest's program paths are relative to the repository
    print(f"cpu: {cpu_model()}, {os.cpu_count()} cores; load average before "
          f"{os.getloadavg()[0]:.2f}")
    rows = []
    for g in load_manifest(ROOT / "recordings"):
        runs: dict[str, list[tuple[float, float]]] = {"read": [], "drive": [], "controller": []}
        for _ in range(repeat):
            runs["read"].append(_timed(lambda g=g: read_trace(g.path)))
            trace = read_trace(g.path)
            runs["drive"].append(_timed(lambda t=trace: replay_drive(
                t, DriveSetup.from_recording(t, 1))))
            if g.kind != "run":
                continue
            if "--controller-cmd" in g.run_args:
                cmd = g.run_args[g.run_args.index("--controller-cmd") + 1]
                runs["controller"].append(_timed(lambda t=trace, c=cmd: replay_program(t, 1, c)))
            else:
                runs["controller"].append(_timed(lambda t=trace: replay_controller(t, 1)))
        row: dict[str, Any] = {"file": g.path.name, "bytes": g.path.stat().st_size}
        for k, v in runs.items():
            if v:
                row[k] = {"wall_s": statistics.median(x[0] for x in v),
                          "cpu_s": statistics.median(x[1] for x in v)}
        rows.append(row)
        print(f"{row['file']:38} {row['bytes'] / 1e3:6.0f} kB  " + "  ".join(
            f"{k} {row[k]['wall_s']:.2f} s ({row[k]['cpu_s']:.2f} cpu)"
            for k in ("read", "drive", "controller") if k in row))
    print(f"load average after {os.getloadavg()[0]:.2f}")
    if json_path:
        json_path.write_text(json.dumps({"cpu": cpu_model(), "golden": rows}, indent=2))
    return 0


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--seconds", type=float, default=10.0, help="simulated time of the trace")
    p.add_argument("--trace", type=Path, help="play this trace instead of recording one")
    p.add_argument("--repeat", type=int, default=3)
    p.add_argument("--json", type=Path, help="write the figures here")
    p.add_argument("--bus", choices=["embedded", "virtual"], default="embedded",
                   help="the embedded bus with a receiver process (default), or python-can's "
                   "in-process virtual bus: the players alone, without a broker to compete with")
    p.add_argument("--golden", action="store_true",
                   help="time the CI replay checks of every golden recording instead")
    args = p.parse_args(argv)
    if args.golden:
        return golden_checks(args.repeat, args.json)
    with tempfile.TemporaryDirectory(prefix="bench-replay-") as tmp:
        path = args.trace or make_trace(args.seconds, Path(tmp) / "run")
        trace = read_trace(path)
        plan = replay.schedule(trace.frames)
        messages = replay.messages_for(plan.frames, fd_bus=True)
        print(f"trace {path.name}: {len(messages)} frames over {trace.span_s:.3f} s "
              f"({len(messages) / max(trace.span_s, 1e-9):.0f} frames/s)")
        print(f"cpu: {cpu_model()}, {os.cpu_count()} cores; load average before "
              f"{os.getloadavg()[0]:.2f}")
        rt = os.path.join(tmp, "rt")
        os.makedirs(rt)
        results: dict[str, list[dict[str, Any]]] = {"hilbench": [], "python-can": []}

        def rounds(bus: can.BusABC) -> None:
            for k in range(args.repeat):
                for name in ("hilbench", "python-can"):
                    if name == "hilbench":
                        stats = replay.play(bus, messages, plan.offsets_s)
                    else:
                        stats = replay.play_message_sync(bus, messages, plan.offsets_s)
                    s = stats.summary() | {"load_avg_1min": os.getloadavg()[0]}
                    results[name].append(s)
                    print(f"run {k + 1} {stats.text()} (load {s['load_avg_1min']:.1f})")

        if args.bus == "virtual":
            with can.Bus(interface="virtual", channel="bench-replay",
                         receive_own_messages=False) as bus:
                rounds(bus)
        else:
            with BrokerProcess(BrokerConfig(channel="replay", runtime_dir=rt,
                                            data_bitrate=5_000_000)):
                ctx = mp.get_context("spawn")
                ready, stop = ctx.Event(), ctx.Event()
                drain = ctx.Process(target=_drain, args=("replay", rt, ready, stop))
                drain.start()
                ready.wait(30)
                try:
                    with can.Bus(interface="hilbench", channel="replay", runtime_dir=rt,
                                 fd=True) as bus:
                        rounds(bus)
                finally:
                    stop.set()
                    drain.join(30)
                    if drain.is_alive():
                        drain.kill()
                        drain.join()
    print()
    print("| player | p50 us | p99 us | max us | end drift us |")
    print("|---|---:|---:|---:|---:|")
    for name, runs in results.items():
        med = {k: statistics.median(r[k] for r in runs) for k in
               ("abs_error_p50_us", "abs_error_p99_us", "abs_error_max_us", "end_drift_us")}
        print(f"| {name} | {med['abs_error_p50_us']:.1f} | {med['abs_error_p99_us']:.1f} | "
              f"{med['abs_error_max_us']:.1f} | {med['end_drift_us']:.1f} |")
    print(f"bus: {args.bus}; load average after {os.getloadavg()[0]:.2f}")
    if args.json:
        args.json.write_text(json.dumps({"cpu": cpu_model(), "bus": args.bus,
                                         "frames": len(messages),
                                         "span_s": trace.span_s, "runs": results}, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
