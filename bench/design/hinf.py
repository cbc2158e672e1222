"""Fixed-structure H-inf feedback of the cascade (section 3 of the H-inf paper).

The controller ``tau = K1 (r' - N theta_a) - K2 w_m`` (eqs 17-18, Figs 11-12)
is shaped through ``T_zw = [Ws S, Wt T, Wd1 Gd1, Wd2 Gd2]`` (eq 20) with the
weights of eqs (29), (32), (33), (34); the design goal is
``gamma = ||T_zw||_inf < 1``. Since ``z`` is a scalar,
``|T_zw(jw)|^2 = sum_i |W_i G_i(jw)|^2``.

Structure
---------
The paper obtained K1 and K2 as *stable 3rd-order* transfer functions with
MATLAB's non-smooth ``hinfstruct``. Here each is

    K(s) = k (s + zl)(s^2 + zq1 s + zq2) / ((s + pl)(s^2 + pq1 s + pq2))

with all seven numbers positive (they are optimized as logarithms). Positive
coefficients of a first- and a second-order factor make every pole stable,
and make K2's zeros stable too: the bench runs the cascade ``Cp = K1 / K2``,
``Cv = K2`` (eqs 35-36), whose ``Cp`` has K2's zeros as poles, so a
non-minimum-phase K2 would make the cascade internally unstable. All
controller poles and K2's zeros are kept below ``w_max`` (a quarter of the
Nyquist frequency by default) so that the Tustin controllers the bench runs
behave like the continuous ones.

Synthesis
---------
``||T_zw||_inf`` is minimized on a frequency grid that is dense around the
arm's modes: from seeded random starts, a smoothed maximum (log-sum-exp with
rising sharpness) is minimized by L-BFGS-B with analytic gradients, then the
true maximum by a trust-region sequential linear program, with the grid
refined at the peaks it missed. Closed-loop stability is a hard constraint
checked on the continuous loop with the bench's delay (Pade) and on the exact
sampled loop. Every reported gamma is re-evaluated on the closed loop, never
taken from the optimizer.

The problem has several local optima, and which one a start reaches depends
on rounding: the same seed on another BLAS kernel (``OPENBLAS_CORETYPE``)
can take Table 4's start to gamma 1.20 instead of 1.0098. So the starts are
followed by polish rounds, restarts from random perturbations of the best
controller so far, which bring the result back into the best basin found;
what repeats across machines is gamma (to a fraction of a percent), not the
coefficients.

Delay
-----
The design model is the three-mass arm with the bench's loop delay
(:class:`bench.design.loop.LoopTiming`: dead time, the SYNC cycle and the
zero-order hold on the torque; half a cycle more on the backward-difference
velocity). Without it the optimum pushes the velocity loop far beyond what
250 us sampling allows, and that controller is unstable on the bench.
"""

from __future__ import annotations

import math
import sys
import time
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from typing import Any

import control
import numpy as np
import scipy.linalg
import scipy.optimize
from scipy.special import logsumexp

from bench.design.discrete import DiscreteSS
from bench.design.loop import (
    LoopTiming,
    PlantResponse,
    analysis_grid,
    continuous_response,
    loop_functions,
    sampled_closed_loop,
    sampled_plant,
    spectral_radius,
)
from bench.design.models import three_mass_system
from drive_emulator.plant import ArmParams, Load, arm_params

Poly = tuple[float, ...]


# -- weights (eqs 29, 32-34) ----------------------------------------------------
@dataclass(frozen=True)
class Weights:
    """The four weighting functions as (numerator, denominator), highest power first."""

    ws: tuple[Poly, Poly]
    wt: tuple[Poly, Poly]
    wd1: tuple[Poly, Poly]
    wd2: tuple[Poly, Poly]

    def tf(self, name: str) -> control.TransferFunction:
        """One weight as a python-control transfer function."""
        num, den = getattr(self, name)
        return control.tf(list(num), list(den), name=name)

    def magnitudes_squared(self, w_rad_s: np.ndarray) -> np.ndarray:
        """``|W_i(jw)|^2`` for Ws, Wt, Wd1, Wd2 (rows)."""
        s = 1j * np.asarray(w_rad_s, float)
        rows = [np.abs(np.polyval(n, s) / np.polyval(d, s)) ** 2
                for n, d in (self.ws, self.wt, self.wd1, self.wd2)]
        return np.vstack(rows)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (for provenance)."""
        return {k: {"num": list(v[0]), "den": list(v[1])} for k, v in asdict(self).items()}


def paper_weights() -> Weights:
    """Eqs (29), (32), (33), (34) as printed."""
    two_pi = 2.0 * math.pi
    ws = ((0.32, 0.32 * two_pi * 2.0), (1.0, 0.001))
    lead_num = np.poly1d([90.0, 90.0 * two_pi * 20.0])
    lead_den = np.poly1d([1.0, two_pi * 2000.0])
    notch_num = np.poly1d([1.0, 240.5, 2988.0])
    notch_den = np.poly1d([1.0, 1.093, 2988.0])
    wt_num = (lead_num**4 * notch_num).coeffs
    wt_den = (lead_den**4 * notch_den).coeffs
    wd1 = ((5.0, 5.0 * two_pi * 0.5), (1.0, 0.0001))
    wd2 = ((5.0,), (1.0,))
    return Weights(ws, (tuple(map(float, wt_num)), tuple(map(float, wt_den))), wd1, wd2)


# -- the fixed structure -------------------------------------------------------
#: Parameters per transfer function (see :class:`Structure`).
NPAR = 7


def _sigmoid(u: float | np.ndarray) -> Any:
    return 0.5 * (1.0 + np.tanh(0.5 * u))


@dataclass(frozen=True)
class Structure:
    """The parametrization of K1 and K2 with their roots inside ``[w_min, w_max]``.

    Each transfer function is ``k (s + zl)(s^2 + a_z s + b_z) / ((s + pl)(s^2 + a_p s + b_p))``
    with parameters ``[log k, log zl, log b_z, u_z, log pl, log b_p, u_p]``.
    A quadratic ``s^2 + a s + b`` with ``b`` in ``[w_min^2, w_max^2]`` has its
    roots (complex or real) inside ``[w_min, w_max]`` in magnitude exactly when
    ``a <= a_max(b) = min(w_max + b / w_max, w_min + b / w_min)``, and a damping
    ratio of at least ``zeta_min`` when ``a >= a_min(b) = 2 zeta_min sqrt(b)``;
    ``a = a_min + (a_max - a_min) sigmoid(u)`` with ``u`` free. Box bounds on the
    parameters are then all the constraints on the controller there are, and
    every pole and zero is stable.

    Attributes
    ----------
    w_min_rad_s, w_max_rad_s : root magnitude bounds (rad/s)
    zeta_min : least damping ratio of the complex roots
    """

    w_min_rad_s: float
    w_max_rad_s: float
    zeta_min: float = 0.0

    def bounds(self) -> tuple[np.ndarray, np.ndarray]:
        """Lower and upper bounds of the 14 parameters."""
        l1, h1 = math.log(self.w_min_rad_s), math.log(self.w_max_rad_s)
        lo = [math.log(1e-6), l1, 2 * l1, -30.0, l1, 2 * l1, -30.0]
        hi = [math.log(1e4), h1, 2 * h1, 30.0, h1, 2 * h1, 30.0]
        return np.array(lo * 2), np.array(hi * 2)

    def _a(self, b: Any, u: Any) -> tuple[Any, Any, Any]:
        """``a(b, u)`` and its derivatives in ``log b`` and ``u``."""
        hi = self.w_max_rad_s + b / self.w_max_rad_s
        lo = self.w_min_rad_s + b / self.w_min_rad_s
        upper = hi <= lo
        a_max = np.where(upper, hi, lo)
        da_max = np.where(upper, b / self.w_max_rad_s, b / self.w_min_rad_s)
        a_min = 2.0 * self.zeta_min * np.sqrt(b)
        da_min = 0.5 * a_min
        sg = _sigmoid(u)
        a = a_min + (a_max - a_min) * sg
        return a, da_min + (da_max - da_min) * sg, (a_max - a_min) * sg * (1.0 - sg)

    def polynomials(self, theta: np.ndarray) -> tuple[Poly, Poly]:
        """Numerator and denominator of one transfer function (7 parameters)."""
        e = np.exp(theta)
        az = float(self._a(e[2], theta[3])[0])
        ap = float(self._a(e[5], theta[6])[0])
        num = e[0] * np.polymul([1.0, e[1]], [1.0, az, e[2]])
        den = np.polymul([1.0, e[4]], [1.0, ap, e[5]])
        return tuple(map(float, num)), tuple(map(float, den))

    def controller(self, theta: np.ndarray) -> HinfController:
        """K1, K2 from the 14 parameters (K1 first)."""
        n1, d1 = self.polynomials(theta[:NPAR])
        n2, d2 = self.polynomials(theta[NPAR:])
        return HinfController(n1, d1, n2, d2)

    def response(self, theta: np.ndarray, s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One transfer function at ``s`` and its derivatives in the 7 parameters."""
        e = np.exp(theta)
        az, daz_b, daz_u = self._a(e[2], theta[3])
        ap, dap_b, dap_u = self._a(e[5], theta[6])
        nl, nq = s + e[1], s * s + az * s + e[2]
        dl, dq = s + e[4], s * s + ap * s + e[5]
        k = e[0] * nl * nq / (dl * dq)
        dk = np.vstack([
            k,
            k * e[1] / nl,
            k * (e[2] + daz_b * s) / nq,
            k * daz_u * s / nq,
            -k * e[4] / dl,
            -k * (e[5] + dap_b * s) / dq,
            -k * dap_u * s / dq,
        ])
        return k, dk

    def encode(self, gain: float, zero: float, zeros_wn: float, zeros_zeta: float,
               pole: float, poles_wn: float, poles_zeta: float) -> list[float]:
        """Parameters of ``gain (s + zero)(s^2 + 2 zeta wn s + wn^2) / (...)``, clipped
        into the bounds."""
        lo, hi = self.bounds()
        out = []
        for x, wn, zeta in ((zero, zeros_wn, zeros_zeta), (pole, poles_wn, poles_zeta)):
            b = wn * wn
            a_min = float(self._a(b, -np.inf)[0])
            a_max = float(self._a(b, np.inf)[0])
            frac = min(max((2 * zeta * wn - a_min) / (a_max - a_min), 1e-9), 1 - 1e-9)
            out += [math.log(x), math.log(b), math.log(frac / (1 - frac))]
        theta = np.array([math.log(gain), *out])
        return list(np.clip(theta, lo[:NPAR] + 1e-9, hi[:NPAR] - 1e-9))


@dataclass(frozen=True)
class HinfController:
    """K1 and K2 as continuous transfer functions (Nm/rad and Nm s/rad).

    Attributes
    ----------
    k1_num, k1_den, k2_num, k2_den : coefficients, highest power first
    """

    k1_num: Poly
    k1_den: Poly
    k2_num: Poly
    k2_den: Poly

    def k1(self) -> control.TransferFunction:
        """K1(s): arm position error (rad, motor side) to torque (Nm)."""
        return control.tf(list(self.k1_num), list(self.k1_den), name="K1")

    def k2(self) -> control.TransferFunction:
        """K2(s): motor velocity (rad/s) to torque (Nm), with the sign of eq (18)."""
        return control.tf(list(self.k2_num), list(self.k2_den), name="K2")

    def response(self, w_rad_s: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """K1(jw), K2(jw)."""
        s = 1j * np.asarray(w_rad_s, float)
        return (np.polyval(self.k1_num, s) / np.polyval(self.k1_den, s),
                np.polyval(self.k2_num, s) / np.polyval(self.k2_den, s))

    def cascade(self) -> tuple[control.StateSpace, control.StateSpace]:
        """Continuous ``Cp = K1 / K2`` and ``Cv = K2`` (eqs 35-36).

        ``Cp`` is realized as K1 in series with the inverse of K2 (which is
        biproper, so its inverse is a state space of the same order): six
        states, no polynomial division. Both are balanced (diagonal scaling)
        because the companion form of poles from 1e-5 to 3e3 rad/s is
        badly conditioned.
        """
        k1 = _realize(self.k1_num, self.k1_den)
        k2 = _realize(self.k2_num, self.k2_den)
        a, b, c, d = (np.asarray(m, float) for m in (k2.A, k2.B, k2.C, k2.D))
        dinv = 1.0 / d[0, 0]
        k2_inv = control.ss(a - b @ c * dinv, b * dinv, -c * dinv, [[dinv]])
        cp = _scaled(control.series(k2_inv, k1))
        cv = _scaled(k2)
        return (control.ss(cp.A, cp.B, cp.C, cp.D, inputs=["e_pos"], outputs=["w_ref"], name="Cp"),
                control.ss(cv.A, cv.B, cv.C, cv.D, inputs=["e_vel"], outputs=["tau"], name="Cv"))

    def discrete(self, ts_s: float) -> tuple[DiscreteSS, DiscreteSS]:
        """Tustin ``Cp``, ``Cv`` for sample time ``ts_s`` (s), as the paper does."""
        cp, cv = self.cascade()
        return DiscreteSS.from_continuous(cp, ts_s), DiscreteSS.from_continuous(cv, ts_s)

    def poles(self) -> tuple[np.ndarray, np.ndarray]:
        """Poles of K1 and K2 (rad/s)."""
        return np.roots(self.k1_den), np.roots(self.k2_den)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return {"k1": {"num": list(self.k1_num), "den": list(self.k1_den)},
                "k2": {"num": list(self.k2_num), "den": list(self.k2_den)}}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> HinfController:
        """Inverse of :meth:`to_dict`."""
        return cls(tuple(map(float, data["k1"]["num"])), tuple(map(float, data["k1"]["den"])),
                   tuple(map(float, data["k2"]["num"])), tuple(map(float, data["k2"]["den"])))


def _scaled(sys: control.StateSpace) -> control.StateSpace:
    """The same system after a diagonal similarity that balances its state matrix."""
    a, b, c, d = (np.asarray(m, float) for m in (sys.A, sys.B, sys.C, sys.D))
    _, (scale, _) = scipy.linalg.matrix_balance(a, permute=False, separate=True)
    t, ti = np.diag(scale), np.diag(1.0 / scale)
    return control.ss(ti @ a @ t, ti @ b, c @ t, d, inputs=sys.input_labels,
                      outputs=sys.output_labels)


def _realize(num: Sequence[float], den: Sequence[float]) -> control.StateSpace:
    """Controllable canonical form of a proper SISO transfer function.

    python-control's own conversion returns a minimal realization, which
    would silently drop a nearly cancelling pole-zero pair and change the
    controller's order.
    """
    d = np.asarray(den, float)
    n = np.zeros(len(d))
    n[len(d) - len(num):] = num
    n, d = n / d[0], d / d[0]
    k = len(d) - 1
    a = np.zeros((k, k))
    a[:-1, 1:] = np.eye(k - 1)
    a[-1, :] = -d[:0:-1]
    b = np.zeros((k, 1))
    b[-1, 0] = 1.0
    c = (n[:0:-1] - n[0] * d[:0:-1]).reshape(1, k)
    return control.ss(a, b, c, [[n[0]]])


# -- the objective --------------------------------------------------------------
class _Objective:
    """The design criterion on a grid and its gradient in the parameters.

    Values are ``|T_zw(jw)|`` at every grid point and, with an input
    sensitivity bound ``M``, ``|S_u(jw)| / M`` after them, where
    ``S_u = 1 / (1 + K2 s Pm + K1 Pa)`` is the sensitivity at the plant input.
    """

    def __init__(self, structure: Structure, plant: PlantResponse, weights: Weights,
                 su_bound: float | None) -> None:
        self.structure = structure
        self.su_bound = su_bound
        self.set_grid(plant, weights)

    def set_grid(self, plant: PlantResponse, weights: Weights) -> None:
        self.plant = plant
        self.s = 1j * plant.w_rad_s
        self.w2 = weights.magnitudes_squared(plant.w_rad_s)
        self.pa2 = np.abs(plant.pa) ** 2

    def __call__(self, theta: np.ndarray, grad: bool = True) -> tuple[np.ndarray, np.ndarray]:
        k1, dk1 = self.structure.response(theta[:NPAR], self.s)
        k2, dk2 = self.structure.response(theta[NPAR:], self.s)
        wm, pa = self.plant.wm, self.plant.pa
        ws2, wt2, wd12, wd22 = self.w2
        inner = 1.0 + k2 * wm
        d = inner + k1 * pa
        num = (ws2 * np.abs(inner) ** 2 + wt2 * self.pa2 * np.abs(k1) ** 2
               + wd12 * self.pa2 + wd22 * self.pa2 * np.abs(k2) ** 2)
        den = np.abs(d) ** 2
        g = np.sqrt(num / den)
        su = 1.0 / np.sqrt(den) / self.su_bound if self.su_bound else None
        values = g if su is None else np.concatenate([g, su])
        if not grad:
            return values, np.empty(0)
        dnum1 = 2.0 * wt2 * self.pa2 * np.real(np.conj(k1) * dk1)
        dnum2 = 2.0 * np.real((ws2 * np.conj(inner) * wm + wd22 * self.pa2 * np.conj(k2)) * dk2)
        dden1 = 2.0 * np.real(np.conj(d) * pa * dk1)
        dden2 = 2.0 * np.real(np.conj(d) * wm * dk2)
        dden = np.vstack([dden1, dden2])
        dg = (np.vstack([dnum1, dnum2]) / den - num * dden / den**2) / (2 * g)
        if su is None:
            return values, dg.T
        # d(1/|D|) = -d(|D|^2) / (2 |D|^3)
        dsu = -0.5 * dden / den**1.5 / self.su_bound
        return values, np.hstack([dg, dsu]).T


def tzw_magnitude(controller: HinfController, plant: PlantResponse,
                  weights: Weights | None = None) -> np.ndarray:
    """``|T_zw(jw)|`` of eq (20) for a controller on a plant response."""
    k1, k2 = controller.response(plant.w_rad_s)
    lf = loop_functions(k1, k2, plant)
    w2 = (weights or paper_weights()).magnitudes_squared(plant.w_rad_s)
    return np.sqrt(w2[0] * np.abs(lf.s) ** 2 + w2[1] * np.abs(lf.t) ** 2
                   + w2[2] * np.abs(lf.gd1) ** 2 + w2[3] * np.abs(lf.gd2) ** 2)


def hinf_norm(controller: HinfController, p: ArmParams, timing: LoopTiming | None,
              weights: Weights | None = None) -> tuple[float, float]:
    """``||T_zw||_inf`` and the frequency of the peak (rad/s), delays exact.

    A dense sweep (every mode of the arm and of the controller resolved),
    then each local maximum refined by a bounded scalar search.
    """
    wts = weights or paper_weights()
    grid = _controller_grid(controller, analysis_grid(p, 1e5, points=8000))

    def mag(w: np.ndarray) -> np.ndarray:
        return tzw_magnitude(controller, continuous_response(p, w, timing), wts)

    return _refined_peak(mag, grid)


def input_sensitivity_peak(controller: HinfController, p: ArmParams,
                           timing: LoopTiming | None) -> tuple[float, float]:
    """``max |S_u(jw)|`` at the plant input and its frequency (rad/s), delays exact."""
    grid = _controller_grid(controller, analysis_grid(p, 1e5, points=8000))

    def mag(w: np.ndarray) -> np.ndarray:
        k1, k2 = controller.response(w)
        plant = continuous_response(p, w, timing)
        return np.asarray(np.abs(1.0 / (1.0 + k2 * plant.wm + k1 * plant.pa)))

    return _refined_peak(mag, grid)


def _refined_peak(mag: Any, grid: np.ndarray) -> tuple[float, float]:
    """Largest value of ``mag`` on ``grid``, each of the top local maxima refined."""
    g = mag(grid)
    best, w_best = float(g.max()), float(grid[int(g.argmax())])
    peaks = np.nonzero((g[1:-1] >= g[:-2]) & (g[1:-1] >= g[2:]))[0] + 1
    for i in peaks[np.argsort(g[peaks])[-8:]]:
        r = scipy.optimize.minimize_scalar(
            lambda x: -float(mag(np.array([math.exp(x)]))[0]),
            bounds=(math.log(grid[i - 1]), math.log(grid[i + 1])), method="bounded",
            options={"xatol": 1e-10})
        if -r.fun > best:
            best, w_best = float(-r.fun), math.exp(r.x)
    return best, w_best


def _controller_grid(controller: HinfController, grid: np.ndarray) -> np.ndarray:
    extra = []
    for roots in (np.roots(controller.k1_den), np.roots(controller.k2_den),
                  np.roots(controller.k1_num), np.roots(controller.k2_num)):
        for r in roots:
            f = abs(r)
            if 1e-6 < f < 1e5:
                # Points spaced by a fraction of the root's half-power bandwidth.
                half = max(abs(r.real), 1e-6 * f)
                extra.append(f + half * np.linspace(-20.0, 20.0, 201))
    return np.unique(np.concatenate([grid, *extra]) if extra else grid).clip(1e-7)


def closed_loop_tzw(controller: HinfController, p: ArmParams, timing: LoopTiming | None,
                    weights: Weights | None = None, pade_order: int = 4) -> control.StateSpace:
    """``T_zw`` as a state space (delays by Pade), inputs ds', dr', d1', d2', output z.

    The signals are those of Fig. 11: the output disturbance ``Ws ds'`` adds
    to the measured arm position, the reference ``r' = Wt dr'``, ``Wd1 d1'``
    adds to the torque and ``Wd2 d2'`` to the motor-velocity reference.
    """
    wts = weights or paper_weights()
    arm = _delayed_arm(p, timing, pade_order)
    k1 = _realize(controller.k1_num, controller.k1_den)
    k2 = _realize(controller.k2_num, controller.k2_den)
    blocks = [
        arm,
        control.ss(k1, inputs=["e"], outputs=["u1"], name="K1"),
        control.ss(k2, inputs=["ev"], outputs=["u2"], name="K2"),
        control.ss(wts.tf("ws"), inputs=["ds"], outputs=["dsw"], name="Ws"),
        control.ss(wts.tf("wt"), inputs=["dr"], outputs=["rp"], name="Wt"),
        control.ss(wts.tf("wd1"), inputs=["d1"], outputs=["d1w"], name="Wd1"),
        control.ss(wts.tf("wd2"), inputs=["d2"], outputs=["d2w"], name="Wd2"),
        control.summing_junction(["n_theta_a", "dsw"], "z"),
        control.summing_junction(["rp", "-z"], "e"),
        control.summing_junction(["d2w", "-w_m"], "ev"),
        control.summing_junction(["u1", "u2", "d1w"], "tau"),
    ]
    return control.interconnect(blocks, inplist=["ds", "dr", "d1", "d2"], outlist=["z"],
                                name="Tzw")


def _delayed_arm(p: ArmParams, timing: LoopTiming | None, order: int) -> control.StateSpace:
    """The arm with outputs ``w_m`` and ``n_theta_a``, delays as Pade approximants."""
    g = three_mass_system(p)
    arm = control.ss(g.A, g.B, g.C[1:3], np.zeros((2, 1)), inputs=["tau_in"],
                     outputs=["w0", "n_theta_a"], name="arm")
    if timing is None:
        blocks = [arm, control.ss([], [], [], [[1.0]], inputs=["tau"], outputs=["tau_in"]),
                  control.ss([], [], [], [[1.0]], inputs=["w0"], outputs=["w_m"])]
    else:
        d_in = control.ss(control.tf(*control.pade(timing.input_delay_s, order)),
                          inputs=["tau"], outputs=["tau_in"], name="delay")
        d_w = control.ss(control.tf(*control.pade(timing.velocity_delay_s, max(1, order // 2))),
                         inputs=["w0"], outputs=["w_m"], name="velocity_delay")
        blocks = [arm, d_in, d_w]
    return control.interconnect(blocks, inplist=["tau"], outlist=["w_m", "n_theta_a"],
                                inputs=["tau"], outputs=["w_m", "n_theta_a"], name="delayed_arm")


def continuous_abscissa(controller: HinfController, p: ArmParams,
                        timing: LoopTiming | None, pade_order: int = 3) -> float:
    """Largest real part of the closed-loop poles (rad/s), delays by Pade."""
    arm = _delayed_arm(p, timing, pade_order)
    return _abscissa(controller, np.asarray(arm.A), np.asarray(arm.B), np.asarray(arm.C))


def _abscissa(controller: HinfController, a: np.ndarray, b: np.ndarray, c: np.ndarray) -> float:
    k1 = _realize(controller.k1_num, controller.k1_den)
    k2 = _realize(controller.k2_num, controller.k2_den)
    a1, b1, c1, d1 = (np.asarray(m, float) for m in (k1.A, k1.B, k1.C, k1.D))
    a2, b2, c2, d2 = (np.asarray(m, float) for m in (k2.A, k2.B, k2.C, k2.D))
    cw, ca = c[0:1], c[1:2]
    # tau = K1 (-N theta_a) - K2 w_m
    acl = np.block([
        [a - b @ (d1 * ca + d2 * cw), b @ c1, -b @ c2],
        [-b1 @ ca, a1, np.zeros((a1.shape[0], a2.shape[0]))],
        [b2 @ cw, np.zeros((a2.shape[0], a1.shape[0])), a2],
    ])
    balanced, _ = scipy.linalg.matrix_balance(acl)
    return float(np.max(np.linalg.eigvals(balanced).real))


def sampled_spectral_radius(controller: HinfController, p: ArmParams,
                            timing: LoopTiming | None = None, afb_gain: float = 0.0) -> float:
    """Largest closed-loop pole magnitude of the bench's sampled loop (< 1: stable)."""
    t = timing or LoopTiming()
    cp, cv = controller.discrete(t.ts_s)
    return spectral_radius(sampled_closed_loop(cp, cv, afb_gain, p, t))


# -- synthesis -----------------------------------------------------------------
#: (Jl, K2) of the three loads of Table 3 and the other two corners of their box.
ROBUST_MODELS = (
    *((case.value[1], case.value[2]) for case in Load),
    (Load.KG10.value[1], Load.KG15.value[2]),
    (Load.KG15.value[1], Load.KG10.value[2]),
)


@dataclass(frozen=True)
class SynthesisOptions:
    """How the H-inf controller is synthesized.

    Attributes
    ----------
    load_kg : the nominal model's load (15 kg in the paper)
    timing : the loop delay in the design model; None designs on the
        delay-free arm (and gives a controller the bench cannot run)
    w_max_rad_s : bound on the controller's poles and K2's zeros (rad/s)
    w_min_rad_s : lower bound on the controller's poles (rad/s); keeps the
        near-integrators that Ws and Wd1 ask for away from s = 0
    zeta_min : least damping ratio of the controller's complex poles and
        zeros; without it the optimum puts an undamped resonator into K2
    input_sensitivity_db : bound on ``|S_u|`` at the plant input (dB) on the
        design model, minimized together with ``T_zw`` (the criterion is
        ``max(||T_zw||, ||S_u|| / M)``); None leaves only the paper's
        criterion, whose optimum has 1 dB of gain margin in the velocity loop
    robust_models : (Jl, K2) of the arms on which the closed loop must be
        stable (Table 3 and the corners of the (Jl, K2) box)
    starts : random starts
    seed : seed of the starts
    grid_points : log-spaced frequencies of the design grid (besides the
        points around the modes)
    polish_rounds : rounds of restarts from perturbations of the best
        controller so far, after the random starts
    polish_batch : restarts per round; the best of a round, if it improves,
        is the centre of the next
    polish_step : standard deviation of the perturbations (of the
        logarithmic parameters)
    """

    load_kg: float = 15.0
    timing: LoopTiming | None = field(default_factory=LoopTiming)
    w_max_rad_s: float = 2.0 * math.pi * 500.0
    w_min_rad_s: float = 1e-5
    zeta_min: float = 0.01
    input_sensitivity_db: float | None = 6.0
    robust_models: tuple[tuple[float, float], ...] = ROBUST_MODELS
    starts: int = 12
    seed: int = 0
    grid_points: int = 300
    polish_rounds: int = 2
    polish_batch: int = 4
    polish_step: float = 0.3

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form (for provenance)."""
        d = asdict(self)
        d["timing"] = asdict(self.timing) if self.timing else None
        d["robust_models"] = [list(m) for m in self.robust_models]
        return d


@dataclass(frozen=True)
class StartResult:
    """One start of the synthesis.

    Attributes
    ----------
    gamma : the criterion on the design grid where the start ended
    feasible : whether it ended stable on every model, sampled loop included
    seconds : wall time of the start (s)
    criterion : the criterion re-evaluated on the dense grid (inf if infeasible);
        the synthesis keeps the start with the least
    stage : "start" (a random start) or "polish" (a perturbation of the best)
    """

    gamma: float
    feasible: bool
    seconds: float
    criterion: float = math.inf
    stage: str = "start"


@dataclass(frozen=True)
class HinfResult:
    """A synthesized controller and its verification.

    Attributes
    ----------
    controller : K1, K2
    gamma : ||T_zw||_inf on the design model, re-evaluated (exact delays)
    gamma_hz : frequency of the peak (Hz)
    gamma_delay_free : the same controller on the delay-free model
    input_sensitivity_db : peak of ``|S_u|`` at the plant input, design model (dB)
    abscissa : largest closed-loop pole real part, design model with Pade delays (rad/s)
    sampled_radius : largest closed-loop pole magnitude of the bench's sampled
        loop, worst over the nominal and the robust models
    options : the synthesis options
    starts : per start
    """

    controller: HinfController
    gamma: float
    gamma_hz: float
    gamma_delay_free: float
    input_sensitivity_db: float
    abscissa: float
    sampled_radius: float
    options: SynthesisOptions
    starts: tuple[StartResult, ...]

    def provenance(self) -> dict[str, Any]:
        """What a controller file records about this design."""
        return {
            "method": "fixed-structure H-inf (K1, K2 stable 3rd order), seeded multi-start "
                      "L-BFGS-B + trust-region SLP on a refined frequency grid, then "
                      "restarts from perturbations of the best",
            "criterion": "||[Ws S, Wt T, Wd1 Gd1, Wd2 Gd2]||_inf < 1 (eq 20)",
            "weights": paper_weights().to_dict(),
            "model": {"plant": "three-mass arm, Table 2 / Table 3",
                      "load_kg": self.options.load_kg,
                      "delay": "dead time + SYNC cycle + ZOH half cycle on the torque, "
                               "half cycle more on the velocity" if self.options.timing
                      else "none"},
            "options": self.options.to_dict(),
            "gamma": self.gamma,
            "gamma_peak_hz": self.gamma_hz,
            "gamma_delay_free": self.gamma_delay_free,
            "input_sensitivity_peak_db": self.input_sensitivity_db,
            "closed_loop_abscissa_rad_s": self.abscissa,
            "sampled_spectral_radius": self.sampled_radius,
            "starts": [asdict(s) for s in self.starts],
            "k1_k2": self.controller.to_dict(),
        }


class _Problem:
    """The synthesis problem on one grid: objective, feasibility, bounds."""

    def __init__(self, opts: SynthesisOptions, weights: Weights) -> None:
        self.opts = opts
        self.weights = weights
        self.structure = Structure(opts.w_min_rad_s, opts.w_max_rad_s, opts.zeta_min)
        self.p = arm_params(Load.from_kg(opts.load_kg))
        self.grid = analysis_grid(self.p, 1e5, opts.grid_points)
        bound = (10.0 ** (opts.input_sensitivity_db / 20.0)
                 if opts.input_sensitivity_db is not None else None)
        self.objective = _Objective(self.structure,
                                    continuous_response(self.p, self.grid, opts.timing),
                                    weights, bound)
        self._arms = []
        for jl, k2 in ((self.p.jl_kgm2, self.p.k2_nm_per_rad), *opts.robust_models):
            arm = _delayed_arm(arm_params(Load.KG15, jl_kgm2=jl, k2_nm_per_rad=k2),
                               opts.timing, 3)
            self._arms.append((np.asarray(arm.A), np.asarray(arm.B), np.asarray(arm.C)))
        self.lo, self.hi = self.structure.bounds()

    def add_frequencies(self, w: Sequence[float] | np.ndarray) -> None:
        self.grid = np.unique(np.concatenate([self.grid, np.asarray(w, float)]))
        self.objective.set_grid(continuous_response(self.p, self.grid, self.opts.timing),
                                self.weights)

    def feasible(self, theta: np.ndarray) -> bool:
        """Closed loop stable on every model (the speed bounds hold by construction)."""
        c = self.structure.controller(theta)
        return all(_abscissa(c, *arm) < 0.0 for arm in self._arms)

    def criterion(self, controller: HinfController) -> tuple[float, float]:
        """The true criterion value (dense grid, refined peaks) and its frequency."""
        gamma, w_gamma = hinf_norm(controller, self.p, self.opts.timing, self.weights)
        bound = self.objective.su_bound
        if bound is None:
            return gamma, w_gamma
        su, w_su = input_sensitivity_peak(controller, self.p, self.opts.timing)
        return (gamma, w_gamma) if gamma >= su / bound else (su / bound, w_su)


def _initial(rng: np.random.Generator, first: bool, structure: Structure) -> np.ndarray:
    """A P-PI-like start: K2 = Kvp (1 + 1/(Tvi s)), K1 = Kpp K2, with a roll-off.

    The first start is Table 4 itself, with a near-integrator for the
    integrator and a cancelling quadratic pair at half of ``w_max`` that the
    optimizer is free to pull apart. The others draw the gains, integral time
    and roll-off log-uniformly around it. Where Wt's notch asks for a small T
    (the anti-resonance of the arm, 8.7 Hz at 15 kg), the optimum has either a
    lightly damped resonance in K2 or a notch in K1; local search rarely finds
    either from far away, so a third of the starts begin with each.
    """
    w_min, w_max = structure.w_min_rad_s, structure.w_max_rad_s
    if first:
        kpp, kvp, tvi, w_roll, zeta = 25.1327, 0.0391, 0.03, 0.5 * w_max, 0.7
    else:
        kpp = math.exp(rng.uniform(math.log(10.0), math.log(100.0)))
        kvp = math.exp(rng.uniform(math.log(0.02), math.log(0.5)))
        tvi = math.exp(rng.uniform(math.log(0.005), math.log(0.1)))
        w_roll = math.exp(rng.uniform(math.log(300.0), math.log(w_max)))
        zeta = rng.uniform(0.3, 1.0)
    integrator = 1.5 * w_min
    k1_zeros = k1_poles = k2_poles = (w_roll, zeta)
    family = 0 if first else int(rng.integers(3))
    if family == 1:
        k2_poles = (rng.uniform(30.0, 100.0), math.exp(rng.uniform(math.log(0.01), math.log(0.5))))
    elif family == 2:
        w_notch = rng.uniform(30.0, 100.0)
        k1_zeros = (w_notch, math.exp(rng.uniform(math.log(0.005), math.log(0.1))))
        k1_poles = (w_notch * rng.uniform(1.0, 2.0), rng.uniform(0.3, 1.0))
    k1 = structure.encode(kpp * kvp, 1 / tvi, *k1_zeros, integrator, *k1_poles)
    k2 = structure.encode(kvp, 1 / tvi, k2_poles[0], 0.5, integrator, *k2_poles)
    theta = np.array(k1 + k2)
    if not first:
        theta = theta + rng.normal(0.0, 0.3, theta.size)
    lo, hi = structure.bounds()
    return np.clip(theta, lo + 1e-6, hi - 1e-6)


#: Sharpness of the log-sum-exp stages: from a random start, and from a
#: perturbation of a good controller (which should stay near it).
SHARPNESS = (5.0, 20.0, 80.0, 300.0, 1000.0, 3000.0, 10000.0)
POLISH_SHARPNESS = (300.0, 1000.0, 3000.0, 10000.0)


def _smooth_stage(prob: _Problem, theta: np.ndarray,
                  sharpness: Sequence[float] = SHARPNESS) -> np.ndarray:
    """Minimize a log-sum-exp of the grid values with rising sharpness."""
    bounds = list(zip(prob.lo, prob.hi, strict=True))
    for sharp in sharpness:
        def f(x: np.ndarray, sharp: float = sharp) -> tuple[float, np.ndarray]:
            if not prob.feasible(x):
                # A wall: L-BFGS-B's line search backs off from it.
                return 1e6, np.zeros_like(x)
            g, jac = prob.objective(x)
            lse = float(logsumexp(sharp * g))
            return lse / sharp, np.exp(sharp * g - lse) @ jac

        r = scipy.optimize.minimize(f, theta, jac=True, method="L-BFGS-B", bounds=bounds,
                                    options={"maxiter": 3000, "maxfun": 6000})
        if prob.feasible(r.x):
            theta = r.x
    return theta


def _slp_stage(prob: _Problem, theta: np.ndarray,
               iterations: int = 300) -> tuple[np.ndarray, float]:
    """Minimize the grid maximum: trust-region sequential linear programming.

    Each step solves ``min t`` subject to ``g_i + J_i d <= t`` on the points
    near the peaks (:func:`_active`) and ``|d|_inf <= radius``; the step is
    taken if the true maximum drops by a fair share of the predicted amount
    and the loop stays feasible.
    """
    radius = 0.5
    g, jac = prob.objective(theta)
    f = float(g.max())
    n = theta.size
    for _ in range(iterations):
        act = _active(g, f)
        a_ub = np.hstack([jac[act], -np.ones((act.size, 1))])
        bnds = [(max(-radius, prob.lo[i] - theta[i]), min(radius, prob.hi[i] - theta[i]))
                for i in range(n)] + [(None, None)]
        r = scipy.optimize.linprog(np.r_[np.zeros(n), 1.0], A_ub=a_ub, b_ub=-g[act],
                                   bounds=bnds, method="highs")
        if r.status != 0:
            break
        step = r.x[:n]
        predicted = f - r.x[-1]
        if predicted < 1e-9 * f:
            break
        trial = theta + step
        g_new, jac_new = prob.objective(trial)
        f_new = float(g_new.max())
        ratio = (f - f_new) / predicted
        if ratio > 0.01 and np.isfinite(f_new) and prob.feasible(trial):
            theta, g, jac, f = trial, g_new, jac_new, f_new
            if ratio > 0.75:
                radius = min(2.0 * radius, 2.0)
        else:
            radius *= 0.3
            if radius < 1e-7:
                break
    return theta, f


def _active(g: np.ndarray, f: float) -> np.ndarray:
    """Grid points that may become the maximum within one step: those within
    5 % of it, and a few neighbours of every local maximum above 70 %."""
    near = g > 0.95 * f
    peaks = np.nonzero((g[1:-1] >= g[:-2]) & (g[1:-1] >= g[2:]) & (g[1:-1] > 0.7 * f))[0] + 1
    for k in range(-3, 4):
        near[np.clip(peaks + k, 0, g.size - 1)] = True
    return np.nonzero(near)[0]


def _one_start(prob: _Problem, theta: np.ndarray,
               sharpness: Sequence[float] = SHARPNESS) -> tuple[np.ndarray, float]:
    theta = _smooth_stage(prob, theta, sharpness)
    theta, f = _slp_stage(prob, theta, 100)
    # Grid refinement: peaks between grid points go into the grid.
    for _ in range(4):
        true_value, w_peak = prob.criterion(prob.structure.controller(theta))
        if true_value <= f * (1 + 1e-4):
            break
        prob.add_frequencies(w_peak * (1 + np.linspace(-2e-3, 2e-3, 21)))
        theta, f = _slp_stage(prob, theta, 50)
    return theta, f


#: What one start returns: parameters, grid criterion, feasible, seconds, true criterion.
Outcome = tuple[np.ndarray, float, bool, float, float]


def _run_start(opts: SynthesisOptions, weights: Weights, theta: np.ndarray,
               sharpness: Sequence[float] = SHARPNESS) -> Outcome:
    """One start on a fresh problem (so that starts do not depend on each other).

    The start is judged by the criterion on the dense grid, not by the value
    on its own design grid: two starts' grids differ where they were refined.
    """
    t0 = time.perf_counter()
    prob = _Problem(opts, weights)
    theta, gamma = _one_start(prob, theta, sharpness)
    ok = prob.feasible(theta)
    if ok and opts.timing is not None:
        ok = _worst_sampled_radius(prob.structure.controller(theta), opts) < 1.0
    value = prob.criterion(prob.structure.controller(theta))[0] if ok else math.inf
    return theta, float(gamma), bool(ok), time.perf_counter() - t0, float(value)


def _worst_sampled_radius(controller: HinfController, opts: SynthesisOptions) -> float:
    """The sampled loop's spectral radius, worst over the nominal and robust models."""
    nominal = arm_params(Load.from_kg(opts.load_kg))
    models = [nominal] + [arm_params(Load.KG15, jl_kgm2=jl, k2_nm_per_rad=k2)
                          for jl, k2 in opts.robust_models]
    return max(sampled_spectral_radius(controller, p, opts.timing or LoopTiming())
               for p in models)


def synthesize(opts: SynthesisOptions | None = None, progress: bool = True,
               weights: Weights | None = None, jobs: int = 1) -> HinfResult:
    """Synthesize K1, K2 (seeded).

    Random starts, then rounds of restarts from perturbations of the best
    controller so far (basin hopping). Which local optimum one start reaches
    depends on rounding (the BLAS kernels of the CPU change the path), so no
    single start is trusted: the polish rounds bring a start that stopped in
    a poorer basin back to the best one, and the result's gamma, not its
    coefficients, is what repeats across machines.

    Parameters
    ----------
    opts : synthesis options
    progress : show a tqdm progress bar over the starts (on stderr)
    weights : the weights; the paper's by default
    jobs : starts run in parallel in this many processes; the result does
        not depend on it (the starts of each stage are drawn before they run,
        from the seed)

    Raises
    ------
    RuntimeError
        If no start ends in a controller whose sampled bench loop is stable.
    """
    from concurrent.futures import Executor, ProcessPoolExecutor

    from tqdm import tqdm

    opts = opts or SynthesisOptions()
    wts = weights or paper_weights()
    rng = np.random.default_rng(opts.seed)
    prob = _Problem(opts, wts)
    thetas = []
    for i in range(opts.starts):
        theta = _initial(rng, i == 0, prob.structure)
        tries = 0
        while not prob.feasible(theta) and tries < 50:
            theta, tries = _initial(rng, False, prob.structure), tries + 1
        thetas.append(theta)
    total = opts.starts + opts.polish_rounds * opts.polish_batch
    # No tqdm object at all without progress: even a disabled one may start
    # tqdm's monitor thread, which outlives the call.
    bar = tqdm(total=total, desc="H-inf starts", unit="start", file=sys.stderr,
               dynamic_ncols=True) if progress else None
    outcomes: list[tuple[Outcome, str]] = []
    best: Outcome | None = None

    def run(pool: Executor | None, starts: list[np.ndarray], sharpness: Sequence[float],
            stage: str) -> None:
        nonlocal best
        if pool is not None:
            futures = [pool.submit(_run_start, opts, wts, th, sharpness) for th in starts]
            results = (f.result() for f in futures)
        else:
            results = (_run_start(opts, wts, th, sharpness) for th in starts)
        for outcome in results:
            outcomes.append((outcome, stage))
            # Strictly less: of equal values the earlier start wins, so the
            # order of the starts (not of their completion) decides ties.
            if outcome[2] and (best is None or outcome[4] < best[4]):
                best = outcome
            if bar is not None:
                bar.update(1)
                bar.set_postfix(best=f"{best[4]:.4f}" if best else "-")

    def stages(pool: Executor | None) -> None:
        run(pool, thetas, SHARPNESS, "start")
        polish_rng = np.random.default_rng([opts.seed, 1])
        for _ in range(opts.polish_rounds):
            if best is None:
                break
            center = best[0]
            trials = [np.clip(center + polish_rng.normal(0.0, opts.polish_step, center.size),
                              prob.lo + 1e-6, prob.hi - 1e-6)
                      for _ in range(opts.polish_batch)]
            run(pool, [th for th in trials if prob.feasible(th)], POLISH_SHARPNESS, "polish")

    try:
        if jobs > 1:
            with ProcessPoolExecutor(max_workers=jobs) as pool:
                stages(pool)
        else:
            stages(None)
    finally:
        if bar is not None:
            bar.close()
    if best is None:
        raise RuntimeError("no start gave a controller whose sampled loop is stable")
    controller = prob.structure.controller(best[0])
    gamma, w_peak = hinf_norm(controller, prob.p, opts.timing, wts)
    return HinfResult(
        controller=controller,
        gamma=gamma,
        gamma_hz=w_peak / (2 * math.pi),
        gamma_delay_free=hinf_norm(controller, prob.p, None, wts)[0],
        input_sensitivity_db=20.0 * math.log10(
            input_sensitivity_peak(controller, prob.p, opts.timing)[0]),
        abscissa=continuous_abscissa(controller, prob.p, opts.timing),
        sampled_radius=_worst_sampled_radius(controller, opts),
        options=opts,
        starts=tuple(StartResult(o[1], o[2], o[3], o[4], stage) for o, stage in outcomes),
    )


# -- full-order comparison -------------------------------------------------------
@dataclass(frozen=True)
class FullOrderResult:
    """One full-order ``control.hinfsyn`` attempt and what the closed loop says.

    Attributes
    ----------
    control_weight : (eps, w1, w2) of the control weight ``eps w2 (s + w1) / (s + w2)``
    gamma_returned : gamma that hinfsyn returned (NaN if it failed)
    gamma_verified : ||T_zw||_inf of the z row, recomputed on the closed loop
    order : controller order
    max_pole_real : largest real part of the controller's poles (rad/s)
    fastest_pole_rad_s : largest controller pole magnitude (rad/s)
    sampled_radius : largest pole magnitude of the bench's sampled loop with
        the Tustin controller (NaN if not computed)
    error : why hinfsyn failed, if it did
    """

    control_weight: tuple[float, float, float]
    gamma_returned: float
    gamma_verified: float
    order: int
    max_pole_real: float
    fastest_pole_rad_s: float
    sampled_radius: float
    error: str = ""


#: Control weights tried by :func:`full_order`. The problem of eq (20) has no
#: penalty on the torque (D12 = 0), which hinfsyn cannot handle; a weight that
#: is small at low frequency keeps it from fighting Wd1's near-integrator.
FULL_ORDER_WEIGHTS = ((1e-6, 1.0, 1e3), (1e-5, 0.1, 1e3), (1e-4, 0.01, 1e3), (1e-3, 0.01, 2e3))


def full_order(p: ArmParams | None = None, weights: Weights | None = None,
               timing: LoopTiming | None = None,
               control_weights: Sequence[tuple[float, float, float]] = FULL_ORDER_WEIGHTS,
               ) -> list[FullOrderResult]:
    """Full-order ``control.hinfsyn`` on the delay-free generalized plant, verified.

    The generalized plant is that of Fig. 12 plus the control weight, with
    its state matrix balanced. Every returned controller is closed around
    the plant again and its norm recomputed; the Tustin controller is also
    closed around the bench's sampled loop.
    """
    p = p or arm_params()
    wts = weights or paper_weights()
    t = timing or LoopTiming()
    arm = _delayed_arm(p, None, 0)
    out: list[FullOrderResult] = []
    for cw in control_weights:
        eps, w1, w2 = cw
        blocks = [
            arm,
            control.ss(wts.tf("ws"), inputs=["ds"], outputs=["dsw"]),
            control.ss(wts.tf("wt"), inputs=["dr"], outputs=["rp"]),
            control.ss(wts.tf("wd1"), inputs=["d1"], outputs=["d1w"]),
            control.ss(wts.tf("wd2"), inputs=["d2"], outputs=["d2w"]),
            control.ss(control.tf([eps * w2, eps * w2 * w1], [1.0, w2]),
                       inputs=["u"], outputs=["zu"]),
            control.summing_junction(["n_theta_a", "dsw"], "z"),
            control.summing_junction(["rp", "-z"], "e"),
            control.summing_junction(["w_m", "-d2w"], "wm"),
            control.summing_junction(["u", "d1w"], "tau"),
        ]
        gp = control.interconnect(blocks, inplist=["ds", "dr", "d1", "d2", "u"],
                                  outlist=["z", "zu", "e", "wm"])
        gp = _scaled(gp)
        try:
            k, _, gam, _ = control.hinfsyn(gp, 2, 1)
        except Exception as err:  # slycot raises its own error types
            out.append(FullOrderResult(cw, math.nan, math.nan, 0, math.nan, math.nan, math.nan,
                                       error=str(err).splitlines()[0]))
            continue
        cl = gp.lft(k, nu=1, ny=2)
        z_row = control.ss(cl.A, cl.B, cl.C[:1], cl.D[:1])
        poles = control.poles(k)
        stable = bool(np.max(control.poles(cl).real) < 0)
        verified = float(control.norm(z_row, "inf")) if stable else math.inf
        out.append(FullOrderResult(
            cw, float(gam), verified, int(k.nstates), float(np.max(poles.real)),
            float(np.max(np.abs(poles))), _sampled_radius_full(k, p, t)))
    return out


def _sampled_radius_full(k: control.StateSpace, p: ArmParams, t: LoopTiming) -> float:
    """The bench loop with a 2-input controller u = K [e, w_m - 0] (Tustin)."""
    kd = control.c2d(control.ss(k.A, k.B, k.C, k.D), t.ts_s, method="tustin")
    arm = sampled_plant(p, t)
    ts = t.ts_s
    vel = control.ss([[0.0]], [[1.0]], [[-1.0 / ts]], [[1.0 / ts]], ts,
                     inputs=["theta_m"], outputs=["w_m"])
    ctrl = control.ss(kd.A, kd.B, kd.C, kd.D, ts, inputs=["e", "wm"], outputs=["u"])
    neg = control.summing_junction(["-n_theta_a"], "e", dt=ts)
    wm = control.summing_junction(["w_m"], "wm", dt=ts)
    tau = control.summing_junction(["u", "d"], "tau", dt=ts)
    loop = control.interconnect([arm, vel, ctrl, neg, wm, tau], inplist=["d"], outlist=["tau"])
    return spectral_radius(loop)

