"""What every command line of the bench shares: one-line argument errors, number checks.

A user mistake is one line on stderr (``error: ...``) and exit code 2, found
before any process starts or any file is written. The number checks are
argparse types, so the same flag is refused the same way by ``hilbench run``
and by the controller or drive process it would start.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
from collections.abc import Callable
from pathlib import Path
from typing import NoReturn

from protocols.errors import ConfigError

#: Exit codes of ``hilbench`` (``--help`` and the README list them).
EXIT_OK = 0
EXIT_FAILED = 1
EXIT_USAGE = 2
EXIT_INVALID = 3
EXIT_INTERRUPTED = 130

EXIT_CODES_HELP = (
    "Exit codes: 0 the run completed and its result is valid; 1 a process failed (the "
    "message names it and says why), the controller under test failed (metrics.json "
    "'verdict': 'failed' and the reasons) or an expected fault reaction did not happen "
    "(metrics.json 'fault_reactions'); 2 bad arguments (nothing was started); 3 the run "
    "completed but its result is not valid (diverged, the torque saturated for most of "
    "the run, too many late cycles in real time, telemetry lost or refused unless "
    "--allow-loss: see 'verdict' in metrics.json); 130 "
    "interrupted.")


class Parser(argparse.ArgumentParser):
    """An argument parser whose errors are one line: ``error: ...``, exit code 2."""

    def error(self, message: str) -> NoReturn:
        self.exit(EXIT_USAGE, f"error: {self.prog}: {message} (see {self.prog} --help)\n")


def number(*, gt: float | None = None, ge: float | None = None, le: float | None = None,
           unit: str = "") -> Callable[[str], float]:
    """An argparse type: a finite float within the bounds given (``gt`` > x, ``ge`` >= x)."""
    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        bounds = [f"> {gt:g}" if gt is not None else "", f">= {ge:g}" if ge is not None else "",
                  f"<= {le:g}" if le is not None else ""]
        want = " and ".join(b for b in bounds if b)
        bad = (not math.isfinite(value) or (gt is not None and value <= gt)
               or (ge is not None and value < ge) or (le is not None and value > le))
        if bad:
            raise argparse.ArgumentTypeError(
                f"{text}{unit} is out of range: need a finite number{' ' + want if want else ''}")
        return value
    parse.__name__ = "number"
    return parse


def integer(*, ge: int | None = None, le: int | None = None) -> Callable[[str], int]:
    """An argparse type: an integer within ``ge`` .. ``le``."""
    def parse(text: str) -> int:
        try:
            value = int(text, 0)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if (ge is not None and value < ge) or (le is not None and value > le):
            lo = "" if ge is None else f">= {ge}"
            hi = "" if le is None else f"<= {le}"
            raise argparse.ArgumentTypeError(
                f"{text} is out of range: need an integer {' and '.join(x for x in (lo, hi) if x)}")
        return value
    parse.__name__ = "integer"
    return parse


def existing_file(path: Path, what: str) -> Path:
    """``path`` if it is a readable file, else a :class:`ConfigError` that says why."""
    if not path.exists():
        raise ConfigError(f"{what} {path}: no such file")
    if not path.is_file():
        raise ConfigError(f"{what} {path}: not a file")
    if not os.access(path, os.R_OK):
        raise ConfigError(f"{what} {path}: not readable")
    return path


def writable_dir(path: Path, what: str, create: bool = True) -> Path:
    """``path`` as a directory this process can write into (created if ``create``).

    Raises
    ------
    ConfigError
        If it is a file, cannot be created or is not writable.
    """
    if path.exists() and not path.is_dir():
        raise ConfigError(f"{what} {path} exists and is not a directory")
    if not path.exists():
        if not create:
            raise ConfigError(f"{what} {path}: no such directory")
        try:
            path.mkdir(parents=True, exist_ok=True)
        except OSError as err:
            raise ConfigError(f"cannot create {what} {path}: {err.strerror or err}") from err
    if not os.access(path, os.W_OK | os.X_OK):
        raise ConfigError(f"{what} {path} is not writable")
    return path


def writable_file(path: Path, what: str) -> Path:
    """``path`` as a file this process can create or overwrite (its directory must exist)."""
    if path.is_dir():
        raise ConfigError(f"{what} {path} is a directory")
    parent = path.parent if str(path.parent) else Path(".")
    if parent.exists() and not parent.is_dir():
        raise ConfigError(f"{what} {path}: {parent} is not a directory")
    if not parent.is_dir():
        raise ConfigError(f"{what} {path}: no such directory {parent}")
    if path.exists() and not os.access(path, os.W_OK):
        raise ConfigError(f"{what} {path} is not writable")
    if not path.exists() and not os.access(parent, os.W_OK | os.X_OK):
        raise ConfigError(f"{what} {path}: directory {parent} is not writable")
    return path


def fail(message: str, code: int = EXIT_USAGE) -> int:
    """Print ``error: message`` on stderr; return ``code``."""
    print(f"error: {message}", file=sys.stderr)
    return code
