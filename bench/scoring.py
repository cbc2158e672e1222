"""Score a run from the drive's side alone: whatever the master, the drive knows the truth.

The drive's cycle record (one sample per SYNC: true positions, commanded and
applied torque, statusword, CiA 402 state) and its wire log (when each SYNC
and RPDO arrived, the frames between two SYNCs) are all it takes to judge a
master the bench did not write: a user's program, or an embedded controller
on a real interface. The same functions score a recording's drive channel
(``hilbench inspect --metrics``).

Time origin: ``t = 0`` is the first SYNC the drive processed in OPERATION
ENABLED (the SYNC that latched the enable-operation controlword); the
reference is sampled on the cycle grid from there.
"""

from __future__ import annotations

import csv
import math
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bench.metrics import move_metrics, verdict
from bench.reference import Reference as ReferenceShape
from bench.reference import SCurve
from protocols.cia402 import State
from protocols.errors import ConfigError

#: The columns of a reference file: time since enable (s), arm reference (deg).
REFERENCE_COLUMNS = ("time_s", "arm_deg")
#: Above this share of cycles with more frames than fit into a cycle, the master floods.
MAX_FLOOD_FRACTION = 0.01


@dataclass(frozen=True)
class Reference:
    """An arm reference on a time grid (s since enable, deg at the gear output)."""

    time_s: np.ndarray
    arm_deg: np.ndarray

    def at(self, t_s: np.ndarray) -> np.ndarray:
        """The reference at ``t_s`` (held at its ends, linear in between)."""
        return np.interp(t_s, self.time_s, self.arm_deg)

    @property
    def move_end_s(self) -> float:
        """When the reference last changes (s)."""
        moving = np.nonzero(np.diff(self.arm_deg))[0]
        return float(self.time_s[moving[-1] + 1]) if len(moving) else float(self.time_s[0])

    @classmethod
    def s_curve(cls, curve: SCurve | ReferenceShape, duration_s: float,
                ts_s: float) -> Reference:
        """The scenario's reference (its S-curve, or any other shape) on the cycle grid
        0 .. ``duration_s``."""
        n = round(duration_s / ts_s) + 1
        t = np.arange(n) * ts_s
        return cls(t, np.array([curve.arm_deg(float(x)) for x in t]))

    def write_csv(self, path: Path) -> None:
        """Write ``time_s,arm_deg`` with a header, one row per cycle."""
        with open(path, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(REFERENCE_COLUMNS)
            for t, r in zip(self.time_s, self.arm_deg, strict=True):
                w.writerow((f"{t:.9g}", f"{r:.12g}"))

    @classmethod
    def read_csv(cls, path: Path) -> Reference:
        """Read a reference file (header ``time_s,arm_deg``, increasing times).

        Raises
        ------
        ConfigError
            With the file, the line and the reason, for anything else.
        """
        try:
            with open(path, newline="") as f:
                rows = list(csv.reader(f))
        except (OSError, UnicodeDecodeError) as err:
            raise ConfigError(f"reference file {path}: cannot read it: {err}") from err
        if not rows or tuple(c.strip() for c in rows[0]) != REFERENCE_COLUMNS:
            raise ConfigError(f"reference file {path}: line 1 must be the header "
                              f"{','.join(REFERENCE_COLUMNS)}")
        t: list[float] = []
        r: list[float] = []
        for line, row in enumerate(rows[1:], start=2):
            if not row:
                continue
            try:
                a, b = (float(x) for x in row)
            except ValueError:
                raise ConfigError(f"reference file {path}, line {line}: need two numbers, "
                                  f"got {','.join(row)!r}") from None
            if not (math.isfinite(a) and math.isfinite(b)) or (t and a <= t[-1]):
                raise ConfigError(f"reference file {path}, line {line}: times must be "
                                  f"finite and increasing, values finite")
            t.append(a)
            r.append(b)
        if len(t) < 2:
            raise ConfigError(f"reference file {path}: needs at least two rows")
        return cls(np.array(t), np.array(r))


def enable_index(state: np.ndarray) -> int | None:
    """Index of the first sample in OPERATION ENABLED, or None."""
    hits = np.nonzero(np.asarray(state) == int(State.OPERATION_ENABLED))[0]
    return int(hits[0]) if len(hits) else None


@dataclass(frozen=True)
class DriveSeries:
    """The scored window of a drive record: from enable, on the cycle grid."""

    time_s: np.ndarray
    arm_deg: np.ndarray
    ref_deg: np.ndarray
    tau_cmd_nm: np.ndarray
    tau_applied_nm: np.ndarray
    enabled: np.ndarray


def drive_series(drive: Mapping[str, np.ndarray], ref: Reference,
                 duration_s: float | None = None) -> DriveSeries | None:
    """The drive's samples from enable on (at most ``duration_s``); None if never enabled."""
    i0 = enable_index(drive["state"])
    if i0 is None:
        return None
    t = np.asarray(drive["time_s"], dtype=float)[i0:] - float(drive["time_s"][i0])
    keep = slice(None) if duration_s is None else t <= duration_s + 1e-9
    t = t[keep]
    sl = np.asarray
    return DriveSeries(
        time_s=t,
        arm_deg=np.degrees(sl(drive["theta_a"], dtype=float)[i0:][keep]),
        ref_deg=ref.at(t),
        tau_cmd_nm=sl(drive["tau_cmd_nm"], dtype=float)[i0:][keep],
        tau_applied_nm=sl(drive["tau_applied_nm"], dtype=float)[i0:][keep],
        enabled=sl(drive["state"])[i0:][keep] == int(State.OPERATION_ENABLED),
    )


def score_drive(drive: Mapping[str, np.ndarray], ref: Reference, move_start_s: float,
                torque_limit_nm: float, duration_s: float | None = None
                ) -> tuple[dict[str, Any], DriveSeries | None]:
    """Move metrics and verdict from the drive's truth (true arm angle, applied torque).

    Returns the metrics (``verdict`` included; with ``never_enabled`` when the drive
    never entered OPERATION ENABLED, and ``left_enabled`` when it left that state
    before the end) and the scored series (None without an enabled sample).
    """
    series = drive_series(drive, ref, duration_s)
    if series is None or len(series.time_s) < 2:
        v = {"valid": False, "reasons": ["never_enabled"], "notes": [], "failed": True,
             "explanations": {"never_enabled": "the drive never entered OPERATION ENABLED "
                              "(CiA 402: controlword 0x06, 0x07, 0x0F in NMT OPERATIONAL)"}}
        return {"verdict": v, "cycles": 0 if series is None else len(series.time_s)}, series
    m = move_metrics(series.time_s, series.arm_deg, series.ref_deg, series.tau_cmd_nm,
                     move_start_s, move_end_s=ref.move_end_s, torque_limit_nm=torque_limit_nm,
                     applied_torque_nm=series.tau_applied_nm)
    v = verdict(m)
    out: dict[str, Any] = {"verdict": v, **m.to_dict(),
                           "peak_torque_applied_nm": float(np.max(np.abs(series.tau_applied_nm))),
                           "cycles": len(series.time_s)}
    left = np.nonzero(~series.enabled)[0]
    if len(left):
        fail(v, "left_enabled", f"the drive left OPERATION ENABLED {series.time_s[left[0]]:.4f} s "
             f"after enable (fault, quick stop or disable) and stayed out in {len(left)} cycles")
    return out, series


def fail(v: dict[str, Any], code: str, text: str) -> None:
    """Add the failure ``code`` (the controller under test failed) to the verdict ``v``."""
    if code not in v["reasons"]:
        v["reasons"].append(code)
    v["explanations"][code] = text
    v["valid"] = False
    v["failed"] = True


def shortest_frame_s(fd: bool, bitrate: int, data_bitrate: int) -> float:
    """Wire time of the shortest frame on the bus (a SYNC without data), s."""
    from bench.embedded_bus.wire import frame_bits

    return frame_bits(0x080, b"", fd=fd, brs=fd).duration_s(bitrate, data_bitrate)


def wire_metrics(wire: Mapping[str, Any], ts_s: float, fd: bool, bitrate: int,
                 data_bitrate: int) -> dict[str, Any]:
    """The master's timing and bus use, from the drive's wire log summary
    (``drive_emulator.runner.WireLog.summary``).

    Adds ``frames_per_cycle_capacity`` (shortest frames that fit into one cycle of
    Ts on this bus), ``frames_per_cycle_max`` and ``flood_cycles`` (the SYNC
    intervals that carried more frames than that).
    """
    if not wire:
        return {}
    capacity = int(ts_s // shortest_frame_s(fd, bitrate, data_bitrate))
    hist = {int(k): int(v) for k, v in (wire.get("rx_per_sync") or {}).items()}
    return {**wire, "frames_per_cycle_capacity": capacity,
            "frames_per_cycle_max": max(hist, default=0),
            "flood_cycles": sum(v for k, v in hist.items() if k > capacity)}
