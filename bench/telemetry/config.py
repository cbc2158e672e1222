"""Zenoh session configuration shared by every publisher and recorder.

Defaults keep everything on this machine and to its user: peer mode,
multicast scouting off (these machines must not multicast), and one explicit
endpoint, a Unix socket in the user's private runtime directory (the embedded
bus's: ``$HILBENCH_BUS_DIR`` > ``$XDG_RUNTIME_DIR/hilbench`` >
``/tmp/hilbench-<uid>``, mode 0700, owned by the user; the socket itself
0600). The recorder listens on it and publishers connect to it; no TCP or UDP
port is opened, so another local user can neither connect nor publish into a
recording. ``hilbench run`` gives each run a socket of its own.

To span hosts, give ``--connect tcp/HOST:PORT`` (a ``zenohd`` router or
another peer) and / or ``--listen tcp/ADDR:PORT``; once either is given, only
the given endpoints are used. Across hosts, authenticate: a
``--zenoh-config FILE`` with Zenoh's TLS transport (``tls/HOST:PORT`` with
``transport/link/tls`` certificates) or user-password authentication
(``transport/auth/usrpwd``); see ``docs/telemetry.md``.

Precedence: flags > ``--zenoh-config FILE`` (a JSON5 Zenoh configuration,
for tuning beyond these flags) > built-in defaults. Multicast scouting stays
off unless that file turns it on.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import zenoh

from bench.commands._args import number
from bench.embedded_bus import framing as fr
from protocols.errors import ConfigError, HilBenchError

log = logging.getLogger(__name__)

UNIXSOCK = "unixsock-stream/"
_SUN_PATH_MAX = 107  # sockaddr_un.sun_path on Linux, less the terminating NUL


def local_endpoint(name: str = "telemetry", runtime_dir: str | os.PathLike[str] | None = None
                   ) -> str:
    """The private Unix-socket endpoint ``name`` (``unixsock-stream/<dir>/zenoh-<name>.sock``).

    ``telemetry`` is the default that ``hilbench record`` listens on and the
    drive emulator and controller connect to when no endpoint is given.

    Raises
    ------
    ConfigError
        If the runtime directory is not private to this user.
    """
    check_chunk(name, "endpoint name")
    path = f"{fr.runtime_dir(runtime_dir)}/zenoh-{name}.sock"
    if len(os.fsencode(path)) > _SUN_PATH_MAX:
        raise ConfigError(f"Unix socket path {path} is longer than {_SUN_PATH_MAX} bytes: "
                          f"point HILBENCH_BUS_DIR at a shorter directory")
    return UNIXSOCK + path


def socket_path(endpoint: str) -> Path | None:
    """The file of a ``unixsock-stream`` endpoint, None for other transports."""
    if not endpoint.startswith(UNIXSOCK):
        return None
    return Path(endpoint[len(UNIXSOCK):].split("#", 1)[0])

Role = Literal["publisher", "recorder"]


class TelemetryError(HilBenchError):
    """Telemetry could not be set up (bad endpoint, Zenoh refused the config)."""


@dataclass(frozen=True)
class TelemetryConfig:
    """How a process joins the telemetry network.

    Attributes
    ----------
    mode : Zenoh mode, ``peer`` (default) or ``client`` (through a router only)
    connect : endpoints to connect to, e.g. ``tcp/192.0.2.1:7447``
    listen : endpoints to listen on
    zenoh_config : optional JSON5 Zenoh configuration file applied first
    """

    mode: Literal["peer", "client"] = "peer"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()
    zenoh_config: Path | None = None

    def __post_init__(self) -> None:
        for ep in (*self.connect, *self.listen):
            proto, sep, addr = ep.partition("/")
            if not sep or not proto or not addr:
                raise ConfigError(f"bad Zenoh endpoint {ep!r} (expected e.g. tcp/127.0.0.1:7447)")

    def endpoints(self, role: Role) -> tuple[tuple[str, ...], tuple[str, ...]]:
        """(connect, listen) for ``role``, with the private local default filled in."""
        if self.connect or self.listen:
            return self.connect, self.listen
        ep = local_endpoint()
        return ((), (ep,)) if role == "recorder" else ((ep,), ())

    def to_zenoh(self, role: Role) -> zenoh.Config:
        """The Zenoh configuration object.

        Raises
        ------
        TelemetryError
            If Zenoh rejects the file or a value.
        """
        connect, listen = self.endpoints(role)
        try:
            conf = (zenoh.Config.from_file(str(self.zenoh_config)) if self.zenoh_config
                    else zenoh.Config())
            conf.insert_json5("mode", json.dumps(self.mode))
            conf.insert_json5("connect/endpoints", json.dumps(list(connect)))
            # Always explicit: Zenoh's own peer default listens on every interface.
            conf.insert_json5("listen/endpoints", json.dumps(list(listen)))
            multicast = json.loads(conf.get_json("scouting/multicast/enabled"))
            if self.zenoh_config is None or multicast is None:
                conf.insert_json5("scouting/multicast/enabled", "false")
        except (zenoh.ZError, OSError, ValueError) as err:
            raise TelemetryError(f"bad Zenoh configuration: {err}") from err
        return conf

    def open(self, role: Role) -> zenoh.Session:
        """Open a session.

        Raises
        ------
        TelemetryError
            If the session cannot be opened (e.g. a listen endpoint is taken).
        """
        conf = self.to_zenoh(role)
        connect, listen = self.endpoints(role)
        try:
            session = zenoh.open(conf)
        except zenoh.ZError as err:
            raise TelemetryError(
                f"cannot open Zenoh session (listen {list(listen)}, connect {list(connect)}): "
                f"{err}") from err
        for ep in listen:
            # The directory is private already; the socket's own mode should not
            # depend on the umask of whoever started us.
            path = socket_path(ep)
            if path is not None:
                try:
                    os.chmod(path, 0o600)
                except OSError as err:
                    session.close()
                    raise TelemetryError(f"cannot restrict Zenoh socket {path}: {err}") from err
        return session

    def to_args(self) -> list[str]:
        """Flags that reproduce this config in a child process."""
        args = ["--zenoh-mode", self.mode]
        for ep in self.connect:
            args += ["--connect", ep]
        for ep in self.listen:
            args += ["--listen", ep]
        if self.zenoh_config is not None:
            args += ["--zenoh-config", str(self.zenoh_config)]
        return args


#: How long a publisher started by hand waits for its recorder (s): the start of a
#: run is queued, not lost, while the recorder comes up.
DEFAULT_WAIT_S = 10.0


@dataclass(frozen=True)
class PublishOptions:
    """How a process publishes (flags of the drive emulator and the controller).

    Attributes
    ----------
    run : run name, the ``<run>`` of ``hilbench/<run>/<source>/<stream>``
    batch_cycles : cycles per put
    queue_batches : batches that may wait for the network before new ones are
        dropped (and counted as gaps); bounds memory and never blocks the loop
    wait_s : seconds the publisher thread waits for a subscriber before its first
        put (data is queued meanwhile, up to ``queue_batches``)
    """

    run: str = "default"
    batch_cycles: int = 64
    queue_batches: int = 256
    wait_s: float = 0.0

    def __post_init__(self) -> None:
        check_chunk(self.run, "run name")
        if self.batch_cycles < 1 or self.queue_batches < 1:
            raise ConfigError("telemetry batch and queue sizes must be >= 1")

    def to_args(self) -> list[str]:
        """Flags that reproduce these options in a child process."""
        return ["--telemetry", "--run-name", self.run, "--telemetry-batch",
                str(self.batch_cycles), "--telemetry-queue", str(self.queue_batches),
                "--telemetry-wait", str(self.wait_s)]


def check_chunk(text: str, what: str) -> str:
    """``text`` if it is a valid key-expression chunk (no ``/ * $ ? # @``, not empty)."""
    if not text or any(c in text for c in "/*$?#@ ") or text.startswith("@"):
        raise ConfigError(f"{what} {text!r} cannot be part of a Zenoh key "
                          f"(no '/', '*', '$', '?', '#', '@' or blanks)")
    return text


def safe_chunk(text: str) -> str:
    """``text`` with everything a key-expression chunk cannot hold replaced by ``_``."""
    out = "".join("_" if c in "/*$?#@ " else c for c in text)
    return out or "run"


def add_zenoh_arguments(parser: argparse.ArgumentParser) -> None:
    """``--connect``, ``--listen``, ``--zenoh-mode``, ``--zenoh-config``."""
    g = parser.add_argument_group("telemetry network (Zenoh)")
    g.add_argument("--connect", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to, e.g. tcp/192.0.2.1:7447 for a zenohd "
                   "router (repeatable; default for publishers: the private Unix socket "
                   "<runtime dir>/zenoh-telemetry.sock)")
    g.add_argument("--listen", action="append", default=[], metavar="ENDPOINT",
                   help="Zenoh endpoint to listen on (repeatable; default for the recorder: "
                   "the private Unix socket <runtime dir>/zenoh-telemetry.sock)")
    g.add_argument("--zenoh-mode", choices=["peer", "client"], default="peer",
                   help="Zenoh mode (default: %(default)s)")
    g.add_argument("--zenoh-config", type=Path, metavar="FILE",
                   help="JSON5 Zenoh configuration applied before the flags above")


def add_publish_arguments(parser: argparse.ArgumentParser) -> None:
    """Zenoh flags plus the publisher's own (for the drive emulator and the controller)."""
    add_zenoh_arguments(parser)
    g = parser.add_argument_group("telemetry publishing")
    g.add_argument("--telemetry", action="store_true",
                   help="publish per-cycle telemetry on hilbench/<run>/<source>/<stream>")
    g.add_argument("--run-name", default="default", help="the <run> of the keys")
    g.add_argument("--telemetry-batch", type=int, default=64,
                   help="cycles per put (default: %(default)s)")
    g.add_argument("--telemetry-queue", type=int, default=256,
                   help="batches queued for the network before new ones are dropped "
                   "(default: %(default)s)")
    g.add_argument("--telemetry-wait", type=number(ge=0, unit=" s"),
                   default=DEFAULT_WAIT_S,
                   help="seconds to wait for a subscriber (a recorder) before the first put; "
                   "the samples are queued meanwhile (--telemetry-queue), so a recorder "
                   "that comes up within the wait gets the run from its first cycle; 0 "
                   "publishes at once (default: %(default)s)")


def telemetry_from_args(args: argparse.Namespace) -> TelemetryConfig:
    """The :class:`TelemetryConfig` of the Zenoh flags."""
    return TelemetryConfig(args.zenoh_mode, tuple(args.connect), tuple(args.listen),
                           args.zenoh_config)


def publish_options_from_args(args: argparse.Namespace) -> PublishOptions | None:
    """The :class:`PublishOptions` of the flags, or None without ``--telemetry``."""
    if not args.telemetry:
        return None
    return PublishOptions(args.run_name, args.telemetry_batch, args.telemetry_queue,
                          args.telemetry_wait)


def close_bounded(steps: list[Any], what: str, timeout_s: float = 5.0) -> bool:
    """Run the Zenoh teardown ``steps`` (callables: undeclare, close) in a helper
    thread and wait at most ``timeout_s``; False (and a warning) if they did not
    finish. A teardown that hangs (a peer half gone, a callback still running) must
    not keep a finished process from exiting or its file from being written."""
    import threading

    errors: list[BaseException] = []

    def run() -> None:
        for step in steps:
            try:
                step()
            except Exception as err:  # reported below; the teardown goes on
                errors.append(err)

    t = threading.Thread(target=run, name=f"close {what}", daemon=True)
    t.start()
    t.join(timeout_s)
    if t.is_alive():
        log.warning("%s: Zenoh teardown did not finish within %.0f s; going on without it",
                    what, timeout_s)
        return False
    for err in errors:
        log.warning("%s: Zenoh teardown: %s", what, err)
    return True
