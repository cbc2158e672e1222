"""The ring: a channel's frames in shared memory, without the broker hop.

With ``data_path="ring"`` (:class:`~bench.embedded_bus.broker.BrokerConfig`,
``$HILBENCH_BUS_PATH=ring``) the broker creates ``<channel>.ring`` in the bus
directory (mode 0600, owner only, checked like the socket) and every bus
client maps it. Senders write their records straight into it; readers read
them from it; the broker reads behind them for the bus model, the tap and the
socket clients. Per lockstep cycle that is one wake-up per process (the
receiver's), where the broker hop took two more.

Layout (little endian)::

    0     8  magic b"HBRING01"
    8     4  version
    12    4  capacity (records, a power of two)
    16    8  write index: records ever published
    24    4  flags: RING_VIA_BROKER (faults are set: send through the broker)
    28    4  slots in use: highest used slot + 1
    64 + 64 * k   slot k (k < MAX_SLOTS): one reader
    4096 + 80 * (i % capacity)   record i (:mod:`.framing`)

Slot::

    0   4  state (0 free, 1 live)
    4   2  client id (0 = the broker)
    6   2  slot flags: SLOT_BUS_OFF, SLOT_LAZY (wake only when far behind)
    8   4  sleeping: set by the reader under the lock before it blocks
    12  4  pid
    16  8  read index: records this reader has taken
    24  8  records this client sent through the broker socket
    32  8  of those, records the broker has put on the bus (or dropped)
    40  8  bus-off from this write index ...
    48  8  ... to this one (2**64 - 1 while it lasts): records the node does not hear

Publishing: under an exclusive ``flock`` on the ring file (a system call, no
wake-up; the order in which senders take it is the bus order) a sender checks
that its records fit behind the slowest live reader (else it waits: the
back-pressure bound is the ring's capacity), copies them in, advances the
write index, collects the readers that sleep and clears their flag; after the
unlock it writes one datagram to each one's wake socket
(``<channel>.w<client id>``, mode 0600 in the same directory). A reader that
finds nothing sets its flag under the lock after a last look, so no wake-up is
lost, and blocks on its wake socket with a bounded timeout. The broker's slot
is lazy unless it serves socket clients: senders wake it only when it lags by a
quarter of the ring; otherwise it reads every few milliseconds.

Readers trust nothing in the ring: every record's flags and length are checked
and a bad one is counted and skipped (see :func:`bad_record`).

Stores to the map are ordered on x86-64 (records before the write index); the
lock and the wake-up system calls order them elsewhere.

The hot operations -- publish a batch under the lock and wake the sleepers,
take the new records, check them, filter them and build their messages, the
last look before sleeping -- also exist in C (``_ringcore.c``, built by the
install), on the same layout, so a pure-Python process and one with the C
core share a ring. :func:`load_core` picks the core: the C one when it can be
imported (else Python, with one log line), or as ``$HILBENCH_RING_CORE``
(``c`` or ``python``) says.
"""

from __future__ import annotations

import contextlib
import fcntl
import importlib
import logging
import mmap
import os
import stat
import struct
import threading
from pathlib import Path
from types import ModuleType
from typing import Any

from protocols.errors import BusError, ConfigError

from . import framing as fr

MAGIC = b"HBRING01"
VERSION = 1
HEADER_BYTES = 4096
SLOT_OFFSET = 64
SLOT_BYTES = 64
MAX_SLOTS = 60
RING_VIA_BROKER = 0x1
SLOT_BUS_OFF = 0x1
SLOT_LAZY = 0x2
#: Default capacity: 2**18 records = 20 MiB, about 65,000 lockstep cycles
#: behind; a file page touched is part of every mapping process's RSS.
DEFAULT_RECORDS = 1 << 18

_U64 = struct.Struct("<Q")
_U32 = struct.Struct("<I")
_U16 = struct.Struct("<H")
_HEAD = struct.Struct("<8sIIQII")
_SLOT = struct.Struct("<IHHIIQQQ")
_OFF = struct.Struct("<QQ")
OFF_OPEN = (1 << 64) - 1
W_OFF = 16
FLAGS_OFF = 24
USED_OFF = 28
S_STATE, S_CLIENT, S_FLAGS, S_SLEEP, S_PID, S_READ, S_SENT, S_DONE = 0, 4, 6, 8, 12, 16, 24, 32
S_OFF = 40
_SIZE = fr.RECORD_SIZE
_KNOWN = fr.FLAG_FD | fr.FLAG_BRS | fr.FLAG_ESI


#: Environment variable choosing the ring's core: ``c`` or ``python``.
ENV_CORE = "HILBENCH_RING_CORE"
CORES = ("c", "python")
_log = logging.getLogger("bench.embedded_bus")
_core_missing_told = False


def load_core() -> ModuleType | None:
    """The compiled core (module ``_ringcore``), or None for the pure-Python one.

    ``$HILBENCH_RING_CORE`` = ``c`` insists on the compiled core, ``python``
    refuses it; unset, the compiled core is taken when it can be imported, and
    a process without it says so once in its log.

    Raises
    ------
    ConfigError
        For another value of the variable.
    BusError
        If the compiled core is asked for and cannot be imported.
    """
    global _core_missing_told
    want = os.environ.get(ENV_CORE) or None
    if want not in (None, *CORES):
        raise ConfigError(f"${ENV_CORE}={want!r}: use 'c' or 'python'")
    if want == "python":
        return None
    try:
        return importlib.import_module("._ringcore", __package__)
    except ImportError as err:
        if want == "c":
            raise BusError(
                f"${ENV_CORE}=c, but the ring's compiled core cannot be imported ({err}):"
                " reinstall with tools/bootstrap (it needs a C compiler)") from err
        if not _core_missing_told:
            _core_missing_told = True
            _log.warning("embedded bus: the ring's compiled core is not built (%s);"
                         " using the pure-Python core", err)
        return None


def ring_path(directory: Path, channel: str) -> Path:
    """Path of the ring file of ``channel``."""
    return directory / f"{fr.check_channel(channel)}.ring"


def wake_path(directory: Path, channel: str, client_id: int) -> Path:
    """Path of the wake socket of client ``client_id`` (0: the broker).

    Raises
    ------
    ConfigError
        If the path is too long for an AF_UNIX address.
    """
    path = directory / f"{fr.check_channel(channel)}.w{client_id}"
    fr.socket_path(directory, f"{channel}.w{client_id}")  # length check only
    return path


def slot_offset(slot: int) -> int:
    """Byte offset of slot ``slot`` in the header."""
    return SLOT_OFFSET + SLOT_BYTES * slot


def bad_record(buf: bytes | bytearray | memoryview, off: int) -> bool:
    """True if the record at ``off`` cannot be a frame of the bus.

    Checked: only known flags (no notice), BRS / ESI only with FD, a length
    within the classic (0-8) or FD (0-64, FD lengths) limits, no remote FD
    frame, a standard identifier within 11 bits.
    """
    cid, flags, length = struct.unpack_from("<IBB", buf, off + 8)
    if flags & ~_KNOWN:
        return True
    if flags & fr.FLAG_FD:
        return length not in fr.FD_LENGTHS or bool(cid & fr.ID_REMOTE)
    if flags or length > 8:
        return True
    return not cid & fr.ID_EXTENDED and (cid & fr.ID_MASK) > 0x7FF


class Ring:
    """One mapping of a ring file.

    Parameters
    ----------
    fd : int
        Open descriptor of the ring file (this object owns it).
    """

    def __init__(self, fd: int) -> None:
        self.fd = fd
        # flock excludes open files, not threads sharing one: this does.
        self._threads = threading.Lock()
        try:
            size = os.fstat(fd).st_size
            if size < HEADER_BYTES:
                raise BusError("embedded bus ring file is too short")
            self.mm = mmap.mmap(fd, size)
        except OSError as err:
            os.close(fd)
            raise BusError(f"cannot map the embedded bus ring: {err.strerror}") from err
        magic, version, capacity, _, _, _ = _HEAD.unpack_from(self.mm, 0)
        if (magic != MAGIC or version != VERSION or capacity <= 0 or capacity & (capacity - 1)
                or size != HEADER_BYTES + capacity * _SIZE):
            self.close()
            raise BusError("embedded bus ring file has a wrong header")
        self.capacity = capacity
        self.mask = capacity - 1
        self._view: Any = None

    @classmethod
    def create(cls, path: Path, records: int) -> Ring:
        """Create (replacing a dead broker's) the ring file, mode 0600.

        The caller holds the channel's lock, so a file at ``path`` is stale.

        Raises
        ------
        BusError
            If the file cannot be made private or mapped.
        """
        if records < 1024 or records & (records - 1):
            raise BusError(f"ring capacity {records}: use a power of two >= 1024")
        with contextlib.suppress(FileNotFoundError):
            st = os.lstat(path)
            if not stat.S_ISREG(st.st_mode):
                raise BusError(f"{path} exists and is not a regular file: remove it")
            os.unlink(path)
        old = os.umask(0o177)
        try:
            fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_EXCL | os.O_CLOEXEC | os.O_NOFOLLOW,
                         0o600)
        except OSError as err:
            raise BusError(f"cannot create the ring {path}: {err.strerror}") from err
        finally:
            os.umask(old)
        try:
            os.fchmod(fd, 0o600)
            os.ftruncate(fd, HEADER_BYTES + records * _SIZE)
            os.pwrite(fd, _HEAD.pack(MAGIC, VERSION, records, 0, 0, 0), 0)
        except OSError as err:
            os.close(fd)
            raise BusError(f"cannot create the ring {path}: {err.strerror}") from err
        return cls(fd)

    @classmethod
    def open(cls, path: Path) -> Ring:
        """Map an existing ring file after checking it is the user's and private.

        Raises
        ------
        BusError
            If it is missing, not a regular file, another user's or
            readable / writable by group or others.
        """
        try:
            fd = os.open(path, os.O_RDWR | os.O_CLOEXEC | os.O_NOFOLLOW)
        except OSError as err:
            raise BusError(f"cannot open the ring {path}: {err.strerror}") from err
        st = os.fstat(fd)
        if (not stat.S_ISREG(st.st_mode) or st.st_uid != os.getuid()
                or stat.S_IMODE(st.st_mode) & 0o077):
            os.close(fd)
            raise BusError(
                f"ring {path} has mode {stat.S_IMODE(st.st_mode):04o}, owner uid {st.st_uid}:"
                f" expected a regular file of mode 0600 of uid {os.getuid()}")
        return cls(fd)

    def view(self, core: ModuleType) -> Any:
        """The compiled core's view of this mapping (``core.RingView``), made once."""
        if self._view is None:
            self._view = core.RingView(self.mm, self.fd)
        return self._view

    @property
    def thread_lock(self) -> threading.Lock:
        """The lock between this process's threads that :meth:`lock` takes first."""
        return self._threads

    def close(self) -> None:
        """Unmap and close (idempotent)."""
        view, self._view = self._view, None
        if view is not None:
            view.release()
        with contextlib.suppress(BufferError, ValueError):
            self.mm.close()
        if self.fd >= 0:
            os.close(self.fd)
            self.fd = -1

    # -- lock, header, slots ---------------------------------------------

    def lock(self) -> None:
        """Take the ring's lock (blocking)."""
        self._threads.acquire()
        try:
            fcntl.flock(self.fd, fcntl.LOCK_EX)
        except BaseException:
            self._threads.release()
            raise

    def unlock(self) -> None:
        """Release the ring's lock."""
        try:
            fcntl.flock(self.fd, fcntl.LOCK_UN)
        finally:
            self._threads.release()

    @property
    def write_index(self) -> int:
        """Records ever published."""
        return int(_U64.unpack_from(self.mm, W_OFF)[0])

    @property
    def flags(self) -> int:
        """Header flags (RING_VIA_BROKER)."""
        return int(_U32.unpack_from(self.mm, FLAGS_OFF)[0])

    def set_flags(self, flags: int) -> None:
        """Set the header flags (hold the lock)."""
        _U32.pack_into(self.mm, FLAGS_OFF, flags)

    def slot(self, k: int) -> tuple[int, int, int, int, int, int, int, int]:
        """(state, client, flags, sleeping, pid, read, sent, done) of slot ``k``."""
        return _SLOT.unpack_from(self.mm, slot_offset(k))

    def claim(self, client_id: int, pid: int, flags: int) -> int:
        """Take a free slot for a new reader starting at the write index (hold the lock).

        Raises
        ------
        BusError
            If all slots are in use.
        """
        for k in range(MAX_SLOTS):
            if _U32.unpack_from(self.mm, slot_offset(k))[0] == 0:
                _SLOT.pack_into(self.mm, slot_offset(k), 1, client_id, flags, 0, pid,
                                self.write_index, 0, 0)
                _OFF.pack_into(self.mm, slot_offset(k) + S_OFF, 0, 0)
                used = _U32.unpack_from(self.mm, USED_OFF)[0]
                _U32.pack_into(self.mm, USED_OFF, max(used, k + 1))
                return k
        raise BusError(f"all {MAX_SLOTS} ring readers are in use")

    def release(self, k: int) -> None:
        """Free slot ``k`` (hold the lock)."""
        _SLOT.pack_into(self.mm, slot_offset(k), 0, 0, 0, 0, 0, 0, 0, 0)
        _OFF.pack_into(self.mm, slot_offset(k) + S_OFF, 0, 0)
        used = _U32.unpack_from(self.mm, USED_OFF)[0]
        while used and _U32.unpack_from(self.mm, slot_offset(used - 1))[0] == 0:
            used -= 1
        _U32.pack_into(self.mm, USED_OFF, used)

    def set_slot_flags(self, k: int, flags: int) -> None:
        """Set slot ``k``'s flags (hold the lock)."""
        _U16.pack_into(self.mm, slot_offset(k) + S_FLAGS, flags)

    def slot_flags(self, k: int) -> int:
        """Slot ``k``'s flags."""
        return int(_U16.unpack_from(self.mm, slot_offset(k) + S_FLAGS)[0])

    def read_index(self, k: int) -> int:
        """Slot ``k``'s read index."""
        return int(_U64.unpack_from(self.mm, slot_offset(k) + S_READ)[0])

    def off_window(self, k: int) -> tuple[int, int]:
        """Write indices (from, until) of slot ``k``'s last bus-off (0, 0: none)."""
        return _OFF.unpack_from(self.mm, slot_offset(k) + S_OFF)

    def set_bus_off(self, k: int, off: bool) -> None:
        """Put slot ``k`` bus-off from the write index on, or end it there (hold the lock)."""
        off_at = slot_offset(k) + S_OFF
        w = self.write_index
        if off:
            _OFF.pack_into(self.mm, off_at, w, OFF_OPEN)
        elif _OFF.unpack_from(self.mm, off_at)[1] == OFF_OPEN:
            _U64.pack_into(self.mm, off_at + 8, w)
        flags = self.slot_flags(k) & ~SLOT_BUS_OFF
        self.set_slot_flags(k, flags | (SLOT_BUS_OFF if off else 0))

    def set_read_index(self, k: int, index: int) -> None:
        """Store slot ``k``'s read index (its reader only)."""
        _U64.pack_into(self.mm, slot_offset(k) + S_READ, index)

    def set_sleeping(self, k: int, on: bool) -> None:
        """Set or clear slot ``k``'s sleeping flag."""
        _U32.pack_into(self.mm, slot_offset(k) + S_SLEEP, 1 if on else 0)

    def add_sent(self, k: int, n: int) -> None:
        """Count ``n`` records slot ``k``'s client sent through the broker (hold the lock)."""
        off = slot_offset(k) + S_SENT
        _U64.pack_into(self.mm, off, _U64.unpack_from(self.mm, off)[0] + n)

    def add_done(self, k: int, n: int) -> None:
        """Count ``n`` of those records as handled by the broker (hold the lock)."""
        off = slot_offset(k) + S_DONE
        _U64.pack_into(self.mm, off, _U64.unpack_from(self.mm, off)[0] + n)

    def pending_via_broker(self, k: int) -> bool:
        """True while records slot ``k`` sent through the broker are not on the bus yet."""
        off = slot_offset(k) + S_SENT
        sent, done = struct.unpack_from("<QQ", self.mm, off)
        return bool(sent != done)

    # -- data ---------------------------------------------------------------

    def room(self, w: int) -> tuple[int, list[int]]:
        """Free records at write index ``w``, and the laggards' client ids (hold the lock).

        The laggards are the live readers that limit the room (the broker's
        slot among them if it is far behind).
        """
        mm = self.mm
        used = _U32.unpack_from(mm, USED_OFF)[0]
        oldest = w
        for k in range(used):
            state, client, _, _, _, read, _, _ = _SLOT.unpack_from(mm, slot_offset(k))
            if state and read < oldest:
                oldest = read
        free = self.capacity - (w - oldest)
        laggards = []
        if free < self.capacity // 2:
            for k in range(used):
                state, client, _, _, _, read, _, _ = _SLOT.unpack_from(mm, slot_offset(k))
                if state and w - read > self.capacity // 4:
                    laggards.append(client)
        return free, laggards

    def publish(self, records: bytes | bytearray | memoryview, me: int) -> list[int] | None:
        """Append whole records if they fit behind the slowest reader (hold the lock).

        Returns the client ids of the readers to wake (their sleeping flag
        cleared; ``me``'s slot excluded), or None if the records do not fit
        (then :meth:`room` names the laggards).
        """
        mm = self.mm
        n = len(records) // _SIZE
        w = _U64.unpack_from(mm, W_OFF)[0]
        used = _U32.unpack_from(mm, USED_OFF)[0]
        oldest = w
        sleepers = []
        unpack = _SLOT.unpack_from
        for k in range(used):
            state, client, flags, sleeping, _, read, _, _ = unpack(mm, SLOT_OFFSET + SLOT_BYTES * k)
            if state:
                if read < oldest:
                    oldest = read
                if sleeping and k != me:
                    sleepers.append((k, client, flags, read))
        if w + n - oldest > self.capacity:
            return None
        start = w & self.mask
        first = min(n, self.capacity - start)
        base = HEADER_BYTES + start * _SIZE
        mm[base : base + first * _SIZE] = records[: first * _SIZE]
        if first < n:
            mm[HEADER_BYTES : HEADER_BYTES + (n - first) * _SIZE] = records[first * _SIZE :]
        _U64.pack_into(mm, W_OFF, w + n)
        wake = []
        quarter = self.capacity >> 2
        for k, client, flags, read in sleepers:
            if not flags & SLOT_LAZY or w + n - read > quarter:
                _U32.pack_into(mm, slot_offset(k) + S_SLEEP, 0)
                wake.append(client)
        return wake

    def copy_out(self, r: int, w: int, into: bytearray, at: int) -> int:
        """Copy records ``r`` to ``w`` into ``into[at:]``; return the bytes copied."""
        mm = self.mm
        start = r & self.mask
        n = w - r
        first = min(n, self.capacity - start)
        base = HEADER_BYTES + start * _SIZE
        into[at : at + first * _SIZE] = mm[base : base + first * _SIZE]
        if first < n:
            rest = (n - first) * _SIZE
            into[at + first * _SIZE : at + first * _SIZE + rest] = mm[
                HEADER_BYTES : HEADER_BYTES + rest]
        return n * _SIZE
