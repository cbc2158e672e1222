"""The three-mass flexible arm of the H-inf paper (Fig. 2, Fig. 3, Tables 2-3).

Derivation from Fig. 3
----------------------
A motor (inertia ``Jm``) drives a strain-wave gear of ratio ``N`` whose
flexspline is a torsional spring ``K1`` between the motor angle referred to the
output, ``theta_m / N``, and the gear output angle ``theta_a`` (inertia
``Ja``). The flexible link is a second spring ``K2`` between ``theta_a`` and the
load at the arm tip, ``theta_l`` (inertia ``Jl``). Each mass has viscous
damping to ground (``Dm``, ``Da``, ``Dl``); this is the form for which the
paper's reduced two-mass model (eqs 7-10) follows when ``K1 -> inf``. The
motor also sees the nonlinear friction ``f`` (here Coulomb), and the torque
``tau`` reaches the motor after the dead time ``e^{-Ls}`` (see
:mod:`drive_emulator.actuator`)::

    Jm * dwm/dt = tau - f - Dm*wm - (K1/N) * (theta_m/N - theta_a)
    Ja * dwa/dt = K1 * (theta_m/N - theta_a) - Da*wa - K2 * (theta_a - theta_l)
    Jl * dwl/dt = K2 * (theta_a - theta_l) - Dl*wl

States ``x = [theta_m, w_m, theta_a, w_a, theta_l, w_l]`` (rad, rad/s; motor
angle at the motor shaft, the other two at the gear output), inputs
``u = [tau, f]`` (Nm at the motor shaft; ``f`` opposes motion), outputs are the
states.

Integration
-----------
The linear part is integrated exactly: zero-order-hold discretization
(matrix exponential) over sub-steps of ``Ts / substeps``. Coulomb friction is
held over each sub-step; since the motor velocity at the end of a sub-step is
affine in the friction torque, the friction is chosen per sub-step so that it
never reverses the velocity (stiction holds the motor when the driving torque
is below the Coulomb level), which keeps the model stable at any step size.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import Enum

import numpy as np
import scipy.linalg

STATE_NAMES = ("theta_m", "w_m", "theta_a", "w_a", "theta_l", "w_l")
INPUT_NAMES = ("tau", "f")


@dataclass(frozen=True)
class ArmParams:
    """Physical parameters of the three-mass arm (Table 2 nominal values).

    Attributes
    ----------
    n : gear ratio (-)
    k1_nm_per_rad : gearing stiffness K1 (Nm/rad, output side)
    k2_nm_per_rad : link stiffness K2 (Nm/rad)
    jm_kgm2, ja_kgm2, jl_kgm2 : inertias of motor, gear output, load (kg m^2)
    dm_nms_per_rad, da_nms_per_rad, dl_nms_per_rad : viscous damping (Nm s/rad)
    coulomb_nm : motor-side Coulomb friction (Nm); not in the paper, see README
    """

    n: float = 50.0
    k1_nm_per_rad: float = 40000.0
    k2_nm_per_rad: float = 6200.0
    jm_kgm2: float = 1.04e-4
    ja_kgm2: float = 0.65
    jl_kgm2: float = 2.1
    dm_nms_per_rad: float = 1.4e-4
    da_nms_per_rad: float = 5.0
    dl_nms_per_rad: float = 3.0
    coulomb_nm: float = 0.0


class Load(Enum):
    """The load cases of Table 3: tip mass and the (Jl, K2) they give."""

    KG15 = (15.0, 2.1, 6200.0)
    KG12_5 = (12.5, 1.64, 8250.0)
    KG10 = (10.0, 1.47, 13650.0)

    @property
    def kg(self) -> float:
        """Tip load mass (kg)."""
        return self.value[0]

    @classmethod
    def from_kg(cls, kg: float) -> Load:
        """The load case for a tip mass of 15, 12.5 or 10 kg."""
        for case in cls:
            if math.isclose(case.kg, kg):
                return case
        raise ValueError(f"no load case for {kg} kg (choose 15, 12.5 or 10)")


def arm_params(load: Load = Load.KG15, **overrides: float) -> ArmParams:
    """Table 2 parameters with Jl and K2 of a Table 3 load case."""
    _, jl, k2 = load.value
    return replace(ArmParams(jl_kgm2=jl, k2_nm_per_rad=k2), **overrides)


def state_space(p: ArmParams) -> tuple[np.ndarray, np.ndarray]:
    """Continuous-time (A, B) of the linear part; C = I, D = 0.

    Returns
    -------
    A : (6, 6) array
    B : (6, 2) array, columns ``tau`` and ``f``
    """
    n, k1, k2 = p.n, p.k1_nm_per_rad, p.k2_nm_per_rad
    jm, ja, jl = p.jm_kgm2, p.ja_kgm2, p.jl_kgm2
    dm, da, dl = p.dm_nms_per_rad, p.da_nms_per_rad, p.dl_nms_per_rad
    a = np.zeros((6, 6))
    a[0, 1] = a[2, 3] = a[4, 5] = 1.0
    a[1, :] = [-k1 / (n * n * jm), -dm / jm, k1 / (n * jm), 0.0, 0.0, 0.0]
    a[3, :] = [k1 / (n * ja), 0.0, -(k1 + k2) / ja, -da / ja, k2 / ja, 0.0]
    a[5, :] = [0.0, 0.0, k2 / jl, 0.0, -k2 / jl, -dl / jl]
    b = np.zeros((6, 2))
    b[1, 0] = 1.0 / jm
    b[1, 1] = -1.0 / jm
    return a, b


def zoh(a: np.ndarray, b: np.ndarray, dt_s: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretization over ``dt_s`` seconds."""
    nx, nu = b.shape
    m = np.zeros((nx + nu, nx + nu))
    m[:nx, :nx] = a * dt_s
    m[:nx, nx:] = b * dt_s
    e = scipy.linalg.expm(m)
    return e[:nx, :nx], e[:nx, nx:]


class ThreeMassArm:
    """The arm, integrated in sub-steps with the motor torque held.

    Parameters
    ----------
    params : ArmParams
    dt_s : float
        Sub-step length (s).
    split : float
        Fraction in [0, 1) of the sub-step after which the applied torque
        changes (a dead time that is no whole number of sub-steps). With
        ``split > 0``, :meth:`step` takes the torque before and after it.
    """

    def __init__(self, params: ArmParams, dt_s: float, split: float = 0.0) -> None:
        if dt_s <= 0:
            raise ValueError(f"sub-step {dt_s} s must be positive")
        if not 0.0 <= split < 1.0:
            raise ValueError(f"split {split} outside [0, 1)")
        self.params = params
        self.dt_s = dt_s
        self.split = split
        a, b = state_space(params)
        self._ad, bd = zoh(a, b, dt_s)
        self._b_tau = bd[:, 0].copy()
        self._b_f = bd[:, 1].copy()
        self._b_tau_first = np.zeros(6)
        if split > 0.0:
            _, b1 = zoh(a, b, split * dt_s)
            a2, b2 = zoh(a, b, (1.0 - split) * dt_s)
            self._b_tau_first = a2 @ b1[:, 0]
            self._b_tau = b2[:, 0].copy()
        self.x = np.zeros(6)

    def step(self, tau_nm: float, tau_first_nm: float = 0.0) -> None:
        """Advance one sub-step.

        Parameters
        ----------
        tau_nm : float
            Motor torque held over the sub-step (Nm), or over its part after
            ``split`` when a split is set.
        tau_first_nm : float
            Torque over the first ``split`` of the sub-step (Nm).
        """
        x = self._ad @ self.x + self._b_tau * tau_nm
        if self.split > 0.0:
            x += self._b_tau_first * tau_first_nm
        fc = self.params.coulomb_nm
        if fc > 0.0:
            f = self._friction(float(x[1]), fc)
            x += self._b_f * f
            if f != 0.0 and abs(f) < fc:
                x[1] = 0.0  # stiction holds the motor
        self.x = x

    def composed(self, steps: int) -> np.ndarray:
        """The 6 x (6 + 2 steps) map from ``[x, tau_1..tau_k, first_1..first_k]`` to
        the state after ``steps`` sub-steps of :meth:`step` without friction, the
        torques (and first parts, with a split) of each sub-step given."""
        powers = [np.eye(6)]
        for _ in range(steps):
            powers.append(self._ad @ powers[-1])
        # Sub-step i's input reaches the end through Ad^(k-1-i).
        taus = [powers[steps - 1 - i] @ self._b_tau for i in range(steps)]
        firsts = [powers[steps - 1 - i] @ self._b_tau_first for i in range(steps)]
        return np.column_stack([powers[steps], *taus, *firsts])

    def held(self, steps: int) -> np.ndarray:
        """The 6x7 map from ``[x, tau]`` to the state after ``steps`` sub-steps
        with the torque ``tau`` held throughout and no friction (exact ZOH)."""
        m = np.eye(7)
        m[:6, :6] = self._ad
        m[:6, 6] = self._b_tau + self._b_tau_first
        return np.linalg.matrix_power(m, steps)[:6]

    def _friction(self, w_free: float, fc: float) -> float:
        """Friction torque for this sub-step (Nm, positive opposes positive w).

        ``w_free`` is the end-of-step motor velocity without friction; with a
        friction torque ``f`` held, it becomes ``w_free - g * f`` with
        ``g = -b_f[1] > 0``.
        """
        g = -float(self._b_f[1])
        w0 = float(self.x[1])
        direction = w0 if w0 != 0.0 else w_free
        if direction == 0.0:
            return 0.0
        f = math.copysign(fc, direction)
        if (w_free - g * f) * direction < 0.0:
            # Friction alone would reverse the motion: it stops it instead.
            f = max(-fc, min(fc, w_free / g))
        return f

    @property
    def theta_m(self) -> float:
        """Motor angle at the motor shaft (rad)."""
        return self.x.item(0)

    @property
    def theta_a(self) -> float:
        """Gear output angle (rad)."""
        return self.x.item(2)

    @property
    def theta_l(self) -> float:
        """Load (arm tip) angle (rad)."""
        return self.x.item(4)


def natural_frequencies(p: ArmParams) -> tuple[float, float]:
    """Undamped resonance frequencies of the free arm from the model (rad/s).

    Eigenvalues of ``M^-1 K`` of the mechanical system (the rigid-body mode at
    zero is dropped), computed numerically from the state matrices.
    """
    a, _ = state_space(replace(p, dm_nms_per_rad=0.0, da_nms_per_rad=0.0, dl_nms_per_rad=0.0))
    stiffness = -a[1::2, 0::2]
    w2 = np.sort(np.linalg.eigvals(stiffness).real)
    return float(math.sqrt(w2[1])), float(math.sqrt(w2[2]))
