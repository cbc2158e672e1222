"""Child processes that die with the process that started them.

An orchestrator (``hilbench run``, ``hilbench conformance``, a
:class:`~bench.embedded_bus.BrokerProcess` owner) starts its children with
:func:`child_env`; each child calls :func:`tie_to_parent` when it first
imports ``bench`` (``bench/__init__.py``), before any heavy import. On
Linux the child asks the kernel for a SIGTERM when its parent dies
(``prctl(PR_SET_PDEATHSIG)``), so even a parent killed with SIGKILL takes
its children along at once: the drive and controller stop, the
recorder finishes its file, the broker removes its socket. If the parent is
already gone when the child gets there, the child stops right away. The
variable is removed from the child's environment, so the child's own
children are not tied to the wrong process.

Where ``prctl`` is missing, the processes fall back to what they did before:
polling ``getppid()`` where they take ``--parent-pid``.

Caveat of the kernel: the signal comes when the *thread* that forked the
child exits. Orchestrators here start children from the thread that waits
for them, so the two end together.
"""

from __future__ import annotations

import ctypes
import ctypes.util
import os
import signal
import sys
from collections.abc import Mapping
from pathlib import Path

#: Name of the environment variable that carries the parent's pid.
ENV = "HILBENCH_PARENT_PID"
_PR_SET_PDEATHSIG = 1


_ROOT = str(Path(__file__).resolve().parents[1])


def child_env(env: Mapping[str, str] | None = None) -> dict[str, str]:
    """The environment for a child process of the bench.

    ``env`` (default: this process's environment) with this process as the
    parent to die with, and this very checkout first on ``PYTHONPATH`` (the
    child must import the same code, whatever its working directory).
    """
    out = dict(os.environ if env is None else env)
    out[ENV] = str(os.getpid())
    path = out.get("PYTHONPATH")
    out["PYTHONPATH"] = _ROOT + (os.pathsep + path if path else "")
    return out


def tie_to_parent() -> bool:
    """Die with the parent named in the environment, if any; True if tied."""
    value = os.environ.pop(ENV, None)
    if value is None:
        return False
    try:
        parent = int(value)
    except ValueError:
        return False
    tied = _set_pdeathsig(signal.SIGTERM)
    if hasattr(signal, "SIGUSR1"):
        # A child that hangs can be asked where (``kill -USR1``): every thread's stack
        # goes to its stderr, which the orchestrator keeps in the run's logs.
        import faulthandler

        faulthandler.register(signal.SIGUSR1, all_threads=True)
    if os.getppid() != parent:
        # The parent died before the request took effect: nobody waits for us.
        os.kill(os.getpid(), signal.SIGTERM)
    return tied


def _set_pdeathsig(sig: int) -> bool:
    if not sys.platform.startswith("linux"):
        return False
    try:
        libc = ctypes.CDLL(ctypes.util.find_library("c") or None, use_errno=True)
        return int(libc.prctl(_PR_SET_PDEATHSIG, int(sig), 0, 0, 0)) == 0
    except (OSError, AttributeError):
        return False
