"""Real-time runs: late cycles, SYNC jitter, and how far the result strays from lockstep.

For each cycle time Ts (default 250 us, 500 us, 1 ms, 2 ms) the same scenario
(2-DoF P-PI, 15 kg, 2 deg S-curve) runs once in lockstep, the reference, and
then in real time under each loop option, all in this one invocation, each as
``hilbench run`` starts it (broker, drive and controller processes):

* ``sleep``: the master sleeps until the SYNC is due (no spin), ordinary
  scheduling, no telemetry;
* ``spin``: sleeps until ``--spin-us`` before the SYNC, then busy-waits
  (the default loop), ordinary scheduling, no telemetry;
* ``spin+fifo``: the same with the master's and the drive's loop threads
  ``SCHED_FIFO`` (priority ``--priority``) and pinned to CPUs of their own
  (master on the last CPU, drive on the one before), where permitted (what
  was granted is printed; a refusal falls back to ordinary scheduling);
* ``spin+fifo+telemetry``: the same with the Zenoh publishers and the
  recorder, as ``hilbench run`` records by default.

With ``--paths socket,ring`` every run (lockstep references included) is made
on each data path of the embedded bus: through the broker's sockets (the
default, ``socket``) and through the shared ring (``ring``,
``$HILBENCH_BUS_PATH=ring`` for the run's broker and processes).

With ``--hogs N`` every real-time run is repeated with N busy-loop processes
(one per CPU on a 2-core machine) competing for the CPUs.

Printed per run: late fraction (the larger of the master's late cycles and
the drive's missing RPDOs, per cycle), the SYNC period's deviation from Ts as
the drive saw it on arrival (p50 / p99 / max, us), and overshoot and settling
time against the lockstep run (relative difference, %). ``uptime`` and the CPU
model go with every table: the figures mean nothing without the load.

Usage: python benchmarks/bench_realtime.py [--duration S] [--ts-us 250,500,...]
       [--options sleep,spin,...] [--paths socket,ring] [--hogs 2] [--json FILE]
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
from typing import Any

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from _machine import cpu_model  # noqa: E402

from bench.config import BusConfig  # noqa: E402
from bench.embedded_bus.broker import ENV_PATH  # noqa: E402
from bench.rtsched import DEFAULT_SPIN_S  # noqa: E402
from bench.runner import RecordingPlan, RunError, Scenario, run  # noqa: E402

OPTIONS = ("sleep", "spin", "spin+fifo", "spin+fifo+telemetry")

# A busy loop that dies with its parent (PR_SET_PDEATHSIG = 1): no orphaned hog.
_HOG = ("import ctypes, signal\n"
        "ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)\n"
        "while True:\n    pass\n")


def uptime() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def scenario(ts_us: float, duration_s: float, option: str, spin_us: float,
             priority: int) -> tuple[Scenario, RecordingPlan]:
    clock = "lockstep" if option == "lockstep" else "realtime"
    cpus = sorted(os.sched_getaffinity(0))
    fifo = "fifo" in option
    s = Scenario(ts_us=ts_us, duration_s=duration_s, clock=clock,
                 rt_spin_us=0.0 if option == "sleep" else spin_us,
                 rt_priority=priority if fifo else 0,
                 rt_master_cpu=cpus[-1] if fifo else -1,
                 rt_drive_cpu=cpus[-2] if fifo and len(cpus) > 1 else -1)
    return s, RecordingPlan(telemetry=option.endswith("telemetry"))


def one(ts_us: float, duration_s: float, option: str, spin_us: float, priority: int,
        work: Path, path: str = "socket") -> dict[str, Any]:
    s, plan = scenario(ts_us, duration_s, option, spin_us, priority)
    out = work / f"{option}-{ts_us:g}-{time.monotonic_ns()}"
    t0 = time.monotonic()
    old = os.environ.get(ENV_PATH)
    os.environ[ENV_PATH] = path  # the run's broker and, inherited, its processes
    try:
        # Figures are wanted whatever the verdict: no run is rejected for lateness here.
        result = run(s, BusConfig(channel=f"rtb{os.getpid() % 10000}"), out, recording=plan,
                     max_late_fraction=1.0)
    except RunError as err:
        return {"ts_us": ts_us, "option": option, "path": path, "error": str(err)}
    finally:
        if old is None:
            os.environ.pop(ENV_PATH, None)
        else:
            os.environ[ENV_PATH] = old
    m = result.metrics
    n = max(1, m["cycles"])
    timing = m.get("loop_timing") or {}
    return {
        "ts_us": ts_us, "option": option, "path": path, "wall_s": time.monotonic() - t0,
        "cycles": m["cycles"],
        "late_fraction": max(m["late_cycles"], m["missing_rpdo_cycles"]) / n,
        "late_cycles": m["late_cycles"], "missing_rpdo_cycles": m["missing_rpdo_cycles"],
        "sync_period": m.get("sync_period") or {},
        "overshoot_deg": m["overshoot_deg"], "settling_time_s": m["settling_time_s"],
        "valid": m["verdict"]["valid"], "reasons": m["verdict"]["reasons"],
        "master_scheduling": timing.get("scheduling"),
        "drive_scheduling": timing.get("drive_scheduling"),
    }


def rel(value: float | None, base: float | None) -> str:
    if value is None or base is None:
        return "n/a"
    if base == 0:
        return "0" if value == 0 else "inf"
    return f"{100.0 * (value - base) / abs(base):+.1f}"


def table(rows: list[dict[str, Any]], lockstep: dict[tuple[float, str], dict[str, Any]]) -> str:
    head = ("| Ts (us) | option | bus path | late % | SYNC dev p50 / p99 / max (us) | overshoot "
            "vs lockstep (%) | settling vs lockstep (%) | scheduling granted |\n"
            "|---:|---|---|---:|---|---:|---:|---|")
    lines = [head]
    for r in rows:
        if "error" in r:
            lines.append(f"| {r['ts_us']:g} | {r['option']} | {r['path']} | run failed:"
                         f" {r['error']} |||||")
            continue
        base = lockstep.get((r["ts_us"], r["path"]), {})
        sp = r["sync_period"]
        ms = r.get("master_scheduling") or {}
        ds = r.get("drive_scheduling") or {}
        sched = (f"master {ms.get('policy', '?')}/{ms.get('priority', 0)} cpus "
                 f"{ms.get('cpus', [])}, drive {ds.get('policy', '?')}/{ds.get('priority', 0)} "
                 f"cpus {ds.get('cpus', [])}")
        if ms.get("refused") or ds.get("refused"):
            sched += " (refused: " + "; ".join([*ms.get("refused", []),
                                               *ds.get("refused", [])]) + ")"
        lines.append(
            f"| {r['ts_us']:g} | {r['option']} | {r['path']} | {100 * r['late_fraction']:.3f} | "
            f"{sp.get('p50_us', 0):.0f} / {sp.get('p99_us', 0):.0f} / {sp.get('max_us', 0):.0f}"
            f" | {rel(r['overshoot_deg'], base.get('overshoot_deg'))} | "
            f"{rel(r['settling_time_s'], base.get('settling_time_s'))} | {sched} |")
    return "\n".join(lines)


def sweep(args: argparse.Namespace, work: Path, hogs: int) -> list[dict[str, Any]]:
    procs = [subprocess.Popen([sys.executable, "-c", _HOG]) for _ in range(hogs)]
    try:
        rows = []
        for ts in args.ts_us:
            for option, path in [(o, x) for o in args.options for x in args.paths]:
                r = one(ts, args.duration, option, args.spin_us, args.priority, work, path)
                r["hogs"] = hogs
                r["uptime"] = uptime()
                print(f"  Ts {ts:g} us {option:22s} {path:6s} hogs {hogs}: "
                      + (r["error"] if "error" in r else
                         f"late {100 * r['late_fraction']:.3f} %, SYNC dev p99 "
                         f"{r['sync_period'].get('p99_us', 0):.0f} us  [{r['uptime']}]"),
                      flush=True)
                rows.append(r)
        return rows
    finally:
        for p in procs:
            p.kill()
            p.wait()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--duration", type=float, default=10.0, help="seconds per run (default 10)")
    p.add_argument("--ts-us", type=lambda v: [float(x) for x in v.split(",")],
                   default=[250.0, 500.0, 1000.0, 2000.0], help="cycle times, comma-separated")
    p.add_argument("--options", type=lambda v: v.split(","), default=list(OPTIONS),
                   help=f"loop options, comma-separated, of {', '.join(OPTIONS)}")
    p.add_argument("--spin-us", type=float, default=DEFAULT_SPIN_S * 1e6,
                   help="busy-wait before each SYNC in the spin options (default %(default)s)")
    p.add_argument("--priority", type=int, default=40, help="SCHED_FIFO priority (default 40)")
    p.add_argument("--hogs", type=int, default=0,
                   help="also repeat every real-time run with this many CPU-hog processes")
    p.add_argument("--paths", type=lambda v: v.split(","), default=["socket"],
                   help="data paths of the embedded bus, comma-separated, of socket, ring"
                   " (default socket)")
    p.add_argument("--json", type=Path, help="write all figures here")
    args = p.parse_args(argv)
    bad = [o for o in args.options if o not in OPTIONS]
    if bad:
        p.error(f"unknown option {bad[0]!r}")
    if not args.paths or any(x not in ("socket", "ring") for x in args.paths):
        p.error(f"--paths {','.join(args.paths)!r}: use socket, ring or socket,ring")
    print(f"CPU: {cpu_model()}, {os.cpu_count()} CPUs; {uptime()}", flush=True)
    with tempfile.TemporaryDirectory(prefix="bench-rt-") as tmp:
        work = Path(tmp)
        lockstep = {}
        for ts in args.ts_us:
            for path in args.paths:
                r = one(ts, args.duration, "lockstep", args.spin_us, args.priority, work, path)
                lockstep[(ts, path)] = r
                print(f"  Ts {ts:g} us lockstep {path}: overshoot {r.get('overshoot_deg')} deg, "
                      f"settling {r.get('settling_time_s')} s", flush=True)
        results: dict[str, Any] = {"cpu": cpu_model(), "cpus": os.cpu_count(),
                   "lockstep": [lockstep[k] for k in lockstep],
                   "runs": sweep(args, work, 0)}
        print(f"\nidle (no hogs; other users' load as given) -- {uptime()}")
        print(table(results["runs"], lockstep))
        if args.hogs:
            results["hog_runs"] = sweep(args, work, args.hogs)
            print(f"\nwith {args.hogs} CPU-hog processes -- {uptime()}")
            print(table(results["hog_runs"], lockstep))
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
