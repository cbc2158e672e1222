"""The vertical two-link arm with DC motors of the H2 paper (eqs 1-7).

Model
-----
Two revolute joints in a vertical plane, point masses ``m1`` at the elbow and
``m2`` at the gripper, angles ``q`` measured from the arm hanging straight
down (so ``q = 0`` is the stable equilibrium)::

    T = J(q) q'' + V(q, q') q' + G(q) + F(q')                       (1)
    J = [[l1^2 (m1+m2) + m2 l2^2 + 2 m2 l1 l2 c2 + J1 n1^2,  m2 l2^2 + m2 l1 l2 c2],
         [m2 l2^2 + m2 l1 l2 c2,                             m2 l2^2 + J2 n2^2]]  (2)
    V = m2 l1 l2 s2 [[-2 q2', -q2'], [q1', 0]]                        (3)
    G = [(m1+m2) g l1 s1 + m2 g l2 s12,  m2 g l2 s12]                (4)
    F = [v1 q1' + C1 sign(q1'),  v2 q2' + C2 sign(q2')]               (5)

Each joint is driven by a DC motor through a gear of ratio ``n`` (joint torque
``T_i = n_i Kt_i I_i`` with ``Kt = Ke``, the motor at ``n_i q_i'``), fed by an
amplifier ("variator") of gain ``Kv`` and time constant ``Tv``::

    L_i I_i'   = U_mi - R_i I_i - n_i Ke_i q_i'                       (7)
    Tv_i U_mi' = Kv_i U_ci - U_mi

States ``x = [q1, q1', q2, q2', I1, I2, U_m1, U_m2]`` (rad, rad/s, A, V;
eq 6), inputs the command voltages ``U_c`` (V), clamped to the amplifier's
limit (the paper: 100 V).

Integration
-----------
Classical RK4 over sub-steps of the cycle with the command held. The
electrical part is the stiff one (poles at ``-R/L`` and ``-1/Tv``, far faster
than the arm); the sub-step is chosen so that ``h * max(R/L, 1/Tv) <= 0.5``
whatever the parameter file says (more sub-steps than configured if needed),
which keeps RK4 well inside its stability region and its local error below
1e-6 of the electrical transient per step. ``tests/test_two_link.py`` checks it
against scipy's implicit Radau at tight tolerances. Coulomb friction uses
``sign`` (zero at rest) and is held per sub-step; the paper neglects friction
in its simulations, and so does the default parameter file.
"""

from __future__ import annotations

import math
import tomllib
from dataclasses import dataclass, replace
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from protocols.errors import ConfigError

STATE_NAMES = ("q1", "w1", "q2", "w2", "i1", "i2", "um1", "um2")
INPUT_NAMES = ("uc1", "uc2")
#: The bundled parameter file.
DEFAULT_FILE = "two_link.toml"
#: ``h * fastest electrical rate`` the integrator keeps below.
STIFF_STEP = 0.5


@dataclass(frozen=True)
class Joint:
    """One joint: its link, motor, gear and amplifier.

    Attributes
    ----------
    length_m : link length (m), to the point mass
    mass_kg : point mass at the link's end (kg)
    viscous_nms_per_rad : joint viscous friction v (Nm s/rad)
    coulomb_nm : joint Coulomb friction C (Nm)
    inertia_kgm2 : rotor inertia J (kg m^2)
    gear_ratio : n (motor turns per joint turn)
    resistance_ohm, inductance_h : armature R (ohm), L (H)
    emf_v_s_per_rad : back-EMF constant Ke = torque constant Kt (V s/rad = Nm/A)
    amp_gain : amplifier gain Kv (V/V)
    amp_time_constant_s : amplifier time constant Tv (s)
    limit_v : command voltage limit (V)
    """

    length_m: float
    mass_kg: float
    viscous_nms_per_rad: float
    coulomb_nm: float
    inertia_kgm2: float
    gear_ratio: float
    resistance_ohm: float
    inductance_h: float
    emf_v_s_per_rad: float
    amp_gain: float
    amp_time_constant_s: float
    limit_v: float

    def __post_init__(self) -> None:
        positive = ("length_m", "mass_kg", "inertia_kgm2", "gear_ratio", "resistance_ohm",
                    "inductance_h", "emf_v_s_per_rad", "amp_gain", "amp_time_constant_s",
                    "limit_v")
        for name in positive:
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value > 0):
                raise ValueError(f"{name} must be a positive number, not {value!r}")
        for name in ("viscous_nms_per_rad", "coulomb_nm"):
            value = getattr(self, name)
            if not (isinstance(value, int | float) and math.isfinite(value) and value >= 0):
                raise ValueError(f"{name} must be a number >= 0, not {value!r}")

    @property
    def torque_per_amp(self) -> float:
        """Joint torque per armature ampere, ``n Kt`` (Nm/A)."""
        return self.gear_ratio * self.emf_v_s_per_rad

    @property
    def fastest_rate_per_s(self) -> float:
        """The fastest electrical rate, ``max(R/L, 1/Tv)`` (1/s)."""
        return max(self.resistance_ohm / self.inductance_h, 1.0 / self.amp_time_constant_s)


@dataclass(frozen=True)
class TwoLinkParams:
    """The whole arm: two joints and gravity (m/s^2); ``source`` names the file."""

    joint1: Joint
    joint2: Joint
    gravity_m_s2: float = 9.81
    source: str = ""

    @property
    def joints(self) -> tuple[Joint, Joint]:
        """(joint 1, joint 2)."""
        return self.joint1, self.joint2

    def with_m2(self, mass_kg: float) -> TwoLinkParams:
        """The same arm with another gripper mass ``m2`` (kg)."""
        return replace(self, joint2=replace(self.joint2, mass_kg=mass_kg))

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (for provenance)."""
        from dataclasses import asdict

        return asdict(self)


_SECTIONS = {
    "link": {"length_m": "length_m", "mass_kg": "mass_kg",
             "viscous_nms_per_rad": "viscous_nms_per_rad", "coulomb_nm": "coulomb_nm"},
    "motor": {"inertia_kgm2": "inertia_kgm2", "gear_ratio": "gear_ratio",
              "resistance_ohm": "resistance_ohm", "inductance_h": "inductance_h",
              "emf_v_s_per_rad": "emf_v_s_per_rad"},
    "amplifier": {"gain": "amp_gain", "time_constant_s": "amp_time_constant_s",
                  "limit_v": "limit_v"},
}


def params_from_dict(data: dict[str, Any], source: str = "") -> TwoLinkParams:
    """Parameters from the parsed TOML (see ``drive_emulator/data/two_link.toml``).

    Raises
    ------
    ConfigError
        A section or key is missing, unknown, or a value is out of range; the
        message names the key.
    """
    known = {f"{s}{i}" for s in _SECTIONS for i in (1, 2)} | {"environment"}
    unknown = sorted(set(data) - known)
    if unknown:
        raise ConfigError(f"{source}: unknown section [{unknown[0]}]")
    joints = []
    for i in (1, 2):
        kwargs: dict[str, Any] = {}
        for section, keys in _SECTIONS.items():
            table = data.get(f"{section}{i}")
            if not isinstance(table, dict):
                raise ConfigError(f"{source}: missing section [{section}{i}]")
            extra = sorted(set(table) - set(keys))
            if extra:
                raise ConfigError(f"{source}: unknown key {section}{i}.{extra[0]}")
            for key, field_name in keys.items():
                if key not in table:
                    raise ConfigError(f"{source}: missing key {section}{i}.{key}")
                kwargs[field_name] = table[key]
        try:
            joints.append(Joint(**kwargs))
        except ValueError as err:
            raise ConfigError(f"{source}: joint {i}: {err}") from err
    env = data.get("environment", {})
    g = env.get("gravity_m_s2", 9.81) if isinstance(env, dict) else None
    if not isinstance(g, int | float) or not math.isfinite(g) or g < 0:
        raise ConfigError(f"{source}: environment.gravity_m_s2 must be a number >= 0")
    return TwoLinkParams(joints[0], joints[1], float(g), source)


def load_params(path: Path | None = None) -> TwoLinkParams:
    """Read a parameter file (TOML); ``None``: the bundled default.

    Raises
    ------
    ConfigError
        Unreadable file or bad content.
    """
    try:
        if path is None:
            text = resources.files("drive_emulator").joinpath("data", DEFAULT_FILE).read_text()
            source = f"drive_emulator/data/{DEFAULT_FILE}"
        else:
            text = Path(path).read_text()
            source = str(path)
        data = tomllib.loads(text)
    except (OSError, UnicodeDecodeError) as err:
        raise ConfigError(f"cannot read two-link parameter file {path}: {err}") from err
    except tomllib.TOMLDecodeError as err:
        raise ConfigError(f"{path}: not TOML: {err}") from err
    return params_from_dict(data, source)


def derivative(x: list[float] | np.ndarray, uc: tuple[float, float],
               p: TwoLinkParams) -> list[float]:
    """``dx/dt`` of the eight states (eqs 1-7) for command voltages ``uc`` (V, not clamped)."""
    q1, w1, q2, w2, i1, i2, um1, um2 = (float(v) for v in x)
    a, b = p.joint1, p.joint2
    g = p.gravity_m_s2
    l1, l2, m1, m2 = a.length_m, b.length_m, a.mass_kg, b.mass_kg
    c2, s2 = math.cos(q2), math.sin(q2)
    s1, s12 = math.sin(q1), math.sin(q1 + q2)
    h = m2 * l1 * l2
    j11 = l1 * l1 * (m1 + m2) + m2 * l2 * l2 + 2.0 * h * c2 + a.inertia_kgm2 * a.gear_ratio ** 2
    j12 = m2 * l2 * l2 + h * c2
    j22 = m2 * l2 * l2 + b.inertia_kgm2 * b.gear_ratio ** 2
    # V(q, q') q' with V = h s2 [[-2 w2, -w2], [w1, 0]].
    v1 = h * s2 * (-2.0 * w2 * w1 - w2 * w2)
    v2 = h * s2 * w1 * w1
    g2 = m2 * g * l2 * s12
    g1 = (m1 + m2) * g * l1 * s1 + g2
    f1 = a.viscous_nms_per_rad * w1 + a.coulomb_nm * _sign(w1)
    f2 = b.viscous_nms_per_rad * w2 + b.coulomb_nm * _sign(w2)
    t1 = a.torque_per_amp * i1 - v1 - g1 - f1
    t2 = b.torque_per_amp * i2 - v2 - g2 - f2
    det = j11 * j22 - j12 * j12
    dw1 = (j22 * t1 - j12 * t2) / det
    dw2 = (j11 * t2 - j12 * t1) / det
    di1 = (um1 - a.resistance_ohm * i1 - a.gear_ratio * a.emf_v_s_per_rad * w1) / a.inductance_h
    di2 = (um2 - b.resistance_ohm * i2 - b.gear_ratio * b.emf_v_s_per_rad * w2) / b.inductance_h
    dum1 = (a.amp_gain * uc[0] - um1) / a.amp_time_constant_s
    dum2 = (b.amp_gain * uc[1] - um2) / b.amp_time_constant_s
    return [w1, dw1, w2, dw2, di1, di2, dum1, dum2]


def _sign(v: float) -> float:
    return 1.0 if v > 0 else -1.0 if v < 0 else 0.0


def equilibrium(p: TwoLinkParams, q_rad: tuple[float, float] = (0.0, 0.0)) -> tuple[
        np.ndarray, np.ndarray]:
    """The state and command that hold the arm still at ``q_rad`` (rad): (x0, uc0 in V)."""
    a, b = p.joint1, p.joint2
    g = p.gravity_m_s2
    q1, q2 = q_rad
    g2 = b.mass_kg * g * b.length_m * math.sin(q1 + q2)
    g1 = (a.mass_kg + b.mass_kg) * g * a.length_m * math.sin(q1) + g2
    i = (g1 / a.torque_per_amp, g2 / b.torque_per_amp)
    um = (a.resistance_ohm * i[0], b.resistance_ohm * i[1])
    uc = np.array([um[0] / a.amp_gain, um[1] / b.amp_gain])
    return np.array([q1, 0.0, q2, 0.0, i[0], i[1], um[0], um[1]]), uc


def linearize(p: TwoLinkParams, q_rad: tuple[float, float] = (0.0, 0.0)) -> tuple[
        np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """The analytic linearization at rest at ``q_rad`` (friction left out, as the paper does).

    At rest the Coriolis / centrifugal terms and the ``dJ/dq q''`` terms
    vanish to first order, so ``d q'' = J(q)^-1 (n Kt dI - dG/dq dq - v dq')``.

    Returns
    -------
    (A, B, C, D)
        8 states (:data:`STATE_NAMES`), inputs the command voltages (V),
        outputs the joint angles (rad).
    """
    a, b = p.joint1, p.joint2
    g = p.gravity_m_s2
    l1, l2, m1, m2 = a.length_m, b.length_m, a.mass_kg, b.mass_kg
    q1, q2 = q_rad
    c2, c1, c12 = math.cos(q2), math.cos(q1), math.cos(q1 + q2)
    h = m2 * l1 * l2
    jm = np.array([
        [l1 * l1 * (m1 + m2) + m2 * l2 * l2 + 2 * h * c2 + a.inertia_kgm2 * a.gear_ratio ** 2,
         m2 * l2 * l2 + h * c2],
        [m2 * l2 * l2 + h * c2, m2 * l2 * l2 + b.inertia_kgm2 * b.gear_ratio ** 2]])
    dg = np.array([[(m1 + m2) * g * l1 * c1 + m2 * g * l2 * c12, m2 * g * l2 * c12],
                   [m2 * g * l2 * c12, m2 * g * l2 * c12]])
    jinv = np.linalg.inv(jm)
    A = np.zeros((8, 8))
    A[0, 1] = A[2, 3] = 1.0
    acc = (1, 3)
    pos, vel, cur = (0, 2), (1, 3), (4, 5)
    for r in range(2):
        for k in range(2):
            A[acc[r], pos[k]] = -(jinv[r] @ dg[:, k])
            A[acc[r], vel[k]] = -jinv[r, k] * p.joints[k].viscous_nms_per_rad
            A[acc[r], cur[k]] = jinv[r, k] * p.joints[k].torque_per_amp
    B = np.zeros((8, 2))
    for k, j in enumerate(p.joints):
        A[4 + k, 6 + k] = 1.0 / j.inductance_h
        A[4 + k, 4 + k] = -j.resistance_ohm / j.inductance_h
        A[4 + k, vel[k]] = -j.gear_ratio * j.emf_v_s_per_rad / j.inductance_h
        A[6 + k, 6 + k] = -1.0 / j.amp_time_constant_s
        B[6 + k, k] = j.amp_gain / j.amp_time_constant_s
    C = np.zeros((2, 8))
    C[0, 0] = C[1, 2] = 1.0
    return A, B, C, np.zeros((2, 2))


def substeps_for(p: TwoLinkParams, ts_s: float, at_least: int = 1) -> int:
    """RK4 sub-steps per cycle of ``ts_s`` (s): ``at_least``, more if the electrical part needs."""
    rate = max(j.fastest_rate_per_s for j in p.joints)
    return max(at_least, math.ceil(ts_s * rate / STIFF_STEP))


class TwoLinkArm:
    """The coupled plant, stepped one cycle at a time with the commands held.

    Parameters
    ----------
    params : TwoLinkParams
    ts_s : cycle time (s)
    substeps : RK4 sub-steps per cycle, at least (see :func:`substeps_for`)
    x0 : initial state (default: at rest hanging down, no current)
    """

    def __init__(self, params: TwoLinkParams, ts_s: float, substeps: int = 1,
                 x0: np.ndarray | None = None) -> None:
        if ts_s <= 0 or substeps < 1:
            raise ValueError(f"bad cycle {ts_s} s / {substeps} sub-steps")
        self.ts_s = ts_s
        self._min_substeps = substeps
        self.x = [0.0] * 8 if x0 is None else [float(v) for v in x0]
        self.cycles = 0
        self.time_s = 0.0
        self.uc_applied = (0.0, 0.0)
        self.limited = (False, False)
        self.set_params(params)

    def set_params(self, params: TwoLinkParams) -> None:
        """Change the arm between two cycles (e.g. the gripper picks a load); state kept."""
        self.params = params
        self.substeps = substeps_for(params, self.ts_s, self._min_substeps)
        self._h = self.ts_s / self.substeps

    def clamp(self, uc: tuple[float, float]) -> tuple[float, float]:
        """The command voltages after the amplifiers' limits (V)."""
        out = []
        for v, j in zip(uc, self.params.joints, strict=True):
            out.append(max(-j.limit_v, min(j.limit_v, v)))
        return out[0], out[1]

    def cycle(self, uc: tuple[float, float]) -> None:
        """Integrate one cycle with the command voltages ``uc`` (V) held throughout."""
        u = self.clamp(uc)
        self.limited = (u[0] != uc[0], u[1] != uc[1])
        self.uc_applied = u
        p, h = self.params, self._h
        x = self.x
        for _ in range(self.substeps):
            k1 = derivative(x, u, p)
            k2 = derivative([xi + 0.5 * h * ki for xi, ki in zip(x, k1, strict=True)], u, p)
            k3 = derivative([xi + 0.5 * h * ki for xi, ki in zip(x, k2, strict=True)], u, p)
            k4 = derivative([xi + h * ki for xi, ki in zip(x, k3, strict=True)], u, p)
            x = [xi + h / 6.0 * (a + 2.0 * b + 2.0 * c + d)
                 for xi, a, b, c, d in zip(x, k1, k2, k3, k4, strict=True)]
        self.x = x
        self.cycles += 1
        self.time_s = self.cycles * self.ts_s

    def joint_torque_nm(self, joint: int) -> float:
        """Motor torque at the joint, ``n Kt I`` (Nm), joint 0 or 1."""
        return self.params.joints[joint].torque_per_amp * self.x[4 + joint]
