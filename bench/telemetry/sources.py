"""The bench's sources: what the drive emulator and the controller publish.

* ``drive<id>/state`` -- every SYNC of the drive: the true (unquantized)
  motor, gear-output and load-tip positions and velocities, the quantized
  encoder readings, torque commanded and applied, statusword and CiA 402
  state. Fields follow :class:`drive_emulator.node.CycleRecord`.
* ``drive1/state``, ``drive2/state`` of the two-link arm (one process, both
  joints): the same per joint, plus the armature current, the motor voltage
  and the command voltage (:class:`drive_emulator.two_link_node.JointRecord`).
* ``controller/state`` -- every control cycle: reference, the measurements
  the law used, its errors and command, its internal states. Fields follow
  :class:`bench.controller.master.ControllerRecord` plus the law's signals.
* ``bus/frames``, ``bus/load`` -- the bus: a tap on the bus itself
  (:mod:`bench.telemetry.bustap`, as ``hilbench run`` records it), else the
  master's frame log (:class:`~bench.telemetry.publisher.FrameTap`); with a tap,
  the master's log is ``controller/frames``.

Both read the records their process keeps anyway (hooked in
``drive_emulator.runner.serve`` and through ``Master.on_cycle``), so neither
the drive node nor the master knows about telemetry.
"""

from __future__ import annotations

import dataclasses
import math
from importlib import resources
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bench.telemetry.publisher import ColumnTap, FrameTap, Publisher
from protocols import od

if TYPE_CHECKING:
    from bench.controller.master import Master
    from drive_emulator.node import DriveNode

DRIVE_DOCS = {
    "theta_m": "true motor shaft angle (rad), unquantized",
    "w_m": "true motor velocity (rad/s)",
    "theta_a": "true gear output (arm) angle (rad)",
    "w_a": "true gear output velocity (rad/s)",
    "theta_l": "true load tip angle (rad)",
    "w_l": "true load tip velocity (rad/s)",
    "tau_cmd_nm": "torque the drive commands for the next cycle (Nm)",
    "tau_applied_nm": "torque actually applied, after dead time and limits (Nm)",
    "motor_counts": "motor encoder reading 0x6064 (counts, 2^17 per rev)",
    "arm_counts": "arm encoder reading 0x60E4:01 (counts, 2^20 per rev)",
    "statusword": "CiA 402 statusword 0x6041",
    "state": "CiA 402 state (protocols.cia402.State)",
}

CONTROLLER_DOCS = {
    "time_s": "time since OPERATION ENABLED (s)",
    "ref_deg": "reference, arm side (deg)",
    "ref_ff_deg": "reference after the feedforward filter, arm side (deg)",
    "motor_counts": "motor encoder counts the law used",
    "arm_counts": "arm encoder counts the law used",
    "w_m_rad_s": "motor velocity estimate (rad/s)",
    "tau_cmd_nm": "torque command sent (Nm)",
    "tau_actual_nm": "torque actual 0x6077 received (Nm)",
    "statusword": "statusword received",
    "late": "1 if the TPDOs missed the cycle (real time)",
    "e_pos_rad": "position error r' - N theta_a, input of C_p (rad, motor side)",
    "w_ref_rad_s": "velocity reference, output of C_p plus feedforward (rad/s)",
    "e_vel_rad_s": "velocity error w_ref - w_m, input of C_v (rad/s)",
    "tau_ff_nm": "feedforward torque (Nm)",
    "x_cp": "state of the position controller C_p",
    "x_cv": "state of the velocity controller C_v",
    "x_ff": "state of the feedforward filter",
}

_NOT_PER_CYCLE = {"frames", "emergencies"}

JOINT_DOCS = {
    **DRIVE_DOCS,
    "current_a": "armature current (A)",
    "motor_voltage_v": "armature voltage, the amplifier's output (V)",
    "command_v": "command voltage the drive holds this cycle (V)",
}

TWO_LINK_CONTROLLER_DOCS = {
    "ref1_rad": "joint 1 reference as run (rad)",
    "ref2_rad": "joint 2 reference as run (rad)",
    "counts1": "joint 1 encoder counts the law used (2^20 per rev)",
    "counts2": "joint 2 encoder counts the law used (2^20 per rev)",
    "command1": "joint 1 command 0x6071 sent (10 mV)",
    "command2": "joint 2 command 0x6071 sent (10 mV)",
    "statusword1": "joint 1 statusword received",
    "statusword2": "joint 2 statusword received",
}


class _Taps:
    """Several taps polled, flushed and released as one (a process serving two nodes)."""

    def __init__(self, taps: list[ColumnTap]) -> None:
        self.taps = taps

    def poll(self) -> None:
        for t in self.taps:
            t.poll()

    def flush(self) -> None:
        for t in self.taps:
            t.flush()

    def release(self) -> None:
        for t in self.taps:
            t.release()


def _list_fields(record: Any, exclude: set[str]) -> dict[str, list[Any]]:
    """The per-cycle lists of a record dataclass (one entry per cycle)."""
    return {f.name: value for f in dataclasses.fields(record)
            if f.name not in exclude and isinstance(value := getattr(record, f.name), list)}


def drive_tap(publisher: Publisher, node: DriveNode, drain: bool) -> ColumnTap | _Taps:
    """The tap of ``drive<id>/state`` on the node's cycle record (of both joints'
    ``drive1/state`` and ``drive2/state`` for the two-link arm's pair of nodes).

    Parameters
    ----------
    publisher : the drive process's publisher
    node : a node that keeps a record (``record=True``)
    drain : the record is kept only for telemetry (no record directory asked for)
    """
    pair = getattr(node, "nodes", None)
    if pair is not None:
        # The two-link arm: one tap per joint node; a record kept for --record is not drained.
        keep = bool(getattr(node, "keeps_record", False))
        return _Taps([_joint_tap(publisher, n, drain and not keep) for n in pair])
    rec = node.record
    if rec is None:
        raise ValueError("the drive node keeps no cycle record to publish")
    columns = _list_fields(rec, {"time_s"})
    return ColumnTap(publisher, f"drive{node.node_id}", "state", "hilbench_msgs/msg/DriveState",
                     rec.time_s, columns, DRIVE_DOCS, drain)


def _joint_tap(publisher: Publisher, node: DriveNode, drain: bool) -> ColumnTap:
    rec = node.record
    if rec is None:
        raise ValueError("the joint node keeps no cycle record to publish")
    return ColumnTap(publisher, f"drive{node.node_id}", "state", "hilbench_msgs/msg/JointState",
                     rec.time_s, _list_fields(rec, {"time_s"}), JOINT_DOCS, drain)


def two_link_controller_tap(publisher: Publisher, record: Any, drain: bool) -> ColumnTap:
    """``controller/state`` of the two-link master's record
    (:class:`bench.controller.two_link.TwoLinkRecord`)."""
    return ColumnTap(publisher, "controller", "state",
                     "hilbench_msgs/msg/TwoLinkControllerState", record.time_s,
                     _list_fields(record, _NOT_PER_CYCLE | {"time_s"}),
                     {**CONTROLLER_DOCS, **TWO_LINK_CONTROLLER_DOCS}, drain)


def drive_config(publisher: Publisher, node: DriveNode, settings: dict[str, Any],
                 eds: Path | None = None) -> None:
    """Publish the drive's settings and the EDS it serves (``eds``, else the bundled one)."""
    if eds is None:
        name = od.DEFAULT_EDS_NAME
        text = resources.files("protocols").joinpath(name).read_text(encoding="utf-8")
    else:
        name, text = eds.name, eds.read_text(encoding="utf-8", errors="replace")
    publisher.config(f"drive{node.node_id}", {**settings, "eds": name},
                     [(name, "text/plain", text)])


class ControllerTelemetry:
    """Publishes the master's cycles: ``controller/state`` and the bus.

    Install with ``master.on_cycle = telemetry.on_cycle``.

    Parameters
    ----------
    publisher : the controller process's publisher
    master : the master (its record, law and config are read, never changed)
    bitrate, data_bitrate, fd : the bus, for the wire time of each frame
    drain : the records are kept only for telemetry (no record directory asked for)
    frames_as : ``bus``: the master's frame log is the bus channel; ``controller``: a
        bus tap records the bus and the log is ``controller/frames``
    """

    def __init__(self, publisher: Publisher, master: Master, bitrate: int, data_bitrate: int,
                 fd: bool, drain: bool, frames_as: str = "bus") -> None:
        self.master = master
        rec = master.record
        cfg = master.cfg
        self._ts_s = cfg.ts_s
        self._arm_scale = 2.0 * math.pi * cfg.gear_ratio / master.units.arm_counts_per_rev
        self._t: list[float] = []
        self._signals: dict[str, list[Any]] = {
            "e_pos_rad": [], "w_ref_rad_s": [], "e_vel_rad_s": [], "tau_ff_nm": []}
        # The law's controller states, where it has them (CascadeLaw's steppers).
        self._steppers = {name: st for name, attr in (("x_cp", "_cp"), ("x_cv", "_cv"),
                                                      ("x_ff", "_ff"))
                          if (st := getattr(master.law, attr, None)) is not None
                          and len(st.x)}
        for name in self._steppers:
            self._signals[name] = []
        columns = _list_fields(rec, _NOT_PER_CYCLE)
        self.state = ColumnTap(publisher, "controller", "state",
                               "hilbench_msgs/msg/ControllerState", self._t,
                               {**columns, **self._signals}, CONTROLLER_DOCS, drain)
        self.bus = FrameTap(publisher, rec.frames, cfg.ts_s, bitrate, data_bitrate, fd, drain,
                            source=frames_as)
        self._drain = drain
        # The per-cycle hook's work, looked up once (the lists are emptied in place, never
        # replaced): it runs in the control loop's own thread.
        sig = self._signals
        self._append_t = self._t.append
        self._appends = (sig["e_pos_rad"].append, sig["w_ref_rad_s"].append,
                         sig["e_vel_rad_s"].append, sig["tau_ff_nm"].append)
        self._stepper_appends = tuple((sig[name].append, st)
                                      for name, st in self._steppers.items())
        self._polls = (self.state.poll, self.bus.poll)

    def on_cycle(self, cycle: int) -> None:
        """After each control cycle; ``cycle`` is the number of the SYNC just sent."""
        master = self.master
        rec, law = master.record, master.law
        # This cycle's samples are those of the previous SYNC.
        self._append_t((cycle - 1) * self._ts_s)
        e_pos, w_refs, e_vel, tau_ff = self._appends
        w_ref = float(getattr(law, "w_ref", 0.0))
        e_pos(law.r_arm - rec.arm_counts[-1] * self._arm_scale)
        w_refs(w_ref)
        e_vel(w_ref - rec.w_m_rad_s[-1])
        tau_ff(float(getattr(law, "tau_ff", 0.0)))
        for append, st in self._stepper_appends:
            append(st.x)  # steppers replace x each step, never mutate it
        state_poll, bus_poll = self._polls
        state_poll()
        bus_poll(cycle)

    def release(self, cycle: int) -> None:
        """Hand over and drop every row and the frames of cycles before ``cycle``: the
        record's owner saved them and empties the record (see :func:`bench.records.take`)."""
        self.state.release()
        self.bus.release(cycle)
