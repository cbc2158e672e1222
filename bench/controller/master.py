"""The CANopen master of the bench: NMT, CiA 402 enable, SYNC, PDO exchange, control law.

One cycle in lockstep (DESIGN "Time")::

    send RPDO1 (controlword, torque computed in the previous cycle)
    send SYNC k
    wait for the TPDOs due at SYNC k: TPDO1 (encoder counts) at every SYNC,
        TPDO2 (statusword, torque actual) at every n-th (its transmission type)
    compute the torque for the next cycle

so the torque computed from the samples of SYNC k acts over [k+1, k+2]: one
cycle of compute delay, as on a real SYNC-driven drive.

In real time, SYNC k is sent at ``t0 + k Ts`` on the wall clock, and cycle k
ends at the instant of SYNC k+1. A TPDO belongs to SYNC k when it arrives
after SYNC k was sent and before that instant (matched by arrival: the drive
answers each SYNC at once, and a frame of an earlier SYNC that is still on its
way when SYNC k leaves is taken for SYNC k's, which costs at most that one
sample's age). The newest of each wins. What arrives after its cycle is never
used: TPDOs still queued when the next SYNC is due are dropped and counted
(``stale_frames``). A cycle whose TPDOs did not all arrive in time is late
(``late_cycles``). When it brought no encoder counts (TPDO1), the master holds
its last command: the law is not stepped on an old sample and no RPDO is
sent, so the drive keeps the torque it latched last and counts the cycle as a
missing RPDO (CiA 301: synchronous RPDO data stays in force until new data
comes). The RPDO leaves as soon as the law
has computed it, the SYNC at its instant: an RPDO that misses the SYNC is the
drive's to count.

Which TPDOs a SYNC brings follows from their transmission types (CiA 301:
type n = at every n-th SYNC), which the master reads from the EDS with the
mappings, counting SYNCs from its NMT start as the drive does. Waiting for
exactly those keeps a lockstep run deterministic: a cycle never depends on
whether a frame happened to be read yet. The statusword is then at most
n - 1 cycles older than the encoder counts; a fault reaches the master that
much later than the SYNC at which the drive sampled it (EMCY comes at once).
"""

from __future__ import annotations

import logging
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from enum import Enum

import can
import numpy as np

from bench import rtsched
from bench.config import timing_slack
from bench.controller.laws import Law
from bench.rtsched import DEFAULT_SPIN_S, Scheduling
from protocols import cia402, cob, emcy, nmt, od, pdo, sdo
from protocols.cia402 import State
from protocols.errors import (
    ConfigError,
    DriveError,
    DriveTimeoutError,
    FrameDecodeError,
    SdoAbortedError,
)
from protocols.nmt import NmtCommand, NmtState

log = logging.getLogger(__name__)


class Clock(Enum):
    """How SYNC is paced."""

    LOCKSTEP = "lockstep"
    REALTIME = "realtime"


@dataclass(frozen=True)
class MasterConfig:
    """Cycle and drive constants of the master.

    Attributes
    ----------
    node_id : drive node id
    ts_s : cycle time (s)
    gear_ratio : N (the arm's mechanics: no object of the drive carries it)
    motor_counts_per_rev, arm_counts_per_rev : encoder resolutions (default: the
        EDS's 0x2002:01 / 0x2002:02, :class:`DriveUnits`)
    max_torque_nm : command limit (Nm; default: the EDS's 0x6072)
    clock : lockstep or real time
    boot_timeout_s : wall time to wait for the drive's boot-up
    frame_timeout_s : longest wall time to wait for a cycle's TPDOs in lockstep
    loss_timeout_s : lockstep: wall time after which a cycle's missing TPDOs are
        lost (counted, command held, next SYNC) when the drive does not answer
        at all; see :func:`lost_cycle`
    probe_after_s : lockstep: wall time after which the master asks the drive
        by SDO whether it handled the SYNC (:func:`probe`); None: never (a run
        without faults, whose frames then do not depend on the host's speed)
    max_lost_cycles : consecutive cycles without their TPDOs after which the
        master stops the run safely (:class:`TpdoLossError`)
    enable_timeout_cycles : statusword updates (TPDO2 periods) the CiA 402 enable
        sequence may take
    fd : send CAN FD frames with bit rate switch
    eds_path : the drive's EDS, from which the process data layout is taken
        (default: the emulated drive's, ``protocols/hilbench_drive.eds``)
    spin_s : real time: the master sleeps until this long before a SYNC is due,
        then busy-waits for it (s; 0 = sleep only)
    scheduling : real time: SCHED_FIFO priority and CPU of the loop thread,
        applied as far as permitted when the paced loop starts, and how long a
        wait for the TPDOs polls the bus before it sleeps
        (:func:`bench.rtsched.receive`)
    heartbeat_ms : the master's producer heartbeat period (its own 0x1017, ms; 0:
        none). It beats as node ``master_node_id``, every that many ms of cycles
        (on a SYNC: simulated time in lockstep, the wall clock in real time).
    consumer_ms : with ``heartbeat_ms``: the drive's heartbeat consumer time for
        the master (0x1016:01, ms; 0: three periods), written by SDO before NMT
        START. A master that stops beating for longer makes the drive raise EMCY
        0x8130 and react as its 0x6007 says.
    master_node_id : the node id the master's heartbeat carries (0x700 + id)
    on_reboot : what the master does when the drive boots again during the move
        (its mapping and parameters back to their defaults): ``stop`` the run
        safely (:class:`DriveRebootedError`), or ``reinit``: configure the node
        again as at boot, NMT START, the CiA 402 enable sequence with zero torque,
        then the law goes on (:func:`reinit_node`)
    """

    node_id: int = 1
    ts_s: float = 250e-6
    gear_ratio: float = 50.0
    motor_counts_per_rev: int | None = None
    arm_counts_per_rev: int | None = None
    max_torque_nm: float | None = None
    clock: Clock = Clock.LOCKSTEP
    boot_timeout_s: float = 20.0
    frame_timeout_s: float = 5.0
    enable_timeout_cycles: int = 100
    fd: bool = False
    eds_path: str | None = None
    spin_s: float = DEFAULT_SPIN_S
    scheduling: Scheduling = field(default_factory=Scheduling)
    loss_timeout_s: float = 1.0
    probe_after_s: float | None = 0.1
    max_lost_cycles: int = 20
    heartbeat_ms: int = 0
    consumer_ms: int = 0
    master_node_id: int = 0x7F
    on_reboot: str = "stop"


@dataclass
class ControllerRecord:
    """Per-cycle data of the master, from OPERATION ENABLED on (one list per field)."""

    time_s: list[float] = field(default_factory=list)
    ref_deg: list[float] = field(default_factory=list)
    ref_ff_deg: list[float] = field(default_factory=list)
    motor_counts: list[int] = field(default_factory=list)
    arm_counts: list[int] = field(default_factory=list)
    w_m_rad_s: list[float] = field(default_factory=list)
    tau_cmd_nm: list[float] = field(default_factory=list)
    tau_actual_nm: list[float] = field(default_factory=list)
    statusword: list[int] = field(default_factory=list)
    late: list[int] = field(default_factory=list)
    #: Every frame on the bus as (cycle, direction "rx"/"tx", COB-ID, payload).
    frames: list[tuple[int, str, int, bytes]] = field(default_factory=list)
    emergencies: list[tuple[int, int, int]] = field(default_factory=list)
    enable_cycle: int = -1
    #: Wall time of the control cycles after enable (s), for speed figures.
    loop_wall_s: float = 0.0


Reference = Callable[[float], float]

#: Cut-off (Hz) of the low-pass on the arm-acceleration estimate, see
#: :class:`ArmAccelerationEstimator`.
ACC_FILTER_HZ = 15.0


class ArmAccelerationEstimator:
    """``N`` times the arm acceleration (rad/s^2, motor side) from the arm encoder.

    The second backward difference of the arm counts over one cycle,
    ``(c[k] - 2 c[k-1] + c[k-2]) / Ts^2``, through a second-order Butterworth
    low-pass (bilinear, ``cutoff_hz``).

    Why the low-pass, and why so low: quantization first. One arm count is
    ``2 pi / 2^20`` rad, ``N`` times that at the motor side, so in a raw
    second difference a single count step reads as 4.8e3 rad/s^2, which the
    acceleration feedback gain of Table 7 (5.6e-4 kg m^2) turns into a 2.7 Nm
    torque kick, and the uniform quantization error gives 3.4e3 rad/s^2 rms
    (1.9 Nm rms of torque). A 100 Hz low-pass would cut that to 19 rad/s^2
    (11 mNm), 15 Hz to 0.47 rad/s^2 (0.26 mNm, below one per-mille torque
    step). Then the gear: the arm encoder sits behind the flexspline, so the
    feedback is not collocated with the motor at the gear mode (74 Hz, 86 Hz
    with the feedback), and the bench's P-PI + AFB loop goes unstable there
    for cut-offs of 40 Hz and more; at 15 Hz it keeps more than 10 dB of gain
    margin at the plant input at all three loads. The price is lag at the
    link mode (93 deg at 15.6 Hz), on top of the one cycle by which the second
    difference itself lags: above the cut-off the feedback acts on a smoothed
    acceleration, i.e. more like arm-velocity damping than added inertia.

    Parameters
    ----------
    ts_s : cycle time (s)
    gear_ratio : N
    counts_per_rev : arm encoder resolution
    cutoff_hz : low-pass cut-off (Hz)
    """

    def __init__(self, ts_s: float, gear_ratio: float, counts_per_rev: int,
                 cutoff_hz: float = ACC_FILTER_HZ) -> None:
        self._scale = 2.0 * math.pi * gear_ratio / counts_per_rev / (ts_s * ts_s)
        import scipy.signal  # only the acceleration-feedback laws pay for its import

        b, a = scipy.signal.butter(2, cutoff_hz, fs=1.0 / ts_s)
        self.lowpass = (tuple(float(x) for x in b), tuple(float(x) for x in a))
        self.ts_s = ts_s
        self.reset(0)

    def reset(self, counts: int) -> None:
        """Start from rest at ``counts``."""
        self._last = counts
        self._last_step = 0
        self._z1 = self._z2 = 0.0

    def update(self, counts: int) -> float:
        """The estimate for this cycle's arm counts (rad/s^2, motor side)."""
        step = counts - self._last
        if not -2147483648 <= step <= 2147483647:
            step = wrap_int32(step)
        x = (step - self._last_step) * self._scale
        self._last, self._last_step = counts, step
        # lowpass_step, inline (the same operations in the same order).
        (b0, b1, b2), (_, a1, a2) = self.lowpass
        y = b0 * x + self._z1
        self._z1 = b1 * x - a1 * y + self._z2
        self._z2 = b2 * x - a2 * y
        return y

    def lowpass_step(self, x: float) -> float:
        """One step of the low-pass on a raw second difference ``x`` (rad/s^2)."""
        (b0, b1, b2), (_, a1, a2) = self.lowpass
        y = b0 * x + self._z1  # transposed direct form II
        self._z1 = b1 * x - a1 * y + self._z2
        self._z2 = b2 * x - a2 * y
        return y

    def transfer_function(self) -> tuple[list[float], list[float]]:
        """Numerator and denominator in ``z`` (highest power first) from
        ``N theta_a`` (rad) to the estimate (rad/s^2), quantization aside."""
        b, a = self.lowpass
        num = np.polymul(b, [1.0, -2.0, 1.0]) / (self.ts_s * self.ts_s)
        return num.tolist(), np.polymul(a, [1.0, 0.0, 0.0]).tolist()


class Master:
    """Drives one node through a run.

    Parameters
    ----------
    bus : an open python-can bus
    law : the control law
    reference : function of time since OPERATION ENABLED (s) -> r (rad, motor side)
    config : MasterConfig
    log_frames : keep every frame in the record
    process_data : RPDO1, TPDO1, TPDO2 layouts and periods (default: from the
        EDS of ``config``)
    """

    def __init__(
        self,
        bus: can.BusABC,
        law: Law,
        reference: Reference,
        config: MasterConfig | None = None,
        log_frames: bool = True,
        process_data: ProcessData | None = None,
    ) -> None:
        self.bus = bus
        self.law = law
        self.reference = reference
        self.cfg = config or MasterConfig()
        self.log_frames = log_frames
        self.record = ControllerRecord()
        self._send_batch = getattr(bus, "send_batch", None)
        #: The embedded bus's send of (COB-ID, payload) pairs (no can.Message built).
        self._send_frames = getattr(bus, "send_frames", None)
        self.process_data = process_data or load_process_data(
            self.cfg.node_id, self.cfg.eds_path)
        self._rpdo1_map = self.process_data.rpdo1
        self._tpdo1_map = self.process_data.tpdo1
        self._tpdo2_map = self.process_data.tpdo2
        #: Called after every control cycle with the number of the SYNC just sent,
        #: once that cycle's record entries are in (telemetry hooks in here).
        self.on_cycle: Callable[[int], None] | None = None
        nid = self.cfg.node_id
        self._rpdo1 = cob.rpdo_id(1, nid)
        self._tpdo1 = cob.tpdo_id(1, nid)
        self._tpdo2 = cob.tpdo_id(2, nid)
        self._emcy = cob.emcy_id(nid)
        self._heartbeat = cob.heartbeat_id(nid)
        units = self.units = self.process_data.units.override(self.cfg)
        self._motor_scale = 2.0 * math.pi / units.motor_counts_per_rev
        self._arm_scale = 2.0 * math.pi * self.cfg.gear_ratio / units.arm_counts_per_rev
        self._cycle = 0
        self.late_cycles = 0
        #: TPDOs dropped because they arrived after their cycle (real time).
        self.stale_frames = 0
        #: Cycles without encoder counts, in which the command was held (real time).
        self.held_cycles = 0
        #: What the real-time loop thread got (:func:`bench.rtsched.apply`).
        self.scheduling: rtsched.Granted | None = None
        self.statusword = 0
        self._motor = self._arm = 0
        self._torque_actual = 0
        self._have = 0
        self._fresh = False
        #: Lockstep cycles whose TPDOs did not come (lost), in all and in a row.
        self.lost_cycles = 0
        self.lost_streak = 0
        #: Real time: wall time (perf_counter s) of the SYNC of the first cycle of the
        #: current streak without TPDO1.
        self._silent_since = 0.0
        #: SYNC of the first lost cycle, or None.
        self.first_lost_cycle: int | None = None
        #: SYNC at which the drive's boot-up came during the run, or None.
        self.rebooted_cycle: int | None = None
        self._booted = False
        #: A boot-up came that the master has not acted on yet.
        self._reboot_pending = False
        #: Policy reinit: the drive is being enabled again after a reboot.
        self._reenabling = False
        self._reenable_left = 0
        #: Every reboot during the run: SYNC of its boot-up, SYNC at which the drive
        #: was OPERATION ENABLED again (None: not, or not re-initialised).
        self.reboots: list[dict[str, int | None]] = []
        self._sdo_tx = cob.sdo_tx_id(nid)
        self._probes_sent = self._probes_answered = 0
        #: The object the latest probe reads, and whether its answer came.
        self._probe_mux: tuple[int, int] | None = None
        self._probe_done = False
        #: SYNCs the drive missed (a dropped SYNC), as learnt from when its TPDOs come:
        #: it answers SYNC ``k`` of the master as its own ``k - sync_skew``.
        self.sync_skew = 0
        #: Times the master re-learnt TPDO2's phase (``sync_skew`` changed).
        self.rephased = 0
        self._skew_unsure = self._skew_waiting = False
        #: Real time: called once a cycle when its RPDO is out, before its SYNC: work
        #: that can wait (a deferred record writer's piece), so that it never sits
        #: between the TPDOs and the command.
        self.on_idle: Callable[[], object] | None = None
        #: Called once per control cycle with the SYNC number (master-side faults).
        self.fault_hook: Callable[[int], None] | None = None
        #: The master's heartbeat period in SYNCs (0: it sends none).
        self._beat_every = (max(1, round(self.cfg.heartbeat_ms * 1e-3 / self.cfg.ts_s))
                            if self.cfg.heartbeat_ms else 0)
        # A lockstep cycle's waits (s), from the config and the machine's slack, once.
        slack = timing_slack()
        self._frame_limit_s = min(self.cfg.frame_timeout_s, self.cfg.loss_timeout_s * slack)
        self._probe_after_s = (self.cfg.probe_after_s * slack
                               if self.cfg.probe_after_s is not None else None)
        self._rpdo1_pack = self._rpdo1_map.pack
        self._realtime = self.cfg.clock == Clock.REALTIME
        #: Real time, ``$HILBENCH_RT_STAGES`` set: the loop's stage time stamps.
        self._stages: rtsched.StageLog | None = None
        self._stage_marks: tuple[Callable[[float], None], ...] | None = None

    def due(self, cycle: int) -> int:
        """The TPDOs that answer the master's SYNC ``cycle`` (see :attr:`sync_skew`)."""
        return self.process_data.due(cycle - self.sync_skew)

    # -- bus helpers ---------------------------------------------------
    def _send(self, *frames: tuple[int, bytes, int]) -> None:
        """Send (COB-ID, payload, cycle) frames, several in one call where the bus can.

        The cycle is the one the frame is logged under (a SYNC opens a new one).
        """
        fd = self.cfg.fd
        if self._send_frames is not None:
            # One system call, no messages built: the receiver wakes once per burst.
            self._send_frames([(cob_id, data) for cob_id, data, _ in frames], fd)
        else:
            msgs = [can.Message(arbitration_id=cob_id, data=data, is_extended_id=False,
                                is_fd=fd, bitrate_switch=fd) for cob_id, data, _ in frames]
            if len(msgs) > 1 and self._send_batch is not None:
                self._send_batch(msgs)
            else:
                for msg in msgs:
                    self.bus.send(msg)
        if self.log_frames:
            self.record.frames.extend((cycle, "tx", cob_id, bytes(data))
                                      for cob_id, data, cycle in frames)

    def _send_cycle(self, rpdo: bytes) -> None:
        """RPDO1 (logged under this cycle) and the next SYNC in one burst: the
        lockstep cycle's :meth:`_send`, without its generic packing."""
        cycle = self._cycle
        send_frames = self._send_frames
        if send_frames is None:
            self._send((self._rpdo1, rpdo, cycle), (cob.SYNC_ID, b"", cycle + 1))
            return
        send_frames([(self._rpdo1, rpdo), _SYNC_FRAME], self.cfg.fd)
        if self.log_frames:
            log_frame = self.record.frames.append
            log_frame((cycle, "tx", self._rpdo1, rpdo))
            log_frame((cycle + 1, "tx", cob.SYNC_ID, b""))

    def _dispatch(self, msg: can.Message) -> None:
        cid, data = msg.arbitration_id, bytes(msg.data)
        if self.log_frames:
            self.record.frames.append((self._cycle, "rx", cid, data))
        if cid == self._tpdo1:
            self._motor, self._arm = self._tpdo1_map.unpack(data)
            self._have |= 1
            self._fresh = True
            # Boot-ups before the first TPDO answer the master's own resets.
            self._booted = True
        elif cid == self._tpdo2:
            self.statusword, self._torque_actual = self._tpdo2_map.unpack(data)
            self._have |= 2
            if not self.due(self._cycle) & 2 and not self._realtime:
                # Lockstep: frames of an older SYNC never get here (dropped before
                # the next SYNC), so this answers this SYNC: the drive counts
                # SYNCs differently (it missed one).
                relearn_phase(self, self._cycle % self.process_data.tpdo2_every)
            else:
                self._skew_unsure = self._skew_waiting = False  # due: the phase holds
        elif cid == self._emcy:
            on_emergency(self, data)
        elif cid == self._heartbeat and self._booted and data == _BOOT_UP:
            on_boot_up(self)
        elif cid == self._sdo_tx:
            on_sdo_answer(self, data)

    # -- NMT ---------------------------------------------------------------
    def boot_node(self) -> None:
        """Reset the node's communication, wait for its boot-up, start it.

        Raises
        ------
        DriveTimeoutError
            If no boot-up arrives within ``boot_timeout_s``.
        """
        nid = self.cfg.node_id
        deadline = time.monotonic() + self.cfg.boot_timeout_s
        next_try = 0.0
        while True:
            now = time.monotonic()
            if now >= deadline:
                raise DriveTimeoutError(
                    f"node {nid}: no boot-up within {self.cfg.boot_timeout_s:g} s "
                    f"on this bus (is the drive emulator running?)"
                )
            if now >= next_try:
                reset = nmt.encode_command(NmtCommand.RESET_COMMUNICATION, nid)
                self._send((cob.NMT_ID, reset, self._cycle))
                next_try = now + 0.5
            msg = self.bus.recv(timeout=0.1)
            if msg is None:
                continue
            self._dispatch(msg)
            if msg.arbitration_id == self._heartbeat and bytes(msg.data) == nmt.encode_heartbeat(
                NmtState.BOOT_UP
            ):
                break
        self.configure_node(deadline)
        self._send((cob.NMT_ID, nmt.encode_command(NmtCommand.START, nid), self._cycle))

    def configure_node(self, deadline: float) -> None:
        """What the master sets in the drive before NMT START (again after a reboot):
        the heartbeat consumer when it beats. The process data are the EDS's default
        mapping, which the drive has after every boot."""
        if self.cfg.heartbeat_ms:
            self.configure_consumer(deadline)

    def configure_consumer(self, deadline: float) -> None:
        """Make the drive consume the master's heartbeat: SDO download of 0x1016:01.

        Raises
        ------
        DriveError
            If the drive refuses it (abort) or does not answer by ``deadline``
            (monotonic s).
        """
        cfg = self.cfg
        consumer_ms = cfg.consumer_ms or 3 * cfg.heartbeat_ms
        value = (cfg.master_node_id << 16) | consumer_ms
        self._send((cob.sdo_rx_id(cfg.node_id),
                    sdo.encode_expedited_download(0x1016, 1, value.to_bytes(4, "little")),
                    self._cycle))
        while (left := deadline - time.monotonic()) > 0:
            msg = self.bus.recv(timeout=left)
            if msg is None:
                break
            if msg.arbitration_id != self._sdo_tx:
                self._dispatch(msg)
                continue
            if self.log_frames:
                self.record.frames.append((self._cycle, "rx", msg.arbitration_id,
                                           bytes(msg.data)))
            answer = sdo.decode_response(bytes(msg.data))
            if isinstance(answer, sdo.DownloadResponse):
                log.info("node %d consumes the master's heartbeat (node %d) with %d ms",
                         cfg.node_id, cfg.master_node_id, consumer_ms)
                return
            raise DriveError(f"node {cfg.node_id} refused the heartbeat consumer 0x1016:01 = "
                             f"0x{value:08X}: {answer}")
        raise DriveTimeoutError(f"node {cfg.node_id}: no answer to the SDO write of 0x1016:01")

    def _beat(self) -> None:
        """The master's heartbeat, on the SYNCs that fall on its period."""
        if self._beat_every and self._cycle % self._beat_every == 0:
            self._send((cob.heartbeat_id(self.cfg.master_node_id),
                        nmt.encode_heartbeat(NmtState.OPERATIONAL), self._cycle))

    # -- cycles ------------------------------------------------------------
    def _exchange(self, controlword: int, torque_per_mille: int) -> bool:
        """One lockstep cycle: RPDO and SYNC, then wait for the TPDOs due at that SYNC.

        Returns False when they did not come within ``loss_timeout_s`` (the
        cycle is lost: counted, see :func:`lost_cycle`).

        Raises
        ------
        TpdoLossError
            After ``max_lost_cycles`` lost cycles in a row.
        """
        if self.lost_cycles:
            self._drop_stale()  # what comes after its cycle is never used as fresh
        self._send_cycle(self._rpdo1_pack(controlword, torque_per_mille))
        self._cycle += 1
        if self._beat_every:
            self._beat()
        self._have = 0
        due = self.due(self._cycle)
        # Awaiting TPDO2 in a new phase (see phase_shifted): wanted, not required;
        # the probe, sent at once, tells whether it answers this SYNC.
        waiting = self._skew_waiting
        want = due | (2 if waiting else 0)
        bus = self.bus
        start = time.monotonic()
        limit = start + self._frame_limit_s
        probe_at = (start + (0.0 if waiting else self._probe_after_s)
                    if self._probe_after_s is not None else math.inf)
        probing = False
        while self._have & want != want and not self._reboot_pending:
            now = time.monotonic()
            if not probing and now >= probe_at:
                probing = probe(self)
            left = (limit if probing else min(limit, probe_at)) - now
            msg = bus.recv(timeout=left) if left > 0 else None
            if msg is not None:
                self._dispatch(msg)
                if not (probing and msg.arbitration_id == self._sdo_tx
                        and probe_answered(self)):
                    continue
            elif not (probing or now >= limit):
                continue
            # The drive answered what came after the SYNC (msg), or it is silent.
            if self._have & due == due or (msg is not None and phase_shifted(self, due)):
                break
            lost_cycle(self, due)
            return False
        self.lost_streak = 0
        return not self._reboot_pending

    def _drop_stale(self) -> None:
        """Empty the receive queue before a SYNC: its TPDOs missed their cycle."""
        stale = (self._tpdo1, self._tpdo2)
        while (msg := self.bus.recv(timeout=0)) is not None:
            if msg.arbitration_id in stale:
                self.stale_frames += 1
                if msg.arbitration_id == self._tpdo2:
                    # A FAULT the drive reports is never missed for coming late
                    # (real time after an overrun: every frame is late).
                    word = self._tpdo2_map.unpack(bytes(msg.data))[0]
                    if word & cia402.SW_FAULT:
                        self.statusword = word
                if self.log_frames:
                    self.record.frames.append(
                        (self._cycle, "rx", msg.arbitration_id, bytes(msg.data)))
            else:
                self._dispatch(msg)

    def _exchange_realtime(self, controlword: int, torque_per_mille: int | None,
                           sync_at: float) -> bool:
        """One real-time cycle: the RPDO now (none when ``torque_per_mille`` is
        None: the command is held), SYNC at ``sync_at`` (perf_counter s), then the
        TPDOs of that SYNC until the next one is due. True if they all came."""
        st = self._stage_marks
        if torque_per_mille is not None:
            rpdo = self._rpdo1_map.pack(controlword, torque_per_mille)
            self._send((self._rpdo1, rpdo, self._cycle))
        if st is not None:
            st[0](time.perf_counter())  # law done, RPDO sent
        if self.on_idle is not None:
            self.on_idle()
        if st is not None:
            st[4](time.perf_counter())  # the idle work done
        spin = self.cfg.spin_s
        while (now := time.perf_counter()) < sync_at:
            # Sleep up to the spin window, then busy-wait: a sleep ends late by
            # the timer slack and the wake-up, a spin within a microsecond.
            if sync_at - now > spin:
                time.sleep(sync_at - now - spin)
        if st is not None:
            st[1](now)  # the wait for the SYNC's instant ended
        self._drop_stale()
        self._send((cob.SYNC_ID, b"", self._cycle + 1))
        if st is not None:
            st[2](time.perf_counter())  # SYNC sent
        self._cycle += 1
        self._beat()
        self._have = 0
        self._fresh = False
        due = self.due(self._cycle)
        deadline = sync_at + self.cfg.ts_s
        bus = self.bus
        poll_until = time.perf_counter() + self.cfg.scheduling.poll_s
        while self._have & due != due:
            if time.perf_counter() >= deadline:
                if st is not None:
                    st[3](math.nan)
                return False
            msg = rtsched.receive(bus, deadline, poll_until)
            if msg is not None:
                self._dispatch(msg)
        if st is not None:
            st[3](time.perf_counter())  # the SYNC's TPDOs are in
        # A frame of the previous SYNC may have come first: take the newest queued.
        while (msg := bus.recv(timeout=0)) is not None:
            self._dispatch(msg)
        return True

    def run(self, duration_s: float) -> ControllerRecord:
        """Boot, enable and run the law for ``duration_s`` of (simulated) time.

        Raises
        ------
        DriveError
            If the drive faults or does not enable.
        DriveTimeoutError
            If the drive stops answering.
        """
        try:
            return self._run(duration_s)
        except DriveError:
            stop_safely(self)
            raise
        finally:
            if self.scheduling is not None:
                rtsched.collect_again()  # the loop is over (rtsched.apply stopped it)

    def _run(self, duration_s: float) -> ControllerRecord:
        cfg, rec = self.cfg, self.record
        self.boot_node()
        realtime = cfg.clock == Clock.REALTIME
        tick = 0
        controlword = cia402.CONTROLWORD_SHUTDOWN
        enable_cycles = cfg.enable_timeout_cycles * self.process_data.tpdo2_every
        for _ in range(enable_cycles):
            # The enable sequence waits for each SYNC's TPDOs, even in real time:
            # each step depends on the statusword the previous one produced, so
            # the controlword only moves on when a new statusword came.
            self._exchange(controlword, 0)
            if self.rebooted_cycle is not None:
                check_cycle(self)
            if not self._have & 2:
                continue
            state = cia402.state_from_statusword(self.statusword)
            if state == State.OPERATION_ENABLED:
                break
            controlword = _enable_step(state, controlword)
        else:
            raise DriveError(
                f"node {cfg.node_id} not enabled after {enable_cycles} cycles "
                f"(statusword 0x{self.statusword:04X})"
            )
        rec.enable_cycle = self._cycle
        cycles = round(duration_s / cfg.ts_s)
        prev_motor = self._motor
        sample_cycle = self._cycle - 1
        w_m = 0.0
        self._fresh = True
        acc = ArmAccelerationEstimator(cfg.ts_s, cfg.gear_ratio, self.units.arm_counts_per_rev)
        acc.reset(self._arm)
        torque = 0
        law, ref = self.law, self.reference
        controlword = cia402.CONTROLWORD_ENABLE_OPERATION
        if realtime:
            self.scheduling = rtsched.apply(cfg.scheduling)
            for why in self.scheduling.refused:
                log.warning("real-time scheduling refused, running without: %s", why)
            self._stages = rtsched.stage_log("master", MASTER_STAGES)
            if self._stages is not None:
                self._stage_marks = tuple(self._stages.add(c) for c in MASTER_STAGES)
        ts_s, gear_ratio, units = cfg.ts_s, cfg.gear_ratio, self.units
        motor_scale, arm_scale = self._motor_scale, self._arm_scale
        to_per_mille, to_nm = units.nm_to_per_mille, units.per_mille_to_nm
        degrees, update, acc_update = math.degrees, law.update, acc.update
        # The columns' append methods (the lists are emptied in place as they go to
        # disk, never replaced).
        (add_time, add_ref, add_ref_ff, add_motor, add_arm, add_w_m, add_tau_cmd,
         add_tau_actual, add_status, add_late) = (
            rec.time_s.append, rec.ref_deg.append, rec.ref_ff_deg.append,
            rec.motor_counts.append, rec.arm_counts.append, rec.w_m_rad_s.append,
            rec.tau_cmd_nm.append, rec.tau_actual_nm.append, rec.statusword.append,
            rec.late.append)
        # The statusword check_cycle last passed in lockstep (it depends on nothing
        # else while no reboot is pending or being handled): a cycle that brings the
        # same one passes again without the call.
        passed: int | None = None
        loop_start = t0 = time.perf_counter()
        for k in range(cycles):
            t = k * ts_s
            # The samples of this SYNC pair with the reference at the same instant.
            r = ref(t)
            held = not self._fresh
            if self._reenabling:
                # After a reboot (policy reinit): enable with zero torque, law not stepped
                # (the controlword goes out every cycle, in real time too).
                controlword, torque, held = reenable_step(self, controlword), 0, False
                if not self._reenabling:  # enabled again: differences restart here
                    prev_motor, sample_cycle = self._motor, self._cycle
                    acc.reset(self._arm)
            elif not held:
                # Backward difference over the cycles since the last sample
                # (more than one after late cycles in real time).
                motor, arm = self._motor, self._arm
                dm = motor - prev_motor
                if not -2147483648 <= dm <= 2147483647:
                    dm = wrap_int32(dm)
                prev_motor = motor
                w_m = dm * motor_scale / (ts_s * (self._cycle - sample_cycle))
                sample_cycle = self._cycle
                self._fresh = False
                torque = to_per_mille(update(t, r, arm * arm_scale, w_m, acc_update(arm)))
            else:
                # Real time, no counts for this SYNC: hold the last command.
                self.held_cycles += 1
            add_time(t)
            add_ref(degrees(r / gear_ratio))
            add_ref_ff(degrees(law.r_arm / gear_ratio))
            add_motor(self._motor)
            add_arm(self._arm)
            add_w_m(w_m)
            add_tau_cmd(to_nm(torque))
            add_tau_actual(to_nm(self._torque_actual))
            add_status(self.statusword)
            tick += 1
            if realtime:
                on_time = self._exchange_realtime(
                    controlword, None if held else torque, t0 + tick * ts_s)
            else:
                try:
                    on_time = self._exchange(controlword, torque)
                except TpdoLossError:
                    add_late(1)  # the cycle that reached the limit was lost too
                    raise
            add_late(0 if on_time else 1)
            if not on_time:
                self.late_cycles += 1
            if self.on_cycle is not None:
                self.on_cycle(self._cycle)
            if self.fault_hook is not None:
                self.fault_hook(self._cycle)
            if (realtime or self._reboot_pending or self._reenabling
                    or self.statusword != passed):
                check_cycle(self)
                if not (realtime or self._reboot_pending or self._reenabling):
                    passed = self.statusword
        rec.loop_wall_s = time.perf_counter() - loop_start
        if self._stages is not None:
            self._stage_marks = None
            self._stages.save()
        # Leave the drive safe: disable operation, and stop the node.
        if realtime:
            self._exchange_realtime(cia402.CONTROLWORD_SHUTDOWN, 0, t0 + (tick + 1) * cfg.ts_s)
        else:
            self._exchange(cia402.CONTROLWORD_SHUTDOWN, 0)
        self._send((cob.NMT_ID, nmt.encode_command(NmtCommand.STOP, cfg.node_id), self._cycle))
        return rec


def wrap_int32(value: int) -> int:
    """Wrap an integer into INTEGER32 range, as a 32-bit position counter does."""
    return (value + 2**31) % 2**32 - 2**31


@dataclass(frozen=True)
class DriveUnits:
    """The scaling of the process data, from the drive's object dictionary.

    Attributes
    ----------
    motor_counts_per_rev : 0x6064 counts per motor revolution (0x2002:01)
    arm_counts_per_rev : 0x60E4:01 counts per gear-output revolution (0x2002:02)
    rated_torque_nm : the unit of 0x6071 / 0x6077 is one per mille of this
        (0x6076, mNm)
    max_torque_nm : the drive's torque limit (0x6072, per mille)
    """

    motor_counts_per_rev: int
    arm_counts_per_rev: int
    rated_torque_nm: float
    max_torque_nm: float

    @classmethod
    def from_od(cls, dictionary: od.ObjectDictionary) -> DriveUnits:
        """Read the units from an object dictionary (an EDS's defaults).

        Raises
        ------
        ConfigError
            If an object is missing or not a positive number.
        """
        values = []
        for index, sub in ((0x2002, 1), (0x2002, 2), (0x6076, 0), (0x6072, 0)):
            try:
                v = dictionary.get(index, sub)
            except SdoAbortedError as err:
                raise ConfigError(f"EDS has no 0x{index:04X}:{sub:02X}: the master takes "
                                  f"its units from it") from err
            if not isinstance(v, int) or isinstance(v, bool) or v <= 0:
                raise ConfigError(f"EDS 0x{index:04X}:{sub:02X} = {v!r}: need a positive "
                                  f"integer")
            values.append(v)
        rated = values[2] / 1000.0
        return cls(values[0], values[1], rated, values[3] * rated / 1000.0)

    def override(self, cfg: MasterConfig) -> DriveUnits:
        """These units with what ``cfg`` sets explicitly."""
        return DriveUnits(
            cfg.motor_counts_per_rev or self.motor_counts_per_rev,
            cfg.arm_counts_per_rev or self.arm_counts_per_rev, self.rated_torque_nm,
            cfg.max_torque_nm if cfg.max_torque_nm is not None else self.max_torque_nm)

    def nm_to_per_mille(self, tau_nm: float) -> int:
        """Torque (Nm) to 0x6071 (per mille of rated), rounded, saturated to INTEGER16."""
        return max(-32768, min(32767, round(tau_nm * 1000.0 / self.rated_torque_nm)))

    def per_mille_to_nm(self, value: int) -> float:
        """0x6071 / 0x6077 (per mille of rated) to Nm."""
        return value * self.rated_torque_nm / 1000.0


@dataclass(frozen=True)
class ProcessData:
    """What the master exchanges with the drive each cycle.

    Attributes
    ----------
    rpdo1, tpdo1, tpdo2 : the compiled layouts
    tpdo1_every, tpdo2_every : the TPDO's period in SYNCs (its transmission
        type, 1-240): it answers SYNC k when k, counted from the NMT start,
        is a multiple of it
    units : the scaling of the mapped objects
    """

    rpdo1: pdo.PdoMap
    tpdo1: pdo.PdoMap
    tpdo2: pdo.PdoMap
    tpdo1_every: int = 1
    tpdo2_every: int = 1
    units: DriveUnits = DriveUnits(2**17, 2**20, 1.27, 3.8)

    def due(self, sync: int) -> int:
        """The TPDOs that answer SYNC ``sync`` (bit 0 TPDO1, bit 1 TPDO2)."""
        return ((1 if sync % self.tpdo1_every == 0 else 0)
                | (2 if sync % self.tpdo2_every == 0 else 0))


#: What this master exchanges: (mapping object, the objects in order).
_PROCESS_DATA = (
    (0x1600, (pdo.CONTROLWORD, pdo.TARGET_TORQUE)),
    (0x1A00, (pdo.POSITION_ACTUAL, pdo.ARM_POSITION_ACTUAL)),
    (0x1A01, (pdo.STATUSWORD, pdo.TORQUE_ACTUAL)),
)


def load_process_data(node_id: int, eds_path: str | None = None) -> ProcessData:
    """RPDO1, TPDO1 and TPDO2 from the drive's EDS: default mapping, transmission types
    and the units of the mapped objects (:class:`DriveUnits`).

    Raises
    ------
    ConfigError
        If the EDS cannot be read, or its defaults are not process data this
        master runs on (DESIGN "Units and default process data"): other
        objects, an RPDO1 that is not synchronous, a TPDO1 not sent at every
        SYNC (the law needs fresh counts each cycle) or a TPDO2 that is not
        synchronous and cyclic (types 1-240; an event-driven statusword would
        make a lockstep cycle depend on when a frame is read).
    """
    dictionary = od.load_file(eds_path, node_id) if eds_path else od.load_default(node_id)
    maps = []
    for index, wanted in _PROCESS_DATA:
        try:
            layout = pdo.from_od(dictionary, index)
        except ValueError as err:
            raise ConfigError(f"EDS mapping 0x{index:04X}: {err}") from err
        if layout.entries != wanted:
            got = ", ".join(f"0x{e.index:04X}:{e.subindex}" for e in layout.entries)
            need = ", ".join(f"0x{e.index:04X}:{e.subindex}" for e in wanted)
            raise ConfigError(f"EDS maps 0x{index:04X} to [{got}]; this master needs [{need}]")
        maps.append(layout)
    rpdo1_type, tpdo1_type, tpdo2_type = (
        _transmission_type(dictionary, comm) for comm in (0x1400, 0x1800, 0x1801))
    if rpdo1_type > 240:
        raise ConfigError(f"EDS gives RPDO1 transmission type {rpdo1_type}; this master "
                          f"needs a synchronous RPDO1 (0-240)")
    if tpdo1_type != 1:
        raise ConfigError(f"EDS gives TPDO1 transmission type {tpdo1_type}; this master "
                          f"needs TPDO1 at every SYNC (type 1)")
    if not 1 <= tpdo2_type <= 240:
        raise ConfigError(f"EDS gives TPDO2 transmission type {tpdo2_type}; this master "
                          f"needs a synchronous cyclic TPDO2 (1-240)")
    return ProcessData(maps[0], maps[1], maps[2], tpdo1_type, tpdo2_type,
                       DriveUnits.from_od(dictionary))


def _transmission_type(dictionary: od.ObjectDictionary, comm: int) -> int:
    try:
        value = dictionary.get(comm, 2)
    except SdoAbortedError as err:
        raise ConfigError(f"EDS has no transmission type 0x{comm:04X}:02") from err
    if not isinstance(value, int) or isinstance(value, bool):
        raise ConfigError(f"EDS transmission type 0x{comm:04X}:02 = {value!r} is no integer")
    return value


def _enable_step(state: State, previous: int) -> int:
    """Next controlword of the enable sequence (CiA 402 transitions 15, 2, 3, 4)."""
    if state == State.FAULT:
        # Fault reset needs a rising edge of bit 7.
        return 0 if previous & cia402.CW_FAULT_RESET else cia402.CONTROLWORD_FAULT_RESET
    if state == State.SWITCH_ON_DISABLED:
        return cia402.CONTROLWORD_SHUTDOWN
    if state == State.READY_TO_SWITCH_ON:
        return cia402.CONTROLWORD_SWITCH_ON
    if state in (State.SWITCHED_ON, State.OPERATION_ENABLED):
        return cia402.CONTROLWORD_ENABLE_OPERATION
    return cia402.CONTROLWORD_SHUTDOWN


# -- fault handling -----------------------------------------------------------
#
# What the master does when the drive or the bus misbehaves, as a careful
# integrator's master would (docs/faults.md, "The built-in master"):
#
# - lost TPDOs (lockstep: none within ``loss_timeout_s``; real time: late):
#   the cycle is counted, the law is not stepped, the last command is held;
#   after ``max_lost_cycles`` in a row the master stops safely
#   (:class:`TpdoLossError`). TPDOs that arrive after their cycle are dropped
#   before the next SYNC (``stale_frames``), never used as fresh.
# - EMCY: logged with its code; FAULT in the statusword stops the run with a
#   message naming the last EMCY (:class:`DriveFaultError`).
# - the drive leaves OPERATION ENABLED by itself during the run (a controlword
#   the bus corrupted, a quick stop of its own): the master stops safely with
#   the state named (:class:`DriveDisabledError`).
# - the drive's boot-up during the run (it rebooted: its mapping and
#   parameters are back to their defaults): policy ``on_reboot``. "stop" (the
#   default): the master stops safely (:class:`DriveRebootedError`). "reinit":
#   it configures the node again as at boot, starts it, enables it with zero
#   torque (CiA 402) and goes on with the law, which was not stepped meanwhile
#   (:func:`reinit_node`, :func:`reenable_step`); a drive that does not enable
#   within ``enable_timeout_cycles`` TPDO2 periods stops the run
#   (:class:`DriveError`). A reboot during the first enable sequence stops it.
# - real time: a cycle without TPDO1 holds the command; ``max_lost_cycles`` of
#   them in a row spanning ``loss_timeout_s`` of wall time stop the run safely
#   (:func:`realtime_loss`).
# - bus-off: the bus raises on send; the process reports it and exits 4.
#
# Stopping safely: controlword SHUTDOWN with zero torque, then NMT STOP, as far
# as the bus still takes frames.

_BOOT_UP = nmt.encode_heartbeat(NmtState.BOOT_UP)
_SYNC_FRAME = (cob.SYNC_ID, b"")
#: Stage time stamps of a real-time cycle (:class:`bench.rtsched.StageLog`): the law
#: done and its RPDO sent, the wait for the SYNC's instant over, the SYNC sent, the
#: SYNC's TPDOs in (NaN: late), the idle work (:attr:`Master.on_idle`) done.
MASTER_STAGES = ("rpdo", "due", "sync", "tpdo", "idle")


class TpdoLossError(DriveTimeoutError):
    """Too many cycles in a row without the drive's TPDOs."""


class DriveRebootedError(DriveError):
    """The drive booted again during the run."""


class DriveDisabledError(DriveError):
    """The drive left OPERATION ENABLED during the run without being told to."""


class DriveFaultError(DriveError):
    """The drive reports FAULT."""


def relearn_phase(master: Master, skew: int) -> None:
    """Take ``skew`` as the number of SYNCs (modulo TPDO2's period) the drive missed."""
    master._skew_unsure = master._skew_waiting = False
    every = master.process_data.tpdo2_every
    if skew % every == master.sync_skew:
        return
    master.sync_skew = skew % every
    master.rephased += 1
    log.warning("node %d: TPDO2 answers SYNC %d: the drive missed SYNCs; expecting it "
                "%d SYNC(s) later than counted from now on", master.cfg.node_id,
                master._cycle, master.sync_skew)


def phase_shifted(master: Master, due: int) -> bool:
    """Lockstep, the drive answered without TPDO2 but with TPDO1, after a cycle with
    no answer at all (perhaps a lost SYNC: then the drive counts SYNCs behind the
    master and sends TPDO2 up to its period later). Whether the cycle stands (not
    lost): once per such loss; the TPDO2 that comes next sets the phase."""
    if not (master._skew_unsure and not master._skew_waiting and master._have & 1
            and due & 2 and not master._have & 2 and master.process_data.tpdo2_every > 1):
        return False
    master._skew_waiting = True
    master._have |= 2  # the statusword of the last TPDO2 stays the latest one
    return True


def lost_cycle(master: Master, due: int) -> None:
    """Count a lockstep cycle whose TPDOs (``due`` bits) did not come; stop after the limit."""
    if not master._have & 1:
        # No answer at all: the SYNC itself may be the frame that was lost, and
        # then the drive counts SYNCs one behind the master from here on.
        master._skew_unsure, master._skew_waiting = True, False
    master.lost_cycles += 1
    master.lost_streak += 1
    if master.first_lost_cycle is None:
        master.first_lost_cycle = master._cycle
        log.warning("node %d: TPDOs of SYNC %d lost; holding the command",
                    master.cfg.node_id, master._cycle)
    if due & 1:
        master._fresh = False
    if master.lost_streak >= master.cfg.max_lost_cycles:
        raise TpdoLossError(
            f"node {master.cfg.node_id}: no TPDOs for {master.lost_streak} cycles in a row "
            f"(SYNC {master._cycle - master.lost_streak + 1}-{master._cycle}; limit "
            f"{master.cfg.max_lost_cycles}): stopped the run safely")


#: The probes: SDO uploads of objects every CANopen node has (device type, error
#: register), taken in turn, so that an answer (which repeats the object) names the
#: probe it answers.
_PROBES = ((0x1000, 0), (0x1001, 0))


def probe(master: Master) -> bool:
    """Lockstep: the TPDOs of a SYNC are overdue; ask the drive something by SDO.

    The drive handles frames in order, so its answer comes after whatever it sent
    for the SYNC: an answer with TPDOs still missing means they are lost (a
    dropped SYNC or TPDO), while a drive that is merely slow (a loaded host) sends
    its TPDOs first. This keeps the count of lost cycles independent of the
    host's speed; only a drive that answers nothing waits for ``loss_timeout_s``.

    Only the answer to this probe counts: an earlier probe the bus lost (the
    drive was bus-off) or answered late is not waited for.
    """
    index, sub = _PROBES[master._probes_sent % len(_PROBES)]
    master._probes_sent += 1
    master._probe_mux, master._probe_done = (index, sub), False
    master._send((cob.sdo_rx_id(master.cfg.node_id), sdo.encode_upload_request(index, sub),
                  master._cycle))
    return True


def on_sdo_answer(master: Master, data: bytes) -> None:
    """An SDO response of the drive: the latest probe's answer when it names its object
    (an upload response or an abort, both carry the index and subindex)."""
    if master._probe_mux is not None and len(data) >= 4 and (
            int.from_bytes(data[1:3], "little"), data[3]) == master._probe_mux:
        master._probes_answered += 1
        master._probe_done = True


def probe_answered(master: Master) -> bool:
    """Whether the latest probe has its answer."""
    return master._probe_done


def on_emergency(master: Master, data: bytes) -> None:
    """Record an EMCY frame and log it by code."""
    try:
        e = emcy.Emergency.decode(data)
    except FrameDecodeError:
        return
    master.record.emergencies.append((master._cycle, e.error_code, e.error_register))
    if e.error_code != emcy.ERROR_RESET:
        log.warning("EMCY 0x%04X (error register 0x%02X) from node %d at SYNC %d",
                    e.error_code, e.error_register, master.cfg.node_id, master._cycle)


def on_boot_up(master: Master) -> None:
    """The drive sent its boot-up after the master started it: it rebooted."""
    if master.rebooted_cycle is None:
        master.rebooted_cycle = master._cycle
    if not master._reboot_pending:
        master._reboot_pending = True
        master.reboots.append({"boot_up": master._cycle, "enabled": None})
        log.warning("node %d sent its boot-up at SYNC %d: it rebooted", master.cfg.node_id,
                    master._cycle)


def reinit_node(master: Master) -> None:
    """Policy reinit, after a reboot: configure the node as at boot, NMT START, and
    enable it from the next cycle on (:func:`reenable_step`).

    The drive counts SYNCs afresh from its start, so TPDO2 (every n SYNCs) comes
    n SYNCs after it: the master's phase (``sync_skew``) follows.

    Raises
    ------
    DriveError
        If the drive refuses the configuration or does not answer it.
    """
    cfg = master.cfg
    master._reboot_pending = False
    master.configure_node(time.monotonic() + cfg.boot_timeout_s)
    master._send((cob.NMT_ID, nmt.encode_command(NmtCommand.START, cfg.node_id),
                  master._cycle))
    master.sync_skew = master._cycle % master.process_data.tpdo2_every
    master._skew_unsure = master._skew_waiting = False
    master._reenabling = True
    master._reenable_left = cfg.enable_timeout_cycles * master.process_data.tpdo2_every
    master.statusword = 0  # what the drive said before the reboot no longer holds
    log.warning("node %d: configured and started again after its reboot; enabling it",
                cfg.node_id)


def reenable_step(master: Master, controlword: int) -> int:
    """The controlword of one cycle of the enable sequence after a reboot; ends
    :attr:`Master._reenabling` once the drive reports OPERATION ENABLED.

    Raises
    ------
    DriveError
        If the drive is not enabled within ``enable_timeout_cycles`` TPDO2 periods.
    """
    master._reenable_left -= 1
    if master._have & 2:
        state = cia402.state_from_statusword(master.statusword)
        if state == State.OPERATION_ENABLED:
            master._reenabling = False
            master.reboots[-1]["enabled"] = master._cycle
            log.warning("node %d OPERATION ENABLED again at SYNC %d after its reboot",
                        master.cfg.node_id, master._cycle)
            return cia402.CONTROLWORD_ENABLE_OPERATION
        controlword = _enable_step(state, controlword)
    if master._reenable_left <= 0:
        raise DriveError(
            f"node {master.cfg.node_id} not enabled again after its reboot (boot-up at SYNC "
            f"{master.reboots[-1]['boot_up']}; statusword 0x{master.statusword:04X} at SYNC "
            f"{master._cycle}): stopped the run")
    return controlword


def check_cycle(master: Master) -> None:
    """After a cycle: stop on a reboot or a FAULT, with a message that says why."""
    nid = master.cfg.node_id
    if master.cfg.clock == Clock.REALTIME and master.record.enable_cycle >= 0:
        realtime_loss(master)
    if master._reboot_pending:
        if master.cfg.on_reboot == "reinit" and master.record.enable_cycle >= 0:
            reinit_node(master)
            return
        raise DriveRebootedError(
            f"node {nid} rebooted (boot-up at SYNC {master.rebooted_cycle}; its mapping and "
            f"parameters are back to their defaults): stopped the run (policy: stop)")
    if master.statusword & cia402.SW_FAULT:
        last = [e for e in master.record.emergencies if e[1] != emcy.ERROR_RESET][-1:]
        why = (f"EMCY 0x{last[0][1]:04X} at SYNC {last[0][0]}" if last else "no EMCY seen")
        raise DriveFaultError(
            f"node {nid} in FAULT at cycle {master._cycle} (statusword "
            f"0x{master.statusword:04X}, {why}): stopped the run")
    if master.record.enable_cycle >= 0 and not master._reenabling and (
            state := cia402.state_from_statusword(master.statusword)) != State.OPERATION_ENABLED:
        raise DriveDisabledError(
            f"node {nid} left OPERATION ENABLED at cycle {master._cycle} (statusword "
            f"0x{master.statusword:04X}: {state.name.replace('_', ' ')}) without a command "
            "of the master: stopped the run")


def realtime_loss(master: Master) -> None:
    """Real time, after a cycle: count the cycles in a row without TPDO1 (the command
    was held); stop safely once there are ``max_lost_cycles`` of them and they span
    ``loss_timeout_s`` of wall time. The span starts at the first such cycle's SYNC,
    so a master that stalled itself (no SYNCs, so no TPDOs) is no silent drive.

    Raises
    ------
    TpdoLossError
        Past both limits.
    """
    if master._fresh:
        master.lost_streak = 0
        return
    now = time.perf_counter()
    if master.lost_streak == 0:
        master._silent_since = now
    master.lost_streak += 1
    cfg = master.cfg
    silent = now - master._silent_since
    if master.lost_streak >= cfg.max_lost_cycles and silent >= cfg.loss_timeout_s:
        raise TpdoLossError(
            f"node {cfg.node_id}: no TPDO1 for {master.lost_streak} cycles in a row and "
            f"{silent:.2f} s (SYNC {master._cycle - master.lost_streak + 1}-{master._cycle}; "
            f"limits {cfg.max_lost_cycles} cycles and {cfg.loss_timeout_s:g} s): stopped "
            "the run safely")


def stop_safely(master: Master) -> None:
    """Zero torque, SHUTDOWN and NMT STOP, as far as the bus still takes frames."""
    nid = master.cfg.node_id
    rpdo = master._rpdo1_map.pack(cia402.CONTROLWORD_SHUTDOWN, 0)
    try:
        master._send((master._rpdo1, rpdo, master._cycle),
                     (cob.SYNC_ID, b"", master._cycle + 1))
        master._cycle += 1
        master._send((cob.NMT_ID, nmt.encode_command(NmtCommand.STOP, nid), master._cycle))
    except (can.CanError, OSError) as err:
        log.warning("could not stop node %d safely: %s", nid, err)
