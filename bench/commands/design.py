"""``hilbench design``: write a controller file (P-PI, 2-DoF P-PI, with AFB, or H-inf)."""

from __future__ import annotations

import argparse
import os
from dataclasses import replace
from pathlib import Path

from bench.commands._args import integer, number, writable_file
from bench.design import catalog
from drive_emulator.plant import Load

#: Design name -> shipped law of the same controller.
KINDS = {"ppi": "ppi", "ff": "2dof-ppi", "afb": "ppi-afb", "hinf": "hinf"}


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
        "committed design instead).",
    )
    p.add_argument("kind", choices=list(KINDS), help="what to design")
    p.add_argument("--load", type=float, default=15.0, choices=[15.0, 12.5, 10.0],
                   help="load (kg) of the nominal model: feedforward, AFB gain and the "
                   "H-inf design model (default: %(default)s, as in the paper)")
    p.add_argument("--out", type=Path, help="controller file (default: <kind>.json)")
    p.add_argument("--ts-us", type=number(gt=0, unit=" us"), default=250.0,
                   help="sample time in microseconds")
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
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    load = Load.from_kg(args.load)
    ts_s = args.ts_us * 1e-6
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
