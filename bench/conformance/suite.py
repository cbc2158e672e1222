"""Running the suite: check by check, category by category, into a report.

The CiA 402 checks run only on a node whose device type (0x1000, bits 0-15)
says CiA 402; on any other profile they all skip with that one reason.
Each category starts from a freshly reset node (NMT reset node, boot-up
awaited), so that a check that fails half-way cannot spoil the next
category. A check that raises fails with the reason: :class:`CheckFailed`
says it in its own words, an unexpected SDO abort or a bus error is reported
as such; nothing a node does stops the suite.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable
from dataclasses import dataclass, field
from os import PathLike
from pathlib import Path

import can

from bench.conformance.checks._common import PROFILE_CIA402
from bench.conformance.client import Tester
from bench.conformance.registry import CATEGORIES, Check, EdsFile, all_checks, select
from bench.conformance.result import CheckFailed, Result, fail, skip
from protocols.errors import ConfigError, HilBenchError, SdoAbortedError
from protocols.od import EDS_PATH, load_file


@dataclass(frozen=True)
class CaseResult:
    """One check's outcome and how long it took (s)."""

    check: Check
    result: Result
    duration_s: float


@dataclass
class SuiteResult:
    """A whole run of the suite."""

    node_id: int
    eds_path: Path
    cases: list[CaseResult] = field(default_factory=list)
    duration_s: float = 0.0

    @property
    def passed(self) -> bool:
        """True if no check failed (skips are fine)."""
        return all(c.result.passed for c in self.cases)

    @property
    def failed(self) -> int:
        """Number of failed checks."""
        return sum(1 for c in self.cases if not c.result.passed)

    @property
    def skipped(self) -> int:
        """Number of skipped checks."""
        return sum(1 for c in self.cases if c.result.skipped)

    def by_category(self) -> dict[str, list[CaseResult]]:
        """The cases grouped by category, in suite order."""
        groups: dict[str, list[CaseResult]] = {}
        for case in self.cases:
            groups.setdefault(case.check.category, []).append(case)
        return groups

    def table(self, width: int = 0) -> str:
        """The report as a text table (reasons cut to ``width`` characters if > 0)."""
        rows = [("category", "check", "result", "time", "reason")]
        for c in self.cases:
            reason = c.result.reason
            if width and len(reason) > width:
                reason = reason[: width - 3] + "..."
            rows.append((c.check.category, c.check.name, c.result.status,
                         f"{c.duration_s:.2f} s", reason))
        widths = [max(len(r[i]) for r in rows) for i in range(4)]
        lines = ["  ".join(r[i].ljust(widths[i]) for i in range(4)) + "  " + r[4] for r in rows]
        lines.insert(1, "  ".join("-" * w for w in widths) + "  " + "-" * 6)
        passed = len(self.cases) - self.failed - self.skipped
        lines.append(f"{len(self.cases)} checks on node {self.node_id}: {passed} passed, "
                     f"{self.skipped} skipped, {self.failed} failed in {self.duration_s:.1f} s")
        return "\n".join(lines)


def run_check(check: Check, bus: can.BusABC, node_id: int, eds: EdsFile) -> CaseResult:
    """Run one check; any exception becomes a failure with its reason."""
    start = time.monotonic()
    try:
        not_a_drive = _not_a_drive(check, bus, node_id)
        result = skip(not_a_drive) if not_a_drive else check(bus, node_id, eds)
    except CheckFailed as err:
        result = fail(err.reason)
    except SdoAbortedError as err:
        result = fail(f"unexpected {err}")
    except (HilBenchError, can.CanError, OSError) as err:
        result = fail(f"{type(err).__name__}: {err}")
    return CaseResult(check, result, time.monotonic() - start)


def _not_a_drive(check: Check, bus: can.BusABC, node_id: int) -> str | None:
    """Why a CiA 402 check does not apply (the profile in 0x1000), or None."""
    if check.category != "CiA 402":
        return None
    device_type = Tester(bus, node_id).read_uint(0x1000)
    if device_type & 0xFFFF == PROFILE_CIA402:
        return None
    return (f"device type 0x1000 = 0x{device_type:08X}: profile {device_type & 0xFFFF}, "
            "not CiA 402 (drives): the CiA 402 checks do not apply")


def _load(path: Path, node_id: int) -> EdsFile:
    return EdsFile(path, load_file(path, node_id))


def run_suite(
    bus: can.BusABC,
    node_id: int,
    eds_path: str | PathLike[str] | None = None,
    *,
    only: Iterable[str] = (),
    skip_patterns: Iterable[str] = (),
    motion: bool = True,
    progress: Callable[[CaseResult], None] | None = None,
) -> SuiteResult:
    """Run the selected checks against node ``node_id`` on ``bus``.

    Parameters
    ----------
    bus : can.BusABC
        An open bus; the suite is the only master on it while it runs.
    node_id : int
    eds_path : path, optional
        The node's EDS; default the bundled ``hilbench_drive.eds``.
    only, skip_patterns : iterable of str
        Shell patterns on check names or categories (``sdo.abort.*``, ``PDO``).
    motion : bool
        Run the checks that move the motor (CiA 402 modes).
    progress : callable, optional
        Called with each :class:`CaseResult` as it completes.
    """
    path = Path(eds_path) if eds_path is not None else EDS_PATH
    checks = select(all_checks(), only, skip_patterns)
    if not motion:
        checks = [c for c in checks if not c.moves]
    suite = SuiteResult(node_id, path)
    start = time.monotonic()

    def record(case: CaseResult) -> None:
        suite.cases.append(case)
        if progress is not None:
            progress(case)

    try:
        eds = _load(path, node_id)
    except ConfigError as err:
        for c in checks:
            reason = f"the EDS does not load: {err}"
            record(CaseResult(c, fail(reason) if c.name == "eds.loads" else skip(reason), 0.0))
        suite.duration_s = time.monotonic() - start
        return suite
    for category in CATEGORIES:
        group = [c for c in checks if c.category == category]
        if not group:
            continue
        booted: str | None = None
        if category != "EDS":
            try:
                Tester(bus, node_id).reset_node()
            except (CheckFailed, HilBenchError, can.CanError, OSError) as err:
                booted = str(err)
        for c in group:
            if booted is not None:
                record(CaseResult(c, fail(f"node not reset for the category: {booted}"), 0.0))
            else:
                record(run_check(c, bus, node_id, eds))
    suite.duration_s = time.monotonic() - start
    return suite
