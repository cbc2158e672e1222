"""What travels on a broker socket, and where the sockets live.

A connection starts with one JSON line from the client and one JSON line of
reply. A *bus client* (``{"op": "hello", ...}``) then switches to a stream of
fixed-size binary records in both directions; a *control* connection
(any other ``op``) gets its reply and may send further requests.

Record (80 bytes, little endian)::

    offset  size  field
         0     8  timestamp    float64, time.time() of the sender at send() (s)
         8     4  can_id       bits 0-28 identifier, 31 extended, 30 remote, 29 error frame
        12     1  flags        FLAG_FD, FLAG_BRS, FLAG_ESI, FLAG_NOTICE
        13     1  length       data bytes (remote frame: the DLC)
        14     2  source       client id of the sender, 0 = the broker
        16    64  data         zero padded

Fixed-size records keep the per-frame work in Python to one ``unpack_from``
and let the broker forward a client's bytes without re-encoding them. A
record with ``FLAG_NOTICE`` is a broker notice to one client (``can_id`` holds
the notice code), never a frame; only the broker sends them. ``NOTICE_ERROR``
carries, as its data, why the broker is about to disconnect the client.

A client's input is checked before anything of it reaches the bus (see
:func:`check_record` and the broker's request parsing); a client that sends
something malformed is told why and disconnected, the others keep their
traffic.
"""

from __future__ import annotations

import json
import os
import re
import socket
import stat
import struct
import time
from pathlib import Path
from typing import Any

from protocols.errors import BusError, ConfigError

RECORD = struct.Struct("<dIBBH64s")
HEADER = struct.Struct("<dIBBH")
RECORD_SIZE = RECORD.size
HEADER_SIZE = HEADER.size
assert RECORD_SIZE == 80 and HEADER_SIZE == 16

ID_EXTENDED = 0x8000_0000
ID_REMOTE = 0x4000_0000
ID_ERROR = 0x2000_0000
ID_MASK = 0x1FFF_FFFF

FLAG_FD = 0x01
FLAG_BRS = 0x02
FLAG_ESI = 0x04
FLAG_NOTICE = 0x80

NOTICE_BUS_OFF = 1
NOTICE_BUS_ON = 2
NOTICE_ERROR = 3

CLASSIC_LENGTHS = frozenset(range(9))
FD_LENGTHS = frozenset((0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64))
_FLAGS_KNOWN = FLAG_FD | FLAG_BRS | FLAG_ESI

SOURCE_BROKER = 0

PROTOCOL_VERSION = 1

ENV_DIR = "HILBENCH_BUS_DIR"
#: Set to ``0`` in a child's environment: its buses never start a broker of
#: their own (the parent owns the broker; if that one is gone, the child fails
#: at once instead of running on a broker nobody watches).
ENV_AUTOSTART = "HILBENCH_BUS_AUTOSTART"
"""Environment variable naming the directory of the broker sockets."""

_CHANNEL_RE = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")
_SUN_PATH_MAX = 107


def check_channel(channel: object) -> str:
    """Validate a channel name, which becomes part of a file name.

    Raises
    ------
    ConfigError
        If ``channel`` is not a short name of letters, digits, ``_ . -``.
    """
    if not isinstance(channel, str) or not _CHANNEL_RE.fullmatch(channel):
        raise ConfigError(
            f"embedded bus channel {channel!r}: use 1-64 letters, digits, '_', '.', '-'"
        )
    return channel


def runtime_dir(override: str | os.PathLike[str] | None = None, create: bool = True) -> Path:
    """Directory holding the broker sockets and lock files.

    Precedence: ``override`` > ``$HILBENCH_BUS_DIR`` > ``$XDG_RUNTIME_DIR/hilbench``
    > ``/tmp/hilbench-<uid>``. A directory this function creates is private
    (mode 0700, whatever the umask); an existing one must belong to the
    current user and not be writable by group or others, so that nobody else
    can plant or move a socket where our clients connect.

    Raises
    ------
    ConfigError
        If the directory cannot be created, belongs to someone else or is
        writable by others (see :func:`check_private_dir`); with ``create``
        False, only if it exists.
    """
    if override is not None:
        path = Path(override)
    elif os.environ.get(ENV_DIR):
        path = Path(os.environ[ENV_DIR])
    elif os.environ.get("XDG_RUNTIME_DIR"):
        path = Path(os.environ["XDG_RUNTIME_DIR"]) / "hilbench"
    else:
        path = Path(f"/tmp/hilbench-{os.getuid()}")
    if create:
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            try:
                path.mkdir(mode=0o700)
            except FileExistsError:
                pass
            else:
                # mkdir's mode passes through the umask; set it for sure.
                os.chmod(path, 0o700)
        except OSError as err:
            raise ConfigError(f"embedded bus directory {path}: {err.strerror}") from err
        check_private_dir(path)
    elif os.path.lexists(path):
        check_private_dir(path)
    return path


def check_private_dir(path: Path) -> None:
    """Refuse a socket directory that another user could write to.

    Whoever can write to the directory can replace or rename the broker's
    socket, so that clients connect to theirs. The directory (and, if
    ``path`` is a symbolic link, the link) must belong to the current user
    and must not be writable by group or others.

    Raises
    ------
    ConfigError
        Naming the directory and how to fix it.
    """
    uid = os.getuid()
    try:
        lst = path.lstat()
        st = path.stat()
    except OSError as err:
        raise ConfigError(f"embedded bus directory {path}: {err.strerror}") from err
    if stat.S_ISLNK(lst.st_mode) and lst.st_uid not in (uid, 0):
        raise ConfigError(
            f"embedded bus directory {path} is a symbolic link of uid {lst.st_uid}:"
            f" remove it, or set {ENV_DIR} to a directory of your own"
        )
    if not stat.S_ISDIR(st.st_mode):
        raise ConfigError(f"embedded bus directory {path} is not a directory")
    if st.st_uid != uid:
        raise ConfigError(
            f"embedded bus directory {path} belongs to uid {st.st_uid}, not to you"
            f" (uid {uid}): set {ENV_DIR} to a directory of your own"
        )
    mode = stat.S_IMODE(st.st_mode)
    if mode & 0o022:
        raise ConfigError(
            f"embedded bus directory {path} is writable by group or others"
            f" (mode {mode:04o}): run `chmod go-w {path}` or set {ENV_DIR}"
            " to a private directory"
        )


def check_record(rec: bytes | bytearray, off: int, fd: bool, source: int) -> str | None:
    """What is wrong with the client record at ``data[off:off + 80]``, or None.

    A record is accepted as a data or remote frame that the client's bus may
    send: no notice or error-frame bit, an identifier within its 11 or 29
    bits, a length within the classic (0-8) or CAN FD (0-8, 12, ..., 64)
    limits, CAN FD only on a bus opened with ``fd``, BRS / ESI only on CAN
    FD, a finite non-negative time stamp and the client's own id as
    ``source``. Bytes beyond ``length`` are not looked at: nobody reads them
    (receivers take ``length`` bytes, the wire model counts those).
    """
    ts, cid, flags, length, src = HEADER.unpack_from(rec, off)
    if flags & ~_FLAGS_KNOWN:
        if flags & FLAG_NOTICE:
            return "notices come only from the broker"
        return f"unknown flags 0x{flags:02X}"
    if src != source:
        return f"source {src} is not this client's id {source}"
    if cid & ID_ERROR:
        return "error frames are injected through the broker, not sent"
    ident = cid & ID_MASK
    if not cid & ID_EXTENDED and ident > 0x7FF:
        return f"standard identifier 0x{ident:X} exceeds 11 bits"
    if flags & FLAG_FD:
        if not fd:
            return "CAN FD frame from a bus opened without fd=True"
        if cid & ID_REMOTE:
            return "CAN FD has no remote frames"
        if length not in FD_LENGTHS:
            return f"CAN FD length {length} (use 0-8, 12, 16, 20, 24, 32, 48, 64)"
    else:
        if flags:
            return "BRS / ESI flags on a classical frame"
        if length > 8:
            return f"classical CAN length {length} (use 0-8)"
    if not 0.0 <= ts < 1e12:  # NaN fails too
        return f"time stamp {ts!r} is not a time"
    return None


def notice_error(reason: str) -> bytes:
    """The broker's last record to a client it disconnects: why (UTF-8, <= 64 bytes)."""
    text = reason.encode("utf-8", "replace")[:64]
    return RECORD.pack(time.time(), NOTICE_ERROR, FLAG_NOTICE, len(text), SOURCE_BROKER, text)


def socket_path(directory: Path, channel: str) -> Path:
    """Path of the broker's listening socket for ``channel``.

    Raises
    ------
    ConfigError
        If the path is too long for an AF_UNIX address (107 bytes).
    """
    path = directory / f"{check_channel(channel)}.sock"
    if len(os.fsencode(path)) > _SUN_PATH_MAX:
        raise ConfigError(f"socket path {path} is longer than {_SUN_PATH_MAX} bytes")
    return path


def lock_path(directory: Path, channel: str) -> Path:
    """Path of the lock file that elects the one broker of ``channel``."""
    return directory / f"{check_channel(channel)}.lock"


def encode_line(obj: dict[str, Any]) -> bytes:
    """One JSON object as one line."""
    return json.dumps(obj, separators=(",", ":")).encode() + b"\n"


def read_line(sock: socket.socket, deadline: float, limit: int = 1 << 26) -> tuple[bytes, bytes]:
    """Read one line from a blocking socket before ``deadline`` (time.monotonic).

    Returns
    -------
    tuple of bytes
        The line without its newline, and whatever followed it.

    Raises
    ------
    BusError
        On end of stream, a socket error or timeout.
    """
    chunks: list[bytes] = []
    size = 0
    while True:
        left = deadline - time.monotonic()
        if left <= 0:
            raise BusError("embedded bus broker did not answer in time")
        sock.settimeout(left)
        try:
            chunk = sock.recv(1 << 16)
        except OSError as err:
            raise BusError(f"embedded bus broker connection failed: {err}") from err
        if not chunk:
            raise BusError("embedded bus broker closed the connection")
        nl = chunk.find(b"\n")
        if nl >= 0:
            chunks.append(chunk[:nl])
            return b"".join(chunks), chunk[nl + 1 :]
        chunks.append(chunk)
        size += len(chunk)
        if size > limit:
            raise BusError("embedded bus broker sent an overlong line")


def request(path: Path, obj: dict[str, Any], timeout: float = 5.0) -> tuple[dict[str, Any], bytes]:
    """One control request: connect, send ``obj``, return the JSON reply.

    Returns
    -------
    tuple
        The decoded reply and any binary payload announced by its
        ``"payload"`` field (bytes).

    Raises
    ------
    BusError
        If no broker listens at ``path``, it fails or answers ``ok: false``.
    """
    deadline = time.monotonic() + timeout
    sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
    try:
        sock.settimeout(timeout)
        try:
            sock.connect(os.fspath(path))
            sock.sendall(encode_line(obj))
        except OSError as err:
            raise BusError(f"no embedded bus broker at {path}: {err.strerror or err}") from err
        line, rest = read_line(sock, deadline)
        reply = json.loads(line)
        need = int(reply.get("payload", 0))
        chunks = [rest]
        have = len(rest)
        while have < need:
            sock.settimeout(max(deadline - time.monotonic(), 0.001))
            try:
                chunk = sock.recv(min(need - have, 1 << 20))
            except OSError as err:
                raise BusError(f"embedded bus broker connection failed: {err}") from err
            if not chunk:
                raise BusError("embedded bus broker closed the connection")
            chunks.append(chunk)
            have += len(chunk)
    finally:
        sock.close()
    if not reply.get("ok"):
        raise BusError(f"embedded bus broker refused {obj.get('op')!r}: {reply.get('error')}")
    return reply, b"".join(chunks)[:need]
