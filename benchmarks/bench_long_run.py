"""A long lockstep run with telemetry and the recorder: speed and memory over time.

Starts ``hilbench run --duration N*60`` exactly as a user would (embedded bus,
drive, controller, Zenoh telemetry, recorder) and watches it from outside:

* every 0.2 s the peak resident set (``VmHWM`` in ``/proc/<pid>/status``) of
  each process of the run (the runner, the broker, the drive, the controller,
  the recorder); the drive and the controller also report their own
  ``ru_maxrss`` in ``metrics.json``, which this cross-checks;
* the number of cycles on disk (the drive's record grows as the run goes), so
  cycles/s over the first and the last 10 % of the run.

Printed: wall time, loop time, cycles/s at start and end, peak RSS per process,
and what the end of the run cost beyond the loop (``metrics.json`` ``save_s``).
Also the CPU and ``uptime``: on a shared machine the figures say how loaded it was.

Usage: python benchmarks/bench_long_run.py [--minutes N] [--keep DIR]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from bench.lifeline import child_env  # noqa: E402

TS_S = 250e-6
_HEADER = 128  # bytes of the .npy header bench.records writes


def cpu_model() -> str:
    """The CPU's model name (Linux), else the platform's processor string."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip() + f" x {os.cpu_count()}"
    except OSError:
        pass
    return platform.processor() or "unknown CPU"


def uptime() -> str:
    """``uptime``'s load averages."""
    try:
        return subprocess.run(["uptime"], capture_output=True, text=True,
                              check=False).stdout.strip()
    except OSError:
        return "uptime n/a"


def _children(pid: int) -> list[int]:
    out: list[int] = []
    try:
        for task in Path(f"/proc/{pid}/task").iterdir():
            text = (task / "children").read_text().split()
            out += [int(c) for c in text]
    except OSError:
        pass
    return out


def _tree(pid: int) -> list[int]:
    todo, seen = [pid], []
    while todo:
        p = todo.pop()
        seen.append(p)
        todo += _children(p)
    return seen


def _role(pid: int) -> str | None:
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return None
    text = " ".join(c.decode(errors="replace") for c in cmd)
    for needle, role in (("embedded_bus", "broker"), ("drive_emulator", "drive"),
                         ("bench.controller", "controller"), ("commands.record", "recorder"),
                         ("hilbench", "runner")):
        if needle in text:
            return role
    return None


def _hwm_mib(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmHWM:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def _rows(path: Path) -> int:
    try:
        return max(0, (path.stat().st_size - _HEADER) // 8)
    except OSError:
        return 0


def rate(samples: list[tuple[float, int]], lo: float, hi: float) -> float | None:
    """Cycles/s between the samples where the row count crossed ``lo`` and ``hi``."""
    a = next((s for s in samples if s[1] >= lo), None)
    b = next((s for s in samples if s[1] >= hi), None)
    if a is None or b is None or b[0] <= a[0]:
        return None
    return (b[1] - a[1]) / (b[0] - a[0])


def main(argv: list[str] | None = None) -> int:
    """Run the benchmark and print its figures."""
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--minutes", type=float, default=10.0, help="simulated minutes (default 10)")
    p.add_argument("--keep", type=Path, help="keep the run's directory here")
    args = p.parse_args(argv)
    load_before = uptime()
    with tempfile.TemporaryDirectory() as tmp:
        out = args.keep or Path(tmp) / "long"
        cmd = [sys.executable, "-m", "bench.cli", "run", "--duration", str(args.minutes * 60),
               "--out", str(out)]
        t0 = time.monotonic()
        # Into a file, not a pipe: nobody reads the run's progress while it goes.
        log_file = open(Path(tmp) / "run.log", "w+b")  # noqa: SIM115 - closed below
        proc = subprocess.Popen(cmd, env=child_env(), stdout=log_file,
                                stderr=subprocess.STDOUT, cwd=ROOT)
        peaks: dict[str, float] = {}
        samples: list[tuple[float, int]] = []
        part = out / "drive.rec.part" / "time_s.npy"
        try:
            while proc.poll() is None:
                for pid in _tree(proc.pid):
                    role = "runner" if pid == proc.pid else _role(pid)
                    hwm = _hwm_mib(pid)
                    if role and hwm is not None:
                        peaks[role] = max(peaks.get(role, 0.0), hwm)
                samples.append((time.monotonic(), _rows(part)))
                time.sleep(0.2)
        except KeyboardInterrupt:
            proc.terminate()
            proc.wait()
            return 130
        wall = time.monotonic() - t0
        log_file.seek(0)
        log = log_file.read().decode(errors="replace")
        log_file.close()
        metrics_path = out / "metrics.json"
        if not metrics_path.exists():
            print(f"the run failed (exit {proc.returncode}):\n{log}", file=sys.stderr)
            return 1
        m = json.loads(metrics_path.read_text())
    n = m["cycles"]
    # From the first rows on disk (the first spill), not from the start of the processes.
    first = min((s[1] for s in samples if s[1] > 0), default=0)
    start = rate(samples, first, first + 0.1 * n)
    end = rate(samples, 0.9 * n, max(s[1] for s in samples))
    print(f"CPU: {cpu_model()}")
    print(f"load before: {load_before}")
    print(f"load after : {uptime()}")
    print(f"run: {args.minutes:g} simulated min lockstep, telemetry + recorder, exit "
          f"{proc.returncode} ({'valid' if m['verdict']['valid'] else 'NOT valid'})")
    print(f"cycles {n}, wall {wall:.1f} s, loop {m['loop_wall_s']:.1f} s "
          f"({n / m['loop_wall_s']:.0f} cycles/s, {n * TS_S / m['loop_wall_s']:.2f} x real time)")

    def fmt(r: float | None) -> str:
        return f"{r:.0f}" if r else "n/a"

    print(f"cycles/s over the first 10 %: {fmt(start)}, over the last 10 %: {fmt(end)} "
          "(rows on disk, 0.2 s polls)")
    print("peak RSS (MiB, VmHWM polled):", ", ".join(f"{k} {v:.0f}"
                                                      for k, v in sorted(peaks.items())))
    print("peak RSS (MiB, ru_maxrss self-reported):", ", ".join(
        f"{k} {v:.0f}" for k, v in (m.get("peak_rss_mib") or {}).items() if v is not None))
    print("end of run beyond the loop (s):", ", ".join(
        f"{k} {v:.2f}" for k, v in (m.get("save_s") or {}).items() if v is not None))
    return 0


if __name__ == "__main__":
    sys.exit(main())
