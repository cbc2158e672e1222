"""One servo axis: the torque path, the arm and its two encoders, stepped per cycle."""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

from drive_emulator.actuator import DEFAULT_DEAD_TIME_S, DeadTime, limit
from drive_emulator.plant import ArmParams, ThreeMassArm, state_space, zoh
from drive_emulator.sensors import ARM_COUNTS_PER_REV, MOTOR_COUNTS_PER_REV, Encoder

#: ``numpy.dot`` of a matrix and a vector: the BLAS call of ``@`` at half its cost.
_dot = np.dot

RATED_TORQUE_NM = 1.27
PEAK_TORQUE_NM = 3.8
TS_S = 250e-6


@dataclass(frozen=True)
class AxisConfig:
    """How the axis is emulated.

    Attributes
    ----------
    ts_s : cycle time, the SYNC period (s)
    substeps : integration sub-steps per cycle
    dead_time_s : dead time L of the torque path (s)
    max_torque_nm : torque limit (Nm); 0x6072 sets it in per mille of rated
    motor_counts_per_rev, arm_counts_per_rev : encoder resolutions
    """

    ts_s: float = TS_S
    substeps: int = 4
    dead_time_s: float = DEFAULT_DEAD_TIME_S
    max_torque_nm: float = PEAK_TORQUE_NM
    motor_counts_per_rev: int = MOTOR_COUNTS_PER_REV
    arm_counts_per_rev: int = ARM_COUNTS_PER_REV
    #: Integrate whole cycles in one step where that is exact (no friction,
    #: dead time of whole cycles); off = always sub-step.
    compose_substeps: bool = True

    def __post_init__(self) -> None:
        if self.ts_s <= 0 or self.substeps < 1:
            raise ValueError(f"bad cycle {self.ts_s} s / {self.substeps} sub-steps")


class Axis:
    """The physical side of the drive: torque in, encoder counts out.

    :meth:`cycle` integrates one cycle with the commanded torque held over it
    (after the limit and the dead time) and samples the encoders at its end.
    """

    def __init__(self, params: ArmParams, config: AxisConfig | None = None) -> None:
        self.config = config or AxisConfig()
        self.params = params
        self.max_torque_nm = self.config.max_torque_nm
        self.time_s = 0.0
        self.cycles = 0
        self._build(params, self.config, np.zeros(6))

    def _build(self, params: ArmParams, config: AxisConfig, x: np.ndarray) -> None:
        """Everything derived from the parameters and the config; state ``x`` kept."""
        dt = config.ts_s / config.substeps
        delay = DeadTime(config.dead_time_s, dt)
        arm = ThreeMassArm(params, dt, delay.split)
        motor_encoder = Encoder(config.motor_counts_per_rev)
        arm_encoder = Encoder(config.arm_counts_per_rev)
        arm.x = x.copy()
        # Fast path: without friction, and with a dead time of whole cycles,
        # the applied torque is constant over each cycle, so the sub-steps
        # compose into one exact ZOH step per cycle (same model, one product).
        cycles_delay = config.dead_time_s / config.ts_s
        whole = round(cycles_delay) if abs(cycles_delay - round(cycles_delay)) < 1e-9 else None
        fast = config.compose_substeps and params.coulomb_nm == 0.0 and whole is not None
        if fast:
            a, b = state_space(params)
            ad, bd = zoh(a, b, config.ts_s)
            # [x', 0] = M [x, tau] with M = [[Ad, Bd_tau], [0, 0]]: the product's result
            # is the next cycle's [x, tau] once that cycle's torque is written in, so a
            # cycle allocates nothing but the product (its first six rows give the same
            # bits as [Ad, Bd_tau] alone; tested).
            self._m = np.vstack([np.hstack([ad, bd[:, :1]]), np.zeros((1, 7))])
            self._z = np.zeros(7)
            self._x: np.ndarray | None = None  # the view of _z that arm.x is
            self._line = [0.0] * (whole or 0)
        self.params, self.config = params, config
        self._delay, self.arm, self._fast = delay, arm, fast
        #: :meth:`advance`'s maps over k friction-free sub-steps, by k.
        self._composed: dict[int, np.ndarray] = {}
        self.motor_encoder, self.arm_encoder = motor_encoder, arm_encoder
        self.tau_applied_nm = 0.0
        self.limited = False

    def reconfigure(self, params: ArmParams | None = None,
                    config: AxisConfig | None = None) -> None:
        """Change the plant or its emulation between two cycles.

        The mechanical state (angles, velocities), the time, the cycle count
        and the live torque limit :attr:`max_torque_nm` carry over; the torque
        path starts empty (no torque in the dead time), so call this only
        while the drive applies no torque.

        Raises
        ------
        ValueError
            If the new parameters are invalid (the axis is then unchanged).
        """
        self._build(params or self.params, config or self.config, self.arm.x)

    def cycle(self, tau_cmd_nm: float) -> None:
        """Integrate one cycle with ``tau_cmd_nm`` (Nm) commanded throughout."""
        tau = limit(tau_cmd_nm, self.max_torque_nm)
        self.limited = tau != tau_cmd_nm
        arm = self.arm
        if self._fast:
            line = self._line
            line.append(tau)
            rest = line.pop(0)
            z = self._z
            if arm.x is not self._x:
                z[:6] = arm.x  # the state was set from outside since the last cycle
            z[6] = rest
            self._z = z = _dot(self._m, z)
            arm.x = self._x = z[:6]
        else:
            delay = self._delay
            for _ in range(self.config.substeps):
                first, rest = delay.push(tau)
                arm.step(rest, first)
        self.tau_applied_nm = rest
        self.cycles += 1
        self.time_s = self.cycles * self.config.ts_s

    def advance(self, tau_cmd_nm: float, substeps: int) -> None:
        """Integrate ``substeps`` sub-steps (of ``ts_s / substeps`` s each) with
        ``tau_cmd_nm`` (Nm) commanded throughout: a cycle of any length.

        This is the wall-clock path (real time): the cycle lasts what the time
        between two SYNCs lasted, counted in the drive's own sub-steps, and
        the dead time runs in sub-steps too. :attr:`time_s` grows by the
        sub-steps integrated. An axis is stepped either by :meth:`cycle` or by
        this method, not both (their torque paths are kept apart).
        """
        if substeps < 0:
            raise ValueError(f"{substeps} sub-steps: must not be negative")
        tau = limit(tau_cmd_nm, self.max_torque_nm)
        self.limited = tau != tau_cmd_nm
        arm, delay = self.arm, self._delay
        # After the delay line has filled with this torque it is constant:
        # without friction the rest of a long cycle is one exact ZOH step.
        settle = delay.whole + 2
        loop = substeps if self.params.coulomb_nm != 0.0 else min(substeps, settle)
        rest = self.tau_applied_nm
        if loop and self.config.compose_substeps and self.params.coulomb_nm == 0.0:
            # Without friction the sub-steps are linear: one product over all of
            # them with the torques the dead time applies in each (a real-time
            # drive's SYNC: about 3 us instead of 4 us per sub-step).
            firsts, rests = [], []
            for _ in range(loop):
                first, rest = delay.push(tau)
                firsts.append(first)
                rests.append(rest)
            m = self._composed.get(loop)
            if m is None:
                m = self._composed[loop] = arm.composed(loop)
            arm.x = m @ np.array(arm.x.tolist() + rests + firsts)
        else:
            for _ in range(loop):
                first, rest = delay.push(tau)
                arm.step(rest, first)
        if loop < substeps:
            arm.x = arm.held(substeps - loop) @ np.append(arm.x, tau)
        self.tau_applied_nm = rest
        self.cycles += 1
        self.time_s += substeps * self.config.ts_s / self.config.substeps

    def counts(self) -> tuple[int, int]:
        """(:attr:`motor_counts`, :attr:`arm_counts`) in one call."""
        x = self.arm.x
        return self.motor_encoder.counts(x.item(0)), self.arm_encoder.counts(x.item(2))

    @property
    def motor_counts(self) -> int:
        """Motor encoder (0x6064), counts at the motor shaft."""
        return self.motor_encoder.counts(self.arm.theta_m)

    @property
    def arm_counts(self) -> int:
        """Arm encoder at the gear output (0x60E4:01), counts."""
        return self.arm_encoder.counts(self.arm.theta_a)

    @property
    def motor_velocity_rad_s(self) -> float:
        """True motor velocity (rad/s)."""
        return self.arm.x.item(1)


def per_mille_to_nm(value: int) -> float:
    """Torque in per mille of rated torque (0x6071, 0x6077) to Nm."""
    return value * RATED_TORQUE_NM / 1000.0


def nm_to_per_mille(tau_nm: float) -> int:
    """Torque (Nm) to per mille of rated torque, rounded, saturated to INTEGER16."""
    return max(-32768, min(32767, round(tau_nm * 1000.0 / RATED_TORQUE_NM)))


def rad_to_deg(angle_rad: float) -> float:
    """Radians to degrees."""
    return angle_rad * 180.0 / math.pi
