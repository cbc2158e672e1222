"""Shared fixtures and the guards that nothing leaks out of a test."""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Iterator
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]


def _children() -> set[int]:
    """Pids of this process's live children (Linux /proc)."""
    me = os.getpid()
    pids = set()
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            with open(f"/proc/{entry}/stat") as f:
                fields = f.read().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == me and fields[0] != "Z":
            pids.add(int(entry))
    return pids


@pytest.fixture(autouse=True)
def no_leaks() -> Iterator[None]:
    """Fail a test that leaves a thread or a child process running."""
    threads_before = set(threading.enumerate())
    children_before = _children()
    yield
    for t in set(threading.enumerate()) - threads_before:
        t.join(timeout=5.0)
    leaked_threads = [t.name for t in set(threading.enumerate()) - threads_before if t.is_alive()]
    leaked = _children() - children_before
    # The leak fails this test only: killed and reaped here, a leaked child cannot
    # run on into later tests (or warn from a Popen collected during one of them).
    for pid in leaked:
        try:
            os.kill(pid, signal.SIGKILL)
            os.waitpid(pid, 0)
        except (ProcessLookupError, ChildProcessError):
            pass
    assert not leaked_threads, f"threads left running: {leaked_threads}"
    assert not leaked, f"child processes left running: {sorted(leaked)}"


@pytest.fixture
def run_dir(tmp_path: Path) -> Path:
    """An output directory for a bench run."""
    d = tmp_path / "run"
    return d
