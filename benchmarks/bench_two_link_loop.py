"""The whole bench loop's cycles per second: two-link arm (two nodes) beside the single axis.

Each round runs, one after the other on the embedded bus in lockstep,

1. ``single-axis``: ``hilbench run`` of the three-mass arm (one node, 250 us
   cycles) -- the baseline;
2. ``two-link``: ``hilbench run --robot two-link --law h2`` (nodes 1 and 2 in
   one emulator process, the MIMO master, 1 ms cycles);

and reads ``cycles / loop_wall_s`` of each run's ``metrics.json`` (the
master's loop: SYNC, RPDOs, the TPDOs back, the law). Alternating the two in
one run keeps them under the same load; the figure that means something on a
shared machine is their ratio. Telemetry off unless ``--telemetry`` (then the
recorder runs too). The CPU model and the load (``uptime``) before and after
are printed with the figures.

Usage::

    python benchmarks/bench_two_link_loop.py [--rounds 3] [--duration-s 1.5] [--telemetry]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

from _machine import cpu_model


def _run(argv: list[str], out: Path, telemetry: bool) -> float:
    """One ``hilbench run``; its loop's cycles per second."""
    cmd = [sys.executable, "-m", "bench.cli", "run", *argv, "--out", str(out)]
    if not telemetry:
        cmd.append("--no-telemetry")
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
    if done.returncode != 0:
        raise SystemExit(f"{' '.join(argv)} exited {done.returncode}: {done.stdout[-500:]}"
                         f"{done.stderr[-500:]}")
    m = json.loads((out / "metrics.json").read_text())
    if m.get("cycles_per_s") is not None:  # the two-link run's key
        return float(m["cycles_per_s"])
    return float(m["cycles"]) / float(m["loop_wall_s"])


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--duration-s", type=float, default=1.5,
                   help="simulated seconds of the two-link run (the single axis runs a "
                   "quarter of it: the same number of cycles at 250 us)")
    p.add_argument("--telemetry", action="store_true", help="record the runs too")
    args = p.parse_args()
    print(f"CPU: {cpu_model()} ({os.cpu_count()} cores); load before: {os.getloadavg()}")
    rates: dict[str, list[float]] = {"single-axis": [], "two-link": []}
    with tempfile.TemporaryDirectory(prefix="bench-two-link-loop-") as tmp:
        for k in range(args.rounds):
            rates["single-axis"].append(_run(
                ["--duration", f"{args.duration_s / 4:g}"], Path(tmp) / f"s{k}", args.telemetry))
            rates["two-link"].append(_run(
                ["--robot", "two-link", "--law", "h2", "--duration", f"{args.duration_s:g}"],
                Path(tmp) / f"t{k}", args.telemetry))
            print(f"round {k + 1}: single-axis {rates['single-axis'][-1]:.0f}, two-link "
                  f"{rates['two-link'][-1]:.0f} cycles/s; load {os.getloadavg()}", flush=True)
    for name, r in rates.items():
        print(f"{name:12} median {statistics.median(r):7.0f} cycles/s, best {max(r):7.0f}, "
              f"worst {min(r):7.0f}")
    ratio = [t / s for s, t in zip(rates["single-axis"], rates["two-link"], strict=True)]
    print(f"two-link / single-axis, per round: {', '.join(f'{x:.2f}' for x in ratio)}")
    print(f"load after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
