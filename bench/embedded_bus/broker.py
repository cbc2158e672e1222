"""The broker: one process per channel that *is* the bus.

Every :class:`~bench.embedded_bus.interface.EmbeddedBus` of a channel holds
one AF_UNIX stream connection to the channel's broker. The broker reads the
records each client sends, puts them on the bus in one total order, and writes
that same sequence to every client: all receivers see all frames in the same
order, as on a CAN bus. Being the one place every frame passes, it also
arbitrates, counts wire bits and load per SYNC cycle, and injects faults.

Event loop (one thread, level-triggered epoll):

1. Wait; read everything each readable client has sent, one ``recv`` each.
2. Transmit: if one client sent and no fault is configured, its bytes go
   unchanged to every other client (one ``send`` per receiver, no per-frame
   work). Otherwise frames are merged by arbitration -- a TX FIFO per sender,
   the lowest identifier among the FIFO heads wins -- and faults are applied.
3. Count wire bits of what was transmitted, *after* the receivers have their
   data, so that the bus model costs no latency.

"Pending at the same time" means: read by the broker in the same round.
The broker does not hold frames back for the wire time they would take --
a lockstep run goes faster than real time -- so the bus time is a figure in
the statistics (per frame, per SYNC cycle), not a delay.

Back-pressure: a receiver that does not read (stopped, busy) does not slow
the others: what its socket cannot take is queued for it in the broker, in
order, and sent when it reads again. Real CAN has no per-receiver flow
control, so stalling everybody for one slow node would be the wrong model;
dropping its frames (a real RX overrun) would break the bench's lockstep
guarantee that no frame is lost. The queue is bounded
(:attr:`BrokerConfig.max_queue_bytes`, 64 MiB = 800 k frames per client by
default) only to protect memory: beyond it the broker stops reading from all
clients until the laggard has caught up by half, so senders block in
``send()`` (and time out if they gave a timeout) rather than anything being
lost.

Hostile input: everything a connection sends is checked before it can
reach the bus or the broker's state -- JSON requests field by field, records
by :func:`~bench.embedded_bus.framing.check_record`. A malformed hello or
request is answered ``{"ok": false, "error": ...}``, a malformed record with a
``NOTICE_ERROR`` record; then the connection is closed and the reason logged
(one line). The frames the client sent before the bad record are on the bus;
nothing after it. Other clients see no difference. What a request can make
the broker hold is bounded like the receivers' queues: injected error frames
must fit into every receiver's queue, held-back (``delay``) frames are at most
``max_queue_bytes`` worth, control replies waiting for a reader together at
most that much, and connections that have not finished their handshake are
few, small and short-lived.

Who may connect: the socket is created with mode 0600 in a directory that
must belong to the user and not be writable by others
(:func:`~bench.embedded_bus.framing.check_private_dir`); the broker also
refuses a peer whose credentials (``SO_PEERCRED``) are another user's.

Lifetime: one broker per channel, elected by an exclusive ``flock`` on
``<channel>.lock`` in the runtime directory; the winner binds
``<channel>.sock``. With :attr:`BrokerConfig.idle_exit_s` set (as for brokers
started on demand) it exits that long after its last client left.
"""

from __future__ import annotations

import contextlib
import fcntl
import heapq
import json
import logging
import math
import os
import random
import resource
import select
import signal
import socket
import stat
import struct
import time
from array import array
from collections import deque
from dataclasses import dataclass, field
from typing import Any

from protocols.errors import BusError, ConfigError

from . import framing as fr
from . import ring as rg
from .faults import FaultConfig, FaultRule
from .wire import ERROR_FRAME_BITS, INTERFRAME_BITS, Stuffing, fd_dlc, wire_bits

LOG = logging.getLogger(__name__)

_CID = struct.Struct("<I")
_ACCT = struct.Struct("<IBB")
_SRC = struct.Struct("<H")
_READ_SIZE = 1 << 18
_COALESCE = 1 << 20
_CACHE_MAX = 1 << 12
_ID_MASK = fr.ID_MASK
_ID_EXTENDED = fr.ID_EXTENDED
_ID_REMOTE = fr.ID_REMOTE
_ID_ERROR = fr.ID_ERROR
_FLAG_FD = fr.FLAG_FD
_FLAG_BRS = fr.FLAG_BRS
_FLAG_ESI = fr.FLAG_ESI
_ERROR_BITS = ERROR_FRAME_BITS + INTERFRAME_BITS
_CAN_ERR_PROT = 0x08
_CAN_ERR_PROT_LOC_CRC_SEQ = 0x08
_PEERCRED = struct.Struct("3i")
# Per record: the time stamp's bits and the 8 header bytes after it. For a
# float64 >= 0 the bits order like the value; negatives, inf, NaN are above.
_SCAN = struct.Struct("<Q8s64x").iter_unpack
_TS_LIMIT = struct.unpack("<Q", struct.pack("<d", 1e12))[0]
_GOOD_HEADERS_MAX = 4096
_RING_TICK_S = 0.02
"""How often a broker with only ring clients reads the ring behind them (s)."""
_PUMP_MAX = 1 << 16
_LINE_MAX = 1 << 20
"""Longest request line (bytes): a hello with a thousand filters fits."""
_PENDING_MAX = 64
"""Connections not yet a bus client (handshake, control) kept at once."""
_HANDSHAKE_S = 10.0
"""Time a connection has to send its request and read the reply (s)."""
_GOODBYE_S = 2.0
"""Time a rejected client has to read why before it is cut off (s)."""
_FILTERS_MAX = 1024
_NAME_MAX = 128
_FAULT_RULES_MAX = 4096
_DURATION_MAX_S = 86_400.0
_HELLO_KEYS = frozenset(
    ("op", "version", "name", "pid", "fd", "receive_own", "bitrate", "data_bitrate", "filters",
     "data_path")
)
_FILTER_KEYS = frozenset(("can_id", "can_mask", "extended"))
_OP_KEYS: dict[str, frozenset[str]] = {
    "ping": frozenset(),
    "stats": frozenset(("since_cycle",)),
    "reset_stats": frozenset(),
    "faults": frozenset(("faults",)),
    "get_faults": frozenset(),
    "error_frame": frozenset(("count",)),
    "bus_off": frozenset(("node", "duration_s")),
    "bus_on": frozenset(("node",)),
    "filters": frozenset(("client", "filters")),
    "shutdown": frozenset(),
}


class _BadRequest(ValueError):
    """A request that does not follow the protocol."""


def _reject_constant(name: str) -> Any:
    raise _BadRequest(f"{name} is not a number")


def _int_field(req: dict[str, Any], key: str, lo: int, hi: int, default: int | None = None) -> int:
    value = req.get(key, default)
    # bool is an int to Python, never to the protocol.
    if type(value) is not int or not lo <= value <= hi:
        raise _BadRequest(f"{key!r} must be an integer in {lo}..{hi}, got {value!r:.40}")
    return value


def _opt_int_field(req: dict[str, Any], key: str, lo: int, hi: int) -> int | None:
    return None if req.get(key) is None else _int_field(req, key, lo, hi)


def _bool_field(req: dict[str, Any], key: str) -> bool:
    value = req.get(key)
    if value is not None and type(value) is not bool:
        raise _BadRequest(f"{key!r} must be true or false, got {value!r:.40}")
    return bool(value)


def _check_keys(req: dict[str, Any], allowed: frozenset[str], what: str) -> None:
    extra = set(req) - allowed
    if extra:
        names = ", ".join(repr(k)[:40] for k in sorted(extra)[:5])
        raise _BadRequest(f"unknown field(s) in {what}: {names}")


def parse_filters(raw: Any) -> list[tuple[int, int, bool | None]] | None:
    """python-can filters as JSON (``[{"can_id", "can_mask", "extended"?}]``).

    Raises
    ------
    ValueError
        If ``raw`` is not ``null`` or a list of at most 1024 such objects
        with 32-bit unsigned ``can_id`` and ``can_mask``.
    """
    if raw is None:
        return None
    if not isinstance(raw, list) or len(raw) > _FILTERS_MAX:
        raise _BadRequest(f"filters must be a list of at most {_FILTERS_MAX} objects")
    if not raw:
        return None
    out = []
    for f in raw:
        if not isinstance(f, dict):
            raise _BadRequest("each filter must be an object")
        _check_keys(f, _FILTER_KEYS, "a filter")
        can_id = _int_field(f, "can_id", 0, 0xFFFF_FFFF)
        can_mask = _int_field(f, "can_mask", 0, 0xFFFF_FFFF)
        ext = f.get("extended")
        if ext is not None and type(ext) is not bool:
            raise _BadRequest(f"filter 'extended' must be true, false or null, got {ext!r:.40}")
        out.append((can_id, can_mask, ext))
    return out


DATA_PATHS = ("socket", "ring")
ENV_PATH = "HILBENCH_BUS_PATH"


def default_data_path() -> str:
    """``$HILBENCH_BUS_PATH`` (``socket`` or ``ring``), else ``socket``.

    Raises
    ------
    ConfigError
        If the variable has another value.
    """
    value = os.environ.get(ENV_PATH) or "socket"
    if value not in DATA_PATHS:
        raise ConfigError(f"${ENV_PATH}={value!r}: use 'socket' or 'ring'")
    return value


class BrokerRunningError(BusError):
    """Another broker already serves (or is starting for) this channel."""


@dataclass(frozen=True)
class BrokerConfig:
    """Configuration of one broker, i.e. of one bus.

    Attributes
    ----------
    channel : str
        Channel name (part of the socket file name).
    runtime_dir : str or None
        Directory of the socket; ``None`` = ``$HILBENCH_BUS_DIR``, then
        ``$XDG_RUNTIME_DIR/hilbench``, then ``/tmp/hilbench-<uid>``.
    bitrate : int
        Nominal bit rate (bit/s).
    data_bitrate : int or None
        CAN FD data-phase bit rate (bit/s); ``None`` = ``bitrate``.
    idle_exit_s : float or None
        Exit this long after the last client disconnected (s); ``None`` =
        run until stopped.
    stuffing : {"exact", "worst"}
        How stuff bits are counted in the statistics.
    sync_id : int
        11-bit COB-ID that delimits cycles (CiA 301 SYNC, 0x080).
    max_queue_bytes : int
        Backlog per receiver before back-pressure (bytes, 80 per frame).
    max_cycles : int
        Completed cycles kept for :func:`~bench.embedded_bus.control.bus_stats`.
    faults : FaultConfig
        Faults injected from the start.
    data_path : {"socket", "ring"}
        How frames travel between clients: through the broker's sockets, or
        through a shared ring in the bus directory (:mod:`.ring`), with the
        broker off the frames' path. Default: ``$HILBENCH_BUS_PATH``, else
        ``"socket"``. Clients of the old protocol are served either way.
    ring_records : int
        Capacity of the ring (records, a power of two): where its senders
        block for the slowest reader. At most ``max_queue_bytes`` worth
        (rounded up to a power of two) is used.
    """

    channel: str = "hb0"
    runtime_dir: str | None = None
    bitrate: int = 1_000_000
    data_bitrate: int | None = None
    idle_exit_s: float | None = None
    stuffing: Stuffing = "exact"
    sync_id: int = 0x080
    max_queue_bytes: int = 64 << 20
    max_cycles: int = 1_000_000
    faults: FaultConfig = field(default_factory=FaultConfig)
    data_path: str = field(default_factory=lambda: default_data_path())
    ring_records: int = rg.DEFAULT_RECORDS

    def __post_init__(self) -> None:
        fr.check_channel(self.channel)
        if self.data_path not in DATA_PATHS:
            raise ConfigError(f"data_path {self.data_path!r}: use 'socket' or 'ring'")
        if self.ring_records < 1024 or self.ring_records & (self.ring_records - 1):
            raise ConfigError(f"ring_records {self.ring_records}: use a power of two >= 1024")
        if self.bitrate <= 0 or (self.data_bitrate is not None and self.data_bitrate <= 0):
            raise ConfigError("bit rates must be positive")
        if self.stuffing not in ("exact", "worst"):
            raise ConfigError(f"stuffing {self.stuffing!r}: use 'exact' or 'worst'")
        if not 0 <= self.sync_id < 0x800:
            raise ConfigError("sync_id must be an 11-bit identifier")
        if self.idle_exit_s is not None and self.idle_exit_s < 0:
            raise ConfigError("idle_exit_s must be >= 0")
        if self.max_queue_bytes < fr.RECORD_SIZE or self.max_cycles < 1:
            raise ConfigError("max_queue_bytes and max_cycles must be positive")

    @property
    def effective_data_bitrate(self) -> int:
        """Data-phase bit rate actually used (bit/s)."""
        return self.data_bitrate or self.bitrate

    def to_argv(self) -> list[str]:
        """Command-line arguments of ``python -m bench.embedded_bus`` for this config."""
        argv = ["--channel", self.channel, "--bitrate", str(self.bitrate)]
        if self.runtime_dir is not None:
            argv += ["--dir", os.fspath(self.runtime_dir)]
        if self.data_bitrate is not None:
            argv += ["--data-bitrate", str(self.data_bitrate)]
        if self.idle_exit_s is not None:
            argv += ["--idle-exit", repr(self.idle_exit_s)]
        argv += ["--stuffing", self.stuffing, "--sync-id", hex(self.sync_id)]
        argv += ["--max-queue-bytes", str(self.max_queue_bytes)]
        argv += ["--max-cycles", str(self.max_cycles)]
        argv += ["--data-path", self.data_path, "--ring-records", str(self.ring_records)]
        if self.faults.rules or self.faults.seed or self.faults.events:
            argv += ["--faults-json", json.dumps(self.faults.to_dict())]
        return argv


class _Conn:
    """One connection: a bus client after its hello, else a control peer."""

    __slots__ = (
        "bus_off",
        "bus_off_until",
        "client_id",
        "closing",
        "fileno",
        "filters",
        "good_headers",
        "inbuf",
        "is_client",
        "is_fd",
        "name",
        "out",
        "out_bytes",
        "out_off",
        "peer",
        "pid",
        "receive_own",
        "received",
        "ring_slot",
        "sock",
        "tail",
        "want_out",
    )

    def __init__(self, sock: socket.socket) -> None:
        self.sock = sock
        self.fileno = sock.fileno()
        self.is_client = False
        self.inbuf = bytearray()
        self.tail = b""
        self.out: deque[bytearray] = deque()
        self.out_off = 0
        self.out_bytes = 0
        self.want_out = False
        self.closing = False
        self.client_id = 0
        self.name = ""
        self.pid = 0
        self.is_fd = False
        self.receive_own = False
        self.filters: list[tuple[int, int, bool | None]] | None = None
        self.bus_off = False
        self.bus_off_until: float | None = None
        self.peer = ""
        self.received = 0
        self.good_headers: set[bytes] = set()
        self.ring_slot = -1


def _priority(cid: int) -> int:
    """Arbitration rank of an identifier word: lower wins the bus.

    The bits in transmission order are ID[28:18] (base), then RTR (base
    frame) or SRR = 1 (extended), IDE, ID[17:0] and RTR (extended); a
    dominant 0 wins, so comparing these bit strings as integers ranks frames
    the way the bus does (a base frame beats an extended one with the same
    base identifier, a data frame beats a remote frame).
    """
    ident = cid & fr.ID_MASK
    rtr = 1 if cid & fr.ID_REMOTE else 0
    if cid & fr.ID_EXTENDED:
        return ((ident >> 18) << 2 | 0b11) << 19 | (ident & 0x3FFFF) << 1 | rtr
    return (ident << 2 | rtr << 1) << 19


def arbitrate(queues: list[list[bytes]]) -> list[bytes]:
    """Bus order of frames pending at the same time in several nodes.

    Each node's frames stay in their order (one TX FIFO per node, as in a
    CAN controller without priority queues); among the heads of the FIFOs
    the lowest arbitration rank wins, then the next round starts.

    Parameters
    ----------
    queues : list of list of bytes
        Records per sender, oldest first.

    Returns
    -------
    list of bytes
        All records, in the order they win the bus.
    """
    fifos = [deque((_priority(_CID.unpack_from(r, 8)[0]), r) for r in q) for q in queues if q]
    if len(fifos) == 1:
        return [r for _, r in fifos[0]]
    order: list[bytes] = []
    while fifos:
        best = min(fifos, key=lambda f: f[0][0])
        order.append(best.popleft()[1])
        if not best:
            fifos.remove(best)
    return order


def _matches(cid: int, filters: list[tuple[int, int, bool | None]]) -> bool:
    """python-can's filter rule (see ``BusABC.set_filters``)."""
    ident = cid & fr.ID_MASK
    ext = bool(cid & fr.ID_EXTENDED)
    for can_id, mask, extended in filters:
        if extended is not None and extended != ext:
            continue
        if (can_id ^ ident) & mask == 0:
            return True
    return False


class Broker:
    """The bus of one channel, served from the calling thread.

    Use :meth:`open` (or the context manager) to claim the channel, then
    :meth:`serve_forever`; :meth:`request_stop` ends it from a signal handler
    or another thread.

    Parameters
    ----------
    config : BrokerConfig
        What bus to be.
    """

    def __init__(self, config: BrokerConfig) -> None:
        self.config = config
        self._dir = fr.runtime_dir(config.runtime_dir)
        self.socket_path = fr.socket_path(self._dir, config.channel)
        self._lock_path = fr.lock_path(self._dir, config.channel)
        self._lock_fd = -1
        self._listener: socket.socket | None = None
        self._listen_ino = 0
        self._wake_r, self._wake_w = socket.socketpair()
        self._wake_r.setblocking(False)
        self._wake_w.setblocking(False)
        self._ep = select.epoll()
        self._conns: dict[int, _Conn] = {}
        self._clients: tuple[_Conn, ...] = ()
        self._next_id = 1
        self._stopping = False
        self._paused = False
        self._idle_since: float | None = time.monotonic()
        self._buf = bytearray(_READ_SIZE)
        self._view = memoryview(self._buf)
        self._acct: list[bytes] = []
        self._bits_cache: dict[bytes, tuple[int, int]] = {}
        self._exact = config.stuffing == "exact"
        # Held-back frames: (due at transmitted-frame count, order, record).
        self._delayed: list[tuple[int, int, bytes]] = []
        self._delay_seq = 0
        self._tx_count = 0
        self._held_max = max(config.max_queue_bytes // fr.RECORD_SIZE, 1)
        self._timers: dict[int, float] = {}
        # Connections that are not (or no longer) bus clients, with the
        # time by which they must be done.
        self._deadlines: dict[_Conn, float] = {}
        self._uid = os.getuid()
        soft, _ = resource.getrlimit(resource.RLIMIT_NOFILE)
        self._conns_max = max(min(soft - 16, 4096), 8) if soft > 0 else 4096
        self._ring: rg.Ring | None = None
        self._ring_path = rg.ring_path(self._dir, config.channel)
        self._ring_r = 0
        self._ring_pending: deque[bytes] = deque()
        self._ring_credit: dict[int, int] = {}
        self._ring_wake: socket.socket | None = None
        self._waker: socket.socket | None = None
        self._ring_eager = False
        self._set_faults(config.faults)
        self._reset_stats()

    # -- lifetime ---------------------------------------------------------

    def open(self) -> None:
        """Claim the channel: take its lock, bind and listen.

        Raises
        ------
        BrokerRunningError
            If another process holds the channel's lock.
        BusError
            If the socket cannot be bound.
        """
        self._lock_fd = self._take_lock()
        try:
            self._remove_stale_socket()
            lsock = self._bind_private()
        except BaseException:
            self._release_lock()
            raise
        if self.config.data_path == "ring":
            try:
                self._open_ring()
            except BaseException:
                lsock.close()
                self._close_ring()
                self._release_lock()
                raise
        lsock.setblocking(False)
        self._listener = lsock
        self._ep.register(lsock.fileno(), select.EPOLLIN)
        self._ep.register(self._wake_r.fileno(), select.EPOLLIN)
        LOG.info("broker pid %d serves %s", os.getpid(), self.socket_path)

    def _open_ring(self) -> None:
        """Create the ring, take slot 0 as its lazy reader, bind the wake socket."""
        # The bound of the socket path (max_queue_bytes per receiver) holds
        # here too, if it is the smaller one.
        per_queue = 1 << max(math.ceil(math.log2(max(self.config.max_queue_bytes
                                                        // fr.RECORD_SIZE, 1))), 10)
        ring = rg.Ring.create(self._ring_path, min(self.config.ring_records, per_queue))
        self._ring = ring
        ring.lock()
        try:
            ring.claim(fr.SOURCE_BROKER, os.getpid(), rg.SLOT_LAZY)
            ring.set_sleeping(0, True)
            ring.set_flags(0 if self._simple else rg.RING_VIA_BROKER)
        finally:
            ring.unlock()
        self._ring_wake = _bind_wake(rg.wake_path(self._dir, self.config.channel, 0))
        self._waker = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._waker.setblocking(False)
        self._ep.register(self._ring_wake.fileno(), select.EPOLLIN)

    def _close_ring(self) -> None:
        if self._ring_wake is not None:
            with contextlib.suppress(OSError):
                os.unlink(rg.wake_path(self._dir, self.config.channel, 0))
            self._ring_wake.close()
            self._ring_wake = None
        if self._waker is not None:
            self._waker.close()
            self._waker = None
        if self._ring is not None:
            with contextlib.suppress(OSError):
                if os.stat(self._ring_path).st_ino == os.fstat(self._ring.fd).st_ino:
                    os.unlink(self._ring_path)
            self._ring.close()
            self._ring = None

    def _remove_stale_socket(self) -> None:
        """Holding the lock, a socket file at our path is a dead broker's."""
        path = self.socket_path
        try:
            st = os.lstat(path)
        except FileNotFoundError:
            return
        except OSError as err:
            raise BusError(f"cannot check {path}: {err.strerror}") from err
        if not stat.S_ISSOCK(st.st_mode):
            raise BusError(f"{path} exists and is not a socket: remove it")
        try:
            os.unlink(path)
        except FileNotFoundError:
            pass
        except OSError as err:
            raise BusError(f"cannot remove the stale socket {path}: {err.strerror}") from err
        LOG.info("removed the stale socket %s of a broker that is gone", path)

    def _bind_private(self) -> socket.socket:
        """Bind the listener with mode 0600 and check it before listening.

        The file mode of an AF_UNIX socket decides who may connect. It comes
        from the umask at bind(), so bind under a umask that leaves 0600,
        then set and check the mode explicitly; nobody can connect before
        listen(), which comes last.
        """
        path = os.fspath(self.socket_path)
        lsock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
        try:
            old = os.umask(0o177)
            try:
                lsock.bind(path)
            finally:
                os.umask(old)
            os.chmod(path, 0o600)
            st = os.lstat(path)
            if (
                not stat.S_ISSOCK(st.st_mode)
                or stat.S_IMODE(st.st_mode) != 0o600
                or st.st_uid != self._uid
            ):
                raise BusError(
                    f"socket {path} has mode {stat.S_IMODE(st.st_mode):04o}, owner uid"
                    f" {st.st_uid}: expected 0600 and uid {self._uid}"
                )
            self._listen_ino = st.st_ino
            lsock.listen(128)
        except OSError as err:
            lsock.close()
            raise BusError(f"cannot listen on {path}: {err.strerror}") from err
        except BaseException:
            lsock.close()
            raise
        return lsock

    def _take_lock(self) -> int:
        """The channel's lock file, exclusively locked.

        A broker removes its lock file on exit, while still holding it; so a
        lock won on a file that is no longer at the path (opened just before
        the unlink) elects nobody, and the attempt is repeated on the new file.
        """
        for _ in range(100):
            fd = os.open(self._lock_path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o600)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                raise BrokerRunningError(
                    f"a broker already serves channel {self.config.channel!r} in {self._dir}"
                ) from None
            try:
                if os.stat(self._lock_path).st_ino == os.fstat(fd).st_ino:
                    return fd
            except FileNotFoundError:
                pass
            os.close(fd)
        raise BusError(f"cannot take the lock {self._lock_path}")

    def request_stop(self) -> None:
        """Make :meth:`serve_forever` return (async-signal and thread safe)."""
        self._stopping = True
        with contextlib.suppress(OSError):
            self._wake_w.send(b"x")

    def close(self) -> None:
        """Disconnect everybody, remove the socket, release the channel."""
        if self._listener is not None:
            with contextlib.suppress(OSError):
                if os.stat(self.socket_path).st_ino == self._listen_ino:
                    os.unlink(self.socket_path)
            self._listener.close()
            self._listener = None
        for conn in list(self._conns.values()):
            self._close(conn)
        self._close_ring()
        self._release_lock()
        self._ep.close()
        self._wake_r.close()
        self._wake_w.close()

    def _release_lock(self) -> None:
        if self._lock_fd >= 0:
            # Remove the file while still holding it (see _take_lock): per-run
            # channel names would otherwise leave a file each.
            with contextlib.suppress(OSError):
                if os.stat(self._lock_path).st_ino == os.fstat(self._lock_fd).st_ino:
                    os.unlink(self._lock_path)
            os.close(self._lock_fd)
            self._lock_fd = -1

    def __enter__(self) -> Broker:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # -- event loop -------------------------------------------------------

    def serve_forever(self) -> None:
        """Run the bus until :meth:`request_stop` or the idle timeout."""
        assert self._listener is not None, "open() first"
        listen_fd = self._listener.fileno()
        wake_fd = self._wake_r.fileno()
        conns = self._conns
        poll = self._ep.poll
        read = self._read_client
        epoll_in = select.EPOLLIN | select.EPOLLHUP | select.EPOLLERR
        epoll_out = select.EPOLLOUT
        ring_fd = -1 if self._ring_wake is None else self._ring_wake.fileno()
        while not self._stopping:
            busy = self._idle_since is None and not self._timers and not self._deadlines
            timeout = -1.0 if busy else self._poll_timeout()
            if self._ring is not None:
                timeout = self._ring_timeout(timeout)
            events = poll(timeout)
            batches: list[tuple[_Conn, bytes]] = []
            for fd, ev in events:
                conn = conns.get(fd)
                if conn is None:
                    if fd == listen_fd:
                        self._accept()
                    elif fd == wake_fd:
                        with contextlib.suppress(OSError):
                            self._wake_r.recv(4096)
                    elif fd == ring_fd:
                        with contextlib.suppress(OSError):
                            while self._ring_wake is not None:
                                self._ring_wake.recv(64, socket.MSG_DONTWAIT)
                    continue
                if ev & epoll_in:
                    if conn.is_client:
                        data = read(conn)
                    elif conn.closing:
                        # Done with it: only its end (or its deadline) is awaited.
                        if ev & (select.EPOLLHUP | select.EPOLLERR):
                            self._close(conn)
                        data = None
                    else:
                        data = self._read_line(conn)
                    if data:
                        batches.append((conn, data))
                if ev & epoll_out and conn.fileno in conns:
                    self._flush(conn)
            if batches:
                self._reads += len(batches)
                if len(batches) == 1 and self._simple:
                    sender, data = batches[0]
                    if sender.bus_off:
                        self._faults_hit["bus_off"] += len(data) // fr.RECORD_SIZE
                    elif self._ring is not None:
                        self._ring_put(data)
                    else:
                        self._broadcast(data, sender)
                        self._acct.append(data)
                else:
                    self._transmit(batches)
                if self._ring is not None:
                    self._ring_credits(batches)
            if self._ring is not None:
                self._ring_service()
            if self._acct:
                self._account()
            if self._timers:
                self._run_timers()
            if self._deadlines:
                self._run_deadlines()
            idle = self.config.idle_exit_s
            since = self._idle_since
            if since is not None and idle is not None and time.monotonic() - since >= idle:
                LOG.info("no client for %.1f s, exiting", idle)
                break

    def _poll_timeout(self) -> float:
        timeout = -1.0
        now = time.monotonic()
        if self._idle_since is not None and self.config.idle_exit_s is not None:
            timeout = max(self._idle_since + self.config.idle_exit_s - now, 0.0)
        for due in (*self._timers.values(), *self._deadlines.values()):
            left = max(due - now, 0.0)
            timeout = left if timeout < 0 else min(timeout, left)
        return timeout

    def _run_deadlines(self) -> None:
        now = time.monotonic()
        for conn, due in list(self._deadlines.items()):
            if due <= now:
                if conn.closing:
                    self._close(conn)
                else:
                    self._drop(conn, "no complete request in time")

    def _accept(self) -> None:
        assert self._listener is not None
        while True:
            try:
                sock, _ = self._listener.accept()
            except (BlockingIOError, InterruptedError):
                return
            except OSError as err:
                # Out of descriptors despite the cap: let the backlog wait
                # rather than spin on a listener that stays readable.
                LOG.warning("accept failed: %s", err)
                return
            sock.setblocking(False)
            try:
                pid, uid, _ = _PEERCRED.unpack(
                    sock.getsockopt(socket.SOL_SOCKET, socket.SO_PEERCRED, _PEERCRED.size)
                )
            except OSError:
                pid, uid = 0, -1
            if uid not in (self._uid, 0):
                # The socket's mode keeps others out; this is the second lock.
                LOG.warning("refused pid %d of uid %d: not the owner of this bus", pid, uid)
                with contextlib.suppress(OSError):
                    sock.send(fr.encode_line({"ok": False, "error": "not the owner of this bus"}))
                sock.close()
                continue
            if len(self._conns) >= self._conns_max:
                LOG.warning("refused pid %d: %d connections already", pid, len(self._conns))
                sock.close()
                continue
            if len(self._deadlines) >= _PENDING_MAX:
                # The oldest is the likeliest to be stuck.
                self._drop(next(iter(self._deadlines)), "too many connections in handshake")
            conn = _Conn(sock)
            conn.peer = f"pid {pid}"
            self._conns[conn.fileno] = conn
            self._deadlines[conn] = time.monotonic() + _HANDSHAKE_S
            self._ep.register(conn.fileno, select.EPOLLIN)

    def _read_client(self, conn: _Conn) -> bytes | None:
        """Everything whole the client has sent so far, or None."""
        try:
            n = conn.sock.recv_into(self._buf)
        except (BlockingIOError, InterruptedError):
            return None
        except OSError:
            n = 0
        if n == 0:
            self._close(conn)
            return None
        data = bytes(self._view[:n])
        if conn.tail:
            data = conn.tail + data
            conn.tail = b""
        part = len(data) % fr.RECORD_SIZE
        if part:
            conn.tail = data[-part:]
            data = data[:-part]
        return self._checked(conn, data)

    def _checked(self, conn: _Conn, data: bytes) -> bytes | None:
        """The records of ``data`` up to the first malformed one, which ends the client.

        A node sends few distinct headers (identifier, flags, length): each
        is checked in full once, later records only for a new header or a
        time stamp that is not a plain positive number -- one C-level scan
        per read, as this is on every frame's path.
        """
        good = conn.good_headers
        for bits, head in _SCAN(data):
            if bits >= _TS_LIMIT or head not in good:
                return self._checked_slowly(conn, data)
        conn.received += len(data) // fr.RECORD_SIZE
        return data

    def _checked_slowly(self, conn: _Conn, data: bytes) -> bytes | None:
        good = conn.good_headers
        size = fr.RECORD_SIZE
        for off in range(0, len(data), size):
            err = fr.check_record(data, off, conn.is_fd, conn.client_id)
            if err is not None:
                self._drop(conn, f"record {conn.received + off // size}: {err}")
                return data[:off] or None
            if len(good) >= _GOOD_HEADERS_MAX:
                good.clear()
            good.add(data[off + 8 : off + 16])
        conn.received += len(data) // size
        return data

    def _drop(self, conn: _Conn, reason: str) -> None:
        """Cut off a connection that broke the protocol: tell it why, log it."""
        if conn.closing:
            self._close(conn)
            return
        if conn.is_client:
            LOG.warning(
                "client %d (%s, %s) disconnected: %s", conn.client_id, conn.name, conn.peer, reason
            )
            self._retire(conn)
            self._send(conn, fr.notice_error(reason))
            self._deadlines[conn] = time.monotonic() + _GOODBYE_S
            self._finish(conn)
            return
        LOG.warning("connection of %s disconnected: %s", conn.peer, reason)
        self._reply(conn, {"ok": False, "error": reason}, close=True)

    def _retire(self, conn: _Conn) -> None:
        """Take a client off the bus (its connection may live on a little)."""
        if not conn.is_client:
            return
        conn.is_client = False
        self._clients = tuple(c for c in self._clients if c is not conn)
        self._timers.pop(conn.client_id, None)
        if conn.ring_slot >= 0 and self._ring is not None:
            # Dead or disconnected: its read index no longer holds senders back.
            self._ring.lock()
            try:
                self._ring.release(conn.ring_slot)
            finally:
                self._ring.unlock()
            self._ring_credit.pop(conn.ring_slot, None)
            conn.ring_slot = -1
            with contextlib.suppress(OSError):
                os.unlink(rg.wake_path(self._dir, self.config.channel, conn.client_id))
        self._ring_eagerness()
        if not self._clients:
            self._idle_since = time.monotonic()
        if self._paused:
            self._maybe_resume()

    def _read_line(self, conn: _Conn) -> bytes | None:
        """Handshake / control input: one JSON request per line."""
        try:
            chunk = conn.sock.recv(1 << 16)
        except (BlockingIOError, InterruptedError):
            return None
        except OSError:
            chunk = b""
        if not chunk:
            self._close(conn)
            return None
        nl = chunk.find(b"\n")
        if nl >= 0:
            nl += len(conn.inbuf)
        conn.inbuf += chunk
        if nl < 0:
            if len(conn.inbuf) > _LINE_MAX:
                self._drop(conn, f"request line longer than {_LINE_MAX} bytes")
            return None
        if nl > _LINE_MAX:
            self._drop(conn, f"request line longer than {_LINE_MAX} bytes")
            return None
        line = bytes(conn.inbuf[:nl])
        rest = bytes(conn.inbuf[nl + 1 :])
        conn.inbuf = bytearray()
        try:
            req = json.loads(line, parse_constant=_reject_constant)
            if not isinstance(req, dict):
                raise _BadRequest("a request is a JSON object")
        except RecursionError:
            self._drop(conn, "bad request: nested too deeply")
            return None
        except ValueError as err:
            self._drop(conn, f"bad request: {str(err)[:200]}")
            return None
        if req.get("op") == "hello":
            try:
                self._hello(conn, req)
            except _BadRequest as err:
                self._drop(conn, f"bad hello: {err}")
                return None
            if not conn.is_client:
                return None
            part = len(rest) % fr.RECORD_SIZE
            conn.tail = rest[len(rest) - part :] if part else b""
            return self._checked(conn, rest[: len(rest) - part]) if len(rest) > part else None
        op = req.get("op")
        try:
            reply, payload = self._control(conn, req)
        except (_BadRequest, ConfigError, KeyError) as err:
            self._drop(conn, f"bad request {str(op)[:40]!r}: {str(err)[:200]}")
            return None
        except Exception as err:
            # One request must not take the bus down with it.
            LOG.debug("request %.40r of %s failed", op, conn.peer, exc_info=True)
            self._drop(conn, f"request {str(op)[:40]!r} failed: {err!r:.200}")
            return None
        self._reply(conn, reply, payload, close=True)
        return None

    def _reply(
        self, conn: _Conn, obj: dict[str, Any], payload: bytes = b"", close: bool = False
    ) -> None:
        if payload:
            obj["payload"] = len(payload)
        self._send(conn, fr.encode_line(obj) + payload)
        if close:
            self._finish(conn)

    def _finish(self, conn: _Conn) -> None:
        """Close once what is queued for ``conn`` is sent; read nothing more from it."""
        conn.closing = True
        if not conn.out:
            self._close(conn)
            return
        # Level-triggered: input we will never read would wake us forever.
        with contextlib.suppress(OSError):
            self._ep.modify(conn.fileno, select.EPOLLOUT)

    # -- clients ----------------------------------------------------------

    def _hello(self, conn: _Conn, req: dict[str, Any]) -> None:
        """Make ``conn`` a bus client, or refuse it with a reason.

        Raises
        ------
        _BadRequest
            If a field is missing, of the wrong type or out of range.
        """
        cfg = self.config
        version = req.get("version")
        if version != fr.PROTOCOL_VERSION or type(version) is not int:
            raise _BadRequest(f"protocol version {version!r:.20} != broker's {fr.PROTOCOL_VERSION}")
        _check_keys(req, _HELLO_KEYS, "hello")
        name = req.get("name")
        if name is not None and (
            not isinstance(name, str) or len(name) > _NAME_MAX or not name.isprintable()
        ):
            raise _BadRequest(f"'name' must be up to {_NAME_MAX} printable characters")
        pid = _opt_int_field(req, "pid", 0, 0x7FFF_FFFF) or 0
        is_fd = _bool_field(req, "fd")
        receive_own = _bool_field(req, "receive_own")
        bitrate = _opt_int_field(req, "bitrate", 1, 1 << 32)
        data_bitrate = _opt_int_field(req, "data_bitrate", 1, 1 << 32)
        filters = parse_filters(req.get("filters"))
        data_path = req.get("data_path")
        if data_path not in (None, *DATA_PATHS):
            raise _BadRequest(f"'data_path' must be 'socket' or 'ring', got {data_path!r:.40}")
        err = None
        if bitrate not in (None, cfg.bitrate):
            err = (
                f"channel {cfg.channel!r} runs at {cfg.bitrate} bit/s, "
                f"the bus was opened with bitrate={bitrate}"
            )
        elif is_fd and data_bitrate not in (None, cfg.effective_data_bitrate):
            err = (
                f"channel {cfg.channel!r} has a data bit rate of {cfg.effective_data_bitrate} "
                f"bit/s, the bus was opened with data_bitrate={data_bitrate}"
            )
        if err is not None:
            LOG.warning("connection of %s refused: %s", conn.peer, err)
            self._reply(conn, {"ok": False, "error": err}, close=True)
            return
        used = {c.client_id for c in self._clients}
        while self._next_id in used or self._next_id == fr.SOURCE_BROKER:
            self._next_id = self._next_id % 0xFFFF + 1
        conn.client_id = self._next_id
        self._next_id = self._next_id % 0xFFFF + 1
        conn.is_client = True
        conn.name = name or f"pid{pid}"
        conn.pid = pid
        conn.is_fd = is_fd
        conn.receive_own = receive_own
        conn.filters = filters
        self._deadlines.pop(conn, None)
        welcome: dict[str, Any] = {
            "ok": True,
            "version": fr.PROTOCOL_VERSION,
            "client": conn.client_id,
            "broker_pid": os.getpid(),
            "bitrate": cfg.bitrate,
            "data_bitrate": cfg.effective_data_bitrate,
            "record_size": fr.RECORD_SIZE,
        }
        if data_path == "ring" and self._ring is not None:
            self._ring.lock()
            try:
                conn.ring_slot = self._ring.claim(conn.client_id, pid, 0)
            except BusError as claim_err:
                LOG.warning("client %d served by socket: %s", conn.client_id, claim_err)
            finally:
                self._ring.unlock()
            if conn.ring_slot >= 0:
                welcome["ring"] = {"slot": conn.ring_slot, "capacity": self._ring.capacity}
        self._clients = (*self._clients, conn)
        self._ring_eagerness()
        self._idle_since = None
        if self._paused:
            self._set_reading(conn, False)
        self._reply(conn, welcome)
        LOG.info("client %d (%s, pid %d) joined", conn.client_id, conn.name, conn.pid)

    def _close(self, conn: _Conn) -> None:
        if self._conns.pop(conn.fileno, None) is None:
            return
        self._deadlines.pop(conn, None)
        with contextlib.suppress(OSError, ValueError):
            self._ep.unregister(conn.fileno)
        conn.sock.close()
        if conn.is_client:
            LOG.info("client %d (%s) left", conn.client_id, conn.name)
            self._retire(conn)

    def _send(self, conn: _Conn, payload: bytes | bytearray) -> None:
        """Queue-or-send ``payload`` to one connection, never blocking."""
        if conn.out:
            last = conn.out[-1]
            if len(last) < _COALESCE:
                # One big buffer instead of one per batch: a stalled receiver
                # then catches up in a few large sends.
                last += payload
            else:
                conn.out.append(bytearray(payload))
            conn.out_bytes += len(payload)
        else:
            try:
                n = conn.sock.send(payload)
            except (BlockingIOError, InterruptedError):
                n = 0
            except OSError:
                # Peer gone; its EPOLLHUP / EOF will close it.
                return
            if n == len(payload):
                return
            conn.out.append(bytearray(payload[n:]))
            conn.out_off = 0
            conn.out_bytes += len(payload) - n
            self._want_out(conn, True)
        if conn.out_bytes > self.config.max_queue_bytes and not self._paused and conn.is_client:
            LOG.warning(
                "client %d (%s) is %d bytes behind: pausing all senders",
                conn.client_id,
                conn.name,
                conn.out_bytes,
            )
            self._paused = True
            for c in self._clients:
                self._set_reading(c, False)

    def _flush(self, conn: _Conn) -> None:
        out = conn.out
        while out:
            head = out[0]
            try:
                with memoryview(head) as view:
                    n = conn.sock.send(view[conn.out_off :])
            except (BlockingIOError, InterruptedError):
                break
            except OSError:
                self._close(conn)
                return
            conn.out_bytes -= n
            conn.out_off += n
            if conn.out_off < len(head):
                break
            out.popleft()
            conn.out_off = 0
        if not out:
            self._want_out(conn, False)
            if conn.closing:
                self._close(conn)
                return
        if self._paused:
            self._maybe_resume()

    def _maybe_resume(self) -> None:
        limit = self.config.max_queue_bytes // 2
        if all(c.out_bytes <= limit for c in self._clients):
            LOG.info("receivers caught up: resuming")
            self._paused = False
            for c in self._clients:
                self._set_reading(c, True)

    def _set_reading(self, conn: _Conn, on: bool) -> None:
        ev = (select.EPOLLIN if on else 0) | (select.EPOLLOUT if conn.want_out else 0)
        with contextlib.suppress(OSError):
            self._ep.modify(conn.fileno, ev)

    def _want_out(self, conn: _Conn, on: bool) -> None:
        if conn.want_out == on:
            return
        conn.want_out = on
        reading = not conn.closing and not (self._paused and conn.is_client)
        ev = (select.EPOLLIN if reading else 0) | (select.EPOLLOUT if on else 0)
        with contextlib.suppress(OSError):
            self._ep.modify(conn.fileno, ev)

    # -- transmission -----------------------------------------------------

    def _broadcast(self, data: bytes | bytearray, sender: _Conn | None) -> None:
        """Deliver one sender's frames, unchanged, to every receiver."""
        for conn in self._clients:
            if (conn is sender and not conn.receive_own) or conn.bus_off:
                continue
            if conn.filters is None:
                self._send(conn, data)
            else:
                kept = self._filtered(data, conn.filters)
                if kept:
                    self._send(conn, kept)

    @staticmethod
    def _filtered(data: bytes | bytearray, filters: list[tuple[int, int, bool | None]]) -> bytes:
        size = fr.RECORD_SIZE
        unpack = _CID.unpack_from
        keep = []
        for off in range(0, len(data), size):
            (cid,) = unpack(data, off + 8)
            if cid & fr.ID_ERROR or _matches(cid, filters):
                keep.append(data[off : off + size])
        return b"".join(keep)

    def _transmit(self, batches: list[tuple[_Conn, bytes]]) -> None:
        """Arbitrate several senders' frames, apply faults, deliver."""
        size = fr.RECORD_SIZE
        queues: list[list[bytes]] = []
        for sender, data in batches:
            if sender.bus_off:
                self._faults_hit["bus_off"] += len(data) // size
                continue
            queues.append([data[off : off + size] for off in range(0, len(data), size)])
        self._put_on_bus(arbitrate(queues))

    def _put_on_bus(self, frames: list[bytes]) -> None:
        """Apply faults to frames in bus order, then deliver and count them."""
        sent: list[bytes] = []
        rules = self._rules or self._any_rules
        held = self._delayed
        sync_id = self.config.sync_id
        for rec in frames:
            if (self._events or rules) and _CID.unpack_from(rec, 8)[0] == sync_id:
                self._fault_sync += 1
                if self._events:
                    sent.extend(self._fault_events())
            fate = self._fate(rec) if rules else None
            if fate is None:
                sent.append(rec)
            elif fate.action == "drop":
                self._faults_hit["drop"] += 1
                continue
            elif fate.action == "delay":
                self._faults_hit["delay"] += 1
                if len(held) >= self._held_max:
                    # Memory bound: the held frame due first goes out early.
                    sent.append(heapq.heappop(held)[2])
                self._delay_seq += 1
                heapq.heappush(held, (self._tx_count + fate.delay_frames, self._delay_seq, rec))
                continue
            elif fate.action == "corrupt":
                sent.append(self._corrupt(rec, fate))
            else:
                self._faults_hit["error"] += 1
                sent.append(self._error_record())
                sent.append(rec)
            # A held frame is due once delay_frames frames went out after it.
            self._tx_count += 1
            while held and held[0][0] <= self._tx_count:
                sent.append(heapq.heappop(held)[2])
        self._simple = not self._rules and not self._delayed and not self._events
        if self._ring is not None:
            self._ring_sync_flags()
        if not sent:
            return
        everything = b"".join(sent)
        if self._ring is not None:
            self._ring_put(everything)
            return
        senders = {_SRC.unpack_from(rec, 14)[0] for rec in sent}
        for conn in self._clients:
            if conn.bus_off:
                continue
            if conn.client_id in senders and not conn.receive_own:
                mine = conn.client_id
                data = b"".join(r for r in sent if _SRC.unpack_from(r, 14)[0] != mine)
            else:
                data = everything
            if data and conn.filters is not None:
                data = self._filtered(data, conn.filters)
            if data:
                self._send(conn, data)
        self._acct.append(everything)

    def _fate(self, rec: bytes) -> FaultRule | None:
        (cid,) = _CID.unpack_from(rec, 8)
        rules = self._rules.get(cid)
        if self._any_rules and not cid & (fr.ID_ERROR | fr.ID_EXTENDED):
            rules = [*(rules or ()), *self._any_rules]
        if not rules:
            return None
        sync = self._fault_sync
        for rule in rules:
            if rule.active(sync) and (
                rule.probability >= 1.0 or self._rng.random() < rule.probability
            ):
                return rule
        return None

    def _fault_events(self) -> list[bytes]:
        """Bus-off changes and babble frames due at the SYNC just counted."""
        sync = self._fault_sync
        out: list[bytes] = []
        for event in self._events:
            active = event.active(sync)
            if event.op == "bus_off":
                try:
                    conn = self._find_client(event.node)
                except KeyError:
                    continue
                if active != conn.bus_off:
                    self._set_bus_off(conn, active)
                    if active:
                        self._faults_hit["bus_off_events"] = (
                            self._faults_hit.get("bus_off_events", 0) + 1)
            elif active:
                out.extend(fr.RECORD.pack(time.time(), event.cob_id, 0, len(event.data),
                                          fr.SOURCE_BROKER, event.data)
                           for _ in range(event.count))
                self._faults_hit["babble"] = self._faults_hit.get("babble", 0) + event.count
        return out

    def _corrupt(self, rec: bytes, rule: FaultRule) -> bytes:
        (cid,) = _CID.unpack_from(rec, 8)
        length = rec[13]
        if cid & fr.ID_REMOTE or length == 0:
            return rec
        nbits = 8 * length
        bit = self._rng.randrange(nbits) if rule.bit is None else rule.bit % nbits
        out = bytearray(rec)
        out[fr.HEADER_SIZE + bit // 8] ^= 0x80 >> (bit % 8)
        self._faults_hit["corrupt"] += 1
        return bytes(out)

    @staticmethod
    def _error_record() -> bytes:
        # Like a SocketCAN error frame: protocol violation in the CRC sequence.
        data = bytes([0, 0, 0, _CAN_ERR_PROT_LOC_CRC_SEQ, 0, 0, 0, 0])
        return fr.RECORD.pack(
            time.time(), fr.ID_ERROR | _CAN_ERR_PROT, 0, 8, fr.SOURCE_BROKER, data
        )

    # -- faults, timers ---------------------------------------------------

    def _set_faults(self, faults: FaultConfig) -> None:
        self._faults = faults
        self._rng = random.Random(faults.seed)
        self._rules: dict[int, list[FaultRule]] = {}
        self._any_rules = [rule for rule in faults.rules if rule.any_id]
        for rule in faults.rules:
            if rule.any_id:
                continue
            cid = rule.cob_id | (fr.ID_EXTENDED if rule.extended else 0)
            self._rules.setdefault(cid, []).append(rule)
        self._events = faults.events
        self._fault_sync = 0
        self._simple = (not self._rules and not self._any_rules and not self._delayed
                        and not self._events)
        if getattr(self, "_ring", None) is not None:
            self._ring_sync_flags()

    def _find_client(self, node: Any) -> _Conn:
        for conn in self._clients:
            if node in (conn.client_id, conn.name) or (isinstance(node, int) and node == conn.pid):
                return conn
        raise KeyError(f"no client {node!r} on channel {self.config.channel!r}")

    def _set_bus_off(self, conn: _Conn, off: bool, duration_s: float | None = None) -> None:
        conn.bus_off = off
        if conn.ring_slot >= 0 and self._ring is not None:
            # A ring client reads its state from its slot, not from the socket.
            # Flush first: what was put on the bus before the change is heard.
            while self._ring_pending and self._ring_try(self._ring_pending[0]):
                self._ring_pending.popleft()
            self._ring.lock()
            try:
                self._ring.set_bus_off(conn.ring_slot, off)
            finally:
                self._ring.unlock()
        else:
            code = fr.NOTICE_BUS_OFF if off else fr.NOTICE_BUS_ON
            notice = fr.RECORD.pack(time.time(), code, fr.FLAG_NOTICE, 0, fr.SOURCE_BROKER, b"")
            self._send(conn, notice)
        if off and duration_s is not None:
            self._timers[conn.client_id] = time.monotonic() + duration_s
        else:
            self._timers.pop(conn.client_id, None)
        LOG.info("client %d (%s) bus-%s", conn.client_id, conn.name, "off" if off else "on")

    def _run_timers(self) -> None:
        now = time.monotonic()
        for client_id, due in list(self._timers.items()):
            if due <= now:
                del self._timers[client_id]
                for conn in self._clients:
                    if conn.client_id == client_id:
                        self._set_bus_off(conn, False)

    # -- control requests -------------------------------------------------

    def _control(self, conn: _Conn, req: dict[str, Any]) -> tuple[dict[str, Any], bytes]:
        """Answer one control request.

        Raises
        ------
        _BadRequest, ConfigError
            For a malformed request.
        KeyError
            For a client that is not connected.
        """
        op = req.get("op")
        allowed = _OP_KEYS.get(op) if isinstance(op, str) else None
        if allowed is None:
            raise _BadRequest(f"unknown op {str(op)[:40]!r}")
        _check_keys(req, allowed | {"op"}, f"{op!r}")
        if op == "ping":
            return {"ok": True, "pid": os.getpid()}, b""
        if op == "stats":
            since = _int_field(req, "since_cycle", 0, 1 << 62, default=0)
            self._ring_pump(1 << 62)
            self._account()
            reply, payload = self._stats_reply(since)
            # One reply may exceed the bound (max_cycles bounds it), several not.
            waiting = sum(c.out_bytes for c in self._deadlines)
            if waiting and waiting + len(payload) > self.config.max_queue_bytes:
                return {
                    "ok": False,
                    "error": f"{waiting} bytes of replies wait for their readers: try again",
                }, b""
            return reply, payload
        if op == "reset_stats":
            self._ring_pump(1 << 62)
            self._account()
            self._reset_stats()
            return {"ok": True}, b""
        if op == "faults":
            faults = FaultConfig.from_dict(req.get("faults"))
            if len(faults.rules) > _FAULT_RULES_MAX or len(faults.events) > _FAULT_RULES_MAX:
                raise _BadRequest(f"more than {_FAULT_RULES_MAX} fault rules or events")
            self._set_faults(faults)
            return {"ok": True}, b""
        if op == "get_faults":
            return {"ok": True, "faults": self._faults.to_dict()}, b""
        if op == "error_frame":
            limit = self.config.max_queue_bytes // fr.RECORD_SIZE
            count = _int_field(req, "count", 1, limit, default=1)
            behind = max((self._queued(c) for c in self._clients), default=0)
            room = (self.config.max_queue_bytes - behind) // fr.RECORD_SIZE
            if self._ring is not None:
                room = min(room, self._ring.room(self._ring.write_index)[0])
            if count > room:
                return {
                    "ok": False,
                    "error": f"{count} error frames do not fit into the queue of a receiver"
                    f" that is {behind} bytes behind (room for {max(room, 0)})",
                }, b""
            self._put_on_bus([self._error_record() for _ in range(count)])
            return {"ok": True}, b""
        if op in ("bus_off", "bus_on"):
            node = req.get("node")
            if type(node) not in (int, str):
                raise _BadRequest(f"'node' must be a client id, name or pid, got {node!r:.40}")
            duration = req.get("duration_s")
            if duration is not None:
                if type(duration) not in (int, float) or not (
                    0.0 <= duration <= _DURATION_MAX_S and math.isfinite(duration)
                ):
                    raise _BadRequest(
                        f"'duration_s' must be a number of seconds in 0..{_DURATION_MAX_S:g},"
                        f" got {duration!r:.40}"
                    )
                duration = float(duration)
            target = self._find_client(node)
            self._set_bus_off(target, op == "bus_off", duration)
            return {"ok": True, "client": target.client_id}, b""
        if op == "filters":
            target = self._find_client(_int_field(req, "client", 1, 0xFFFF))
            target.filters = parse_filters(req.get("filters"))
            return {"ok": True}, b""
        assert op == "shutdown"
        self.request_stop()
        return {"ok": True}, b""

    # -- the ring -----------------------------------------------------------

    def _queued(self, conn: _Conn) -> int:
        """Bytes waiting for ``conn``: its socket queue, or its lag in the ring."""
        if conn.ring_slot >= 0 and self._ring is not None:
            return (self._ring.write_index - self._ring.read_index(conn.ring_slot)) * fr.RECORD_SIZE
        return conn.out_bytes

    def _ring_timeout(self, timeout: float) -> float:
        """The poll timeout with the ring: its own pace, or at once if work waits."""
        assert self._ring is not None
        if self._ring_pending:
            tick = 0.001
        elif self._ring.write_index != self._ring_r and not self._paused:
            tick = 0.0
        elif self._ring_eager:
            return timeout
        else:
            tick = _RING_TICK_S
        return tick if timeout < 0 else min(timeout, tick)

    def _ring_eagerness(self) -> None:
        """Slot 0 is woken at every publish only while socket clients need forwarding."""
        if self._ring is None:
            return
        eager = any(c.ring_slot < 0 for c in self._clients)
        if eager != self._ring_eager:
            self._ring_eager = eager
            self._ring.lock()
            try:
                self._ring.set_slot_flags(0, 0 if eager else rg.SLOT_LAZY)
            finally:
                self._ring.unlock()

    def _ring_sync_flags(self) -> None:
        """Send through the broker while faults need every frame here."""
        assert self._ring is not None
        want = 0 if self._simple else rg.RING_VIA_BROKER
        if self._ring.flags != want:
            self._ring.lock()
            try:
                self._ring.set_flags(want)
            finally:
                self._ring.unlock()

    def _ring_put(self, data: bytes | bytearray) -> None:
        """Publish records in the ring, or hold them (in order) until it has room."""
        size = fr.RECORD_SIZE
        step = 1024 * size
        for off in range(0, len(data), step):
            chunk = bytes(data[off : off + step])
            if self._ring_pending or not self._ring_try(chunk):
                if not self._ring_pending:
                    LOG.info("ring full: holding the socket clients' frames")
                    for c in self._clients:
                        self._set_reading(c, False)
                self._ring_pending.append(chunk)

    def _ring_try(self, chunk: bytes) -> bool:
        ring = self._ring
        assert ring is not None and self._waker is not None
        ring.lock()
        try:
            wake = ring.publish(chunk, 0)
            fits = wake is not None
            if wake is None:
                wake = [c for c in ring.room(ring.write_index)[1] if c != fr.SOURCE_BROKER]
        finally:
            ring.unlock()
        for client in wake:
            with contextlib.suppress(OSError):
                self._waker.sendto(b"\0", os.fspath(
                    rg.wake_path(self._dir, self.config.channel, client)))
        if not fits:
            # It may be ourselves who lag: read behind the others.
            self._ring_pump(1 << 62)
        return fits

    def _ring_credits(self, batches: list[tuple[_Conn, bytes]]) -> None:
        """Ring clients that sent through the socket: count what the bus has taken."""
        for conn, data in batches:
            if conn.ring_slot >= 0:
                self._ring_credit[conn.ring_slot] = (
                    self._ring_credit.get(conn.ring_slot, 0) + len(data) // fr.RECORD_SIZE)

    def _ring_service(self) -> None:
        """Flush held frames, credit senders, read the ring behind the readers."""
        ring = self._ring
        assert ring is not None
        while self._ring_pending and self._ring_try(self._ring_pending[0]):
            self._ring_pending.popleft()
            if not self._ring_pending:
                LOG.info("ring has room again")
                for c in self._clients:
                    self._set_reading(c, not self._paused)
        if self._ring_credit and not self._ring_pending:
            ring.lock()
            try:
                for slot, n in self._ring_credit.items():
                    ring.add_done(slot, n)
            finally:
                ring.unlock()
            self._ring_credit.clear()
        if not self._paused:
            self._ring_pump(_PUMP_MAX)
            if not self._ring_eager:
                ring.set_sleeping(0, True)  # woken only when far behind
            elif ring.write_index == self._ring_r:
                ring.lock()
                try:
                    if ring.write_index == self._ring_r:
                        ring.set_sleeping(0, True)
                finally:
                    ring.unlock()

    def _ring_pump(self, limit: int) -> None:
        """Read up to ``limit`` records behind the readers: forward, then account."""
        ring = self._ring
        if ring is None:
            return
        size = fr.RECORD_SIZE
        while True:
            r = self._ring_r
            w = min(ring.write_index, r + min(limit, 4096))
            if w <= r:
                return
            buf = bytearray((w - r) * size)
            ring.copy_out(r, w, buf, 0)
            self._ring_r = w
            ring.set_read_index(0, w)
            limit -= w - r
            data = self._ring_valid(buf)
            if data:
                self._ring_forward(data)
                self._acct.append(data)
            if limit <= 0:
                return

    def _ring_valid(self, buf: bytearray) -> bytes:
        """The records of ``buf`` that can be frames; the others counted and left out."""
        good = self._ring_good
        size = fr.RECORD_SIZE
        if all(head in good for _, head in _SCAN(buf)):
            return bytes(buf)
        keep = []
        before = self._ring_bad
        for off in range(0, len(buf), size):
            if rg.bad_record(buf, off):
                self._ring_bad += 1
                continue
            if len(good) >= _GOOD_HEADERS_MAX:
                good.clear()
            good.add(bytes(buf[off + 8 : off + 16]))
            keep.append(bytes(buf[off : off + size]))
        if self._ring_bad != before:
            LOG.warning("ring: %d malformed records skipped", self._ring_bad - before)
        return b"".join(keep)

    def _ring_forward(self, data: bytes) -> None:
        """Frames of the ring to the clients of the socket protocol."""
        senders: set[int] | None = None
        for conn in self._clients:
            if conn.ring_slot >= 0 or conn.bus_off:
                continue
            out = data
            if not conn.receive_own:
                if senders is None:
                    senders = {_SRC.unpack_from(data, off + 14)[0]
                               for off in range(0, len(data), fr.RECORD_SIZE)}
                if conn.client_id in senders:
                    mine = conn.client_id
                    out = b"".join(data[off : off + fr.RECORD_SIZE]
                                   for off in range(0, len(data), fr.RECORD_SIZE)
                                   if _SRC.unpack_from(data, off + 14)[0] != mine)
            if out and conn.filters is not None:
                out = self._filtered(out, conn.filters)
            if out:
                self._send(conn, out)

    # -- statistics -------------------------------------------------------

    def _reset_stats(self) -> None:
        self._per_id: dict[int, list[int]] = {}
        self._cycles = array("Q")
        self._first_cycle = 0
        self._cycle = [0, 0, 0]
        self._seen_sync = False
        self._pre_sync = [0, 0, 0]
        self._error_frames = 0
        self._error_bits = 0
        self._ring_bad = getattr(self, "_ring_bad", 0)
        self._ring_good: set[bytes] = getattr(self, "_ring_good", set())
        self._reads = 0
        self._faults_hit = {"drop": 0, "delay": 0, "corrupt": 0, "error": 0, "bus_off": 0}

    def _account(self) -> None:
        """Count wire bits of what was transmitted since the last call."""
        size = fr.RECORD_SIZE
        unpack = _ACCT.unpack_from
        cache = self._bits_cache
        per_id = self._per_id
        sync = self.config.sync_id
        exact = self._exact
        cyc = self._cycle
        frames, nominal, data_phase = cyc
        for chunk in self._acct:
            for off in range(0, len(chunk), size):
                cid, flags, length = unpack(chunk, off + 8)
                if cid & _ID_ERROR:
                    self._error_frames += 1
                    self._error_bits += _ERROR_BITS
                    frames += 1
                    nominal += _ERROR_BITS
                    continue
                # Exact stuffing depends on the payload, the worst case not.
                key = chunk[off + 8 : off + 16 + length] if exact else chunk[off + 8 : off + 14]
                bits = cache.get(key)
                if bits is None:
                    fd = flags & _FLAG_FD
                    nb, db, _ = wire_bits(
                        cid & _ID_MASK,
                        cid & _ID_EXTENDED,
                        cid & _ID_REMOTE,
                        fd,
                        flags & _FLAG_BRS,
                        flags & _FLAG_ESI,
                        fd_dlc(length) if fd else length,
                        chunk[off + 16 : off + 16 + length],
                        exact,
                    )
                    bits = nb, db
                    if len(cache) >= _CACHE_MAX:
                        cache.clear()
                    cache[key] = bits
                if cid == sync:
                    self._close_cycle(frames, nominal, data_phase)
                    frames = nominal = data_phase = 0
                entry = per_id.get(cid)
                if entry is None:
                    per_id[cid] = [1, bits[0], bits[1]]
                else:
                    entry[0] += 1
                    entry[1] += bits[0]
                    entry[2] += bits[1]
                frames += 1
                nominal += bits[0]
                data_phase += bits[1]
        self._acct.clear()
        cyc[0], cyc[1], cyc[2] = frames, nominal, data_phase

    def _close_cycle(self, frames: int, nominal: int, data_phase: int) -> None:
        """A SYNC: the open cycle (or the frames before the first SYNC) ends."""
        if not self._seen_sync:
            self._pre_sync = [frames, nominal, data_phase]
            self._seen_sync = True
            return
        cycles = self._cycles
        cycles.extend((frames, nominal, data_phase))
        keep = 3 * self.config.max_cycles
        if len(cycles) >= 2 * keep:
            drop = len(cycles) - keep
            del cycles[:drop]
            self._first_cycle += drop // 3

    def _stats_reply(self, since_cycle: int) -> tuple[dict[str, Any], bytes]:
        cfg = self.config
        start = max(since_cycle - self._first_cycle, 0)
        payload = self._cycles[3 * start :].tobytes()
        per_id = [
            [cid & fr.ID_MASK, bool(cid & fr.ID_EXTENDED), e[0], e[1], e[2]]
            for cid, e in sorted(self._per_id.items())
        ]
        reply = {
            "ok": True,
            "channel": cfg.channel,
            "bitrate": cfg.bitrate,
            "data_bitrate": cfg.effective_data_bitrate,
            "stuffing": cfg.stuffing,
            "per_id": per_id,
            "error_frames": self._error_frames,
            "error_bits": self._error_bits,
            "reads": self._reads,
            "data_path": cfg.data_path,
            "ring_bad_records": self._ring_bad,
            "faults": self._faults_hit,
            "pre_sync": self._pre_sync if self._seen_sync else self._cycle,
            "first_cycle": self._first_cycle + start,
            "current": list(self._cycle) if self._seen_sync else None,
            "clients": [
                {
                    "client_id": c.client_id,
                    "name": c.name,
                    "pid": c.pid,
                    "fd": c.is_fd,
                    "bus_off": c.bus_off,
                    "queued_bytes": self._queued(c),
                    "data_path": "ring" if c.ring_slot >= 0 else "socket",
                }
                for c in self._clients
            ],
        }
        return reply, payload


def _bind_wake(path: Any) -> socket.socket:
    """A datagram socket at ``path`` (mode 0600) that senders write to wake its owner."""
    with contextlib.suppress(FileNotFoundError):
        os.unlink(path)
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
    old = os.umask(0o177)
    try:
        sock.bind(os.fspath(path))
        os.chmod(path, 0o600)
    except OSError as err:
        sock.close()
        raise BusError(f"cannot bind the wake socket {path}: {err.strerror}") from err
    finally:
        os.umask(old)
    sock.setblocking(False)
    return sock


bind_wake = _bind_wake


def install_signal_handlers(broker: Broker) -> None:
    """Stop ``broker`` cleanly on SIGTERM, SIGINT and SIGHUP."""

    def handler(signum: int, frame: object) -> None:
        broker.request_stop()

    for sig in (signal.SIGTERM, signal.SIGINT, signal.SIGHUP):
        signal.signal(sig, handler)
