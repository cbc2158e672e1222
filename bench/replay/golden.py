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
#: Options of ``hilbench conformance`` that the recording chooses: the bus and the emulator.
_OWN_CONFORMANCE_OPTIONS = ("--interface", "--channel", "--bitrate", "--fd", "--no-fd",
                            "--data-bitrate", "--node", "--eds", "--emulator", "--no-emulator",
                            "--robot", "--list", "--junit", "--emulator-log")


@dataclass(frozen=True)
class Golden:
    """One golden recording and how it was made.

    Attributes
    ----------
    path : the recording (``.mcap``)
    run_args : the arguments of ``hilbench run`` that made it (without ``--out``), or
        of ``hilbench conformance`` when :attr:`kind` is ``conformance``
    purpose : what it guards, in one line
    kind : ``run`` (a bench run) or ``conformance`` (a conformance session against
        the emulator, every frame on the bus recorded: :func:`record_conformance`)
    """

    path: Path
    run_args: tuple[str, ...]
    purpose: str
    kind: str = "run"

    @property
    def command(self) -> str:
        """The command line that makes it, as the README gives it."""
        return " ".join(("hilbench", self.kind, *self.run_args))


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
        kind = "conformance" if isinstance(entry, dict) and "conformance" in entry else "run"
        args = entry.get(kind) if isinstance(entry, dict) else None
        if not (isinstance(args, list) and all(isinstance(a, str) for a in args)):
            raise TraceError(f"{path}: {name}: '{kind}' must be the list of hilbench {kind} "
                             "arguments")
        chosen = _OWN_OPTIONS if kind == "run" else _OWN_CONFORMANCE_OPTIONS
        own = [a for a in args if a.split("=")[0] in chosen]
        if own:
            raise TraceError(f"{path}: {name}: {own[0]} is chosen by the re-recording; "
                             "leave it out")
        out.append(Golden(directory / name, tuple(args), str(entry.get("purpose", "")), kind))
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
    if golden.kind == "conformance":
        return record_conformance(golden, workdir, timeout_s)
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


#: The conformance emulator's drive (``python -m drive_emulator --clock realtime``), with
#: no producer heartbeat at power-on: its beats on the wall clock, stamped when received,
#: do not replay beat for beat (the checks that turn it on are left out).
CONFORMANCE_DRIVE = {"node_id": 1, "load_kg": 15.0, "clock": "realtime", "heartbeat_ms": 0,
                     "ts_us": 250.0, "substeps": 4, "eds": "hilbench_drive.eds"}


def record_conformance(golden: Golden, workdir: Path, timeout_s: float = 600.0) -> Path:
    """A conformance session against the emulator, every bus frame recorded.

    On a private embedded bus: a listener (python-can, the ``.mcap`` writer of
    :mod:`bench.mcap_can`) joins first, then the emulator starts as
    ``hilbench conformance`` starts it (real-time timers), so its power-on
    boot-up is recorded, then ``hilbench conformance --no-emulator`` runs the
    manifest's checks. The file's ``drive1`` metadata says which drive answered.

    Raises
    ------
    TraceError
        The session did not pass (exit code other than 0) or did not end.
    """
    import can

    from bench.config import BusConfig
    from bench.conformance.emulator import emulator_args
    from bench.embedded_bus import BrokerConfig, BrokerProcess
    from bench.lifeline import child_env
    from bench.mcap_can import McapWriter

    out = workdir / golden.path.name
    bus = BusConfig(interface="hilbench", channel=f"golden{os.getpid()}")
    with BrokerProcess(BrokerConfig(channel=bus.channel, bitrate=bus.bitrate,
                                    data_bitrate=bus.data_bitrate)):
        listener = bus.open()
        writer = McapWriter(out, run=golden.path.stem)
        # The writer is stopped here, after its metadata, not by the notifier.
        notifier = can.Notifier(listener, [writer.on_message_received], timeout=0.05)
        emulator = subprocess.Popen([*emulator_args(bus, 1), "--heartbeat-ms",
                                     str(CONFORMANCE_DRIVE["heartbeat_ms"])], env=child_env(),
                                    stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                                    stdin=subprocess.DEVNULL)
        try:
            cmd = [sys.executable, "-m", "bench.cli", "conformance", *bus.to_args(),
                   "--no-emulator", *golden.run_args]
            try:
                proc = subprocess.run(cmd, capture_output=True, text=True, timeout=timeout_s,
                                      env=child_env())
            except subprocess.TimeoutExpired as err:
                raise TraceError(f"{golden.command}: did not end within {timeout_s:g} s") from err
        finally:
            emulator.terminate()
            try:
                emulator.wait(timeout=5.0)
            except subprocess.TimeoutExpired:
                emulator.kill()
                emulator.wait()
            notifier.stop()
            listener.shutdown()
            writer._writer.metadata("drive1", CONFORMANCE_DRIVE)
            writer._writer.metadata("conformance", {"args": list(golden.run_args)})
            writer.stop()
    if proc.returncode != 0:
        failed = [line.split()[1] for line in proc.stdout.splitlines()
                  if " FAIL " in f" {line} " and len(line.split()) > 1]
        why = ("failed: " + ", ".join(failed) if failed else
               ((proc.stderr.strip() or proc.stdout.strip()).splitlines()[-1:] or [""])[0])
        raise TraceError(f"{golden.command}: exit {proc.returncode} ({why}); "
                         f"{golden.path} is left as it was")
    return out


def replace_with(golden: Golden, new: Path) -> None:
    """Put ``new`` in place of the golden recording, whole or not at all."""
    write_whole(golden.path, lambda tmp: shutil.copyfile(new, tmp))


def temporary_workdir() -> tempfile.TemporaryDirectory[str]:
    """Where a re-recording runs (removed afterwards)."""
    return tempfile.TemporaryDirectory(prefix="hilbench-golden-")
