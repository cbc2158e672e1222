"""Controller-side replay: the recorded drive frames into today's master and law.

The master (:class:`bench.controller.master.Master`) talks to a python-can
bus and nothing else, so the replay gives it one: :class:`ReplayBus`, a bus
in this process whose receive side is the recording's drive frames (boot-up,
heartbeats, SDO answers, TPDOs, EMCY) and whose send side is compared with
the recorded master frames (NMT, SYNC, RPDOs). No thread, no socket, no
wall clock: a recorded drive frame is handed over only once the master has
sent as many NMT, SYNC and SDO-request frames as the recorded master had
when the drive sent it, which is the lockstep exchange itself. The loop is
open: the drive frames are the recorded ones whatever the master commands,
so a changed law shows as changed torque frames, cycle by cycle.
"""

from __future__ import annotations

import json
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

import can

from bench.controller.laws import CascadeLaw, ChirpExcitation, ControllerSpec, Law
from bench.controller.master import Clock, Master, MasterConfig, load_process_data
from bench.reference import SCurve
from bench.replay.compare import Comparison, OutFrame, PdoDecoder, compare
from bench.replay.drive import DriveSetup, ProcessConfig, check_trace, outputs_of
from bench.replay.trace import Trace, TraceError, TraceFrame
from drive_emulator.plant import Load
from protocols import cob
from protocols.errors import HilBenchError

CONTROLLER = ProcessConfig(
    name="controller",
    inputs="the node's frames: boot-up, heartbeats, SDO answers, TPDOs, EMCY",
    outputs="the master's frames: NMT, SYNC, RPDOs (controlword, target torque), SDO requests",
    compared="bit for bit; RPDOs per mapped object within --tol (EDS mapping in force)",
)


@dataclass(frozen=True)
class _Gated:
    """A recorded drive frame and the master frames (NMT, SYNC, SDO) sent before it."""

    frame: TraceFrame
    after: tuple[int, int, int]


class ReplayBus(can.BusABC):
    """A bus whose other end is a recording: recorded drive frames in, master frames logged."""

    def __init__(self, gated: Sequence[_Gated], triggers: tuple[int, int, int],
                 **kwargs: object) -> None:
        super().__init__(channel="replay", **kwargs)  # type: ignore[arg-type]
        self._gated = list(gated)
        self._next = 0
        self._triggers = triggers
        self._sent = [0, 0, 0]
        #: (seq of the last drive frame handed over, COB-ID, data, SYNCs sent so far)
        self.sent: list[tuple[int, int, bytes, int]] = []
        self.channel_info = "replay of a recording"

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        cid = msg.arbitration_id
        if cid in self._triggers:
            self._sent[self._triggers.index(cid)] += 1
        last = self._gated[self._next - 1].frame.seq if self._next else -1
        self.sent.append((last, cid, bytes(msg.data), self._sent[1]))

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        # Never waits: what the master has not earned yet will not come, and the
        # master's own timeout handling then runs at once.
        if self._next < len(self._gated):
            g = self._gated[self._next]
            if all(s >= a for s, a in zip(self._sent, g.after, strict=True)):
                self._next += 1
                return g.frame.message(), False
        return None, False

    @property
    def handed_over(self) -> int:
        """Recorded drive frames handed to the master so far."""
        return self._next

    @property
    def exhausted(self) -> bool:
        """Every recorded drive frame was handed over."""
        return self._next == len(self._gated)


@dataclass
class ControllerReplay:
    """The result of :func:`replay_controller`.

    Attributes
    ----------
    comparison : expected (recorded) against got (replayed) master frames
    law : the law replayed
    inputs : drive frames handed to the master
    outputs_expected, outputs_got : master frames on each side
    notes : anything the report should say
    """

    comparison: Comparison
    law: str
    inputs: int = 0
    outputs_expected: int = 0
    outputs_got: int = 0
    notes: list[str] = field(default_factory=list)


def recorded_law(trace: Trace, law: str | None = None,
                 spec: ControllerSpec | None = None) -> tuple[str, Law]:
    """The law to replay: ``spec``, ``law`` built today, or the one the recording names.

    Raises
    ------
    TraceError
        The recording names no law and none is given.
    """
    scenario = trace.metadata.get("scenario", {})
    ts_s = float(scenario.get("ts_us", 250.0)) * 1e-6
    ff = Load.from_kg(float(scenario.get("ff_load_kg", 15.0)))
    max_torque = float(trace.metadata.get("drive1", {}).get("max_torque_nm", 3.8))
    if spec is None:
        name = law or scenario.get("law")
        if name == "chirp":
            return name, ChirpExcitation(duration_s=float(scenario["duration_s"]))
        if name is None and "controller.json" in trace.attachments:
            spec = ControllerSpec.from_dict(json.loads(trace.attachments["controller.json"]))
        elif name is None:
            raise TraceError(f"{trace.path} names no law; choose one with --law or --controller")
        else:
            from bench.design import catalog  # python-control: only to build a law

            spec = catalog.build(str(name), ff, ts_s)
    if abs(spec.ts_s - ts_s) > 1e-12:
        raise TraceError(f"controller designed for Ts={spec.ts_s} s, recording's cycle is "
                         f"{ts_s} s")
    return spec.name, CascadeLaw(spec, max_torque)


def replay_controller(trace: Trace, node_id: int, law: str | None = None,
                      spec: ControllerSpec | None = None,
                      tolerances: Mapping[str, float] | None = None) -> ControllerReplay:
    """Feed the trace's drive frames to today's master with a law; compare its frames.

    Raises
    ------
    TraceError
        Not a lockstep bench recording (the scenario is what the master runs),
        another PDO mapping, no SYNC.
    """
    scenario: dict[str, Any] = trace.metadata.get("scenario", {})
    if not scenario:
        raise TraceError(f"{trace.path} holds no scenario (reference, duration): controller "
                         "replay needs a hilbench recording")
    if scenario.get("clock", "lockstep") != Clock.LOCKSTEP.value:
        raise TraceError(f"{trace.path} was recorded in real time: only a lockstep recording "
                         "replays controller-side frame for frame")
    od = DriveSetup(node_id=node_id).dictionary()
    check_trace(trace, od, node_id)
    name, the_law = recorded_law(trace, law, spec)
    drive_ids = outputs_of(node_id, od)
    triggers = (cob.NMT_ID, cob.SYNC_ID, cob.sdo_rx_id(node_id))
    counts = [0, 0, 0]
    gated, expected = [], []
    decoder = PdoDecoder(od)
    for fr in trace.frames:
        if not fr.is_data:
            continue
        if fr.cob_id in drive_ids:
            gated.append(_Gated(fr, (counts[0], counts[1], counts[2])))
            continue
        if fr.cob_id in triggers:
            counts[triggers.index(fr.cob_id)] += 1
        expected.append(OutFrame(fr, counts[1], decoder.decode(fr.cob_id, fr.data)))
    bus = ReplayBus(gated, triggers)
    ref = SCurve(float(scenario["amplitude_deg"]), float(scenario["move_start_s"]),
                 float(scenario["move_time_s"]))
    fd = bool(trace.metadata.get("bus", {}).get("fd", False))
    cfg = MasterConfig(node_id=node_id, ts_s=float(scenario["ts_us"]) * 1e-6, fd=fd,
                       boot_timeout_s=1.0, frame_timeout_s=1.0)
    master = Master(bus, the_law, lambda t: ref.motor_side_rad(t, cfg.gear_ratio), cfg,
                    log_frames=False, process_data=load_process_data(node_id))
    result = ControllerReplay(Comparison(), name)
    try:
        master.run(float(scenario["duration_s"]))
    except HilBenchError as err:
        result.notes.append(f"the master stopped: {err}")
    finally:
        bus.shutdown()
    got = [OutFrame(TraceFrame(seq, 0.0, c, d), sync, decoder.decode(c, d))
           for seq, c, d, sync in bus.sent]
    result.comparison = compare(expected, got, tolerances)
    result.inputs = bus.handed_over
    result.outputs_expected, result.outputs_got = len(expected), len(got)
    if not bus.exhausted:
        result.notes.append(f"{len(gated) - bus.handed_over} recorded drive frame(s) were never "
                            "handed over: the master stopped earlier than the recorded one")
    return result


