"""Two CiA 402 nodes on one coupled plant: the two-link arm's joints (ids 1 and 2).

Each joint is a full :class:`~drive_emulator.node.DriveNode` (its own object
dictionary from the EDS, SDO server, PDOs, heartbeat, CiA 402 machine) whose
axis is one joint of a shared :class:`~drive_emulator.two_link.TwoLinkArm`.
:class:`TwoLinkDrives` is the reactor of the pair, with the same
``boot`` / ``on_frame`` / ``poll`` surface as one node: every frame goes to
both nodes (each ignores the other's COB-IDs) and their answers are sent in
node order.

Lockstep coupling
-----------------
At SYNC k the plant integrates [k-1, k] once, with both joints' commands
latched at SYNC k-1: the first joint to handle SYNC k steps the plant, taking
its peer's command as it stands (the peer has not handled SYNC k yet, so that
is still the one of k-1); the second finds the plant already at k. The
coupling is exact and the pair is deterministic.

Real time
---------
With the realtime node clock, ``plant_time="sync"`` (the conformance suite's)
steps the plant one cycle per SYNC at whatever pace they come;
``plant_time="wall"`` (what ``hilbench run --robot two-link --clock realtime``
uses) keeps the plant's time with the wall clock at the granularity of a
cycle: a SYNC that comes ``m`` cycles after the previous one first runs the
``m - 1`` cycles in between with both commands held (the arm moves whether or
not the SYNC is on time), then its own; one that comes early still runs its
own cycle (the plant never goes back), and the absolute schedule catches up
at the next. The cycles run in between are counted (``wall_extra_cycles``).
A SYNC runs at most :data:`MAX_CATCH_UP_CYCLES` in between: a plant that
costs more than its cycle would otherwise fall further behind with each
catch-up and stop answering; the time beyond is dropped and counted
(``wall_dropped_cycles``; the run's verdict counts those cycles as late).
The drive function runs once per SYNC.

Joint specifics
---------------
- Power-on mode: the voltage mode (-1). 0x6071 carries the command voltage in
  10 mV (the amplifier input ``U_c``, clamped to its limit, 100 V by default;
  INTEGER16 in mV would stop at 32.7 V). CST, CSV and CSP work as on the
  single axis, through a current feedforward (:class:`JointDrive`); with the
  power stage off the command is 0 V.
- 0x60E4:01: the joint encoder, 2^20 counts per joint revolution; 0x6064: the
  motor encoder, 2^17 counts per motor revolution (``n q``).
- 0x6077: the motor torque ``Kt I`` in per mille of 1.27 Nm (the drive's rated
  torque unit); the record and telemetry carry the armature current (A) and the
  amplifier output (V) themselves.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from drive_emulator.axis import AxisConfig
from drive_emulator.cia402_drive import Cia402Drive
from drive_emulator.node import MAX_SYNC_GAP_S, CycleRecord, DriveNode, Frame, NodeClock
from drive_emulator.sensors import ARM_COUNTS_PER_REV, MOTOR_COUNTS_PER_REV, Encoder
from drive_emulator.two_link import Joint, TwoLinkArm, TwoLinkParams
from protocols import cia402, cob
from protocols.cia402 import Mode, State

#: 0x6071 counts of a two-link joint in the voltage mode (V per count).
VOLT_PER_COUNT = 0.01
#: Node ids of the two joints.
JOINT_NODE_IDS = (1, 2)
#: Wall plant time: the most cycles one SYNC runs in between (the rest is dropped).
MAX_CATCH_UP_CYCLES = 10
#: The two-link arm's default cycle time (s).
TWO_LINK_TS_S = 1e-3


@dataclass
class JointRecord(CycleRecord):
    """A joint's cycle record: the drive's, plus the electrical states."""

    current_a: list[float] = field(default_factory=list)
    motor_voltage_v: list[float] = field(default_factory=list)
    command_v: list[float] = field(default_factory=list)


class JointDrive(Cia402Drive):
    """The CiA 402 function of a joint: its output is the command voltage (V).

    In the voltage mode the voltage is the target (0x6071, 10 mV). In the other
    modes and the stopping reactions, the drive function of
    :class:`Cia402Drive` gives a motor torque (CST target, the P-PI loops of
    CSV / CSP, the braking ramps), and the joint's current feedforward turns it
    into the voltage that drives that current at the present speed,
    ``U_c = (R tau / Kt + Ke w_m) / Kv`` (the drive knows its motor, as a real
    one does after commissioning).
    """

    joint: Joint | None = None

    def torque(self, target: int, target_position: int, target_velocity: int,
               motor_counts: int, w_m_rad_s: float, max_torque_nm: float) -> float:
        """Command voltage (V) for the next cycle."""
        assert self.joint is not None
        j = self.joint
        if (self.sm.state is State.OPERATION_ENABLED and self.mode is Mode.VOLTAGE
                and self.held is None and not self.last_controlword & cia402.CW_HALT):
            volts = target * VOLT_PER_COUNT
        else:
            tau = super().torque(target, target_position, target_velocity, motor_counts,
                                 w_m_rad_s, max_torque_nm)
            if tau == 0.0 and not self.sm.power_stage_on:
                self.voltage_limited = False
                return 0.0
            # The torque limit (0x6072) acts on the current the feedforward asks for.
            clamped = max(-max_torque_nm, min(max_torque_nm, tau))
            volts = (j.resistance_ohm * clamped / j.emf_v_s_per_rad
                     + j.emf_v_s_per_rad * w_m_rad_s) / j.amp_gain
            if clamped != tau:
                # Statusword bit 11 (internal limit) reads this flag.
                self.voltage_limited = True
                return max(-j.limit_v, min(j.limit_v, volts))
        lim = j.limit_v
        self.voltage_limited = not -lim <= volts <= lim
        return max(-lim, min(lim, volts))


class SharedArm:
    """The coupled plant and the two joints' latched commands (V)."""

    def __init__(self, arm: TwoLinkArm) -> None:
        self.arm = arm
        self.peers: list[Callable[[], float]] = [lambda: 0.0, lambda: 0.0]


class JointAxis:
    """One joint of a :class:`SharedArm`, with the interface :class:`DriveNode` uses.

    Parameters
    ----------
    shared : the plant both joints share
    joint : 0 or 1
    config : cycle time and encoder resolutions (the motor encoder is at the
        motor shaft, the "arm" encoder at the joint)
    """

    def __init__(self, shared: SharedArm, joint: int, config: AxisConfig) -> None:
        self.shared = shared
        self.joint = joint
        self.config = config
        self.params = shared.arm.params
        self.max_torque_nm = config.max_torque_nm
        self.cycles = shared.arm.cycles
        self.time_s = shared.arm.time_s
        self.limited = False
        self.tau_applied_nm = 0.0
        self.motor_encoder = Encoder(config.motor_counts_per_rev)
        self.arm_encoder = Encoder(config.arm_counts_per_rev)

    @property
    def _gear(self) -> float:
        return self.shared.arm.params.joints[self.joint].gear_ratio

    def reconfigure(self, params: object = None, config: AxisConfig | None = None) -> None:
        """Encoder resolutions may change (0x2002); the plant stays as it is."""
        if config is not None:
            self.config = config
            self.motor_encoder = Encoder(config.motor_counts_per_rev)
            self.arm_encoder = Encoder(config.arm_counts_per_rev)

    def cycle(self, command_v: float) -> None:
        """Cycle [k-1, k] of this joint; steps the shared plant if the peer has not yet."""
        arm = self.shared.arm
        if arm.cycles <= self.cycles:
            u = [0.0, 0.0]
            u[self.joint] = command_v
            other = 1 - self.joint
            u[other] = self.shared.peers[other]()
            arm.cycle((u[0], u[1]))
        self.cycles += 1
        self.time_s = self.cycles * self.config.ts_s
        self.limited = arm.limited[self.joint]
        joint = arm.params.joints[self.joint]
        self.tau_applied_nm = joint.emf_v_s_per_rad * arm.x[4 + self.joint]

    @property
    def q_rad(self) -> float:
        """True joint angle (rad)."""
        return self.shared.arm.x[2 * self.joint]

    @property
    def w_rad_s(self) -> float:
        """True joint velocity (rad/s)."""
        return self.shared.arm.x[2 * self.joint + 1]

    @property
    def motor_counts(self) -> int:
        """Motor encoder (0x6064): ``n q`` at the motor shaft, counts."""
        return self.motor_encoder.counts(self._gear * self.q_rad)

    @property
    def arm_counts(self) -> int:
        """Joint encoder (0x60E4:01), counts."""
        return self.arm_encoder.counts(self.q_rad)

    @property
    def motor_velocity_rad_s(self) -> float:
        """True motor velocity ``n q'`` (rad/s)."""
        return self._gear * self.w_rad_s

    def counts(self) -> tuple[int, int]:
        """(:attr:`motor_counts`, :attr:`arm_counts`) in one call."""
        return self.motor_counts, self.arm_counts


class JointNode(DriveNode):
    """A :class:`DriveNode` on a :class:`JointAxis` (see the module docstring)."""

    axis: JointAxis  # type: ignore[assignment]

    def __init__(self, node_id: int, axis: JointAxis, **kwargs: object) -> None:
        super().__init__(node_id, axis, **kwargs)  # type: ignore[arg-type]
        if self.record is not None:
            self.record = JointRecord()

    def _new_drive(self) -> Cia402Drive:
        base = super()._new_drive()
        drive = JointDrive(ts_s=base.ts_s, motor_counts_per_rev=base.motor_counts_per_rev,
                           gains=base.gains, motor=base.motor, options=base.options,
                           mode=base.mode)
        drive.joint = self.axis.shared.arm.params.joints[self.axis.joint]
        return drive

    def _set_power_on_values(self, heartbeat_ms: int) -> None:
        config = self.axis.config
        values = {(0x1017, 0): heartbeat_ms, (0x6060, 0): int(Mode.VOLTAGE),
                  (0x2002, 1): config.motor_counts_per_rev,
                  (0x2002, 2): config.arm_counts_per_rev, (0x2001, 0): 0}
        for (index, sub), value in values.items():
            if index in self.od and sub in self.od[index]:
                entry = self.od.entry(index, sub)
                self.od.set(index, sub, value)
                entry.default = entry.value

    def _w_plant(self, entry: object, old: object) -> None:
        # 0x2000 (load case), 0x2001 (dead time), 0x2003 (friction) belong to the
        # single-axis arm; only the encoder resolutions (0x2002) apply to a joint.
        from dataclasses import replace

        from protocols.od import AbortCode, Entry, sdo_abort

        assert isinstance(entry, Entry)
        if self.drive.power_stage_on:
            raise sdo_abort(AbortCode.CANNOT_STORE_DEVICE_STATE)
        if entry.index != 0x2002:
            return
        value = entry.value
        assert isinstance(value, int)
        if value <= 0:
            raise sdo_abort(AbortCode.INVALID_VALUE)
        config = self.axis.config
        config = (replace(config, motor_counts_per_rev=value) if entry.sub == 1
                  else replace(config, arm_counts_per_rev=value))
        self.axis.reconfigure(None, config)
        self.drive.motor_counts_per_rev = config.motor_counts_per_rev
        self._resample()

    def _record(self) -> None:
        r, axis = self.record, self.axis
        assert isinstance(r, JointRecord)
        arm, j = axis.shared.arm, axis.joint
        gear = arm.params.joints[j].gear_ratio
        q, w = axis.q_rad, axis.w_rad_s
        r.time_s.append(axis.time_s)
        r.theta_m.append(gear * q)
        r.w_m.append(gear * w)
        r.theta_a.append(q)
        r.w_a.append(w)
        r.theta_l.append(q)
        r.w_l.append(w)
        r.tau_cmd_nm.append(self.command)
        r.tau_applied_nm.append(axis.tau_applied_nm)
        r.motor_counts.append(axis.motor_counts)
        r.arm_counts.append(axis.arm_counts)
        r.statusword.append(self.statusword)
        r.state.append(int(self.drive.sm.state))
        r.current_a.append(arm.x[4 + j])
        r.motor_voltage_v.append(arm.x[6 + j])
        r.command_v.append(arm.uc_applied[j])


class TwoLinkDrives:
    """The two joint nodes on one plant, as one reactor (see the module docstring).

    Parameters
    ----------
    params : the arm
    ts_s : cycle time (s)
    heartbeat_ms, record, clock, sdo_timeout_s : as for :class:`DriveNode`
    substeps : RK4 sub-steps per cycle, at least
    plant_time : "sync" or "wall" (realtime clock only; the module docstring)
    """

    def __init__(self, params: TwoLinkParams, ts_s: float = TWO_LINK_TS_S,
                 heartbeat_ms: int = 100, record: bool = True,
                 clock: NodeClock | str = NodeClock.LOCKSTEP, substeps: int = 1,
                 sdo_timeout_s: float = 1.0, plant_time: str = "sync") -> None:
        if plant_time not in ("sync", "wall"):
            raise ValueError(f"plant time {plant_time!r}: use sync or wall")
        if plant_time == "wall" and NodeClock(clock) is not NodeClock.REALTIME:
            raise ValueError("a plant on wall time needs the realtime clock")
        self._wall_plant = plant_time == "wall"
        self._anchor_s: float | None = None
        self.shared = SharedArm(TwoLinkArm(params, ts_s, substeps))
        config = AxisConfig(ts_s=ts_s, substeps=1, dead_time_s=0.0,
                            motor_counts_per_rev=MOTOR_COUNTS_PER_REV,
                            arm_counts_per_rev=ARM_COUNTS_PER_REV)
        self.nodes: list[JointNode] = []
        for j, node_id in enumerate(JOINT_NODE_IDS):
            axis = JointAxis(self.shared, j, config)
            self.nodes.append(JointNode(node_id, axis, heartbeat_ms=heartbeat_ms, record=record,
                                        clock=clock, sdo_timeout_s=sdo_timeout_s))
        for j, node in enumerate(self.nodes):
            self.shared.peers[j] = _command_of(node)
        self.clock = self.nodes[0].clock
        self.stats = self.nodes[0].stats
        #: The records are saved at the end (``--record``): telemetry must not drain them.
        self.keeps_record = record
        self._m2_step: tuple[float, float] | None = None

    @property
    def drive(self) -> Cia402Drive:
        """Node 1's CiA 402 function (the serve loop times SYNC by its state)."""
        return self.nodes[0].drive

    @property
    def axis(self) -> JointAxis:
        """Node 1's axis (its config gives the cycle time)."""
        return self.nodes[0].axis

    def schedule_m2(self, at_s: float, mass_kg: float) -> None:
        """From the first cycle that starts at or after ``at_s`` (simulated s), ``m2 = mass_kg``."""
        if not (math.isfinite(at_s) and at_s >= 0 and math.isfinite(mass_kg) and mass_kg > 0):
            raise ValueError(f"m2 step {at_s} s -> {mass_kg} kg: need a time >= 0 and a mass > 0")
        self._m2_step = (at_s, mass_kg)

    @property
    def arm(self) -> TwoLinkArm:
        """The shared plant."""
        return self.shared.arm

    def set_m2(self, mass_kg: float) -> None:
        """The gripper's mass changes now (between two cycles)."""
        self.arm.set_params(self.arm.params.with_m2(mass_kg))

    def boot(self, now_s: float | None = None) -> list[Frame]:
        """Power on both nodes."""
        return [f for node in self.nodes for f in node.boot(now_s)]

    def on_frame(self, cob_id: int, data: bytes, now_s: float | None = None) -> list[Frame]:
        """One received frame to both nodes; their frames to send, node 1's first."""
        out: list[Frame] = []
        if self._wall_plant and cob_id == cob.SYNC_ID and now_s is not None:
            self._catch_up(now_s)
        step = self._m2_step
        if step is not None and cob_id == cob.SYNC_ID and self.arm.time_s + 1e-12 >= step[0]:
            self.set_m2(step[1])
            self._m2_step = None
        for node in self.nodes:
            out += node.on_frame(cob_id, data, now_s)
        return out

    def _catch_up(self, now_s: float) -> None:
        """Wall plant time: the cycles between the previous SYNC and this one, the
        commands held (see the module docstring)."""
        arm, ts = self.arm, self.arm.ts_s
        if self._anchor_s is None:
            # This SYNC ends cycle arm.cycles + 1 on the wall clock.
            self._anchor_s = now_s - ts * (arm.cycles + 1)
            return
        extra = round((now_s - self._anchor_s) / ts) - arm.cycles - 1
        cap = min(math.ceil(MAX_SYNC_GAP_S / ts), MAX_CATCH_UP_CYCLES)
        if extra > cap:
            # A plant slower than the wall clock would fall further behind with
            # every catch-up: the time beyond the cap is dropped, and counted.
            self.stats["wall_dropped_cycles"] += extra - cap
            self._anchor_s += (extra - cap) * ts
            extra = cap
        if extra <= 0:
            return
        held = (self.nodes[0].command, self.nodes[1].command)
        for _ in range(extra):
            arm.cycle(held)
        self.stats["wall_extra_cycles"] += extra
        for node in self.nodes:
            node.axis.cycles = arm.cycles
            node.axis.time_s = arm.time_s

    def poll(self, now_s: float | None = None) -> list[Frame]:
        """Both nodes' timers."""
        return [f for node in self.nodes for f in node.poll(now_s)]

    def next_deadline_s(self) -> float | None:
        """The earlier of the nodes' next timers."""
        times = [t for node in self.nodes if (t := node.next_deadline_s()) is not None]
        return min(times) if times else None


def _command_of(node: JointNode) -> Callable[[], float]:
    return lambda: node.command



def save_records(path: Path, drives: TwoLinkDrives) -> None:
    """Both joints' cycle records and counters in one .npz (``drive1_<field>``, ...),
    written atomically."""
    import json
    from dataclasses import asdict

    import numpy as np

    from bench.atomic import write_whole

    arrays: dict[str, np.ndarray] = {}
    stats = {}
    for node in drives.nodes:
        assert node.record is not None
        for key, values in asdict(node.record).items():
            arrays[f"drive{node.node_id}_{key}"] = np.asarray(values)
        stats[f"drive{node.node_id}"] = dict(node.stats)
    arrays["stats_json"] = np.asarray(json.dumps(stats))
    write_whole(path, lambda tmp: np.savez(tmp, **arrays))  # type: ignore[arg-type]
