"""The embedded bus: a CAN bus between local processes, with a bus model.

A python-can interface (``interface="hilbench"``) for machines without kernel
CAN: no vcan, no root. Frames go from process to process reliably and in
order, and the bus itself is modelled -- wire time with bit stuffing,
arbitration by identifier, load per SYNC cycle, injected faults.

Design
------
One **broker** process per channel is the bus. Each bus object holds one
AF_UNIX stream connection to it and exchanges fixed-size 80-byte records
(:mod:`.framing`). The broker puts the frames of all senders into one total
order and writes that sequence to every receiver, so all nodes see the same
bus, as on real CAN. Frames that several senders have pending at the same
time are merged by arbitration (lowest identifier first, each sender's own
frames in their order: a TX FIFO per node). Wire bits are counted after the
frames have been delivered, off the latency path (:mod:`.broker`,
:mod:`.wire`, :mod:`.stats`). Faults -- drop, delay, corrupt, error frames,
bus-off -- are applied there too (:mod:`.faults`).

Why a broker and not peers that deliver to each other directly: CAN is a
shared medium with one order of frames. Peers writing to each other would
either let receivers see different interleavings of different senders, or
need a shared lock and sequence numbers -- as many system calls as the broker
hop they save, and fragile when a peer dies mid-write. The broker costs one
extra process wake-up per direction (measured in
``benchmarks/bench_bus_pingpong.py``).

The ring data path (opt-in: ``BrokerConfig(data_path="ring")``,
``python -m bench.embedded_bus --data-path ring`` or
``$HILBENCH_BUS_PATH=ring``): the broker creates ``<channel>.ring`` (mode
0600) in the bus directory, a ring of the same 80-byte records that every
client maps (:mod:`.ring`). A sender takes the ring's ``flock`` (a system
call, no wake-up), writes all its records, advances the write index, and
wakes -- one datagram each -- the readers that sleep; the lock order is the
bus order, so every reader sees the same sequence and per-sender order holds.
Readers take the records themselves, check each (a bad one is skipped and
counted), apply their filters and skip their own frames: one wake-up per
cycle per process, the broker off the frames' path. The broker stays the
bus's owner: it reads the ring behind the readers (every 20 ms, or when it
lags by a quarter of the ring) for wire time, load per SYNC cycle, per-id
statistics and the tap; it serves clients of the socket protocol (it writes
their frames into the ring and forwards the ring's to them, at once); while
fault rules or events are set it raises a flag in the ring's header and the
clients send through its socket instead (it applies the faults and writes
the result into the ring; a client goes direct again only once the broker
has taken all it sent, so per-sender order holds across the switch). Bus-off
is a flag in the client's slot. Arbitration of frames pending at the same
time happens only with the broker in the path; on the ring, who takes the
lock first goes first. A sender that would overwrite the slowest live
reader's unread records waits (the bound is the ring's capacity,
``ring_records``, at most ``max_queue_bytes``); a reader that died is dropped
from the accounting when its socket to the broker closes. Buses take the ring
whenever their broker has one, unless opened with ``data_path="socket"``.
The ring's hot operations (publish a batch under the lock and wake the
sleepers, take the new records with their checks, the filters and the
``can.Message`` objects, the last look before sleeping and the wait) run in a
small C extension, ``_ringcore`` (built by the install, same layout); without
it, or with ``$HILBENCH_RING_CORE=python``, in Python (:mod:`.ring`).

Never losing a frame: a receiver that stops reading (even SIGSTOP) gets its
frames queued in the broker and delivered in order later; the other
receivers go on at full speed, since real CAN has no per-receiver flow
control either. Only beyond a large per-receiver bound (64 MiB) does the
broker apply back-pressure to all senders, to protect memory -- it never
drops (see :mod:`.broker`).

Started on demand: the first bus of a channel starts a detached broker if
none is listening (an exclusive ``flock`` elects one when several start at
once); it exits a while (``broker_idle_s``) after its last client left.
Orchestrators that want to own the bus use :class:`BrokerProcess`, the
command line is ``python -m bench.embedded_bus --help``. Sockets live in
``$HILBENCH_BUS_DIR`` or ``$XDG_RUNTIME_DIR/hilbench`` or
``/tmp/hilbench-<uid>`` as ``<channel>.sock``, mode 0600, in a directory
that must be the user's and not writable by others; a client that breaks the
protocol is disconnected alone (see ``docs/embedded-bus-security.md``).

Usage
-----
Open a bus (any process; the broker starts on demand)::

    bus = can.Bus(interface="hilbench", channel="hb0", bitrate=1_000_000)
    bus = can.Bus(interface="hilbench", channel="hb0", fd=True, data_bitrate=4_000_000)

Own the broker instead (an orchestrator; no idle exit)::

    with BrokerProcess(BrokerConfig(channel="hb0", bitrate=1_000_000)) as broker:
        ...                       # start drive and controller processes
        stats = broker.stats()    # or bus_stats("hb0") from any process

Statistics (:class:`BusStats`): ``stats.cycles`` = [(frames, bits), ...]
per SYNC cycle, ``stats.load(250e-6)`` per cycle, ``stats.overruns(250e-6)``
= cycles whose frames do not fit into Ts, ``stats.per_id[(0x181, False)]``,
totals ``stats.frames`` / ``stats.bits``.

Faults (:mod:`.faults`), at start (``BrokerConfig(faults=...)``,
``--faults FILE``) or at any time::

    set_faults("hb0", FaultConfig((FaultRule(0x201, "drop", probability=0.01),
                                   FaultRule(0x181, "delay", delay_frames=2)), seed=1))
    inject_error_frame("hb0")
    bus_off("hb0", node="drive1", duration_s=0.01)   # node = node_name, client id or pid

The wire model on its own: ``frame_bits(0x181, data).bits`` (:mod:`.wire`).
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from .broker import Broker, BrokerConfig, BrokerRunningError
    from .control import (
        BrokerProcess,
        bus_off,
        bus_on,
        bus_stats,
        ensure_broker,
        get_faults,
        inject_error_frame,
        ping,
        reset_stats,
        set_faults,
        stop_broker,
    )
    from .faults import FaultConfig, FaultRule
    from .interface import (
        BusOffError,
        EmbeddedBus,
        EmbeddedBusError,
        EmbeddedBusInitError,
        EmbeddedBusTimeoutError,
    )
    from .stats import BusStats, ClientInfo, CycleStats, IdStats
    from .wire import FrameBits, error_frame_bits, frame_bits

# Imported on first use, so that the broker process (``python -m
# bench.embedded_bus``) loads neither python-can nor numpy.
_WHERE = {
    ".broker": ("Broker", "BrokerConfig", "BrokerRunningError"),
    ".control": (
        "BrokerProcess",
        "bus_off",
        "bus_on",
        "bus_stats",
        "ensure_broker",
        "get_faults",
        "inject_error_frame",
        "ping",
        "reset_stats",
        "set_faults",
        "stop_broker",
    ),
    ".faults": ("FaultConfig", "FaultRule"),
    ".interface": (
        "BusOffError",
        "EmbeddedBus",
        "EmbeddedBusError",
        "EmbeddedBusInitError",
        "EmbeddedBusTimeoutError",
    ),
    ".stats": ("BusStats", "ClientInfo", "CycleStats", "IdStats"),
    ".wire": ("FrameBits", "error_frame_bits", "frame_bits"),
}
_MODULE_OF = {name: module for module, names in _WHERE.items() for name in names}

__all__ = [
    "Broker",
    "BrokerConfig",
    "BrokerProcess",
    "BrokerRunningError",
    "BusOffError",
    "BusStats",
    "ClientInfo",
    "CycleStats",
    "EmbeddedBus",
    "EmbeddedBusError",
    "EmbeddedBusInitError",
    "EmbeddedBusTimeoutError",
    "FaultConfig",
    "FaultRule",
    "FrameBits",
    "IdStats",
    "bus_off",
    "bus_on",
    "bus_stats",
    "ensure_broker",
    "error_frame_bits",
    "frame_bits",
    "get_faults",
    "inject_error_frame",
    "ping",
    "reset_stats",
    "set_faults",
    "stop_broker",
]
assert sorted(_MODULE_OF) == __all__


def __getattr__(name: str) -> Any:
    module = _MODULE_OF.get(name)
    if module is None:
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    value = getattr(importlib.import_module(module, __name__), name)
    globals()[name] = value
    return value


def __dir__() -> list[str]:
    return sorted([*globals(), *__all__])
