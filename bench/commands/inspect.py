"""``hilbench inspect``: what a recording holds; plots and CSV from the recording alone."""

from __future__ import annotations

import argparse
import csv
import json
import struct
from pathlib import Path
from typing import Any

import numpy as np

from bench.commands._args import existing_file, writable_dir, writable_file
from bench.recording import (
    RecordingError,
    channels,
    describe,
    read_columns,
    read_metadata,
    recover,
)
from protocols.errors import ConfigError


def add_subparser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``inspect``."""
    p = sub.add_parser(
        "inspect", help="show a recording's channels, counts, gaps, bus load and config",
        description="Show what an MCAP recording holds: channels and message counts, "
        "duration (simulated time), sequence gaps per stream, bus load, the run's "
        "configuration and attachments. --plot renders the standard plots and --export csv "
        "writes one CSV per channel, both from the recording alone. --recover rewrites a "
        "recording cut short (recorder killed) into a complete file first. A CAN trace in "
        "any other format python-can reads (.asc, .blf, .csv, .log, .trc, ...) gets a frame "
        "summary (frames per identifier, duration, error / remote / FD frames).",
    )
    p.add_argument("file", type=Path, help="the recording (.mcap), or a CAN trace python-can "
                   "reads")
    p.add_argument("--json", action="store_true", help="print the description as JSON")
    p.add_argument("--plot", type=Path, metavar="DIR",
                   help="write run.png and streams.png into DIR")
    p.add_argument("--export", choices=["csv"], help="export every channel")
    p.add_argument("--out", type=Path,
                   help="directory for --export (default: FILE without .mcap), or the "
                   "recovered file for --recover (default: FILE.recovered.mcap)")
    p.add_argument("--recover", action="store_true",
                   help="recover the intact part of a truncated recording, then inspect it")
    p.add_argument("--metrics", nargs="?", type=Path, const=True, default=None, metavar="FILE",
                   help="score the run from the drive's channel alone (true arm angle, applied "
                   "torque, CiA 402 state) against the scenario's reference and write "
                   "metrics.json to FILE (default: FILE without .mcap + .metrics.json); exit "
                   "code as for hilbench run (0 valid, 1 failed, 3 not valid)")
    p.add_argument("--reference", type=Path, metavar="CSV",
                   help="the reference for --metrics and --plot: a CSV time_s,arm_deg with "
                   "time since enable (default: the S-curve of the scenario stored in the "
                   "recording)")
    p.set_defaults(func=_inspect)


def _inspect(args: argparse.Namespace) -> int:
    path: Path = args.file
    existing_file(path, "recording")
    if _is_trace(path):
        return _inspect_trace(path, args)
    if path.suffix.lower() != ".mcap" and not _has_mcap_magic(path):
        raise ConfigError(f"{path}: not an MCAP file, nor a CAN trace python-can reads "
                          f"({', '.join(trace_formats())})")
    if args.plot:
        writable_dir(args.plot, "plot directory")
    metrics_path: Path | None = None
    if args.metrics is not None:
        metrics_path = (path.with_suffix(".metrics.json") if args.metrics is True
                        else args.metrics)
        writable_file(metrics_path, "metrics file")
    reference = None
    if args.reference is not None:
        from bench.scoring import Reference

        existing_file(args.reference, "reference")
        reference = Reference.read_csv(args.reference)
    if args.recover:
        fixed = args.out or path.with_suffix(".recovered.mcap")
        writable_file(fixed, "recovered recording")
        try:
            report = recover(path, fixed)
        except RecordingError as err:
            if fixed.exists() and not _same(fixed, path):
                fixed.unlink()
            raise ConfigError(f"{path} cannot be recovered: {err}") from err
        total = sum(report.messages.values())
        state = "was complete" if report.complete else "was truncated"
        print(f"{path} {state}; recovered {total} messages up to t = "
              f"{report.last_log_time_s:.4f} s into {fixed}")
        path = fixed
    try:
        info = describe(path)
    except RecordingError as err:
        # The input is no readable recording: a bad argument, not a failed command.
        raise ConfigError(str(err)) from err
    if args.json:
        print(json.dumps(info, indent=1))
    else:
        print(_text(info))
    if args.plot:
        args.plot.mkdir(parents=True, exist_ok=True)
        for written in plot_recording(path, args.plot, reference):
            print(f"plot written to {written}")
    if args.export == "csv":
        out = args.out if args.out and not args.recover else path.with_suffix("")
        for written in export_csv(path, out):
            print(f"exported {written}")
    if metrics_path is not None:
        from bench.atomic import write_whole
        from bench.commands._args import EXIT_FAILED, EXIT_INVALID

        metrics = recording_metrics(path, reference)
        text = json.dumps(metrics, indent=2)
        write_whole(metrics_path, lambda tmp: tmp.write_text(text))
        v = metrics["verdict"]
        why = "; ".join(v["explanations"][c] for c in v["reasons"] + v["notes"])
        head = ("FAILED" if v.get("failed") else "valid" if v["valid"] else "NOT VALID")
        print(f"metrics written to {metrics_path}: {metrics.get('cycles', 0)} cycles from "
              f"enable, verdict {head}" + (f": {why}" if why else ""))
        if v.get("failed"):
            return EXIT_FAILED
        if not v["valid"]:
            return EXIT_INVALID
    return 0


def _drive_topic(topics: list[str]) -> str | None:
    return next((t for t in topics if t.rsplit("/", 2)[-2].startswith("drive")
                 and t.endswith("/state")), None)


def _drive_record(path: Path) -> dict[str, np.ndarray]:
    """The drive's channel as the cycle record's columns (``time_s`` from ``t``)."""
    topic = _drive_topic([c.topic for c in channels(path)])
    if topic is None:
        raise ConfigError(f"{path} has no drive state channel (hilbench/<run>/drive<id>/state)")
    arr = read_columns(path, topic)
    cols = {name: arr[name] for name in arr.dtype.names or ()}
    cols["time_s"] = cols["t"]
    return cols


def _reference_of(path: Path, reference: Any) -> tuple[Any, dict[str, Any]]:
    """The reference (given, else the stored scenario's S-curve) and the scenario."""
    from bench.reference import SCurve
    from bench.scoring import Reference

    scenario = read_metadata(path).get("scenario") or {}
    if reference is not None:
        return reference, scenario
    try:
        curve = SCurve(float(scenario["amplitude_deg"]), float(scenario["move_start_s"]),
                       float(scenario["move_time_s"]))
        ts_s = float(scenario.get("ts_us", 250.0)) * 1e-6
        return Reference.s_curve(curve, float(scenario["duration_s"]), ts_s), scenario
    except (KeyError, TypeError, ValueError) as err:
        raise ConfigError(f"{path} stores no scenario with an S-curve move; give the "
                          f"reference with --reference CSV") from err


def recording_metrics(path: Path, reference: Any = None) -> dict[str, Any]:
    """metrics.json of any recording with the drive's channel, from the drive alone
    (:func:`bench.scoring.score_drive`): whatever master ran, ours or not."""
    from bench.scoring import score_drive

    ref, scenario = _reference_of(path, reference)
    drive = _drive_record(path)
    meta = read_metadata(path)
    drive_meta = next((v for k, v in meta.items() if k.startswith("drive")), {})
    limit = float(drive_meta.get("max_torque_nm", 3.8))
    duration = scenario.get("duration_s") if reference is None else float(ref.time_s[-1])
    m, _ = score_drive(drive, ref, float(scenario.get("move_start_s", 0.0)), limit,
                       None if duration is None else float(duration))
    return {"recording": str(path), "scenario": scenario or None,
            "reference": "given" if reference is not None else "scenario", **m}


def trace_formats() -> list[str]:
    """The file suffixes python-can reads here (its own readers and the plugins')."""
    from can.io.player import MESSAGE_READERS

    return [*sorted(set(MESSAGE_READERS) - {".mcap"}), "(each also .gz)"]


def _is_trace(path: Path) -> bool:
    """Whether ``path`` is to be read as a CAN trace rather than an MCAP recording.

    A file that starts with the MCAP magic is a recording whatever its name; so
    is a ``.mcap`` file. Anything else is a trace when python-can has a reader
    for its suffix; otherwise the MCAP reader says what is wrong with it.
    """
    from can.io.player import MESSAGE_READERS

    if _has_mcap_magic(path):
        return False
    suffixes = [x.lower() for x in path.suffixes[-2:]]
    if suffixes and suffixes[-1] == ".gz":
        suffixes = suffixes[:-1]
    return bool(suffixes) and suffixes[-1] != ".mcap" and suffixes[-1] in MESSAGE_READERS


def _has_mcap_magic(path: Path) -> bool:
    try:
        with open(path, "rb") as f:
            return f.read(8) == b"\x89MCAP0\r\n"
    except OSError:
        return False


def describe_trace(path: Path) -> dict[str, Any]:
    """Frame counts of a CAN trace in a format python-can reads.

    Raises
    ------
    ConfigError
        If python-can has no reader for the file's suffix, or cannot parse it.
    """
    import can

    suffix = "".join(path.suffixes[-2:]) if path.suffix.lower() == ".gz" else path.suffix
    unknown = ConfigError(f"{path}: not an MCAP file, nor a CAN trace python-can reads "
                          f"({', '.join(trace_formats())})")
    # python-can's readers raise what their parsers raise on a damaged file.
    damaged = (ValueError, OSError, EOFError, IndexError, KeyError, struct.error)
    try:
        reader = can.LogReader(str(path))
    except damaged as err:
        if "No read support" in str(err):
            raise unknown from err
        raise ConfigError(f"{path}: cannot read it as a {suffix} trace: {err}") from err
    except ImportError as err:  # e.g. .mf4 without asammdf
        raise ConfigError(f"{path}: reading {suffix} needs an optional package: {err}") from err
    per_id: dict[str, int] = {}
    kinds = {"frames": 0, "error_frames": 0, "remote_frames": 0, "fd_frames": 0}
    first = last = None
    try:
        with reader:
            for msg in reader:
                kinds["frames"] += 1
                kinds["error_frames"] += msg.is_error_frame
                kinds["remote_frames"] += msg.is_remote_frame
                kinds["fd_frames"] += msg.is_fd
                if not msg.is_error_frame:
                    ident = (f"0x{msg.arbitration_id:08X}" if msg.is_extended_id
                             else f"0x{msg.arbitration_id:03X}")
                    per_id[ident] = per_id.get(ident, 0) + 1
                first = msg.timestamp if first is None else first
                last = msg.timestamp
    except damaged as err:
        raise ConfigError(f"{path}: cannot read it as a {suffix} trace: {err}") from err
    return {"file": str(path), "format": suffix, **kinds,
            "start_s": first, "end_s": last,
            "duration_s": (last - first) if first is not None and last is not None else 0.0,
            "ids": dict(sorted(per_id.items()))}


def _inspect_trace(path: Path, args: argparse.Namespace) -> int:
    if args.plot or args.export or args.recover:
        raise ConfigError("--plot, --export and --recover take an MCAP recording; "
                          f"{path.name} is a CAN trace (convert it with python-can's "
                          "can.logconvert, e.g. to .mcap, first)")
    info = describe_trace(path)
    if args.json:
        print(json.dumps(info, indent=1))
        return 0
    print(f"{info['file']}: {info['format']} trace, {info['frames']} frames over "
          f"{info['duration_s']:.4f} s ({info['error_frames']} error, "
          f"{info['remote_frames']} remote, {info['fd_frames']} FD)")
    for ident, n in info["ids"].items():
        print(f"  {ident}  {n:>9} frames")
    return 0


def _same(a: Path, b: Path) -> bool:
    try:
        return a.samefile(b)
    except OSError:
        return False


def _text(info: dict[str, Any]) -> str:
    lines = [f"{info['file']}: {info['duration_s']:.4f} s of simulated time "
             f"({info['start_s']:.4f} .. {info['end_s']:.4f} s)", "channels:"]
    width = max((len(c["topic"]) for c in info["channels"]), default=10)
    for c in info["channels"]:
        lines.append(f"  {c['topic']:<{width}}  {c['messages']:>9} msgs  {c['schema']} "
                     f"({c['encoding']})")
    if info["gaps"]:
        lines.append(f"sequence gaps (lost samples in all: {info['lost_samples']}):")
        for key, g in info["gaps"].items():
            lines.append(f"  {key:<{width}}  {g['gaps']} gaps, {g['missing']} missing, "
                         f"{g['received']} received of {g['published']}")
    else:
        lines.append("sequence gaps: not recorded (no telemetry metadata)")
    load = info.get("bus_load")
    if load:
        lines.append(f"bus load: {load['mean_pct']:.1f} % mean, {load['max_pct']:.1f} % max, "
                     f"{load['overloaded_cycles']} overloaded of {load['cycles']} cycles, "
                     f"{load['frames_per_cycle']:.2f} frames per cycle")
    lines.append("config:")
    for name, values in info["metadata"].items():
        text = json.dumps(values, separators=(",", ":"))
        lines.append(f"  {name}: {text if len(text) < 300 else text[:297] + '...'}")
    if info["attachments"]:
        lines.append("attachments: " + ", ".join(f"{k} ({v} bytes)"
                                                 for k, v in info["attachments"].items()))
    return "\n".join(lines)


def plot_recording(path: Path, out_dir: Path, reference: Any = None) -> list[Path]:
    """The standard plots of a run, from its recording alone.

    ``run.png``: arm position (arm encoder) against the reference with the
    accuracy band, and the torque commanded and applied (as ``hilbench run``);
    ``streams.png``: the drive's true motor / gear output / load tip angles,
    the controller's errors and the bus load per cycle. A recording with the
    drive's channel only (an external master) plots the drive's true arm angle
    from enable on against ``reference`` (default: the stored scenario's).
    """
    import matplotlib.pyplot as plt

    from bench.plots import plot_run

    topics = [c.topic for c in channels(path)]
    if any(t.endswith("/drive2/state") for t in topics):
        from bench.two_link_run import plot_recording as plot_two_link

        return plot_two_link(path, out_dir)  # the two-link arm: both joints, Figs 5-8 style
    ctrl_topic = next((t for t in topics if t.endswith("/controller/state")), None)
    drive_topic = _drive_topic(topics)
    if drive_topic is None:
        raise RecordingError(f"{path} has no drive state channel to plot")
    if ctrl_topic is None:
        return _plot_drive_only(path, out_dir, reference)
    ctrl = read_columns(path, ctrl_topic)
    drive = read_columns(path, drive_topic)
    meta = read_metadata(path)
    ts = float(np.median(np.diff(drive["t"]))) if len(drive) > 1 else 250e-6
    idx = np.searchsorted(np.rint(drive["t"] / ts), np.rint(ctrl["t"] / ts))
    idx = np.clip(idx, 0, len(drive) - 1)
    t = ctrl["time_s"] if "time_s" in (ctrl.dtype.names or ()) else ctrl["t"]
    arm_deg = ctrl["arm_counts"] * 360.0 / 2**20
    name = meta.get("controller", {}).get("name", "controller")
    load = meta.get("scenario", {}).get("load_kg")
    title = f"{name}" + (f", {load:g} kg load" if isinstance(load, int | float) else "")
    written = [out_dir / "run.png", out_dir / "streams.png"]
    plot_run(written[0], t, arm_deg, ctrl["ref_deg"], ctrl["tau_cmd_nm"],
             drive["tau_applied_nm"][idx], f"{title} (from {path.name})")
    names = ctrl.dtype.names or ()
    bus = read_columns(path, "/bus/load") if any(x.endswith("/bus/load") for x in topics) \
        else None
    fig, axes = plt.subplots(3, 1, figsize=(9, 9), sharex=True)
    n = 50.0  # gear ratio: motor angle / N is comparable to the gear output
    for field, label in (("theta_m", "motor θm / N"), ("theta_a", "gear output θa"),
                         ("theta_l", "load tip θl")):
        scale = 1.0 / n if field == "theta_m" else 1.0
        axes[0].plot(drive["t"], np.degrees(drive[field] * scale), lw=1, label=label)
    axes[0].set_ylabel("deg (true)")
    axes[0].legend(fontsize=8)
    for field in ("e_pos_rad", "e_vel_rad_s"):
        if field in names:
            axes[1].plot(ctrl["t"], ctrl[field], lw=0.8, label=field)
    axes[1].set_ylabel("controller errors")
    axes[1].legend(fontsize=8)
    if bus is not None and len(bus):
        axes[2].plot(bus["t"], 100 * bus["load"], lw=0.6)
    axes[2].set_ylabel("bus load (%)")
    axes[2].set_xlabel("simulated time (s)")
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(written[1], dpi=90)
    plt.close(fig)
    return written


def export_csv(path: Path, out_dir: Path) -> list[Path]:
    """One CSV per channel (``<source>_<stream>.csv``); arrays become ``name[i]`` columns,
    CAN payloads a hex string of their ``dlc`` bytes."""
    out_dir.mkdir(parents=True, exist_ok=True)
    written = []
    for info in channels(path):
        arr = read_columns(path, info.topic)
        names = arr.dtype.names or ()
        frames = info.schema_name.endswith("/CanFrame")
        header: list[str] = []
        for name in names:
            shape = arr.dtype.fields[name][0].shape if arr.dtype.fields else ()
            if frames and name == "data":
                header.append("data")
            elif shape:
                header += [f"{name}[{i}]" for i in range(shape[0])]
            else:
                header.append(name)
        source, stream = info.topic.rsplit("/", 2)[-2:]
        target = out_dir / f"{source}_{stream}.csv"
        with open(target, "w", newline="") as f:
            w = csv.writer(f)
            w.writerow(header)
            dlc_at = names.index("dlc") if frames else -1
            for row in arr.tolist():
                cells: list[Any] = []
                for name, value in zip(names, row, strict=True):
                    if frames and name == "data":
                        cells.append(bytes(value[:row[dlc_at]]).hex())
                    elif isinstance(value, list):
                        cells += value
                    else:
                        cells.append(value)
                w.writerow(cells)
        written.append(target)
    return written


def _plot_drive_only(path: Path, out_dir: Path, reference: Any) -> list[Path]:
    """run.png and streams.png of a recording with the drive's channel alone."""
    import matplotlib.pyplot as plt

    from bench.plots import plot_run
    from bench.scoring import drive_series

    ref, scenario = _reference_of(path, reference)
    drive = _drive_record(path)
    series = drive_series(drive, ref)
    if series is None or len(series.time_s) < 2:
        raise RecordingError(f"{path}: the drive was never enabled; nothing to plot")
    load = scenario.get("load_kg")
    title = "drive's truth" + (f", {load:g} kg load" if isinstance(load, int | float) else "")
    written = [out_dir / "run.png", out_dir / "streams.png"]
    plot_run(written[0], series.time_s, series.arm_deg, series.ref_deg, series.tau_cmd_nm,
             series.tau_applied_nm, f"{title} (from {path.name})",
             arm_label="arm position θa (true, from the drive)")
    fig, axes = plt.subplots(2, 1, figsize=(9, 6), sharex=True)
    for field, label, scale in (("theta_m", "motor θm / N", 1 / 50.0),
                                ("theta_a", "gear output θa", 1.0),
                                ("theta_l", "load tip θl", 1.0)):
        axes[0].plot(drive["time_s"], np.degrees(drive[field] * scale), lw=1, label=label)
    axes[0].set_ylabel("deg (true)")
    axes[0].legend(fontsize=8)
    axes[1].plot(drive["time_s"], drive["state"], lw=0.8, drawstyle="steps-post")
    axes[1].set_ylabel("CiA 402 state")
    axes[1].set_xlabel("simulated time (s)")
    for ax in axes:
        ax.grid(alpha=0.3)
    fig.tight_layout()
    fig.savefig(written[1], dpi=90)
    plt.close(fig)
    return written
