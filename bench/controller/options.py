"""Command-line options shared by the controller process and ``hilbench run``."""

from __future__ import annotations

import argparse
from pathlib import Path

from bench.commands._args import number
from bench.design import names
from bench.reference import CsvReference, parse_reference

LOADS_KG = [15.0, 12.5, 10.0]
#: The two-link arm's laws (bench.controller.mimo.MIMO_LAWS).
TWO_LINK_LAWS = ("h2", "pid2")


def reference_spec(text: str) -> str:
    """An argparse type: a ``--reference`` spec that :func:`parse_reference` accepts.

    A CSV file's path is made absolute, so that a child process started elsewhere finds it.
    """
    try:
        ref = parse_reference(text)
    except ValueError as err:
        raise argparse.ArgumentTypeError(str(err)) from None
    if isinstance(ref, CsvReference):
        return f"csv:path={ref.path}"
    return text.strip()


def add_scenario_arguments(p: argparse.ArgumentParser) -> None:
    """The law, the feedforward's load, the move and the clock."""
    law = p.add_mutually_exclusive_group()
    law.add_argument("--law", choices=names.LAWS + names.EXCITATIONS + TWO_LINK_LAWS,
                     default="2dof-ppi",
                     help="control law: ppi = 1-DoF P-PI, 2dof-ppi = P-PI + co-prime "
                     "feedforward; chirp = open-loop torque sweep for identification; "
                     "h2, pid2: the two-link arm's MIMO laws (--robot two-link) "
                     "(default: %(default)s)")
    law.add_argument("--controller", type=Path, help="controller file from `hilbench design`")
    p.add_argument("--ff-load", type=float, default=15.0, choices=LOADS_KG,
                   help="load (kg) the feedforward model is built for (default: %(default)s, "
                   "as in the paper)")
    p.add_argument("--duration", type=number(gt=0, unit=" s"), default=1.0,
                   help="simulated seconds after the drive is enabled (default: %(default)s)")
    # A move is at most a few turns of the arm: beyond that the counts of the arm
    # encoder (INTEGER32, 2^20 per turn) would wrap within the run.
    p.add_argument("--amplitude-deg", type=number(ge=-3600, le=3600, unit=" deg"), default=2.0,
                   help="arm move in degrees, negative moves back (default: %(default)s)")
    p.add_argument("--move-time", type=number(gt=0, unit=" s"), default=0.1,
                   help="duration of the S-curve move in s (default: %(default)s)")
    p.add_argument("--move-start", type=number(ge=0, unit=" s"), default=0.01,
                   help="start of the move in s after enable (default: %(default)s)")
    p.add_argument("--reference", type=reference_spec, metavar="SPEC",
                   help="another reference than the S-curve of --amplitude-deg, --move-start "
                   "and --move-time (which it replaces): KIND[:KEY=VALUE,...] with KIND "
                   "scurve, trapezoid, step, sine, sequence or csv, e.g. "
                   "'step:amplitude=0.5,start=0.01', 'sine:amplitude=0.5,freq=2', "
                   "'sequence:segments=scurve/2/0.1;hold//0.2;trapezoid/0/0.1', "
                   "'csv:path=ref.csv' (docs/scenarios.md)")
    p.add_argument("--clock", choices=["lockstep", "realtime"], default="lockstep",
                   help="lockstep (default, deterministic) or realtime SYNC pacing")
