"""Checks that prove themselves: every deliberate drive bug fails ``hilbench conformance``.

Each mutant of :mod:`tests.mutants` runs as a real drive process (the
launcher applies one patch, then ``drive_emulator``'s main) on a private
embedded-bus channel with its broker; the real ``hilbench conformance``
CLI (its main with that command alone) runs the suite against it with
``--no-emulator`` and its JUnit report says which checks failed. The test
asserts that the checks the mutant names are among them. The unmutated drive, through the same
launcher, must pass the whole suite: the harness itself adds no failure.

A mutant's run covers the categories of the checks it names
(:func:`tests.mutants.categories_to_run`: the suite resets the node at
every category, so those checks run exactly as in the whole suite); bugs in
the resets and power-on values, and the unmutated drive, run the whole
suite; ``HILBENCH_MUTANT_WHOLE_SUITE=1`` runs the whole suite for every
mutant. The runs go ``HILBENCH_MUTANT_WORKERS`` at a time (default 3): a
suite run mostly waits on the bus, so three share two cores without slowing
the timing checks past their tolerances. ``HILBENCH_MUTANT_REPORT=FILE``
writes every run's failed checks as JSON (the table of docs/conformance.md).
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

import pytest

from bench.conformance import all_checks, select
from tests import mutants
from tests.mutants import MUTANTS, NO_MUTANT, NOT_REACHED, Mutant, MutantError, MutantRun

pytestmark = [pytest.mark.slow, pytest.mark.timeout(1200)]

ROOT = Path(__file__).resolve().parents[1]
WORKERS = int(os.environ.get("HILBENCH_MUTANT_WORKERS", "3"))
WHOLE = os.environ.get("HILBENCH_MUTANT_WHOLE_SUITE") == "1"


@pytest.fixture(scope="module")
def campaign(tmp_path_factory: pytest.TempPathFactory) -> dict[str, MutantRun | Exception]:
    names = [NO_MUTANT, *(m.name for m in MUTANTS)]
    start = time.monotonic()
    runs = mutants.run_campaign(names, tmp_path_factory.mktemp("mutants"), workers=WORKERS,
                                whole=WHOLE)
    report = os.environ.get("HILBENCH_MUTANT_REPORT")
    if report:
        # What docs/conformance.md's detection table is made from.
        Path(report).write_text(json.dumps({
            "workers": WORKERS, "whole": WHOLE, "wall_s": round(time.monotonic() - start, 1),
            "runs": {n: {"only": list(r.only), "returncode": r.returncode, "checks": r.checks,
                         "failed": sorted(r.failed), "duration_s": round(r.duration_s, 1)}
                     if isinstance(r, MutantRun) else {"error": repr(r)}
                     for n, r in runs.items()}}, indent=1))
    return runs


def _run(campaign: dict[str, MutantRun | Exception], name: str) -> MutantRun:
    run = campaign[name]
    if isinstance(run, Exception):
        raise run
    return run


# -- the table itself (no process) -------------------------------------------


def test_every_patch_applies_to_the_current_code() -> None:
    stale = []
    for m in MUTANTS:
        try:
            source = m.patched_source()
            compile(source, m.name, "exec")
        except (MutantError, SyntaxError) as err:
            stale.append(f"{m.name}: {err}")
    assert not stale, "\n".join(stale)


def test_mutants_name_existing_checks() -> None:
    names = [m.name for m in MUTANTS]
    assert len(names) == len(set(names)), "mutant names repeat"
    assert len(MUTANTS) >= 20
    assert NO_MUTANT not in names
    checks = {c.name for c in all_checks()}
    unknown = {(m.name, c) for m in MUTANTS for c in m.caught_by if c not in checks}
    assert not unknown, f"mutants expect checks the suite does not have: {sorted(unknown)}"
    assert all(m.caught_by for m in MUTANTS)


def test_every_check_is_reached_by_a_mutant_or_says_why_not() -> None:
    checks = {c.name for c in all_checks()}
    reached = {c for m in MUTANTS for c in m.caught_by}
    assert not set(NOT_REACHED) - checks, "NOT_REACHED lists checks that do not exist"
    assert not reached & set(NOT_REACHED), \
        f"reached, still listed as not reached: {sorted(reached & set(NOT_REACHED))}"
    orphans = checks - reached - set(NOT_REACHED)
    assert not orphans, f"checks no mutant makes fail (add one, or say why): {sorted(orphans)}"


def test_a_patch_that_no_longer_fits_is_refused(monkeypatch: pytest.MonkeyPatch) -> None:
    stale = Mutant("stale.fragment", "drive_emulator.node:DriveNode._on_nmt",
                   "if target in (0, self.node_id) and False:", "pass", "-", "nmt.addressing")
    with pytest.raises(MutantError, match="contains its fragment 0 times"):
        stale.apply()
    moved = Mutant("stale.target", "drive_emulator.node:DriveNode._no_such_method",
                   "x", "y", "-", "nmt.addressing")
    with pytest.raises(MutantError, match="no target"):
        moved.patched_source()
    # The launcher stops before the drive starts, with its own exit code.
    monkeypatch.setitem(mutants.BY_NAME, stale.name, stale)
    assert mutants.main([stale.name, "--node", "1"]) == mutants.EXIT_STALE


def test_the_launcher_refuses_an_unknown_mutant() -> None:
    proc = subprocess.run([sys.executable, "-m", "tests.mutants", "no.such.mutant"],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == mutants.EXIT_USAGE
    assert proc.stderr.strip() == "error: no mutant 'no.such.mutant'"


# -- the suite against each mutated drive ------------------------------------


def test_the_unmutated_drive_passes_the_whole_suite(
        campaign: dict[str, MutantRun | Exception]) -> None:
    run = _run(campaign, NO_MUTANT)
    assert run.only == ()
    assert run.returncode == 0, run.output
    assert run.checks == len(all_checks()) and not run.failed, run.output
    assert run.drive_alive, run.output


@pytest.mark.parametrize("mutant", MUTANTS, ids=lambda m: m.name)
def test_the_suite_catches_the_mutant(
        mutant: Mutant, campaign: dict[str, MutantRun | Exception]) -> None:
    run = _run(campaign, mutant.name)
    # A drive that crashed would fail everything and prove nothing.
    assert run.drive_alive, f"the drive died under {mutant.name}:\n{run.output}"
    assert run.returncode is not None, run.output  # the suite hung
    assert run.checks == len(select(all_checks(), run.only)), run.output
    assert run.returncode == 1, run.output
    missed = set(mutant.caught_by) - run.failed
    assert not missed, (f"{mutant.name} ({mutant.breaks}) survived {sorted(missed)}; "
                        f"failed: {sorted(run.failed)}\n{run.output}")
