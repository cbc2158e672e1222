"""``hilbench analyze``: Table 6, robust stability over the loads, Figs 13-17."""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path
from typing import Any

from bench.commands._args import existing_file, integer, writable_dir
from protocols.errors import ConfigError

#: What the paper's Table 6 numbers do not tell and how ours differ; printed
#: under the table (docs/design.md has the long form).
EXPLANATION = """\
Where the loop is broken: Table 6's S is eq (12), the sensitivity of the arm-position loop
with the velocity loop closed, so its margins belong to that break point. An H-inf design
to the paper's criterion alone (tests/data/hinf-criterion-only.json, gamma 0.955) gives
GM 23.7 dB, PM 74.0 deg, |S| 1.67 dB, |T| 0.000 dB there (delay-free): the paper's H-inf
column. The shipped design trades some of that (GM 16.9 dB, |S| 2.2 dB) for stability at
every load and 6 dB of plant-input sensitivity, which the criterion alone does not give.
Why the P-PI column differs: at the same break point Table 2 / Table 4 give GM 4.6 dB,
PM 21 deg, |S| 11.8 dB even without delay, and no other break point gives the paper's
numbers (plant input: PM 12 deg and a gain-reduction margin of -6.5 dB; velocity loop
alone: PM 49 deg). Even a rigid arm of the same inertia gives only PM 44.5 deg, |T| 3 dB:
with Kvp / J = 32 rad/s against Kpp = 25 rad/s the velocity loop is barely faster than
the position loop, so Table 4's gains cannot give |T|max = 1.05 dB on Table 2's inertia.
The paper's P-PI figures must come from another plant or other gain units than its tables
state; the bench's poorly damped 5.4 Hz P-PI response is what the tables give.
See docs/design.md."""


def add_subparser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``analyze``."""
    p = sub.add_parser(
        "analyze", help="robustness of P-PI and H-inf: Table 6, loads, Figs 13-17",
        description="Print the robustness table of the paper's Table 6 (gain and phase "
        "margin, |S|max, |T|max) for P-PI and H-inf beside the paper's numbers, in three "
        "views of the loop (delay-free continuous, continuous with the bench's delay, the "
        "bench's sampled loop), the stability and margins for each load and on a grid over "
        "(Jl, K2), and write Figs 13-17 and the grid as PNGs.",
    )
    p.add_argument("--hinf", type=Path,
                   help="H-inf controller file from `hilbench design hinf` (default: the "
                   "committed design)")
    p.add_argument("--out", type=Path, default=Path("analysis"),
                   help="directory for the PNGs and analysis.json (default: %(default)s)")
    p.add_argument("--grid", type=integer(ge=2, le=200), default=7,
                   help="points per axis of the (Jl, K2) grid (default: %(default)s)")
    p.add_argument("--no-plots", action="store_true", help="tables only")
    p.add_argument("--full-order", action="store_true",
                   help="also run full-order control.hinfsyn on the same weights and verify "
                   "each result on the closed loop")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from bench.design import analysis as an
    from bench.design.hinf import HinfController, hinf_norm, input_sensitivity_peak
    from bench.design.loop import LoopTiming
    from drive_emulator.plant import Load, arm_params

    if args.hinf is not None:
        existing_file(args.hinf, "H-inf controller file")
    design = _design(args.hinf)
    writable_dir(args.out, "output directory")
    cands = [an.ppi_candidate(), an.ppi_candidate(afb=True), an.hinf_candidate(design),
             an.hinf_candidate(design, afb=True)]
    rows = an.table6([cands[0], cands[2]])
    print(an.format_table6(rows))
    print()
    diffs = an.differences(rows)
    if diffs:
        print("Differences from the paper (bench-delay view):")
        for d in diffs:
            print(f"  {d}")
    print(EXPLANATION)

    controller = HinfController.from_dict(design["k1_k2"])
    p = arm_params(Load.KG15)
    gamma, w_peak = hinf_norm(controller, p, LoopTiming())
    gamma_free, _ = hinf_norm(controller, p, None)
    su, _ = input_sensitivity_peak(controller, p, LoopTiming())
    print()
    print(f"H-inf design: gamma = ||T_zw||_inf = {gamma:.4f} at {w_peak / (2 * math.pi):.2f} Hz "
          f"with the bench delay, {gamma_free:.4f} delay-free "
          f"({'meets' if gamma < 1 else 'misses'} gamma < 1); |S_u|max at the plant input "
          f"{20 * math.log10(su):.2f} dB; K1, K2 poles (rad/s): "
          + ", ".join(f"{z:.4g}" for z in (*controller.poles()[0], *controller.poles()[1])))

    print("\nRobust stability per load (bench-delay margins; 'bench' = the sampled loop; the "
          "H-inf near-integrators put a pole just inside z = 1):")
    print(f"{'controller':10s} {'load':>5s} | {'GM dB':>7s} {'PM deg':>7s} {'|S| dB':>7s} | "
          f"{'input GM':>8s} {'PM':>6s} | bench (spectral radius)")
    per_load: list[dict[str, Any]] = []
    for c in cands:
        for load in Load:
            r = an.robustness(c, load)
            per_load.append(_row(r))
            print(f"{c.name:10s} {load.kg:5g} | {r.arm.gm_db:7.2f} {r.arm.pm_deg:7.2f} "
                  f"{r.s_max_db:7.2f} | {r.plant_input.gm_db:8.2f} {r.plant_input.pm_deg:6.2f} | "
                  f"{'stable' if r.stable else 'UNSTABLE'} ({_radius(r.sampled_radius)})")

    print(f"\n(Jl, K2) grid, {args.grid} x {args.grid} points between the 10 kg and 15 kg values:")
    grids = {}
    for c in cands:
        pts = an.load_grid(c, args.grid)
        grids[c.name] = pts
        stable = [g for g in pts if g.radius < 1]
        worst = (f"worst GM {min(g.gm_db for g in stable):.2f} dB, worst PM "
                 f"{min(g.pm_deg for g in stable):.2f} deg") if stable else ""
        print(f"  {c.name:10s} stable at {len(stable)} of {len(pts)} points; {worst}")

    if args.full_order:
        _full_order()
    args.out.mkdir(parents=True, exist_ok=True)
    if not args.no_plots:
        files = an.write_figures(args.out, cands)
        files.append(an.plot_grid(args.out / "robust_grid.png", grids))
        print("\nfigures: " + ", ".join(str(f) for f in files))
    summary = {"table6": [_row(r) for r in rows], "paper_table6": an.PAPER_TABLE6,
               "per_load": per_load, "hinf_gamma": gamma, "hinf_gamma_delay_free": gamma_free,
               "grid": {k: [vars(g) for g in v] for k, v in grids.items()}}
    (args.out / "analysis.json").write_text(json.dumps(summary, indent=1, default=float))
    return 0


def _design(path: Path | None) -> dict[str, Any]:
    from bench.controller.laws import ControllerSpec
    from bench.design import catalog

    if path is None:
        design: dict[str, Any] = catalog.committed_hinf()["provenance"]["design"]
        return design
    spec = ControllerSpec.load(path)
    if "design" not in spec.provenance or "k1_k2" not in spec.provenance["design"]:
        raise ConfigError(f"{path} is no H-inf design (no K1, K2 in its provenance)")
    design = spec.provenance["design"]
    return design


def _row(r: Any) -> dict[str, Any]:
    return {"controller": r.controller, "view": r.view, "load_kg": r.load_kg,
            "gm_db": r.arm.gm_db, "pm_deg": r.arm.pm_deg, "s_max_db": r.s_max_db,
            "t_max_db": r.t_max_db, "input_gm_db": r.plant_input.gm_db,
            "input_gm_lower_db": r.plant_input.gm_lower_db,
            "input_pm_deg": r.plant_input.pm_deg, "sampled_radius": r.sampled_radius}


def _full_order() -> None:
    from bench.design.hinf import full_order

    print("\nFull-order control.hinfsyn (delay-free generalized plant + control weight "
          "eps w2 (s + w1) / (s + w2)):")
    print(f"{'eps, w1, w2':>22s} | {'gamma returned':>14s} {'verified':>10s} | order "
          f"{'max Re pole':>11s} {'fastest':>9s} | bench")
    for r in full_order():
        cw = ", ".join(f"{x:g}" for x in r.control_weight)
        if r.error:
            print(f"{cw:>22s} | failed: {r.error}")
            continue
        bench = "stable" if r.sampled_radius < 1 else "UNSTABLE"
        print(f"{cw:>22s} | {r.gamma_returned:14.4f} {r.gamma_verified:10.4g} | {r.order:5d} "
              f"{r.max_pole_real:11.3g} {r.fastest_pole_rad_s:9.3g} | {bench}")
    print("(verified = ||T_zw||_inf of the z row recomputed on the closed loop; the Nyquist "
          "frequency is 12566 rad/s)")


def _radius(r: float) -> str:
    return f"{r:.7f}" if abs(1.0 - r) > 1e-6 else f"1 {'-' if r < 1 else '+'} {abs(1 - r):.1e}"
