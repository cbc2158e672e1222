"""``hilbench compare BASE NEW``: two recordings side by side, with a verdict."""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bench.recording import RecordingError, channels, read_columns
from bench.replay.compare import (
    Comparison,
    OutFrame,
    PdoDecoder,
    compare,
    parse_tolerances,
)
from bench.replay.report import check_writable, plot_overlay, write_json
from bench.replay.trace import Trace, TraceError, read_trace
from protocols import od as od_module
from protocols.errors import ConfigError

EPILOG = """tolerances (--tol KEY=VALUE, repeatable; default: everything must be equal):
  a stream field      theta_l=1e-9, or drive1/state.theta_l=1e-9 (its unit)
  a mapped object     0x6064=2, 0x60E4:01=4 (bus frames, per object)
  a metric            overshoot_deg=1e-4 (metrics.json beside the recording;
                      metrics are shown always, judged only when given)

exit codes:
  0  identical, or within the tolerances
  1  divergence (the first is named: stream field or frame, time, values)
  2  bad input: missing or truncated recording, no common streams, bad
     arguments; nothing is written
"""

#: Fields that number or time the samples: alignment, not results.
_INDEX_FIELDS = ("seq", "t", "time_s")
#: Metrics that measure the host, not the run: never judged.
_HOST_METRICS = ("loop_wall_s", "sim_per_wall", "loop_timing", "drive_cpu", "controller_cpu",
                 "bus", "scenario", "files", "telemetry", "recorder")


def add_subparser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``compare``."""
    p = sub.add_parser(
        "compare", help="compare two recordings: metrics, streams, frames, verdict",
        description="Compare two recordings (BASE, NEW: recording.mcap files or run "
        "directories): metrics deltas (from metrics.json beside each), per-field max and RMS "
        "difference of every stream both hold (drive and controller state, aligned by "
        "simulated time), the bus frames (per COB-ID in order, PDOs decoded through the EDS "
        "mapping), the first divergence, an overlay plot and a verdict.",
        epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    p.add_argument("base", type=Path, help="the reference recording or run directory")
    p.add_argument("new", type=Path, help="the recording or run directory to judge")
    p.add_argument("--tol", action="append", default=[], metavar="KEY=VALUE",
                   help="a tolerance (see below)")
    p.add_argument("--plot", type=Path, metavar="PNG", help="overlay plot of BASE and NEW")
    p.add_argument("--json", type=Path, metavar="FILE", help="write the comparison here")
    p.set_defaults(func=_compare)


@dataclass(frozen=True)
class FieldDiff:
    """One stream field of two recordings (NEW - BASE over the common samples)."""

    stream: str
    field: str
    samples: int
    max_abs: float
    rms: float
    tolerance: float
    first_t_s: float | None  # first sample beyond tolerance
    base_value: float = 0.0
    new_value: float = 0.0

    @property
    def key(self) -> str:
        return f"{self.stream}.{self.field}"


def _resolve(path: Path) -> tuple[Path, Path | None]:
    if path.is_dir():
        rec = path / "recording.mcap"
        metrics = path / "metrics.json"
    else:
        rec, metrics = path, path.with_name("metrics.json")
    if not rec.is_file():
        raise ConfigError(f"{path}: no recording ({rec} does not exist)")
    return rec, metrics if metrics.is_file() else None


def _tolerances(items: list[str]) -> dict[str, float]:
    return parse_tolerances(items, "KEY=VALUE (a field, an object or a metric)")


def _streams(path: Path) -> dict[str, str]:
    """``drive1/state`` -> topic, for every per-cycle stream but the frames."""
    out = {}
    for info in channels(path):
        parts = info.topic.split("/")
        # Frames (the bus's, and the master's own log of them) are compared as frames.
        if len(parts) >= 4 and not info.schema_name.endswith(("/CanFrame", "/LoggedCanFrame")):
            out["/".join(parts[-2:])] = info.topic
    return out


def _tol_for(tols: dict[str, float], stream: str, field: str) -> float:
    return tols.get(f"{stream}.{field}", tols.get(field, 0.0))


def compare_streams(base: Path, new: Path, tols: dict[str, float]) -> list[FieldDiff]:
    """Per-field differences of the streams both recordings hold, aligned by time."""
    sb, sn = _streams(base), _streams(new)
    common = sorted(set(sb) & set(sn) - {"bus/load"})
    if not common:
        have = [", ".join(sorted(s)) or "none" for s in (sb, sn)]
        raise ConfigError(f"{base} and {new} have no per-cycle stream in common "
                          f"({have[0]} / {have[1]})")
    out = []
    for stream in common:
        a, b = read_columns(base, sb[stream]), read_columns(new, sn[stream])
        ta, tb = np.rint(a["t"] * 1e9).astype(np.int64), np.rint(b["t"] * 1e9).astype(np.int64)
        _, ia, ib = np.intersect1d(ta, tb, assume_unique=False, return_indices=True)
        names = [n for n in (a.dtype.names or ()) if n in (b.dtype.names or ())
                 and n not in _INDEX_FIELDS]
        for name in names:
            va = a[name][ia].astype(float).reshape(len(ia), -1)
            vb = b[name][ib].astype(float).reshape(len(ib), -1)
            if va.shape != vb.shape:
                continue
            d = np.abs(vb - va).max(axis=1) if va.size else np.zeros(0)
            tol = _tol_for(tols, stream, name)
            beyond = np.flatnonzero(d > tol)
            first = int(beyond[0]) if len(beyond) else None
            out.append(FieldDiff(
                stream, name, len(ia), float(d.max()) if len(d) else 0.0,
                float(np.sqrt(np.mean((vb - va) ** 2))) if va.size else 0.0, tol,
                float(a["t"][ia][first]) if first is not None else None,
                float(va[first, 0]) if first is not None else 0.0,
                float(vb[first, 0]) if first is not None else 0.0))
        missing = len(a) + len(b) - 2 * len(ia)
        if missing:
            out.append(FieldDiff(stream, "(samples)", len(ia), float(missing), 0.0, 0.0,
                                 float(min(a["t"][-1], b["t"][-1])), len(a), len(b)))
    return out


def compare_frames(base: Trace, new: Trace, tols: dict[str, float]) -> Comparison | None:
    """The bus frames of both, per COB-ID in order, PDOs decoded for the run's node."""
    if not base.frames or not new.frames:
        return None
    node = int(base.metadata.get("scenario", {}).get("node_id", 1))
    eds = base.attachments.get("hilbench_drive.eds")
    od = (od_module.load_string(eds.decode(), node, source="recording's EDS") if eds
          else od_module.load_default(node))
    decoder = PdoDecoder(od)

    def out(trace: Trace) -> list[OutFrame]:
        frames, cycle = [], 0
        for fr in trace.frames:
            cycle += fr.cob_id == 0x080
            frames.append(OutFrame(fr, cycle, decoder.decode(fr.cob_id, fr.data)))
        return frames

    return compare(out(base), out(new), {k: v for k, v in tols.items() if k.startswith("0x")})


def _metrics(path: Path | None) -> dict[str, Any]:
    if path is None:
        return {}
    try:
        data = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError) as err:
        raise ConfigError(f"{path}: unreadable metrics: {err}") from err
    return data if isinstance(data, dict) else {}


def metric_deltas(base: dict[str, Any], new: dict[str, Any]) -> list[tuple[str, Any, Any]]:
    """(name, base, new) of the numeric and boolean results both hold."""
    out = []
    for key in base:
        if key in _HOST_METRICS or key not in new:
            continue
        a, b = base[key], new[key]
        if isinstance(a, bool | int | float | type(None)) and isinstance(
                b, bool | int | float | type(None)):
            out.append((key, a, b))
    return out


def _compare(args: argparse.Namespace) -> int:
    try:
        check_writable(args.json, args.plot)
        tols = _tolerances(args.tol)
        (rb, mb), (rn, mn) = _resolve(args.base), _resolve(args.new)
        tb, tn = read_trace(rb), read_trace(rn)
        for t in (tb, tn):
            if t.truncated:
                raise TraceError(f"{t.path} is truncated (hilbench inspect --recover "
                                 "rewrites it)")
        fields = compare_streams(rb, rn, tols)
        frames = compare_frames(tb, tn, tols)
        deltas = metric_deltas(_metrics(mb), _metrics(mn))
    except (ConfigError, RecordingError) as err:
        if args.debug:
            raise
        print(f"error: {err}", file=sys.stderr)
        return 2
    lines = [f"BASE {rb}", f"NEW  {rn}"]
    bad_metrics = []
    if deltas:
        lines.append("metrics (NEW - BASE):")
        for key, a, b in deltas:
            num = isinstance(a, int | float) and isinstance(b, int | float) and not isinstance(
                a, bool) and not isinstance(b, bool)
            delta = f"{b - a:+.6g}" if num else ("same" if a == b else "changed")
            judged = key in tols
            if judged and (not num or abs(b - a) > tols[key]):
                bad_metrics.append(key)
            lines.append(f"  {key:<24} {_v(a):>12} -> {_v(b):<12} {delta}"
                         + (f"  (tol {tols[key]:g})" if judged else ""))
    bad_fields = [f for f in fields if f.first_t_s is not None]
    lines.append(f"streams: {len(fields)} fields compared, {len(bad_fields)} beyond tolerance")
    width = max((len(f.key) for f in fields), default=10)
    for f in fields:
        if f.max_abs or f.first_t_s is not None:
            lines.append(f"  {f.key:<{width}}  max |d| {f.max_abs:.6g}  rms {f.rms:.4g}  "
                         f"tol {f.tolerance:g}" + (f"  from t = {f.first_t_s:.6f} s"
                                                   if f.first_t_s is not None else ""))
    first_field = min(bad_fields, key=lambda f: f.first_t_s or 0.0, default=None)
    if first_field is not None:
        lines.append(f"first divergence (streams): {first_field.key} at t = "
                     f"{first_field.first_t_s:.6f} s: BASE {first_field.base_value:.9g}, "
                     f"NEW {first_field.new_value:.9g}")
    if frames is not None:
        lines.append("frames: " + frames.report().replace("\n", "\n  "))
    ok = not bad_fields and not bad_metrics and (frames is None or frames.ok)
    identical = ok and not any(f.max_abs for f in fields) and (
        frames is None or frames.verdict == "identical")
    verdict = "identical" if identical else ("within tolerance" if ok else "divergent")
    lines.append(f"verdict: {verdict}")
    print("\n".join(lines))
    if args.json:
        write_json(args.json, {
            "base": str(rb), "new": str(rn), "verdict": verdict,
            "metrics": {k: {"base": a, "new": b} for k, a, b in deltas},
            "metrics_beyond_tolerance": bad_metrics,
            "fields": {f.key: {"samples": f.samples, "max_abs": f.max_abs, "rms": f.rms,
                               "tolerance": f.tolerance, "first_t_s": f.first_t_s}
                       for f in fields},
            "frames": frames.to_json() if frames is not None else None})
    if args.plot:
        _plot(args.plot, rb, rn, verdict)
        print(f"plot written to {args.plot}")
    return 0 if ok else 1


def _v(value: object) -> str:
    return f"{value:.6g}" if isinstance(value, float) else str(value)


def _plot(path: Path, base: Path, new: Path, verdict: str) -> None:
    sb, sn = _streams(base), _streams(new)
    series = []
    wanted = (("controller/state", "arm_counts", "arm (counts)"),
              ("controller/state", "tau_cmd_nm", "torque cmd (Nm)"),
              ("drive1/state", "theta_l", "load tip (rad, true)"),
              ("drive1/state", "tau_applied_nm", "torque applied (Nm)"))
    for stream, field, label in wanted:
        if stream in sb and stream in sn:
            a, b = read_columns(base, sb[stream]), read_columns(new, sn[stream])
            if field in (a.dtype.names or ()) and field in (b.dtype.names or ()):
                series.append((label, a["t"], a[field], b["t"], b[field]))
    plot_overlay(path, series, f"compare: {verdict}", ("BASE", "NEW"))
