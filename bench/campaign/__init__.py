"""Campaigns: many scenario cells, each a whole ``hilbench run`` in its own processes.

One function, :func:`run_job`, turns a :class:`Job` (the cell's run flags and its
scenario record) into an :class:`Outcome` (exit code, metrics, criteria); it is
a pure-ish function of the job, so the local pool (:func:`run_local`, threads
that each drive one ``hilbench run`` process) and a Dask cluster
(:func:`run_dask`, one task per cell, after Dask's futures API) run the same
thing and give the same verdicts: a lockstep run is deterministic.

Every cell on the embedded bus gets a channel of its own, so cells never meet;
cells on any other interface share that bus and run one at a time on it.
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Callable, Iterator
from concurrent.futures import ThreadPoolExecutor, as_completed
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from bench.commands._args import EXIT_OK
from bench.lifeline import child_env

#: Files of a run brought back from a worker that shares no directory with the client.
RETURNED = ("metrics.json", "run.png", "recording.mcap", "drive.rec", "controller.rec",
            "run.log", "drive.log", "controller.log", "recorder.log")
#: A cell that has not finished after this long is stopped (s, times the timing slack).
CELL_TIMEOUT_S = 900.0


@dataclass(frozen=True)
class Job:
    """One cell of a campaign, as a worker needs it.

    Attributes
    ----------
    index : position in the campaign
    name : the cell's name (``scenario[load=10,law=hinf]``)
    argv : its ``hilbench run`` flags (paths already absolute), without ``--out``
    record : the scenario record stored in its recording and metrics.json
    dir_name : its run directory's name
    results : a directory the worker writes into (shared with the client), or None:
        the worker runs in a temporary directory and sends the files back
    """

    index: int
    name: str
    argv: tuple[str, ...]
    record: dict[str, Any]
    dir_name: str
    results: str | None = None


@dataclass
class Outcome:
    """What a cell gave."""

    index: int
    name: str
    exit_code: int
    metrics: dict[str, Any] | None
    wall_s: float
    out_dir: str
    host: str = ""
    error: str | None = None
    runner_pid: int = 0
    files: dict[str, bytes] = field(default_factory=dict)
    expect_exit: int = EXIT_OK

    def summary(self) -> dict[str, Any]:
        """JSON-ready: who ran it where, how long, and the verdict."""
        return {"index": self.index, "name": self.name, "passed": self.passed,
                "exit_code": self.exit_code, "wall_s": self.wall_s, "out_dir": self.out_dir,
                "host": self.host, "runner_pid": self.runner_pid, "error": self.error,
                "failures": self.failures()}

    @property
    def passed(self) -> bool:
        """The run ended as its scenario expects (``[scenario] expect_exit``; by default
        valid with every criterion passed)."""
        return self.exit_code == self.expect_exit

    def failures(self) -> list[str]:
        """Why it did not pass, one line per reason (criterion: limit, measured)."""
        if self.passed:
            return []
        out = [] if self.expect_exit == EXIT_OK else [
            f"hilbench run exited with code {self.exit_code}, the scenario expects "
            f"{self.expect_exit} (expect_exit)"]
        out += [f"criterion {r['name']}: limit {r['limit']}, measured {_fmt(r['measured'])}: "
               f"{r['reason']}" for r in (self.metrics or {}).get("criteria", [])
               if not r["passed"]]
        v = (self.metrics or {}).get("verdict") or {}
        out += [f"not valid: {v.get('explanations', {}).get(r, r)}"
                for r in v.get("reasons", [])]
        if not out:
            out.append(self.error or f"hilbench run exited with code {self.exit_code}")
        return out


def _fmt(value: Any) -> str:
    return f"{value:.6g}" if isinstance(value, float) else str(value)


def dir_name(index: int, name: str) -> str:
    """A run directory's name for a cell: its index and a file-safe form of its name."""
    return f"{index:02d}-" + re.sub(r"[^A-Za-z0-9_.=-]+", "-", name).strip("-")[:80]


def run_job(job: Job) -> Outcome:
    """Run one cell: ``hilbench run`` in its own processes; its outcome and, when the
    worker shares no directory with the client, its files."""
    import socket

    started = time.monotonic()
    tmp = None
    if job.results is not None:
        out = Path(job.results) / job.dir_name
    else:
        tmp = Path(tempfile.mkdtemp(prefix="hilbench-cell-"))
        out = tmp / job.dir_name
    out.mkdir(parents=True, exist_ok=True)
    record_path = out / "scenario.json"
    record_path.write_text(json.dumps(job.record))
    argv = [sys.executable, "-m", "bench.cli", "run", *job.argv,
            "--scenario-record", str(record_path), "--out", str(out)]
    error = None
    try:
        with open(out / "run.log", "wb") as log:
            proc = subprocess.Popen(argv, stdout=log, stderr=subprocess.STDOUT,
                                    stdin=subprocess.DEVNULL, env=child_env())
            with _owned(proc):
                try:
                    code = proc.wait(timeout=CELL_TIMEOUT_S)
                except subprocess.TimeoutExpired:
                    proc.kill()
                    proc.wait()
                    code, error = 1, f"the run did not finish within {CELL_TIMEOUT_S:.0f} s"
        metrics = None
        with contextlib.suppress(OSError, ValueError):
            metrics = json.loads((out / "metrics.json").read_text())
        if code != EXIT_OK and error is None:
            error = _last_error(out / "run.log")
        files: dict[str, bytes] = {}
        if tmp is not None:
            files = _returned(out)
        return Outcome(job.index, job.name, code, metrics, time.monotonic() - started,
                       str(out), socket.gethostname(), error, os.getpid(), files,
                       int(job.record.get("expect_exit", EXIT_OK)))
    finally:
        if tmp is not None:
            shutil.rmtree(tmp, ignore_errors=True)


def _returned(out: Path) -> dict[str, bytes]:
    """The :data:`RETURNED` files of a run directory (a record directory file by file),
    by their path relative to it."""
    files: dict[str, bytes] = {}
    for name in RETURNED:
        path = out / name
        if path.is_file():
            files[name] = path.read_bytes()
        elif path.is_dir():
            files.update({str(f.relative_to(out)): f.read_bytes()
                          for f in sorted(path.rglob("*")) if f.is_file()})
    return files


#: The ``hilbench run`` processes this process is waiting for (stopped on Ctrl-C).
_RUNNING: set[subprocess.Popen[bytes]] = set()
_LOCK = threading.Lock()


@contextlib.contextmanager
def _owned(proc: subprocess.Popen[bytes]) -> Iterator[None]:
    with _LOCK:
        _RUNNING.add(proc)
    try:
        yield
    finally:
        with _LOCK:
            _RUNNING.discard(proc)
        if proc.poll() is None:
            proc.kill()
            proc.wait()


def stop_all(timeout_s: float = 10.0) -> None:
    """Interrupt every run this process started and wait for them (Ctrl-C)."""
    import signal

    with _LOCK:
        procs = list(_RUNNING)
    for p in procs:
        with contextlib.suppress(ProcessLookupError):
            p.send_signal(signal.SIGINT)
    deadline = time.monotonic() + timeout_s
    for p in procs:
        try:
            p.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            p.kill()
            p.wait()


def _last_error(log: Path) -> str | None:
    with contextlib.suppress(OSError):
        lines = [ln for ln in log.read_text(errors="replace").splitlines() if ln.strip()]
        errors = [ln for ln in lines if ln.startswith("error:")]
        return (errors or lines)[-1] if (errors or lines) else None
    return None


def run_local(jobs: list[Job], workers: int, serial: Callable[[Job], str | None],
              on_done: Callable[[Outcome], None]) -> list[Outcome]:
    """Run ``jobs`` on this machine, ``workers`` at a time; ``serial(job)`` names a bus
    the job must have alone (None: the job has a channel of its own)."""
    locks: dict[str, threading.Lock] = {}
    for job in jobs:
        key = serial(job)
        if key is not None:
            locks.setdefault(key, threading.Lock())

    def one(job: Job) -> Outcome:
        key = serial(job)
        if key is None:
            return run_job(job)
        with locks[key]:
            return run_job(job)

    outcomes = []
    with ThreadPoolExecutor(max_workers=max(1, min(workers, len(jobs)))) as pool:
        futures = [pool.submit(one, j) for j in jobs]
        try:
            for fut in as_completed(futures):
                outcome = fut.result()
                outcomes.append(outcome)
                on_done(outcome)
        except KeyboardInterrupt:
            for f in futures:
                f.cancel()
            stop_all()
            raise
    return sorted(outcomes, key=lambda o: o.index)


def run_dask(jobs: list[Job], scheduler: str, on_done: Callable[[Outcome], None],
             local_results: Path) -> list[Outcome]:
    """Run ``jobs`` as tasks on the Dask cluster at ``scheduler``; files that come back
    go under ``local_results``."""
    from distributed import Client, as_completed

    outcomes = []
    with Client(scheduler, timeout="30s") as client:
        futures = client.map(run_job, jobs, pure=False, key=[f"hilbench-{os.getpid()}-"
                                                             f"{j.dir_name}" for j in jobs])
        try:
            for fut in as_completed(futures):
                outcome: Outcome = fut.result()
                if outcome.files:
                    out = local_results / jobs[outcome.index].dir_name
                    out.mkdir(parents=True, exist_ok=True)
                    for name, data in outcome.files.items():
                        if Path(name).is_absolute() or ".." in Path(name).parts:
                            continue  # only files inside the run directory come back
                        (out / name).parent.mkdir(parents=True, exist_ok=True)
                        (out / name).write_bytes(data)
                    outcome.out_dir, outcome.files = str(out), {}
                outcomes.append(outcome)
                on_done(outcome)
        except KeyboardInterrupt:
            client.cancel(futures)
            raise
    return sorted(outcomes, key=lambda o: o.index)

