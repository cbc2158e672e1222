"""A 12-cell campaign: one after the other, on the local pool, on a two-worker Dask cluster.

Figures, all measured in the same run on the same machine:

* **sequential**: the 12 cells as 12 ``hilbench run`` commands, one after the other
  (the baseline: what a user does without ``hilbench test``);
* **local pool**: ``hilbench test -j N`` (default N = the core count);
* **dask**: ``hilbench test --scheduler`` on a ``dask scheduler`` and two ``dask
  worker`` processes (one thread each) on this machine, bound to 127.0.0.1; the
  files come back to the client.

Printed: wall time of each, the speed-up over sequential and the parallel
efficiency (speed-up / workers), with the CPU model and the load average
before and after (the machine may be shared: say so beside any figure).

Usage: python benchmarks/bench_campaign.py [--duration S] [--jobs N] [--loads N] [--skip-dask]

``--loads 2`` (or 1) takes the first two loads (or one) of the three: 8 (or 4) cells,
for a machine too loaded to run all twelve in the time there is.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _machine import cpu_model, load_avg  # noqa: E402

from bench.lifeline import child_env  # noqa: E402

TWELVE = """
[scenario]
name = "twelve"
[clock]
duration = {duration}
[matrix]
"plant.load" = {loads}
"controller.law" = ["2dof-ppi", "ppi", "hinf", "hinf-afb"]
[criteria]
late_cycles = 0
"""


def hilbench(*args: str) -> int:
    return subprocess.run([sys.executable, "-m", "bench.cli", *args], cwd=ROOT, env=child_env(),
                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL).returncode


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--duration", type=float, default=0.12, help="simulated s per cell")
    p.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    p.add_argument("--loads", type=int, default=3, choices=(1, 2, 3),
                   help="how many of the loads 15, 12.5, 10 kg (4 cells each; default 3)")
    p.add_argument("--skip-dask", action="store_true")
    p.add_argument("--json", type=Path, help="also write the figures here")
    args = p.parse_args()
    from bench.scenario import load

    tmp = Path(tempfile.mkdtemp(prefix="bench-campaign-"))
    scenario = tmp / "twelve.toml"
    scenario.write_text(TWELVE.format(duration=args.duration,
                                      loads=[15.0, 12.5, 10.0][:args.loads]))
    cells = load(scenario).cells
    print(f"cpu: {cpu_model()}, {os.cpu_count()} cores; {len(cells)} cells; load average "
          f"before: {load_avg()}", flush=True)
    fig: dict[str, object] = {"cpu": cpu_model(), "cores": os.cpu_count(), "cells": len(cells),
                              "duration_s": args.duration, "load_before": load_avg()}

    t0 = time.monotonic()
    codes = []
    for i, c in enumerate(cells):
        codes.append(hilbench("run", *c.argv, "--out", str(tmp / "seq" / str(i))))
        print(f"  run {i + 1}/{len(cells)} done at {time.monotonic() - t0:.0f} s", flush=True)
    seq = time.monotonic() - t0
    print(f"sequential: {len(cells)} runs in {seq:.1f} s (exit codes {sorted(set(codes))}); "
          f"load average {load_avg()}", flush=True)

    t0 = time.monotonic()
    code = hilbench("test", str(scenario), "-j", str(args.jobs), "--quiet", "--results",
                    str(tmp / "pool"))
    pool = time.monotonic() - t0
    print(f"local pool -j {args.jobs}: {pool:.1f} s (exit {code}); speed-up {seq / pool:.2f}, "
          f"efficiency {seq / pool / args.jobs:.2f}; load average {load_avg()}", flush=True)
    fig.update(sequential_s=seq, pool_s=pool, pool_jobs=args.jobs)

    if not args.skip_dask:
        dask = _dask(scenario, tmp)
        print(f"dask, 2 workers on loopback: {dask:.1f} s; speed-up {seq / dask:.2f}, "
              f"efficiency {seq / dask / 2:.2f}")
        fig["dask_s"] = dask
    fig["load_after"] = load_avg()
    print(f"load average after: {load_avg()}")
    if args.json:
        args.json.write_text(json.dumps(fig, indent=1))
    return 0


def _dask(scenario: Path, tmp: Path) -> float:
    env = child_env()
    file = tmp / "scheduler.json"
    procs = [subprocess.Popen(
        [sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
         "--port", "0", "--no-dashboard", "--scheduler-file", str(file)], env=env,
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        while not file.exists():
            time.sleep(0.2)
        address = json.loads(file.read_text())["address"]
        for _ in range(2):
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "distributed.cli.dask_worker", address, "--host",
                 "127.0.0.1", "--nthreads", "1", "--no-nanny", "--no-dashboard"], env=env,
                stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        subprocess.run([sys.executable, "-c", "import sys; from distributed import Client; "
                        "Client(sys.argv[1]).wait_for_workers(2)", address], env=env, check=True)
        t0 = time.monotonic()
        code = hilbench("test", str(scenario), "--scheduler", address, "--quiet", "--results",
                        str(tmp / "dask"))
        wall = time.monotonic() - t0
        print(f"dask campaign exit {code}", flush=True)
        return wall
    finally:
        for p in procs:
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:  # a worker that hangs in its teardown
                p.kill()
                p.wait()


if __name__ == "__main__":
    sys.exit(main())
