"""Reading a CAN trace: a hilbench recording or any log python-can reads.

A :class:`Trace` is the frames in recorded order plus what the file says
about the run that made it (the recording's metadata and attachments; none
for a foreign log). Order is the recorded sequence, not the timestamp: in a
bench recording every frame of a cycle carries the cycle's simulated time,
and only the sequence tells a SYNC from the TPDOs it triggered.

A truncated MCAP file is read up to its last intact chunk; the trace says so
(:attr:`Trace.truncated`) and the caller decides whether that is acceptable.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

import can
import numpy as np
from mcap.records import Attachment, Channel, Message, Metadata, Schema

from bench.recording import iter_intact_records
from bench.telemetry.encoding import CAN_FRAME_SCHEMA, CDR_LE_HEADER, StreamSchema
from protocols.errors import ConfigError

_MCAP_MAGIC = b"\x89MCAP0\r\n"


class TraceError(ConfigError):
    """A trace that cannot be replayed as given (unknown format, unreadable, wrong content)."""


@dataclass(frozen=True)
class TraceFrame:
    """One recorded CAN frame.

    Attributes
    ----------
    seq : position in the recorded sequence (0 = first)
    t_s : timestamp (s): simulated time in a bench recording, the logger's clock otherwise
    cob_id : 11- or 29-bit identifier
    data : payload
    is_rx : received by the recording process (None: the format does not say)
    """

    seq: int
    t_s: float
    cob_id: int
    data: bytes
    is_rx: bool | None = None
    is_fd: bool = False
    bitrate_switch: bool = False
    is_extended_id: bool = False
    is_remote_frame: bool = False
    is_error_frame: bool = False

    @property
    def is_data(self) -> bool:
        """An ordinary 11-bit data frame (what CANopen services use)."""
        return not (self.is_extended_id or self.is_remote_frame or self.is_error_frame)

    def message(self, timestamp: float | None = None) -> can.Message:
        """The frame as a python-can message."""
        return can.Message(
            timestamp=self.t_s if timestamp is None else timestamp,
            arbitration_id=self.cob_id, data=self.data, is_extended_id=self.is_extended_id,
            is_remote_frame=self.is_remote_frame, is_error_frame=self.is_error_frame,
            is_fd=self.is_fd, bitrate_switch=self.bitrate_switch,
            is_rx=True if self.is_rx is None else self.is_rx,
            dlc=len(self.data) if not self.is_remote_frame else 0)


@dataclass(frozen=True)
class Trace:
    """The frames of a trace file and what the file says about their run.

    Attributes
    ----------
    path : the file
    fmt : ``mcap`` or the python-can suffix (``asc``, ``blf``, ``log``, ...)
    frames : in recorded order
    metadata : MCAP metadata records by name, JSON values decoded (empty otherwise)
    attachments : MCAP attachments by name (the EDS, the controller file)
    truncated : the MCAP file was cut short; ``frames`` is what was intact
    """

    path: Path
    fmt: str
    frames: tuple[TraceFrame, ...]
    metadata: dict[str, dict[str, Any]] = field(default_factory=dict)
    attachments: dict[str, bytes] = field(default_factory=dict)
    truncated: bool = False

    @property
    def from_bench(self) -> bool:
        """Written by ``hilbench run`` (it carries the run's scenario)."""
        return "scenario" in self.metadata

    @property
    def span_s(self) -> float:
        """Time from the first frame to the last (s)."""
        return self.frames[-1].t_s - self.frames[0].t_s if self.frames else 0.0


def read_trace(path: Path) -> Trace:
    """Read a recording (``.mcap``) or a python-can log (``.asc``, ``.blf``, ``.log``,
    ``.trc``, ``.csv``, ...).

    Raises
    ------
    TraceError
        The file does not exist, its format is unknown, or it cannot be read.
    """
    path = Path(path)
    if not path.is_file():
        raise TraceError(f"{path}: no such file")
    suffix = "".join(path.suffixes[-1:]).lower()
    if suffix == ".mcap":
        return _read_mcap(path)
    try:
        reader = can.LogReader(path)
    except ValueError as err:
        raise TraceError(f"{path}: unknown trace format {suffix or '(no suffix)'!r}; "
                         f"readable: .mcap and python-can's {', '.join(_readable())}") from err
    except OSError as err:
        raise TraceError(f"cannot read {path}: {err}") from err
    try:
        frames = tuple(_from_messages(reader))
    except Exception as err:  # python-can's readers raise whatever the bad bytes give
        raise TraceError(f"{path}: not a readable {suffix} trace: {err}") from err
    finally:
        reader.stop()
    return Trace(path, suffix.lstrip("."), frames)


def _readable() -> list[str]:
    return sorted(s for s in can.io.player.MESSAGE_READERS if s != ".mcap")


def _from_messages(messages: Iterable[can.Message]) -> Iterable[TraceFrame]:
    for seq, m in enumerate(messages):
        # CAN FD has no remote frames; python-can's ASC reader (4.x) marks an empty
        # CANFD data frame (a SYNC) as one.
        remote = bool(m.is_remote_frame) and not m.is_fd
        yield TraceFrame(seq, float(m.timestamp), int(m.arbitration_id), bytes(m.data),
                         bool(m.is_rx), bool(m.is_fd), bool(m.bitrate_switch),
                         bool(m.is_extended_id), remote, bool(m.is_error_frame))


def _read_mcap(path: Path) -> Trace:
    try:
        with open(path, "rb") as f:
            head = f.read(8)
            size = f.seek(0, 2)
            f.seek(max(0, size - 8))
            tail = f.read(8)
    except OSError as err:
        raise TraceError(f"cannot read {path}: {err}") from err
    if head != _MCAP_MAGIC:
        raise TraceError(f"{path} is not an MCAP file")
    schemas: dict[int, StreamSchema] = {}
    channels: dict[int, StreamSchema] = {}
    # Per channel: payloads and log times, decoded in one go at the end.
    parts: dict[int, tuple[list[bytes], list[int]]] = {}
    metadata: dict[str, dict[str, Any]] = {}
    attachments: dict[str, bytes] = {}
    for rec in iter_intact_records(path):
        if isinstance(rec, Schema):
            if rec.name == CAN_FRAME_SCHEMA.name and rec.encoding == "ros2msg":
                schemas[rec.id] = StreamSchema.parse(rec.name, rec.data.decode())
        elif isinstance(rec, Channel):
            if rec.schema_id in schemas:
                channels[rec.id] = schemas[rec.schema_id]
                parts.setdefault(rec.id, ([], []))
        elif isinstance(rec, Message) and rec.channel_id in channels:
            size = channels[rec.channel_id].dtype.itemsize
            if rec.data[:4] == CDR_LE_HEADER and len(rec.data) >= 4 + size:
                data, times = parts[rec.channel_id]
                data.append(rec.data[4:4 + size])
                times.append(rec.log_time)
        elif isinstance(rec, Metadata):
            metadata[rec.name] = {k: _json_or_text(v) for k, v in rec.metadata.items()}
        elif isinstance(rec, Attachment):
            attachments[rec.name] = rec.data
    rows: list[tuple[int, int, TraceFrame]] = []
    for cid, (data, times) in parts.items():
        arr = np.frombuffer(b"".join(data), dtype=channels[cid].dtype)
        cols = {name: arr[name].tolist() for name in (
            "seq", "id", "dlc", "is_rx", "is_fd", "bitrate_switch", "is_extended_id",
            "is_remote_frame", "is_error_frame")}
        payload = arr["data"]
        for i, t in enumerate(times):
            rows.append((cols["seq"][i], len(rows), TraceFrame(
                0, t * 1e-9, cols["id"][i], payload[i, :cols["dlc"][i]].tobytes(),
                cols["is_rx"][i], cols["is_fd"][i], cols["bitrate_switch"][i],
                cols["is_extended_id"][i], cols["is_remote_frame"][i],
                cols["is_error_frame"][i])))
    rows.sort(key=lambda r: (r[0], r[1]))
    frames = tuple(replace(fr, seq=i) for i, (_, _, fr) in enumerate(rows))
    # A complete file ends with the magic after its footer; anything else was cut short.
    return Trace(path, "mcap", frames, metadata, attachments, truncated=tail != _MCAP_MAGIC)


def _json_or_text(value: str) -> Any:
    try:
        return json.loads(value)
    except json.JSONDecodeError:
        return value


def write_trace(frames: Iterable[TraceFrame], path: Path) -> int:
    """Write frames with python-can's writer for ``path``'s suffix (or the ``.mcap``
    plugin); returns the count. For converting a recording to ASC / BLF / candump."""
    n = 0
    try:
        writer = can.Logger(path)
    except ValueError as err:
        raise TraceError(f"{path}: no python-can writer for this suffix") from err
    try:
        for fr in frames:
            writer.on_message_received(fr.message())
            n += 1
    finally:
        writer.stop()
    return n


