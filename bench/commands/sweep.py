"""``hilbench sweep``: loads x controllers through the real bench, the table and Fig. 21."""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np

from bench.commands._args import (
    EXIT_CODES_HELP,
    EXIT_FAILED,
    EXIT_INVALID,
    integer,
    number,
    writable_dir,
)
from bench.config import BusConfig, add_bus_arguments, bus_config_from_args
from bench.design.names import LAWS
from bench.metrics import BAND_DEG
from protocols.errors import ConfigError

LOADS_KG = (15.0, 12.5, 10.0)
#: The four controllers of Fig. 21, each with the 2-DoF feedforward.
SWEEP_LAWS = ("2dof-ppi", "ppi-afb", "hinf", "hinf-afb")
LABELS = {"2dof-ppi": "P-PI", "ppi-afb": "P-PI+AFB", "hinf": "H-inf", "hinf-afb": "H-inf+AFB",
          "ppi": "P-PI (1-DoF)"}
#: Line styles of Fig. 21 (blue P-PI, dotted cyan P-PI+AFB, dashed magenta H-inf, red H-inf+AFB).
STYLES = {"2dof-ppi": ("C0", "-"), "ppi-afb": ("c", ":"), "hinf": ("m", "--"),
          "hinf-afb": ("r", "-"), "ppi": ("k", "-.")}


@dataclass(frozen=True)
class Cell:
    """One run of the sweep and what it gave."""

    load_kg: float
    law: str
    out_dir: Path
    metrics: dict[str, Any]
    error: str | None
    offline_max_counts: float | None


def add_subparser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``sweep``."""
    p = sub.add_parser(
        "sweep", help="run loads x controllers over the bus; table and Fig. 21",
        description="Run every load x controller through the real bench (drive emulator "
        "and controller processes over the bus), in parallel up to the core count, and "
        "write the table (overshoot, settling time into +-0.02 deg, IAE, peak torque per "
        "cell) and Fig. 21 (arm position per load, one line per controller). Each run is "
        "also simulated offline (bench.design.offline) and the largest difference of the "
        "arm encoder between the two is reported.",
        epilog=EXIT_CODES_HELP.replace("the run completed", "every run completed").replace(
            "a process failed", "a run failed"),
    )
    add_bus_arguments(p)
    p.add_argument("--loads", type=float, nargs="+", default=list(LOADS_KG),
                   choices=list(LOADS_KG), help="loads in kg (default: all three)")
    p.add_argument("--laws", nargs="+", default=list(SWEEP_LAWS), choices=list(LAWS),
                   help="controllers (default: %(default)s)")
    p.add_argument("--duration", type=number(gt=0, unit=" s"), default=1.0,
                   help="simulated seconds per run (default: %(default)s)")
    p.add_argument("--jobs", type=integer(ge=1), default=os.cpu_count() or 1,
                   help="runs in parallel (default: the core count, %(default)s)")
    p.add_argument("--out", type=Path, help="output directory (default: runs/sweep-<time>)")
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    p.set_defaults(func=_run)


def _run(args: argparse.Namespace) -> int:
    from bench.runner import Scenario

    out: Path = args.out or Path("runs") / f"sweep-{time.strftime('%Y%m%d-%H%M%S')}"
    bus = bus_config_from_args(args)
    for law in args.laws:
        Scenario(law=law, duration_s=args.duration)  # refuses a bad duration before any run
    writable_dir(out, "output directory")
    cells = sweep(args.loads, args.laws, args.duration, bus, out, args.jobs, not args.quiet)
    table = format_table(cells)
    print(table)
    claim = central_claim(cells)
    if claim:
        print(claim)
    (out / "sweep.md").write_text(table + ("\n\n" + claim if claim else "") + "\n")
    (out / "sweep.json").write_text(json.dumps([_cell_json(c) for c in cells], indent=1))
    fig = plot_fig21(out / "fig21.png", cells)
    print(f"table: {out / 'sweep.md'}, {out / 'sweep.json'}; Fig. 21: {fig}")
    if any(c.error for c in cells):
        return EXIT_FAILED
    return EXIT_INVALID if any(not c.metrics.get("verdict", {}).get("valid", True)
                               for c in cells) else 0


def sweep(loads: list[float], laws: list[str], duration_s: float, bus: BusConfig, out: Path,
          jobs: int = 1, progress: bool = True) -> list[Cell]:
    """Run every (load, law) over the bus; the cells in (load, law) order.

    The sweep is a matrix campaign (load x law) on the engine of ``hilbench test``
    (:mod:`bench.campaign`): each cell a whole ``hilbench run`` in its own processes.
    On the embedded bus every cell gets a private channel, so cells can go in
    parallel; on any other bus they share it, so they run one at a time.
    """
    from tqdm import tqdm

    from bench.campaign import Job, Outcome, run_local
    from bench.runner import Scenario

    if duration_s <= 0:
        raise ConfigError(f"duration {duration_s} s must be positive")
    grid = [(kg, law) for kg in loads for law in laws]
    parallel = bus.interface == "hilbench"
    out.mkdir(parents=True, exist_ok=True)
    matrix = {"plant.load": list(loads), "controller.law": list(laws)}
    work = []
    for i, (kg, law) in enumerate(grid):
        cell_bus = replace(bus, channel=f"sweep{os.getpid()}x{i}") if parallel else bus
        argv = ("--load", f"{kg:g}", "--law", law, "--duration", f"{duration_s:g}",
                *cell_bus.to_args())
        name = f"sweep[load={kg:g},law={law}]"
        record = {"path": None, "name": "sweep", "cell": name, "criteria": {},
                  "matrix": matrix, "values": {"plant": {"load": kg}, "controller": {"law": law},
                                               "clock": {"duration": duration_s}},
                  "argv": list(argv)}
        work.append(Job(i, name, argv, record, f"{law}-{kg:g}kg", str(out.resolve())))
    # No tqdm object at all without progress (even a disabled one may start
    # tqdm's monitor thread).
    bar = tqdm(total=len(grid), desc="sweep", unit="run", file=sys.stderr) if progress else None

    def done(_: Outcome) -> None:
        if bar is not None:
            bar.update(1)

    try:
        outcomes = run_local(work, jobs, lambda _: None if parallel else "bus", done)
    finally:
        if bar is not None:
            bar.close()
    cells = []
    for (kg, law), o in zip(grid, outcomes, strict=True):
        cell_dir = Path(o.out_dir)
        metrics = o.metrics or {}
        # Exit 3 (not valid) still measured something: the table says why.
        error = None if metrics and o.exit_code in (0, 3) else (o.error or
                                                                f"exit code {o.exit_code}")
        if not metrics:
            cells.append(Cell(kg, law, cell_dir, {}, error, None))
            continue
        scenario = Scenario(load_kg=kg, law=law, duration_s=duration_s)
        cells.append(Cell(kg, law, cell_dir, metrics, error,
                          _offline_difference(scenario, cell_dir)))
    return cells


def _offline_difference(scenario: Any, cell_dir: Path) -> float | None:
    """Largest |arm counts (bench) - arm counts (offline simulation)| of a run."""
    from bench.design import catalog
    from bench.design.loop import LoopTiming
    from bench.design.offline import simulate
    from bench.reference import SCurve
    from drive_emulator.plant import Load

    arm = _arm_series(cell_dir)
    if arm is None:
        return None
    load = Load.from_kg(scenario.load_kg)
    spec = catalog.build(scenario.law, Load.from_kg(scenario.ff_load_kg))
    sim = simulate(spec, load, scenario.duration_s,
                   SCurve(scenario.amplitude_deg, scenario.move_start_s, scenario.move_time_s),
                   LoopTiming(dead_time_s=scenario.dead_time_us * 1e-6))
    n = min(len(arm[1]), len(sim.arm_counts))
    return float(np.max(np.abs(arm[1][:n] - sim.arm_counts[:n])))


def _arm_series(cell_dir: Path) -> tuple[np.ndarray, np.ndarray, np.ndarray] | None:
    """Time (s), arm counts and reference (deg) of a run, from its recording."""
    from bench.recording import RecordingError, read_series

    path = cell_dir / "recording.mcap"
    if not path.exists():
        return None
    try:
        rows = read_series(path, "controller/state")
    except RecordingError:  # a run that failed before the controller published
        return None
    if not rows:
        return None
    return (np.array([r["time_s"] for r in rows]), np.array([r["arm_counts"] for r in rows]),
            np.array([r["ref_deg"] for r in rows]))


def format_table(cells: list[Cell]) -> str:
    """Markdown table of the sweep."""
    lines = ["| load | controller | overshoot (mdeg) | settling into ±0.02° (ms) | IAE (mdeg·s) "
             "| peak torque (Nm) | bench vs offline (counts) |",
             "|---:|---|---:|---:|---:|---:|---:|"]
    for c in cells:
        label = LABELS.get(c.law, c.law)
        if c.error or not c.metrics:
            lines.append(f"| {c.load_kg:g} kg | {label} | error: {c.error} | | | | |")
            continue
        m = c.metrics
        st = m.get("settling_time_s")
        off = "-" if c.offline_max_counts is None else f"{c.offline_max_counts:g}"
        over = m.get("overshoot_deg")
        verdict = m.get("verdict", {})
        mark = "" if verdict.get("valid", True) else " (not valid: " + ", ".join(
            verdict.get("reasons", [])) + ")"
        lines.append(f"| {c.load_kg:g} kg | {label}{mark} | "
                     f"{'n/a' if over is None else f'{over * 1000:.1f}'} | "
                     f"{'not settled' if st is None else f'{st * 1000:.1f}'} | "
                     f"{m['iae_deg_s'] * 1000:.2f} | {m['peak_torque_nm']:.3f} | {off} |")
    return "\n".join(lines)


def central_claim(cells: list[Cell]) -> str:
    """Whether H-inf + AFB beats P-PI in overshoot and settling at 12.5 and 10 kg."""
    by = {(c.load_kg, c.law): c.metrics for c in cells if c.metrics}
    verdicts = []
    for kg in (12.5, 10.0):
        a, b = by.get((kg, "hinf-afb")), by.get((kg, "2dof-ppi"))
        if a is None or b is None:
            continue
        sa = a["settling_time_s"] if a["settling_time_s"] is not None else math.inf
        sb = b["settling_time_s"] if b["settling_time_s"] is not None else math.inf
        oa = a["overshoot_deg"] if a["overshoot_deg"] is not None else math.inf
        ob = b["overshoot_deg"] if b["overshoot_deg"] is not None else math.inf
        over, settle = oa < ob, sa < sb
        verdicts.append(f"{kg:g} kg: overshoot {'better' if over else 'NOT better'}, "
                        f"settling {'better' if settle else 'NOT better'}")
    if not verdicts:
        return ""
    return "H-inf+AFB against P-PI (the paper's central claim): " + "; ".join(verdicts)


def plot_fig21(path: Path, cells: list[Cell]) -> Path:
    """Fig. 21: arm position per load, one line per controller, the ±0.02 deg band."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    loads = list(dict.fromkeys(c.load_kg for c in cells))
    fig, axes = plt.subplots(2, len(loads), figsize=(5 * len(loads), 7.5), squeeze=False,
                             sharex=True, gridspec_kw={"height_ratios": [1, 1.6]})
    for col, kg in enumerate(loads):
        top, zoom = axes[0][col], axes[1][col]
        target = None
        for c in (c for c in cells if c.load_kg == kg):
            series = _arm_series(c.out_dir)
            if series is None:
                continue
            t, counts, ref = series
            if target is None:
                top.plot(t, ref, "k", lw=0.6, alpha=0.5, label="reference")
            target = float(ref[-1])
            color, style = STYLES.get(c.law, ("k", "-"))
            arm = counts * 360.0 / 2**20
            for ax in (top, zoom):
                ax.plot(t, arm, color=color, ls=style, lw=1.3, label=LABELS.get(c.law, c.law))
        if target is not None:
            for ax in (top, zoom):
                ax.axhline(target + BAND_DEG, color="k", ls="--", lw=0.8)
                ax.axhline(target - BAND_DEG, color="k", ls="--", lw=0.8)
            zoom.set_ylim(target - 0.1, target + 0.25)
        top.set_title(f"{kg:g} kg")
        zoom.set_xlabel("time (s)")
        top.set_ylabel("arm position θa (deg)")
        zoom.set_ylabel("near the target (deg)")
        for ax in (top, zoom):
            ax.grid(alpha=0.3)
        zoom.legend(fontsize=8, loc="upper right")
    fig.suptitle("Fig. 21: arm position, 2° S-curve, ±0.02° band (dashed)")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
    return path


def _cell_json(c: Cell) -> dict[str, Any]:
    keep = ("verdict", "overshoot_deg", "overshoot_pct", "settled", "settling_time_s",
            "iae_deg_s", "peak_torque_nm", "final_error_deg", "late_cycles",
            "missing_rpdo_cycles")
    return {"load_kg": c.load_kg, "law": c.law, "controller": LABELS.get(c.law, c.law),
            "dir": str(c.out_dir), "error": c.error,
            "offline_max_abs_counts": c.offline_max_counts,
            **{k: c.metrics.get(k) for k in keep}}
