#!/usr/bin/env python3
"""A CANopen device built on the ``durand`` responder library, on python-can.

It imports nothing from hilbench. durand makes the whole device itself:
its ``MinimalNode`` (one SDO server, four RPDOs and four TPDOs) brings the
communication objects with their services (NMT slave with boot-up, SYNC
consumer, PDOs, heartbeat producer per 0x1017, EMCY producer, SDO with
segmented and block transfers), and exports the device's EDS (object 0x1021).
durand has no EDS importer, so the application objects come from the
manufacturer and profile sections (0x2000-0x9FFF) of an EDS (default: the
loopback I/O device of ``io_device.eds``), read here with configparser, and
the identity (0x1000, 0x1008-0x100A, 0x1018) from its values; the EDS the
suite judges the device by is the one durand writes for it (``--write-eds``).

Nothing else is added: what durand does with NMT resets, SDO aborts, PDO
rules and EMCY is durand's, which is what the conformance suite judges.
Runs until SIGTERM / SIGINT, or until its parent process is gone (it polls
the parent's pid, so it never outlives the program that started it)::

    python tests/responders/durand_node.py --interface socketcan --channel vcan0 \\
        --node 6 --write-eds /tmp/durand.eds
"""

from __future__ import annotations

import argparse
import asyncio
import configparser
import contextlib
import os
import signal
import sys
from importlib import metadata
from pathlib import Path
from typing import Any

import can
import durand
from durand import Array, CANBusNetwork, DatatypeEnum, MinimalNode, Record, Variable
from durand.scheduler import AsyncScheduler

EDS = Path(__file__).with_name("io_device.eds")
INTEGER_TYPES = {0x1, 0x2, 0x3, 0x4, 0x5, 0x6, 0x7, 0x15, 0x1B}
VARIABLE_SIZE = {0x9, 0xA, 0xF}
ACCESS = {"ro": "ro", "rw": "rw", "wo": "wo", "const": "const", "rww": "rw", "rwr": "rw"}


def _number(text: str, node_id: int) -> int:
    text = text.strip().replace("$NODEID", str(node_id))
    return sum(int(part, 0) for part in text.split("+"))


def _value(section: configparser.SectionProxy, node_id: int) -> int | bytes:
    data_type = _number(section["DataType"], node_id)
    raw = section.get("DefaultValue", "")
    if data_type in (DatatypeEnum.VISIBLE_STRING, DatatypeEnum.OCTET_STRING,
                     DatatypeEnum.DOMAIN):
        return raw.encode()
    return _number(raw or "0", node_id)


def _variable(section: configparser.SectionProxy, node_id: int) -> Variable:
    data_type = DatatypeEnum(_number(section["DataType"], node_id))
    kw = {}
    for key, field in (("LowLimit", "minimum"), ("HighLimit", "maximum")):
        if section.get(key):
            kw[field] = _number(section[key], node_id)
    return Variable(data_type, ACCESS[section["AccessType"].lower()],
                    _value(section, node_id), name=section.get("ParameterName"), **kw)


class LoopNetwork(CANBusNetwork):
    """durand's python-can network, its callbacks run in the event loop's thread.

    The frames come from python-can's notifier thread (as with ``loop=None``)
    and each subscription's callback is handed to ``loop``, where durand's
    timers (``AsyncScheduler``) run too: all of durand runs in one thread.

    durand narrows the bus's CAN filters to its subscriptions at every change
    (``set_filters``); here the listener picks its own frames instead. On an
    NMT reset durand sends its boot-up, then drops and re-adds its SDO
    subscription: with filters each change is a request to the bus (a broker
    round trip on the embedded bus), and an SDO request that follows the
    boot-up at once can land in the gap and go unanswered. That race is
    durand's, but its outcome depends on the load of the machine, so it is
    kept out of the verdicts (docs/conformance.md, "Independent devices").
    """

    def __init__(self, bus: can.BusABC, loop: asyncio.AbstractEventLoop) -> None:
        self._target = loop
        super().__init__(bus)

    def add_subscription(self, cob_id: int, callback: Any) -> None:
        def in_loop(can_id: int, data: bytes, callback: Any = callback) -> None:
            self._target.call_soon_threadsafe(callback, can_id, bytes(data))
        super().add_subscription(cob_id, in_loop)

    def _update_filters(self) -> None:
        pass  # software filtering: durand's listener dispatches by subscription


def load_application(node: MinimalNode, eds: Path) -> None:
    """Add the EDS's objects 0x2000-0x9FFF to durand's dictionary, and take its
    identity values (device type, names, 0x1018)."""
    cp = configparser.ConfigParser(interpolation=None, strict=False)
    cp.optionxform = str  # type: ignore[assignment,method-assign]
    cp.read(eds, encoding="utf-8")
    od, node_id = node.object_dictionary, node.node_id
    for name in cp.sections():
        if len(name) != 4:
            continue
        try:
            index = int(name, 16)
        except ValueError:
            continue
        section = cp[name]
        kind = _number(section.get("ObjectType", "0x7"), node_id)
        if index in (0x1000, 0x1008, 0x1009, 0x100A):
            od.write(index, 0, _value(section, node_id))
        elif index == 0x1018:
            for sub in range(1, 5):
                if cp.has_section(f"1018sub{sub}"):
                    od.write(0x1018, sub, _value(cp[f"1018sub{sub}"], node_id))
        elif not 0x2000 <= index <= 0x9FFF:
            continue
        elif kind == 0x7:
            od[index] = _variable(section, node_id)
        else:
            prefix = f"{name.upper()}SUB"
            subs = sorted(n for n in (int(s[len(prefix):], 16) for s in cp.sections()
                                      if s.upper().startswith(prefix)) if n)
            if kind == 0x8:  # ARRAY: one variable for every sub-index
                od[index] = Array(_variable(cp[f"{name}sub{subs[0]:X}"], node_id),
                                  length=len(subs), name=section.get("ParameterName"))
            else:
                record = Record(name=section.get("ParameterName"))
                for sub in subs:
                    record[sub] = _variable(cp[f"{name}sub{sub:X}"], node_id)
                od[index] = record


def corrected_eds(text: str) -> str:
    """durand's EDS export with its CiA 306 defects put right, one by one:

    - ARRAY and RECORD swapped in ObjectType (a ``Record`` is written as 0x8,
      an ``Array`` as 0x9; CiA 306: 0x8 ARRAY, 0x9 RECORD);
    - float defaults of integer entries (``DefaultValue=0.0`` for the
      UNSIGNED16 0x1015, from its inhibit time in seconds);
    - ``PDOMapping=1`` on every object from 0x2000 on, strings and domains
      included (they cannot be mapped).
    """
    out: list[str] = []
    section: list[str] = []

    def flush() -> None:
        fields = dict(line.split("=", 1) for line in section if "=" in line)
        data_type = int(fields.get("DataType", "0"), 0)
        for line in section:
            key, _, value = line.partition("=")
            if key == "ObjectType" and "SubNumber" in fields and value in ("0x8", "0x9"):
                line = f"ObjectType={'0x9' if value == '0x8' else '0x8'}"
            elif key == "DefaultValue" and data_type in INTEGER_TYPES and "." in value:
                line = f"DefaultValue={int(float(value))}"
            elif key == "PDOMapping" and data_type in VARIABLE_SIZE:
                line = "PDOMapping=0"
            out.append(line)
        section.clear()

    for line in text.splitlines():
        if line.startswith("["):
            flush()
        section.append(line)
    flush()
    return "\n".join(out) + "\n"


def main(argv: list[str] | None = None) -> int:
    env = os.environ.get
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--interface", default=env("HILBENCH_CAN_INTERFACE", "socketcan"))
    p.add_argument("--channel", default=env("HILBENCH_CAN_CHANNEL", "vcan0"))
    p.add_argument("--bitrate", type=int, default=int(env("HILBENCH_CAN_BITRATE", "1000000")))
    p.add_argument("--node", type=int, default=6, help="node id (default: %(default)s)")
    p.add_argument("--eds", type=Path, default=EDS,
                   help="EDS with the application objects (default: io_device.eds)")
    p.add_argument("--write-eds", type=Path,
                   help="write the device's EDS, as durand exports it, here")
    p.add_argument("--fix-eds", action="store_true",
                   help="with --write-eds: correct the export's CiA 306 defects first")
    p.add_argument("--parent-pid", type=int, default=os.getppid(),
                   help="exit when this process is gone (default: the parent)")
    args = p.parse_args(argv)
    if not 1 <= args.node <= 127:
        p.error(f"node id {args.node} outside 1..127")
    if not args.eds.is_file():
        p.error(f"no EDS at {args.eds}")

    loop = asyncio.new_event_loop()
    asyncio.set_event_loop(loop)
    durand.set_scheduler(AsyncScheduler(loop))
    bus = can.Bus(interface=args.interface, channel=args.channel, bitrate=args.bitrate)
    stop = asyncio.Event()
    for sig in (signal.SIGTERM, signal.SIGINT):
        loop.add_signal_handler(sig, stop.set)

    async def run() -> None:
        network = LoopNetwork(bus, loop)
        try:
            node = MinimalNode(network, args.node)
            load_application(node, args.eds)
            if args.write_eds is not None:
                tmp = args.write_eds.with_name(args.write_eds.name + ".tmp")
                text = node.eds.content
                tmp.write_text(corrected_eds(text) if args.fix_eds else text)
                tmp.replace(args.write_eds)
            print(f"durand {metadata.version('durand')}: node {args.node} on "
                  f"{args.interface}:{args.channel}", file=sys.stderr, flush=True)
            while not stop.is_set() and os.getppid() == args.parent_pid:
                with contextlib.suppress(TimeoutError):
                    await asyncio.wait_for(stop.wait(), 0.2)
        finally:
            network.stop()

    try:
        loop.run_until_complete(run())
    finally:
        bus.shutdown()
        loop.close()
    return 0


if __name__ == "__main__":
    sys.exit(main())
