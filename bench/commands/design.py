"""``hilbench design``: write a controller file (P-PI, 2-DoF P-PI, with AFB, H-inf; for the
two-link arm the reduced-order H2 MIMO controller or the decentralized PID)."""

from __future__ import annotations

import argparse
import os
from dataclasses import replace
from pathlib import Path

from bench.commands._args import integer, number, writable_file
from drive_emulator.plant import Load
from protocols.errors import ConfigError

#: Design name -> shipped law of the same controller.
KINDS = {"ppi": "ppi", "ff": "2dof-ppi", "afb": "ppi-afb", "hinf": "hinf"}
#: Designs of the two-link arm (MIMO controller files).
TWO_LINK_KINDS = ("h2", "pid2")


def add_subparser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``design``."""
    p = sub.add_parser(
        "design", help="design a controller and write its controller file",
        description="Design a controller and write it as a controller file (discrete "
        "state-space coefficients and the design's provenance) that `hilbench run "
        "--controller FILE` and `python -m bench.controller --controller FILE` load. "
        "ppi: the P-PI cascade of Table 4; ff: P-PI with the co-prime feedforward "
        "(eqs 3-11); afb: that with acceleration feedback (eqs 40-42); hinf: the "
        "fixed-structure H-inf synthesis of K1, K2 (eqs 17-36) with the feedforward, "
        "seeded and reproducible (takes a few minutes; the shipped law `hinf` uses the "
        "committed design instead). Two-link arm: h2, the reduced-order H2 controller "
        "(linearization, balanced residualization, W1 = 1e6/(s+eps), W2 = 1e-2, eq 15; "
        "prints the Hankel singular values); pid2, the decentralized PID baseline.",
    )
    p.add_argument("kind", choices=[*KINDS, *TWO_LINK_KINDS], help="what to design")
    p.add_argument("--load", type=float, default=15.0, choices=[15.0, 12.5, 10.0],
                   help="load (kg) of the nominal model: feedforward, AFB gain and the "
                   "H-inf design model (default: %(default)s, as in the paper)")
    p.add_argument("--out", type=Path, help="controller file (default: <kind>.json)")
    p.add_argument("--ts-us", type=number(gt=0, unit=" us"),
                   help="sample time in microseconds (default: 250; h2 and pid2: 1000)")
    h = p.add_argument_group("hinf")
    h.add_argument("--afb", action="store_true",
                   help="add acceleration feedback to the H-inf controller (hinf-afb)")
    h.add_argument("--seed", type=integer(ge=0), default=0, help="seed of the random starts")
    h.add_argument("--starts", type=integer(ge=1), default=12,
                   help="random starts (default: %(default)s)")
    h.add_argument("--jobs", type=integer(ge=1), default=os.cpu_count() or 1,
                   help="starts in parallel (default: the core count, %(default)s)")
    h.add_argument("--no-delay", action="store_true",
                   help="design on the delay-free arm (the bench cannot run the result)")
    h.add_argument("--criterion-only", action="store_true",
                   help="only the paper's criterion: no stability constraint on the other "
                   "loads and no bound on the plant-input sensitivity (see docs/design.md)")
    h.add_argument("--quiet", action="store_true", help="no progress bar")
    t = p.add_argument_group("h2")
    t.add_argument("--params", type=Path,
                   help="two-link arm parameter file (default: drive_emulator/data/two_link.toml)")
    t.add_argument("--order", type=integer(ge=1, le=8), default=2,
                   help="states kept by the balanced residualization (default: %(default)s)")
    t.add_argument("--eps", type=number(gt=0, unit=" rad/s"), default=1e-3,
                   help="W1 = 1e6/(s+eps): the pole that replaces the pure integrator "
                   "(default: %(default)s)")
    t.add_argument("--q-op-deg", type=float, nargs=2, default=(0.0, 0.0), metavar=("Q1", "Q2"),
                   help="operating point of the linearization in deg (default: 0 0, hanging)")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    if args.kind in TWO_LINK_KINDS:
        return _two_link(args)
    from bench.design import catalog
    load = Load.from_kg(args.load)
    ts_s = (args.ts_us or 250.0) * 1e-6
    out: Path = args.out or Path(f"{args.kind}{'-afb' if args.afb else ''}.json")
    writable_file(out, "controller file")
    if args.kind != "hinf":
        spec = catalog.build(KINDS[args.kind], load, ts_s)
        spec.save(out)
        print(f"{spec.name} written to {out}")
        return 0
    from bench.design.hinf import SynthesisOptions, synthesize
    from bench.design.loop import LoopTiming

    opts = SynthesisOptions(load_kg=args.load, timing=None if args.no_delay else
                            LoopTiming(ts_s=ts_s), starts=args.starts, seed=args.seed)
    if args.criterion_only:
        opts = replace(opts, input_sensitivity_db=None, robust_models=())
    result = synthesize(opts, progress=not args.quiet, jobs=max(1, args.jobs))
    spec = catalog.hinf_spec(result.provenance(), args.afb, load, ts_s)
    spec.save(out)
    verdict = "meets" if result.gamma < 1 else "misses"
    print(f"{spec.name} written to {out}")
    print(f"gamma = {result.gamma:.4f} at {result.gamma_hz:.2f} Hz ({verdict} the paper's "
          f"criterion gamma < 1); delay-free model: {result.gamma_delay_free:.4f}; "
          f"|S_u|max at the plant input {result.input_sensitivity_db:.2f} dB")
    print(f"closed loop: largest pole real part {result.abscissa:.3g} rad/s (design model), "
          f"sampled-loop spectral radius {result.sampled_radius:.10f}")
    kept = sum(s.feasible for s in result.starts)
    where = ("the design model only: no bench check for a delay-free design" if args.no_delay
             else "the design model and the bench's sampled loop")
    print(f"{kept} of {len(result.starts)} starts stable ({where}); seed {args.seed}")
    if result.sampled_radius >= 1.0:
        print("warning: this controller is unstable on the bench's sampled loop")
    return 0


def _two_link(args: argparse.Namespace) -> int:
    from bench.controller.mimo import h2_spec, pid2_spec
    from bench.design.h2 import H2Options, design
    from drive_emulator.two_link import load_params

    ts_s = (args.ts_us or 1000.0) * 1e-6
    out: Path = args.out or Path(f"{args.kind}.json")
    writable_file(out, "controller file")
    params = load_params(args.params)
    if args.kind == "pid2":
        spec = pid2_spec(ts_s, limit_v=min(j.limit_v for j in params.joints))
        spec.save(out)
        print(f"pid2 written to {out}")
        return 0
    try:
        d = design(H2Options(q_op_deg=tuple(args.q_op_deg), order=args.order,
                             w1_eps=args.eps, ts_s=ts_s), params)
    except ValueError as err:
        raise ConfigError(f"H2 design failed: {err}") from err
    h2_spec(d).save(out)
    hsv = ", ".join(f"{v:.4g}" for v in d.balanced.hsv)
    checks = d.checks
    print(f"h2 written to {out}")
    print(f"Hankel singular values: {hsv}")
    print(f"reduced to {args.order} states by balanced residualization; DC gain kept "
          f"(truncation's DC gain differs by "
          f"{_rel_dc(d.full, d.truncated):.2e} relative)")
    print(f"controller: order {d.controller.k.nstates}, 2x2; ||T_zw||_2 = {d.controller.norm:.6g} "
          f"(Riccati) = {checks['closed_loop_h2_norm_gramian']:.6g} (closed-loop Gramian)")
    print(f"full 8th-order model in the loop: largest pole real part "
          f"{checks['full_model_closed_loop_abscissa']:.3g} rad/s; sampled loop "
          f"({ts_s * 1e6:g} us, one-cycle delay) spectral radius "
          f"{checks['sampled_radius_full_model']:.8f}")
    rf = d.reference_filter_info
    if rf:
        ov = rf["step_overshoot_pct_full_model"]
        print(f"reference filter: {rf['kind']}, pole {rf['pole_rad_s']:.4g} rad/s; continuous "
              f"step overshoot around the full model {ov['without'][0]:.2f} / "
              f"{ov['without'][1]:.2f} % without, {ov['with'][0]:.2f} / {ov['with'][1]:.2f} % "
              f"with (the design model: "
              f"{max(checks['step_overshoot_pct_design_model']):.2f} %)")
    eps = checks["eps_check"]
    print(f"eps / 10: H2 norm ratio {eps['h2_norm_ratio']:.6f}, loop gain change "
          f"{eps['max_rel_change_loop_gain_1rad_s']:.2e}")
    if checks["sampled_radius_full_model"] >= 1.0:
        print("warning: this controller is unstable on the bench's sampled loop")
        return 1
    return 0


def _rel_dc(a: object, b: object) -> float:
    import control
    import numpy as np

    ga, gb = np.asarray(control.dcgain(a)), np.asarray(control.dcgain(b))
    return float(np.linalg.norm(ga - gb) / np.linalg.norm(ga))
