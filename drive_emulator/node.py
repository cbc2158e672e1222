"""The drive node: a CiA 301 slave (NMT, SDO, PDO, SYNC, heartbeat, EMCY) around a CiA 402 axis.

The node is a reactor without I/O: :meth:`DriveNode.on_frame` takes one frame
and returns the frames to send, :meth:`DriveNode.poll` returns what timers
produce. Its object dictionary is loaded from the EDS
(:mod:`protocols.od`, ``hilbench_drive.eds`` by default) and served by the
pure SDO server of :mod:`protocols.sdo`; the PDOs are compiled from that
dictionary (:mod:`drive_emulator.pdo_engine`) and the CiA 402 drive function
is :mod:`drive_emulator.cia402_drive`.

Time
----
The plant advances only on SYNC: at SYNC k the axis integrates over
[k-1, k] with the torque latched at SYNC k-1, samples the encoders, sends the
synchronous TPDOs, and latches the newest synchronous RPDO received since
SYNC k-1 for [k, k+1] (CiA 301: synchronous RPDO data acts at the next SYNC);
the controlword it carries is applied to the state machine then, too. That
holds in every NMT state: SYNC is the emulator's clock as well as a service
(in STOPPED or PRE-OPERATIONAL the plant still advances, no PDO moves).

The services that run without SYNC -- producer heartbeat, heartbeat consumer,
SDO timeout, TPDO event timer and inhibit time, RPDO deadline monitoring --
run on one of two clocks (:class:`NodeClock`):

- ``lockstep`` (default): simulated time, checked at every SYNC (and, for
  event-driven TPDOs, after every frame). Nothing depends on the wall clock,
  so a lockstep run is bit-for-bit deterministic. Without SYNC these timers
  stand still.
- ``realtime``: the wall clock of the process, which the caller passes as
  ``now_s`` to :meth:`DriveNode.on_frame` and :meth:`DriveNode.poll` (the
  node itself never reads a clock). This is what a CANopen tool expects of a
  drive (heartbeats while nobody sends SYNC, SDO timeouts in seconds); the
  conformance suite and the canopen tests run the emulator so, with the
  plant stepped one ``ts_s`` per SYNC at whatever pace they send them (so
  their checks of the drive's loops do not depend on the host keeping pace
  with a 4 kHz drive function on the wall clock).
  With ``plant_time=wall`` (what a real-time run uses) the plant still
  moves only on SYNC, but by the wall time since the previous SYNC
  in the drive's own sub-steps (``ts_s / substeps``; the remainder carries
  to the next SYNC, so the plant's time keeps pace with the wall clock),
  not by one ``ts_s``: a master's SYNC jitter reaches the physics as on
  hardware, where the arm moves whether or not the next SYNC is on time.
  The drive function keeps its own cycle of ``ts_s`` locked to SYNC: after
  a late SYNC it has run its own cycles in between (encoders, CSP / CSV
  loops, reactions), and the velocity estimate differentiates over the
  cycle's real length.
  The first SYNC (and one without a wall time) advances one ``ts_s``; a
  gap above :data:`MAX_SYNC_GAP_S` advances that much and is counted
  (``sync_gap_capped``).

There is no automatic switch (e.g. "wall clock when no SYNC came for a
while"): wall-clock events before the first SYNC or after the last one would
land in a lockstep run's recording and break its determinism.

NMT
---
Boot-up message, then PRE-OPERATIONAL. PDOs only in OPERATIONAL; SDO in
PRE-OPERATIONAL and OPERATIONAL, not in STOPPED (no answer); EMCY not in
STOPPED (0x1001 / 0x1003 are still kept). Reset communication restores
0x1000-0x1FFF to their power-on values, drops any SDO transfer and latched
RPDO, recompiles the PDOs and sends the boot-up message; reset node
(application) additionally restores 0x2000-0x9FFF, clears the errors and
restarts the CiA 402 machine (NOT READY TO SWITCH ON -> SWITCH ON DISABLED)
with the plant as it was configured at power-on. Leaving OPERATIONAL while
OPERATION ENABLED (stop, pre-operational, reset communication) takes an
internal quick stop: the master can no longer command the drive by PDO.

Power-on values are the EDS defaults except where the emulator was
configured otherwise (heartbeat time, load case, dead time, encoder
resolutions, Coulomb friction, max torque): a reset returns to those.

Object dictionary effects
-------------------------
- 0x6040 by SDO (or an asynchronous RPDO) acts at once, by a synchronous RPDO
  at the next SYNC. 0x6060 refuses an unsupported mode with abort 0x06090030.
- PDO mapping (0x1600-0x17FF, 0x1A00-0x1BFF) only in PRE-OPERATIONAL
  (0x08000022 otherwise), by the CiA 301 procedure the dictionary enforces.
  PDO, SYNC (0x1005) and EMCY (0x1014) COB-IDs that CiA 301 restricts or
  another of the node's objects uses are refused (0x06090030), as are the
  RTR-only TPDO types 252 / 253 and a change of the inhibit time of a valid
  PDO. 0x1014 changes its CAN-ID only while bit 31 (invalid) is set.
- 0x2000-0x2003 (load case, dead time, encoder resolutions, Coulomb
  friction) change the plant at once, but only while the power stage is off
  (0x08000022 otherwise), i.e. between two cycles and without torque in the
  dead time. 0x2010 (loop gains), 0x2030 (DC motor) and 0x6072 (max torque)
  act from the next cycle on in any state.

Errors and EMCY
---------------
Every error sends an EMCY (error code, 0x1001, five zero bytes), sets its bits
in 0x1001 (bit 0, generic error, with any error) and is recorded in 0x1003
(newest in sub1). The EMCY inhibit time 0x1015 (units of 100 us, CiA 301)
spaces the EMCY frames: one inside it waits (a short queue, in order, each
with the 0x1001 of its error), and an error whose code is already waiting is
not queued nor recorded again (counted in ``stats["emcy_coalesced"]``), so a
flood of bad RPDOs neither floods the bus nor fills 0x1003 with one error. Faults (heartbeat
consumer timeout 0x8130) also set 0x603F and start the CiA 402 fault
reaction; warnings (RPDO length 0x8210, RPDO timeout 0x8250) leave the state
as it is and set statusword bit 7. A rising edge of controlword bit 7 (fault
reset; in FAULT also transition 15) clears 0x1001 and 0x603F and sends EMCY
0x0000 ("error reset"); 0x1003 is a history and stays until 0 is written to
its sub0 (CiA 301).

Bad input never stops the node: an RPDO of the wrong length is dropped and
answered with EMCY 0x8210, unknown COB-IDs are ignored (they belong to other
nodes), malformed NMT frames and SDO requests that are not 8 bytes long are
ignored (as CANopenNode does), and a controlword that is no valid command in
the current state leaves the state as it is. Each case is counted in
:attr:`DriveNode.stats`.
"""

from __future__ import annotations

import logging
import math
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field, fields, replace
from enum import StrEnum

from drive_emulator import pdo_engine
from drive_emulator.axis import RATED_TORQUE_NM, Axis, AxisConfig, nm_to_per_mille
from drive_emulator.cia402_drive import (
    STANDSTILL_RAD_S,
    SUPPORTED_MODES,
    Cia402Drive,
    DcMotor,
    LoopGains,
    Options,
)
from drive_emulator.pdo_engine import Getter, Rpdo, Setter, Tpdo
from drive_emulator.plant import ArmParams, Load, arm_params
from drive_emulator.sensors import wrap_int32
from protocols import cia402, cob, emcy, nmt
from protocols.cia402 import Mode, State, StateMachine
from protocols.errors import ConfigError, FrameDecodeError, SdoAbortedError
from protocols.nmt import NmtCommand, NmtState
from protocols.od import (
    AbortCode,
    Entry,
    ObjectDictionary,
    Value,
    load_default,
    push_error_history,
    sdo_abort,
)
from protocols.sdo import DEFAULT_TIMEOUT_S, SdoServer

__all__ = ["STANDSTILL_RAD_S", "CycleRecord", "DriveNode", "Frame", "NodeClock"]

log = logging.getLogger(__name__)

Frame = tuple[int, bytes]


#: Longest wall time (s) one SYNC advances the plant in realtime mode: far
#: beyond any cyclic run, short enough that a SYNC after a long pause (a
#: conformance session, a master stopped in a debugger) costs milliseconds.
MAX_SYNC_GAP_S = 1.0


class PlantTime(StrEnum):
    """How far a SYNC advances the plant."""

    #: One cycle ``ts_s`` per SYNC, whenever it comes.
    SYNC = "sync"
    #: The wall time since the previous SYNC (realtime clock only).
    WALL = "wall"


class NodeClock(StrEnum):
    """The clock of the services that run without SYNC (see the module docstring)."""

    LOCKSTEP = "lockstep"
    REALTIME = "realtime"


#: Objects the node cannot work without.
REQUIRED_OBJECTS = frozenset({0x1000, 0x1001, 0x1017, 0x6040, 0x6041, 0x6060, 0x6061, 0x6064,
                              0x6071, 0x6077})

#: 0x2000 load case -> Table 3 load.
LOAD_CASES = (Load.KG15, Load.KG12_5, Load.KG10)

_COMM_END = 0x1FFF
_STANDSTILL = STANDSTILL_RAD_S
#: EMCY frames that may wait for the inhibit time (0x1015); more are dropped and counted.
_EMCY_QUEUE = 8
#: Targets the node mirrors in attributes, since they are read every SYNC.
_TARGETS = {0x6071: "_target_torque", 0x607A: "_target_position", 0x60FF: "_target_velocity"}
#: Statusword bits of each state, with "remote" (the controlword is obeyed).
_STATE_WORD = {s: cia402.statusword_bits(s) | cia402.SW_REMOTE for s in State}
# Enum members read on every SYNC, as module constants (a member's lookup on its
# class costs more than the comparison).
_OPERATIONAL = NmtState.OPERATIONAL
_ENABLED = State.OPERATION_ENABLED
_CST = Mode.CYCLIC_SYNC_TORQUE
#: The live objects (the ``live`` getters of ``DriveNode._install_hooks``) as the
#: node's attributes that hold them.
_LIVE_FIELDS = {
    (0x1001, 0): "error_register", (0x603F, 0): "error_code", (0x6041, 0): "statusword",
    (0x6061, 0): "_mode_code", (0x6064, 0): "_motor_counts",
    (0x606C, 0): "_velocity_counts_s", (0x6077, 0): "_torque_actual",
    (0x60E4, 1): "_arm_counts",
}
#: The controlword a master repeats in each state: normal cyclic traffic.
_HOLD_COMMANDS: dict[State, tuple[int, ...]] = {
    State.SWITCH_ON_DISABLED: (0x0000, 0x0080),
    State.READY_TO_SWITCH_ON: (0x0006,),
    State.SWITCHED_ON: (0x0007,),
    State.OPERATION_ENABLED: (0x000F,),
}


@dataclass
class CycleRecord:
    """What the drive knows at the end of each cycle (one list per field)."""

    time_s: list[float] = field(default_factory=list)
    theta_m: list[float] = field(default_factory=list)
    w_m: list[float] = field(default_factory=list)
    theta_a: list[float] = field(default_factory=list)
    w_a: list[float] = field(default_factory=list)
    theta_l: list[float] = field(default_factory=list)
    w_l: list[float] = field(default_factory=list)
    tau_cmd_nm: list[float] = field(default_factory=list)
    tau_applied_nm: list[float] = field(default_factory=list)
    motor_counts: list[int] = field(default_factory=list)
    arm_counts: list[int] = field(default_factory=list)
    statusword: list[int] = field(default_factory=list)
    state: list[int] = field(default_factory=list)


class DriveNode:
    """A CiA 402 drive with one axis, behind a CiA 301 slave.

    Parameters
    ----------
    node_id : int
        CANopen node id (1-127).
    axis : Axis
        The emulated axis; its configuration gives the power-on values of the
        plant objects 0x2000-0x2003 and of 0x6072.
    heartbeat_ms : int
        Power-on producer heartbeat time (0x1017, ms; 0 = off).
    record : bool
        Keep a :class:`CycleRecord` of every cycle.
    od : ObjectDictionary, optional
        The dictionary to serve (e.g. from ``--eds``); default: the bundled
        EDS. Its node id must be ``node_id``.
    clock : NodeClock
        Lockstep (default) or realtime timers.
    sdo_timeout_s : float
        A segmented / block SDO transfer whose client is silent for longer
        (s, on ``clock``) is aborted with 0x05040000.
    plant_time : PlantTime
        One ``ts_s`` per SYNC (default), or the wall time between SYNCs
        (realtime clock only).

    Raises
    ------
    ConfigError
        The dictionary lacks an object the node needs, has another node id,
        or a power-on value does not fit it.
    """

    def __init__(
        self,
        node_id: int,
        axis: Axis,
        heartbeat_ms: int = 100,
        record: bool = True,
        *,
        od: ObjectDictionary | None = None,
        clock: NodeClock | str = NodeClock.LOCKSTEP,
        sdo_timeout_s: float = DEFAULT_TIMEOUT_S,
        plant_time: PlantTime | str = PlantTime.SYNC,
    ) -> None:
        self.node_id = cob.check_node_id(node_id)
        self.axis = axis
        self.clock = NodeClock(clock)
        self._realtime = self.clock is NodeClock.REALTIME
        self.plant_time = PlantTime(plant_time)
        if self.plant_time is PlantTime.WALL and not self._realtime:
            raise ValueError("a plant on wall time needs the realtime clock")
        self._wall_plant = self.plant_time is PlantTime.WALL
        self.od = od if od is not None else load_default(node_id)
        if self.od.node_id != node_id:
            raise ConfigError(f"object dictionary for node {self.od.node_id}, not {node_id}")
        missing = sorted(REQUIRED_OBJECTS - set(self.od.objects))
        if missing:
            raise ConfigError(f"object dictionary lacks {', '.join(f'0x{i:04X}' for i in missing)}")
        self.sdo = SdoServer(self.od, node_id, timeout_s=sdo_timeout_s)
        self.stats: Counter[str] = Counter()
        self.record = CycleRecord() if record else None
        self._appends: tuple[Callable[[object], None], ...] = ()
        self._appends_of: CycleRecord | None = None
        self.rpdo_miss_limit = 10  # consecutive missed cycles that raise an EMCY
        self.nmt_state = NmtState.BOOT_UP
        self.error_register = 0
        self.error_code = 0  # 0x603F: the last fault
        self._power_on_params = axis.params
        self._power_on_config = axis.config
        self._power_on_max_torque_nm = axis.max_torque_nm
        self._set_power_on_values(heartbeat_ms)
        self._emcy_id = cob.emcy_id(node_id)
        self._emcy_valid = True
        self._emcy_inhibit_s = 0.0
        self._emcy_next_s = -math.inf
        self._emcy_queue: list[tuple[int, int]] = []  # (error code, 0x1001) waiting
        self._hb_id = cob.heartbeat_id(node_id)
        self._sdo_tx = self.sdo.tx_cob_id
        self._sdo_rx = self.sdo.rx_cob_id
        self._out: list[Frame] = []
        self._wall_s = 0.0
        self._wall_given = False
        # Realtime plant: the wall time (s) at which the plant's sub-step count
        # was zero, and the sub-steps integrated since (None: no SYNC yet).
        self._plant_anchor_s: float | None = None
        self._plant_substeps = 0
        self._since_sample = 0
        self._sdo_last_s = 0.0
        self._tau_cmd_nm = 0.0
        self._missed_streak = 0
        self._rpdo_seen = False
        self._cw_in: int | None = None
        self._mode_in: int | None = None
        self._sampled_status: int | None = None
        self._motor_counts: int = 0
        self._arm_counts: int = 0
        self._velocity_counts_s: int = 0
        self._w_meas = 0.0
        self._per_ts = self._rad_per_count_ts = 0.0
        self._resample()
        self._tpdos: dict[int, Tpdo] = {}
        self._rpdos: dict[int, Rpdo] = {}
        self._sync_tpdos: list[Tpdo] = []
        self._event_tpdos: list[Tpdo] = []
        self._sync_rpdos: list[Rpdo] = []
        self._handlers: dict[int, Callable[[bytes], None]] = {}
        self._sync_id = cob.SYNC_ID
        self._hb_period_s = 0.0
        self._next_hb_s = 0.0
        self._consumer: tuple[int, float] | None = None
        self._consumer_deadline_s = math.inf
        # Mirrors of the targets (0x6071, 0x607A, 0x60FF), read every SYNC.
        self._target_torque = self._target_position = self._target_velocity = 0
        self._monitored_rpdos: list[Rpdo] = []
        self._timed_services = False
        self._live: dict[tuple[int, int], Getter] = {}
        self._live_fields: dict[tuple[int, int], str] = {}
        self.drive = self._new_drive()
        self._install_hooks()
        self._load_communication()

    # -- public state ------------------------------------------------------

    @property
    def sm(self) -> StateMachine:
        """The CiA 402 state machine."""
        return self.drive.sm

    @property
    def mode(self) -> Mode:
        """The mode in force (0x6061)."""
        return self.drive.mode

    @property
    def heartbeat_ms(self) -> int:
        """Producer heartbeat time in force (0x1017, ms)."""
        value = self.od.get(0x1017)
        assert isinstance(value, int)
        return value

    @property
    def command(self) -> float:
        """The command latched for the cycle in progress (what the next SYNC integrates)."""
        return self._tau_cmd_nm

    @property
    def now_s(self) -> float:
        """The node's clock: simulated time (lockstep) or the last wall time given."""
        return self._wall_s if self._realtime else self.axis.time_s

    @property
    def statusword(self) -> int:
        """0x6041 for the current state."""
        if self._sampled_status is not None:
            return self._sampled_status
        drive = self.drive
        state = drive.sm.state
        word = _STATE_WORD[state]
        limited = self.axis.limited or drive.voltage_limited
        if limited:
            word |= cia402.SW_INTERNAL_LIMIT
        if self.error_register:
            word |= cia402.SW_WARNING
        if (state is _ENABLED and drive.mode is _CST
                and drive.held is None and not drive.last_controlword & cia402.CW_HALT):
            # CST running (every SYNC of a run): target reached = not limited.
            if not limited:
                word |= cia402.SW_TARGET_REACHED
        elif drive.target_reached(limited, self._standstill()):
            word |= cia402.SW_TARGET_REACHED
        return word

    # -- life cycle --------------------------------------------------------

    def boot(self, now_s: float | None = None) -> list[Frame]:
        """Power on: reset application, boot-up message, then pre-operational."""
        self._tick(now_s)
        self._reset_node()
        return self._drain()

    # -- frames ------------------------------------------------------------

    def on_frame(self, cob_id: int, data: bytes, now_s: float | None = None) -> list[Frame]:
        """Handle one received frame; return the frames to send.

        Parameters
        ----------
        cob_id : int
            11-bit identifier.
        data : bytes
            Payload.
        now_s : float, optional
            Wall time (s, monotonic) in realtime mode; ignored in lockstep.
        """
        handler = self._handlers.get(cob_id)
        if self._realtime:
            self._tick(now_s)
        if handler is None:
            self.stats["ignored_frames"] += 1
        else:
            handler(data)
        if self._realtime:
            self._timers(self._wall_s)
        elif self._event_tpdos and self.nmt_state == _OPERATIONAL:
            self._events(self.axis.time_s)
        out = self._out
        self._out = []
        return out

    def poll(self, now_s: float | None = None) -> list[Frame]:
        """Frames the timers produce by ``now_s`` (realtime mode; lockstep: none)."""
        if self._realtime:
            self._tick(now_s)
            self._timers(self._wall_s)
        return self._drain()

    def next_deadline_s(self) -> float | None:
        """When :meth:`poll` next has something to do (node clock, s), if ever."""
        times = [self._consumer_deadline_s]
        if self._hb_period_s:
            times.append(self._next_hb_s)
        if self._emcy_queue:
            times.append(self._emcy_next_s)
        if self.sdo.busy:
            times.append(self._sdo_last_s + self.sdo.timeout_s + 1e-3)
        if self.nmt_state == NmtState.OPERATIONAL:
            times += [tp.deadline_s() for tp in self._event_tpdos]
            times += [rp.last_rx_s + rp.deadline_s for rp in self._monitored_rpdos
                      if not rp.timed_out]
        best = min(times)
        return None if math.isinf(best) else best

    def raise_fault(self, error_code: int) -> list[Frame]:
        """An internal fault: EMCY, then the CiA 402 fault reaction."""
        self._fault(error_code)
        return self._drain()

    def _drain(self) -> list[Frame]:
        out = self._out
        self._out = []
        return out

    def _tick(self, now_s: float | None) -> None:
        self._wall_given = now_s is not None
        if self._realtime and now_s is not None:
            self._wall_s = now_s

    def _wall_substeps(self) -> int:
        """Sub-steps of the plant from the previous SYNC to this one (realtime)."""
        config = self.axis.config
        per_cycle = config.substeps
        dt = config.ts_s / per_cycle
        now, anchor = self._wall_s, self._plant_anchor_s
        if not self._wall_given or anchor is None:
            # No previous SYNC on the wall clock: one nominal cycle, ending now.
            self._plant_anchor_s = now - dt * per_cycle if self._wall_given else None
            self._plant_substeps = per_cycle
            return per_cycle
        steps = max(0, round((now - anchor) / dt) - self._plant_substeps)
        cap = math.ceil(MAX_SYNC_GAP_S / dt)
        if steps > cap:
            self.stats["sync_gap_capped"] += 1
            self._plant_anchor_s = anchor + (steps - cap) * dt
            steps = cap
        self._plant_substeps += steps
        return steps

    # -- NMT ---------------------------------------------------------------

    def _on_nmt(self, data: bytes) -> None:
        try:
            command, target = nmt.decode_command(data)
        except FrameDecodeError as err:
            self.stats["malformed_nmt"] += 1
            log.warning("ignored NMT frame %s: %s", data.hex(), err)
            return
        if target not in (0, self.node_id):
            return
        if command == NmtCommand.RESET_NODE:
            self._reset_node()
        elif command == NmtCommand.RESET_COMMUNICATION:
            self._reset_communication()
        else:
            self._set_nmt(nmt.NMT_TARGET[command])

    def _set_nmt(self, state: NmtState) -> None:
        if state == self.nmt_state:
            return
        if self.nmt_state == NmtState.OPERATIONAL:
            self._leave_operational()
        self.nmt_state = state
        if state == NmtState.OPERATIONAL:
            self.stats["nmt_operational"] += 1  # how often a master started the node
            now = self.now_s
            for tp in self._tpdos.values():
                tp.restart(now)
            for rp in self._rpdos.values():
                rp.last_rx_s, rp.timed_out = math.inf, False

    def _leave_operational(self) -> None:
        for rp in self._rpdos.values():
            rp.pending = None
        self._rpdo_seen = False
        self._missed_streak = 0
        if self.drive.state == State.OPERATION_ENABLED:
            log.info("left OPERATIONAL while OPERATION ENABLED: quick stop")
            self.drive.quick_stop()
            self.drive.end_reactions(self._standstill())

    def _reset_communication(self) -> None:
        if self.nmt_state == NmtState.OPERATIONAL:
            self._leave_operational()
        self.od.reset(0x1000, _COMM_END)
        self.sdo.reset()
        self._load_communication()
        self.nmt_state = NmtState.PRE_OPERATIONAL
        self._next_hb_s = self.now_s
        self._out.append((self._hb_id, nmt.encode_heartbeat(NmtState.BOOT_UP)))

    def _reset_node(self) -> None:
        self.nmt_state = NmtState.BOOT_UP
        self.od.reset()
        self.error_register = 0
        self.error_code = 0
        self._sync_targets()
        self.drive = self._new_drive()
        self.drive.boot()
        axis = self.axis
        if axis.params != self._power_on_params or axis.config != self._power_on_config:
            axis.reconfigure(self._power_on_params, self._power_on_config)
        axis.max_torque_nm = self._power_on_max_torque_nm
        self._tau_cmd_nm = 0.0
        self._resample()
        self._reset_communication()

    # -- SYNC: the cycle ---------------------------------------------------

    def _on_sync(self, data: bytes) -> None:
        axis = self.axis
        if self._wall_plant:
            self._advance_wall()
        else:
            axis.cycle(self._tau_cmd_nm)
        out = self._out
        operational = self.nmt_state == _OPERATIONAL
        if operational:
            latched = False
            for rp in self._sync_rpdos:
                values = rp.pending
                if values is not None:
                    rp.pending = None
                    latched = True
                    rp.apply(values)
            if latched:
                self._missed_streak = 0
                self._take_commands()
            elif self._rpdo_seen and self.drive.state == _ENABLED:
                # The old value stays in force (DESIGN "Time", real time).
                self.stats["rpdo_missed"] += 1
                self._missed_streak += 1
                if self._missed_streak == self.rpdo_miss_limit:
                    self._emergency(emcy.RPDO_TIMEOUT)
        self._drive_cycle(self._since_sample if self._wall_plant else None)
        # TPDOs and the record carry the statusword sampled at this SYNC.
        self._sampled_status = None
        self._sampled_status = self.statusword
        if operational:
            for tp in self._sync_tpdos:
                if tp.transmission_type == 1:
                    out.append((tp.cob_id, tp.sample()))
                else:
                    payload = tp.on_sync()
                    if payload is not None:
                        out.append((tp.cob_id, payload))
        if self.record is not None:
            self._record()
        self._sampled_status = None
        if not self._realtime:
            self._timers(axis.time_s)

    def _drive_cycle(self, substeps: int | None = None) -> None:
        """The drive function's cycle: reactions, encoders, the torque for the next
        cycle; ``substeps`` since the last one (None: one whole cycle)."""
        axis, drive = self.axis, self.drive
        drive.end_reactions(abs(axis.motor_velocity_rad_s) < _STANDSTILL)
        self._sample(substeps)
        self._tau_cmd_nm = drive.torque(
            self._target_torque, self._target_position, self._target_velocity,
            self._motor_counts, self._w_meas, axis.max_torque_nm,
        )

    def _advance_wall(self) -> None:
        """Realtime: the plant from the previous SYNC to this one, on the wall clock.

        The drive function keeps its own cycle of ``ts_s``, locked to SYNC (as a
        CiA 402 drive locks its loops to SYNC): a SYNC that comes late finds
        the drive having run its own cycles in between (sampling, CSP / CSV
        loops, reactions) with the targets of the last SYNC; an early one
        shortens the cycle it ends. While the torque is constant (power stage
        off, or CST) those cycles change nothing but the encoder sampling, and
        the plant goes over the whole gap in one step.
        """
        axis = self.axis
        per_cycle = axis.config.substeps
        steps = self._wall_substeps()
        # Nothing to run in between (no torque, or CST's target torque held):
        # one step over the whole gap, however long, is the same motion.
        while steps > per_cycle and not self.drive.torque_is_constant:
            axis.advance(self._tau_cmd_nm, per_cycle)
            steps -= per_cycle
            self._drive_cycle()
        axis.advance(self._tau_cmd_nm, steps)
        self._since_sample = steps

    def _sample(self, substeps: int | None = None) -> None:
        axis = self.axis
        motor, self._arm_counts = axis.counts()
        delta = motor - self._motor_counts
        if not -(2**31) <= delta < 2**31:
            delta = wrap_int32(delta)
        self._motor_counts = motor
        per_cycle = axis.config.substeps
        if substeps is None or substeps == per_cycle:
            per_ts, rad_per_count_ts = self._per_ts, self._rad_per_count_ts
        elif substeps:
            # A cycle of another length (realtime): differentiate over it.
            per_ts = self._per_ts * per_cycle / substeps
            rad_per_count_ts = self._rad_per_count_ts * per_cycle / substeps
        else:
            return  # no time passed: the last estimate stands
        # Saturate counts/s to INTEGER32 (0x606C) as a 32-bit register would.
        velocity = round(delta * per_ts)
        self._velocity_counts_s = max(-(2**31), min(2**31 - 1, velocity))
        self._w_meas = delta * rad_per_count_ts

    def _resample(self) -> None:
        # After a change of the encoders: no velocity spike from the new scale.
        axis = self.axis
        self._per_ts = 1.0 / axis.config.ts_s
        self._rad_per_count_ts = 2.0 * math.pi / axis.config.motor_counts_per_rev / axis.config.ts_s
        self._motor_counts = axis.motor_counts
        self._arm_counts = axis.arm_counts
        self._velocity_counts_s = 0
        self._w_meas = 0.0
        # The sub-step may have changed: the wall-clock plant starts afresh.
        self._plant_anchor_s = None

    def _record(self) -> None:
        r, axis = self.record, self.axis
        assert r is not None
        if self._appends_of is not r:
            # The columns' append methods, once per record (its lists are emptied in
            # place as they go to disk, never replaced).
            self._appends = tuple(getattr(r, f.name).append for f in fields(r))
            self._appends_of = r
        (time_s, theta_m, w_m, theta_a, w_a, theta_l, w_l, tau_cmd, tau_applied, motor,
         arm, status, state) = self._appends
        x0, x1, x2, x3, x4, x5 = axis.arm.x.tolist()
        time_s(axis.time_s)
        theta_m(x0)
        w_m(x1)
        theta_a(x2)
        w_a(x3)
        theta_l(x4)
        w_l(x5)
        tau_cmd(self._tau_cmd_nm)
        tau_applied(axis.tau_applied_nm)
        motor(self._motor_counts)
        arm(self._arm_counts)
        status(self.statusword)  # the one sampled at this SYNC
        state(int(self.drive.sm.state))

    # -- timers --------------------------------------------------------------

    def _timers(self, now: float) -> None:
        out = self._out
        if self._hb_period_s and now + 1e-12 >= self._next_hb_s:
            # Anchored to the beat sent: in lockstep every beat falls on a SYNC.
            self._next_hb_s = now + self._hb_period_s
            out.append((self._hb_id, nmt.encode_heartbeat(self.nmt_state)))
        if self._emcy_queue and now + 1e-12 >= self._emcy_next_s:
            self._release_emcy(now)
        if not (self._timed_services or self.sdo.busy):
            return  # the usual SYNC of a run: nothing else is timed
        if now > self._consumer_deadline_s:
            self._consumer_deadline_s = math.inf  # re-armed by the next heartbeat
            assert self._consumer is not None
            log.warning("heartbeat of node %d lost", self._consumer[0])
            self._heartbeat_lost()
        if self.sdo.busy:
            frame = self.sdo.poll(now)
            if frame is not None:
                out.append((self._sdo_tx, frame))
        if self.nmt_state == NmtState.OPERATIONAL:
            for rp in self._monitored_rpdos:
                if not rp.timed_out and now > rp.last_rx_s + rp.deadline_s:
                    rp.timed_out = True
                    self._emergency(emcy.RPDO_TIMEOUT)
            if self._event_tpdos:
                self._events(now)

    def _events(self, now: float) -> None:
        out = self._out
        for tp in self._event_tpdos:
            payload = tp.on_event(now)
            if payload is not None:
                out.append((tp.cob_id, payload))

    # -- SDO -----------------------------------------------------------------

    def _on_sdo(self, data: bytes) -> None:
        if self.nmt_state == NmtState.STOPPED:
            self.stats["sdo_stopped"] += 1
            return
        if len(data) != 8:
            # CiA 301 SDO frames have 8 bytes; shorter ones are noise (CANopenNode does the same).
            self.stats["ignored_frames"] += 1
            self.stats["sdo_bad_length"] += 1
            return
        now = self.now_s
        self._sdo_last_s = now
        responses = self.sdo.handle_all(data, now)
        # The response goes first: effects of the request (EMCY) follow it.
        self._out[:0] = [(self._sdo_tx, frame) for frame in responses]

    # -- heartbeat consumer --------------------------------------------------

    def _on_consumed_heartbeat(self, data: bytes) -> None:
        if len(data) != 1 or self._consumer is None:
            self.stats["malformed_heartbeat"] += 1
            return
        self._consumer_deadline_s = self.now_s + self._consumer[1]

    # -- RPDO / TPDO -------------------------------------------------------

    def _rpdo_handler(self, rp: Rpdo) -> Callable[[bytes], None]:
        def handle(data: bytes) -> None:
            if self.nmt_state != _OPERATIONAL:
                self.stats["rpdo_not_operational"] += 1
                return
            try:
                values = rp.layout.unpack(data)
            except FrameDecodeError as err:
                self.stats["malformed_rpdo"] += 1
                log.warning("RPDO%d dropped: %s", rp.number, err)
                self._emergency(emcy.PDO_LENGTH)
                return
            self._rpdo_seen = True
            if rp.deadline_s:
                rp.last_rx_s, rp.timed_out = self.now_s, False
            if rp.synchronous:
                rp.pending = values
            else:
                rp.apply(values)
                self._take_commands()

        return handle

    def _take_commands(self) -> None:
        # After RPDO data was stored: the mode first, so that a controlword
        # that enables in the same PDO enables the new mode.
        mode, self._mode_in = self._mode_in, None
        if mode is not None and not self.drive.request_mode(mode):
            self.stats["mode_refused"] += 1
        cw, self._cw_in = self._cw_in, None
        if cw is not None:
            self._command(cw)

    def _setter(self, index: int, sub: int) -> Setter:
        entry = self.od.entry(index, sub)
        if (index, sub) == (0x6040, 0):
            def store_controlword(value: int) -> None:
                entry.value = value
                self._cw_in = value
            return store_controlword
        if (index, sub) == (0x6060, 0):
            def store_mode(value: int) -> None:
                if value in SUPPORTED_MODES:
                    entry.value = value
                self._mode_in = value
            return store_mode
        if (index, sub) == (0x6071, 0):
            def store_target_torque(value: int) -> None:
                entry.value = value
                self._target_torque = value
            return store_target_torque
        target = _TARGETS.get(index) if sub == 0 else None
        if target is not None:
            def store_target(value: int) -> None:
                entry.value = value
                setattr(self, target, value)
            return store_target
        hook = self._write_hooks.get(index)
        low, high = entry.low, entry.high
        if hook is None and low is None and high is None:
            def store(value: int) -> None:
                entry.value = value
            return store

        def store_checked(value: int) -> None:
            # PDOs cannot answer with an abort: an invalid value is dropped.
            if (low is not None and value < low) or (high is not None and value > high):
                self.stats["rpdo_value_refused"] += 1
                return
            old = entry.value
            entry.value = value
            if hook is not None:
                try:
                    hook(entry, old)
                except SdoAbortedError:
                    entry.value = old
                    self.stats["rpdo_value_refused"] += 1
        return store_checked

    def _field(self, index: int, sub: int) -> str | None:
        return self._live_fields.get((index, sub))

    @property
    def _mode_code(self) -> int:
        """0x6061 as read."""
        return int(self.drive.mode)

    @property
    def _torque_actual(self) -> int:
        """0x6077 as read (per mille of rated torque)."""
        return nm_to_per_mille(self.axis.tau_applied_nm)

    def _getter(self, index: int, sub: int) -> Getter:
        live = self._live.get((index, sub))
        if live is not None:
            return live
        entry = self.od.entry(index, sub)
        return lambda: _int(entry.value)

    def _load_communication(self) -> None:
        """(Re)build everything the communication objects configure."""
        od = self.od
        sync = _int(od.get(0x1005)) if 0x1005 in od else cob.SYNC_ID
        self._sync_id = sync & 0x7FF
        emcy_cob = _int(od.get(0x1014)) if 0x1014 in od else cob.emcy_id(self.node_id)
        self._emcy_valid = not emcy_cob & pdo_engine.COB_INVALID
        self._emcy_id = emcy_cob & 0x7FF
        self._emcy_inhibit_s = _int(od.get(0x1015)) * 1e-4 if 0x1015 in od else 0.0
        self._emcy_queue.clear()
        self._emcy_next_s = -math.inf
        self._hb_period_s = self.heartbeat_ms / 1000.0
        self._load_consumer()
        self._tpdos = {n: pdo_engine.compile_tpdo(od, n, self._getter, self._field, self)
                       for n in pdo_engine.pdo_numbers(od, pdo_engine.TPDO_COMM)}
        self._rpdos = {n: pdo_engine.compile_rpdo(od, n, self._setter)
                       for n in pdo_engine.pdo_numbers(od, pdo_engine.RPDO_COMM)}
        self._channels_changed()

    def _channels_changed(self) -> None:
        valid_t = [tp for tp in self._tpdos.values() if tp.valid]
        self._sync_tpdos = [tp for tp in valid_t if pdo_engine.synchronous(tp.transmission_type)]
        self._event_tpdos = [tp for tp in valid_t if pdo_engine.event_driven(tp.transmission_type)]
        self._sync_rpdos = [rp for rp in self._rpdos.values() if rp.valid and rp.synchronous]
        self._monitored_rpdos = [rp for rp in self._rpdos.values()
                                 if rp.valid and rp.deadline_s > 0]
        self._timed_services = bool(self._consumer or self._monitored_rpdos or self._event_tpdos)
        handlers: dict[int, Callable[[bytes], None]] = {}
        if self._consumer is not None:
            handlers[cob.heartbeat_id(self._consumer[0])] = self._on_consumed_heartbeat
        for rp in self._rpdos.values():
            if rp.valid:
                handlers[rp.cob_id] = self._rpdo_handler(rp)
        handlers[self._sdo_rx] = self._on_sdo
        handlers[self._sync_id] = self._on_sync
        handlers[cob.NMT_ID] = self._on_nmt
        self._handlers = handlers

    def _load_consumer(self) -> None:
        self._consumer = None
        self._consumer_deadline_s = math.inf
        if 0x1016 not in self.od or 1 not in self.od[0x1016]:
            return
        value = _int(self.od.get(0x1016, 1))
        producer, time_ms = (value >> 16) & 0xFF, value & 0xFFFF
        if time_ms and 1 <= producer <= 127:
            self._consumer = (producer, time_ms / 1000.0)

    def _own_cob_ids(self, skip: tuple[bool, int] | None) -> set[int]:
        ids = {self._emcy_id, self._sync_id}
        for tp in self._tpdos.values():
            if tp.valid and skip != (True, tp.number):
                ids.add(tp.cob_id)
        for rp in self._rpdos.values():
            if rp.valid and skip != (False, rp.number):
                ids.add(rp.cob_id)
        return ids

    # -- CiA 402 -------------------------------------------------------------

    def _standstill(self) -> bool:
        return abs(self.axis.motor_velocity_rad_s) < _STANDSTILL

    def _command(self, controlword: int) -> None:
        drive = self.drive
        if drive.repeats(controlword):
            # Cyclic traffic (every SYNC of a run): what the general path below does
            # for a repetition, without the standstill it does not need.
            if drive.held is None and self._is_command_change(controlword):
                self.stats["controlword_ignored"] += 1
            if drive.braking:
                drive.end_reactions(self._standstill())
            return
        standstill = self._standstill()
        row, reset_edge = drive.controlword(controlword, standstill)
        if row is None and drive.held is None and self._is_command_change(controlword):
            self.stats["controlword_ignored"] += 1
        if reset_edge:
            self._clear_errors()
        if drive.braking:
            drive.end_reactions(standstill)

    def _is_command_change(self, controlword: int) -> bool:
        # Repeating the controlword of the current state is normal cyclic
        # traffic, not an ignored command.
        return (controlword & 0x008F) not in _HOLD_COMMANDS.get(self.drive.state, ())

    def _new_drive(self) -> Cia402Drive:
        od = self.od

        def option(index: int, default: int) -> int:
            return _int(od.get(index)) if index in od else default

        options = Options(
            quick_stop=option(0x605A, 2), shutdown=option(0x605B, 0),
            disable_operation=option(0x605C, 1), halt=option(0x605D, 1),
            fault_reaction=option(0x605E, 2),
        )
        mode = _int(od.get(0x6060))
        return Cia402Drive(
            ts_s=self.axis.config.ts_s,
            motor_counts_per_rev=self.axis.config.motor_counts_per_rev,
            gains=self._gains(), motor=self._motor(), options=options,
            mode=Mode(mode) if mode in SUPPORTED_MODES else Mode.CYCLIC_SYNC_TORQUE,
        )

    def _gains(self) -> LoopGains:
        if 0x2010 not in self.od:
            return LoopGains()
        get = self.od.get
        return LoopGains(_float(get(0x2010, 1)), _float(get(0x2010, 2)), _float(get(0x2010, 3)))

    def _motor(self) -> DcMotor:
        if 0x2030 not in self.od:
            return DcMotor()
        get = self.od.get
        return DcMotor(*(_float(get(0x2030, sub)) for sub in (1, 2, 3, 4)))

    # -- errors ------------------------------------------------------------

    def _emergency(self, error_code: int) -> None:
        self.error_register |= emcy.ER_GENERIC | emcy.register_bits(error_code)
        self.stats[f"emcy_{error_code:04X}"] += 1
        if any(code == error_code for code, _ in self._emcy_queue):
            # The same error is waiting for the inhibit time: one EMCY, one record.
            self.stats["emcy_coalesced"] += 1
            return
        if 0x1003 in self.od:
            push_error_history(self.od, error_code)
        self._send_emcy(error_code)

    def _send_emcy(self, error_code: int) -> None:
        if self.nmt_state == NmtState.STOPPED or not self._emcy_valid:
            return  # CiA 301: no EMCY in STOPPED (nor with 0x1014 invalid)
        queue = self._emcy_queue
        if len(queue) >= _EMCY_QUEUE:
            self.stats["emcy_dropped"] += 1
            return
        queue.append((error_code, self.error_register))
        self._release_emcy(self.now_s)

    def _release_emcy(self, now: float) -> None:
        """Send the oldest waiting EMCY if the inhibit time since the last one is over."""
        if not self._emcy_queue or now + 1e-12 < self._emcy_next_s:
            return
        code, register = self._emcy_queue.pop(0)
        self._out.append((self._emcy_id, emcy.Emergency(code, register).encode()))
        self._emcy_next_s = now + self._emcy_inhibit_s

    def _fault(self, error_code: int) -> None:
        self.error_code = error_code
        self._emergency(error_code)
        self.drive.fault()
        self.drive.end_reactions(self._standstill())

    def _heartbeat_lost(self) -> None:
        """The consumed heartbeat stopped: EMCY 0x8130, then what the abort connection
        option code 0x6007 says (CiA 402): 0 nothing more, 1 the fault reaction
        (FAULT), 2 disable voltage, 3 quick stop."""
        option = _int(self.od.get(0x6007)) if 0x6007 in self.od else 1
        if option == 1:
            self._fault(emcy.HEARTBEAT_ERROR)
            return
        self._emergency(emcy.HEARTBEAT_ERROR)
        if option == 2:
            self._command(cia402.CONTROLWORD_DISABLE_VOLTAGE)
        elif option == 3 and self.drive.state == State.OPERATION_ENABLED:
            self.drive.quick_stop()
            self.drive.end_reactions(self._standstill())

    def _clear_errors(self) -> None:
        if not self.error_register and not self.error_code:
            return
        self.error_register = 0
        self.error_code = 0
        self._send_emcy(emcy.ERROR_RESET)

    # -- object dictionary ---------------------------------------------------

    def _set_power_on_values(self, heartbeat_ms: int) -> None:
        axis, params, config = self.axis, self.axis.params, self.axis.config
        values: dict[tuple[int, int], Value] = {
            (0x1017, 0): heartbeat_ms,
            (0x2001, 0): round(config.dead_time_s * 1e6),
            (0x2002, 1): config.motor_counts_per_rev,
            (0x2002, 2): config.arm_counts_per_rev,
            (0x2003, 0): params.coulomb_nm,
            (0x6072, 0): max(0, nm_to_per_mille(axis.max_torque_nm)),
        }
        for case, load in enumerate(LOAD_CASES):
            if _same_load(params, load):
                values[(0x2000, 0)] = case
        for (index, sub), value in values.items():
            if index not in self.od or sub not in self.od[index]:
                continue
            entry = self.od.entry(index, sub)
            try:
                self.od.set(index, sub, value)
            except ValueError as err:
                raise ConfigError(f"power-on value {value!r} does not fit 0x{index:04X}: "
                                  f"{err}") from err
            entry.default = entry.value

    def _install_hooks(self) -> None:
        od = self.od
        live: dict[tuple[int, int], Getter] = {
            (0x1001, 0): lambda: self.error_register,
            (0x603F, 0): lambda: self.error_code,
            (0x6041, 0): lambda: self.statusword,
            (0x6061, 0): lambda: int(self.drive.mode),
            (0x6064, 0): lambda: self._motor_counts,
            (0x606C, 0): lambda: self._velocity_counts_s,
            (0x6077, 0): lambda: nm_to_per_mille(self.axis.tau_applied_nm),
            (0x60E4, 1): lambda: self._arm_counts,
        }
        self._live = {k: fn for k, fn in live.items() if k[0] in od and k[1] in od[k[0]]}
        for (index, sub), fn in self._live.items():
            od.on_read(index, sub, _read_hook(fn))
        # The same values as attributes, for the TPDOs' plans (pdo_engine.compile_tpdo).
        self._live_fields = {k: name for k, name in _LIVE_FIELDS.items() if k in self._live}
        hooks: dict[int, Callable[[Entry, Value], None]] = {
            0x1005: self._w_sync_cob_id,
            0x1014: self._w_emcy_cob_id,
            0x1015: self._w_emcy_inhibit,
            0x1016: self._w_consumer,
            0x1017: self._w_heartbeat,
            0x6040: self._w_controlword,
            0x6060: self._w_mode,
            0x605A: self._w_option,
            0x605B: self._w_option,
            0x605C: self._w_option,
            0x605D: self._w_option,
            0x605E: self._w_option,
            0x6071: self._w_target,
            0x607A: self._w_target,
            0x60FF: self._w_target,
            0x6072: self._w_max_torque,
            0x2000: self._w_plant,
            0x2001: self._w_plant,
            0x2002: self._w_plant,
            0x2003: self._w_plant,
            0x2010: self._w_gains,
            0x2030: self._w_motor,
        }
        self._write_hooks = {i: hook for i, hook in hooks.items() if i in od}
        for index, hook in self._write_hooks.items():
            od.on_write(index, None, hook)
        for base in (pdo_engine.RPDO_COMM, pdo_engine.TPDO_COMM):
            if any(i in od for i in range(base, base + 0x200)):
                od.on_write(range(base, base + 0x200), None, self._w_pdo_comm)
        for base in (pdo_engine.RPDO_MAP, pdo_engine.TPDO_MAP):
            if any(i in od for i in range(base, base + 0x200)):
                od.on_write(range(base, base + 0x200), None, self._w_pdo_map)

    def _w_pdo_comm(self, entry: Entry, old: Value) -> None:
        tpdo = entry.index >= pdo_engine.TPDO_COMM
        base = pdo_engine.TPDO_COMM if tpdo else pdo_engine.RPDO_COMM
        number = entry.index - base + 1
        value = _int(entry.value)
        comm = self.od[entry.index]
        if entry.sub == 1:
            pdo_engine.check_cob_id(value, self._own_cob_ids((tpdo, number)))
        elif entry.sub == 2 and tpdo and value in (252, 253):
            raise sdo_abort(AbortCode.INVALID_VALUE)  # RTR-only: not supported
        elif entry.sub == 3 and 1 in comm and not _int(comm[1].value) & pdo_engine.COB_INVALID:
            raise sdo_abort(AbortCode.INVALID_VALUE)  # CiA 301: only while the PDO is invalid
        self._recompile(tpdo, number)

    def _w_pdo_map(self, entry: Entry, old: Value) -> None:
        if self.nmt_state != NmtState.PRE_OPERATIONAL:
            raise sdo_abort(AbortCode.CANNOT_STORE_DEVICE_STATE)
        if entry.sub == 0:
            tpdo = entry.index >= pdo_engine.TPDO_MAP
            base = pdo_engine.TPDO_MAP if tpdo else pdo_engine.RPDO_MAP
            self._recompile(tpdo, entry.index - base + 1)

    def _recompile(self, tpdo: bool, number: int) -> None:
        if tpdo:
            if pdo_engine.TPDO_COMM + number - 1 not in self.od:
                return
            channel = pdo_engine.compile_tpdo(self.od, number, self._getter, self._field,
                                              self)
            if self.nmt_state == NmtState.OPERATIONAL:
                channel.restart(self.now_s)
            self._tpdos[number] = channel
        else:
            if pdo_engine.RPDO_COMM + number - 1 not in self.od:
                return
            self._rpdos[number] = pdo_engine.compile_rpdo(self.od, number, self._setter)
        self._channels_changed()

    def _w_sync_cob_id(self, entry: Entry, old: Value) -> None:
        value = _int(entry.value)
        if value & (pdo_engine.COB_NO_RTR | (1 << 29)):
            # Bit 30: this node would produce SYNC; bit 29: 29-bit identifier.
            raise sdo_abort(AbortCode.INVALID_VALUE)
        cid = value & 0x7FF
        pdo_ids = {tp.cob_id for tp in self._tpdos.values() if tp.valid}
        pdo_ids |= {rp.cob_id for rp in self._rpdos.values() if rp.valid}
        if (cid in pdo_engine.RESTRICTED_IDS or cid in pdo_ids
                or cid in (self._sdo_rx, self._sdo_tx, self._hb_id, self._emcy_id)):
            raise sdo_abort(AbortCode.INVALID_VALUE)
        self._sync_id = cid
        self._channels_changed()

    def _w_emcy_cob_id(self, entry: Entry, old: Value) -> None:
        value, before = _int(entry.value), _int(old)
        valid = not value & pdo_engine.COB_INVALID
        if value & (pdo_engine.COB_NO_RTR | (1 << 29)):
            raise sdo_abort(AbortCode.INVALID_VALUE)  # bit 30 reserved; no 29-bit identifier
        cid = value & 0x7FF
        if valid and not before & pdo_engine.COB_INVALID and cid != before & 0x7FF:
            raise sdo_abort(AbortCode.INVALID_VALUE)  # CiA 301: only while invalid
        if valid and (cid in pdo_engine.RESTRICTED_IDS
                      or cid in self._own_cob_ids(None) - {self._emcy_id}):
            raise sdo_abort(AbortCode.INVALID_VALUE)
        self._emcy_valid = valid
        self._emcy_id = cid

    def _w_emcy_inhibit(self, entry: Entry, old: Value) -> None:
        self._emcy_inhibit_s = _int(entry.value) * 1e-4

    def _w_consumer(self, entry: Entry, old: Value) -> None:
        if entry.sub == 0:
            return
        value = _int(entry.value)
        if value >> 24:
            raise sdo_abort(AbortCode.INVALID_VALUE)  # bits 24-31 are reserved
        producer, time_ms = (value >> 16) & 0xFF, value & 0xFFFF
        if time_ms and producer == self.node_id:
            raise sdo_abort(AbortCode.PARAMETER_INCOMPATIBILITY)
        self._load_consumer()
        self._channels_changed()

    def _w_heartbeat(self, entry: Entry, old: Value) -> None:
        self._hb_period_s = _int(entry.value) / 1000.0
        self._next_hb_s = self.now_s + self._hb_period_s

    def _w_controlword(self, entry: Entry, old: Value) -> None:
        self._command(_int(entry.value))

    def _w_mode(self, entry: Entry, old: Value) -> None:
        if not self.drive.request_mode(_int(entry.value)):
            raise sdo_abort(AbortCode.INVALID_VALUE)

    def _w_option(self, entry: Entry, old: Value) -> None:
        value = _int(entry.value)
        drive = self.drive
        try:
            if entry.index == 0x605A:
                drive.set_quick_stop_option(value)
            elif entry.index == 0x605B:
                cia402.stop_ramp(value)
                drive.options.shutdown = value
            elif entry.index == 0x605C:
                cia402.stop_ramp(value)
                drive.options.disable_operation = value
            elif entry.index == 0x605D:
                cia402.halt_ramp(value)
                drive.options.halt = value
            else:
                cia402.fault_reaction_ramp(value)
                drive.options.fault_reaction = value
        except ValueError as err:
            raise sdo_abort(AbortCode.INVALID_VALUE) from err

    def _w_target(self, entry: Entry, old: Value) -> None:
        setattr(self, _TARGETS[entry.index], _int(entry.value))

    def _sync_targets(self) -> None:
        for index, name in _TARGETS.items():
            setattr(self, name, _int(self.od.get(index)) if index in self.od else 0)

    def _w_max_torque(self, entry: Entry, old: Value) -> None:
        self.axis.max_torque_nm = _int(entry.value) * RATED_TORQUE_NM / 1000.0

    def _w_plant(self, entry: Entry, old: Value) -> None:
        if self.drive.power_stage_on:
            raise sdo_abort(AbortCode.CANNOT_STORE_DEVICE_STATE)
        axis = self.axis
        params: ArmParams = axis.params
        config: AxisConfig = axis.config
        value = entry.value
        if entry.index == 0x2000:
            load = LOAD_CASES[_int(value)]
            _, jl, k2 = load.value
            params = replace(params, jl_kgm2=jl, k2_nm_per_rad=k2)
        elif entry.index == 0x2001:
            config = replace(config, dead_time_s=_int(value) * 1e-6)
        elif entry.index == 0x2002 and entry.sub == 1:
            config = replace(config, motor_counts_per_rev=_int(value))
        elif entry.index == 0x2002 and entry.sub == 2:
            config = replace(config, arm_counts_per_rev=_int(value))
        elif entry.index == 0x2003:
            params = replace(params, coulomb_nm=_float(value))
        else:
            return
        try:
            axis.reconfigure(params, config)
        except ValueError as err:
            raise sdo_abort(AbortCode.INVALID_VALUE) from err
        self.drive.motor_counts_per_rev = config.motor_counts_per_rev
        self._resample()
        self._tau_cmd_nm = 0.0

    def _w_gains(self, entry: Entry, old: Value) -> None:
        self.drive.gains = self._gains()

    def _w_motor(self, entry: Entry, old: Value) -> None:
        try:
            self.drive.motor = self._motor()
        except ValueError as err:
            raise sdo_abort(AbortCode.INVALID_VALUE) from err


def _read_hook(fn: Getter) -> Callable[[Entry], Value]:
    return lambda entry: fn()


def _same_load(params: ArmParams, load: Load) -> bool:
    reference = arm_params(load)
    return (math.isclose(params.jl_kgm2, reference.jl_kgm2)
            and math.isclose(params.k2_nm_per_rad, reference.k2_nm_per_rad))


def _int(value: object) -> int:
    if isinstance(value, bool):
        return int(value)
    if not isinstance(value, int):
        raise TypeError(f"expected an integer object value, got {value!r}")
    return value


def _float(value: object) -> float:
    if not isinstance(value, int | float):
        raise TypeError(f"expected a numeric object value, got {value!r}")
    return float(value)
