"""Pass/fail criteria of a scenario, checked against a run's ``metrics.json``.

Each criterion of ``[criteria]`` is a limit (an upper bound unless said
otherwise); its result is ``{"name", "passed", "limit", "measured", "reason"}``
and all of them go under ``metrics.json["criteria"]``. A failed criterion fails
the run (exit code 1). A measured value that does not exist (no overshoot
because the arm never reached the target, no settling time because it never
settled) fails the criterion and the reason says so.

Relations (``[[relation]]``) compare one metric between two cells of a
matrix, e.g. the overshoot at 10 kg against the one at 15 kg (the paper's
Fig. 8): ``a`` and ``b`` pick the two cells among those matching ``where``.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

from bench.metrics import BAND_DEG

#: Upper-bound criteria: key -> (what, the metrics.json value, unit).
LIMITS: dict[str, tuple[str, Callable[[dict[str, Any]], float | None], str]] = {
    "overshoot_pct": ("overshoot", lambda m: m.get("overshoot_pct"), "%"),
    "overshoot_deg": ("overshoot", lambda m: m.get("overshoot_deg"), "deg"),
    "settling_time_s": ("settling time", lambda m: m.get("settling_time_s"), "s"),
    "iae_deg_s": ("IAE", lambda m: m.get("iae_deg_s"), "deg s"),
    "steady_state_error_deg": ("steady-state error",
                               lambda m: None if m.get("final_error_deg") is None
                               else abs(m["final_error_deg"]), "deg"),
    "peak_following_error_deg": ("peak following error",
                                 lambda m: m.get("peak_following_error_deg"), "deg"),
    "peak_torque_nm": ("peak torque (applied, at the drive)",
                       lambda m: m.get("peak_torque_applied_nm", m.get("peak_torque_nm")), "Nm"),
    "late_cycles": ("late cycles", lambda m: max(int(m.get("late_cycles", 0)),
                                                 int(m.get("missing_rpdo_cycles", 0))), ""),
    "bus_load_pct": ("peak bus load", lambda m: (m.get("bus_load") or {}).get("max_pct"), "%"),
}
#: Criteria that are not upper bounds.
OTHER = ("band_deg", "emcy", "modes")
#: Metrics a relation can compare (missing values count as infinite: worse than any).
RELATION_METRICS = ("overshoot_deg", "overshoot_pct", "settling_time_s", "iae_deg_s",
                    "peak_following_error_deg", "peak_torque_nm", "final_error_deg")


def check_criteria(criteria: Any) -> None:
    """Refuse unknown criteria and impossible limits: ``ValueError("KEY: reason")``."""
    if not isinstance(criteria, dict):
        raise ValueError(": must be a table")
    for key, value in criteria.items():
        if key in LIMITS or key == "band_deg":
            if isinstance(value, bool) or not isinstance(value, int | float):
                raise ValueError(f"{key}: must be a number, not {type(value).__name__}")
            if not math.isfinite(value) or value < 0 or (key == "band_deg" and value == 0):
                raise ValueError(f"{key}: {value} is impossible: need a finite number "
                                 f"{'> 0' if key == 'band_deg' else '>= 0'}")
            if key == "late_cycles" and not isinstance(value, int):
                raise ValueError(f"{key}: must be an integer")
        elif key == "emcy":
            ok = value == "none" or (isinstance(value, list) and all(
                isinstance(c, int) and not isinstance(c, bool) and 0 <= c <= 0xFFFF
                for c in value))
            if not ok:
                raise ValueError(f"{key}: use \"none\" or an array of EMCY error codes "
                                 "(0x0000..0xFFFF)")
        elif key == "modes":
            _check_modes(value)
        else:
            raise ValueError(f"{key}: unknown criterion (criteria: "
                             f"{', '.join([*LIMITS, *OTHER])})")


def _check_modes(value: Any) -> None:
    if not isinstance(value, dict):
        raise ValueError("modes: must be a table {resonances_hz, antiresonances_hz, rel}")
    extra = set(value) - {"resonances_hz", "antiresonances_hz", "rel", "band_hz"}
    if extra:
        raise ValueError(f"modes: unknown key {sorted(extra)[0]!r}")
    for k in ("resonances_hz", "antiresonances_hz", "band_hz"):
        v = value.get(k, [4.0, 120.0] if k == "band_hz" else [])
        if not isinstance(v, list) or not all(
                isinstance(x, int | float) and not isinstance(x, bool) and x > 0 for x in v):
            raise ValueError(f"modes: {k} must be an array of positive frequencies (Hz)")
    rel = value.get("rel", 0.03)
    if isinstance(rel, bool) or not isinstance(rel, int | float) or not 0 < rel < 1:
        raise ValueError("modes: rel must be a number in (0, 1)")


def _result(name: str, passed: bool, limit: Any, measured: Any, reason: str) -> dict[str, Any]:
    return {"name": name, "passed": bool(passed), "limit": limit, "measured": measured,
            "reason": reason}


def evaluate(criteria: dict[str, Any], metrics: dict[str, Any],
             out_dir: Path | None = None) -> list[dict[str, Any]]:
    """The result of every criterion on one run's metrics (and recording, for a band other
    than the metrics' and for modes)."""
    results = []
    band = float(criteria.get("band_deg", BAND_DEG))
    for key, limit in criteria.items():
        if key in LIMITS:
            what, get, unit = LIMITS[key]
            measured = get(metrics)
            if key == "settling_time_s" and band != BAND_DEG:
                measured = _settling(out_dir, metrics, band)
                what = f"settling time into ±{band:g} deg"
            if measured is None:
                why = {"overshoot_pct": "the arm never reached the target",
                       "overshoot_deg": "the arm never reached the target",
                       "settling_time_s": "the arm never settled into the band",
                       "bus_load_pct": "not measured (an external master's run takes it "
                                       "from the recording's bus/frames: keep telemetry on)",
                       }.get(
                           key, "not measured")
                results.append(_result(key, False, limit, None, f"{what}: {why}"))
                continue
            passed = measured <= limit
            results.append(_result(
                key, passed, limit, measured,
                f"{what} {measured:.6g} {unit} {'<=' if passed else '>'} limit {limit:g} "
                f"{unit}".replace("  ", " ")))
        elif key == "emcy":
            seen = metrics.get("emergencies", [])
            # A built-in run lists (cycle, code, ...) rows; an external master's run
            # counts them per code (hex keys, from the drive).
            codes = sorted({int(k, 16) for k in seen} if isinstance(seen, dict)
                           else {int(e[1]) for e in seen})
            want = [] if limit == "none" else sorted(set(limit))
            passed = codes == want
            shown = ", ".join(f"0x{c:04X}" for c in codes) or "none"
            results.append(_result(key, passed, limit, codes,
                                   f"EMCY codes seen: {shown}; expected: "
                                   f"{', '.join(f'0x{c:04X}' for c in want) or 'none'}"))
        elif key == "modes":
            results.extend(_modes(limit, out_dir))
    return results


def _controller_series(out_dir: Path | None) -> dict[str, Any] | None:
    import numpy as np

    from bench.recording import read_columns

    if out_dir is None or not (out_dir / "recording.mcap").exists():
        return None
    cols = read_columns(out_dir / "recording.mcap", "controller/state")
    return {k: np.asarray(cols[k]) for k in cols.dtype.names or ()}


def _drive_series(out_dir: Path | None, metrics: dict[str, Any]) -> Any:
    """The scored drive series of an external master's run (None without its files)."""
    from bench.records import load_record
    from bench.scoring import Reference, drive_series

    if out_dir is None or not (out_dir / "drive.rec").exists() \
            or not (out_dir / "reference.csv").exists():
        return None
    duration = (metrics.get("scenario") or {}).get("duration_s")
    with load_record(out_dir / "drive.rec") as drive:
        return drive_series(drive, Reference.read_csv(out_dir / "reference.csv"), duration)


def _settling(out_dir: Path | None, metrics: dict[str, Any], band: float) -> float | None:
    import numpy as np

    if (metrics.get("master") or {}).get("kind") == "external":
        # No controller channel: the drive's truth, as the run was scored.
        series = _drive_series(out_dir, metrics)
        if series is None:
            return None
        t, arm, ref_end = series.time_s, series.arm_deg, float(series.ref_deg[-1])
    else:
        s = _controller_series(out_dir)
        if s is None:
            return None
        t, arm = s["time_s"], s["arm_counts"] * 360.0 / 2**20
        ref_end = float(s["ref_deg"][-1])
    error = np.abs(arm - ref_end)
    outside = np.nonzero(error > band)[0]
    start = float((metrics.get("scenario") or {}).get("move_start_s", 0.0))
    if len(outside) == 0:
        return 0.0
    if outside[-1] == len(error) - 1:
        return None
    return float(t[outside[-1] + 1] - start)


def _modes(spec: dict[str, Any], out_dir: Path | None) -> list[dict[str, Any]]:
    """Resonances and anti-resonances of torque -> motor angle, from the recording."""
    from bench.identify import frequency_response, modes

    s = _controller_series(out_dir)
    if s is None:
        return [_result("modes", False, spec, None, "no recording to identify the modes from")]
    # The command of cycle k acts one cycle (SYNC latch) + L later: a delay is phase only.
    tau = s["tau_cmd_nm"][:-2]
    theta = s["motor_counts"][2:] * 2 * math.pi / 2**17
    ts = float(s["time_s"][1] - s["time_s"][0])
    f, h = frequency_response(tau, theta, ts, nperseg=len(tau) - 1)
    band = spec.get("band_hz", [4.0, 120.0])
    peaks, notches = modes(f, h, (float(band[0]), float(band[1])))
    rel = float(spec.get("rel", 0.03))
    out = []
    for name, found, want in (("resonances_hz", peaks, spec.get("resonances_hz", [])),
                              ("antiresonances_hz", notches, spec.get("antiresonances_hz", []))):
        if not want:
            continue
        measured = [round(x, 3) for x in found]
        ok = len(found) == len(want) and all(
            abs(m - w) <= rel * w for m, w in zip(found, want, strict=True))
        out.append(_result(f"modes.{name}", ok, {"expected": want, "rel": rel}, measured,
                           f"identified {measured} Hz against {want} Hz within "
                           f"{100 * rel:g} %" + ("" if ok else ": NOT within")))
    return out


def relation_value(metrics: dict[str, Any], metric: str) -> float:
    """A metric for a relation: missing (never settled, ...) is infinitely bad."""
    value = metrics.get(metric)
    if metric == "peak_torque_nm":
        value = metrics.get("peak_torque_applied_nm", value)
    return math.inf if value is None else float(value)


def evaluate_relation(rel: dict[str, Any], cells: list[tuple[dict[str, Any], dict[str, Any]]]
                      ) -> list[dict[str, Any]]:
    """Check a relation over cells given as (matrix values, metrics); one result per pair."""
    from bench.scenario import _flatten

    where, a, b = (_flatten(rel.get(k, {})) for k in ("where", "a", "b"))
    op, factor, metric = rel.get("op", "<"), float(rel.get("factor", 1.0)), rel["metric"]
    name = rel.get("name") or f"{metric} {op} {factor:g} x"
    results = []
    for values, metrics in cells:
        if any(values.get(k) != v for k, v in {**where, **a}.items()):
            continue
        partner_values = {**values, **b}
        partner = next((m for v, m in cells if v == partner_values), None)
        label = ",".join(f"{k.rpartition('.')[2]}={v}" for k, v in values.items()
                         if k not in a)
        if partner is None or not metrics or not partner:
            results.append(_result(f"{name} [{label}]" if label else name, False, None, None,
                                   "a cell of the pair did not run"))
            continue
        x, y = relation_value(metrics, metric), relation_value(partner, metric)
        passed = x < factor * y if op == "<" else x > factor * y
        results.append(_result(
            f"{name} [{label}]" if label else name, passed, f"{op} {factor:g} x {y:.6g}",
            x, f"{metric} {x:.6g} ({_sel(a)}) {'is' if passed else 'is NOT'} {op} "
            f"{factor:g} x {y:.6g} ({_sel(b)})"))
    return results


def _sel(sel: dict[str, Any]) -> str:
    return ", ".join(f"{k.rpartition('.')[2]}={v}" for k, v in sel.items())


def apply(metrics: dict[str, Any], results: list[dict[str, Any]]) -> bool:
    """Put the results into ``metrics`` (``criteria``, and the verdict's
    ``failed_criteria``); True if all passed."""
    metrics["criteria"] = results
    failed = [r["name"] for r in results if not r["passed"]]
    v = metrics.setdefault("verdict", {"valid": True, "reasons": [], "notes": [],
                                       "explanations": {}})
    v["failed_criteria"] = failed
    if failed:
        v.setdefault("explanations", {})["criteria"] = "; ".join(
            r["reason"] for r in results if not r["passed"])
    return not failed
