"""The fixed-structure H-inf design: the committed controller, its delayed loop, reproducibility."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import warnings
from pathlib import Path
from typing import Any

import control
import numpy as np
import pytest

from bench.controller.laws import CascadeLaw, ControllerSpec
from bench.design import analysis as an
from bench.design import catalog
from bench.design.hinf import (
    HinfController,
    Structure,
    closed_loop_tzw,
    hinf_norm,
    input_sensitivity_peak,
    paper_weights,
    sampled_spectral_radius,
    synthesize,
)
from bench.design.loop import LoopTiming
from drive_emulator.plant import Load, arm_params

DATA = Path(__file__).parent / "data"
ROOT = Path(__file__).resolve().parents[1]

#: The least gamma any synthesis of the default problem has reached (seed 0,
#: OpenBLAS's Katmai kernels: tests/data/hinf-best-known.json; docs/design.md),
#: and how far above it a design may land.
BEST_KNOWN_GAMMA = 1.0010
GAMMA_TOLERANCE = 0.01
#: The short design of the kernel test: one random start (Table 4's) and the
#: polish round of two restarts.
SHORT_OPTIONS = {"starts": 1, "polish_rounds": 1, "polish_batch": 2}


@pytest.fixture(scope="module")
def committed() -> ControllerSpec:
    return ControllerSpec.from_dict(catalog.committed_hinf())


@pytest.fixture(scope="module")
def controller(committed: ControllerSpec) -> HinfController:
    return HinfController.from_dict(committed.provenance["design"]["k1_k2"])


def test_weights_are_the_papers() -> None:
    w = paper_weights()
    s = 1j * np.array([1e-7, 2 * math.pi * 2.0, 1e6])
    ws = w.tf("ws")(s)
    assert abs(ws[0]) == pytest.approx(0.32 * 2 * math.pi * 2 / 0.001, rel=1e-4)  # eq 29
    assert abs(ws[2]) == pytest.approx(0.32, rel=1e-4)
    wt = w.tf("wt")
    assert abs(wt(0)) == pytest.approx((90 * 20 / 2000) ** 4, rel=1e-9)  # eq 32
    # The notch factor lifts Wt by 240.5 / 1.093 at sqrt(2988) rad/s.
    notch = abs(wt(1j * math.sqrt(2988.0))) / abs(
        (90 * (1j * math.sqrt(2988.0) + 2 * math.pi * 20) / (1j * math.sqrt(2988.0)
                                                             + 2 * math.pi * 2000)) ** 4)
    assert notch == pytest.approx(240.5 / 1.093, rel=1e-6)
    assert abs(w.tf("wd1")(0)) == pytest.approx(5 * 2 * math.pi * 0.5 / 1e-4)  # eq 33
    assert abs(w.tf("wd2")(1.0)) == 5.0  # eq 34


def test_committed_controller_is_stable_3rd_order(controller: HinfController,
                                                  committed: ControllerSpec) -> None:
    opts = committed.provenance["design"]["options"]
    for den in (controller.k1_den, controller.k2_den):
        assert len(den) == 4  # third order
    k1_poles, k2_poles = controller.poles()
    for roots in (k1_poles, k2_poles, np.roots(controller.k2_num)):
        assert np.all(roots.real < 0)  # K1, K2 stable; K2 minimum phase, so Cp = K1/K2 is too
        assert np.all(np.abs(roots) <= opts["w_max_rad_s"] * (1 + 1e-9))
        complex_roots = roots[np.abs(roots.imag) > 0]
        assert np.all(-complex_roots.real / np.abs(complex_roots) >= opts["zeta_min"] - 1e-9)
    assert np.all(np.abs(k1_poles) >= opts["w_min_rad_s"] * (1 - 1e-9))


def test_gamma_reverified_and_its_shortfall(controller: HinfController,
                                            committed: ControllerSpec) -> None:
    design = committed.provenance["design"]
    p = arm_params()
    gamma, _ = hinf_norm(controller, p, LoopTiming())
    assert gamma == pytest.approx(design["gamma"], rel=1e-6)
    # The shipped design is 1 % short of gamma < 1 (docs/design.md says why:
    # stability on every load and a bounded plant-input sensitivity cost it).
    assert 1.0 < gamma < 1.011
    su, _ = input_sensitivity_peak(controller, p, LoopTiming())
    assert 20 * math.log10(su) < 6.1
    # An independent check of the norm: slycot's ab13dd on the state-space
    # closed loop with the delays as 4th-order Pade approximants.
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # the weights' poles near s = 0
        ab13dd = control.norm(closed_loop_tzw(controller, p, LoopTiming()), "inf")
    assert ab13dd == pytest.approx(gamma, rel=2e-3)


def test_the_papers_criterion_alone_reaches_gamma_below_1_but_is_not_robust() -> None:
    spec = ControllerSpec.load(DATA / "hinf-criterion-only.json")
    c = HinfController.from_dict(spec.provenance["design"]["k1_k2"])
    gamma, _ = hinf_norm(c, arm_params(), LoopTiming())
    assert gamma < 0.96
    assert sampled_spectral_radius(c, arm_params(Load.KG15)) < 1.0
    # ... but its lightly damped K2 resonance at the nominal anti-resonance
    # leaves the bench unstable when the load changes.
    assert sampled_spectral_radius(c, arm_params(Load.KG12_5)) > 1.0
    assert sampled_spectral_radius(c, arm_params(Load.KG10)) > 1.0


@pytest.mark.parametrize("load", list(Load), ids=lambda x: f"{x.kg:g}kg")
@pytest.mark.parametrize("dead_time_us", [0.0, 250.0, 500.0])
def test_discretized_loop_with_delays_is_stable(controller: HinfController, load: Load,
                                                dead_time_us: float) -> None:
    # Tustin Cp, Cv; one SYNC cycle of compute delay; the drive's dead time.
    timing = LoopTiming(dead_time_s=dead_time_us * 1e-6)
    assert sampled_spectral_radius(controller, arm_params(load), timing) < 1.0
    assert sampled_spectral_radius(controller, arm_params(load), timing, afb_gain=5.6e-4) < 1.0


def test_cascade_runs_k1_minus_k2(controller: HinfController) -> None:
    # The cascade Cp = K1/K2, Cv = K2 the bench runs is the controller
    # [K1, -K2] of eq (18): compare at a few frequencies, and the Tustin
    # versions well below Nyquist.
    cp, cv = controller.cascade()
    w = np.array([1e-3, 1.0, 30.0, 300.0])
    k1, k2 = controller.response(w)
    assert np.allclose(cp(1j * w).ravel() * cv(1j * w).ravel(), k1, rtol=1e-8)
    assert np.allclose(cv(1j * w).ravel(), k2, rtol=1e-12)
    cpd, cvd = controller.discrete(250e-6)
    z = np.exp(1j * w * 250e-6)
    dk1 = (control.ss(cpd.a, cpd.b, cpd.c, cpd.d, cpd.ts_s)(z)
           * control.ss(cvd.a, cvd.b, cvd.c, cvd.d, cvd.ts_s)(z)).ravel()
    assert np.allclose(dk1[:3], k1[:3], rtol=1e-2)


def test_structure_bounds_are_the_root_bounds() -> None:
    st = Structure(1e-5, 2 * math.pi * 500, 0.01)
    lo, hi = st.bounds()
    rng = np.random.default_rng(1)
    for _ in range(200):
        theta = lo + (hi - lo) * rng.uniform(size=lo.size)
        c = st.controller(theta)
        for poly in (c.k1_num, c.k1_den, c.k2_num, c.k2_den):
            r = np.roots(poly)
            assert np.all(r.real < 0)
            assert np.all(np.abs(r) <= st.w_max_rad_s * (1 + 1e-6))


def _check_design(design: dict[str, Any]) -> None:
    """What every H-inf design of the default problem must be, on any CPU.

    Properties, not coefficients: which of several equally good optima a
    synthesis reaches depends on floating-point rounding (the BLAS kernels),
    so two machines may give controllers that differ in the third digit and
    are both right.
    """
    c = HinfController.from_dict(design["k1_k2"])
    p = arm_params()
    gamma, _ = hinf_norm(c, p, LoopTiming())
    # The file reports the gamma of its own controller.
    assert gamma == pytest.approx(design["gamma"], rel=1e-6)
    assert gamma <= BEST_KNOWN_GAMMA * (1 + GAMMA_TOLERANCE), gamma
    # |S_u| <= 6 dB is part of the criterion, max(||T_zw||, ||S_u|| / 2):
    # it holds up to the same factor as gamma < 1 does.
    su, _ = input_sensitivity_peak(c, p, LoopTiming())
    assert su <= 2.0 * max(gamma, 1.0) * (1 + 1e-6), 20 * math.log10(su)
    # Stable on the bench's sampled loop at every load and dead time, with and
    # without AFB, and on the corners of the (Jl, K2) box.
    for load in Load:
        for dead_time_us in (0.0, 250.0, 500.0):
            timing = LoopTiming(dead_time_s=dead_time_us * 1e-6)
            assert sampled_spectral_radius(c, arm_params(load), timing) < 1.0, (load, dead_time_us)
            assert sampled_spectral_radius(c, arm_params(load), timing, afb_gain=5.6e-4) < 1.0
    for jl, k2 in design["options"]["robust_models"]:
        assert sampled_spectral_radius(c, arm_params(Load.KG15, jl_kgm2=jl, k2_nm_per_rad=k2)) < 1
    # The margins docs/design.md states, at the nominal load with the bench's delay.
    r = an.robustness(an.hinf_candidate(design))
    assert r.arm.gm_db > 15.0 and r.arm.pm_deg > 70.0, r.arm
    assert r.s_max_db < 2.5 and r.t_max_db < 0.01
    assert r.plant_input.gm_db > 5.5 and r.plant_input.pm_deg > 28.0, r.plant_input


def test_committed_design_has_the_properties(committed: ControllerSpec) -> None:
    _check_design(committed.provenance["design"])
    # The shipped law is the committed file.
    again = catalog.build("hinf")
    for a, b in ((again.cp, committed.cp), (again.cv, committed.cv), (again.ff, committed.ff)):
        assert a is not None and b is not None
        assert np.allclose(a.a, b.a) and np.allclose(a.c, b.c) and np.allclose(a.d, b.d)


def test_best_known_design_has_the_properties() -> None:
    # A design of the same problem in another basin than the committed one,
    # with a lower gamma and larger margins (docs/design.md).
    design = ControllerSpec.load(DATA / "hinf-best-known.json").provenance["design"]
    _check_design(design)
    gamma, _ = hinf_norm(HinfController.from_dict(design["k1_k2"]), arm_params(), LoopTiming())
    assert gamma == pytest.approx(BEST_KNOWN_GAMMA, abs=1e-4)


_SHORT_DESIGN = """
import json, sys
from dataclasses import replace
from bench.design.hinf import SynthesisOptions, synthesize
opts = replace(SynthesisOptions(), **json.loads(sys.argv[1]))
json.dump(synthesize(opts, progress=False).provenance(), sys.stdout)
"""


@pytest.mark.slow  # two short designs in parallel: about 1 min on 2 idle cores
@pytest.mark.timeout(900)  # ... and several times that on a loaded CI machine
def test_short_design_meets_the_properties_on_two_blas_kernels(
        committed: ControllerSpec) -> None:
    # OpenBLAS reads OPENBLAS_CORETYPE when it loads, so each kernel needs
    # its own process. Haswell is the kernel of CI's AMD EPYC; from the same
    # seed, Table 4's start ends at gamma 1.20 there and at 1.0098 on
    # Sandybridge (docs/design.md), so the polish round is what this tests.
    procs = {
        core: subprocess.Popen(
            [sys.executable, "-c", _SHORT_DESIGN, json.dumps(SHORT_OPTIONS)],
            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
            env={**os.environ, "OPENBLAS_CORETYPE": core})
        for core in ("Haswell", "Sandybridge")
    }
    designs = {}
    try:
        for core, proc in procs.items():
            out, err = proc.communicate(timeout=850)
            assert proc.returncode == 0, (core, err[-2000:])
            designs[core] = json.loads(out)
    finally:
        for proc in procs.values():
            if proc.poll() is None:
                proc.kill()
                proc.communicate()
    prov = committed.provenance["design"]
    for core, design in designs.items():
        for key in ("criterion", "weights", "model"):
            assert design[key] == prov[key], (core, key)
        _check_design(design)


@pytest.mark.slow  # the full default synthesis: about 2 min on 2 idle cores
@pytest.mark.timeout(900)
def test_full_default_design_has_the_properties() -> None:
    fresh = synthesize(progress=False, jobs=os.cpu_count() or 1)
    _check_design(fresh.provenance())


def test_controller_file_runs_in_the_cascade(committed: ControllerSpec) -> None:
    law = CascadeLaw(committed, 3.8)
    taus = [law.update(k * 250e-6, 0.001 * k, 0.0, 0.0) for k in range(100)]
    assert all(abs(t) <= 3.8 for t in taus) and any(t != 0 for t in taus)
