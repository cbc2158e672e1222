"""What every benchmark prints beside its figures: the machine they came from."""

from __future__ import annotations

import contextlib
import os
import platform
from pathlib import Path


def cpu_model() -> str:
    """The CPU's model name and count (Linux), else the platform's processor string."""
    with contextlib.suppress(OSError):
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip() + f" x {os.cpu_count()}"
    return platform.processor() or "unknown CPU"


def load_avg() -> str:
    """The 1, 5 and 15 minute load averages, as ``uptime`` gives them."""
    return " ".join(f"{x:.2f}" for x in os.getloadavg())
