"""Golden recordings: reference runs committed in ``recordings/`` and replayed in CI.

Each golden recording is listed in the manifest beside it
(``recordings/golden.json``) with the ``hilbench run`` arguments that made
it, so that it can be made again on purpose (:func:`rerecord`) when a change
to the physics, the protocol or a law is intended. The runs are lockstep:
the same command gives the same drive frames, so re-recording an unchanged
bench is a no-op as far as the drive-side replay can tell. The recording's
run-specific metadata (output directory, socket paths, start time) differs
between two recordings of one command; nothing that is compared reads it.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

from bench.atomic import write_whole
from bench.replay.trace import TraceError

MANIFEST = "golden.json"
#: Options of ``hilbench run`` that the re-recording chooses itself: where the run goes.
_OWN_OPTIONS = ("--out", "--recording", "--no-recorder", "--no-telemetry")


@dataclass(frozen=True)
class Golden:
    """One golden recording and how it was made.

    Attributes
    ----------
    path : the recording (``.mcap``)
    run_args : the arguments of ``hilbench run`` that made it (without ``--out``)
    purpose : what it guards, in one line
    """

    path: Path
    run_args: tuple[str, ...]
    purpose: str

    @property
    def command(self) -> str:
        """The command line that makes it, as the README gives it."""
        return " ".join(("hilbench", "run", *self.run_args))


def load_manifest(directory: Path) -> list[Golden]:
    """The golden recordings listed in ``directory/golden.json``, in the manifest's order.

    Raises
    ------
    TraceError
        No manifest, or one that does not say how each recording is made.
    """
    path = directory / MANIFEST
    try:
        data = json.loads(path.read_text())
    except FileNotFoundError as err:
        raise TraceError(f"{directory} has no {MANIFEST}: not a directory of golden "
                         "recordings (it says how each was made)") from err
    except (OSError, json.JSONDecodeError) as err:
        raise TraceError(f"{path}: unreadable manifest: {err}") from err
    entries = data.get("recordings") if isinstance(data, dict) else None
    if not isinstance(entries, dict):
        raise TraceError(f"{path}: no 'recordings' table")
    out = []
    for name, entry in entries.items():
        args = entry.get("run") if isinstance(entry, dict) else None
        if not (isinstance(args, list) and all(isinstance(a, str) for a in args)):
            raise TraceError(f"{path}: {name}: 'run' must be the list of hilbench run arguments")
        own = [a for a in args if a.split("=")[0] in _OWN_OPTIONS]
        if own:
            raise TraceError(f"{path}: {name}: {own[0]} is chosen by the re-recording; "
                             "leave it out")
        out.append(Golden(directory / name, tuple(args), str(entry.get("purpose", ""))))
    return out


def find(path: Path) -> Golden:
    """The manifest entry of the golden recording ``path``.

    Raises
    ------
    TraceError
        ``path`` is not listed in the manifest of its directory.
    """
    for golden in load_manifest(path.parent):
        if golden.path.resolve() == path.resolve():
            return golden
    raise TraceError(f"{path} is not listed in {path.parent / MANIFEST}; --update re-runs "
                     "the command a golden recording was made with, and this one has none")


def rerecord(golden: Golden, workdir: Path, timeout_s: float = 600.0) -> Path:
    """Run the golden recording's command again, into ``workdir``; the new recording.

    The run is a real bench run (broker, drive, controller and recorder as
    separate processes), as the recording was made.

    Raises
    ------
    TraceError
        The run did not complete with a valid result (exit code other than 0):
        a golden recording is never replaced by one that is not valid.
    """
    out = workdir / golden.path.stem
    cmd = [sys.executable, "-m", "bench.cli", "run", *golden.run_args, "--out", str(out)]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s,
                              env={**os.environ})
    except subprocess.TimeoutExpired as err:
        raise TraceError(f"{golden.command}: did not end within {timeout_s:g} s") from err
    if proc.returncode != 0:
        last = (proc.stderr.strip() or proc.stdout.strip()).splitlines()[-1:] or [""]
        raise TraceError(f"{golden.command}: exit {proc.returncode} ({last[0]}); "
                         f"{golden.path} is left as it was")
    return out / "recording.mcap"


def replace_with(golden: Golden, new: Path) -> None:
    """Put ``new`` in place of the golden recording, whole or not at all."""
    write_whole(golden.path, lambda tmp: shutil.copyfile(new, tmp))


def temporary_workdir() -> tempfile.TemporaryDirectory[str]:
    """Where a re-recording runs (removed afterwards)."""
    return tempfile.TemporaryDirectory(prefix="hilbench-golden-")
