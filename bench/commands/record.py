"""``hilbench record``: subscribe to telemetry and write one MCAP file."""

from __future__ import annotations

import argparse
import json
import os
import signal
import sys
import threading
from dataclasses import replace
from pathlib import Path
from typing import TYPE_CHECKING, Any

from bench.commands._args import existing_file, integer, number, writable_file
from bench.telemetry.config import add_zenoh_arguments, check_chunk, telemetry_from_args
from protocols.errors import ConfigError

if TYPE_CHECKING:
    from bench.telemetry.live import LiveAddress

DESCRIPTION = (
    "Subscribe to hilbench telemetry and write it to an MCAP file: one "
    "channel per stream, raw CAN frames on their own channel, the run's config, EDS and "
    "controller coefficients as metadata and attachments. Runs until SIGINT / SIGTERM "
    "(or --duration); then waits for the data still in flight and writes the summary. "
    "By default listens on a Unix socket in the user's private runtime directory "
    "(<dir>/zenoh-telemetry.sock, mode 0600; no TCP port), where the drive emulator and "
    "the controller connect by default. Exit code 0 when the file is complete, 1 when it "
    "could not be written, 2 on bad arguments.")


def add_subparser(sub: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Register ``record``."""
    p = sub.add_parser("record", help="record telemetry from Zenoh into an MCAP file",
                       description=DESCRIPTION)
    _add_arguments(p)


def _add_arguments(p: argparse.ArgumentParser) -> None:
    p.add_argument("--out", type=Path, required=True, help="the MCAP file to write")
    p.add_argument("--key", default="hilbench/**",
                   help="Zenoh key expression to record (default: %(default)s)")
    add_zenoh_arguments(p)
    p.add_argument("--flush-ms", type=number(gt=0, unit=" ms"), default=100.0,
                   help="wall time between chunk flushes; a SIGKILL loses at most about "
                   "this much received data (default: %(default)s)")
    p.add_argument("--linger", type=number(ge=0, unit=" s"), default=1.0,
                   help="after SIGINT / SIGTERM, seconds of quiet to wait for streams that "
                   "have not ended (default: %(default)s)")
    p.add_argument("--duration", type=number(gt=0, unit=" s"),
                   help="stop by itself after this many seconds")
    p.add_argument("--compression", choices=("lz4", "zstd", "none"), default="lz4",
                   help="chunk compression: lz4 (about 4:1), zstd (smaller, more CPU) or "
                   "none (the least CPU, files about 4x larger) (default: %(default)s)")
    p.add_argument("--source", action="append", default=[], metavar="NAME",
                   help="take samples only from this source (drive1, controller, bus; "
                   "repeatable); others are refused and counted (default: every source)")
    p.add_argument("--metadata", action="append", default=[], metavar="NAME=JSON",
                   help="add a metadata record NAME whose fields are the JSON object "
                   "(repeatable)")
    p.add_argument("--stats", type=Path, help="write per-stream counts and gaps here (JSON)")
    p.add_argument("--ready-file", type=Path, help=argparse.SUPPRESS)
    p.add_argument("--parent-pid", type=integer(ge=1), help="stop (and finish the file) when this "
                   "process is gone")
    add_live_arguments(p)
    p.add_argument("-q", "--quiet", action="store_true", help="print nothing when done")
    p.set_defaults(func=_record)


def add_live_arguments(p: argparse.ArgumentParser) -> None:
    """``--live``, ``--live-host``, ``--live-port``, ``--live-allow-others`` (also of
    ``hilbench run``)."""
    from bench.telemetry.live import DEFAULT_HOST, DEFAULT_PORT

    g = p.add_argument_group("live view (Foxglove WebSocket)")
    g.add_argument("--live", action="store_true",
                   help="serve the recorded channels to Foxglove while recording: open "
                   "ws://HOST:PORT in Foxglove (Open connection, Foxglove WebSocket)")
    g.add_argument("--live-host", default=DEFAULT_HOST,
                   help="address the live view listens on (default: %(default)s, this host "
                   "only)")
    g.add_argument("--live-port", type=integer(ge=0, le=65535), default=DEFAULT_PORT,
                   help="its port; 0 picks a free one (default: %(default)s)")
    g.add_argument("--live-allow-others", action="store_true",
                   help="serve every peer that reaches the port; by default a connection "
                   "from another user of this host, or from another host, is closed at once")


def live_from_args(args: argparse.Namespace) -> LiveAddress | None:
    """Where the live view listens (and for whom), None without ``--live``."""
    from bench.telemetry.live import LiveAddress

    if not args.live:
        if args.live_allow_others:
            raise ConfigError("--live-allow-others is an option of --live: add --live")
        return None
    if not args.live_host or any(c.isspace() for c in args.live_host):
        raise ConfigError(f"--live-host {args.live_host!r}: expected a host name or address")
    return LiveAddress(args.live_host, args.live_port, args.live_allow_others)


def live_banner(host: str, port: int, allow_others: bool) -> str:
    """The line that tells where to point Foxglove."""
    return (f"live view: ws://{host}:{port} (Foxglove: Open connection, Foxglove "
            f"WebSocket; {'any user' if allow_others else 'this user only'})")


def _metadata(items: list[str]) -> dict[str, dict[str, Any]]:
    out = {}
    for item in items:
        name, sep, text = item.partition("=")
        if not sep or not name:
            raise ConfigError(f"--metadata {item!r}: expected NAME=JSON")
        try:
            value = json.loads(text)
        except json.JSONDecodeError as err:
            raise ConfigError(f"--metadata {name}: not JSON: {err}") from err
        if not isinstance(value, dict):
            raise ConfigError(f"--metadata {name}: expected a JSON object")
        out[name] = value
    return out


def _record(args: argparse.Namespace) -> int:
    from bench.telemetry.recorder import Recorder, RecorderConfig

    writable_file(args.out, "recording")
    if args.stats is not None:
        writable_file(args.stats, "stats file")
    net = telemetry_from_args(args)
    if net.zenoh_config is not None:
        existing_file(net.zenoh_config, "Zenoh configuration")
    config = RecorderConfig(
        out=args.out, key=args.key, net=net,
        flush_interval_s=args.flush_ms / 1000.0, linger_s=args.linger,
        metadata=_metadata(args.metadata), stats_path=args.stats,
        ready_path=args.ready_file, duration_s=args.duration, parent_pid=args.parent_pid,
        sources=tuple(check_chunk(x, "--source") for x in args.source),
        live=live_from_args(args), compression=args.compression)
    if config.live is not None and not args.quiet:
        host, others = config.live.host, config.live.allow_others
        # The port it got (--live-port 0), once it listens.
        config = replace(config, on_ready=lambda ready: print(
            live_banner(host, ready["live_port"], others), flush=True))
    stop = threading.Event()

    def on_signal(signum: int, frame: object) -> None:
        stop.set()

    previous = {sig: signal.signal(sig, on_signal) for sig in (signal.SIGINT, signal.SIGTERM)}
    recorder = Recorder(config)
    try:
        stats = recorder.run(stop)
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)
    if not args.quiet:
        _print_stats(stats)
    if not recorder.session_closed or recorder.orphaned:
        # The file and stats are written; a Zenoh teardown that hung (warned) must not
        # keep the process from exiting, and the interpreter's own exit would wait on it.
        # Orphaned, nobody waits for an orderly exit, and the bench promises it is quick.
        sys.stdout.flush()
        sys.stderr.flush()
        os._exit(0)
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m bench.commands.record``: the same command without loading the whole CLI
    (orchestrators start the recorder this way, so it is ready sooner)."""
    from bench.cli import main as cli_main

    return cli_main(["record", *(sys.argv[1:] if argv is None else argv)], ("record",))


def _print_stats(stats: dict[str, Any]) -> None:
    out = sys.stdout
    print(f"recorded {stats['file']}", file=out)
    for key, st in stats["streams"].items():
        published = st["published"] if st["published"] is not None else "?"
        print(f"  {key}: {st['received']} samples (published {published}), "
              f"{st['gaps']} gaps, {st['missing']} missing", file=out)
    print(f"lost samples: {stats['lost_samples']}", file=out)
    if stats.get("refused"):
        reasons = ", ".join(f"{k} {v}" for k, v in stats["refused"].items())
        print(f"refused packets: {reasons} ({stats['refused_samples']} samples)", file=out)


if __name__ == "__main__":
    sys.exit(main())
