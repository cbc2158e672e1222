"""Drive-side replay: the recorded master frames into today's drive emulator.

The node is a reactor without I/O (:class:`drive_emulator.node.DriveNode`),
so the replay needs no bus and no process: the trace's frames go to
``on_frame`` in recorded order, in the same process, and every frame the
node returns is set beside the frame the recorded drive sent. In lockstep
the node's answers depend only on the frames it was given, so an unchanged
drive reproduces a bench recording bit for bit; a trace of a real drive
gives the emulator's error against it, per signal (model validation).

Which frames are whose is decided by COB-ID against the node's dictionary
(:data:`DRIVE`): the node's own producers (its TPDOs, SDO responses, EMCY,
heartbeat) are the recorded outputs, every other data frame is bus traffic
the node sees -- as on the wire, where it also sees frames meant for others
and ignores them. This works on the controller's frame log (both directions,
a cycle's frames at one timestamp) and on a bus tap or candump alike, since
only the recorded sequence and the identifiers are used.
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

from bench.faults.spec import parse_all
from bench.replay.compare import Comparison, OutFrame, PdoDecoder, compare
from bench.replay.trace import Trace, TraceError, TraceFrame
from drive_emulator.actuator import DEFAULT_DEAD_TIME_S
from drive_emulator.axis import PEAK_TORQUE_NM, Axis, AxisConfig
from drive_emulator.faults import DriveFaults
from drive_emulator.node import DriveNode, NodeClock
from drive_emulator.plant import Load, arm_params
from protocols import cob
from protocols import od as od_module
from protocols.errors import ConfigError
from protocols.od import ObjectDictionary

#: Communication objects that fix what the frames mean: SYNC COB-ID, RPDO and
#: TPDO communication and mapping parameters. A trace made under other values
#: cannot be compared frame by frame, so it is refused, not "diverged".
LAYOUT_OBJECTS = (range(0x1005, 0x1006), range(0x1400, 0x1C00))


@dataclass(frozen=True)
class ProcessConfig:
    """What a replayable process takes and gives (after openpilot's process_replay).

    Attributes
    ----------
    name : the process
    inputs : which recorded frames go in
    outputs : which frames come out and are compared with the recorded ones
    compared : how a pair of frames is compared
    """

    name: str
    inputs: str
    outputs: str
    compared: str


DRIVE = ProcessConfig(
    name="drive",
    inputs="every data frame the node did not send: NMT, SYNC, RPDOs, SDO requests, "
           "consumed heartbeats (and other nodes' frames, which it ignores)",
    outputs="the node's TPDOs, SDO responses, EMCY and heartbeat / boot-up",
    compared="bit for bit; TPDOs per mapped object within --tol (EDS mapping in force)",
)


@dataclass(frozen=True)
class DriveSetup:
    """The drive a trace is replayed into: the emulator's flags, the EDS.

    Attributes
    ----------
    node_id : CANopen node id
    load_kg : tip load, Table 3 (15, 12.5, 10)
    dead_time_us : torque dead time L (us)
    substeps : plant sub-steps per cycle
    coulomb_nm : motor Coulomb friction (Nm)
    max_torque_nm : torque limit (Nm)
    ts_us : cycle time (us)
    heartbeat_ms : producer heartbeat time (ms)
    clock : ``lockstep``; ``realtime`` timers run on the trace's timestamps
    eds : the EDS to load (None: the bundled one)
    faults : the run's fault specs (``--fault``); the drive-side ones are applied
        before each SYNC as the emulator applies them, the others are the bus's or
        the master's and already in the recorded frames
    seed : the run's seed, for faults that give none
    """

    node_id: int = 1
    load_kg: float = 15.0
    dead_time_us: float = DEFAULT_DEAD_TIME_S * 1e6
    substeps: int = 4
    coulomb_nm: float = 0.0
    max_torque_nm: float = PEAK_TORQUE_NM
    ts_us: float = 250.0
    heartbeat_ms: int = 100
    clock: str = NodeClock.LOCKSTEP.value
    eds: Path | None = None
    faults: tuple[str, ...] = ()
    seed: int = 0

    @classmethod
    def from_recording(cls, trace: Trace, node_id: int,
                       overrides: Mapping[str, Any] | None = None) -> DriveSetup:
        """The drive the recording says ran (its ``drive<id>`` metadata), with overrides."""
        meta = trace.metadata.get(f"drive{node_id}", {})
        names = {f.name for f in fields(cls)} - {"eds", "node_id", "faults", "seed"}
        values: dict[str, Any] = {k: v for k, v in meta.items() if k in names}
        scenario = trace.metadata.get("scenario", {})
        if scenario.get("faults"):
            values["faults"] = tuple(str(f) for f in scenario["faults"])
            values["seed"] = int(scenario.get("seed", 0))
        values.update({k: v for k, v in (overrides or {}).items() if v is not None})
        try:
            return cls(node_id=node_id, **values)
        except TypeError as err:
            raise ConfigError(f"drive setup: {err}") from err

    def dictionary(self) -> ObjectDictionary:
        """The EDS's dictionary for this node."""
        if self.eds is None:
            return od_module.load_default(self.node_id)
        return od_module.load_file(self.eds, self.node_id)

    def drive_faults(self) -> DriveFaults | None:
        """The drive-side part of :attr:`faults` (None: there is none)."""
        if not self.faults:
            return None
        try:
            faults = DriveFaults(parse_all(self.faults), self.ts_us * 1e-6, self.seed)
        except ValueError as err:
            raise ConfigError(f"drive setup: the recorded faults: {err}") from err
        return faults if faults.faults else None

    def build(self) -> DriveNode:
        """A powered-off node (call :meth:`DriveNode.boot`)."""
        try:
            params = arm_params(Load.from_kg(self.load_kg), coulomb_nm=self.coulomb_nm)
            axis = Axis(params, AxisConfig(ts_s=self.ts_us * 1e-6, substeps=self.substeps,
                                           dead_time_s=self.dead_time_us * 1e-6,
                                           max_torque_nm=self.max_torque_nm))
        except ValueError as err:
            raise ConfigError(f"drive setup: {err}") from err
        return DriveNode(self.node_id, axis, heartbeat_ms=self.heartbeat_ms, record=False,
                         od=self.dictionary(), clock=self.clock)


@dataclass
class DriveReplay:
    """The result of :func:`replay_drive`.

    Attributes
    ----------
    comparison : expected (recorded) against got (replayed) drive frames
    inputs : frames given to the node
    outputs_expected, outputs_got : frames compared on each side
    cycles : SYNCs replayed
    power_on_skipped : boot-up frames of the node's power-on that the trace does
        not hold (it starts after the drive was on), left out of the comparison
    notes : anything the report should say
    """

    comparison: Comparison
    inputs: int = 0
    outputs_expected: int = 0
    outputs_got: int = 0
    cycles: int = 0
    power_on_skipped: int = 0
    notes: list[str] = field(default_factory=list)


def nodes_in(frames: Iterable[TraceFrame]) -> list[int]:
    """Node ids that produced frames (TPDOs, SDO responses, EMCY) in the trace."""
    found = set()
    for fr in frames:
        if not fr.is_data or fr.cob_id > 0x7FF:
            continue
        fn, node = fr.cob_id >> 7, fr.cob_id & 0x7F
        if node and fn in (1, 3, 5, 7, 9, 11):
            found.add(node)
    return sorted(found)


def select_node(trace: Trace, node: int | None) -> int:
    """The node to replay: ``node``, the recording's drive, or the only one in the trace.

    Raises
    ------
    TraceError
        Several nodes and none chosen, or the chosen one sent nothing.
    """
    present = nodes_in(trace.frames)
    if node is not None:
        if node not in present:
            raise TraceError(f"{trace.path}: node {node} sent no frames "
                             f"(nodes in the trace: {_ids(present)})")
        return node
    drives = sorted(int(k[5:]) for k in trace.metadata if k.startswith("drive")
                    and k[5:].isdigit())
    if len(drives) == 1 and drives[0] in present:
        return drives[0]
    if len(present) == 1:
        return present[0]
    if not present:
        raise TraceError(f"{trace.path}: no node sent a TPDO, SDO response or EMCY; "
                         "nothing to compare with")
    raise TraceError(f"{trace.path}: frames from nodes {_ids(present)}; choose one with --node")


def _ids(ids: list[int]) -> str:
    return ", ".join(map(str, ids)) or "none"


def layout_differences(recorded: ObjectDictionary, current: ObjectDictionary) -> list[str]:
    """Where two dictionaries disagree on :data:`LAYOUT_OBJECTS` (default values)."""
    out = []
    for span in LAYOUT_OBJECTS:
        for index in span:
            a, b = index in recorded, index in current
            if not a and not b:
                continue
            if a != b:
                out.append(f"0x{index:04X} {'only in the recording' if a else 'only in the EDS'}")
                continue
            subs = sorted(set(recorded[index].entries) | set(current[index].entries))
            for sub in subs:
                va = recorded[index].entries[sub].default if sub in recorded[index] else None
                vb = current[index].entries[sub].default if sub in current[index] else None
                if va != vb:
                    out.append(f"0x{index:04X}:{sub:02X} {recorded[index].name}: "
                               f"recording {_fmt(va)}, EDS {_fmt(vb)}")
    return out


def _fmt(value: object) -> str:
    return f"0x{value:X}" if isinstance(value, int) else str(value)


def check_trace(trace: Trace, od: ObjectDictionary, node_id: int) -> None:
    """Refuse a trace the drive cannot be replayed on (see :func:`replay_drive`)."""
    eds = trace.attachments.get("hilbench_drive.eds")
    if eds is None:
        eds = next((v for k, v in trace.attachments.items() if k.lower().endswith(".eds")), None)
    if eds is not None:
        try:
            recorded = od_module.load_string(eds.decode(), node_id, source="recording's EDS")
        except (ConfigError, UnicodeDecodeError) as err:
            raise TraceError(f"{trace.path}: its EDS attachment does not load: {err}") from err
        diffs = layout_differences(recorded, od)
        if diffs:
            more = f" (and {len(diffs) - 3} more)" if len(diffs) > 3 else ""
            raise TraceError(f"{trace.path} was made with another PDO mapping: "
                             f"{'; '.join(diffs[:3])}{more}")
    sync_id = _int(od.get(0x1005)) & 0x7FF if 0x1005 in od else cob.SYNC_ID
    if not any(fr.cob_id == sync_id and fr.is_data for fr in trace.frames):
        raise TraceError(f"{trace.path} has no SYNC (0x{sync_id:03X}): the drive's clock; "
                         "nothing to replay drive-side")
    sdo_rx = cob.sdo_rx_id(node_id)
    if any(fr.cob_id == sdo_rx for fr in trace.frames):
        return  # the master may remap by SDO: lengths are checked frame by frame instead
    decoder = PdoDecoder(od)
    for fr in trace.frames:
        lay = decoder.layouts.get(fr.cob_id)
        if lay is not None and fr.is_data and len(fr.data) != lay.layout.size:
            raise TraceError(
                f"{trace.path}: {lay.what} frames (0x{fr.cob_id:03X}) of {len(fr.data)} bytes "
                f"at t = {fr.t_s:.6f} s; the EDS maps {lay.layout.size} "
                f"({', '.join(k.key for k in lay.keys)}): made with another PDO mapping")


def _int(value: object) -> int:
    assert isinstance(value, int)
    return value


def _valid_pdo_ids(od: ObjectDictionary, comm_base: int) -> set[int]:
    """The COB-IDs of the valid PDOs whose communication objects start at ``comm_base``
    (0x1400 RPDOs, 0x1800 TPDOs)."""
    ids = set()
    for n in range(512):
        if comm_base + n in od:
            value = od.get(comm_base + n, 1)
            if isinstance(value, int) and not value & (1 << 31):
                ids.add(value & 0x7FF)
    return ids


def outputs_of(node_id: int, od: ObjectDictionary) -> set[int]:
    """The node's own COB-IDs: EMCY, SDO response, heartbeat, its valid TPDOs."""
    return {cob.emcy_id(node_id), cob.sdo_tx_id(node_id), cob.heartbeat_id(node_id),
            *_valid_pdo_ids(od, 0x1800)}


def _inputs(od: ObjectDictionary, node_id: int, sync_id: int) -> set[int]:
    """The COB-IDs the node takes in: NMT, SYNC, its SDO requests, its valid RPDOs."""
    return {cob.NMT_ID, sync_id, cob.sdo_rx_id(node_id), *_valid_pdo_ids(od, 0x1400)}


def replay_drive(trace: Trace, setup: DriveSetup,
                 tolerances: Mapping[str, float] | None = None) -> DriveReplay:
    """Feed the trace's master frames to a new drive and compare its answers.

    Raises
    ------
    TraceError
        The trace was made with another PDO mapping (EDS attachment, or PDO
        lengths), has no SYNC, or holds nothing of the node.
    """
    node = setup.build()
    faults = setup.drive_faults()
    od = node.od
    check_trace(trace, od, setup.node_id)
    realtime = node.clock is NodeClock.REALTIME
    t0 = trace.frames[0].t_s if trace.frames else 0.0
    got: list[OutFrame] = []
    expected: list[OutFrame] = []
    decoder = PdoDecoder(od)
    own = outputs_of(setup.node_id, od)
    sdo_rx = cob.sdo_rx_id(setup.node_id)
    boot = node.boot(t0 if realtime else None)
    sync_id = _int(od.get(0x1005)) & 0x7FF if 0x1005 in od else cob.SYNC_ID
    # The first frame the node takes in: frames of other nodes or of a tool (a
    # logger's marker) before it say nothing of whether the power-on was recorded.
    inputs = _inputs(od, setup.node_id, sync_id)
    first_input = next((fr.seq for fr in trace.frames
                        if fr.is_data and fr.cob_id in inputs), math.inf)
    recorded_before = any(fr.cob_id in own for fr in trace.frames if fr.seq < first_input)
    result = DriveReplay(Comparison())
    if recorded_before:
        got += [OutFrame(TraceFrame(-1, t0, c, d), 0, decoder.decode(c, d)) for c, d in boot]
    else:
        result.power_on_skipped = len(boot)
    cycle = 0
    for fr in trace.frames:
        if not fr.is_data:
            continue
        if fr.cob_id in own:
            expected.append(OutFrame(fr, cycle, decoder.decode(fr.cob_id, fr.data)))
            if realtime:
                # Time passes between input frames too: the node's timers (heartbeat,
                # EMCY inhibit, event timers) also run at each recorded answer's time.
                got += [OutFrame(TraceFrame(fr.seq, fr.t_s, c, d, is_fd=fr.is_fd), cycle,
                                 decoder.decode(c, d))
                        for c, d in node.poll(fr.t_s)]
            continue
        if fr.cob_id == sync_id:
            cycle += 1
        now = fr.t_s if realtime else None
        answers = node.poll(now) if realtime else []
        if faults is not None and fr.cob_id == cob.SYNC_ID:
            answers += faults.before_sync(node)
        answers += node.on_frame(fr.cob_id, fr.data, now)
        result.inputs += 1
        for c, d in answers:
            got.append(OutFrame(TraceFrame(fr.seq, fr.t_s, c, d, is_fd=fr.is_fd), cycle,
                                decoder.decode(c, d)))
        if fr.cob_id in (sdo_rx, cob.NMT_ID):
            # Only SDO writes and NMT resets change a mapping or a COB-ID.
            decoder = PdoDecoder(od)
            own = outputs_of(setup.node_id, od)
    result.comparison = compare(expected, got, tolerances)
    result.outputs_expected, result.outputs_got, result.cycles = len(expected), len(got), cycle
    if result.power_on_skipped:
        result.notes.append(f"the trace starts after the drive's power-on: its "
                            f"{result.power_on_skipped} power-on frame(s) are not compared")
    if trace.truncated:
        result.notes.append(f"{trace.path} is truncated: replayed the {len(trace.frames)} "
                            f"frames up to t = {trace.frames[-1].t_s if trace.frames else 0:.6f}"
                            " s that were intact")
    return result


def with_overrides(setup: DriveSetup, **overrides: Any) -> DriveSetup:
    """``setup`` with the given fields replaced (None leaves a field as it is)."""
    return replace(setup, **{k: v for k, v in overrides.items() if v is not None})
