"""Shared fixtures and the guards that nothing leaks out of a test."""

from __future__ import annotations

import os
import signal
import threading
import zlib
from collections.abc import Callable, Iterator
from pathlib import Path

import can
import pytest

from bench.embedded_bus import BrokerConfig, BrokerProcess
from drive_emulator.node import DriveNode
from drive_emulator.runner import serve

ROOT = Path(__file__).resolve().parents[1]


def pytest_sessionstart(session: pytest.Session) -> None:
    """With ``$HILBENCH_REQUIRE_RING_CORE`` set (CI sets it), a missing compiled
    ring core fails the run instead of skipping its tests: the install is
    allowed to go without it (no compiler), CI is not."""
    if os.environ.get("HILBENCH_REQUIRE_RING_CORE"):
        from bench.embedded_bus import ring

        if ring.load_core() is None:
            raise pytest.UsageError(
                "the ring's compiled core (bench/embedded_bus/_ringcore.c) is not built, and "
                "$HILBENCH_REQUIRE_RING_CORE asks for it: see tools/bootstrap's output")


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


# -- a drive node served from a thread, for tests that break one on purpose ----------


@pytest.fixture(scope="module")
def channel(request: pytest.FixtureRequest) -> Iterator[str]:
    """An embedded-bus broker of the test module's own (its name tells the modules apart)."""
    tag = zlib.crc32(request.module.__name__.encode()) % 10000
    name = f"served{os.getpid()}-{tag}"
    with BrokerProcess(BrokerConfig(channel=name)):
        yield name


@pytest.fixture
def serve_node(channel: str) -> Iterator[Callable[[DriveNode], can.BusABC]]:
    """Serve a node on the channel from a thread; returns a bus for the suite."""
    stop = threading.Event()
    threads: list[threading.Thread] = []
    buses: list[can.BusABC] = []

    def start(node: DriveNode) -> can.BusABC:
        drive_bus = can.Bus(interface="hilbench", channel=channel)
        buses.append(drive_bus)
        thread = threading.Thread(target=serve, args=(drive_bus, node), kwargs={"stop": stop},
                                  name="drive node")
        thread.start()
        threads.append(thread)
        bus = can.Bus(interface="hilbench", channel=channel)
        buses.append(bus)
        return bus

    try:
        yield start
    finally:
        stop.set()
        for thread in threads:
            thread.join(timeout=5.0)
        for bus in buses:
            bus.shutdown()
