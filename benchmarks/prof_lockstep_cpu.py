"""Where a lockstep run's CPU goes, per process and thread, with and without telemetry.

Runs ``bench.runner.execute`` (the drive and controller processes exactly as
``hilbench run`` starts them) on a private embedded bus, while a sampler reads
every thread's CPU time and context switches from ``/proc/<pid>/task/*`` of
this process's descendants, of the broker and of this process itself (the bus
tap runs here). Per thread it keeps the last values seen, so a thread's total
is exact up to the last sample (20 ms) before it ended.

Printed per pair of runs (a long and a short one, whose difference cancels
start-up and shut-down): wall time of the loop (the controller's own ``loop_wall_s``),
cycles/s, and per process and thread name CPU us per cycle and voluntary /
involuntary context switches per cycle.

Usage: python benchmarks/prof_lockstep_cpu.py [--cycles N] [--repeat K]
"""

from __future__ import annotations

import argparse
import collections
import json
import os
import sys
import tempfile
import threading
import time
from pathlib import Path

ROOT = Path(os.environ.get("HILBENCH_TREE") or Path(__file__).resolve().parents[1])
sys.path.insert(0, str(ROOT))

from bench.config import BusConfig  # noqa: E402
from bench.embedded_bus import BrokerConfig, BrokerProcess  # noqa: E402
from bench.records import load_record  # noqa: E402
from bench.runner import RecordingPlan, Scenario, execute  # noqa: E402

TS_S = 250e-6
TICK = os.sysconf("SC_CLK_TCK")


def _children() -> dict[int, int]:
    """pid -> ppid of every process on the machine (this user's are enough)."""
    out = {}
    for d in os.listdir("/proc"):
        if d.isdigit():
            try:
                stat = Path(f"/proc/{d}/stat").read_text()
            except OSError:
                continue
            out[int(d)] = int(stat.rsplit(")", 1)[1].split()[1])
    return out


def _descendants(root: int) -> set[int]:
    parents = _children()
    found = {root}
    grew = True
    while grew:
        grew = False
        for pid, ppid in parents.items():
            if ppid in found and pid not in found:
                found.add(pid)
                grew = True
    return found


def _proc_name(pid: int) -> str:
    try:
        cmd = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return "?"
    words = [w.decode(errors="replace") for w in cmd if w]
    for w in words:
        if w.startswith(("bench.", "drive_emulator")):
            return w.rsplit(".", 1)[-1] if w != "drive_emulator" else "drive"
    if any("embedded_bus" in w for w in words):
        return "broker"
    return "parent" if pid == os.getpid() else (words[-1][:20] if words else "?")


class Sampler:
    """Per-thread CPU and context switches of a set of processes, sampled every 20 ms."""

    def __init__(self, extra: list[int]) -> None:
        self.extra = extra
        self.seen: dict[tuple[int, int], tuple[str, str, float, int, int]] = {}
        self.base: dict[tuple[int, int], tuple[float, int, int]] = {}
        self._stop = threading.Event()
        self._names: dict[int, str] = {}
        self._first = True
        self._t = threading.Thread(target=self._run, daemon=True)

    def start(self) -> None:
        self._sample()
        self._first = False
        self._t.start()

    def stop(self) -> None:
        self._stop.set()
        self._t.join()
        self._sample()

    def _run(self) -> None:
        while not self._stop.wait(0.02):
            self._sample()

    def _sample(self) -> None:
        pids = _descendants(os.getpid()) | set(self.extra)
        for pid in pids:
            if pid not in self._names or self._names[pid] in ("?", "python"):
                self._names[pid] = _proc_name(pid)
            try:
                tids = os.listdir(f"/proc/{pid}/task")
            except OSError:
                continue
            for t in tids:
                if int(t) == threading.get_native_id():
                    continue  # the sampler itself
                try:
                    st = Path(f"/proc/{pid}/task/{t}/stat").read_text()
                    status = Path(f"/proc/{pid}/task/{t}/status").read_text()
                except OSError:
                    continue
                comm = st[st.index("(") + 1:st.rindex(")")]
                if int(t) == pid:
                    comm = "main"
                f = st.rsplit(")", 1)[1].split()
                cpu = (int(f[11]) + int(f[12])) / TICK
                vol = invol = 0
                for line in status.splitlines():
                    if line.startswith("voluntary_ctxt_switches"):
                        vol = int(line.split()[1])
                    elif line.startswith("nonvoluntary_ctxt_switches"):
                        invol = int(line.split()[1])
                key = (pid, int(t))
                if self._first:
                    self.base[key] = (cpu, vol, invol)
                self.seen[key] = (self._names[pid], comm, cpu, vol, invol)

    def totals(self) -> dict[tuple[str, str], list[float]]:
        agg: dict[tuple[str, str], list[float]] = collections.defaultdict(lambda: [0.0, 0, 0])
        for key, (pname, comm, cpu, vol, invol) in self.seen.items():
            b = self.base.get(key, (0.0, 0, 0))
            a = agg[(pname, comm)]
            a[0] += cpu - b[0]
            a[1] += vol - b[1]
            a[2] += invol - b[2]
        return agg


Totals = dict[tuple[str, str], list[float]]


def one(channel: str, cycles: int, work: Path, telemetry: bool,
        broker_pid: int) -> tuple[int, float, float, Totals]:
    """(cycles, loop wall s, execute() wall s, CPU and switches per process and thread)."""
    out = work / f"run-{time.monotonic_ns()}"
    s = Sampler([broker_pid])
    s.start()
    w0 = time.perf_counter()
    execute(Scenario(duration_s=cycles * TS_S), BusConfig(channel=channel, fd=False), out,
            recording=RecordingPlan(telemetry=telemetry, recorder=telemetry))
    wall = time.perf_counter() - w0
    s.stop()
    with load_record(out / "controller.rec") as ctrl:
        n = len(ctrl["time_s"])
        loop = float(ctrl["loop_wall_s"])
    if telemetry:
        st = json.loads((out / "recorder.json").read_text())
        lost = {k: st[k] for k in st if "lost" in k or "gap" in k or "refused" in k}
        print(f"    recorder stats: {lost}")
    return n, loop, wall, s.totals()


def report(label: str, big: tuple[int, float, float, Totals],
           small: tuple[int, float, float, Totals]) -> None:
    """Per-cycle figures from the difference of a long and a short run (start-up and
    shut-down cancel out)."""
    n = big[0] - small[0]
    loop = big[1] - small[1]
    print(f"--- {label}: {big[0]} cycles in {big[1]:.3f} s ({big[0] / big[1]:.0f} cycles/s),"
          f" execute() {big[2]:.2f} s; short run {small[0]} cycles, execute() {small[2]:.2f} s;"
          f" difference {n / loop:.0f} cycles/s")
    keys = set(big[3]) | set(small[3])
    per_proc: dict[str, float] = collections.defaultdict(float)
    rows = []
    for k in keys:
        b = big[3].get(k, [0.0, 0, 0])
        sm = small[3].get(k, [0.0, 0, 0])
        d = [(b[i] - sm[i]) / n for i in range(3)]
        per_proc[k[0]] += d[0]
        rows.append((k, d))
    for (pname, comm), (cpu, vol, invol) in sorted(rows, key=lambda r: -r[1][0]):
        if abs(cpu) * 1e6 >= 0.5 or vol > 0.05:
            print(f"    {pname:12s} {comm:18s} {cpu * 1e6:7.1f} us/cycle"
                  f"  vol {vol:5.2f}/cycle  invol {invol:5.2f}/cycle")
    print("    per process (us/cycle):", {k: round(v * 1e6, 1) for k, v in per_proc.items()},
          "sum", round(sum(per_proc.values()) * 1e6, 1))


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--cycles", type=int, default=10_000)
    p.add_argument("--repeat", type=int, default=1)
    p.add_argument("--short", type=int, default=2_000, help="cycles of the short run")
    args = p.parse_args()
    with tempfile.TemporaryDirectory() as tmp, BrokerProcess(BrokerConfig(
            channel=f"proflock{os.getpid()}", data_path="socket")) as broker:
        for _ in range(args.repeat):
            for tele in (False, True):
                ch = broker.config.channel
                small = one(ch, args.short, Path(tmp), tele, broker.pid)
                big = one(ch, args.cycles, Path(tmp), tele, broker.pid)
                report(f"telemetry {'on' if tele else 'off'}", big, small)
    os.system("uptime")
    return 0


if __name__ == "__main__":
    sys.exit(main())
