"""The two-link arm's CANopen master: nodes 1 and 2, one MIMO law, lockstep or real time.

``python -m bench.controller.two_link``. Knows only the wire and the EDS:
NMT reset and boot-up of both nodes, the voltage mode (0x6060 = -1) by SDO,
the CiA 402 enable through RPDO1's controlword, then per cycle RPDO1 of both
nodes (controlword + command voltage in 10 mV), one SYNC, and both nodes'
TPDO1 (motor and joint encoder) and, when due, TPDO2 (statusword + 0x6077).
The law sees the joint encoders (2^20 counts/rev) and gives the voltages;
the reference's time starts at the first cycle both nodes are OPERATION
ENABLED.

In real time (``--clock realtime``) SYNC k leaves at ``t0 + k Ts`` on the wall
clock and cycle k ends at the instant of SYNC k+1, as for the single axis
(:mod:`bench.controller.master`): the TPDOs of a SYNC are those that arrive
before the next SYNC is due; a cycle in which not all the due TPDOs of both
nodes came is late (``late_cycles``); frames still queued when the next SYNC
is due are dropped and counted (``stale_frames``, a FAULT in a late
statusword is still taken); a cycle without both joints' encoder counts holds
the last commands (``held_cycles``): the law is not stepped on an old sample
and no RPDO is sent, so the drives keep the voltages they latched and count a
missing RPDO. The enable sequence waits for each SYNC's TPDOs, as in lockstep.

Exit codes: 0 done; 1 a node faulted or stopped answering; 2 bad arguments;
5 the record could not be written.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import can
import numpy as np

from bench.atomic import write_whole
from bench.commands._args import Parser, number
from bench.config import add_bus_arguments, bus_config_from_args
from bench.controller.master import ProcessData, _enable_step, load_process_data
from bench.controller.mimo import MIMO_LAWS, MimoLaw, MimoSpec, build_mimo
from bench.rtsched import DEFAULT_SPIN_S
from bench.telemetry.config import (
    add_publish_arguments,
    publish_options_from_args,
    telemetry_from_args,
)
from bench.telemetry.publisher import Publisher
from bench.telemetry.sources import two_link_controller_tap
from bench.two_link_reference import (
    REFERENCES,
    JointReference,
    counts_to_rad,
    joint_reference,
    volts_to_command,
)
from protocols import cia402, cob, emcy, nmt, sdo
from protocols.cia402 import State
from protocols.errors import ConfigError, DriveError, DriveTimeoutError, HilBenchError
from protocols.nmt import NmtCommand, NmtState

log = logging.getLogger(__name__)

NODES = (1, 2)


@dataclass
class TwoLinkRecord:
    """What the master saw and sent, per cycle of the law (one list per field)."""

    time_s: list[float] = field(default_factory=list)
    ref1_rad: list[float] = field(default_factory=list)
    ref2_rad: list[float] = field(default_factory=list)
    counts1: list[int] = field(default_factory=list)
    counts2: list[int] = field(default_factory=list)
    command1: list[int] = field(default_factory=list)
    command2: list[int] = field(default_factory=list)
    statusword1: list[int] = field(default_factory=list)
    statusword2: list[int] = field(default_factory=list)
    enable_cycle: int = 0
    loop_wall_s: float = 0.0
    emergencies: list[tuple[int, int, int]] = field(default_factory=list)
    #: Real time: cycles whose TPDOs did not all come before the next SYNC.
    late_cycles: int = 0
    #: Real time: cycles without both joints' counts (the commands held).
    held_cycles: int = 0
    #: Real time: TPDOs that came after their cycle (dropped).
    stale_frames: int = 0
    #: Real time: deviation of the SYNC send period from Ts (us: count, p50, p99, max).
    sync_period: dict[str, float] = field(default_factory=dict)


class TwoLinkMaster:
    """Drives nodes 1 and 2 through a lockstep or real-time run.

    Parameters
    ----------
    bus : an open python-can bus
    law : the MIMO law
    reference : ``t -> (q1*, q2*)`` (rad)
    ts_s : cycle time (s), for the reference's clock
    fd : send CAN FD frames
    realtime : SYNC on the wall clock (module docstring), else lockstep
    spin_s : real time: busy-wait this long before each SYNC instead of sleeping
    """

    def __init__(self, bus: can.BusABC, law: MimoLaw, reference: JointReference, ts_s: float,
                 fd: bool = False, frame_timeout_s: float = 2.0,
                 boot_timeout_s: float = 10.0, realtime: bool = False,
                 spin_s: float = DEFAULT_SPIN_S) -> None:
        self.bus, self.law, self.reference, self.ts_s, self.fd = bus, law, reference, ts_s, fd
        self.realtime, self.spin_s = realtime, spin_s
        self._sync_sent: list[float] = []
        self.frame_timeout_s, self.boot_timeout_s = frame_timeout_s, boot_timeout_s
        self.pd: dict[int, ProcessData] = {n: load_process_data(n) for n in NODES}
        self.record = TwoLinkRecord()
        self._tpdo = {cob.tpdo_id(1, n): (n, 1) for n in NODES}
        self._tpdo.update({cob.tpdo_id(2, n): (n, 2) for n in NODES})
        self._emcy = {cob.emcy_id(n): n for n in NODES}
        self.joint_counts = {n: 0 for n in NODES}
        self.statusword = {n: 0 for n in NODES}
        self._have = {n: 0 for n in NODES}
        self._cycle = 0
        self._send_batch = getattr(bus, "send_batch", None)
        #: Called after each cycle's record entries are in (telemetry hooks in here).
        self.on_cycle: Callable[[], None] | None = None

    def _send(self, *frames: tuple[int, bytes]) -> None:
        msgs = [can.Message(arbitration_id=c, data=d, is_extended_id=False, is_fd=self.fd,
                            bitrate_switch=self.fd) for c, d in frames]
        if len(msgs) > 1 and self._send_batch is not None:
            self._send_batch(msgs)
        else:
            for m in msgs:
                self.bus.send(m)

    def _dispatch(self, msg: can.Message) -> None:
        cid, data = msg.arbitration_id, bytes(msg.data)
        hit = self._tpdo.get(cid)
        if hit is not None:
            node, number = hit
            if number == 1:
                _, self.joint_counts[node] = self.pd[node].tpdo1.unpack(data)
            else:
                self.statusword[node], _ = self.pd[node].tpdo2.unpack(data)
            self._have[node] |= number
        elif cid in self._emcy:
            try:
                e = emcy.Emergency.decode(data)
            except HilBenchError:
                return
            self.record.emergencies.append((self._emcy[cid], e.error_code, self._cycle))

    def _wait(self, done: Callable[[can.Message], bool], what: str) -> can.Message:
        limit = time.monotonic() + self.boot_timeout_s
        while time.monotonic() < limit:
            msg = self.bus.recv(timeout=0.1)
            if msg is None:
                continue
            self._dispatch(msg)
            if done(msg):
                return msg
        raise DriveTimeoutError(f"{what} within {self.boot_timeout_s:g} s (is the two-link "
                                f"emulator running?)")

    def boot(self) -> None:
        """Reset both nodes' communication, set the voltage mode by SDO, start them.

        Raises
        ------
        DriveTimeoutError, DriveError
        """
        booted: set[int] = set()
        self._send(*((cob.NMT_ID, nmt.encode_command(NmtCommand.RESET_COMMUNICATION, n))
                     for n in NODES))
        boot_up = nmt.encode_heartbeat(NmtState.BOOT_UP)

        def both_booted(msg: can.Message) -> bool:
            for n in NODES:
                if msg.arbitration_id == cob.heartbeat_id(n) and bytes(msg.data) == boot_up:
                    booted.add(n)
            return booted == set(NODES)

        self._wait(both_booted, "no boot-up of nodes 1 and 2")
        for n in NODES:
            self._send((0x600 + n, sdo.encode_expedited_download(0x6060, 0, b"\xff")))
            answer = self._wait(_from(0x580 + n), f"node {n}: no SDO answer")
            if answer.data[0] != 0x60:
                raise DriveError(f"node {n} refused the voltage mode (0x6060 = -1): "
                                 f"{bytes(answer.data).hex()}")
        self._send((cob.NMT_ID, nmt.encode_command(NmtCommand.START, 0)))

    def _exchange(self, controlword: int, commands: tuple[int, int]) -> None:
        frames = [(cob.rpdo_id(1, n), self.pd[n].rpdo1.pack(controlword, c))
                  for n, c in zip(NODES, commands, strict=True)]
        self._send(*frames, (cob.SYNC_ID, b""))
        self._cycle += 1
        due = {n: self.pd[n].due(self._cycle) for n in NODES}
        self._have = {n: 0 for n in NODES}
        limit = time.monotonic() + self.frame_timeout_s
        while any(self._have[n] & due[n] != due[n] for n in NODES):
            msg = self.bus.recv(timeout=self.frame_timeout_s)
            if msg is None or time.monotonic() > limit:
                raise DriveTimeoutError(f"no TPDOs for SYNC {self._cycle} within "
                                        f"{self.frame_timeout_s:g} s (drives stopped or died?)")
            self._dispatch(msg)

    def _drop_stale(self) -> None:
        """Real time: what is still queued belongs to an earlier SYNC: TPDOs are
        dropped (counted; a FAULT in a statusword is taken), the rest handled."""
        while (msg := self.bus.recv(timeout=0)) is not None:
            hit = self._tpdo.get(msg.arbitration_id)
            if hit is None:
                self._dispatch(msg)
                continue
            self.record.stale_frames += 1
            node, number = hit
            if number == 2:
                word, _ = self.pd[node].tpdo2.unpack(bytes(msg.data))
                if word & cia402.SW_FAULT:
                    self.statusword[node] = word

    def _exchange_realtime(self, controlword: int, commands: tuple[int, int] | None,
                           sync_at: float) -> bool:
        """One real-time cycle: both RPDOs now (none when ``commands`` is None: held),
        SYNC at ``sync_at`` (perf_counter s), then the TPDOs of that SYNC until the
        next one is due. True if all that were due came."""
        if commands is not None:
            self._send(*((cob.rpdo_id(1, n), self.pd[n].rpdo1.pack(controlword, c))
                         for n, c in zip(NODES, commands, strict=True)))
        spin = self.spin_s
        while (now := time.perf_counter()) < sync_at:
            if sync_at - now > spin:
                time.sleep(sync_at - now - spin)
        self._drop_stale()
        self._sync_sent.append(time.perf_counter())
        self._send((cob.SYNC_ID, b""))
        self._cycle += 1
        due = {n: self.pd[n].due(self._cycle) for n in NODES}
        self._have = {n: 0 for n in NODES}
        deadline = sync_at + self.ts_s
        while any(self._have[n] & due[n] != due[n] for n in NODES):
            remaining = deadline - time.perf_counter()
            if remaining <= 0:
                return False
            msg = self.bus.recv(timeout=remaining)
            if msg is not None:
                self._dispatch(msg)
        return True

    def run(self, duration_s: float) -> TwoLinkRecord:
        """Boot, enable both nodes, run the law for ``duration_s`` of simulated time."""
        rec = self.record
        self.boot()
        controlword = cia402.CONTROLWORD_SHUTDOWN
        for _ in range(200):
            self._exchange(controlword, (0, 0))
            states = [cia402.state_from_statusword(self.statusword[n]) for n in NODES]
            if all(s == State.OPERATION_ENABLED for s in states):
                break
            # Both nodes move together; the slower one sets the next command.
            controlword = _enable_step(min(states, key=_rank), controlword)
        else:
            raise DriveError(f"nodes not enabled (statuswords {self.statusword})")
        rec.enable_cycle = self._cycle
        cycles = round(duration_s / self.ts_s)
        start = time.perf_counter()
        on = cia402.CONTROLWORD_ENABLE_OPERATION
        fresh = True
        cmd = (0, 0)
        for k in range(cycles):
            t = k * self.ts_s
            r = self.reference(t)
            c1, c2 = self.joint_counts[1], self.joint_counts[2]
            if fresh:
                rf = self.law.reference(r)
                u = self.law.update((rf[0] - counts_to_rad(c1), rf[1] - counts_to_rad(c2)))
                cmd = (volts_to_command(u[0]), volts_to_command(u[1]))
            else:
                rec.held_cycles += 1
            rec.time_s.append(t)
            rec.ref1_rad.append(r[0])
            rec.ref2_rad.append(r[1])
            rec.counts1.append(c1)
            rec.counts2.append(c2)
            rec.command1.append(cmd[0])
            rec.command2.append(cmd[1])
            rec.statusword1.append(self.statusword[1])
            rec.statusword2.append(self.statusword[2])
            if self.on_cycle is not None:
                self.on_cycle()
            if self.realtime:
                on_time = self._exchange_realtime(on, cmd if fresh else None,
                                                  start + (k + 1) * self.ts_s)
                fresh = all(self._have[n] & 1 for n in NODES)
                rec.late_cycles += not on_time
            else:
                self._exchange(on, cmd)
            if any(self.statusword[n] & cia402.SW_FAULT for n in NODES):
                raise DriveError(f"a node is in FAULT at cycle {self._cycle} "
                                 f"(statuswords {self.statusword}, EMCY {rec.emergencies[-2:]})")
        rec.loop_wall_s = time.perf_counter() - start
        if self.realtime:
            rec.sync_period = _sync_period(self._sync_sent, self.ts_s)
            self._drop_stale()
        self._exchange(cia402.CONTROLWORD_SHUTDOWN, (0, 0))
        self._send((cob.NMT_ID, nmt.encode_command(NmtCommand.STOP, 0)))
        return rec


def _sync_period(sent_s: list[float], ts_s: float) -> dict[str, float]:
    """Deviation of the SYNC send period from ``ts_s`` (us)."""
    periods = np.diff(np.asarray(sent_s, dtype=float))
    if not len(periods):
        return {"count": 0, "p50_us": 0.0, "p99_us": 0.0, "max_us": 0.0}
    dev = np.abs(periods - ts_s) * 1e6
    return {"count": len(periods), "p50_us": float(np.percentile(dev, 50)),
            "p99_us": float(np.percentile(dev, 99)), "max_us": float(dev.max())}


def _from(cob_id: int) -> Callable[[can.Message], bool]:
    return lambda msg: msg.arbitration_id == cob_id


def _rank(state: State) -> int:
    order = (State.FAULT, State.SWITCH_ON_DISABLED, State.READY_TO_SWITCH_ON,
             State.SWITCHED_ON, State.OPERATION_ENABLED)
    return order.index(state) if state in order else 0


def save_record(path: Path, rec: TwoLinkRecord, law: str, filtered: bool = False) -> None:
    """The master's record as .npz, written atomically (``filtered``: the law fed its
    reference filter)."""
    data = asdict(rec)
    arrays = {k: np.asarray(v) for k, v in data.items() if isinstance(v, list)}
    arrays["meta_json"] = np.asarray(json.dumps(
        {"enable_cycle": rec.enable_cycle, "loop_wall_s": rec.loop_wall_s, "law": law,
         "reference_filter": filtered,
         "emergencies": rec.emergencies, "late_cycles": rec.late_cycles,
         "held_cycles": rec.held_cycles, "stale_frames": rec.stale_frames,
         "sync_period": rec.sync_period}))
    write_whole(path, lambda tmp: np.savez(tmp, **arrays))  # type: ignore[arg-type]


def build_parser() -> argparse.ArgumentParser:
    """The command line."""
    p = Parser(prog="python -m bench.controller.two_link",
               description="CANopen master of the two-link arm (nodes 1 and 2, voltage mode, "
               "one 2x2 law, lockstep or real time).",
               epilog="Exit codes: 0 done; 1 a node faulted or stopped answering; 2 bad "
               "arguments; 5 the record could not be written.")
    add_bus_arguments(p)
    p.add_argument("--law", choices=MIMO_LAWS, default="h2", help="default: %(default)s")
    p.add_argument("--controller", type=Path, help="a MIMO controller file (overrides --law)")
    p.add_argument("--reference", choices=REFERENCES, default="step", help="default: %(default)s")
    p.add_argument("--duration", type=number(gt=0, unit=" s"), default=2.0,
                   help="simulated seconds after enable (default: %(default)s)")
    p.add_argument("--ts-us", type=number(gt=0, unit=" us"), default=1000.0,
                   help="cycle time in microseconds (default: %(default)s)")
    p.add_argument("--reference-filter", choices=["on", "off"], default="on",
                   help="feed the reference through the controller's reference filter, if it "
                   "has one (default: %(default)s)")
    p.add_argument("--clock", choices=["lockstep", "realtime"], default="lockstep",
                   help="lockstep: each SYNC waits for the TPDOs; realtime: SYNC every Ts on "
                   "the wall clock, late cycles counted (default: %(default)s)")
    p.add_argument("--spin-us", type=number(ge=0, le=1e5, unit=" us"),
                   default=DEFAULT_SPIN_S * 1e6,
                   help="real time: busy-wait this long before each SYNC (default: %(default)g)")
    p.add_argument("--record", type=Path, help="write the per-cycle record here (.npz)")
    p.add_argument("--parent-pid", type=int, help="exit when this parent process is gone")
    p.add_argument("--debug", action="store_true", help="show tracebacks")
    add_publish_arguments(p)
    return p


def main(argv: list[str] | None = None) -> int:
    """Entry point; returns the exit code."""
    args = build_parser().parse_args(argv)
    logging.basicConfig(level=logging.WARNING, format="two-link master: %(message)s")
    ts_s = args.ts_us * 1e-6
    try:
        spec = MimoSpec.load(args.controller) if args.controller else build_mimo(args.law, ts_s)
        if args.reference_filter == "off":
            spec = replace(spec, reference_filter=None)
        if not math.isclose(spec.ts_s, ts_s, rel_tol=1e-9):
            raise ConfigError(f"controller is for {spec.ts_s * 1e6:g} us, the run for "
                              f"{args.ts_us:g} us")
        bus_config = bus_config_from_args(args)
        publish = publish_options_from_args(args)
        bus = bus_config.open()
    except (HilBenchError, ValueError) as err:
        if args.debug:
            raise
        print(f"error: {err}", file=sys.stderr)
        return 2
    telemetry = None
    try:
        master = TwoLinkMaster(bus, MimoLaw(spec), joint_reference(args.reference), ts_s,
                               fd=bus_config.fd, realtime=args.clock == "realtime",
                               spin_s=args.spin_us * 1e-6)
        if publish is not None:
            telemetry = Publisher(telemetry_from_args(args), publish)
            tap = two_link_controller_tap(telemetry, master.record, drain=args.record is None)
            master.on_cycle = tap.poll
            telemetry.config("controller", {"robot": "two-link", "law": spec.name,
                                            "reference": args.reference, "ts_us": args.ts_us,
                                            "reference_filter": spec.reference_filter is not None,
                                            "duration_s": args.duration,
                                            "controller": spec.to_dict()})
        rec = master.run(args.duration)
    except (DriveError, DriveTimeoutError, HilBenchError) as err:
        print(f"error: {err}", file=sys.stderr)
        return 1
    finally:
        bus.shutdown()
        if telemetry is not None:
            telemetry.close()
    if args.parent_pid is not None and os.getppid() != args.parent_pid:
        return 1
    if args.record is not None:
        try:
            save_record(args.record, rec, spec.name, spec.reference_filter is not None)
        except OSError as err:
            print(f"error: cannot write {args.record}: {err.strerror or err}", file=sys.stderr)
            return 5
    return 0


if __name__ == "__main__":
    sys.exit(main())
