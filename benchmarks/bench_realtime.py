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
from bench.rtsched import DEFAULT_SPIN_S, ENV_STAGES  # noqa: E402
from bench.runner import RecordingPlan, RunError, Scenario, run  # noqa: E402

OPTIONS = ("sleep", "spin", "spin+fifo", "spin+fifo+telemetry", "spin+fifo+poll",
           "spin+fifo+poll+telemetry")

#: The poll options' --rt-poll-us and --rt-spin-us (benchmarks/README.md: how chosen).
DEFAULT_POLL_US = 100.0
DEFAULT_POLL_SPIN_US = 50.0

# A busy loop that dies with its parent (PR_SET_PDEATHSIG = 1): no orphaned hog.
_HOG = ("import ctypes, signal\n"
        "ctypes.CDLL(None, use_errno=True).prctl(1, signal.SIGKILL)\n"
        "while True:\n    pass\n")


def uptime() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True).stdout.strip()


def scenario(ts_us: float, duration_s: float, option: str, spin_us: float,
             priority: int, poll_us: float = 0.0,
             poll_spin_us: float = 0.0,
             broker_priority: int = -1) -> tuple[Scenario, RecordingPlan]:
    clock = "lockstep" if option == "lockstep" else "realtime"
    cpus = sorted(os.sched_getaffinity(0))
    parts = option.split("+")
    fifo, poll = "fifo" in parts, "poll" in parts
    s = Scenario(ts_us=ts_us, duration_s=duration_s, clock=clock,
                 rt_spin_us=0.0 if option == "sleep" else poll_spin_us if poll else spin_us,
                 rt_priority=priority if fifo else 0,
                 rt_master_cpu=cpus[-1] if fifo else -1,
                 rt_drive_cpu=cpus[-2] if fifo and len(cpus) > 1 else -1,
                 rt_poll_us=poll_us if poll else 0.0, rt_broker_priority=broker_priority)
    return s, RecordingPlan(telemetry=option.endswith("telemetry"))


def one(ts_us: float, duration_s: float, option: str, spin_us: float, priority: int,
        work: Path, path: str = "socket", stages: bool = False, poll_us: float = 0.0,
        poll_spin_us: float = 0.0, broker_priority: int = -1) -> dict[str, Any]:
    s, plan = scenario(ts_us, duration_s, option, spin_us, priority, poll_us, poll_spin_us,
                       broker_priority)
    out = work / f"{option}-{ts_us:g}-{time.monotonic_ns()}"
    t0 = time.monotonic()
    old = os.environ.get(ENV_PATH)
    os.environ[ENV_PATH] = path  # the run's broker and, inherited, its processes
    stage_dir = out.with_name(out.name + "-stages")
    if stages and option != "lockstep":
        stage_dir.mkdir(parents=True)
        os.environ[ENV_STAGES] = str(stage_dir)
    try:
        # Figures are wanted whatever the verdict: no run is rejected for lateness here.
        result = run(s, BusConfig(channel=f"rtb{os.getpid() % 10000}"), out, recording=plan,
                     max_late_fraction=1.0)
    except RunError as err:
        return {"ts_us": ts_us, "option": option, "path": path, "error": str(err)}
    finally:
        os.environ.pop(ENV_STAGES, None)
        if old is None:
            os.environ.pop(ENV_PATH, None)
        else:
            os.environ[ENV_PATH] = old
    m = result.metrics
    n = max(1, m["cycles"])
    timing = m.get("loop_timing") or {}
    extra = {"stages": stage_figures(stage_dir, ts_us)} if stage_dir.is_dir() else {}
    return {**extra,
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


#: The stages of a real-time cycle, from the master's and the drive's stage logs
#: (``$HILBENCH_RT_STAGES``): name, what it is.
STAGES = (
    ("sync send", "master: the SYNC's instant over -> SYNC sent (stale TPDOs dropped first)"),
    ("drive wake-up", "master's SYNC sent -> the drive's loop has it"),
    ("plant step", "the drive has the SYNC -> plant stepped, TPDOs made"),
    ("TPDO send", "TPDOs made -> sent"),
    ("master wake-up", "the drive's TPDOs sent -> the master's loop has them all"),
    ("round trip", "master: the SYNC's instant -> its TPDOs in (on-time cycles)"),
    ("law + RPDO", "TPDOs in -> law stepped, records, RPDO sent"),
    ("left to wait", "RPDO sent -> the next SYNC's instant (negative: late)"),
    ("master idle work", "RPDO sent -> the master's deferred record piece written"),
    ("drive after SYNC", "TPDOs sent -> the drive's record and telemetry work done"),
)


def stage_figures(directory: Path, ts_us: float) -> dict[str, Any]:
    """Per-stage durations (us: p50 / p90 / p99 / max, count) of a run's stage logs,
    the drive's SYNCs matched to the master's by time (the first arrival after a
    SYNC's instant and before the next one's)."""
    import numpy as np

    masters = sorted(directory.glob("master-*.npz"))
    drives = sorted(directory.glob("drive-*.npz"))
    if not masters or not drives:
        return {"error": f"no stage logs in {directory}"}
    m, d = np.load(masters[0]), np.load(drives[0])
    due, sync, tpdo, rpdo = m["due"], m["sync"], m["tpdo"], m["rpdo"]
    n = len(due)
    rx = d["rx"]
    j = np.searchsorted(rx, due)
    ok = j < len(rx)
    j = np.minimum(j, len(rx) - 1)
    nxt = np.append(due[1:], np.inf)
    ok &= rx[j] < nxt
    d_rx, d_step, d_tx, d_done = (np.where(ok, d[c][j], np.nan)
                                  for c in ("rx", "stepped", "tx", "done"))
    # rpdo[k + 1] is the law of cycle k (logged at the start of the next exchange).
    law_done = np.append(rpdo[1:], np.nan)[:n]
    spans = {
        "sync send": sync - due,
        "drive wake-up": d_rx - sync,
        "plant step": d_step - d_rx,
        "TPDO send": d_tx - d_step,
        "master wake-up": tpdo - d_tx,
        "round trip": tpdo - due,
        "law + RPDO": law_done - tpdo,
        "left to wait": np.append(due[1:], np.nan)[:n] - law_done,
        "master idle work": m["idle"] - rpdo,
        "drive after SYNC": d_done - d_tx,
    }
    out: dict[str, Any] = {"cycles": n, "matched": int(ok.sum()),
                           "late": int(np.isnan(tpdo).sum())}
    for name, v in spans.items():
        v = v[np.isfinite(v)] * 1e6
        out[name] = ({"p50": float(np.percentile(v, 50)), "p90": float(np.percentile(v, 90)),
                      "p99": float(np.percentile(v, 99)), "max": float(v.max()),
                      "count": len(v)} if len(v) else {"count": 0})
    for role, log in (("master", m), ("drive", d)):
        # Collections while the paced loop ran, by generation.
        inside = (log["gc"] >= due[0]) & (log["gc"] <= due[-1]) if n else np.zeros(0, bool)
        gens = log["gc_generation"][inside]
        out[f"{role} gc"] = {str(int(g)): int((gens == g).sum()) for g in np.unique(gens)}
    steps = d["substeps"][j[ok]] if ok.any() else np.zeros(0)
    out["substeps"] = {str(int(k)): int(c) for k, c in zip(*np.unique(steps, return_counts=True),
                                                           strict=True)}
    return out


def stage_table(rows: list[dict[str, Any]]) -> str:
    lines = ["| Ts (us) | option | bus path | stage | p50 | p90 | p99 | max (us) |",
             "|---:|---|---|---|---:|---:|---:|---:|"]
    for r in rows:
        st = r.get("stages")
        if not st or "error" in st:
            continue
        for name, _ in STAGES:
            f = st[name]
            if not f.get("count"):
                continue
            lines.append(f"| {r['ts_us']:g} | {r['option']} | {r['path']} | {name} | "
                         f"{f['p50']:.0f} | {f['p90']:.0f} | {f['p99']:.0f} | {f['max']:.0f} |")
        lines.append(f"| {r['ts_us']:g} | {r['option']} | {r['path']} | plant sub-steps per "
                     f"SYNC (count) | {st['substeps']} ||||")
        lines.append(f"| {r['ts_us']:g} | {r['option']} | {r['path']} | collections in the "
                     f"loop by generation: master {st['master gc']}, drive {st['drive gc']} "
                     f"| ||||")
    return "\n".join(lines)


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
                r = one(ts, args.duration, option, args.spin_us, args.priority, work, path,
                        args.stages, args.poll_us, args.poll_spin_us, args.broker_priority)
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
    p.add_argument("--poll-us", type=float, default=DEFAULT_POLL_US,
                   help="the poll window of the poll options (--rt-poll-us; default "
                   "%(default)s)")
    p.add_argument("--poll-spin-us", type=float, default=DEFAULT_POLL_SPIN_US,
                   help="the busy-wait before each SYNC in the poll options (default "
                   "%(default)s)")
    p.add_argument("--broker-priority", type=int, default=-1,
                   help="the broker's SCHED_FIFO priority in the fifo options (-1 = by the "
                   "data path, as hilbench run --rt-broker-priority; default %(default)s)")
    p.add_argument("--priority", type=int, default=40, help="SCHED_FIFO priority (default 40)")
    p.add_argument("--hogs", type=int, default=0,
                   help="also repeat every real-time run with this many CPU-hog processes")
    p.add_argument("--paths", type=lambda v: v.split(","), default=["socket"],
                   help="data paths of the embedded bus, comma-separated, of socket, ring"
                   " (default socket)")
    p.add_argument("--stages", action="store_true",
                   help="also time each stage of the real-time cycles (the SYNC's way to the "
                   "drive, the plant step, the TPDOs' way back, the law) and print "
                   "percentiles per stage")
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
        if args.stages:
            print(stage_table(results["runs"]))
        if args.hogs:
            results["hog_runs"] = sweep(args, work, args.hogs)
            print(f"\nwith {args.hogs} CPU-hog processes -- {uptime()}")
            print(table(results["hog_runs"], lockstep))
            if args.stages:
                print(stage_table(results["hog_runs"]))
    if args.json:
        args.json.write_text(json.dumps(results, indent=1))
    return 0


if __name__ == "__main__":
    sys.exit(main())
