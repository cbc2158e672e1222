"""The drive function of one axis: CiA 402 power states, option codes, modes, loops.

:class:`Cia402Drive` is what sits behind the controlword and the statusword:
the CiA 402 state machine (:class:`protocols.cia402.StateMachine`), the
reactions the option codes 0x605A-0x605E choose, and per mode the law that
turns the targets into a motor torque once per cycle (SYNC). It knows nothing
of CAN: :class:`drive_emulator.node.DriveNode` feeds it controlwords, targets
and encoder counts and sends what it reports.

Modes (0x6060 / 0x6061)
-----------------------
- 10 CST: the target torque 0x6071 (per mille of the rated torque) is the
  torque command.
- 9 CSV: a PI velocity loop, ``tau = Kvp (e + 1/Tvi int e dt)`` with
  ``e = w_ref - w_m``; ``w_ref`` from the target velocity 0x60FF (motor counts
  per s), ``w_m`` the backward difference of the motor encoder over one cycle.
- 8 CSP: a P position loop ahead of the same velocity loop,
  ``w_ref = Kpp (theta_ref - theta_m)`` with the target position 0x607A and
  the position actual value 0x6064 (motor counts). The loop closes on the
  motor encoder, collocated with the torque, so it stays stable whatever the
  flexible link does; the gains are the P-PI of Table 4 (0x2010).
- -1 voltage (manufacturer-specific): 0x6071 carries the armature voltage in
  mV; the drive applies it to a DC-motor model (0x2030): ``L di/dt = V - R i
  - Kt w_m``, torque ``Kt i``, the voltage clamped to the supply.

The PI integrator is backward Euler at the cycle time and stops integrating
while the output is at the torque limit (anti-windup). A mode switch while
OPERATION ENABLED starts the new loop from the torque in force (bumpless).

Mode changes are *allowed* unless the drive is braking (QUICK STOP ACTIVE,
FAULT REACTION ACTIVE, or a slow-down before a shutdown / disable
operation): then 0x6061 keeps the old mode until the reaction is over. An
unsupported mode is never taken (:meth:`Cia402Drive.request_mode` returns
False). A change takes effect at once; since the loop only runs at SYNC,
that is the same as "at the next SYNC" for the motor.

Reactions
---------
The ramps of :class:`protocols.cia402.Ramp` are a velocity loop towards
standstill, ``tau = -k Kvp w_m``, clamped to a limit: slow-down half the
torque limit (k = 1), quick-stop the torque limit (k = 1), current and voltage
limit the torque limit with a four times stiffer loop (k = 4). The motor is at
standstill below :data:`STANDSTILL_RAD_S`. Transitions that wait for it:

- 12: QUICK STOP ACTIVE -> SWITCH ON DISABLED for 0x605A = 1-4;
- 13: FAULT REACTION ACTIVE -> FAULT (at once for 0x605E = 0);
- 5 and 8 with 0x605C / 0x605B = 1 ("slow down, then disable"): the drive
  stays OPERATION ENABLED while it brakes, then takes the transition. A
  different command in the meantime cancels the wait.

Halt (controlword bit 8) in OPERATION ENABLED brakes with the 0x605D ramp and
holds standstill; the state does not change; clearing the bit resumes the
mode's loop.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from protocols import cia402
from protocols.cia402 import Mode, Ramp, State, StateMachine, Transition

# Enum members read on every SYNC, as module constants (a member's lookup on its
# class costs more than the comparison).
_ENABLED = State.OPERATION_ENABLED
_CST = Mode.CYCLIC_SYNC_TORQUE

#: Motor velocity (rad/s) below which a braking reaction has ended.
STANDSTILL_RAD_S = 0.5

#: The modes this drive runs (0x6502 = 0x00010380).
SUPPORTED_MODES = frozenset({
    Mode.CYCLIC_SYNC_POSITION, Mode.CYCLIC_SYNC_VELOCITY, Mode.CYCLIC_SYNC_TORQUE, Mode.VOLTAGE,
})

#: Target-reached windows: CSP position error (motor counts), CSV velocity
#: error (rad/s, or 2 % of the reference if larger).
POSITION_WINDOW_COUNTS = 100
VELOCITY_WINDOW_RAD_S = 0.5

_RATED_TORQUE_NM = 1.27

#: Ramp -> (gain multiple of Kvp, share of the torque limit).
_RAMPS: dict[Ramp, tuple[float, float]] = {
    Ramp.COAST: (0.0, 0.0),
    Ramp.SLOW_DOWN: (1.0, 0.5),
    Ramp.QUICK_STOP: (1.0, 1.0),
    Ramp.CURRENT_LIMIT: (4.0, 1.0),
    Ramp.VOLTAGE_LIMIT: (4.0, 1.0),
}


@dataclass(frozen=True)
class LoopGains:
    """The drive-internal P-PI (Table 4 of the H-inf paper; 0x2010).

    Attributes
    ----------
    kpp_per_s : position gain K_pp (1/s)
    kvp_nms_per_rad : velocity gain K_vp (Nm s/rad)
    tvi_s : velocity integral time T_vi (s)
    """

    kpp_per_s: float = 25.1327
    kvp_nms_per_rad: float = 0.0391
    tvi_s: float = 0.03


@dataclass(frozen=True)
class DcMotor:
    """The armature the voltage mode drives (0x2030).

    Attributes
    ----------
    r_ohm : armature resistance (ohm)
    l_h : armature inductance (H)
    kt_nm_per_a : torque constant = back-EMF constant (Nm/A = V s/rad)
    supply_v : supply voltage (V), the limit of the voltage command
    """

    r_ohm: float = 0.5
    l_h: float = 1e-3
    kt_nm_per_a: float = 0.06
    supply_v: float = 24.0

    def __post_init__(self) -> None:
        if min(self.r_ohm, self.l_h, self.kt_nm_per_a, self.supply_v) <= 0:
            raise ValueError(f"DC motor constants must be positive: {self}")


@dataclass
class Options:
    """The option codes 0x605A-0x605E (values as CiA 402 numbers them)."""

    quick_stop: int = 2
    shutdown: int = 0
    disable_operation: int = 1
    halt: int = 1
    fault_reaction: int = 2


@dataclass
class _Loop:
    integral: float = 0.0  # of the velocity error (rad)
    current_a: float = 0.0  # armature current of the voltage mode
    bumpless: bool = False  # start the next PI step from the torque in force
    error: float = math.inf  # last loop error, for target reached
    target_w: float = 0.0


@dataclass
class Cia402Drive:
    """The CiA 402 drive function of one axis.

    Parameters
    ----------
    ts_s : cycle time (s); the loops run once per SYNC
    motor_counts_per_rev : motor encoder resolution (0x6064 counts per revolution)
    gains : the velocity / position loop gains
    motor : the DC motor of the voltage mode
    options : the option codes
    mode : the mode at power-on (0x6060 default)
    """

    ts_s: float
    motor_counts_per_rev: int
    gains: LoopGains = field(default_factory=LoopGains)
    motor: DcMotor = field(default_factory=DcMotor)
    options: Options = field(default_factory=Options)
    mode: Mode = Mode.CYCLIC_SYNC_TORQUE

    def __post_init__(self) -> None:
        self.sm = StateMachine(self.options.quick_stop)
        self.requested_mode: int = int(self.mode)
        #: Controlword whose transition (5 or 8) waits for standstill.
        self.held: int | None = None
        self.last_controlword = 0
        #: The voltage command was clamped to the supply in the last cycle.
        self.voltage_limited = False
        self._loop = _Loop()
        self._last_tau_nm = 0.0
        self._standstill = True
        # The state the last controlword left: repeating that controlword in
        # it cannot take a transition (no two rows chain on one command).
        self._settled: State | None = None

    # -- commands -----------------------------------------------------------

    def boot(self) -> Transition:
        """Power on / reset application: NOT READY TO SWITCH ON -> SWITCH ON DISABLED."""
        self.sm = StateMachine(self.options.quick_stop)
        self.held = None
        self.last_controlword = 0
        self._reset_loop()
        return self.sm.boot()

    @property
    def state(self) -> State:
        """The power state."""
        return self.sm.state

    @property
    def power_stage_on(self) -> bool:
        """True while the drive may produce torque (OPERATION ENABLED, braking)."""
        return self.sm.power_stage_on

    @property
    def torque_is_constant(self) -> bool:
        """True when :meth:`torque` gives the same value cycle after cycle until a new
        target or controlword comes: no torque (power stage off), or CST without a
        halt or a stop ramp. No loop or ramp then needs the drive's own cycles."""
        if not self.sm.power_stage_on:
            return True
        return (self.sm.state is State.OPERATION_ENABLED
                and self.mode is Mode.CYCLIC_SYNC_TORQUE and self.held is None
                and not self.last_controlword & cia402.CW_HALT)

    def repeats(self, controlword: int) -> bool:
        """True when :meth:`controlword` would take ``controlword`` as a cyclic
        repetition: no transition, no fault-reset edge, nothing changed."""
        return (controlword == self.last_controlword and self.held is None
                and self.sm.state is self._settled)

    def controlword(self, controlword: int, standstill: bool) -> tuple[Transition | None, bool]:
        """Apply a controlword (0x6040).

        Parameters
        ----------
        controlword : int
        standstill : bool
            The motor is at standstill now (transitions 5 / 8 may then go at once).

        Returns
        -------
        (Transition or None, bool)
            The transition taken (None if none, or while it waits for
            standstill) and whether bit 7 (fault reset) rose.
        """
        previous = self.last_controlword
        if controlword == previous and self.held is None and self.sm.state is self._settled:
            return None, False  # cyclic repetition: the fast path of every SYNC
        self.last_controlword = controlword
        reset_edge = bool(controlword & cia402.CW_FAULT_RESET) and not (
            previous & cia402.CW_FAULT_RESET
        )
        if self.held is not None:
            if _same_command(controlword, self.held):
                return None, reset_edge
            self.held = None  # another command cancels the slow-down
        if self.sm.state == State.OPERATION_ENABLED and not standstill and self._slows_down(
            controlword
        ):
            self.held = controlword
            return None, reset_edge
        row = self.sm.on_controlword(controlword)
        if row is not None:
            self._entered(row)
        self._settled = self.sm.state
        return row, reset_edge

    def _slows_down(self, controlword: int) -> bool:
        # Transitions 5 and 8 with option 1: "slow down, then disable".
        if _matches(controlword, cia402.CMD_DISABLE_OPERATION):
            return self.options.disable_operation == 1
        return _matches(controlword, cia402.CMD_SHUTDOWN) and self.options.shutdown == 1

    def quick_stop(self) -> Transition | None:
        """An internal quick stop (the master's channel is gone): transition 11."""
        self.held = None
        row = self.sm.quick_stop()
        if row is not None:
            self._entered(row)
        return row

    def fault(self) -> Transition | None:
        """A fault: transition 14 to FAULT REACTION ACTIVE (then 13 by :meth:`end_reactions`)."""
        self.held = None
        row = self.sm.fault()
        if row is not None:
            self._entered(row)
        return row

    def end_reactions(self, standstill: bool) -> list[Transition]:
        """Take the transitions that wait for the end of a reaction (12, 13, 5, 8)."""
        self._standstill = standstill
        sm = self.sm
        state = sm.state
        if state is _ENABLED and self.held is None:
            return []  # nothing waits (every cycle of a run)
        taken: list[Transition] = []
        if state == State.FAULT_REACTION_ACTIVE:
            if standstill or cia402.fault_reaction_ramp(self.options.fault_reaction) == Ramp.COAST:
                row = sm.fault_reaction_done()
                if row is not None:
                    taken.append(row)
        elif state == State.QUICK_STOP_ACTIVE and standstill:
            row = sm.quick_stop_done()
            if row is not None:
                taken.append(row)
        elif self.held is not None and standstill:
            held, self.held = self.held, None
            row = sm.on_controlword(held)
            if row is not None:
                taken.append(row)
        for row in taken:
            self._entered(row)
        return taken

    def set_quick_stop_option(self, option: int) -> None:
        """0x605A changed."""
        cia402.quick_stop_ramp(option)  # validates
        self.options.quick_stop = option
        self.sm.quick_stop_option = option

    # -- modes --------------------------------------------------------------

    def request_mode(self, mode: int) -> bool:
        """0x6060 was written: take ``mode`` now or when the reaction in progress ends.

        Returns False (and changes nothing) for an unsupported mode.
        """
        if mode not in SUPPORTED_MODES:
            return False
        self.requested_mode = mode
        self._apply_mode()
        return True

    @property
    def braking(self) -> bool:
        """A reaction is in progress: quick stop, fault reaction or a slow-down."""
        return self.held is not None or self.sm.state in (
            State.QUICK_STOP_ACTIVE,
            State.FAULT_REACTION_ACTIVE,
        )

    def _apply_mode(self) -> None:
        if self.requested_mode == self.mode or self.braking:
            return
        self.mode = Mode(self.requested_mode)
        enabled = self.sm.state == State.OPERATION_ENABLED
        self._reset_loop()
        self._loop.bumpless = enabled

    def _entered(self, row: Transition) -> None:
        # Every state change starts the loop afresh (an enable starts at rest).
        self._reset_loop()
        self._apply_mode()

    def _reset_loop(self) -> None:
        self._loop = _Loop()
        self.voltage_limited = False

    # -- the cycle ----------------------------------------------------------

    def torque(
        self,
        target: int,
        target_position: int,
        target_velocity: int,
        motor_counts: int,
        w_m_rad_s: float,
        max_torque_nm: float,
    ) -> float:
        """The torque command (Nm) for the next cycle.

        Parameters
        ----------
        target : int
            0x6071: target torque (per mille of rated), or in the voltage mode
            the armature voltage (mV).
        target_position : int
            0x607A, motor counts (CSP).
        target_velocity : int
            0x60FF, motor counts/s (CSV).
        motor_counts : int
            0x6064 sampled at this SYNC.
        w_m_rad_s : float
            Motor velocity measured from the encoder (rad/s).
        max_torque_nm : float
            The torque limit (0x6072), for anti-windup and the ramps (Nm).
        """
        state = self.sm.state
        if state is _ENABLED:
            if (self.mode is _CST and self.held is None
                    and not self.last_controlword & cia402.CW_HALT):
                tau = target * _RATED_TORQUE_NM / 1000.0
            elif self.held is not None:
                tau = self._brake(cia402.stop_ramp(self._held_option()), w_m_rad_s, max_torque_nm)
            elif self.last_controlword & cia402.CW_HALT:
                tau = self._brake(cia402.halt_ramp(self.options.halt), w_m_rad_s, max_torque_nm)
                self._reset_loop()
            else:
                tau = self._mode_torque(target, target_position, target_velocity, motor_counts,
                                        w_m_rad_s, max_torque_nm)
        elif state == State.QUICK_STOP_ACTIVE:
            tau = self._brake(cia402.quick_stop_ramp(self.options.quick_stop), w_m_rad_s,
                              max_torque_nm)
        elif state == State.FAULT_REACTION_ACTIVE:
            tau = self._brake(cia402.fault_reaction_ramp(self.options.fault_reaction), w_m_rad_s,
                              max_torque_nm)
        else:
            tau = 0.0
        self._last_tau_nm = tau
        return tau

    def _held_option(self) -> int:
        held = self.held
        assert held is not None
        if _matches(held, cia402.CMD_SHUTDOWN):
            return self.options.shutdown
        return self.options.disable_operation

    def _brake(self, ramp: Ramp, w_m: float, max_torque_nm: float) -> float:
        gain, share = _RAMPS[ramp]
        limit = share * max_torque_nm
        return max(-limit, min(limit, -gain * self.gains.kvp_nms_per_rad * w_m))

    def _mode_torque(
        self, target: int, target_position: int, target_velocity: int, motor_counts: int,
        w_m: float, max_torque_nm: float,
    ) -> float:
        mode = self.mode
        loop = self._loop
        if mode == Mode.CYCLIC_SYNC_TORQUE:
            return target * _RATED_TORQUE_NM / 1000.0
        scale = 2.0 * math.pi / self.motor_counts_per_rev
        if mode == Mode.VOLTAGE:
            return self._voltage_torque(target / 1000.0, w_m)
        if mode == Mode.CYCLIC_SYNC_POSITION:
            error_counts = target_position - motor_counts
            loop.error = abs(error_counts)
            w_ref = self.gains.kpp_per_s * error_counts * scale
        else:
            w_ref = target_velocity * scale
        loop.target_w = w_ref
        e = w_ref - w_m
        if mode == Mode.CYCLIC_SYNC_VELOCITY:
            loop.error = abs(e)
        return self._velocity_pi(e, max_torque_nm)

    def _velocity_pi(self, e: float, max_torque_nm: float) -> float:
        g, loop = self.gains, self._loop
        if loop.bumpless and g.kvp_nms_per_rad > 0:
            # Pick the integral so that the first output is the torque in force.
            loop.integral = (self._last_tau_nm / g.kvp_nms_per_rad - e) * g.tvi_s
        loop.bumpless = False
        integral = loop.integral + e * self.ts_s
        tau = g.kvp_nms_per_rad * (e + integral / g.tvi_s)
        if -max_torque_nm <= tau <= max_torque_nm:
            loop.integral = integral
            return tau
        # At the limit: hold the integral (anti-windup).
        tau = g.kvp_nms_per_rad * (e + loop.integral / g.tvi_s)
        return max(-max_torque_nm, min(max_torque_nm, tau))

    def _voltage_torque(self, volts: float, w_m: float) -> float:
        m, loop = self.motor, self._loop
        supply = m.supply_v
        self.voltage_limited = not -supply <= volts <= supply
        v = max(-supply, min(supply, volts))
        # Exact over one cycle with w_m held: first-order armature circuit.
        tau_e = m.l_h / m.r_ohm
        decay = math.exp(-self.ts_s / tau_e)
        i_inf = (v - m.kt_nm_per_a * w_m) / m.r_ohm
        i0 = loop.current_a
        i_avg = i_inf + (i0 - i_inf) * tau_e / self.ts_s * (1.0 - decay)
        loop.current_a = i_inf + (i0 - i_inf) * decay
        loop.error = 0.0
        return m.kt_nm_per_a * i_avg

    # -- status -------------------------------------------------------------

    def target_reached(self, limited: bool, standstill: bool) -> bool:
        """Statusword bit 10 for the last cycle.

        Halt or a quick stop that stays: at standstill. CST and the voltage
        mode: the command is not limited. CSV / CSP: the loop error is inside
        its window (:data:`VELOCITY_WINDOW_RAD_S`, :data:`POSITION_WINDOW_COUNTS`).
        """
        state = self.sm.state
        if state == State.QUICK_STOP_ACTIVE:
            return standstill
        if state != State.OPERATION_ENABLED or self.held is not None:
            return False
        if self.last_controlword & cia402.CW_HALT:
            return standstill
        mode = self.mode
        if mode == Mode.CYCLIC_SYNC_TORQUE:
            return not limited
        if mode == Mode.VOLTAGE:
            return not (limited or self.voltage_limited)
        loop = self._loop
        if mode == Mode.CYCLIC_SYNC_POSITION:
            return loop.error <= POSITION_WINDOW_COUNTS
        return loop.error <= max(VELOCITY_WINDOW_RAD_S, 0.02 * abs(loop.target_w))

    @property
    def armature_current_a(self) -> float:
        """Armature current of the voltage mode's motor model (A)."""
        return self._loop.current_a


def _matches(controlword: int, command: tuple[int, int]) -> bool:
    mask, value = command
    return controlword & mask == value


def _same_command(a: int, b: int) -> bool:
    # Two controlwords are the same command if bits 7, 3, 2, 1, 0 agree.
    return (a ^ b) & 0x008F == 0
