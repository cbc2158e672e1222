"""A master the bench did not write: the controller under test.

``hilbench run --controller-cmd 'CMD ARGS'`` starts the bus, the recorder and
the drive, then the user's program, with the bus settings in placeholders and
in the environment; ``--external`` starts no program and waits for a master
started elsewhere (another host, an embedded controller on ``can0``). Either
way the drive ends the run on its own clock (``--run-for``: the scenario's
duration after enable) or when no SYNC came for a while (``--idle-timeout``),
and the run is scored from the drive's record alone (:mod:`bench.scoring`).

Placeholders (``{name}`` in the command; ``{{`` for a literal brace) and the
environment variables set for the program:

=================  ==========================  ==================================
placeholder        environment                 value
=================  ==========================  ==================================
``{interface}``    ``HILBENCH_CAN_INTERFACE``  python-can interface name
``{channel}``      ``HILBENCH_CAN_CHANNEL``    channel (embedded bus: per run)
``{bitrate}``      ``HILBENCH_CAN_BITRATE``    nominal bit rate, bit/s
``{data_bitrate}`` ``HILBENCH_CAN_DATA_BITRATE`` CAN FD data bit rate, bit/s
``{fd}``           ``HILBENCH_CAN_FD``         1 CAN FD with bit rate switch, 0 classic
``{node}``         ``HILBENCH_NODE``           drive node id
``{reference}``    ``HILBENCH_REFERENCE``      CSV ``time_s,arm_deg``, one row per cycle
``{duration}``     ``HILBENCH_DURATION_S``     simulated seconds after enable
``{ts_us}``        ``HILBENCH_TS_US``          cycle time, us
``{clock}``        ``HILBENCH_CLOCK``          lockstep or realtime
``{out}``          ``HILBENCH_OUT``            the run's output directory
``{python}``       (none)                      the Python the bench runs on (it has
                                               python-can): ``{python} my_master.py``
=================  ==========================  ==================================

The bench's own processes read ``HILBENCH_INTERFACE`` etc. (:mod:`bench.config`);
those are set too, so ``python -m bench.controller`` runs as a command unchanged.

Supervision: the program runs in a session of its own and is tied to the
runner (``PR_SET_PDEATHSIG`` before ``exec``): Ctrl-C, a timeout or the end of
the run stop its whole process group (SIGTERM, SIGKILL a second later), and a
runner killed outright takes it along.
"""

from __future__ import annotations

import contextlib
import os
import shlex
import shutil
import signal
import string
import subprocess
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bench.config import BusConfig, timing_slack
from protocols.errors import ConfigError

#: How long the drive waits for the first SYNC of a program it started (wall s).
DEFAULT_START_S = 20.0
#: No SYNC for this long mid-run (wall s): the master stalled.
DEFAULT_STALL_S = 5.0
#: After the drive ended the run, how long the program may take to exit by itself.
GRACE_S = 1.0

PLACEHOLDERS = ("interface", "channel", "bitrate", "data_bitrate", "fd", "node", "reference",
                "duration", "ts_us", "clock", "out", "python")


@dataclass(frozen=True)
class ExternalMaster:
    """The controller under test.

    Attributes
    ----------
    command : the ``--controller-cmd`` template (None: ``--external``, a master
        started elsewhere)
    start_timeout_s : wall time for the first SYNC to arrive
    stall_timeout_s : wall time without SYNC mid-run before the run is called stalled
    timeout_s : wall time for the whole run (None: from the duration)
    """

    command: str | None = None
    start_timeout_s: float = DEFAULT_START_S
    stall_timeout_s: float = DEFAULT_STALL_S
    timeout_s: float | None = None

    def __post_init__(self) -> None:
        for name in ("start_timeout_s", "stall_timeout_s"):
            if not getattr(self, name) > 0:
                raise ConfigError(f"{name} must be positive")
        if self.command is not None:
            template(self.command)


def template(command: str) -> list[str]:
    """The command split like a shell would (no shell runs), placeholders checked.

    Raises
    ------
    ConfigError
        An empty command, unbalanced quotes or an unknown placeholder.
    """
    try:
        words = shlex.split(command)
    except ValueError as err:
        raise ConfigError(f"--controller-cmd {command!r}: {err}") from err
    if not words:
        raise ConfigError("--controller-cmd is empty")
    for word in words:
        try:
            fields = [f for _, f, _, _ in string.Formatter().parse(word) if f is not None]
        except ValueError as err:
            raise ConfigError(f"--controller-cmd: {word!r}: {err} (write {{{{ for a "
                              f"literal brace)") from err
        for f in fields:
            if f not in PLACEHOLDERS:
                raise ConfigError(f"--controller-cmd: unknown placeholder {{{f}}}; known: "
                                  + ", ".join(f"{{{p}}}" for p in PLACEHOLDERS))
    return words


def settings(bus: BusConfig, node_id: int, reference: Path, duration_s: float, ts_us: float,
             clock: str, out_dir: Path) -> dict[str, str]:
    """The placeholder values of a run."""
    return {"interface": bus.interface, "channel": bus.channel, "bitrate": str(bus.bitrate),
            "data_bitrate": str(bus.data_bitrate), "fd": "1" if bus.fd else "0",
            "node": str(node_id), "reference": str(reference), "duration": f"{duration_s:g}",
            "ts_us": f"{ts_us:g}", "clock": clock, "out": str(out_dir),
            "python": sys.executable}


def argv(command: str, values: dict[str, str]) -> list[str]:
    """The program's argv: each word of the template with its placeholders filled."""
    return [word.format(**values) for word in template(command)]


def environment(base: dict[str, str], values: dict[str, str]) -> dict[str, str]:
    """The program's environment: ``base`` plus the run's settings (module docstring)."""
    env = dict(base)
    env.update({
        "HILBENCH_CAN_INTERFACE": values["interface"], "HILBENCH_CAN_CHANNEL": values["channel"],
        "HILBENCH_CAN_BITRATE": values["bitrate"],
        "HILBENCH_CAN_DATA_BITRATE": values["data_bitrate"], "HILBENCH_CAN_FD": values["fd"],
        "HILBENCH_NODE": values["node"], "HILBENCH_REFERENCE": values["reference"],
        "HILBENCH_DURATION_S": values["duration"], "HILBENCH_TS_US": values["ts_us"],
        "HILBENCH_CLOCK": values["clock"], "HILBENCH_OUT": values["out"],
        # What the bench's own processes read (bench.config).
        "HILBENCH_INTERFACE": values["interface"], "HILBENCH_CHANNEL": values["channel"],
        "HILBENCH_BITRATE": values["bitrate"], "HILBENCH_DATA_BITRATE": values["data_bitrate"],
        "HILBENCH_FD": values["fd"],
    })
    return env


def check_startable(command: str) -> None:
    """Refuse, before anything starts, a program that cannot be found or run.

    Raises
    ------
    ConfigError
        ``command not found`` or ``not executable``, naming the program.
    """
    prog = template(command)[0]
    if "{" in prog:
        return  # known only once the placeholders are filled
    if os.sep in prog:
        path = Path(prog)
        if not path.is_file():
            raise ConfigError(f"--controller-cmd: {prog}: command not found (no such file)")
        if not os.access(path, os.X_OK):
            raise ConfigError(f"--controller-cmd: {prog}: not executable (chmod +x, or "
                              f"start it through its interpreter)")
    elif shutil.which(prog) is None:
        raise ConfigError(f"--controller-cmd: {prog}: command not found on PATH")


def _tie() -> None:
    # In the child between fork and exec: die with the runner (SIGKILL included).
    from bench.lifeline import _set_pdeathsig

    _set_pdeathsig(signal.SIGKILL)


def start(args: list[str], env: dict[str, str], log: Any, cwd: Path | None = None
          ) -> subprocess.Popen[bytes]:
    """Start the program in its own session, its output into ``log``
    (a :class:`bench.childlog.LogTee`).

    Raises
    ------
    ConfigError
        If the program cannot be started (not found, not executable).
    """
    try:
        return log.start(args, env, start_new_session=True,
                         preexec_fn=_tie if sys.platform.startswith("linux") else None)
    except (FileNotFoundError, PermissionError, NotADirectoryError) as err:
        raise ConfigError(f"--controller-cmd: {args[0]}: cannot start it: "
                          f"{err.strerror or err}") from err


def stop_group(proc: subprocess.Popen[bytes], grace_s: float = 1.0) -> None:
    """SIGTERM the program's process group, SIGKILL what is left after ``grace_s``."""
    for sig, wait_s in ((signal.SIGTERM, grace_s), (signal.SIGKILL, 5.0)):
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, sig)
        try:
            proc.wait(timeout=wait_s)
        except subprocess.TimeoutExpired:
            continue
        # The leader is gone; its group may not be: take the rest along.
        with contextlib.suppress(ProcessLookupError, PermissionError):
            os.killpg(proc.pid, signal.SIGKILL)
        return


@dataclass
class MasterOutcome:
    """How the external master's run ended.

    Attributes
    ----------
    ended : ``duration`` (the drive ran the scenario's time), ``program_exited``
        (before that), ``stalled`` (SYNC stopped mid-run), ``no_master`` (no SYNC
        ever came), ``timeout`` (the whole run's wall-clock limit), ``drive_failed``
    exit_code : the program's exit code (None: no program, or stopped by the bench)
    detail : its last output lines or the drive's reason
    """

    ended: str
    exit_code: int | None = None
    detail: str = ""

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {"ended": self.ended, "exit_code": self.exit_code, "detail": self.detail}


def supervise(drive: subprocess.Popen[bytes], program: subprocess.Popen[bytes] | None,
              timeout_s: float, program_log: Any, drive_log: Any) -> MasterOutcome:
    """Wait until the drive ends the run or the program exits; stop whatever is left."""
    deadline = time.monotonic() + timeout_s
    while True:
        code = drive.poll()
        if code is not None:
            break
        if program is not None and program.poll() is not None:
            # The program is gone: the drive either ends the run by itself at once (it
            # answered the last SYNC) or never will; then stop it.
            try:
                drive.wait(timeout=GRACE_S * timing_slack())
            except subprocess.TimeoutExpired:
                drive.send_signal(signal.SIGTERM)
                _wait(drive)
            return MasterOutcome("program_exited", program.returncode,
                                 program_log.reason(5))
        if time.monotonic() > deadline:
            if program is not None:
                stop_group(program)
            drive.send_signal(signal.SIGTERM)
            _wait(drive)
            return MasterOutcome("timeout", None, f"no end within {timeout_s:.0f} s")
        time.sleep(0.02)
    ended = {0: "duration", 6: "idle"}.get(code, "drive_failed")
    exit_code = None
    if program is not None:
        try:
            exit_code = program.wait(timeout=GRACE_S * timing_slack())
        except subprocess.TimeoutExpired:
            stop_group(program)
    detail = program_log.reason(5) if program is not None else ""
    if ended == "drive_failed":
        detail = f"drive emulator exited with code {code}: {drive_log.reason()}"
    return MasterOutcome(ended, exit_code, detail)


def _wait(proc: subprocess.Popen[bytes]) -> None:
    try:
        proc.wait(timeout=15.0 * timing_slack())
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
