"""python-can reader and writer for the CAN channel of ``.mcap`` recordings.

Registered through the entry points ``can.io.message_reader`` and
``can.io.message_writer`` under the suffix ``.mcap``, so that python-can's own
tools work on recordings::

    python -m can.logger -i socketcan -c vcan0 -f bus.mcap
    python -m can.player recording.mcap -i socketcan -c vcan0

and ``can.LogReader("run/recording.mcap")`` yields the run's frames.

Frames are the ``hilbench_msgs/msg/CanFrame`` records of the recorder's
``.../bus/frames`` channel (:data:`bench.telemetry.encoding.CAN_FRAME_SCHEMA`);
a message's timestamp is its log time (simulated time in a bench recording,
the bus's receive time in one written by ``can.logger``). The reader reads
sequentially, so it also reads a recording cut short, up to its last intact
chunk.
"""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Any

import can
import numpy as np
from can.io.generic import MessageReader, MessageWriter
from can.typechecking import StringPathLike
from mcap.records import Channel, Message, Schema

from bench.recording import RecordingWriter, iter_intact_records
from bench.telemetry.config import safe_chunk
from bench.telemetry.encoding import (
    CAN_FRAME_SCHEMA,
    CDR_LE_HEADER,
    StreamSchema,
    encode_records,
)

log = logging.getLogger(__name__)


class McapReader(MessageReader):
    """Iterates over the CAN frames of an MCAP recording.

    Parameters
    ----------
    file : path of the ``.mcap`` file
    topic : read only the channel with this topic (default: every CanFrame channel)
    """

    def __init__(self, file: StringPathLike, topic: str | None = None, **kwargs: Any) -> None:
        if not isinstance(file, str | Path):
            raise TypeError("McapReader reads from a path")
        self.path = Path(file)
        self.topic = topic

    def __iter__(self) -> Any:
        schemas: dict[int, StreamSchema] = {}
        frame_channels: dict[int, tuple[str, StreamSchema]] = {}
        for rec in iter_intact_records(self.path):
            if isinstance(rec, Schema):
                if rec.name == CAN_FRAME_SCHEMA.name and rec.encoding == "ros2msg":
                    schemas[rec.id] = StreamSchema.parse(rec.name, rec.data.decode())
            elif isinstance(rec, Channel):
                if rec.schema_id in schemas and (self.topic is None or rec.topic == self.topic):
                    frame_channels[rec.id] = (rec.topic, schemas[rec.schema_id])
            elif isinstance(rec, Message) and rec.channel_id in frame_channels:
                topic, schema = frame_channels[rec.channel_id]
                if rec.data[:4] != CDR_LE_HEADER:
                    continue
                row = np.frombuffer(rec.data, dtype=schema.dtype, count=1, offset=4)[0]
                dlc = int(row["dlc"])
                yield can.Message(
                    timestamp=rec.log_time * 1e-9,
                    arbitration_id=int(row["id"]),
                    is_extended_id=bool(row["is_extended_id"]),
                    is_remote_frame=bool(row["is_remote_frame"]),
                    is_error_frame=bool(row["is_error_frame"]),
                    is_fd=bool(row["is_fd"]),
                    bitrate_switch=bool(row["bitrate_switch"]),
                    error_state_indicator=bool(row["error_state_indicator"]),
                    is_rx=bool(row["is_rx"]),
                    dlc=dlc,
                    data=b"" if row["is_remote_frame"] else bytes(row["data"][:dlc]),
                    channel=topic,
                )

    def stop(self) -> None:
        """Nothing to release: each iteration opens and closes the file."""


class McapWriter(MessageWriter):
    """Writes received CAN frames into an MCAP file (channel ``hilbench/<run>/bus/frames``).

    Parameters
    ----------
    file : path of the ``.mcap`` file
    run : the ``<run>`` of the topic (default: the file's stem)
    flush_every : messages between chunk flushes, so a killed logger loses few
    """

    def __init__(self, file: StringPathLike, run: str | None = None, flush_every: int = 1000,
                 **kwargs: Any) -> None:
        if not isinstance(file, str | Path):
            raise TypeError("McapWriter writes to a path")
        path = Path(file)
        self._writer = RecordingWriter(path)
        topic = f"hilbench/{safe_chunk(run or path.stem)}/bus/frames"
        self._channel = self._writer.channel(topic, CAN_FRAME_SCHEMA)
        self._seq = 0
        self._flush_every = flush_every
        self._stopped = False

    def on_message_received(self, msg: can.Message) -> None:
        """Append one frame; its timestamp becomes the log time."""
        data = bytes(msg.data)[:64]
        payload = np.zeros((1, 64), dtype=np.uint8)
        payload[0, :len(data)] = np.frombuffer(data, dtype=np.uint8)
        # A remote frame carries no data but requests dlc bytes: keep that length.
        dlc = msg.dlc if msg.is_remote_frame else len(data)
        if msg.is_remote_frame:
            payload[:] = 0
        cols = {"cycle": [0], "id": [msg.arbitration_id], "dlc": [dlc],
                "is_rx": [msg.is_rx], "is_extended_id": [msg.is_extended_id],
                "is_remote_frame": [msg.is_remote_frame], "is_error_frame": [msg.is_error_frame],
                "is_fd": [msg.is_fd], "bitrate_switch": [msg.bitrate_switch],
                "error_state_indicator": [msg.error_state_indicator], "data": payload}
        records = encode_records(CAN_FRAME_SCHEMA, self._seq, [msg.timestamp], cols)
        self._writer.write_batch(self._channel, CAN_FRAME_SCHEMA, self._seq, 1, records)
        self._seq += 1
        if self._seq % self._flush_every == 0:
            self._writer.flush()

    def stop(self) -> None:
        """Write the summary and close the file."""
        if not self._stopped:
            self._stopped = True
            self._writer.finish()
