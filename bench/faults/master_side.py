"""Master-side faults: what a fault schedule does to the built-in master.

``stall``
    At the window's first cycle the master sleeps ``ms`` of wall time between
    two cycles: no SYNC, no RPDO, no heartbeat. In lockstep the simulated
    world waits with it (nothing the drive simulates can notice); in real
    time the drive sees SYNCs and RPDOs missing (``missing_rpdo_cycles``,
    EMCY 0x8250 after 10 in a row).
``master-die``
    At the window's first cycle the master process kills itself with SIGKILL:
    no safe stop, no record; the run's orchestrator must notice and clean up.
"""

from __future__ import annotations

import os
import signal
import time
from collections.abc import Callable

from bench.faults.spec import MASTER, FaultSpec


def master_hook(specs: tuple[FaultSpec, ...], ts_s: float,
                seed: int = 0) -> Callable[[int], None] | None:
    """A ``Master.fault_hook`` for the master-side faults of ``specs`` (None if none)."""
    import random

    faults = [(s, s.window(ts_s, seed)) for s in specs if s.side == MASTER]
    if not faults:
        return None
    rngs = [random.Random(w.seed) for _, w in faults]
    was = [False] * len(faults)

    def hook(cycle: int) -> None:
        for i, (spec, window) in enumerate(faults):
            active = window.active(cycle) and (window.p >= 1.0 or rngs[i].random() < window.p)
            opening, was[i] = active and not was[i], active
            if not opening:
                continue
            if spec.kind == "stall":
                time.sleep(spec.params["ms"] / 1000.0)
            elif spec.kind == "master-die":
                os.kill(os.getpid(), signal.SIGKILL)
    return hook
