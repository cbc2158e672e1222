"""A drive emulator to run the suite against: started for the purpose, stopped after.

The emulator runs as its own process (``python -m drive_emulator``) with the
wall-clock timers a CANopen tool expects (``--clock realtime``); on the
embedded bus the broker of the channel is started too. Both are children of
the caller and end with the ``with`` block, also on errors or Ctrl-C; the
emulator also exits by itself if the caller dies (``--parent-pid``).
"""

from __future__ import annotations

import contextlib
import os
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import IO

import can

from bench.config import BusConfig
from bench.lifeline import child_env
from protocols import cob, nmt
from protocols.errors import DriveTimeoutError, PeerLostError
from protocols.nmt import NmtCommand, NmtState


def _env() -> dict[str, str]:
    return child_env()  # this checkout; the emulator dies with its caller


def emulator_args(bus: BusConfig, node_id: int, eds: Path | None = None,
                  robot: str = "single-axis") -> list[str]:
    """The command line of the emulator process (``robot`` two-link: nodes 1 and 2)."""
    args = [sys.executable, "-m", "drive_emulator", *bus.to_args(), "--node", str(node_id),
            "--clock", "realtime", "--parent-pid", str(os.getpid())]
    if robot != "single-axis":
        args += ["--robot", robot]
    if eds is not None:
        args += ["--eds", str(eds)]
    return args


def _why(log: Path | IO[bytes] | None, lines: int = 3) -> str:
    """The emulator's own words on why it stopped: its ``error:`` lines, else its last lines."""
    if log is None:
        return ""
    try:
        if isinstance(log, Path):
            raw = log.read_bytes() if log.exists() else b""
        else:
            log.flush()
            log.seek(0)
            raw = log.read()
    except OSError:
        return ""
    text = [line.strip() for line in raw.decode(errors="replace").splitlines() if line.strip()]
    errors = [line.removeprefix("error: ") for line in text if line.lower().startswith("error:")]
    picked = errors[-lines:] or text[-lines:]
    return (": " + " | ".join(picked)) if picked else ""


def wait_for_boot(bus: can.BusABC, node_id: int, proc: subprocess.Popen[bytes] | None,
                  timeout_s: float, log_path: Path | IO[bytes] | None = None) -> None:
    """Reset the node's communication until its boot-up message arrives.

    Raises
    ------
    PeerLostError
        The emulator process exited.
    DriveTimeoutError
        No boot-up within ``timeout_s``.
    """
    deadline = time.monotonic() + timeout_s
    next_try = 0.0
    boot_up = nmt.encode_heartbeat(NmtState.BOOT_UP)
    while time.monotonic() < deadline:
        if proc is not None and proc.poll() is not None:
            raise PeerLostError(f"drive emulator exited with code {proc.returncode}"
                                f"{_why(log_path)}")
        if time.monotonic() >= next_try:
            bus.send(can.Message(arbitration_id=cob.NMT_ID, is_extended_id=False,
                                 data=nmt.encode_command(NmtCommand.RESET_COMMUNICATION, node_id)))
            next_try = time.monotonic() + 0.5
        msg = bus.recv(timeout=0.1)
        if (msg is not None and msg.arbitration_id == cob.heartbeat_id(node_id)
                and bytes(msg.data) == boot_up):
            return
    raise DriveTimeoutError(f"node {node_id}: no boot-up within {timeout_s:g} s")


@contextlib.contextmanager
def emulator(bus: BusConfig, node_id: int, *, eds: Path | None = None,
             log_path: Path | None = None, boot_timeout_s: float = 30.0,
             robot: str = "single-axis") -> Iterator[subprocess.Popen[bytes]]:
    """Run a drive emulator (and the embedded bus's broker) for the ``with`` block.

    Yields the emulator process once its node has booted.
    """
    with contextlib.ExitStack() as stack:
        if bus.interface == "hilbench":
            from bench.embedded_bus import BrokerConfig, BrokerProcess

            stack.enter_context(BrokerProcess(BrokerConfig(
                channel=bus.channel, bitrate=bus.bitrate,
                data_bitrate=bus.data_bitrate if bus.fd else None)))
        # Without a log file the output still goes somewhere, so that a failed start says why.
        log: IO[bytes] = stack.enter_context(
            open(log_path, "w+b") if log_path else tempfile.TemporaryFile())  # noqa: SIM115
        proc = subprocess.Popen(emulator_args(bus, node_id, eds, robot), env=_env(), stdout=log,
                                stderr=subprocess.STDOUT, stdin=subprocess.DEVNULL)
        try:
            probe = bus.open()
            try:
                wait_for_boot(probe, node_id, proc, boot_timeout_s, log)
            finally:
                probe.shutdown()
            yield proc
        finally:
            if proc.poll() is None:
                proc.terminate()
            try:
                proc.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait()
