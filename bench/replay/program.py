"""Controller-side replay of a program: an external controller, open loop on a recording.

``hilbench replay controller FILE --controller-cmd 'CMD'`` starts the user's
program as ``hilbench run --controller-cmd`` does (the same placeholders and
environment, :mod:`bench.external`; its own session, tied to this process)
on a private embedded bus, and plays the drive's side of the recording onto
that bus from this process: boot-up, heartbeats, SDO answers, TPDOs, EMCY, in
recorded order. As in the in-process replay (:mod:`bench.replay.controller`)
a recorded drive frame goes out only once the program has sent as many NMT,
SYNC and SDO-request frames as the recorded master had when the drive sent
it, so each TPDO follows the SYNC it answers; the program's frames are
logged and compared with the recorded master frames.

The replay ends when the program exits, when it has sent every recorded
master frame after the last drive frame went out (it is given ``GRACE_S`` to
exit, then stopped), when it sends nothing for ``stall_s`` or at the wall
clock ``timeout_s``. A program stopped by the replay or exiting with a code
other than 0 fails the replay whatever the frames.
"""

from __future__ import annotations

import contextlib
import os
import tempfile
import time
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import can

from bench import external
from bench.config import BusConfig
from bench.replay.compare import Comparison, OutFrame, PdoDecoder, compare
from bench.replay.drive import DriveSetup, check_trace, outputs_of
from bench.replay.trace import Trace, TraceError, TraceFrame
from protocols import cob
from protocols.errors import BusError

#: After the program sent every recorded master frame, how long it may take to exit (wall s).
GRACE_S = 2.0
#: Nothing from the program for this long (wall s): it stalled.
DEFAULT_STALL_S = 10.0


@dataclass
class ProgramReplay:
    """The result of :func:`replay_program`.

    Attributes
    ----------
    comparison : expected (recorded) against got (the program's) master frames
    ended : ``exited`` (by itself), ``done`` (stopped after its last recorded frame),
        ``stalled``, ``timeout``
    exit_code : the program's exit code (None: stopped by the replay)
    inputs : recorded drive frames played onto the bus
    outputs_expected, outputs_got : master frames on each side
    log : the program's last output lines
    notes : anything the report should say
    """

    comparison: Comparison
    ended: str = ""
    exit_code: int | None = None
    inputs: int = 0
    outputs_expected: int = 0
    outputs_got: int = 0
    log: str = ""
    notes: list[str] = field(default_factory=list)

    @property
    def program_ok(self) -> bool:
        """The program ended by itself with code 0, or was stopped only once done."""
        return self.ended == "done" or (self.ended == "exited" and self.exit_code == 0)

    @property
    def ok(self) -> bool:
        """Identical (or within tolerance) and the program ended well."""
        return self.program_ok and self.comparison.ok


@dataclass(frozen=True)
class _Plan:
    gated: list[tuple[TraceFrame, tuple[int, int, int]]]
    expected: list[OutFrame]
    triggers: tuple[int, int, int]


def plan(trace: Trace, node_id: int) -> _Plan:
    """Split the trace into drive frames (with what earns each) and expected master frames.

    Raises
    ------
    TraceError
        Not a lockstep bench recording, another PDO mapping, no SYNC.
    """
    scenario: dict[str, Any] = trace.metadata.get("scenario", {})
    if not scenario:
        raise TraceError(f"{trace.path} holds no scenario (reference, duration): controller "
                         "replay needs a hilbench recording")
    if scenario.get("clock", "lockstep") != "lockstep":
        raise TraceError(f"{trace.path} was recorded in real time: only a lockstep recording "
                         "replays controller-side frame for frame")
    od = DriveSetup(node_id=node_id).dictionary()
    check_trace(trace, od, node_id)
    drive_ids = outputs_of(node_id, od)
    triggers = (cob.NMT_ID, cob.SYNC_ID, cob.sdo_rx_id(node_id))
    counts = [0, 0, 0]
    gated: list[tuple[TraceFrame, tuple[int, int, int]]] = []
    expected: list[OutFrame] = []
    decoder = PdoDecoder(od)
    for fr in trace.frames:
        if not fr.is_data:
            continue
        if fr.cob_id in drive_ids:
            gated.append((fr, (counts[0], counts[1], counts[2])))
            continue
        if fr.cob_id in triggers:
            counts[triggers.index(fr.cob_id)] += 1
        expected.append(OutFrame(fr, counts[1], decoder.decode(fr.cob_id, fr.data)))
    return _Plan(gated, expected, triggers)


def reference_csv(trace: Trace, path: Path) -> None:
    """Write the recording's reference as ``hilbench run`` gives it to a program."""
    from bench.reference import SCurve, parse_reference
    from bench.scoring import Reference

    s = trace.metadata["scenario"]
    try:
        shape = (parse_reference(s["reference"]) if s.get("reference")
                 else SCurve(float(s["amplitude_deg"]), float(s["move_start_s"]),
                             float(s["move_time_s"])))
        ref = Reference.s_curve(shape, float(s["duration_s"]), float(s["ts_us"]) * 1e-6)
    except (KeyError, ValueError) as err:
        raise TraceError(f"{trace.path}: its scenario gives no reference: {err}") from err
    ref.write_csv(path)


def replay_program(trace: Trace, node_id: int, command: str,
                   tolerances: Mapping[str, float] | None = None,
                   timeout_s: float | None = None, stall_s: float = DEFAULT_STALL_S,
                   log_path: Path | None = None) -> ProgramReplay:
    """Run ``command`` against the recorded drive frames on a private embedded bus.

    Raises
    ------
    TraceError
        The trace cannot be replayed controller-side (:func:`plan`).
    ConfigError
        The command is malformed or cannot be started (nothing is left running).
    BusError
        The embedded bus could not be started.
    """
    from bench.childlog import LogTee
    from bench.embedded_bus import BrokerConfig, BrokerProcess

    external.check_startable(command)
    p = plan(trace, node_id)
    s = trace.metadata["scenario"]
    duration_s = float(s["duration_s"])
    if timeout_s is None:
        timeout_s = 60.0 + 200.0 * duration_s
    fd = any(fr.is_fd for fr in trace.frames)
    bus_cfg = BusConfig(interface="hilbench", channel=f"replay{os.getpid()}", fd=fd)
    with contextlib.ExitStack() as stack:
        work = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="hilbench-replay-")))
        ref_path = work / "reference.csv"
        reference_csv(trace, ref_path)
        values = external.settings(bus_cfg, node_id, ref_path, duration_s,
                                   float(s["ts_us"]), "lockstep", work)
        args = external.argv(command, values)
        stack.enter_context(BrokerProcess(BrokerConfig(
            channel=bus_cfg.channel, bitrate=bus_cfg.bitrate,
            data_bitrate=bus_cfg.data_bitrate if fd else None)))
        bus = stack.enter_context(bus_cfg.open())
        log = LogTee(log_path if log_path is not None else work / "controller.log")
        stack.callback(log.close)
        player = _Player(bus, p, PdoDecoder(DriveSetup(node_id=node_id).dictionary()))
        player.release()  # what the drive sent before any master frame (its boot-up)
        program = external.start(args, external.environment(dict(os.environ), values), log)

        def stop() -> None:
            if program.poll() is None:
                external.stop_group(program)
        stack.callback(stop)
        ended = player.serve(program, timeout_s, stall_s)
        stop()
        result = ProgramReplay(compare(p.expected, player.got, tolerances), ended,
                               program.returncode if ended == "exited" else None)
        log.close()
        result.log = log.reason(5)
    result.inputs = player.next
    result.outputs_expected, result.outputs_got = len(p.expected), len(player.got)
    if player.next < len(p.gated):
        result.notes.append(f"{len(p.gated) - player.next} recorded drive frame(s) were never "
                            "played: the program stopped earlier than the recorded master")
    if not result.program_ok:
        why = {"exited": f"the program exited with code {result.exit_code}",
               "stalled": f"the program sent nothing for {stall_s:g} s and was stopped",
               "timeout": f"the program did not finish within {timeout_s:g} s and was stopped"}
        result.notes.append(why[ended] + (f": {result.log}" if result.log else ""))
    return result


class _Player:
    """The drive's side of the recording on a bus: gated drive frames out, master frames in."""

    def __init__(self, bus: can.BusABC, p: _Plan, decoder: PdoDecoder) -> None:
        self.bus, self.plan, self._decoder = bus, p, decoder
        self.next = 0
        self.counts = [0, 0, 0]
        self.got: list[OutFrame] = []

    def release(self) -> None:
        """Send every recorded drive frame the program has earned so far, in order."""
        gated = self.plan.gated
        while self.next < len(gated):
            fr, after = gated[self.next]
            if not all(c >= a for c, a in zip(self.counts, after, strict=True)):
                return
            try:
                self.bus.send(fr.message(), timeout=1.0)
            except can.CanError as err:
                raise BusError(f"the replay bus refused a drive frame: {err}") from err
            self.next += 1

    def _take(self, msg: can.Message) -> None:
        cid, data = msg.arbitration_id, bytes(msg.data)
        if cid in self.plan.triggers:
            self.counts[self.plan.triggers.index(cid)] += 1
        seq = self.plan.gated[self.next - 1][0].seq if self.next else -1
        self.got.append(OutFrame(TraceFrame(seq, 0.0, cid, data, is_fd=msg.is_fd),
                                 self.counts[1], self._decoder.decode(cid, data)))
        self.release()

    def serve(self, program: Any, timeout_s: float, stall_s: float) -> str:
        """Play until the program is done; how it ended (see :class:`ProgramReplay`)."""
        start = time.monotonic()
        deadline, last = start + timeout_s, start
        done_at: float | None = None
        while True:
            msg = self.bus.recv(timeout=0.05)
            now = time.monotonic()
            if msg is not None:
                if not (msg.is_error_frame or msg.is_remote_frame or msg.is_extended_id):
                    self._take(msg)
                last = now
            elif program.poll() is not None:
                # Its last frames may still be on their way through the broker.
                while (msg := self.bus.recv(timeout=0.2)) is not None:
                    self._take(msg)
                return "exited"
            elif now - last > stall_s:
                return "stalled"
            if self.next == len(self.plan.gated) and len(self.got) >= len(self.plan.expected):
                done_at = done_at or now
                if now - done_at > GRACE_S:
                    return "done"
            if now > deadline:
                return "timeout"


def describe(result: ProgramReplay) -> list[str]:
    """The lines before the comparison report."""
    lines = [f"program: {result.ended}" + (f" (exit code {result.exit_code})"
                                            if result.exit_code is not None else "")]
    return lines + [f"note: {n}" for n in result.notes]
