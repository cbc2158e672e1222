"""Bus faults of a schedule as embedded-bus fault rules and events.

The broker counts SYNC frames as it transmits them; a window of cycles is a
window of that count, so bus faults fall on the same cycles as the drive's
and the master's. All bus faults of a run share the broker's one generator,
seeded with the first bus fault's ``seed`` (else the run's): the same
schedule and frames give the same hits.

On SocketCAN (vcan or a real interface) none of this is available: vcan has
no bus to fault, and the kernel lets a process only send (a babbling node is
``cangen``), not drop, delay or corrupt another node's frames; error frames
and bus-off come from a real controller (``ip link set can0 type can
restart-ms``) or a fault insertion unit. ``hilbench run`` refuses bus faults
on any interface but the embedded bus (exit code 2).
"""

from __future__ import annotations

from bench.embedded_bus.faults import FaultConfig, FaultEvent, FaultRule
from bench.faults.spec import BUS, FaultSpec


def has_bus_faults(specs: tuple[FaultSpec, ...]) -> bool:
    """Whether any fault acts on the bus."""
    return any(s.side == BUS for s in specs)


def fault_config(specs: tuple[FaultSpec, ...], ts_s: float, seed: int,
                 pids: dict[str, int]) -> FaultConfig:
    """The broker's rules and events for the bus faults of ``specs``.

    ``pids`` maps ``drive`` and ``master`` to the pid of their bus client (for
    bus-off).
    """
    rules: list[FaultRule] = []
    events: list[FaultEvent] = []
    bus = [s for s in specs if s.side == BUS]
    for spec in bus:
        w = spec.window(ts_s, seed)
        start, length, every = w.start, w.length, w.every
        params = spec.params
        if spec.kind in ("drop", "delay", "corrupt", "error"):
            rules.append(FaultRule(cob_id=params["cob"], action=spec.kind,  # type: ignore[arg-type]
                                   probability=w.p, delay_frames=params.get("frames", 1),
                                   bit=params.get("bit"), start_sync=start,
                                   length_syncs=length, every_syncs=every))
        elif spec.kind == "burst":
            rules.append(FaultRule(cob_id=0, action="error", probability=w.p, any_id=True,
                                   start_sync=start, length_syncs=length, every_syncs=every))
        elif spec.kind == "busoff":
            events.append(FaultEvent("bus_off", node=pids[params.get("node", "drive")],
                                     start_sync=start, length_syncs=length, every_syncs=every))
        elif spec.kind == "babble":
            events.append(FaultEvent("babble", cob_id=params.get("cob", 0x001),
                                     count=params.get("rate", 8), start_sync=start,
                                     length_syncs=length, every_syncs=every))
    first_seed = next((s.seed for s in bus if s.seed is not None), seed)
    return FaultConfig(tuple(rules), first_seed, tuple(events))
