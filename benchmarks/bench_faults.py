"""Reliability under faults: many seeded random fault schedules, each a whole run.

Each run is ``hilbench run`` in its own processes (broker, recorder, drive,
controller) with one to three faults drawn from a seeded generator. A run
counts as

- a **hang** if it does not end within ``--timeout`` (it is then killed);
- leaving an **orphan** if any process that names its output directory or
  its bus channel is alive 1 s after it ended;
- **unreadable** if its ``recording.mcap`` (when it has one) does not open and
  read with the recording reader;
- **unexplained** if its exit code is not 0/1/3, or it is 1/3 without a
  verdict reason that has an explanation (or a failed reaction with a name),
  or 0 with a verdict that is not valid.

``--scenarios DIR`` runs the ``[[fault]]`` tables of every scenario file in DIR
instead (one run each) and prints the fault -> reaction -> verdict table.

    python benchmarks/bench_faults.py --count 200 -j 2 --seed 1 --duration 0.12
    python benchmarks/bench_faults.py --scenarios scenarios/faults -j 2

Exit code 0 when no run hung, orphaned, lost its recording or went unexplained.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import subprocess
import sys
import time
import tomllib
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from tqdm import tqdm

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def random_schedule(rng: random.Random, duration_s: float) -> list[str]:
    """One to three faults at random times inside the run."""
    def at() -> str:
        return f"{rng.uniform(0.2, 0.9) * duration_s:.4f}"

    def short() -> str:
        return f"{rng.choice([0.00025, 0.001, 0.002, 0.004, 0.01]):g}"
    makers = [
        lambda: f"drop:cob={rng.choice(['0x181', '0x281', '0x080', '0x201'])},at={at()},"
                f"for={short()},p={rng.choice([1, 0.5, 0.2])},seed={rng.randrange(1000)}",
        lambda: f"delay:cob=0x181,at={at()},frames={rng.randint(1, 3)}",
        lambda: f"corrupt:cob={rng.choice(['0x181', '0x201'])},at={at()}",
        lambda: f"error:cob={rng.choice(['0x181', '0x201', '0x080'])},at={at()},for={short()}",
        lambda: f"burst:at={at()},for={short()}",
        lambda: f"busoff:node={rng.choice(['drive', 'master'])},at={at()},for={short()}",
        lambda: f"babble:at={at()},for={short()},rate={rng.randint(1, 16)}",
        lambda: f"stall:ms={rng.randint(1, 100)},at={at()}",
        lambda: f"master-die:at={at()}",
        lambda: f"power-cycle:at={at()}",
        lambda: f"boot-delay:ms={rng.randint(10, 800)}",
        lambda: f"encoder-jump:counts={rng.choice([-1, 1]) * rng.randint(1, 2000)},"
                f"enc={rng.choice(['arm', 'motor'])},at={at()}",
        lambda: f"encoder-stuck:at={at()},for={short()}",
        lambda: f"encoder-noise:counts={rng.randint(1, 50)},at={at()},for={short()}",
        lambda: f"derate:nm={rng.uniform(0.2, 3.0):.2f},at={at()},for={short()}",
        lambda: f"dead-time:us={rng.choice([0, 500, 750, 1000])},at={at()}",
        lambda: f"emcy-storm:per={rng.randint(1, 4)},at={at()},for={short()}",
    ]
    specs = [rng.choice(makers)() for _ in range(rng.randint(1, 3))]
    deaths = [s for s in specs if s.startswith("master-die")]
    return [s for s in specs if not s.startswith("master-die")] + deaths[:1]


def scenario_faults(path: Path) -> tuple[list[str], float, list[str]]:
    """The ``[[fault]]`` tables of a scenario file as specs, its duration, and the
    ``hilbench run`` flags of its other keys (``[run] on_reboot``, ...)."""
    from bench.scenario import load

    data = tomllib.loads(path.read_text())
    specs = []
    for table in data.get("fault", []):
        rest = ",".join(f"{k}={v}" for k, v in table.items() if k != "kind")
        specs.append(table["kind"] + (f":{rest}" if rest else ""))
    argv = load(path).cells[0].argv
    flags: list[str] = []
    i = 0
    while i < len(argv):  # every flag but the faults and the duration, which come apart
        if argv[i] in ("--fault", "--duration"):
            i += 2
            continue
        flags.append(argv[i])
        i += 1
    return specs, float(data.get("clock", {}).get("duration", 0.25)), flags


@dataclass
class Outcome:
    """One run's result."""

    name: str
    faults: list[str]
    code: int | None = None
    wall_s: float = 0.0
    hung: bool = False
    orphans: list[str] = field(default_factory=list)
    recording: str = "none"
    explained: bool = False
    why: str = ""
    reactions: list[dict[str, Any]] = field(default_factory=list)


def _alive(marker: str) -> list[str]:
    """Processes whose command line names the path ``marker`` or a path inside it
    (not a sibling that merely starts with the same characters, such as
    ``power-cycle-reinit`` for ``power-cycle``)."""
    proc = subprocess.run(["pgrep", "-af", marker], capture_output=True, text=True)

    def names(line: str) -> bool:
        words = (w for token in line.split()[1:] for w in token.split("="))
        return any(w == marker or w.startswith(marker + "/") for w in words)
    return [line for line in proc.stdout.splitlines()
            if "pgrep" not in line and str(os.getpid()) != line.split()[0] and names(line)]


def _explained(code: int, metrics: dict[str, Any] | None, text: str) -> tuple[bool, str]:
    if code not in (0, 1, 3):
        return False, f"exit code {code}"
    if "Traceback" in text:
        return False, "a traceback"
    if metrics is None:
        ok = code == 1 and "error:" in text
        return ok, text.strip().splitlines()[-1] if text.strip() else "no output"
    v = metrics.get("verdict", {})
    reasons = v.get("reasons", [])
    missing = [r for r in reasons if not v.get("explanations", {}).get(r)]
    if missing:
        return False, f"reasons without explanation: {missing}"
    if code == 0:
        return bool(v.get("valid")), "valid" if v.get("valid") else "exit 0, not valid"
    failed = [r["name"] for r in metrics.get("fault_reactions", []) if not r["passed"]]
    if code == 1:
        return bool(failed) or "error:" in text, "failed: " + ", ".join(failed or ["error"])
    return bool(reasons), "not valid: " + ", ".join(reasons)


def one(out: Path, name: str, faults: list[str], duration_s: float, seed: int,
        timeout_s: float, telemetry: bool, flags: tuple[str, ...] = ()) -> Outcome:
    """Run one schedule and check it."""
    from bench.recording import channels, read_columns

    res = Outcome(name, faults)
    d = out / name
    args = [sys.executable, "-m", "bench.cli", "run", "--out", str(d), "--duration",
            f"{duration_s:g}", "--seed", str(seed), *(a for f in faults for a in ("--fault", f)),
            *flags]
    if not telemetry:
        args.append("--no-telemetry")
    t0 = time.monotonic()
    proc = subprocess.Popen(args, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                            text=True, start_new_session=True)
    try:
        text, _ = proc.communicate(timeout=timeout_s)
    except subprocess.TimeoutExpired:
        res.hung = True
        os.killpg(proc.pid, 9)
        text, _ = proc.communicate()
    res.wall_s = time.monotonic() - t0
    res.code = proc.returncode
    time.sleep(1.0)
    res.orphans = _alive(str(d))
    metrics = None
    if (d / "metrics.json").exists():
        metrics = json.loads((d / "metrics.json").read_text())
        res.reactions = metrics.get("fault_reactions", [])
    rec = d / "recording.mcap"
    if rec.exists():
        try:
            topics = [c.topic for c in channels(rec)]
            state = next((t for t in topics if t.endswith("/state")), None)
            if state is not None:
                read_columns(rec, state.rsplit("/", 2)[-2] + "/state")
            res.recording = "readable"
        except Exception as err:  # any failure to read counts
            res.recording = f"unreadable: {err}"
    elif telemetry and metrics is not None and "settling_time_s" in metrics:
        res.recording = "missing"
    res.explained, res.why = _explained(proc.returncode, metrics, text)
    if res.hung:
        res.explained, res.why = False, "hung"
    return res


def summarize(outcomes: list[Outcome], wall_s: float | None) -> dict[str, Any]:
    """The campaign's counts."""
    codes: dict[str, int] = {}
    for o in outcomes:
        codes[str(o.code)] = codes.get(str(o.code), 0) + 1
    kinds: dict[str, int] = {}
    for o in outcomes:
        for f in o.faults:
            kinds[f.split(":")[0]] = kinds.get(f.split(":")[0], 0) + 1
    return {"runs": len(outcomes), "wall_s": None if wall_s is None else round(wall_s, 1),
            "run_wall_s_sum": round(sum(o.wall_s for o in outcomes), 1),
            "hangs": sum(o.hung for o in outcomes),
            "runs_with_orphans": sum(bool(o.orphans) for o in outcomes),
            "recordings_unreadable": sum(o.recording.startswith(("unreadable", "missing"))
                                         for o in outcomes),
            "recordings_readable": sum(o.recording == "readable" for o in outcomes),
            "unexplained": sum(not o.explained for o in outcomes), "exit_codes": codes,
            "reactions": sum(len(o.reactions) for o in outcomes),
            "reactions_failed": sum(not r["passed"] for o in outcomes for r in o.reactions),
            "faults_by_kind": dict(sorted(kinds.items()))}


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--count", type=int, default=200, help="random schedules (default 200)")
    p.add_argument("-j", "--jobs", type=int, default=2, help="runs at once (default 2)")
    p.add_argument("--seed", type=int, default=1, help="seed of the schedule generator")
    p.add_argument("--duration", type=float, default=0.12,
                   help="simulated s per run (the move ends at 0.11 s)")
    p.add_argument("--timeout", type=float, default=300.0, help="a run longer than this hangs")
    p.add_argument("--scenarios", type=Path, help="run these scenario files' faults instead")
    p.add_argument("--no-telemetry", action="store_true", help="no recorder (faster)")
    p.add_argument("--out", type=Path, default=Path("runs/bench-faults"))
    p.add_argument("--json", type=Path, help="write every outcome here")
    p.add_argument("--only", metavar="NAMES",
                   help="run only these schedules of the campaign (comma-separated names "
                   "such as s0003,s0042; same seed, same schedules)")
    p.add_argument("--summarize", type=Path, metavar="DIR",
                   help="only count the outcomes a (possibly interrupted) campaign logged "
                   "in DIR/outcomes.jsonl")
    args = p.parse_args(argv)
    if args.summarize:
        done = [Outcome(**json.loads(line))
                for line in (args.summarize / "outcomes.jsonl").read_text().splitlines()]
        print(json.dumps(summarize(done, None), indent=1))
        return 0
    rng = random.Random(args.seed)
    jobs: list[tuple[str, list[str], float, tuple[str, ...]]] = []
    if args.scenarios:
        for path in sorted(args.scenarios.glob("*.toml")):
            faults, duration, flags = scenario_faults(path)
            jobs.append((path.stem, faults, duration, tuple(flags)))
    else:
        jobs = [(f"s{i:04d}", random_schedule(rng, args.duration), args.duration, ())
                for i in range(args.count)]
    if args.only:
        wanted = {n.strip() for n in args.only.split(",") if n.strip()}
        unknown = wanted - {job[0] for job in jobs}
        if unknown:
            p.error(f"--only: no schedule named {', '.join(sorted(unknown))}")
        picked = [(i, job) for i, job in enumerate(jobs) if job[0] in wanted]
    else:
        picked = list(enumerate(jobs))
    args.out.mkdir(parents=True, exist_ok=True)
    t0 = time.monotonic()
    with ThreadPoolExecutor(max_workers=args.jobs) as pool:
        futures = [pool.submit(one, args.out, name, faults, duration, i, args.timeout,
                               not args.no_telemetry, flags)
                   for i, (name, faults, duration, flags) in picked]
        outcomes = []
        with (args.out / "outcomes.jsonl").open("w") as log:
            for f in tqdm(as_completed(futures), total=len(futures), desc="fault runs",
                          unit="run"):
                outcomes.append(f.result())
                log.write(json.dumps(outcomes[-1].__dict__) + "\n")
                log.flush()
        outcomes.sort(key=lambda o: o.name)
    wall = time.monotonic() - t0
    summary = summarize(outcomes, wall)
    hung, orphans = summary["hangs"], summary["runs_with_orphans"]
    unreadable, unexplained = summary["recordings_unreadable"], summary["unexplained"]
    if args.scenarios:
        print("| scenario | fault | reaction | measured | verdict |")
        print("|---|---|---|---|---|")
        for o in outcomes:
            for r in o.reactions or [{"name": "-", "passed": False, "measured": o.why}]:
                print(f"| {o.name} | `{', '.join(o.faults)}` | {r['name']} "
                      f"{'ok' if r['passed'] else 'FAILED'} | {r['measured']} | "
                      f"exit {o.code}: {o.why} |")
    for o in outcomes:
        if o.hung or o.orphans or not o.explained or o.recording.startswith("unread"):
            print(f"PROBLEM {o.name} {o.faults}: exit {o.code}, {o.why}, orphans {o.orphans}, "
                  f"recording {o.recording}", file=sys.stderr)
    print(json.dumps(summary, indent=1))
    if args.json:
        args.json.write_text(json.dumps({"summary": summary,
                                         "runs": [o.__dict__ for o in outcomes]}, indent=1))
    return 0 if not (hung or orphans or unreadable or unexplained) else 1


if __name__ == "__main__":
    sys.exit(main())
