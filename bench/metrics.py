"""Step-response metrics of a run, computed from the arm position, and its verdict.

A run is a valid measurement unless the loop ran away from the target
(``diverged``), the torque sat at its limit for most of the run
(``saturated_fraction`` above :data:`MAX_SATURATED_FRACTION`), too many cycles
ran late (``late_cycles``, real time: without their samples, or without their
command at the drive; above :data:`MAX_LATE_FRACTION` unless configured)
or the samples are not finite: then its numbers describe the limit, not the controller, and
``hilbench run`` exits with 3. A run that never reaches the band or does not
settle within its duration is a valid measurement of a slow loop and is only
noted (``never_reached_band``, ``not_settled``).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass
from typing import Any

import numpy as np

#: Accuracy band of the paper's experiments (deg at the arm).
BAND_DEG = 0.02
#: Above this share of cycles with the torque at its limit a run measures the limit.
MAX_SATURATED_FRACTION = 0.5
#: Above this share of late cycles (real time: samples that missed their cycle at
#: the master, or commands that missed their SYNC at the drive) the loop ran on
#: held data and the run measures the host, not the controller.
MAX_LATE_FRACTION = 0.01
#: A torque within this share of the limit counts as at the limit (the drive's
#: per-mille quantization of 0x6071 puts a clamped command just below it).
SATURATION_MARGIN = 1e-3


@dataclass(frozen=True)
class MoveMetrics:
    """How well the arm followed one point-to-point move.

    Attributes
    ----------
    target_deg : final reference (deg)
    overshoot_deg : largest excursion beyond the target, in the move's direction (deg,
        >= 0); None if the arm never reached the target (no overshoot can be measured)
    overshoot_pct : the same in percent of the move (None likewise)
    reached_band : whether the arm was ever inside +-band of the target
    settled : whether the arm is inside +-band at the end and stays there
    settling_time_s : from the start of the move until the arm enters the band
        for good (s); None if it never does
    iae_deg_s : integral of |reference - arm| over the run (deg s)
    peak_following_error_deg : largest |reference - arm| over the run (deg)
    peak_torque_nm : largest |commanded torque| (Nm)
    final_error_deg : error at the end of the run (deg)
    max_error_after_move_deg : largest |arm - target| after the reference stopped (deg)
    diverged : after the move the error grows (its largest value over the second half
        of the rest of the run beats the first half's) and ends beyond the move's
        amplitude (at least 10 bands): the arm runs away; or a sample is not finite
    saturated_fraction : share of cycles with |torque| at the limit (None without a limit)
    """

    target_deg: float
    overshoot_deg: float | None
    overshoot_pct: float | None
    reached_band: bool
    settled: bool
    settling_time_s: float | None
    iae_deg_s: float
    peak_following_error_deg: float
    peak_torque_nm: float
    final_error_deg: float
    max_error_after_move_deg: float
    diverged: bool
    saturated_fraction: float | None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return asdict(self)


def move_metrics(
    time_s: np.ndarray,
    arm_deg: np.ndarray,
    ref_deg: np.ndarray,
    torque_nm: np.ndarray,
    move_start_s: float,
    band_deg: float = BAND_DEG,
    move_end_s: float | None = None,
    torque_limit_nm: float | None = None,
    applied_torque_nm: np.ndarray | None = None,
) -> MoveMetrics:
    """Metrics of a move whose reference ends at ``ref_deg[-1]``.

    Parameters
    ----------
    time_s, arm_deg, ref_deg, torque_nm : per-cycle samples (s, deg, deg, Nm)
    move_start_s : when the move starts (s)
    band_deg : accuracy band half-width (deg)
    move_end_s : when the reference stops (s); default: its last change
    torque_limit_nm : the drive's torque limit (Nm), for ``saturated_fraction``
    applied_torque_nm : the torque the drive applied per cycle (Nm), judged against the
        limit instead of ``torque_nm`` when given (the drive's side is the truth)
    """
    if len(time_s) < 2:
        raise ValueError("a run needs at least two cycles for metrics")
    target = float(ref_deg[-1])
    start = float(ref_deg[0])
    direction = 1.0 if target >= start else -1.0
    amplitude = abs(target - start)
    finite = bool(np.all(np.isfinite(arm_deg)) and np.all(np.isfinite(torque_nm)))
    error = np.nan_to_num(arm_deg - target, nan=np.inf)
    beyond = float(np.max(direction * error))
    # Short of the target by more than the band all run long: there is nothing to overshoot.
    reached = beyond >= -band_deg
    overshoot = max(0.0, beyond) if reached else None
    outside = np.nonzero(np.abs(error) > band_deg)[0]
    reached_band = len(outside) < len(error)
    if len(outside) == 0:
        settled, settling = True, 0.0
    elif outside[-1] == len(error) - 1:
        settled, settling = False, None
    else:
        settled = True
        settling = float(time_s[outside[-1] + 1] - move_start_s)
    if move_end_s is None:
        moving = np.nonzero(np.diff(ref_deg))[0]
        move_end_s = float(time_s[moving[-1] + 1]) if len(moving) else float(time_s[0])
    after = np.abs(error[time_s >= move_end_s])
    max_after = float(np.max(after)) if len(after) else float(np.max(np.abs(error)))
    half = len(after) // 2
    growing = half >= 2 and float(np.max(after[half:])) > float(np.max(after[:half]))
    diverged = not finite or (growing and float(np.max(after[half:])) > max(amplitude,
                                                                           10 * band_deg))
    saturated = None
    if torque_limit_nm is not None:
        tau = torque_nm if applied_torque_nm is None else applied_torque_nm
        at_limit = np.abs(tau) >= torque_limit_nm * (1.0 - SATURATION_MARGIN)
        saturated = float(np.count_nonzero(at_limit) / len(tau))
    dt = float(np.median(np.diff(time_s)))
    return MoveMetrics(
        target_deg=target,
        overshoot_deg=overshoot,
        overshoot_pct=(100.0 * overshoot / amplitude if amplitude else 0.0)
        if overshoot is not None else None,
        reached_band=bool(reached_band),
        settled=settled,
        settling_time_s=settling,
        iae_deg_s=float(np.sum(np.abs(ref_deg - arm_deg)) * dt),
        peak_following_error_deg=float(np.max(np.abs(np.nan_to_num(ref_deg - arm_deg,
                                                                     nan=np.inf)))),
        peak_torque_nm=float(np.max(np.abs(torque_nm))),
        final_error_deg=float(error[-1]),
        max_error_after_move_deg=max_after,
        diverged=bool(diverged),
        saturated_fraction=saturated,
    )


def verdict(m: MoveMetrics, closed_loop: bool = True,
            max_saturated_fraction: float = MAX_SATURATED_FRACTION,
            late_fraction: float = 0.0,
            max_late_fraction: float = MAX_LATE_FRACTION) -> dict[str, Any]:
    """Whether the run is a valid measurement, and why not.

    Returns ``{"valid": bool, "reasons": [code, ...], "notes": [code, ...],
    "explanations": {code: text}}``: ``reasons`` make the run invalid
    (``diverged``, ``saturated_fraction``), ``notes`` do not (``never_reached_band``,
    ``not_settled``). An open-loop run (``closed_loop`` false: an identification
    chirp) is judged on saturation and lateness alone. ``late_fraction`` is the share
    of cycles that ran late (``late_cycles``, above ``max_late_fraction``).
    """
    reasons: list[str] = []
    notes: list[str] = []
    text: dict[str, str] = {}
    if closed_loop and m.diverged:
        reasons.append("diverged")
        text["diverged"] = (f"the arm runs away from the target: |error| up to "
                            f"{m.max_error_after_move_deg:.4g} deg after the move, growing")
    if m.saturated_fraction is not None and m.saturated_fraction > max_saturated_fraction:
        reasons.append("saturated_fraction")
        text["saturated_fraction"] = (f"torque at its limit in {100 * m.saturated_fraction:.1f} "
                                      f"% of the cycles (more than "
                                      f"{100 * max_saturated_fraction:.0f} %)")
    if late_fraction > max_late_fraction:
        reasons.append("late_cycles")
        text["late_cycles"] = (f"{100 * late_fraction:.2f} % of the cycles ran late "
                               f"(more than {100 * max_late_fraction:g} %; --max-late-pct)")
    if closed_loop and not m.reached_band:
        notes.append("never_reached_band")
        text["never_reached_band"] = (f"the arm never came within ±{BAND_DEG} deg of the "
                                      f"target {m.target_deg:g} deg")
    elif closed_loop and not m.settled:
        notes.append("not_settled")
        text["not_settled"] = "the arm had not settled into the band by the end of the run"
    return {"valid": not reasons, "reasons": reasons, "notes": notes, "explanations": text}
