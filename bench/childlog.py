"""A child process's output: into its log file while the disk takes it, and its last
lines in memory, so the run can say why a child failed (the runner's children, the
program under a controller replay)."""

from __future__ import annotations

import contextlib
import subprocess
import threading
from collections import deque
from pathlib import Path
from typing import IO, Any


class LogTee:
    """A child's output, into its log file while the disk takes it and its last lines
    in memory: a full disk (or a log file that cannot be written at all) never hides
    why a process failed."""

    def __init__(self, path: Path, keep: int = 50) -> None:
        self.path = path
        self.lines: deque[str] = deque(maxlen=keep)
        self._thread: threading.Thread | None = None
        self._file: IO[bytes] | None = None
        with contextlib.suppress(OSError):  # then the lines are kept in memory only
            self._file = open(path, "wb")  # noqa: SIM115 - closed by the pump or close()

    def start(self, args: list[str], env: dict[str, str], **popen: Any
              ) -> subprocess.Popen[bytes]:
        """Start the child with its stdout and stderr into this tee (``popen``: more
        :class:`subprocess.Popen` arguments)."""
        proc = subprocess.Popen(args, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, **popen)
        assert proc.stdout is not None
        self._thread = threading.Thread(target=self._pump, args=(proc.stdout,),
                                        name=f"log {self.path.name}", daemon=True)
        self._thread.start()
        return proc

    def _pump(self, stream: IO[bytes]) -> None:
        with stream:
            for raw in iter(stream.readline, b""):
                self.lines.append(raw.decode(errors="replace").rstrip())
                if self._file is None:
                    continue
                try:
                    self._file.write(raw)
                    self._file.flush()
                except OSError:
                    self._close_file()

    def _close_file(self) -> None:
        f, self._file = self._file, None
        if f is not None:
            with contextlib.suppress(OSError):  # the disk is full; the lines are in memory
                f.close()

    def close(self, timeout_s: float = 5.0) -> None:
        """Wait for the child's last lines (its pipe closes when it exits)."""
        if self._thread is not None:
            self._thread.join(timeout=timeout_s)
        self._close_file()

    def reason(self, lines: int = 5) -> str:
        """Why the (exited) child failed: its ``error`` lines if it wrote any (a process of
        the bench says why in one), else its last ``lines`` lines."""
        if self._thread is not None:
            self._thread.join(timeout=2.0)
        return reason_of(list(self.lines), lines)


def reason_of(text: list[str], lines: int = 5) -> str:
    """Why a process failed, from its output: its ``error`` lines if it wrote any,
    else its last ``lines`` non-empty lines."""
    errors = [line.strip().removeprefix("error: ") for line in text
              if line.lower().startswith("error:") or ": error: " in line.lower()]
    if errors:
        return " | ".join(dict.fromkeys(errors[-3:]))
    return " | ".join(line for line in text[-lines:] if line.strip()) or "(no output)"
