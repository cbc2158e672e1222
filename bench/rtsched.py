"""Scheduling of a real-time loop thread: ``SCHED_FIFO`` and CPU affinity, where permitted.

A real-time run's master and drive loops each ask for what the platform gives
and say what they got; a refusal (no ``CAP_SYS_NICE``, a container that masks
real-time scheduling, no such CPU) is never fatal: the loop runs with ordinary
scheduling and the outcome names the reason, so a run's figures always say
under which scheduling they were measured.

Only the calling thread is changed (Linux applies ``sched_setscheduler`` and
``sched_setaffinity`` with pid 0 to the calling thread), so a publisher thread
started before keeps ordinary scheduling and never competes with the loop.
The kernel's real-time throttling (``/proc/sys/kernel/sched_rt_runtime_us``,
95 % by default) still bounds what a runaway ``SCHED_FIFO`` loop can take.
"""

from __future__ import annotations

import argparse
import gc
import logging
import os
import sys
import time
from array import array
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Protocol

from bench.commands._args import integer, number

#: Busy-wait of a real-time master before each SYNC (s): covers the overshoot
#: of a sleep (timer slack of 50 us under ordinary scheduling, the wake-up on
#: a loaded machine); benchmarks/README.md has what each setting measured.
DEFAULT_SPIN_S = 200e-6

#: Longest poll of a real-time loop for its next frame (s): a FIFO thread that
#: polls longer than the cycle would hold its CPU for good (until the kernel's
#: real-time throttling stops it for 50 ms a second).
MAX_POLL_S = 0.01

#: Highest ``SCHED_FIFO`` priority the bench asks for: above interrupt threads
#: (50) would starve the network stack the bus runs on.
MAX_PRIORITY = 49


@dataclass(frozen=True)
class Scheduling:
    """What a loop thread asked for.

    Attributes
    ----------
    priority : ``SCHED_FIFO`` priority (1-49); 0 = ordinary scheduling
    cpu : the CPU to pin the thread to; None = wherever the kernel likes
    poll_s : how long the loop polls the bus for a frame it expects before it
        sleeps in the receive (s; 0 = sleep at once; :func:`receive`): the
        master's TPDOs after its SYNC, the drive's SYNC around when it is due
    """

    priority: int = 0
    cpu: int | None = None
    poll_s: float = 0.0

    def __post_init__(self) -> None:
        if not 0 <= self.priority <= MAX_PRIORITY:
            raise ValueError(f"real-time priority {self.priority} outside 0..{MAX_PRIORITY}")
        if not 0.0 <= self.poll_s <= MAX_POLL_S:
            raise ValueError(f"poll of {self.poll_s * 1e6:g} us outside 0..{MAX_POLL_S * 1e6:g}")
        if self.cpu is not None and self.cpu < 0:
            raise ValueError(f"CPU {self.cpu} must not be negative")


@dataclass(frozen=True)
class Granted:
    """What a loop thread got.

    Attributes
    ----------
    policy : "fifo" or "other"
    priority : its real-time priority (0 under ordinary scheduling)
    cpus : its affinity
    refused : one reason per request the system refused (empty: all went through)
    poll_us : the poll of :attr:`Scheduling.poll_s` (us; polling needs no permission)
    """

    policy: str
    priority: int
    cpus: tuple[int, ...]
    refused: tuple[str, ...]
    poll_us: float = 0.0

    def to_dict(self) -> dict[str, object]:
        """For metrics.json."""
        return {"policy": self.policy, "priority": self.priority, "cpus": list(self.cpus),
                "refused": list(self.refused), "poll_us": self.poll_us}


def freeze_heap() -> None:
    """Move every object alive into the collector's permanent generation
    (:func:`gc.freeze`, which costs no walk of the heap): the imports and the set-up
    of a process (numpy, scipy, python-control, the object dictionary) are hundreds
    of thousands of objects that a full collection would otherwise walk mid-loop, a
    pause of milliseconds at a random cycle. No collection first: that alone takes
    tens of milliseconds with python-control loaded, and the loop is about to start.
    Objects the loop creates afterwards are collected as usual."""
    gc.freeze()


#: How long another thread of the process may keep the interpreter lock once the
#: loop thread waits for it (s; Python's default is 5 ms, five 1 ms cycles).
SWITCH_INTERVAL_S = 50e-6


def apply(want: Scheduling) -> Granted:
    """Apply ``want`` to the calling thread as far as permitted, freeze the heap
    (:func:`freeze_heap`), switch the cyclic garbage collector off and shorten the
    interpreter's switch interval (:data:`SWITCH_INTERVAL_S`: a publisher or
    record-writer thread hands the lock back within it); return what the thread got.

    Without the collector the loop's objects are still freed by reference counting
    as they go (a cycle's frames and records form no reference cycles); a real-time
    master collected about 11 times a second otherwise (generation 0 after 700
    allocations, tens to hundreds of microseconds each, more for generation 1), at
    random cycles. The process ends with the run; :func:`collect_again` turns the
    collector back on for one that goes on."""
    freeze_heap()
    gc.disable()
    sys.setswitchinterval(SWITCH_INTERVAL_S)
    refused: list[str] = []
    if want.cpu is not None:
        try:
            os.sched_setaffinity(0, {want.cpu})
        except OSError as err:
            refused.append(f"affinity to CPU {want.cpu}: {err.strerror or err}")
    if want.priority:
        try:
            os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(want.priority))
        except OSError as err:
            refused.append(f"SCHED_FIFO priority {want.priority}: {err.strerror or err} "
                           "(needs CAP_SYS_NICE or an RLIMIT_RTPRIO that allows it)")
    policy = os.sched_getscheduler(0)
    return Granted("fifo" if policy == os.SCHED_FIFO else "other",
                   os.sched_getparam(0).sched_priority, tuple(sorted(os.sched_getaffinity(0))),
                   tuple(refused), round(want.poll_s * 1e6, 3))


def collect_again() -> None:
    """The cyclic garbage collector on again after :func:`apply`."""
    gc.enable()


def add_arguments(p: argparse.ArgumentParser, cpu_help: str) -> None:
    """``--rt-priority`` and ``--rt-cpu`` for a process with a real-time loop."""
    p.add_argument("--rt-priority", type=integer(ge=0, le=MAX_PRIORITY), default=0,
                   help="real time: run the loop thread SCHED_FIFO at this priority where "
                   "permitted (0 = ordinary scheduling, default)")
    p.add_argument("--rt-cpu", type=integer(ge=-1), default=-1,
                   help=f"real time: pin the loop thread to this CPU ({cpu_help}; "
                   "-1 = no pinning, default)")
    p.add_argument("--rt-poll-us", type=number(ge=0, le=MAX_POLL_S * 1e6, unit=" us"),
                   default=0.0, help=POLL_HELP)


#: What ``--rt-poll-us`` does, for every command that has it.
POLL_HELP = ("real time: wait for the next frame by polling the bus instead of sleeping in "
             "the receive, for up to this long: the master after each SYNC for its TPDOs, "
             "the drive from this long before the next SYNC is due until this long after; "
             "a frame is then taken without a wake-up, at the price of the CPU while it "
             "polls (for a loop with a CPU of its own: with --rt-priority and a CPU; "
             "0 = sleep, default)")


def from_args(args: argparse.Namespace) -> Scheduling:
    """The :class:`Scheduling` of :func:`add_arguments`' flags."""
    return Scheduling(args.rt_priority, None if args.rt_cpu < 0 else args.rt_cpu,
                      args.rt_poll_us * 1e-6)


#: A directory to write the per-stage time stamps of a real-time loop to
#: (:class:`StageLog`); unset, nothing is logged.
ENV_STAGES = "HILBENCH_RT_STAGES"


class StageLog:
    """Per-cycle time stamps (CLOCK_MONOTONIC s, shared by all processes) of a
    real-time loop's stages, for finding where a cycle's round trip goes
    (``benchmarks/bench_realtime.py --stages``).

    Each column is an :class:`array.array` of doubles; a loop binds the columns'
    ``append`` once and calls it per cycle (a fraction of a microsecond).
    :meth:`save` writes them as ``<role>-<pid>.npz`` into the directory.
    """

    def __init__(self, directory: Path, role: str, columns: tuple[str, ...]) -> None:
        self.path = directory / f"{role}-{os.getpid()}.npz"
        self.columns = {name: array("d") for name in columns}
        # Column "gc": when a garbage collection started (the loop should see none
        # of generation 2, whose walk of the heap is a stall of milliseconds).
        collections = self.columns["gc"] = array("d")
        self._gc_generation = generations = array("d")
        clock = time.perf_counter

        def on_gc(phase: str, info: dict[str, int]) -> None:
            if phase == "start":
                collections.append(clock())
                generations.append(info["generation"])
        self._on_gc = on_gc
        gc.callbacks.append(on_gc)

    def add(self, name: str) -> Callable[[float], None]:
        """The append method of column ``name``."""
        return self.columns[name].append

    def save(self) -> None:
        """Write the columns (errors logged, never raised: a measurement aid)."""
        import numpy as np

        if self._on_gc in gc.callbacks:
            gc.callbacks.remove(self._on_gc)
        try:
            columns: dict[str, Any] = {k: np.array(v, dtype=float)
                                       for k, v in self.columns.items()}
            columns["gc_generation"] = np.array(self._gc_generation, dtype=float)
            np.savez(self.path, **columns)
        except OSError as err:
            logging.getLogger(__name__).warning("cannot write %s: %s", self.path, err)


def stage_log(role: str, columns: tuple[str, ...]) -> StageLog | None:
    """A :class:`StageLog` when ``$HILBENCH_RT_STAGES`` names a directory, else None."""
    where = os.environ.get(ENV_STAGES)
    if not where:
        return None
    return StageLog(Path(where), role, columns)



class _Receiver(Protocol):
    def recv(self, timeout: float | None = None) -> Any: ...


def receive(bus: _Receiver, deadline_s: float, poll_until_s: float,
            clock: Callable[[], float] = time.perf_counter) -> Any:
    """The next frame of ``bus`` by ``deadline_s`` (on ``clock``; None if none came):
    polled for (``recv(timeout=0)``, no sleep) until ``poll_until_s``, then waited
    for asleep in ``bus.recv`` for the rest.

    A frame that arrives while polling is taken without a wake-up: the process
    never left its CPU, which on a virtual machine also spares the wake-up of an
    idle virtual CPU. This is how a loop with a CPU of its own waits (a FIFO
    thread pinned to a core), at the price of that core's time while it polls.
    With ``poll_until_s`` past it is a plain receive.
    """
    recv = bus.recv
    now = clock()
    end = min(poll_until_s, deadline_s)
    while now < end:
        msg = recv(timeout=0.0)
        if msg is not None:
            return msg
        now = clock()
    return recv(timeout=max(0.0, deadline_s - now))


def broker_priority(loop_priority: int, data_path: str) -> int:
    """The ``SCHED_FIFO`` priority of a real-time run's embedded bus broker, beside
    loops at ``loop_priority``.

    On the ``socket`` path every frame passes through the broker: one above the
    loops, so that it never waits for a loop thread to give up a CPU (a FIFO thread
    is not preempted by one of its own priority). On the ``ring`` path the frames
    bypass it and it reads behind them in bulk every few milliseconds: one below
    the loops, so that such a read never holds a CPU a loop thread wakes up on,
    and still ahead of every ordinary process (it must keep up with the ring).
    """
    if data_path == "ring":
        return max(1, loop_priority - 1)
    return min(MAX_PRIORITY, loop_priority + 1)
