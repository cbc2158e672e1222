"""``hilbench test``: scenario files (and their matrices) as a campaign with verdicts."""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from pathlib import Path
from typing import Any

from bench.atomic import write_whole
from bench.commands._args import (
    EXIT_FAILED,
    EXIT_OK,
    EXIT_USAGE,
    integer,
    writable_dir,
    writable_file,
)
from protocols.errors import ConfigError

HELP_EXIT = ("Exit codes: 0 every cell (and relation) passed; 1 a cell failed a criterion, "
             "was not valid or did not run (the line and the JUnit failure say why); 2 bad "
             "input (a scenario file that cannot run: file, line, key and reason; nothing "
             "was started); 130 interrupted.")


def add_subparser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``test``."""
    p = sub.add_parser(
        "test", help="run scenario files as a campaign: verdicts, JUnit, a report",
        description="Run every scenario file given (a directory: its *.toml files), each "
        "[matrix] expanded into cells, each cell a whole `hilbench run` in its own processes "
        "and on its own bus channel; check each cell's [criteria] and each [[relation]] "
        "between cells. One line per cell as it finishes and a progress bar; a JUnit XML "
        "(--junit) and a report directory with a summary table in Markdown and HTML linking "
        "each run's plot and recording. Every file is checked before anything starts. "
        "Scenario files: docs/scenarios.md.",
        epilog=HELP_EXIT,
    )
    p.add_argument("paths", nargs="*", type=Path, metavar="PATH",
                   help="scenario files or directories of them (default: scenarios/)")
    p.add_argument("-j", "--jobs", type=integer(ge=1), default=os.cpu_count() or 1,
                   help="cells in parallel on this machine (default: the core count, "
                   "%(default)s)")
    p.add_argument("--junit", type=Path, metavar="FILE", help="write JUnit XML here")
    p.add_argument("--report", type=Path, metavar="DIR",
                   help="write summary.md and summary.html here (default: the results "
                   "directory)")
    p.add_argument("--results", type=Path, metavar="DIR",
                   help="the cells' run directories (default: runs/test-<time>); with "
                   "--scheduler a directory every worker shares, or else the files come "
                   "back to this machine")
    p.add_argument("--scheduler", metavar="tcp://HOST:PORT",
                   help="run each cell as a task on this Dask distributed cluster (its "
                   "workers need hilbench installed) instead of the local pool")
    p.add_argument("--shared-results", action="store_true",
                   help="with --scheduler: the workers write into --results themselves (a "
                   "shared file system) instead of sending the files back")
    p.add_argument("--list", action="store_true", help="list the cells and exit")
    p.add_argument("--keys", action="store_true",
                   help="list every scenario key (one per `hilbench run` flag) and exit")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)


def scenario_files(paths: list[Path]) -> list[Path]:
    """The files of ``paths`` (directories: their ``*.toml``, sorted)."""
    files: list[Path] = []
    for p in paths:
        if p.is_dir():
            found = sorted(p.rglob("*.toml"))
            if not found:
                raise ConfigError(f"{p}: no scenario files (*.toml) in it")
            files += found
        elif p.is_file():
            files.append(p)
        else:
            raise ConfigError(f"{p}: no such file or directory")
    return files


def plan(files: list[Path], results: Path | None) -> tuple[list[Any], list[Any], list[Any]]:
    """Load every file; the scenario files, the jobs and the bus each job needs alone."""
    from bench.campaign import Job, dir_name
    from bench.scenario import load, run_parser

    parser = run_parser()
    loaded: list[Any] = []
    jobs: list[Any] = []
    serial: list[str | None] = []
    for f in files:
        sf = load(f)
        loaded.append(sf)
        for cell in sf.cells:
            i = len(jobs)
            args = parser.parse_args(cell.argv)
            argv = list(cell.argv)
            if args.interface == "hilbench":
                # A channel of its own: cells never share a bus, here or on a worker.
                argv += ["--channel", f"t{os.getpid()}c{i}"]
                serial.append(None)
            else:
                serial.append(f"{args.interface}:{args.channel}")
            record = sf.record(cell)
            jobs.append(Job(i, cell.name, tuple(argv), record, dir_name(i, cell.name),
                            str(results) if results is not None else None))
    return loaded, jobs, serial


def _line(o: Any) -> str:
    m = o.metrics or {}
    what = ""
    if m:
        over, st = m.get("overshoot_deg"), m.get("settling_time_s")
        what = (f"overshoot {'n/a' if over is None else f'{over * 1000:.1f} mdeg'}, settling "
                f"{'-' if st is None else f'{st * 1000:.0f} ms'}")
    where = f" on {o.host}" if o.host else ""
    head = f"{'PASS' if o.passed else 'FAIL'}  {o.name}  ({o.wall_s:.1f} s{where})"
    if o.passed:
        return f"{head}  {what}"
    return head + "".join(f"\n      {f}" for f in o.failures())


def _run(args: argparse.Namespace) -> int:
    from tqdm import tqdm

    from bench.campaign import Outcome, run_dask, run_local
    from bench.campaign.report import cases_of, write_junit, write_report
    from bench.scenario.criteria import evaluate_relation

    if args.keys:
        from bench.scenario import dump_keys

        print(dump_keys())
        return EXIT_OK
    paths = args.paths or [Path("scenarios")]
    files = scenario_files(paths)
    results = (args.results or Path("runs") / f"test-{time.strftime('%Y%m%d-%H%M%S')}")
    shared = args.scheduler is None or args.shared_results
    if args.shared_results and args.scheduler is None:
        raise ConfigError("--shared-results needs --scheduler")
    loaded, jobs, serial = plan(files, results.resolve() if shared else None)
    if args.list:
        for j in jobs:
            print(f"{j.name}: hilbench run {' '.join(j.argv)}")
        return EXIT_OK
    report = args.report or results
    writable_dir(results, "results directory")
    writable_dir(report, "report directory")
    if args.junit is not None:
        writable_file(args.junit, "JUnit file")
    if args.scheduler is not None and not args.scheduler.startswith(("tcp://", "tls://")):
        raise ConfigError(f"--scheduler {args.scheduler}: expected tcp://HOST:PORT")
    bar = None if args.quiet else tqdm(total=len(jobs), desc="test", unit="run",
                                      file=sys.stderr)

    def done(o: Outcome) -> None:
        text = _line(o)
        if bar is not None:
            bar.write(text, file=sys.stdout)
            bar.update(1)
        else:
            print(text, flush=True)

    where = args.scheduler or f"{min(args.jobs, len(jobs))} local workers"
    print(f"{len(jobs)} cells from {len(files)} scenario files on {where}; runs in {results}/")
    started = time.monotonic()
    try:
        if args.scheduler is not None:
            outcomes = run_dask(jobs, args.scheduler, done, results)
        else:
            by_job = dict(zip((j.index for j in jobs), serial, strict=True))
            outcomes = run_local(jobs, args.jobs, lambda j: by_job[j.index], done)
    finally:
        if bar is not None:
            bar.close()
    wall = time.monotonic() - started
    cases = []
    first = 0
    for sf in loaded:
        mine = outcomes[first:first + len(sf.cells)]
        first += len(sf.cells)
        pairs = [(cell.matrix, o.metrics or {}) for cell, o in zip(sf.cells, mine, strict=True)]
        relations = [r for rel in sf.relations for r in evaluate_relation(rel, pairs)]
        for r in relations:
            print(f"{'PASS' if r['passed'] else 'FAIL'}  {sf.name}: {r['name']}: {r['reason']}")
        cases += cases_of(str(sf.path), mine, relations)
    failed = [c for c in cases if not c.passed]
    summary = {"where": where, "wall_s": wall, "cells": [o.summary() for o in outcomes],
               "relations": [c.__dict__ | {"outcome": None} for c in cases
                             if c.outcome is None]}
    text = json.dumps(summary, indent=1)
    write_whole(results / "campaign.json", lambda tmp: tmp.write_text(text))
    note = f"{len(jobs)} cells in {wall:.1f} s on {where}."
    written = write_report(report, cases, "hilbench test", note)
    if args.junit is not None:
        write_junit(args.junit, cases)
        written.append(args.junit)
    print(f"{len(cases) - len(failed)} of {len(cases)} passed in {wall:.1f} s; report: "
          f"{', '.join(str(p) for p in written)}")
    if any(o.exit_code == EXIT_USAGE for o in outcomes):
        print("error: a cell's run refused its arguments (see its run.log)", file=sys.stderr)
        return EXIT_USAGE
    return EXIT_FAILED if failed else EXIT_OK
