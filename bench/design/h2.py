"""Reduced-order H2 (LQG-form) MIMO controller of the two-link arm (the H2 paper, sections 2-5).

Steps
-----
1. Linearize the 8th-order arm (eqs 1-7) at rest at the operating point
   ``q_op`` (default ``q = 0``, hanging down: the stable equilibrium the
   paper uses); friction left out, as the paper does.
2. Balanced realization by the square-root method (Gramians from Lyapunov
   equations, eq 19) and the Hankel singular values (eq 21).
3. Balanced residualization to ``order`` states (eqs 25-26): the DC gain is
   kept exactly; truncation (eq 23) is computed beside it for comparison.
4. The generalized plant of Fig. 4 (eqs 10-14): ``w = r``, ``z = [W1 e, W2 u]``,
   the controller sees ``e = r - q`` and gives the command voltages ``u``, with
   ``W1 = w1 / (s + eps) I`` and ``W2 = w2 I`` (eq 30).
5. The H2 controller of eq 15: the control and filter Riccati equations
   (scipy), ``u = -Kc x_hat``, a Kalman filter with gain ``Kf``; order =
   plant order + 2 (4 for the 2-state model), 2x2.
6. Discretization at the bench's cycle time.
7. The reference filter (the second degree of freedom), see below.

The integrator in W1
--------------------
With ``W1 = w1/s`` the generalized plant has an uncontrollable-by-``u``,
undetectable-by-nothing mode at ``s = 0`` on the imaginary axis, and the filter
Riccati equation has no stabilizing solution (``[A - jwI, B1; C2, D21]`` loses
rank at ``w = 0``). The pole is moved to ``-eps`` (default 1e-3 rad/s,
a time constant of 17 min, far beyond any run). :func:`design` re-designs with
``eps / 10`` and reports how little the closed loop changes
(``eps_check`` in the provenance).

The reference filter
--------------------
On the design model the loop ``q = T r`` has no overshoot: the balanced
residualization turns the arm's neglected lags (the mechanical poles near
-74 and -94 rad/s, the electrical ones beyond) into a feedthrough with
right-half-plane transmission zeros (near +69 and +85 rad/s), and the
cheap-control H2 loop puts its poles on their mirror images, on the real
axis. Around the full 8th-order model the same controller gives two pole
pairs of damping ratio 0.71 instead (the integral-of-error weight with a
small control weight: the Butterworth pattern) and a 4-5 % overshoot, which
no ``W2`` changes (1e-2 to 1e4: 3.9-4.8 %). The feedback loop, the paper's,
is left as it is (its H2 norm, stability margins and load rejection with
it); the reference enters it through ``F``: per joint a critically damped
double lag ``sigma^2 / (s + sigma)^2``, unit DC gain, ZOH, with ``-sigma`` the
real part of the slowest oscillatory pole pair of the bench's sampled loop
(1 ms, one-cycle delay) around the full model. The sampled loop's pairs are
less damped than the continuous ones (0.62-0.64); a single lag at ``-sigma``
still overshoots by 0.9 % there, the double lag by under 0.2 %.
``H2Options(reference_filter=False)`` leaves it out.

Discretization
--------------
The H2 controller has filter poles near ``-1e6`` rad/s (the tiny control
weight makes it an almost static inverse of the plant at high frequency),
three decades beyond the Nyquist rate of a 1 ms cycle. Tustin would map them
next to ``z = -1`` (a sign-alternating mode); the zero-order-hold equivalent
maps them next to ``z = 0`` and keeps the slow dynamics (integrators, plant
model) exact at the samples. So the controller is discretized by ZOH, and the
sampled closed loop with the bench's one-cycle compute delay is checked for
stability on the full 8th-order model (``sampled_radius``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import control
import numpy as np
import scipy.linalg

from bench.design.discrete import DiscreteSS
from drive_emulator.two_link import TwoLinkParams, linearize, load_params

#: The bench's cycle time for the two-link arm (s): see docs/two-link.md, "Bus".
TWO_LINK_TS_S = 1e-3


@dataclass(frozen=True)
class H2Options:
    """What the design depends on.

    Attributes
    ----------
    q_op_deg : operating point of the linearization (deg, joint 1 and 2)
    order : states kept by the balanced reduction
    w1_gain : W1 numerator (eq 30: 1e6)
    w1_eps : W1 pole at ``-eps`` (rad/s), see the module docstring
    w2_gain : W2 (eq 30: 1e-2)
    ts_s : cycle time of the discrete controller (s)
    reference_filter : add the reference filter (module docstring)
    """

    q_op_deg: tuple[float, float] = (0.0, 0.0)
    order: int = 2
    w1_gain: float = 1e6
    w1_eps: float = 1e-3
    w2_gain: float = 1e-2
    ts_s: float = TWO_LINK_TS_S
    reference_filter: bool = True

    def __post_init__(self) -> None:
        if not 1 <= self.order <= 8:
            raise ValueError(f"reduced order {self.order} outside 1..8")
        if min(self.w1_gain, self.w1_eps, self.w2_gain, self.ts_s) <= 0:
            raise ValueError("weights, eps and the cycle time must be positive")


def linear_model(params: TwoLinkParams, q_op_rad: tuple[float, float] = (0.0, 0.0)
                 ) -> control.StateSpace:
    """The 8th-order linearization (inputs: command voltages in V; outputs: angles in rad)."""
    a, b, c, d = linearize(params, q_op_rad)
    return control.ss(a, b, c, d)


@dataclass(frozen=True)
class Balanced:
    """A balanced realization: ``x_b = T x``; Gramians both ``diag(hsv)``."""

    sys: control.StateSpace
    t: np.ndarray
    t_inv: np.ndarray
    hsv: np.ndarray


def balance(sys: control.StateSpace) -> Balanced:
    """Square-root balancing of a stable system.

    Raises
    ------
    ValueError
        If the system is not asymptotically stable or not minimal (a Gramian
        is singular).
    """
    a, b, c = (np.asarray(m, float) for m in (sys.A, sys.B, sys.C))
    if np.max(np.linalg.eigvals(a).real) >= 0:
        raise ValueError("balanced realization needs an asymptotically stable system")
    # The states differ by orders of magnitude in how visible they are
    # (currents vs angles): a diagonal scaling that equalizes the Gramians'
    # diagonals first keeps the small Hankel singular values above rounding.
    wc = scipy.linalg.solve_continuous_lyapunov(a, -b @ b.T)
    wo = scipy.linalg.solve_continuous_lyapunov(a.T, -c.T @ c)
    scale = (np.abs(np.diag(wc)) / np.maximum(np.abs(np.diag(wo)), 1e-300)) ** 0.25
    a, b, c = a * (1 / scale)[:, None] * scale[None, :], b / scale[:, None], c * scale[None, :]
    wc = scipy.linalg.solve_continuous_lyapunov(a, -b @ b.T)
    wo = scipy.linalg.solve_continuous_lyapunov(a.T, -c.T @ c)
    # Square-root factors from the eigendecomposition: Cholesky fails on the
    # rounding-level negative eigenvalues of these badly scaled Gramians.
    lc, lo = _factor(wc), _factor(wo)
    u, s, vt = np.linalg.svd(lo.T @ lc)
    if s[-1] <= s[0] * 1e-14:
        raise ValueError("a Hankel singular value is zero: the realization is not minimal")
    root = np.diag(s ** -0.5)
    # x_scaled = x / scale, x_b = T_s x_scaled.
    t = root @ u.T @ lo.T / scale[None, :]
    t_inv = scale[:, None] * (lc @ vt.T @ root)
    a, b, c = (np.asarray(m, float) for m in (sys.A, sys.B, sys.C))
    bal = control.ss(t @ a @ t_inv, t @ b, c @ t_inv, np.asarray(sys.D, float))
    return Balanced(bal, t, t_inv, s)


def _factor(w: np.ndarray) -> np.ndarray:
    """``L`` with ``L L' = w`` for a symmetric positive semidefinite ``w``."""
    lam, v = np.linalg.eigh((w + w.T) / 2)
    return v * np.sqrt(np.clip(lam, 0.0, None))


def residualize(sys: control.StateSpace, k: int) -> control.StateSpace:
    """Keep the first ``k`` states, set the others' derivatives to zero (eqs 25-26)."""
    a, b, c, d = (np.asarray(m, float) for m in (sys.A, sys.B, sys.C, sys.D))
    a11, a12, a21, a22 = a[:k, :k], a[:k, k:], a[k:, :k], a[k:, k:]
    b1, b2, c1, c2 = b[:k], b[k:], c[:, :k], c[:, k:]
    x21 = np.linalg.solve(a22, a21)
    x2b = np.linalg.solve(a22, b2)
    return control.ss(a11 - a12 @ x21, b1 - a12 @ x2b, c1 - c2 @ x21, d - c2 @ x2b)


def truncate(sys: control.StateSpace, k: int) -> control.StateSpace:
    """Keep the first ``k`` states and drop the others (eq 23)."""
    a, b, c, d = (np.asarray(m, float) for m in (sys.A, sys.B, sys.C, sys.D))
    return control.ss(a[:k, :k], b[:k], c[:, :k], d)


@dataclass(frozen=True)
class GeneralizedPlant:
    """Eq 14: ``x' = A x + B1 w + B2 u``, ``z = C1 x + D12 u``, ``y = C2 x + D21 w + D22 u``."""

    a: np.ndarray
    b1: np.ndarray
    b2: np.ndarray
    c1: np.ndarray
    d12: np.ndarray
    c2: np.ndarray
    d21: np.ndarray
    d22: np.ndarray

    def system(self) -> control.StateSpace:
        """The whole plant, inputs ``[w, u]``, outputs ``[z, y]`` (D11 = 0)."""
        nz, nw = self.c1.shape[0], self.b1.shape[1]
        b = np.hstack([self.b1, self.b2])
        c = np.vstack([self.c1, self.c2])
        d = np.block([[np.zeros((nz, nw)), self.d12], [self.d21, self.d22]])
        return control.ss(self.a, b, c, d)


def generalized_plant(g: control.StateSpace, w1_gain: float, w1_eps: float,
                      w2_gain: float) -> GeneralizedPlant:
    """Fig. 4 around ``g``: states ``[x_g, x_W1]``, ``W1 = w1/(s+eps) I``, ``W2 = w2 I``."""
    ag, bg, cg, dg = (np.asarray(m, float) for m in (g.A, g.B, g.C, g.D))
    n, ny, nu = ag.shape[0], cg.shape[0], bg.shape[1]
    eye, zeros = np.eye(ny), np.zeros
    # W1 state: x_w' = -eps x_w + e, e = r - (Cg x_g + Dg u); z1 = w1 x_w.
    a = np.block([[ag, zeros((n, ny))], [-cg, -w1_eps * eye]])
    b1 = np.vstack([zeros((n, ny)), eye])
    b2 = np.vstack([bg, -dg])
    c1 = np.block([[zeros((ny, n)), w1_gain * eye], [zeros((nu, n)), zeros((nu, ny))]])
    d12 = np.vstack([zeros((ny, nu)), w2_gain * np.eye(nu)])
    c2 = np.hstack([-cg, zeros((ny, ny))])
    return GeneralizedPlant(a, b1, b2, c1, d12, c2, eye.copy(), -dg)


@dataclass(frozen=True)
class H2Controller:
    """Eq 15: the controller from ``y = e`` to ``u``, and the Riccati solutions."""

    k: control.StateSpace
    x: np.ndarray
    y: np.ndarray
    kc: np.ndarray
    kf: np.ndarray
    norm: float  # the optimal ||T_zw||_2 from the Riccati solutions


def h2_controller(p: GeneralizedPlant) -> H2Controller:
    """The H2-optimal controller (LQG form, eq 15).

    Raises
    ------
    ValueError
        If a Riccati equation has no stabilizing solution (e.g. a pure
        integrator in W1).
    """
    r = p.d12.T @ p.d12
    v = p.d21 @ p.d21.T
    try:
        x = scipy.linalg.solve_continuous_are(p.a, p.b2, p.c1.T @ p.c1, r, s=p.c1.T @ p.d12)
        y = scipy.linalg.solve_continuous_are(p.a.T, p.c2.T, p.b1 @ p.b1.T, v,
                                              s=p.b1 @ p.d21.T)
    except (np.linalg.LinAlgError, ValueError) as err:
        raise ValueError(f"no stabilizing Riccati solution: {err}") from err
    kc = np.linalg.solve(r, p.b2.T @ x + p.d12.T @ p.c1)
    kf = (y @ p.c2.T + p.b1 @ p.d21.T) @ np.linalg.inv(v)
    ak = p.a - kf @ p.c2 - p.b2 @ kc + kf @ p.d22 @ kc
    k = control.ss(ak, kf, -kc, np.zeros((kc.shape[0], kf.shape[1])))
    # ||T_zw||_2^2 = tr(B1' X B1) + tr(R Kc Y Kc') (Zhou, Doyle & Glover, Thm 14.7).
    norm2 = float(np.trace(p.b1.T @ x @ p.b1) + np.trace(r @ kc @ y @ kc.T))
    return H2Controller(k, x, y, kc, kf, math.sqrt(max(norm2, 0.0)))


def closed_loop(p: GeneralizedPlant, k: control.StateSpace) -> control.StateSpace:
    """``T_zw = F_l(P, K)`` (eq 9) for a strictly proper ``K``."""
    ak, bk, ck = (np.asarray(m, float) for m in (k.A, k.B, k.C))
    if np.any(np.asarray(k.D)):
        raise ValueError("closed_loop expects a strictly proper controller")
    # u = Ck xk; xk' = Ak xk + Bk y, y = C2 x + D21 w + D22 u.
    a = np.block([[p.a, p.b2 @ ck], [bk @ p.c2, ak + bk @ p.d22 @ ck]])
    b = np.vstack([p.b1, bk @ p.d21])
    c = np.hstack([p.c1, p.d12 @ ck])
    return control.ss(a, b, c, np.zeros((c.shape[0], b.shape[1])))


def h2_norm_gramian(sys: control.StateSpace) -> float:
    """``||G||_2 = sqrt(tr(C Wc C'))`` of a stable, strictly proper system."""
    a, b, c = (np.asarray(m, float) for m in (sys.A, sys.B, sys.C))
    if np.any(np.asarray(sys.D)):
        return math.inf
    if np.max(np.linalg.eigvals(a).real) >= 0:
        return math.inf
    wc = scipy.linalg.solve_continuous_lyapunov(a, -b @ b.T)
    return math.sqrt(max(float(np.trace(c @ wc @ c.T)), 0.0))


def sampled_loop(plant: control.StateSpace, kd: DiscreteSS) -> np.ndarray:
    """State matrix of the bench's sampled loop: ZOH plant, one-cycle command delay.

    At SYNC k the drive samples ``q_k``; the master's ``u_k = K(r - q)`` is
    latched at SYNC k+1 and held over [k+1, k+2]. State ``[x_plant, x_k, u_latched]``.
    """
    pd = control.c2d(plant, kd.ts_s, method="zoh")
    ap, bp, cp = (np.asarray(m, float) for m in (pd.A, pd.B, pd.C))
    n, nu = ap.shape[0], bp.shape[1]
    nk = kd.a.shape[0]
    # e = -C x (r = 0).
    a = np.zeros((n + nk + nu,) * 2)
    a[:n, :n] = ap
    a[:n, n + nk:] = bp
    a[n:n + nk, :n] = -kd.b @ cp
    a[n:n + nk, n:n + nk] = kd.a
    a[n + nk:, :n] = -kd.d @ cp
    a[n + nk:, n:n + nk] = kd.c
    return a


def sampled_radius(plant: control.StateSpace, kd: DiscreteSS) -> float:
    """Spectral radius of :func:`sampled_loop`."""
    return float(np.max(np.abs(np.linalg.eigvals(sampled_loop(plant, kd)))))


@dataclass
class H2Design:
    """Everything :func:`design` finds, and the provenance the controller file records."""

    options: H2Options
    params: TwoLinkParams
    full: control.StateSpace
    balanced: Balanced
    reduced: control.StateSpace
    truncated: control.StateSpace
    plant: GeneralizedPlant
    controller: H2Controller
    discrete: DiscreteSS
    checks: dict[str, Any] = field(default_factory=dict)
    reference_filter: DiscreteSS | None = None
    reference_filter_info: dict[str, Any] = field(default_factory=dict)

    def provenance(self) -> dict[str, Any]:
        """JSON-ready record of how the controller was made."""
        o = self.options
        return {
            "method": "H2 (LQG form, eq 15) on the balanced residualization (eqs 25-26)",
            "source": "Ionete, Popescu, Selisteanu: H2 control for a two revolute joints "
                      "robot arm, eqs 1-30",
            "model": {"params": self.params.to_dict(), "operating_point_deg": list(o.q_op_deg),
                      "linearization": "analytic at rest, friction left out"},
            "hankel_singular_values": self.balanced.hsv.tolist(),
            "reduction": {"order": o.order, "method": "balanced residualization",
                          "dc_gain_full": _dc(self.full), "dc_gain_reduced": _dc(self.reduced),
                          "dc_gain_truncated": _dc(self.truncated)},
            "weights": {"W1": f"{o.w1_gain:g}/(s+{o.w1_eps:g}) I", "W2": f"{o.w2_gain:g} I",
                        "w1_gain": o.w1_gain, "w1_eps": o.w1_eps, "w2_gain": o.w2_gain},
            "controller": {"order": int(self.controller.k.nstates),
                           "poles": [_c(z) for z in np.linalg.eigvals(self.controller.k.A)],
                           "h2_norm": self.controller.norm},
            "discretization": "zoh",
            "reference_filter": self.reference_filter_info or None,
            "ts_s": o.ts_s,
            "checks": self.checks,
        }


def _dc(sys: control.StateSpace) -> list[list[float]]:
    a, b, c, d = (np.asarray(m, float) for m in (sys.A, sys.B, sys.C, sys.D))
    return (d - c @ np.linalg.solve(a, b)).tolist()


def _c(z: complex) -> list[float]:
    return [float(np.real(z)), float(np.imag(z))]


def design(opts: H2Options | None = None, params: TwoLinkParams | None = None) -> H2Design:
    """Run steps 1-6 of the module docstring.

    Raises
    ------
    ValueError
        If a step has no solution (unstable linearization, Riccati failure).
    """
    opts = opts or H2Options()
    params = params or load_params()
    q_op = (math.radians(opts.q_op_deg[0]), math.radians(opts.q_op_deg[1]))
    full = linear_model(params, q_op)
    bal = balance(full)
    reduced = residualize(bal.sys, opts.order)
    truncated = truncate(bal.sys, opts.order)
    plant = generalized_plant(reduced, opts.w1_gain, opts.w1_eps, opts.w2_gain)
    ctrl = h2_controller(plant)
    kd = DiscreteSS.from_continuous_zoh(ctrl.k, opts.ts_s)
    # The eps of W1 does not shape the result: the same design with eps / 10.
    finer = h2_controller(generalized_plant(reduced, opts.w1_gain, opts.w1_eps / 10,
                                            opts.w2_gain))
    checks = {
        "closed_loop_h2_norm_gramian": h2_norm_gramian(closed_loop(plant, ctrl.k)),
        "full_model_closed_loop_abscissa": _abscissa(full, ctrl.k),
        "sampled_radius_full_model": sampled_radius(full, kd),
        "eps_check": {"eps": opts.w1_eps / 10,
                      "h2_norm_ratio": finer.norm / ctrl.norm,
                      "max_rel_change_loop_gain_1rad_s": _loop_change(reduced, ctrl.k,
                                                                     finer.k)},
    }
    rf, info = None, {}
    if opts.reference_filter:
        sigma, fc = reference_filter(full, kd)
        rf = DiscreteSS.from_continuous_zoh(fc, opts.ts_s)
        info = {"kind": "double lag sigma^2/(s+sigma)^2 per joint, unit DC gain, ZOH",
                "pole_rad_s": -sigma, "time_constant_s": 1.0 / sigma,
                "rule": "-sigma: the real part of the slowest oscillatory pole pair of "
                        "the bench's sampled loop (ZOH, one-cycle delay) around the full "
                        "model",
                "step_overshoot_pct_full_model": {
                    "without": step_overshoot_pct(full, ctrl.k),
                    "with": step_overshoot_pct(full, ctrl.k, fc)}}
    checks["step_overshoot_pct_design_model"] = step_overshoot_pct(reduced, ctrl.k)
    return H2Design(opts, params, full, bal, reduced, truncated, plant, ctrl, kd, checks, rf,
                    info)


def reference_filter(plant: control.StateSpace, kd: DiscreteSS
                     ) -> tuple[float, control.StateSpace]:
    """``(sigma, F)``: ``F = sigma^2 / (s + sigma)^2 I``, with ``-sigma`` the real part
    of the slowest oscillatory pole pair of the bench's sampled loop around ``plant``
    (:func:`sampled_loop`; its poles ``z`` seen as ``s = ln(z) / ts``).

    Raises
    ------
    ValueError
        If that loop has no oscillatory pole pair (no overshoot for the filter
        to take out) or is not stable.
    """
    z = np.linalg.eigvals(sampled_loop(plant, kd))
    z = z[np.abs(z) > 1e-9]
    s = np.log(z.astype(complex)) / kd.ts_s
    # Oscillatory: a pair with 0 < omega < Nyquist (z on the negative real axis is not one).
    pairs = [p for p in s if 1e-9 * abs(p) < p.imag < 0.99 * math.pi / kd.ts_s]
    if not pairs:
        raise ValueError("the sampled loop has no oscillatory pole pair")
    sigma = float(min(-p.real for p in pairs))
    if sigma <= 0:
        raise ValueError("the sampled loop around the full model is not stable")
    lag = control.ss(-sigma, sigma, 1.0, 0.0)
    return sigma, control.append(lag * lag, lag * lag)


def step_overshoot_pct(g: control.StateSpace, k: control.StateSpace,
                       f: control.StateSpace | None = None, horizon_s: float = 1.0
                       ) -> list[float]:
    """Per joint, the continuous loop's overshoot (% of a unit step on both references)."""
    loop = control.feedback(g * k, np.eye(g.noutputs))
    if f is not None:
        loop = loop * f
    t = np.linspace(0.0, horizon_s, 10001)
    _, y = control.forced_response(loop, t, np.ones((g.noutputs, t.size)))
    y = np.asarray(y)
    return [float(max(0.0, (np.max(y[i]) - 1.0) * 100.0)) for i in range(g.noutputs)]


def _abscissa(g: control.StateSpace, k: control.StateSpace) -> float:
    """Largest real part of the continuous loop ``u = K (r - y)`` around ``g``."""
    loop = control.feedback(g * k, np.eye(g.noutputs))
    return float(np.max(loop.poles().real))


def _loop_change(g: control.StateSpace, k1: control.StateSpace, k2: control.StateSpace,
                 w_rad_s: tuple[float, ...] = (0.1, 1.0, 10.0)) -> float:
    """Largest relative change of ``G K`` between two controllers on a few frequencies."""
    worst = 0.0
    for w in w_rad_s:
        a = np.asarray(g(1j * w)) @ np.asarray(k1(1j * w))
        b = np.asarray(g(1j * w)) @ np.asarray(k2(1j * w))
        worst = max(worst, float(np.linalg.norm(a - b, 2) / np.linalg.norm(a, 2)))
    return worst
