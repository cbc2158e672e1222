"""The two-link arm's plant and its reduced-order H2 design."""

from __future__ import annotations

import math
from dataclasses import replace
from pathlib import Path

import control
import numpy as np
import pytest
from scipy.integrate import solve_ivp

from bench.controller.mimo import MimoSpec, committed_h2, h2_spec, pid2_spec
from bench.design import h2
from bench.design.discrete import DiscreteSS
from bench.design.two_link_offline import simulate
from bench.two_link_reference import STEP_AT_S, joint_reference
from drive_emulator import two_link
from drive_emulator.two_link import TwoLinkArm, derivative, linearize, load_params
from protocols.errors import ConfigError


@pytest.fixture(scope="module")
def params() -> two_link.TwoLinkParams:
    return load_params()


@pytest.fixture(scope="module")
def design(params: two_link.TwoLinkParams) -> h2.H2Design:
    return h2.design(params=params)


def test_linearization_matches_finite_differences(params: two_link.TwoLinkParams) -> None:
    for q_op in ((0.0, 0.0), (0.4, -0.3)):
        x0, u0 = two_link.equilibrium(params, q_op)
        # The equilibrium really is one: no motion at x0 with u0.
        assert np.max(np.abs(derivative(x0, (u0[0], u0[1]), params))) < 1e-9
        a, b, _, _ = linearize(params, q_op)
        fd_a = np.zeros((8, 8))
        for k in range(8):
            h = 1e-6 * max(1.0, abs(x0[k]))
            xp, xm = x0.copy(), x0.copy()
            xp[k] += h
            xm[k] -= h
            fd_a[:, k] = (np.subtract(derivative(xp, tuple(u0), params),
                                      derivative(xm, tuple(u0), params))) / (2 * h)
        fd_b = np.zeros((8, 2))
        for k in range(2):
            up, um = u0.copy(), u0.copy()
            up[k] += 1e-3
            um[k] -= 1e-3
            fd_b[:, k] = np.subtract(derivative(x0, tuple(up), params),
                                     derivative(x0, tuple(um), params)) / 2e-3
        scale = np.maximum(np.abs(a), 1.0)
        assert np.max(np.abs(fd_a - a) / scale) < 1e-5
        assert np.allclose(fd_b, b, rtol=1e-6, atol=1e-9)


def test_integration_against_an_implicit_reference(params: two_link.TwoLinkParams) -> None:
    """RK4 on the cycle's sub-steps vs scipy's Radau at tight tolerances, 30 ms of bang-bang."""
    ts = 1e-3
    arm = TwoLinkArm(params, ts)
    assert arm.substeps >= math.ceil(ts * 5000 / two_link.STIFF_STEP)
    x = np.zeros(8)
    for k in range(30):
        u = (80.0 if (k // 5) % 2 == 0 else -60.0, 40.0 if k < 15 else -90.0)
        arm.cycle(u)
        sol = solve_ivp(lambda _t, y, u=u: derivative(y, u, params), (0.0, ts), x,
                        method="Radau", rtol=1e-10, atol=1e-12)
        x = sol.y[:, -1]
    got = np.asarray(arm.x)
    # Angles to a micro-radian (below one count of the 2^20 encoder), currents to 1 mA.
    assert np.max(np.abs(got[[0, 2]] - x[[0, 2]])) < 1e-6
    assert np.max(np.abs(got[4:6] - x[4:6])) < 1e-3


def test_parameter_file_errors_name_the_key(tmp_path: Path) -> None:
    bad = tmp_path / "arm.toml"
    text = (Path(two_link.__file__).parent / "data" / "two_link.toml").read_text()
    bad.write_text(text.replace("resistance_ohm = 1.0", "resistance_ohm = -1.0"))
    with pytest.raises(ConfigError, match="resistance_ohm"):
        load_params(bad)
    bad.write_text(text.replace("[motor2]", "[motor2]\ntypo = 1"))
    with pytest.raises(ConfigError, match=r"motor2\.typo"):
        load_params(bad)


def test_hankel_singular_values_and_reduced_dc_gain(design: h2.H2Design) -> None:
    hsv = design.balanced.hsv
    # Two states carry the input-output behaviour: a gap of more than 100x after them.
    assert np.all(np.diff(hsv) <= 0)
    assert hsv[1] / hsv[2] > 100
    # Independent: eq 21, sqrt(eig(P Q)) of the unbalanced Gramians, and python-control.
    assert np.allclose(np.sort(control.hsvd(design.full))[::-1][:4], hsv[:4], rtol=1e-6)
    # The balanced realization has equal diagonal Gramians.
    b = design.balanced.sys
    a_, b_ = np.asarray(b.A), np.asarray(b.B)
    import scipy.linalg

    wc = scipy.linalg.solve_continuous_lyapunov(a_, -b_ @ b_.T)
    assert np.allclose(np.diag(wc)[:2], hsv[:2], rtol=1e-6)
    # Residualization keeps the DC gain; truncation does not.
    full = np.asarray(control.dcgain(design.full))
    red = np.asarray(control.dcgain(design.reduced))
    trunc = np.asarray(control.dcgain(design.truncated))
    assert np.allclose(red, full, rtol=1e-8, atol=1e-10)
    assert np.linalg.norm(trunc - full) > 1e3 * np.linalg.norm(red - full)
    assert design.reduced.nstates == 2
    # The same reduction by python-control (slycot's SPA) has the same DC gain.
    other = control.balred(design.full, 2, method="matchdc")
    assert np.allclose(np.asarray(control.dcgain(other)), full, rtol=1e-6)


def test_h2_norm_from_riccati_equals_closed_loop_gramian(design: h2.H2Design) -> None:
    ctrl = design.controller
    assert ctrl.k.nstates == 4 and ctrl.k.ninputs == 2 and ctrl.k.noutputs == 2
    loop = h2.closed_loop(design.plant, ctrl.k)
    assert np.max(loop.poles().real) < 0
    assert h2.h2_norm_gramian(loop) == pytest.approx(ctrl.norm, rel=1e-6)
    # Optimality: a perturbed controller has a larger closed-loop norm.
    k = ctrl.k
    worse = control.ss(k.A, k.B, 1.05 * np.asarray(k.C), k.D)
    assert h2.h2_norm_gramian(h2.closed_loop(design.plant, worse)) > ctrl.norm


def test_pure_integrator_fails_and_eps_does_not_matter(design: h2.H2Design) -> None:
    with pytest.raises(ValueError, match="Riccati"):
        h2.h2_controller(h2.generalized_plant(design.reduced, 1e6, 0.0, 1e-2))
    eps = design.checks["eps_check"]
    assert eps["h2_norm_ratio"] == pytest.approx(1.0, abs=1e-3)
    assert eps["max_rel_change_loop_gain_1rad_s"] < 0.05


def test_design_stabilizes_full_model_and_sampled_loop(design: h2.H2Design) -> None:
    assert design.checks["full_model_closed_loop_abscissa"] < 0
    assert design.checks["sampled_radius_full_model"] < 1.0
    assert h2.sampled_radius(design.full, pid2_spec(design.options.ts_s).k) < 1.0


def test_committed_h2_is_todays_design(design: h2.H2Design, tmp_path: Path) -> None:
    committed = committed_h2()
    fresh = h2_spec(design)
    assert committed.ts_s == fresh.ts_s
    prov = committed.provenance
    assert prov["controller"]["h2_norm"] == pytest.approx(design.controller.norm, rel=1e-6)
    assert np.allclose(prov["hankel_singular_values"][:2], design.balanced.hsv[:2], rtol=1e-6)
    # Same loop: equal frequency responses, whatever the state coordinates.
    for w in (0.1, 10.0, 300.0):
        z = np.exp(1j * w * fresh.ts_s)
        fa, fb = (s.k.c @ np.linalg.solve(z * np.eye(4) - s.k.a, s.k.b) + s.k.d
                  for s in (committed, fresh))
        assert np.allclose(fa, fb, rtol=1e-6, atol=1e-9)
    assert committed.reference_filter is not None and fresh.reference_filter is not None
    ca, fr = committed.reference_filter, fresh.reference_filter
    assert np.allclose(ca.a, fr.a, rtol=1e-6) and np.allclose(ca.c @ ca.b, fr.c @ fr.b, rtol=1e-6)
    path = tmp_path / "k.json"
    fresh.save(path)
    loaded = MimoSpec.load(path)
    assert loaded.k.a.shape == (4, 4)
    assert loaded.reference_filter is not None
    np.testing.assert_array_equal(loaded.reference_filter.a, fr.a)


def _unit_dc(f: DiscreteSS) -> np.ndarray:
    return f.c @ np.linalg.solve(np.eye(f.a.shape[0]) - f.a, f.b) + f.d


def test_reference_filter_takes_out_the_step_overshoot(design: h2.H2Design) -> None:
    """The loop overshoots around the full arm, not around the design model; the
    reference filter (unit DC gain, stable, from the sampled loop's poles) takes the
    overshoot out in the continuous loop and in the bench's discrete loop, which
    still settles well within the paper's half second."""
    info = design.reference_filter_info
    assert max(design.checks["step_overshoot_pct_design_model"]) < 0.5
    assert min(info["step_overshoot_pct_full_model"]["without"]) > 2.0
    assert max(info["step_overshoot_pct_full_model"]["with"]) < 0.5
    f = design.reference_filter
    assert f is not None
    np.testing.assert_allclose(_unit_dc(f), np.eye(2), atol=1e-9)
    assert np.max(np.abs(np.linalg.eigvals(f.a))) < 1.0
    # The bench's loop: ZOH, one-cycle delay, 10 mV and encoder quantization, 100 V limit,
    # the nonlinear arm; the paper's step at 0.5 s, half a second to settle.
    step = round(STEP_AT_S / design.options.ts_s)
    run = simulate(h2_spec(design), design.params, joint_reference("step"), 2 * step)
    q = np.degrees(run.q_rad[step:])
    assert np.all(q.max(axis=0) - 60.0 < 0.005 * 30.0)  # under 0.5 % of the step
    inside = np.abs(q - 60.0) < 0.02 * 30.0
    assert np.all(inside[round(0.3 / design.options.ts_s):])
    # Without the filter the same loop overshoots by over 2 %.
    bare = replace(h2_spec(design), reference_filter=None)
    run = simulate(bare, design.params, joint_reference("step"), 2 * step)
    assert np.all(np.degrees(run.q_rad[step:]).max(axis=0) - 60.0 > 0.02 * 30.0)


def test_bare_loop_damping_is_bounded_by_the_reduction(params: two_link.TwoLinkParams,
                                                       design: h2.H2Design) -> None:
    """Why the paper's loop alone overshoots on an 8-state arm (docs/two-link.md, "Is
    there an arm ..."): the 2-state model's right-half-plane zeros stand in for the
    neglected mechanical lags, and for any weight ratio of eq 30's form the bench's
    sampled loop keeps a pole pair damped at most like a Butterworth pair (0.71), so
    it overshoots by more than 2 % while two Hankel singular values dominate."""
    from bench.design.h2_search import score

    zeros = np.asarray(control.zeros(design.reduced))
    lags = -np.linalg.eigvals(np.asarray(design.full.A, float)).real
    assert len(zeros) == 2 and np.all(zeros.real > 0)
    for z in zeros.real:
        assert np.min(np.abs(lags - z) / z) < 0.2  # a neglected lag near each zero
    for ratio in (1e5, 1e8):
        s = score(params, ratio)
        assert s.stable and s.hankel_ratio > 100
        assert s.min_damping < 0.72
        assert max(s.overshoot_pct) > 2.0


def test_search_command_reports_and_refuses_bad_input(capsys: pytest.CaptureFixture[str]
                                                      ) -> None:
    from bench.design import h2_search

    assert h2_search.main(["--samples", "0", "--no-sweep"]) == 2
    assert "--samples" in capsys.readouterr().err
    assert h2_search.main(["--samples", "1", "--no-sweep", "--bench-check", "0",
                           "--top", "1"]) == 0
    out = capsys.readouterr().out
    assert "trials 1:" in out and "meeting overshoot < 0.5 %" in out
