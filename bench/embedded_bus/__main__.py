"""``python -m bench.embedded_bus``: run the broker of one channel.

In the foreground by default (Ctrl-C or SIGTERM stops it). ``--daemon`` is
what buses use to start one on demand: it returns as soon as a broker serves
the channel, leaving a detached one behind if it had to start it.

Exit codes: 0 ok, 1 error, 2 bad arguments, 3 another broker already serves
the channel (foreground mode).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import logging
import os
import signal
import sys
import time
from pathlib import Path

from protocols.errors import BusError, ConfigError

from . import framing as fr
from .broker import (
    Broker,
    BrokerConfig,
    BrokerRunningError,
    default_data_path,
    install_signal_handlers,
)
from .faults import FaultConfig

EXIT_RUNNING = 3


def build_parser() -> argparse.ArgumentParser:
    """The command line of the broker."""
    p = argparse.ArgumentParser(
        prog="python -m bench.embedded_bus",
        description="Run the hilbench embedded CAN bus broker of one channel.",
        epilog=(
            "Buses connect with can.Bus(interface='hilbench', channel=CHANNEL). "
            f"Socket directory precedence: --dir > ${fr.ENV_DIR} > "
            "$XDG_RUNTIME_DIR/hilbench > /tmp/hilbench-<uid>."
        ),
    )
    p.add_argument("--channel", default="hb0", help="channel name (default hb0)")
    p.add_argument("--dir", dest="runtime_dir", help="socket directory")
    p.add_argument("--bitrate", type=int, default=1_000_000, help="nominal bit/s (1000000)")
    p.add_argument("--data-bitrate", type=int, help="CAN FD data-phase bit/s (= bitrate)")
    p.add_argument(
        "--idle-exit",
        type=float,
        metavar="S",
        help="exit S seconds after the last client left (default: never)",
    )
    p.add_argument("--stuffing", choices=("exact", "worst"), default="exact")
    p.add_argument("--sync-id", type=lambda s: int(s, 0), default=0x080, help="SYNC COB-ID")
    p.add_argument("--max-queue-bytes", type=int, default=64 << 20)
    p.add_argument("--max-cycles", type=int, default=1_000_000)
    p.add_argument("--data-path", choices=("socket", "ring"), default=None,
                   help="frames through the broker's sockets or a shared ring"
                   " (default: $HILBENCH_BUS_PATH, else socket)")
    p.add_argument("--ring-records", type=int, default=1 << 18,
                   help="ring capacity in records, a power of two (262144)")
    faults = p.add_mutually_exclusive_group()
    faults.add_argument("--faults", type=Path, metavar="FILE", help="fault config (JSON)")
    faults.add_argument("--faults-json", metavar="JSON", help="fault config inline")
    mode = p.add_mutually_exclusive_group()
    mode.add_argument(
        "--daemon",
        action="store_true",
        help="detach; succeed at once if a broker already serves the channel",
    )
    mode.add_argument("--ready", action="store_true", help="print 'ready <pid>' when listening")
    p.add_argument("--owned", action="store_true",
                   help="started by a process that stops it (SIGTERM): a Ctrl-C in the "
                   "terminal (SIGINT to the whole process group) is left to that owner, "
                   "which stops its clients first and the bus last")
    p.add_argument("-v", "--verbose", action="store_true", help="log client joins and leaves")
    p.add_argument("--debug", action="store_true", help="tracebacks on errors")
    return p


def _config(args: argparse.Namespace) -> BrokerConfig:
    faults = FaultConfig()
    if args.faults is not None:
        try:
            faults = FaultConfig.from_dict(json.loads(args.faults.read_text()))
        except (OSError, ValueError) as err:
            raise ConfigError(f"fault config {args.faults}: {err}") from err
    elif args.faults_json is not None:
        try:
            faults = FaultConfig.from_dict(json.loads(args.faults_json))
        except ValueError as err:
            raise ConfigError(f"--faults-json: {err}") from err
    return BrokerConfig(
        channel=args.channel,
        runtime_dir=args.runtime_dir,
        bitrate=args.bitrate,
        data_bitrate=args.data_bitrate,
        idle_exit_s=args.idle_exit,
        stuffing=args.stuffing,
        sync_id=args.sync_id,
        max_queue_bytes=args.max_queue_bytes,
        max_cycles=args.max_cycles,
        faults=faults,
        ring_records=args.ring_records,
        data_path=args.data_path or default_data_path(),
    )


def _daemon(config: BrokerConfig) -> int:
    """Serve detached unless a broker answers; return once one does."""
    deadline = time.monotonic() + 5.0
    while True:
        broker = Broker(config)
        try:
            broker.open()
            break
        except BrokerRunningError:
            broker.close()
        # Locked: a broker is serving, starting, or exiting. Serving or
        # starting ones answer soon; an exiting one frees the lock.
        try:
            fr.request(broker.socket_path, {"op": "ping"}, timeout=0.5)
            return 0
        except BusError:
            pass
        if time.monotonic() > deadline:
            raise BusError(f"channel {config.channel!r} is locked but no broker answers")
        time.sleep(0.02)
    if os.fork():
        # The listener is bound: clients may connect as soon as we return.
        os._exit(0)
    os.setsid()
    log_path = broker.socket_path.with_suffix(".log")
    fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o600)
    null = os.open(os.devnull, os.O_RDONLY)
    os.dup2(null, 0)
    os.dup2(fd, 1)
    os.dup2(fd, 2)
    os.close(fd)
    os.close(null)
    code = _serve(broker)
    # A clean exit leaves nothing behind; after a crash the log stays.
    with contextlib.suppress(OSError):
        log_path.unlink()
    return code


def _signals(broker: Broker, owned: bool) -> None:
    install_signal_handlers(broker)
    if owned:  # the owner stops the bus (SIGTERM) once its clients are stopped
        signal.signal(signal.SIGINT, signal.SIG_IGN)


def _serve(broker: Broker, owned: bool = False) -> int:
    _signals(broker, owned)
    try:
        broker.serve_forever()
    finally:
        broker.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit code."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(
        level=logging.INFO if args.verbose else logging.WARNING,
        format="%(asctime)s broker[%(process)d] %(levelname)s %(message)s",
    )
    try:
        config = _config(args)
        if args.daemon:
            return _daemon(config)
        broker = Broker(config)
        try:
            broker.open()
        except BrokerRunningError:
            broker.close()
            raise
        _signals(broker, args.owned)  # before "ready": a signal right after it stops cleanly
        if args.ready:
            print(f"ready {os.getpid()} {broker.socket_path}", flush=True)
        return _serve(broker, owned=args.owned)
    except BrokerRunningError as err:
        if args.ready:
            print(f"error {err}", flush=True)
        print(f"error: {err}", file=sys.stderr)
        return EXIT_RUNNING
    except (BusError, ConfigError, OSError) as err:
        if args.debug:
            raise
        if args.ready:
            print(f"error {err}", flush=True)
        print(f"error: {err}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
