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
import os
import sys
from dataclasses import dataclass

from bench.commands._args import integer

#: Busy-wait of a real-time master before each SYNC (s): covers the overshoot
#: of a sleep (timer slack of 50 us under ordinary scheduling, the wake-up on
#: a loaded machine); benchmarks/README.md has what each setting measured.
DEFAULT_SPIN_S = 200e-6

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
    """

    priority: int = 0
    cpu: int | None = None

    def __post_init__(self) -> None:
        if not 0 <= self.priority <= MAX_PRIORITY:
            raise ValueError(f"real-time priority {self.priority} outside 0..{MAX_PRIORITY}")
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
    """

    policy: str
    priority: int
    cpus: tuple[int, ...]
    refused: tuple[str, ...]

    def to_dict(self) -> dict[str, object]:
        """For metrics.json."""
        return {"policy": self.policy, "priority": self.priority, "cpus": list(self.cpus),
                "refused": list(self.refused)}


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
    (:func:`freeze_heap`) and shorten the interpreter's switch interval
    (:data:`SWITCH_INTERVAL_S`: a publisher or record-writer thread hands the lock
    back within it); return what the thread got."""
    freeze_heap()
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
                   tuple(refused))


def add_arguments(p: argparse.ArgumentParser, cpu_help: str) -> None:
    """``--rt-priority`` and ``--rt-cpu`` for a process with a real-time loop."""
    p.add_argument("--rt-priority", type=integer(ge=0, le=MAX_PRIORITY), default=0,
                   help="real time: run the loop thread SCHED_FIFO at this priority where "
                   "permitted (0 = ordinary scheduling, default)")
    p.add_argument("--rt-cpu", type=integer(ge=-1), default=-1,
                   help=f"real time: pin the loop thread to this CPU ({cpu_help}; "
                   "-1 = no pinning, default)")


def from_args(args: argparse.Namespace) -> Scheduling:
    """The :class:`Scheduling` of :func:`add_arguments`' flags."""
    return Scheduling(args.rt_priority, None if args.rt_cpu < 0 else args.rt_cpu)
