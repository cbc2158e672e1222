"""``EmbeddedBus``: the python-can interface ``hilbench``.

Registered through the ``can.interface`` entry point, so after
``pip install -e .`` any local process can open::

    bus = can.Bus(interface="hilbench", channel="hb0", bitrate=1_000_000)

and sees every frame that the other buses of channel ``hb0`` send. The first
bus of a channel starts the channel's broker if none is running
(``autostart=True``); that broker exits by itself ``broker_idle_s`` after the
last bus closed. See :mod:`bench.embedded_bus` for the design.

Semantics: ``send()`` hands the frame to the broker at once (one system
call; :meth:`EmbeddedBus.send_batch` hands over several with one, and
:meth:`EmbeddedBus.send_frames` does so from ``(cob_id, data)`` pairs
without building messages). Received
messages carry the *sender's* ``time.time()`` at ``send()`` as timestamp --
the same for every receiver, like a bus-side time stamp, and kept when a
receiver reads late -- and ``channel`` = the channel name; ``is_rx`` is False
on this bus's own frames (``receive_own_messages=True``). One thread may
receive while others send. Bus-off (an injected fault) takes effect for the
node when it reads the broker's notice; until then the broker already
discards what the node sends. There is no ``fileno()``: one ``recv`` from the
broker may bring several frames, and those waiting in this process's buffer
would be invisible to ``select()``, so python-can's notifier uses its
thread instead.

Errors: everything raised here derives from
:class:`protocols.errors.BusError` *and* from the matching python-can
exception (:class:`can.CanOperationError`, :class:`can.CanInitializationError`,
:class:`can.CanTimeoutError`), so both project code and generic python-can
code (notifiers, canopen) can catch them.
"""

from __future__ import annotations

import contextlib
import json
import os
import select
import socket
import struct
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import can
from can.bus import BusState, CanProtocol
from can.typechecking import AutoDetectedConfig, CanFilters

from protocols.errors import BusError, BusTimeoutError, ConfigError

from . import framing as fr
from . import ring as rg
from .broker import DATA_PATHS, ENV_PATH, bind_wake
from .control import bus_stats, ensure_broker
from .stats import BusStats

__all__ = [
    "BusOffError",
    "EmbeddedBus",
    "EmbeddedBusError",
    "EmbeddedBusInitError",
    "EmbeddedBusTimeoutError",
]


class EmbeddedBusError(BusError, can.CanOperationError):
    """The embedded bus failed: broker gone, protocol violation."""


class EmbeddedBusInitError(BusError, can.CanInitializationError):
    """The embedded bus could not be opened."""


class EmbeddedBusTimeoutError(BusTimeoutError, can.CanTimeoutError):
    """A send did not complete in time (the bus is applying back-pressure)."""


class BusOffError(EmbeddedBusError):
    """This node is bus-off (an injected fault) and may not transmit."""


_HEADER = fr.HEADER
_RECORD = fr.RECORD
_SIZE = fr.RECORD_SIZE
_HSIZE = fr.HEADER_SIZE
_ID_MASK = fr.ID_MASK
_ID_EXTENDED = fr.ID_EXTENDED
_ID_REMOTE = fr.ID_REMOTE
_ID_ERROR = fr.ID_ERROR
_FLAG_FD = fr.FLAG_FD
_FLAG_BRS = fr.FLAG_BRS
_FLAG_ESI = fr.FLAG_ESI
_FLAG_NOTICE = fr.FLAG_NOTICE
_FD_LENGTHS = frozenset((0, 1, 2, 3, 4, 5, 6, 7, 8, 12, 16, 20, 24, 32, 48, 64))
_CLASSIC_LENGTHS = frozenset(range(9))
_SEND_FLAGS = socket.MSG_DONTWAIT | socket.MSG_NOSIGNAL
_DONTWAIT = socket.MSG_DONTWAIT
_RX_CHUNK = 1 << 17
#: From this receive timeout on (s), the kernel's is set a quarter shorter than
#: asked, so that slightly shorter timeouts after it keep it (see ``_fill``).
_RCVTIMEO_COARSE_S = 2e-3
_CAN_ERR_BUSOFF = 0x40
#: Flags that make a ring record worth a full check (anything but FD + BRS).
_FLAGS_ODD = ~(fr.FLAG_FD | fr.FLAG_BRS) & 0xFF
#: Identifier bits a standard frame cannot have.
_STD_HIGH = fr.ID_MASK & ~0x7FF
#: Longest wait on the wake socket before the broker's socket is looked at (s).
_RING_SAFETY_S = 0.1
#: Records the compiled core takes per look at the ring (as the buffer's chunk).
_TAKE_LIMIT = _RX_CHUNK // _SIZE
_NO_END = (1 << 64) - 1
#: What a publish did: done, the ring is full, this node is bus-off, through the broker.
_PUB_DONE, _PUB_FULL, _PUB_BUS_OFF, _PUB_VIA_BROKER = 0, 1, 2, 3
_Message = can.Message
_time = time.time


class EmbeddedBus(can.BusABC):
    """A bus on a channel of the embedded (broker-based) CAN simulation.

    Parameters
    ----------
    channel : str
        Channel name; buses with the same name (and runtime directory) share
        one bus.
    can_filters : list of dict, optional
        python-can filters; applied in the broker (so non-matching frames
        do not even wake this process) and again here.
    receive_own_messages : bool
        Also receive the frames this bus sends (``is_rx`` False on those).
    fd : bool
        Accept and receive CAN FD frames. A classical bus refuses to send
        them and, like SocketCAN, does not receive them.
    bitrate : int, optional
        Nominal bit rate (bit/s). If the broker runs at another rate the
        bus refuses to open; if omitted, the broker's rate is taken. A broker
        started by this bus uses it (default 1 Mbit/s).
    data_bitrate : int, optional
        CAN FD data-phase bit rate (bit/s), checked like ``bitrate``;
        default = nominal rate.
    runtime_dir : str or path, optional
        Directory of the broker sockets (default: ``$HILBENCH_BUS_DIR``,
        ``$XDG_RUNTIME_DIR/hilbench``, ``/tmp/hilbench-<uid>``).
    autostart : bool, optional
        Start a broker if none serves the channel (default: yes, unless
        ``$HILBENCH_BUS_AUTOSTART`` is ``0``).
    broker_idle_s : float
        Idle timeout of a broker this bus starts (s).
    node_name : str, optional
        Name shown in statistics and used to target faults (default
        ``<program>-<pid>``).
    receive_error_frames : bool
        Deliver error frames (injected faults) as messages with
        ``is_error_frame`` set; off by default, as on SocketCAN.
    connect_timeout_s : float
        How long to wait for a broker to accept the connection (s).
    data_path : {"ring", "socket"}, optional
        ``"ring"`` (default, or ``$HILBENCH_BUS_PATH``): send and receive
        through the channel's shared ring when its broker has one
        (:mod:`.ring`), else through the broker's socket; ``"socket"``:
        always through the socket. A broker this bus starts gets the same
        data path.
    **kwargs
        Other python-can configuration keys are accepted and ignored.

    Raises
    ------
    EmbeddedBusInitError
        If no broker can be reached or started, or the bit rates disagree.
    ConfigError
        For a bad channel name or runtime directory.
    """

    def __init__(
        self,
        channel: str = "hb0",
        can_filters: CanFilters | None = None,
        receive_own_messages: bool = False,
        fd: bool = False,
        bitrate: int | None = None,
        data_bitrate: int | None = None,
        runtime_dir: str | os.PathLike[str] | None = None,
        autostart: bool | None = None,
        broker_idle_s: float = 2.0,
        node_name: str | None = None,
        receive_error_frames: bool = False,
        connect_timeout_s: float = 10.0,
        data_path: str | None = None,
        **kwargs: Any,
    ) -> None:
        self._sock: socket.socket | None = None
        self._ring: rg.Ring | None = None
        self._wake: socket.socket | None = None
        channel = fr.check_channel(str(channel))
        self.channel = channel
        self._runtime_dir = fr.runtime_dir(runtime_dir)
        self._path = fr.socket_path(self._runtime_dir, channel)
        self._fd = bool(fd)
        self._can_protocol = CanProtocol.CAN_FD if fd else CanProtocol.CAN_20
        self._receive_error_frames = receive_error_frames
        self._bus_off = False
        self._broken: str | None = None
        self._tx_lock = threading.RLock()
        self._rx_lock = threading.Lock()
        self._rx = bytearray(_RX_CHUNK)
        self._rx_view = memoryview(self._rx)
        self._rx_pos = 0
        self._rx_end = 0
        self._rcvtimeo: float | None = None
        if autostart is None:
            autostart = os.environ.get(fr.ENV_AUTOSTART, "1") != "0"
        if data_path is None:
            data_path = os.environ.get(ENV_PATH) or None
        if data_path not in (None, *DATA_PATHS):
            raise ConfigError(f"embedded bus data_path {data_path!r}: use 'ring' or 'socket'")
        hello = {
            "op": "hello",
            "version": fr.PROTOCOL_VERSION,
            "name": node_name or _default_name(),
            "pid": os.getpid(),
            "fd": self._fd,
            "receive_own": bool(receive_own_messages),
            "bitrate": None if bitrate is None else int(bitrate),
            "data_bitrate": None if data_bitrate is None else int(data_bitrate),
            "filters": _filters_json(can_filters),
            "data_path": data_path or "ring",
        }
        welcome = self._connect(
            hello,
            autostart=autostart,
            spawn=dict(
                channel=channel,
                runtime_dir=os.fspath(self._runtime_dir),
                bitrate=int(bitrate or 1_000_000),
                data_bitrate=None if data_bitrate is None else int(data_bitrate),
                idle_exit_s=float(broker_idle_s),
                data_path=data_path,
            ),
            timeout_s=connect_timeout_s,
        )
        self.client_id: int = int(welcome["client"])
        self.broker_pid: int = int(welcome["broker_pid"])
        self.bitrate: int = int(welcome["bitrate"])
        self.data_bitrate: int = int(welcome["data_bitrate"])
        self.channel_info = (
            f"hilbench embedded bus {channel!r} at {self.bitrate} bit/s"
            f" (broker pid {self.broker_pid}, {self._path})"
        )
        self._filters_sent = hello["filters"]
        self._receive_own = bool(receive_own_messages)
        self.ring_bad_records = 0
        """Records of the ring that were not valid frames, skipped (0 on the socket path)."""
        self.data_path = "socket"
        """The path this bus's frames take: ``"ring"`` or ``"socket"``."""
        self.ring_core: str | None = None
        """On the ring: ``"c"`` (the compiled core) or ``"python"``."""
        if "ring" in welcome:
            try:
                self._open_ring(welcome["ring"])
            except BaseException:
                self._close_ring()
                assert self._sock is not None
                self._sock.close()
                raise
        super().__init__(channel=channel, can_filters=can_filters, **kwargs)

    def _open_ring(self, info: Any) -> None:
        try:
            slot = int(info["slot"])
            ring = rg.Ring.open(rg.ring_path(self._runtime_dir, self.channel))
        except (BusError, KeyError, TypeError, ValueError) as err:
            raise EmbeddedBusInitError(f"embedded bus {self.channel!r}: {err}") from err
        self._ring = ring
        if not 0 <= slot < rg.MAX_SLOTS or ring.slot(slot)[1] != self.client_id:
            raise EmbeddedBusInitError(
                f"embedded bus {self.channel!r}: ring slot {slot} is not this client's")
        self._slot = slot
        self._ring_r = ring.read_index(slot)
        try:
            self._wake = bind_wake(rg.wake_path(self._runtime_dir, self.channel, self.client_id))
        except BusError as err:
            raise EmbeddedBusInitError(str(err)) from err
        self._wake.setblocking(True)
        self._wake_timeo: float | None = None
        self._waker = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
        self._waker.setblocking(False)
        self._wake_peers: dict[int, socket.socket] = {}
        self._wake_fds: dict[int, int] = {}
        self._ring_events: list[can.Message] = []
        self._ring_fills = 0
        try:
            core = rg.load_core()
        except BusError as err:
            raise EmbeddedBusInitError(f"embedded bus {self.channel!r}: {err}") from err
        self.data_path = "ring"
        # Instance attributes: the socket path's methods stay as they are.
        self._recv_internal = self._ring_recv_internal  # type: ignore[method-assign]
        self._write = self._ring_write  # type: ignore[method-assign]
        self._drain = self._ring_drain  # type: ignore[method-assign]
        self.ring_core = "python"
        if core is not None:
            self._core = ring.view(core)
            self._ready: list[can.Message] = []
            self._ready_pos = 0
            self._core_ctx: tuple[Any, ...] = ()
            self._set_core_ctx()
            self._recv_internal = self._c_recv_internal  # type: ignore[method-assign]
            self._ring_take = self._c_take  # type: ignore[method-assign]
            self._publish = self._c_publish  # type: ignore[method-assign]
            self._prepare_sleep = self._c_prepare_sleep  # type: ignore[method-assign]
            self._ring_fill = self._c_fill  # type: ignore[method-assign]
            self.recv = self._c_recv  # type: ignore[method-assign]
            self._wake_fd = self._wake.fileno()
            self.ring_core = "c"

    # -- connection -------------------------------------------------------

    def _connect(
        self,
        hello: dict[str, Any],
        autostart: bool,
        spawn: dict[str, Any],
        timeout_s: float,
    ) -> dict[str, Any]:
        deadline = time.monotonic() + timeout_s
        spawned = False
        last_err: BaseException | None = None
        while True:
            sock = socket.socket(socket.AF_UNIX, socket.SOCK_STREAM)
            try:
                sock.settimeout(max(deadline - time.monotonic(), 0.05))
                sock.connect(os.fspath(self._path))
                sock.sendall(fr.encode_line(hello))
                line, rest = fr.read_line(sock, deadline)
                reply = json.loads(line)
            except (OSError, BusError, ValueError) as err:
                # No broker, or one that was just exiting (its listener
                # closed under our connect): start one, or retry.
                sock.close()
                last_err = err
            else:
                if not reply.get("ok"):
                    sock.close()
                    raise EmbeddedBusInitError(
                        f"cannot open embedded bus {self.channel!r}: {reply.get('error')}"
                    )
                sock.settimeout(None)
                self._sock = sock
                self._fileno = sock.fileno()
                self._rx[: len(rest)] = rest
                self._rx_end = len(rest)
                return dict(reply)
            if time.monotonic() >= deadline:
                raise EmbeddedBusInitError(
                    f"no embedded bus broker for channel {self.channel!r} at {self._path}"
                    f" ({last_err}); start one with"
                    f" `python -m bench.embedded_bus --channel {self.channel}`"
                ) from last_err
            if not autostart:
                raise EmbeddedBusInitError(
                    f"no embedded bus broker for channel {self.channel!r} at {self._path}"
                    f" ({last_err}) and autostart is off: the broker this process was "
                    "started for is gone"
                ) from last_err
            if not spawned or isinstance(last_err, (FileNotFoundError, ConnectionRefusedError)):
                try:
                    ensure_broker(timeout_s=max(deadline - time.monotonic(), 0.5), **spawn)
                except BusError as err:
                    raise EmbeddedBusInitError(str(err)) from err
                spawned = True
            else:
                time.sleep(0.01)

    def _lost(self, err: BaseException | None) -> EmbeddedBusError:
        reason = f" ({err})" if err else ""
        self._broken = (
            f"embedded bus {self.channel!r}: the broker (pid {self.broker_pid}) is gone{reason}"
        )
        return EmbeddedBusError(self._broken)

    def _check_open(self) -> socket.socket:
        sock = self._sock
        if sock is None:
            raise EmbeddedBusError(f"embedded bus {self.channel!r} is shut down")
        if self._broken is not None:
            raise EmbeddedBusError(self._broken)
        return sock

    # -- receive ----------------------------------------------------------

    def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        with self._rx_lock:
            while True:
                pos = self._rx_pos
                if self._rx_end - pos >= _SIZE:
                    ts, cid, flags, length, src = _HEADER.unpack_from(self._rx, pos)
                    self._rx_pos = pos + _SIZE
                    if flags & _FLAG_NOTICE:
                        msg = self._notice(cid, ts, pos, length)
                        if msg is None:
                            continue
                        return msg, True
                    msg = self._message(ts, cid, flags, length, src, pos)
                    if msg is None:
                        continue
                    return msg, self._filters is None
                if not self._fill(timeout):
                    return None, True
                # A record arrived: parse it; if it is one we skip, let
                # BusABC.recv call again with the time left.
                if timeout is not None:
                    timeout = 0.0

    def _message(self, ts: float, cid: int, flags: int, length: int, src: int,
                 pos: int) -> can.Message | None:
        """The message of the record at ``pos`` of the receive buffer, or None for one
        this bus does not take (an error frame unless asked for, FD on a classic bus)."""
        if cid & _ID_ERROR:
            if not self._receive_error_frames:
                return None
        elif flags & _FLAG_FD and not self._fd:
            return None
        start = pos + _HSIZE
        remote = bool(cid & _ID_REMOTE)
        return _Message(
            ts,
            cid & _ID_MASK,
            bool(cid & _ID_EXTENDED),
            remote,
            bool(cid & _ID_ERROR),
            self.channel,
            length,
            None if remote else self._rx[start : start + length],
            bool(flags & _FLAG_FD),
            src != self.client_id,
            bool(flags & _FLAG_BRS),
            bool(flags & _FLAG_ESI),
        )

    def _fill(self, timeout: float | None) -> bool:
        """Read what the broker has sent; False if nothing came in ``timeout``."""
        sock = self._check_open()
        pos, end = self._rx_pos, self._rx_end
        if pos == end:
            self._rx_pos = self._rx_end = pos = end = 0
        elif len(self._rx) - end < _SIZE:
            # Keep the partial record, reuse the space in front of it.
            self._compact()
            pos, end = 0, self._rx_end
        flags = 0
        if timeout is None:
            if self._rcvtimeo != 0.0:
                self._set_rcvtimeo(0.0)
        elif timeout < 1e-6:
            flags = _DONTWAIT
        elif not (rcvtimeo := self._rcvtimeo) or not timeout * 0.5 <= rcvtimeo <= timeout:
            # A kernel timeout up to half shorter than asked is kept: a loop that
            # waits for "what is left of the cycle" asks a little less each time,
            # and re-setting it costs a system call per receive. When it ends
            # early, BusABC.recv asks again with the time left, so a receive
            # still never gives up before its timeout.
            self._set_rcvtimeo(timeout * 0.75 if timeout >= _RCVTIMEO_COARSE_S else timeout)
        try:
            n = sock.recv_into(self._rx_view[end:], 0, flags)
        except (BlockingIOError, InterruptedError):
            return False
        except OSError as err:
            raise self._lost(err) from err
        if n == 0:
            if self._sock is None:
                raise EmbeddedBusError(f"embedded bus {self.channel!r} is shut down")
            raise self._lost(None)
        self._rx_end = end + n
        return self._rx_end - pos >= _SIZE

    def _compact(self) -> None:
        """Move the unread bytes to the front of the receive buffer."""
        pos, end = self._rx_pos, self._rx_end
        if pos:
            self._rx[: end - pos] = bytes(self._rx_view[pos:end])
            self._rx_pos, self._rx_end = 0, end - pos

    def _set_rcvtimeo(self, timeout: float) -> None:
        # A kernel receive timeout instead of poll() + recv(): one system
        # call per blocking receive. Re-set only when the timeout changes.
        assert self._sock is not None
        sec = int(timeout)
        usec = int((timeout - sec) * 1e6)
        self._sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, struct.pack("ll", sec, usec))
        self._rcvtimeo = timeout

    def _notice(self, code: int, ts: float, pos: int, length: int) -> can.Message | None:
        if code == fr.NOTICE_ERROR:
            start = pos + _HSIZE
            reason = bytes(self._rx[start : start + min(length, 64)]).decode(errors="replace")
            self._broken = (
                f"embedded bus {self.channel!r}: the broker (pid {self.broker_pid})"
                f" disconnected this bus: {reason}"
            )
            raise EmbeddedBusError(self._broken)
        if code == fr.NOTICE_BUS_OFF:
            self._bus_off = True
            if self._receive_error_frames:
                return can.Message(
                    timestamp=ts,
                    arbitration_id=_CAN_ERR_BUSOFF,
                    is_extended_id=False,
                    is_error_frame=True,
                    channel=self.channel,
                    dlc=8,
                    data=bytes(8),
                )
        elif code == fr.NOTICE_BUS_ON:
            self._bus_off = False
        return None

    def _drain(self) -> bool:
        """Pull in what the broker sent, without blocking, unless a receiving
        thread holds the buffer; False in that case.

        Taking in our own input while a send is blocked keeps the broker able
        to empty its queue for us, so two nodes that both send a lot before
        reading cannot block each other.
        """
        if not self._rx_lock.acquire(blocking=False):
            return False
        try:
            sock = self._check_open()
            while True:
                if len(self._rx) - self._rx_end < _RX_CHUNK:
                    self._compact()
                if len(self._rx) - self._rx_end < _RX_CHUNK:
                    self._rx_view.release()
                    self._rx.extend(bytes(_RX_CHUNK))
                    self._rx_view = memoryview(self._rx)
                try:
                    n = sock.recv_into(self._rx_view[self._rx_end :], 0, _DONTWAIT)
                except (BlockingIOError, InterruptedError):
                    return True
                except OSError as err:
                    raise self._lost(err) from err
                if n == 0:
                    raise self._lost(None)
                self._rx_end += n
        finally:
            self._rx_lock.release()

    # -- send -------------------------------------------------------------

    def send(self, msg: can.Message, timeout: float | None = None) -> None:
        """Put ``msg`` on the bus.

        Parameters
        ----------
        msg : can.Message
            Data or remote frame; CAN FD only on a bus opened with ``fd=True``.
        timeout : float, optional
            How long to wait while the bus applies back-pressure (s); ``None``
            waits indefinitely.

        Raises
        ------
        EmbeddedBusError
            If the broker is gone, or the frame does not fit this bus
            (CAN FD frame on a classical bus, bad length, error frame).
        BusOffError
            If this node is bus-off.
        EmbeddedBusTimeoutError
            If the bus stayed blocked for ``timeout``; the frame was not sent.
        """
        self._write(self._pack(msg), timeout)

    def send_batch(self, msgs: Sequence[can.Message], timeout: float | None = None) -> None:
        """Put several frames on the bus, in order, with one system call.

        Same as calling :meth:`send` for each, but the broker gets them
        together, so receivers are woken once for all of them -- worth it
        where a node sends a burst per cycle (RPDO + SYNC, TPDO1 + TPDO2).
        Not part of python-can's API: call it only on an ``EmbeddedBus``.

        Raises
        ------
        EmbeddedBusTimeoutError
            If the bus stayed blocked for ``timeout``; the message says how
            many of the frames went out.
        """
        self._write(b"".join([self._pack(m) for m in msgs]), timeout)

    def send_frames(self, frames: Sequence[tuple[int, bytes | bytearray]], fd: bool = False,
                    timeout: float | None = None) -> None:
        """Put standard-identifier data frames on the bus, in order, with one system call.

        The same as :meth:`send_batch` with ``can.Message(arbitration_id=cob_id,
        data=data, is_extended_id=False, is_fd=fd, bitrate_switch=fd)`` for each
        ``(cob_id, data)``, checked the same way, without building the messages:
        for a node's hot path (a drive's TPDOs, a master's RPDO + SYNC). Not part
        of python-can's API: call it only on an ``EmbeddedBus``.

        Raises
        ------
        EmbeddedBusError, BusOffError, EmbeddedBusTimeoutError
            As :meth:`send`.
        """
        if self._bus_off:
            raise BusOffError(f"embedded bus {self.channel!r}: this node is bus-off")
        if fd and not self._fd:
            raise EmbeddedBusError(
                f"embedded bus {self.channel!r} was opened without fd=True:"
                " it cannot send a CAN FD frame"
            )
        flags = _FLAG_FD | _FLAG_BRS if fd else 0
        lengths = _FD_LENGTHS if fd else _CLASSIC_LENGTHS
        now, src, pack = _time(), self.client_id, _RECORD.pack
        records = []
        for cid, data in frames:
            length = len(data)
            if not 0 <= cid <= 0x7FF:
                raise EmbeddedBusError(f"standard identifier 0x{cid:X} out of range")
            if length not in lengths:
                raise EmbeddedBusError(
                    f"invalid CAN FD frame: {length} data bytes" if fd else
                    f"a classical CAN frame carries at most 8 bytes, got {length}")
            records.append(pack(now, cid, flags, length, src, data))
        self._write(records[0] if len(records) == 1 else b"".join(records), timeout)

    def _pack(self, msg: can.Message) -> bytes:
        """Check ``msg`` against this bus and encode it as one record."""
        if self._bus_off:
            raise BusOffError(f"embedded bus {self.channel!r}: this node is bus-off")
        data: bytes | bytearray = msg.data
        length = len(data)
        cid = msg.arbitration_id
        if msg.is_extended_id:
            if cid > 0x1FFFFFFF or cid < 0:
                raise EmbeddedBusError(f"extended identifier 0x{cid:X} out of range")
            cid |= _ID_EXTENDED
        elif cid > 0x7FF or cid < 0:
            raise EmbeddedBusError(f"standard identifier 0x{cid:X} out of range")
        flags = 0
        if msg.is_fd:
            if not self._fd:
                raise EmbeddedBusError(
                    f"embedded bus {self.channel!r} was opened without fd=True:"
                    " it cannot send a CAN FD frame"
                )
            if length not in _FD_LENGTHS or msg.is_remote_frame:
                raise EmbeddedBusError(
                    f"invalid CAN FD frame: {length} data bytes"
                    f"{' (remote)' if msg.is_remote_frame else ''}"
                )
            flags = _FLAG_FD | (_FLAG_BRS if msg.bitrate_switch else 0)
            if msg.error_state_indicator:
                flags |= _FLAG_ESI
        elif length > 8:
            raise EmbeddedBusError(f"a classical CAN frame carries at most 8 bytes, got {length}")
        if msg.is_remote_frame:
            cid |= _ID_REMOTE
            length = msg.dlc
            data = b""
            if not 0 <= length <= 8:
                raise EmbeddedBusError(f"remote frame DLC {length} out of range 0-8")
        if msg.is_error_frame:
            raise EmbeddedBusError(
                "error frames are not sent: inject them with"
                " bench.embedded_bus.control.inject_error_frame()"
            )
        return _RECORD.pack(_time(), cid, flags, length, self.client_id, data)

    def _write(self, records: bytes, timeout: float | None) -> None:
        self._sock_write(records, timeout)

    def _sock_write(self, records: bytes, timeout: float | None) -> None:
        sock = self._check_open()
        with self._tx_lock:
            try:
                sent = sock.send(records, _SEND_FLAGS)
            except (BlockingIOError, InterruptedError):
                sent = 0
            except OSError as err:
                raise self._lost(err) from err
            if sent != len(records):
                self._send_blocked(sock, records, sent, timeout)

    def _send_blocked(
        self, sock: socket.socket, records: bytes, sent: int, timeout: float | None
    ) -> None:
        """Finish a send the socket could not take: wait, keep receiving.

        The timeout only applies between records: a record half written must
        be completed, or the stream would be torn.
        """
        deadline = None if timeout is None else time.monotonic() + timeout
        poller = select.poll()
        poller.register(self._fileno, select.POLLOUT | select.POLLIN)
        view = memoryview(records)
        while sent < len(records):
            wait_ms = None
            if deadline is not None and sent % _SIZE == 0:
                left = deadline - time.monotonic()
                if left <= 0.0:
                    done = (
                        f", {sent // _SIZE} of {len(records) // _SIZE} frames sent" if sent else ""
                    )
                    raise EmbeddedBusTimeoutError(
                        f"embedded bus {self.channel!r}: send timed out after {timeout} s"
                        f" (a receiver is not reading and the bus applies back-pressure{done})"
                    )
                wait_ms = left * 1000.0
            for _, ev in poller.poll(wait_ms):
                if ev & select.POLLIN and not self._drain():
                    # Another thread is receiving and will take the input.
                    poller.modify(self._fileno, select.POLLOUT)
                if ev & (select.POLLOUT | select.POLLERR | select.POLLHUP):
                    try:
                        sent += sock.send(view[sent:], _SEND_FLAGS)
                    except (BlockingIOError, InterruptedError):
                        pass
                    except OSError as err:
                        raise self._lost(err) from err

    # -- the ring -----------------------------------------------------------

    def _ring_bus_off(self) -> None:
        """Follow the slot's bus-off flag; an error frame on the way off if asked."""
        assert self._ring is not None
        off = bool(self._ring.slot_flags(self._slot) & rg.SLOT_BUS_OFF)
        if off != self._bus_off:
            self._bus_off = off
            if off and self._receive_error_frames:
                self._ring_events.append(can.Message(
                    timestamp=_time(), arbitration_id=_CAN_ERR_BUSOFF, is_extended_id=False,
                    is_error_frame=True, channel=self.channel, dlc=8, data=bytes(8)))

    def _ring_recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        with self._rx_lock:
            while True:
                pos = self._rx_pos
                if self._rx_end - pos >= _SIZE:
                    ts, cid, flags, length, src = _HEADER.unpack_from(self._rx, pos)
                    self._rx_pos = pos + _SIZE
                    if (flags & _FLAGS_ODD or length > 8 or (cid & _STD_HIGH
                            and not cid & _ID_EXTENDED)) and rg.bad_record(self._rx, pos):
                        self.ring_bad_records += 1
                        continue
                    if src == self.client_id and not self._receive_own:
                        continue
                    msg = self._message(ts, cid, flags, length, src, pos)
                    if msg is None:
                        continue
                    return msg, self._filters is None
                if self._ring_events:
                    return self._ring_events.pop(0), True
                if not self._ring_fill(timeout):
                    return None, True
                if timeout is not None:
                    timeout = 0.0

    def _ring_take(self, grow: bool) -> bool:
        """Copy what the ring holds for this bus into the receive buffer."""
        ring = self._ring
        if ring is None:
            return False
        r = self._ring_r
        w = ring.write_index
        if w <= r:
            return False
        if self._bus_off:
            self._ring_bus_off()  # it may have ended while this thread slept
        off_from, off_until = ring.off_window(self._slot)
        if off_from < w and off_until > r:
            # Bus-off for records off_from..off_until: this node hears none of them.
            self._ring_bus_off()
            if off_from <= r:
                r = min(off_until, w)
                self._ring_r = r
                ring.set_read_index(self._slot, r)
                if r >= w:
                    return False
            else:
                w = off_from
        if self._rx_pos == self._rx_end:
            self._rx_pos = self._rx_end = 0
        elif len(self._rx) - self._rx_end < _RX_CHUNK:
            self._compact()
        room = len(self._rx) - self._rx_end
        if grow and room < _RX_CHUNK:
            self._rx_view.release()
            self._rx.extend(bytes(_RX_CHUNK))
            self._rx_view = memoryview(self._rx)
            room = len(self._rx) - self._rx_end
        w = min(w, r + room // _SIZE)
        if w <= r:
            return False
        self._rx_end += ring.copy_out(r, w, self._rx, self._rx_end)
        self._ring_r = w
        ring.set_read_index(self._slot, w)
        return True

    def _ring_fill(self, timeout: float | None) -> bool:
        """Take records from the ring, waiting up to ``timeout``; False if none came."""
        self._check_open()
        ring = self._ring
        assert ring is not None and self._wake is not None
        self._ring_bus_off()
        self._ring_fills += 1
        if not self._ring_fills & 0xFF:
            # A loop that always finds data never times out: look at the
            # broker's socket now and then, so that its end is noticed.
            self._ring_drain()
        if self._ring_take(False):
            return True
        if timeout is not None and timeout < 1e-6:
            return False
        deadline = None if timeout is None else time.monotonic() + timeout
        slot = self._slot
        while True:
            if self._ring is None:
                raise EmbeddedBusError(f"embedded bus {self.channel!r} is shut down")
            if self._prepare_sleep():
                left = _RING_SAFETY_S if deadline is None else min(
                    deadline - time.monotonic(), _RING_SAFETY_S)
                woken = False
                if left > 0:
                    self._set_wake_timeo(left)
                    try:
                        self._wake.recv(64)
                        woken = True
                    except (BlockingIOError, InterruptedError, TimeoutError):
                        pass
                    except OSError as err:
                        raise self._lost(err) from err
                ring.set_sleeping(slot, False)
                if not woken:
                    self._ring_drain()
                    self._ring_bus_off()
            if self._ring_take(False):
                return True
            if self._ring_events:
                return True
            if deadline is not None and time.monotonic() >= deadline:
                return False

    def _set_wake_timeo(self, timeout: float) -> None:
        # As _set_rcvtimeo: a kept kernel timeout instead of poll() + recv().
        old = self._wake_timeo
        if old is not None and timeout * 0.5 <= old <= timeout:
            return
        if timeout >= _RCVTIMEO_COARSE_S:
            timeout *= 0.75
        sec = int(timeout)
        usec = max(int((timeout - sec) * 1e6), 1)
        assert self._wake is not None
        self._wake.setsockopt(socket.SOL_SOCKET, socket.SO_RCVTIMEO, struct.pack("ll", sec, usec))
        self._wake_timeo = timeout

    def _ring_drain(self) -> bool:
        """Read the broker socket without blocking: it only says why it drops us.

        Raises
        ------
        EmbeddedBusError
            If the broker is gone or disconnected this bus.
        """
        sock = self._check_open()
        while True:
            try:
                data = sock.recv(1 << 16, _DONTWAIT)
            except (BlockingIOError, InterruptedError):
                return True
            except OSError as err:
                raise self._lost(err) from err
            if not data:
                raise self._lost(None)
            for off in range(0, len(data) - _SIZE + 1, _SIZE):
                _, code, flags, length, _ = _HEADER.unpack_from(data, off)
                if flags & _FLAG_NOTICE and code == fr.NOTICE_ERROR:
                    reason = data[off + _HSIZE : off + _HSIZE + min(length, 64)]
                    self._broken = (
                        f"embedded bus {self.channel!r}: the broker (pid {self.broker_pid})"
                        f" disconnected this bus: {reason.decode(errors='replace')}"
                    )
                    raise EmbeddedBusError(self._broken)

    def _ring_write(self, records: bytes, timeout: float | None) -> None:
        """Publish records in the ring (or through the broker while faults are set)."""
        self._check_open()
        ring = self._ring
        assert ring is not None
        n = len(records) // _SIZE
        if n > ring.capacity // 2:
            step = ring.capacity // 2 * _SIZE
            for off in range(0, len(records), step):
                self._ring_write(records[off : off + step], timeout)
            return
        slot = self._slot
        deadline = None if timeout is None else time.monotonic() + timeout
        pause = 0.0002
        with self._tx_lock:
            while True:
                status, w0, ids = self._publish(records, n)
                if status == _PUB_BUS_OFF:
                    self._ring_bus_off()
                    raise BusOffError(f"embedded bus {self.channel!r}: this node is bus-off")
                if status == _PUB_VIA_BROKER:
                    break
                if status == _PUB_DONE:
                    if ids:
                        self._wake_all(ids)
                    if not self._receive_own and self._rx_lock.acquire(blocking=False):
                        # Caught up: our own records need not be read back.
                        try:
                            if self._ring_r == w0:
                                self._ring_r = w0 + n
                                ring.set_read_index(slot, w0 + n)
                        finally:
                            self._rx_lock.release()
                    return
                # Back-pressure: the slowest reader holds the ring full.
                self._wake_all(ids)
                if self.client_id in ids and self._rx_lock.acquire(blocking=False):
                    # We lag ourselves: take our input in, as the socket path does.
                    try:
                        self._ring_take(True)
                    finally:
                        self._rx_lock.release()
                if deadline is not None and time.monotonic() >= deadline:
                    raise EmbeddedBusTimeoutError(
                        f"embedded bus {self.channel!r}: send timed out after {timeout} s"
                        " (a receiver is not reading and the bus applies back-pressure)")
                time.sleep(pause)
                pause = min(pause * 2, 0.005)
                self._check_open()
                if self._ring is None:
                    raise EmbeddedBusError(f"embedded bus {self.channel!r} is shut down")
            self._sock_write(records, timeout)

    def _publish(self, records: bytes, n: int) -> tuple[int, int, list[int]]:
        """Publish under the ring's lock: (status, write index before, client ids).

        The ids are the readers to wake (``_PUB_DONE``) or the laggards that
        hold the ring full (``_PUB_FULL``).
        """
        ring = self._ring
        assert ring is not None
        slot = self._slot
        ring.lock()
        try:
            if ring.slot_flags(slot) & rg.SLOT_BUS_OFF:
                return _PUB_BUS_OFF, 0, []
            if ring.flags & rg.RING_VIA_BROKER or ring.pending_via_broker(slot):
                # Faults are set: the broker applies them, then puts the
                # frames in the ring. Counted, so that once they are off
                # this sender goes direct only after its last one is on.
                ring.add_sent(slot, n)
                return _PUB_VIA_BROKER, 0, []
            w0 = ring.write_index
            wake = ring.publish(records, slot)
            if wake is None:
                return _PUB_FULL, w0, ring.room(w0)[1]
            return _PUB_DONE, w0, wake
        finally:
            ring.unlock()

    def _prepare_sleep(self) -> bool:
        """The last look before sleeping: True (and the sleeping flag set) if nothing new."""
        ring = self._ring
        assert ring is not None
        ring.lock()
        try:
            empty = ring.write_index <= self._ring_r
            if empty:
                ring.set_sleeping(self._slot, True)
        finally:
            ring.unlock()
        return empty

    # -- the ring's compiled core (_ringcore.c): the same steps in C ----------

    def _set_core_ctx(self, filters: CanFilters | None = None) -> None:
        flt = None
        if filters:
            flt = tuple((int(f["can_id"]), int(f["can_mask"]),
                         bool(f["extended"]) if "extended" in f else None) for f in filters)
        self._core_ctx = (self.client_id, self._receive_own, self._fd,
                          self._receive_error_frames, flt, self.channel, _Message)

    def _c_recv(self, timeout: float | None = None) -> can.Message | None:
        """:meth:`can.BusABC.recv` in one step: the core has applied the filters."""
        with self._rx_lock:
            ready = self._ready
            if not ready and not self._ring_events and not self._ring_fill(timeout):
                return None
            if not ready:
                return self._ring_events.pop(0)
            return self._pop_ready(ready)

    def _pop_ready(self, ready: list[can.Message]) -> can.Message:
        """The next of the messages the core took (with ``_rx_lock`` held)."""
        i = self._ready_pos
        msg = ready[i]
        i += 1
        if i == len(ready):
            ready.clear()
            i = 0
        self._ready_pos = i
        return msg

    def _c_recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
        with self._rx_lock:
            while True:
                ready = self._ready
                if ready:
                    return self._pop_ready(ready), True  # the core applied the filters
                if self._ring_events:
                    return self._ring_events.pop(0), True
                if not self._ring_fill(timeout):
                    return None, True
                if timeout is not None:
                    timeout = 0.0

    def _c_take(self, grow: bool) -> bool:
        """Take the ring's new records for this bus as messages; True if any came."""
        ring = self._ring
        if ring is None:
            return False
        if self._bus_off:
            self._ring_bus_off()  # it may have ended while this thread slept
        ready, r = self._ready, self._ring_r
        before = len(ready)
        got = self._core.take(self._slot, r, _NO_END, _TAKE_LIMIT, self._core_ctx, ready)
        if got is None:
            # Bus-off for records off_from..off_until: this node hears none of them.
            self._ring_bus_off()
            off_from, off_until = ring.off_window(self._slot)
            w = ring.write_index
            until = _NO_END
            if off_from <= r:
                r = min(off_until, w)
                self._ring_r = r
                ring.set_read_index(self._slot, r)
                if r >= w:
                    return False
            else:
                until = off_from
            got = self._core.take(self._slot, r, until, _TAKE_LIMIT, self._core_ctx, ready)
            if got is None:
                return False
        self._ring_r, bad = got
        if bad:
            self.ring_bad_records += bad
        return len(ready) > before

    def _c_fill(self, timeout: float | None) -> bool:
        """As :meth:`_ring_fill`, the last look and the wait in the compiled core."""
        self._check_open()
        ring = self._ring
        assert ring is not None
        self._ring_bus_off()
        self._ring_fills += 1
        if not self._ring_fills & 0xFF:
            self._ring_drain()  # see _ring_fill
        if self._c_take(False):
            return True
        if timeout is not None and timeout < 1e-6:
            return False
        deadline = None if timeout is None else time.monotonic() + timeout
        wait, slot, fd, tlock = self._core.wait, self._slot, self._wake_fd, ring.thread_lock
        while True:
            if self._ring is None:
                raise EmbeddedBusError(f"embedded bus {self.channel!r} is shut down")
            left = _RING_SAFETY_S if deadline is None else min(
                deadline - time.monotonic(), _RING_SAFETY_S)
            try:
                woken = wait(slot, self._ring_r, fd, left, tlock)
            except OSError as err:
                raise self._lost(err) from err
            if not woken:
                self._ring_drain()
                self._ring_bus_off()
            if self._c_take(False):
                return True
            if self._ring_events:
                return True
            if deadline is not None and time.monotonic() >= deadline:
                return False

    def _c_publish(self, records: bytes, n: int) -> tuple[int, int, list[int]]:
        ring = self._ring
        assert ring is not None
        with ring.thread_lock:
            status, w0, ids = self._core.publish(self._slot, records, self._wake_fds)
        return int(status), int(w0), ids

    def _c_prepare_sleep(self) -> bool:
        ring = self._ring
        assert ring is not None
        with ring.thread_lock:
            return bool(self._core.prepare_sleep(self._slot, self._ring_r))

    def _wake_all(self, clients: list[int]) -> None:
        # One connected socket per reader woken: no path lookup per wake-up.
        peers = self._wake_peers
        for client in clients:
            for _ in range(2):
                peer = peers.get(client)
                try:
                    if peer is None:
                        peer = socket.socket(socket.AF_UNIX, socket.SOCK_DGRAM)
                        peer.setblocking(False)
                        peers[client] = peer
                        peer.connect(os.fspath(
                            rg.wake_path(self._runtime_dir, self.channel, client)))
                        self._wake_fds[client] = peer.fileno()
                    peer.send(b"\0")
                except (BlockingIOError, InterruptedError):
                    break  # its queue is full: it is awake anyway
                except OSError:
                    # Gone, or a new reader with that id bound afresh: connect anew.
                    self._wake_fds.pop(client, None)
                    peer = peers.pop(client, None)
                    if peer is not None:
                        peer.close()
                    continue
                break

    def _close_ring(self) -> None:
        ring, self._ring = self._ring, None
        if ring is None:
            return
        wake = self._wake
        path = rg.wake_path(self._runtime_dir, self.channel, self.client_id)
        if wake is not None:
            # Wake a thread blocked in recv: it sees the bus shut down.
            with contextlib.suppress(OSError):
                self._waker.sendto(b"\0", os.fspath(path))
        with self._tx_lock, self._rx_lock:
            if wake is not None:
                wake.close()
                self._waker.close()
                self._wake_fds.clear()
                for peer in self._wake_peers.values():
                    peer.close()
                self._wake_peers.clear()
                self._wake = None
                with contextlib.suppress(OSError):
                    os.unlink(path)
            ring.close()

    # -- python-can API ---------------------------------------------------

    def _apply_filters(self, filters: CanFilters | None) -> None:
        if self.ring_core == "c":
            self._set_core_ctx(filters)
        # During __init__ the hello has already carried the filters.
        if self._sock is None:
            return
        wanted = _filters_json(filters)
        if wanted == getattr(self, "_filters_sent", None):
            return
        try:
            fr.request(self._path, {"op": "filters", "client": self.client_id, "filters": wanted})
        except BusError as err:
            raise EmbeddedBusError(str(err)) from err
        self._filters_sent = wanted

    @property
    def state(self) -> BusState:
        """ERROR while bus-off (an injected fault), else ACTIVE."""
        if self._ring is not None:
            with contextlib.suppress(BusError, ValueError):
                self._ring_bus_off()
        elif self._sock is not None and self._broken is None:
            with contextlib.suppress(BusError):
                self._drain()
                self._scan_notices()
        return BusState.ERROR if self._bus_off else BusState.ACTIVE

    @state.setter
    def state(self, new_state: BusState) -> None:
        raise NotImplementedError("the state of an embedded bus follows the broker")

    def _scan_notices(self) -> None:
        # Notices may sit behind unread frames: look at them without taking
        # the frames. Skip it if a receiving thread holds the buffer: that
        # thread will see the notices.
        if not self._rx_lock.acquire(blocking=False):
            return
        try:
            for off in range(self._rx_pos, self._rx_end - _SIZE + 1, _SIZE):
                if self._rx[off + 12] & _FLAG_NOTICE:
                    code = struct.unpack_from("<I", self._rx, off + 8)[0]
                    self._bus_off = code == fr.NOTICE_BUS_OFF
        finally:
            self._rx_lock.release()

    def stats(self, since_cycle: int = 0) -> BusStats:
        """Statistics of this bus's channel (see :func:`~bench.embedded_bus.control.bus_stats`)."""
        return bus_stats(self.channel, runtime_dir=self._runtime_dir, since_cycle=since_cycle)

    def flush_tx_buffer(self) -> None:
        """Nothing to do: frames leave for the broker in ``send()`` itself."""

    def shutdown(self) -> None:
        """Close the connection to the broker (idempotent)."""
        if self._is_shutdown:
            return
        super().shutdown()
        self._close_ring()
        sock, self._sock = self._sock, None
        if sock is not None:
            # shutdown() first: it wakes a thread blocked in recv on this socket.
            with contextlib.suppress(OSError):
                sock.shutdown(socket.SHUT_RDWR)
            with self._tx_lock:
                sock.close()

    @staticmethod
    def _detect_available_configs() -> Sequence[AutoDetectedConfig]:
        """Channels with a live broker in the default runtime directory."""
        try:
            directory = fr.runtime_dir(create=False)
            names = sorted(p.stem for p in directory.glob("*.sock"))
        except (OSError, BusError, ConfigError):
            # Detection is best effort; opening a bus there reports why.
            return []
        found: list[AutoDetectedConfig] = []
        for name in names:
            with contextlib.suppress(BusError, ValueError):
                fr.request(fr.socket_path(directory, name), {"op": "ping"}, timeout=0.5)
                found.append({"interface": "hilbench", "channel": name})
        return found


def _default_name() -> str:
    prog = sys.argv[0] if sys.argv and sys.argv[0] not in ("", "-", "-c") else "python"
    return f"{Path(prog).name}-{os.getpid()}"


def _filters_json(filters: CanFilters | None) -> list[dict[str, Any]] | None:
    if not filters:
        return None
    out = []
    for f in filters:
        item: dict[str, Any] = {"can_id": int(f["can_id"]), "can_mask": int(f["can_mask"])}
        if "extended" in f:
            item["extended"] = bool(f["extended"])
        out.append(item)
    return out
