"""Files written whole or not at all.

A run's outputs (records, ``metrics.json``, plots) go through a temporary file
beside the target and are renamed into place: on a full disk, or when the
process is killed mid-write, the output is absent rather than half written,
and no temporary file is left behind to look like one.
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path


def write_whole(path: Path, write: Callable[[Path], object]) -> None:
    """Call ``write(tmp)`` on a temporary path beside ``path``, then rename it to ``path``.

    The temporary name keeps the suffix (numpy and matplotlib go by it). Any
    error is raised again after the temporary file is removed.
    """
    tmp = path.with_name(f".{path.stem}.tmp{path.suffix}")
    try:
        write(tmp)
        tmp.replace(path)
    except BaseException:
        tmp.unlink(missing_ok=True)
        raise
