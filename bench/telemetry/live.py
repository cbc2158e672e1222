"""The live view: a run's channels served to Foxglove while the bench runs.

``hilbench record --live`` (and ``hilbench run --live``, which passes it to its
recorder) serves Foxglove's WebSocket protocol (ws-protocol v1, subprotocols
``foxglove.sdk.v1`` and ``foxglove.websocket.v1``) on ``127.0.0.1:8765`` by
default. Every stream the recorder takes becomes a channel there with the
same topic, schema (``ros2msg``) and encoding (``cdr``) as in the MCAP file,
so Foxglove's *Open connection* -> *Foxglove WebSocket* ->
``ws://localhost:8765`` shows and plots exactly what is being recorded, with
the simulated time as each message's time. The server has the ``time``
capability: Foxglove (and Lichtblick) stamp a live message with the server's
last published time, not with its own ``MessageData`` timestamp, and without
that capability they use the browser's clock, so a plot's time axis would be
the arrival time of each batch. Each client is sent the simulated time of its
messages before them, never going backwards (to the app a time that goes
back is a seek: it drops what it holds): a message of the stream that leads
is stamped at most ``TIME_STEP_NS`` before its own time, one of a stream
whose batch comes later with the time the leading stream has reached (at
most a batch later than its own).

Only its owner reaches it. A TCP port on 127.0.0.1 is open to every local
user, so the view checks each connection the moment it is accepted, before
it reads or sends a byte: the connecting socket of a peer on this host is a
row of ``/proc/net/tcp`` (``tcp6``) whose local address is the peer's and
whose remote address is ours, and the row's ``uid`` column is the user who
owns it. A peer of another user, or one that is not on this host (its socket
is in no table here), is closed at once and counted
(``live.refused_connections``); ``allow_others`` (``--live-allow-others``)
turns the check off. The accept loop is a plain python ``socket`` one in
front of the ``websockets`` library's handshake and framing, so the check
runs at accept, not after a handshake.

The view never slows the recording: the recorder hands whole batches to a
bounded queue, one thread of this module fans them out to the subscribed
clients, each with a bounded queue of its own; when a queue is full (a slow
viewer, more samples than a browser needs) batches are left out of the view
and counted (``live.dropped_batches``); the recording keeps them all. Only
the recorder's own, checked samples are served: what it refused never
reaches the view either.
"""

from __future__ import annotations

import contextlib
import ipaddress
import json
import logging
import os
import queue
import secrets
import socket
import struct
import threading
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

import numpy as np

from bench.recording import MESSAGE_ENCODING, SCHEMA_ENCODING
from bench.telemetry.encoding import CDR_LE_HEADER, StreamSchema
from protocols.errors import HilBenchError

log = logging.getLogger(__name__)

DEFAULT_HOST = "127.0.0.1"
DEFAULT_PORT = 8765
#: What Foxglove asks for: the SDK's name first, the original protocol's second.
SUBPROTOCOLS = ("foxglove.sdk.v1", "foxglove.websocket.v1")
OP_MESSAGE_DATA = 0x01
OP_TIME = 0x02
#: How far a message's time may run ahead of the last published time.
TIME_STEP_NS = 1_000_000
_PROC_TABLES = (Path("/proc/net/tcp"), Path("/proc/net/tcp6"))


class LiveAddress(NamedTuple):
    """Where the live view listens, and whether other users may use it."""

    host: str = DEFAULT_HOST
    port: int = DEFAULT_PORT
    allow_others: bool = False


class LiveViewError(HilBenchError, OSError):
    """The live view's server could not be started (port taken, bad address)."""


@dataclass
class LiveStats:
    """What the view served, and whom it turned away."""

    host: str = DEFAULT_HOST
    port: int = DEFAULT_PORT
    allow_others: bool = False
    channels: list[str] = field(default_factory=list)
    messages: int = 0
    dropped_batches: int = 0
    clients: int = 0
    refused_connections: int = 0

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return dict(self.__dict__)


def free_port(host: str = DEFAULT_HOST) -> int:
    """A TCP port free on ``host`` now (for ``--live-port 0`` where the port must be
    known before the view starts).

    Raises
    ------
    LiveViewError
        If ``host`` cannot be bound.
    """
    try:
        family = socket.getaddrinfo(host, 0, type=socket.SOCK_STREAM)[0][0]
        with socket.socket(family, socket.SOCK_STREAM) as s:
            s.bind((host, 0))
            return int(s.getsockname()[1])
    except OSError as err:
        raise LiveViewError(f"cannot serve the live view on {host}: "
                            f"{err.strerror or err}") from err


def _proc_hex(addr: str, port: int) -> tuple[str, str]:
    """``addr:port`` as ``/proc/net/tcp*`` writes it: the address in 32-bit words
    of host byte order, the port big-endian, both upper-case hex."""
    ip = ipaddress.ip_address(addr)
    if isinstance(ip, ipaddress.IPv6Address) and ip.ipv4_mapped is not None:
        ip = ip.ipv4_mapped
    packed = ip.packed
    words = struct.unpack(f"={len(packed) // 4}I", packed)
    return "".join(f"{w:08X}" for w in words), f"{port:04X}"


def peer_uid(ours: tuple[Any, ...], peer: tuple[Any, ...],
             tables: tuple[Path, ...] = _PROC_TABLES) -> int | None:
    """The uid owning the socket at ``peer`` that is connected to ``ours``
    (``(address, port, ...)`` as ``getsockname`` / ``getpeername`` give them),
    or None if no socket of this host's network namespace is (a remote peer, or
    one already gone)."""
    want_local = ":".join(_proc_hex(peer[0], peer[1]))
    want_remote = ":".join(_proc_hex(ours[0], ours[1]))
    for table in tables:
        try:
            lines = table.read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            cols = line.split()
            if len(cols) > 7 and cols[1] == want_local and cols[2] == want_remote:
                return int(cols[7])
    return None


@dataclass(eq=False)
class _Client:
    conn: Any  # websockets.sync.server.ServerConnection
    jobs: queue.Queue[tuple[int, bytes, list[int], int]]
    subs: dict[int, int] = field(default_factory=dict)  # channel id -> subscription id
    clock_ns: int = -1  # the last time op sent (ns), the clock of the client's app
    gone: threading.Event = field(default_factory=threading.Event)


class LiveView:
    """A Foxglove WebSocket server fed with the recorder's batches, for its owner only.

    Parameters
    ----------
    host, port : where to listen (port 0: any free port, see :attr:`port`)
    allow_others : serve any peer (no owner check)
    queue_batches : batches waiting for the view (and for each client) before new
        ones are left out of it

    Raises
    ------
    LiveViewError
        If the server cannot be started.
    """

    def __init__(self, host: str = DEFAULT_HOST, port: int = DEFAULT_PORT,
                 allow_others: bool = False, queue_batches: int = 64) -> None:
        from websockets.sync.server import serve
        from websockets.typing import Subprotocol

        try:
            infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
            family = infos[0][0]
            sock = socket.create_server((host, port), family=family, backlog=16,
                                        dualstack_ipv6=family == socket.AF_INET6
                                        and socket.has_dualstack_ipv6() and host in ("::", ""))
        except OSError as err:
            raise LiveViewError(f"cannot serve the live view on {host}:{port}: "
                                f"{err.strerror or err}") from err
        self._uid = os.getuid()
        self._queue_batches = queue_batches
        self.stats = LiveStats(host, sock.getsockname()[1], allow_others)
        self._lock = threading.Lock()
        self._clients: set[_Client] = set()
        self._channels: dict[str, tuple[int, dict[str, Any]]] = {}
        self._session = secrets.token_hex(8)
        self._jobs: queue.Queue[tuple[str, StreamSchema, bytes, int] | None] = queue.Queue(
            maxsize=queue_batches)
        # No pings: a viewer that stops reading only loses view batches. The
        # websockets server object only lends its per-connection handshake: the
        # accept loop is ours, so the owner check runs before anything else.
        self._sock = sock
        self._server = serve(self._serve_client, sock=sock,
                             subprotocols=[Subprotocol(x) for x in SUBPROTOCOLS],
                             ping_interval=None, max_size=1 << 20,
                             logger=logging.getLogger("bench.telemetry.live.ws"))
        self._handshake = self._server.handler
        self._stop = threading.Event()
        self._threads = [
            threading.Thread(target=self._accept_loop, name="live-accept", daemon=True),
            threading.Thread(target=self._work, name="live-view", daemon=True)]
        for t in self._threads:
            t.start()

    @property
    def port(self) -> int:
        """The port the server listens on."""
        return self.stats.port

    # -- connections ----------------------------------------------------------------

    def allowed(self, sock: socket.socket) -> bool:
        """True if the peer of the accepted ``sock`` may use the view."""
        if self.stats.allow_others:
            return True
        try:
            uid = peer_uid(sock.getsockname(), sock.getpeername())
        except (OSError, ValueError):
            return False
        return uid == self._uid

    def _accept_loop(self) -> None:
        self._sock.settimeout(0.2)
        while not self._stop.is_set():
            try:
                sock, addr = self._sock.accept()
            except TimeoutError:
                continue
            except OSError:
                return
            sock.settimeout(None)
            # Before a byte is read or sent: a stranger is turned away here and
            # never sees the handshake, the channels or a sample.
            if not self.allowed(sock):
                with self._lock:
                    self.stats.refused_connections += 1
                log.warning("live view: refused a connection from %s:%s (another user; "
                            "--live-allow-others serves everyone)", addr[0], addr[1])
                with contextlib.suppress(OSError):
                    sock.shutdown(socket.SHUT_RDWR)
                sock.close()
                continue
            threading.Thread(target=self._handshake, args=(sock, addr), name="live-client",
                             daemon=True).start()

    def _serve_client(self, conn: Any) -> None:
        """One client after its handshake (a thread of the websockets server)."""
        client = _Client(conn, queue.Queue(maxsize=self._queue_batches))
        writer = threading.Thread(target=self._write, args=(client,), name="live-client",
                                  daemon=True)
        conn.send(json.dumps({"op": "serverInfo", "name": "hilbench", "capabilities": ["time"],
                              "supportedEncodings": [], "metadata": {},
                              "sessionId": self._session}))
        with self._lock:
            self._clients.add(client)
            self.stats.clients += 1
            known = [ad for _, ad in self._channels.values()]
        if known:
            conn.send(json.dumps({"op": "advertise", "channels": known}))
        writer.start()
        try:
            for text in conn:
                if isinstance(text, str):
                    self._on_client_op(client, text)
        except Exception as err:  # a client's trouble is its own
            log.info("live view: client gone: %s", err)
        finally:
            with self._lock:
                self._clients.discard(client)
            client.gone.set()
            writer.join(5.0)

    def _on_client_op(self, client: _Client, text: str) -> None:
        try:
            msg = json.loads(text)
            op = msg["op"]
            if op == "subscribe":
                with self._lock:
                    for s in msg["subscriptions"]:
                        client.subs[int(s["channelId"])] = int(s["id"])
            elif op == "unsubscribe":
                gone = {int(x) for x in msg["subscriptionIds"]}
                with self._lock:
                    client.subs = {c: s for c, s in client.subs.items() if s not in gone}
        except (ValueError, KeyError, TypeError) as err:
            log.info("live view: bad client message: %s", err)

    def _write(self, client: _Client) -> None:
        head = struct.Struct("<BIQ")
        tick = struct.Struct("<BQ")
        while not client.gone.is_set():
            try:
                sub, records, times, size = client.jobs.get(timeout=0.2)
            except queue.Empty:
                continue
            try:
                for i, t in enumerate(times):
                    if t >= client.clock_ns + TIME_STEP_NS or client.clock_ns < 0:
                        client.clock_ns = t
                        client.conn.send(tick.pack(OP_TIME, t))
                    client.conn.send(head.pack(OP_MESSAGE_DATA, sub, t) + CDR_LE_HEADER
                                     + records[i * size:(i + 1) * size])
            except Exception:  # closed: its reader thread ends the client
                return

    # -- the recorder's side ----------------------------------------------------------

    def offer(self, key: str, schema: StreamSchema, records: bytes | memoryview,
              count: int) -> None:
        """A checked batch of the stream ``key`` (recorder thread; never blocks)."""
        try:
            self._jobs.put_nowait((key, schema, bytes(records), count))
        except queue.Full:
            self.stats.dropped_batches += 1

    def _channel(self, key: str, schema: StreamSchema) -> int:
        known = self._channels.get(key)
        if known is not None:
            return known[0]
        cid = len(self._channels) + 1
        ad = {"id": cid, "topic": key, "encoding": MESSAGE_ENCODING, "schemaName": schema.name,
              "schema": schema.text(), "schemaEncoding": SCHEMA_ENCODING}
        with self._lock:
            self._channels[key] = (cid, ad)
            self.stats.channels.append(key)
            clients = list(self._clients)
        for c in clients:
            with contextlib.suppress(Exception):  # closed meanwhile
                c.conn.send(json.dumps({"op": "advertise", "channels": [ad]}))
        return cid

    def _work(self) -> None:
        while True:
            job = self._jobs.get()
            if job is None:
                return
            key, schema, records, count = job
            try:
                cid = self._channel(key, schema)
                with self._lock:
                    targets = [(c, c.subs[cid]) for c in self._clients if cid in c.subs]
                if not targets:
                    continue
                times = np.rint(np.frombuffer(records, dtype=schema.dtype, count=count)["t"]
                                * 1e9).clip(0).astype(np.int64).tolist()
                for client, sub in targets:
                    try:
                        client.jobs.put_nowait((sub, records, times, schema.record_size))
                        self.stats.messages += count
                    except queue.Full:
                        self.stats.dropped_batches += 1
            except Exception as err:  # a viewer's trouble must not end the recording
                log.warning("live view: %s", err)

    def close(self) -> LiveStats:
        """Hand over what is queued, then stop the server and its clients."""
        self._jobs.put(None)
        self._threads[1].join(10.0)
        self._stop.set()
        self._threads[0].join(5.0)
        self._sock.close()
        # The wake-up pair its serve_forever (which never runs here) would close.
        for end in ("shutdown_watcher", "shutdown_notifier"):
            with contextlib.suppress(AttributeError, OSError):
                getattr(self._server, end).close()
        with self._lock:
            clients = list(self._clients)
        for c in clients:
            c.gone.set()
            with contextlib.suppress(Exception):  # already gone
                c.conn.close()
        return self.stats
