"""The bus tap: ``bus/frames`` and ``bus/load`` recorded from the bus itself.

A tap is a plain listening client of the bus (any python-can ``BusABC``: the
embedded bus, SocketCAN with its kernel receive timestamps, ...). It sends
nothing, so it changes nothing on the bus; started before the drive boots and
stopped after the last frame, it sees every frame of the run in bus order --
the drive's boot-up and the master's SDO configuration included, which the
master's own frame log cannot have.

Each frame gets two times of its own:

* ``t`` (also the MCAP log time): bus time on the simulated clock. SYNC k
  opens cycle k at ``k * Ts``; the frames that follow are laid back to back
  on the wire in the order the bus delivered them (its arbitration order), so
  a frame's ``t`` is its cycle's start plus the wire time of the frames before
  it in that cycle (:func:`bench.embedded_bus.wire.frame_bits`, bit stuffing
  included). Before the first SYNC simulated time does not run; those frames
  (cycle 0) are laid back to back from 0.
* ``rx_time_s``: the interface's own timestamp of the frame (SocketCAN: the
  kernel's receive time; the embedded bus: the sender's ``send()`` time), in
  seconds of the Unix clock.

``bus/load`` has one sample per cycle (``seq`` = cycle number): frames, wire
bits and busy time of the cycle as the bus carried them.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass
from functools import partial
from typing import Any

import can
import numpy as np

from bench.embedded_bus.wire import frame_bits
from bench.telemetry.config import PublishOptions, TelemetryConfig
from bench.telemetry.encoding import (
    BUS_LOAD_SCHEMA,
    CAN_FRAME_SCHEMA,
    Field,
    StreamSchema,
    encode_batch,
    encode_records,
)
from bench.telemetry.publisher import Publisher
from protocols import cob

log = logging.getLogger(__name__)

#: ``bus/frames`` as the tap records it: the CAN frame record (same name, so the
#: ``.mcap`` plugin and replay read it) plus the frame's own times.
TAP_FRAME_SCHEMA = StreamSchema.build(CAN_FRAME_SCHEMA.name, (
    *CAN_FRAME_SCHEMA.fields[2:],
    Field("rx_time_s", "float64",
          doc="the interface's timestamp of the frame (Unix s; SocketCAN: kernel receive time)"),
    Field("wire_s", "float64", doc="time the frame occupied the bus (s)"),
))


@dataclass
class TapStats:
    """What a tap saw."""

    frames: int = 0
    syncs: int = 0
    error_frames: int = 0
    first_rx_time_s: float | None = None
    last_rx_time_s: float | None = None

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready form."""
        return dict(self.__dict__)


class BusTap:
    """Records every frame of ``bus`` into ``bus/frames`` and ``bus/load``.

    Parameters
    ----------
    bus : a bus opened for this tap alone (it only receives; :meth:`stop` does
        not shut it down)
    publisher : where to publish (the tap's thread submits to it)
    ts_s : cycle time (s), the simulated time between SYNCs
    bitrate, data_bitrate : nominal and CAN FD data-phase bit rates (bit/s), for
        the wire time of each frame
    sync_id : COB-ID of SYNC
    batch_cycles : cycles per put (default: the publisher's)
    """

    def __init__(self, bus: can.BusABC, publisher: Publisher, ts_s: float, bitrate: int,
                 data_bitrate: int, sync_id: int = cob.SYNC_ID,
                 batch_cycles: int | None = None) -> None:
        if ts_s <= 0:
            raise ValueError(f"cycle time must be positive, not {ts_s}")
        self.bus = bus
        self.stats = TapStats()
        self._pub = publisher
        self._frames_stream = publisher.stream("bus", "frames")
        self._load_stream = publisher.stream("bus", "load")
        self._ts_s = ts_s
        self._bitrate, self._data_bitrate = bitrate, data_bitrate
        self._sync_id = sync_id
        self._batch = batch_cycles or publisher.options.batch_cycles
        self._cycle = 0
        self._offset_s = 0.0  # wire time of the current cycle's frames so far
        self._cycle_bits = 0
        self._cycle_frames = 0
        self._rows: list[tuple[Any, ...]] = []
        self._loads: list[tuple[int, int, int, float]] = []
        self._wire_cache: dict[tuple[int, int, int, bytes], tuple[int, float]] = {}
        self._stop = threading.Event()
        self._quiet_s = 0.2
        self._drain_until = math.inf
        self._thread = threading.Thread(target=self._run, name="bus-tap", daemon=True)
        self.error: str | None = None

    def start(self) -> BusTap:
        """Start receiving (returns self)."""
        self._thread.start()
        return self

    def stop(self, quiet_s: float = 0.2, max_drain_s: float = 2.0,
             timeout_s: float = 30.0) -> TapStats:
        """Receive until the bus has been quiet for ``quiet_s`` (at most ``max_drain_s``:
        a node still talking does not hold the tap), then publish the rest.

        The publisher is not closed: close it after (it ends the streams).
        """
        self._quiet_s = quiet_s
        self._drain_until = time.monotonic() + max_drain_s
        self._stop.set()
        self._thread.join(timeout_s)
        if self._thread.is_alive():
            self.error = f"bus tap did not stop within {timeout_s:g} s"
        return self.stats

    # -- tap thread ------------------------------------------------------------------------
    def _run(self) -> None:
        last = time.monotonic()
        try:
            while True:
                msg = self.bus.recv(0.05)
                now = time.monotonic()
                if msg is not None:
                    self._on_frame(msg)
                    last = now
                if self._stop.is_set() and (now - last >= self._quiet_s
                                            or now >= self._drain_until):
                    break
        except (can.CanError, OSError) as err:
            self.error = f"bus tap lost the bus: {err}"
            log.error("%s", self.error)
        self._close_cycle()
        self._handoff()

    def _wire(self, msg: can.Message, data: bytes) -> tuple[int, float]:
        key = (msg.arbitration_id, (msg.is_extended_id << 3) | (msg.is_remote_frame << 2)
               | (msg.is_fd << 1) | msg.bitrate_switch, msg.dlc, data)
        hit = self._wire_cache.get(key)
        if hit is None:
            bits = frame_bits(msg.arbitration_id, data, extended=msg.is_extended_id,
                              remote=msg.is_remote_frame, fd=msg.is_fd,
                              brs=msg.bitrate_switch, dlc=msg.dlc if msg.is_remote_frame
                              else None)
            hit = (bits.bits, bits.duration_s(self._bitrate,
                                              self._data_bitrate if msg.is_fd else None))
            if len(self._wire_cache) > 4096:
                self._wire_cache.clear()
            self._wire_cache[key] = hit
        return hit

    def _on_frame(self, msg: can.Message) -> None:
        st = self.stats
        data = bytes(msg.data[:64]) if not msg.is_remote_frame else b""
        if msg.is_error_frame:
            bits, wire_s = 0, 0.0
            st.error_frames += 1
        else:
            bits, wire_s = self._wire(msg, data)
        if (msg.arbitration_id == self._sync_id and not msg.is_extended_id
                and not msg.is_remote_frame and not msg.is_error_frame):
            self._close_cycle()
            self._cycle = st.syncs = st.syncs + 1
            self._offset_s = 0.0
            if len(self._loads) >= self._batch:
                self._handoff()
        t = self._cycle * self._ts_s + self._offset_s
        self._offset_s += wire_s
        self._cycle_bits += bits
        self._cycle_frames += 1
        st.frames += 1
        rx = float(msg.timestamp)
        if st.first_rx_time_s is None:
            st.first_rx_time_s = rx
        st.last_rx_time_s = rx
        self._rows.append((t, self._cycle, msg.arbitration_id, msg.dlc, msg.is_extended_id,
                           msg.is_remote_frame, msg.is_error_frame, msg.is_fd,
                           msg.bitrate_switch, msg.error_state_indicator,
                           data.ljust(64, b"\0"), rx, wire_s))

    def _close_cycle(self) -> None:
        """The load sample of the cycle that ends now (each cycle once, frames or not)."""
        self._loads.append((self._cycle, self._cycle_frames, self._cycle_bits, self._offset_s))
        self._cycle_frames = self._cycle_bits = 0

    def _handoff(self) -> None:
        rows, loads = self._rows, self._loads
        self._rows, self._loads = [], []
        fs, ls = self._frames_stream, self._load_stream
        first_frame, first_cycle = fs.published, ls.published
        fs.published += len(rows)
        ls.published += len(loads)
        if rows or loads:
            self._pub.submit(partial(self._send, rows, first_frame, loads, first_cycle),
                             (fs, len(rows)), (ls, len(loads)))

    def _send(self, rows: list[tuple[Any, ...]], first_frame: int,
              loads: list[tuple[int, int, int, float]], first_cycle: int) -> None:
        n = len(rows)
        if n:
            (t, cycle, ids, dlc, ext, rtr, err, fd, brs, esi, data, rx,
             wire) = zip(*rows, strict=True)
            cols: dict[str, Any] = {
                "cycle": cycle, "id": ids, "dlc": dlc, "is_rx": True, "is_extended_id": ext,
                "is_remote_frame": rtr, "is_error_frame": err, "is_fd": fd,
                "bitrate_switch": brs, "error_state_indicator": esi,
                "data": np.frombuffer(b"".join(data), dtype=np.uint8).reshape(n, 64),
                "rx_time_s": rx, "wire_s": wire}
            records = encode_records(TAP_FRAME_SCHEMA, first_frame, t, cols)
            self._frames_stream.put(encode_batch(TAP_FRAME_SCHEMA, first_frame, n, records))
        m = len(loads)
        if m:
            cyc, frames, bits, busy = (np.asarray(c) for c in zip(*loads, strict=True))
            ts = self._ts_s
            load_cols = {"cycle": cyc, "frames": frames, "bits": bits, "busy_s": busy,
                         "load": busy / ts}
            records = encode_records(BUS_LOAD_SCHEMA, first_cycle, cyc * ts, load_cols)
            self._load_stream.put(encode_batch(BUS_LOAD_SCHEMA, first_cycle, m, records))


class RunTap:
    """A tap with a bus and a publisher of its own, as ``hilbench run`` uses it.

    Parameters
    ----------
    bus_config : the run's bus (:class:`bench.config.BusConfig`)
    net, options : the telemetry network and publishing options of the run
    ts_s : cycle time (s)

    Raises
    ------
    BusError
        If the bus cannot be opened.
    TelemetryError
        If the Zenoh session cannot be opened.
    """

    def __init__(self, bus_config: Any, net: TelemetryConfig, options: PublishOptions,
                 ts_s: float) -> None:
        self.bus = bus_config.open()
        try:
            self.publisher = Publisher(net, options)
        except BaseException:
            self.bus.shutdown()
            raise
        self.tap = BusTap(self.bus, self.publisher, ts_s, bus_config.bitrate,
                          bus_config.data_bitrate).start()
        self._closed = False

    def close(self) -> TapStats:
        """Take the last frames, end the streams, release the bus (once)."""
        if self._closed:
            return self.tap.stats
        self._closed = True
        try:
            stats = self.tap.stop()
            self.publisher.close()
        finally:
            self.bus.shutdown()
        return stats
