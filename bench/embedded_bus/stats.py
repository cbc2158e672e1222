"""Bus statistics as the broker reports them.

The broker counts every frame it puts on the bus (after faults), with its
wire length from :func:`bench.embedded_bus.wire.frame_bits`. Cycles are
delimited by SYNC frames: cycle *k* holds SYNC number *k* and every frame up
to, not including, SYNC *k + 1*; frames before the first SYNC are counted
apart (``pre_sync``). The load of a cycle is its wire time over the cycle
time, ``load = bits / (bitrate * Ts)`` for classical CAN; a cycle whose load
exceeds 1 did not fit into Ts on a real bus.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
import numpy.typing as npt


@dataclass(frozen=True)
class CycleStats:
    """Frames and bus time of one cycle (or of the frames before the first SYNC).

    Attributes
    ----------
    frames : int
        Frames transmitted, error frames included.
    bits : int
        Bit times, both phases, stuff bits and interframe space included.
    wire_time_s : float
        Time the bus was busy (s).
    """

    frames: int
    bits: int
    wire_time_s: float


@dataclass(frozen=True)
class IdStats:
    """Traffic of one COB-ID.

    Attributes
    ----------
    frames : int
        Frames transmitted with this identifier.
    bits : int
        Their bit times, both phases.
    wire_time_s : float
        Their bus time (s).
    """

    frames: int
    bits: int
    wire_time_s: float


@dataclass(frozen=True)
class ClientInfo:
    """A bus client connected to the broker."""

    client_id: int
    name: str
    pid: int
    fd: bool
    bus_off: bool
    queued_bytes: int
    """Bytes waiting for it: its socket queue, or on the ring how far it lags."""
    data_path: str = "socket"
    """``"ring"`` or ``"socket"``: how its frames travel."""


@dataclass(frozen=True, eq=False)
class BusStats:
    """A snapshot of the broker's counters.

    Attributes
    ----------
    channel : str
        Channel name.
    bitrate, data_bitrate : int
        Nominal and data-phase bit rates (bit/s).
    stuffing : str
        ``"exact"`` or ``"worst"``: how stuff bits were counted.
    frames, bits : int
        Totals since start or the last reset, error frames included.
    wire_time_s : float
        Total bus time (s).
    error_frames : int
        Error frames among ``frames``.
    faults : dict of str to int
        Frames hit by each fault action.
    per_id : dict of (int, bool) to IdStats
        Keyed by (COB-ID, extended).
    pre_sync : CycleStats
        Frames before the first SYNC.
    first_cycle : int
        Index of the first cycle in the arrays below (older cycles were
        requested away with ``since_cycle`` or dropped from the broker's
        bounded history).
    cycle_frames, cycle_bits : numpy.ndarray of int64
        Per completed cycle: frames and bit times.
    cycle_wire_time_s : numpy.ndarray of float64
        Per completed cycle: bus time (s).
    current : CycleStats or None
        The cycle still open (after the last SYNC).
    clients : tuple of ClientInfo
        Connected bus clients.
    reads : int
        Batches the broker read from senders (``frames / reads`` tells how
        well sends were batched).
    data_path : str
        The broker's data path: ``"socket"`` or ``"ring"``.
    ring_bad_records : int
        Records of the ring the broker found malformed and skipped.
    """

    channel: str
    bitrate: int
    data_bitrate: int
    stuffing: str
    frames: int
    bits: int
    wire_time_s: float
    error_frames: int
    faults: dict[str, int]
    per_id: dict[tuple[int, bool], IdStats]
    pre_sync: CycleStats
    first_cycle: int
    cycle_frames: npt.NDArray[np.int64]
    cycle_bits: npt.NDArray[np.int64]
    cycle_wire_time_s: npt.NDArray[np.float64]
    current: CycleStats | None
    clients: tuple[ClientInfo, ...]
    reads: int = 0
    data_path: str = "socket"
    ring_bad_records: int = 0

    @property
    def cycles(self) -> list[tuple[int, int]]:
        """Completed cycles as (frames, bits), starting at :attr:`first_cycle`."""
        return list(zip(self.cycle_frames.tolist(), self.cycle_bits.tolist(), strict=True))

    def load(self, ts_s: float) -> npt.NDArray[np.float64]:
        """Bus load of each completed cycle.

        Parameters
        ----------
        ts_s : float
            Cycle time Ts (s), e.g. 250e-6.

        Returns
        -------
        numpy.ndarray
            Wire time over Ts per cycle (1 = bus fully busy).
        """
        return self.cycle_wire_time_s / ts_s

    def overruns(self, ts_s: float) -> list[int]:
        """Indices of the cycles whose frames do not fit into ``ts_s`` seconds."""
        late = np.flatnonzero(self.cycle_wire_time_s > ts_s)
        return (late + self.first_cycle).tolist()

    @classmethod
    def decode(cls, reply: dict[str, Any], payload: bytes) -> BusStats:
        """Build from the broker's ``stats`` reply and its binary payload.

        The payload is little-endian uint64 triplets (frames, nominal bits,
        data-phase bits), one per completed cycle.
        """
        bitrate = int(reply["bitrate"])
        data_bitrate = int(reply["data_bitrate"])
        cyc = np.frombuffer(payload, dtype="<u8").reshape(-1, 3).astype(np.int64)

        def wire(nominal: int, data: int) -> float:
            return nominal / bitrate + data / data_bitrate

        def cycle(obj: list[int]) -> CycleStats:
            return CycleStats(obj[0], obj[1] + obj[2], wire(obj[1], obj[2]))

        per_id = {
            (int(e[0]), bool(e[1])): IdStats(int(e[2]), int(e[3] + e[4]), wire(e[3], e[4]))
            for e in reply["per_id"]
        }
        nominal = sum(e[3] for e in reply["per_id"]) + reply["error_bits"]
        data = sum(e[4] for e in reply["per_id"])
        return cls(
            channel=reply["channel"],
            bitrate=bitrate,
            data_bitrate=data_bitrate,
            stuffing=reply["stuffing"],
            frames=sum(e[2] for e in reply["per_id"]) + reply["error_frames"],
            bits=nominal + data,
            wire_time_s=wire(nominal, data),
            error_frames=int(reply["error_frames"]),
            faults={str(k): int(v) for k, v in reply["faults"].items()},
            per_id=per_id,
            pre_sync=cycle(reply["pre_sync"]),
            first_cycle=int(reply["first_cycle"]),
            cycle_frames=cyc[:, 0].copy(),
            cycle_bits=cyc[:, 1] + cyc[:, 2],
            cycle_wire_time_s=cyc[:, 1] / bitrate + cyc[:, 2] / data_bitrate,
            current=None if reply["current"] is None else cycle(reply["current"]),
            clients=tuple(ClientInfo(**c) for c in reply["clients"]),
            reads=int(reply.get("reads", 0)),
            data_path=str(reply.get("data_path", "socket")),
            ring_bad_records=int(reply.get("ring_bad_records", 0)),
        )
