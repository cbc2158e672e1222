"""The two-link arm in real time: how many cycles come late, beside the single axis.

Each round runs, one after the other on the embedded bus with ``--clock
realtime`` (SYNC every Ts on the wall clock),

1. ``single-axis``: ``hilbench run --clock realtime`` (one node, 250 us cycles)
   -- the baseline, the same accounting;
2. ``two-link``: ``hilbench run --robot two-link --clock realtime`` (nodes 1
   and 2 on the coupled plant, the MIMO master, 1 ms cycles);

and reads from each run's ``metrics.json`` the share of late cycles (the
master had not all TPDOs of a SYNC before the next one), of cycles a drive
got no command for (``missing_rpdo_cycles``), the SYNC period's deviation
(p99, us) and whether the run was valid (exit 0) or not (exit 3: too many late
cycles). Beside them, the cost of one cycle of the two-link plant alone (ten
RK4 sub-steps, in this process), which decides whether the drives can keep a
1 ms cycle on this host. The CPU model and the load (``uptime``) before and
after are printed with the figures.

Usage::

    python benchmarks/bench_two_link_realtime.py [--rounds 3] [--duration-s 1]
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

from _machine import cpu_model


def _run(argv: list[str], out: Path) -> dict[str, Any]:
    """One real-time ``hilbench run``: its figures (exit 0 valid, 3 too many late cycles)."""
    cmd = [sys.executable, "-m", "bench.cli", "run", "--clock", "realtime", *argv,
           "--no-telemetry", "--out", str(out)]
    done = subprocess.run(cmd, capture_output=True, text=True, timeout=1800)
    if done.returncode not in (0, 1, 3) or not (out / "metrics.json").exists():
        raise SystemExit(f"{' '.join(argv)} exited {done.returncode}: {done.stdout[-500:]}"
                         f"{done.stderr[-500:]}")
    m = json.loads((out / "metrics.json").read_text())
    n = max(1, int(m["cycles"]))
    return {"exit": done.returncode, "late": m["late_cycles"] / n,
            "missing": m["missing_rpdo_cycles"] / n,
            "sync_p99_us": float((m.get("sync_period") or {}).get("p99_us", float("nan")))}


def _plant_ms(cycles: int = 300) -> float:
    """Wall time of one two-link plant cycle (ms), in this process."""
    from drive_emulator.two_link import TwoLinkArm, load_params, substeps_for

    p = load_params()
    arm = TwoLinkArm(p, 1e-3, substeps_for(p, 1e-3))
    t0 = time.perf_counter()
    for _ in range(cycles):
        arm.cycle((10.0, 5.0))
    return (time.perf_counter() - t0) / cycles * 1e3


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--rounds", type=int, default=3)
    p.add_argument("--duration-s", type=float, default=1.0,
                   help="simulated seconds of the two-link run (the single axis runs half "
                   "of it: twice the cycles at 250 us)")
    args = p.parse_args()
    print(f"CPU: {cpu_model()} ({os.cpu_count()} cores); load before: {os.getloadavg()}")
    rows: dict[str, list[dict[str, Any]]] = {"single-axis": [], "two-link": []}
    plant: list[float] = []
    with tempfile.TemporaryDirectory(prefix="bench-two-link-rt-") as tmp:
        for k in range(args.rounds):
            rows["single-axis"].append(_run(["--duration", f"{args.duration_s / 2:g}"],
                                            Path(tmp) / f"s{k}"))
            rows["two-link"].append(_run(["--robot", "two-link", "--duration",
                                          f"{args.duration_s:g}"], Path(tmp) / f"t{k}"))
            plant.append(_plant_ms())
            s, t = rows["single-axis"][-1], rows["two-link"][-1]
            print(f"round {k + 1}: late single-axis {100 * s['late']:.1f} % (exit {s['exit']}), "
                  f"two-link {100 * t['late']:.1f} % (exit {t['exit']}); two-link plant "
                  f"{plant[-1]:.2f} ms/cycle; load {os.getloadavg()}", flush=True)
    for name, r in rows.items():
        late = statistics.median(x["late"] for x in r)
        missing = statistics.median(x["missing"] for x in r)
        print(f"{name:12} late cycles median {100 * late:5.1f} %,"
              f" missing RPDO median {100 * missing:5.1f} %,"
              f" SYNC period p99 deviation median "
              f"{statistics.median(x['sync_p99_us'] for x in r):7.0f} us, valid "
              f"{sum(x['exit'] == 0 for x in r)}/{len(r)}")
    print(f"two-link plant alone: median {statistics.median(plant):.2f} ms per 1 ms cycle")
    print(f"load after: {os.getloadavg()}")


if __name__ == "__main__":
    main()
