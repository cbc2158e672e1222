"""The drive's and the master's work per lockstep cycle, without a bus.

The master (:class:`bench.controller.master.Master` with the law, the frame log,
the per-cycle record spooled to disk and the cycle timer, as ``python -m
bench.controller --record`` runs it) and the drive node
(:class:`drive_emulator.node.DriveNode` with its record spilled to disk as
``drive_emulator.runner.serve`` does) in one process, on a python-can bus whose
other end is a function call: no socket, no broker, no wake-up, only the logic
of the two processes. Each repeat (a fresh interpreter) runs:

1. **both**: every frame the master sends goes to ``DriveNode.on_frame`` at
   once, the frames the node returns wait for the master's ``recv`` (as
   ``can.Message``, as a bus would hand them over);
2. **drive**: the frames the master sent in (1) into a fresh node, with the
   record's spill (plant step, encoders, CiA 402, PDOs, record); and
   **drive_loop**: the drive process's loop (``drive_emulator.runner.serve``:
   the frame checks, the wire log, the SYNC periods, the node, the spill) on
   a bus that hands over the same frames as messages built beforehand;
3. **master**: a fresh master whose bus hands over the node's answers of (1),
   built as messages beforehand, frame for frame (PDO unpack and pack, law,
   bookkeeping, frame log, record, spill);
4. **law**: ``law.update`` alone on the inputs the law had in (1), for each
   shipped law.

Printed in us of CPU time (``time.thread_time``, read at the start and the end
of each part, so a loaded machine slows the figures less than wall time) per
lockstep cycle after enable, the median of the repeats; and whether every
repeat of every tree gave the same frames and records (a digest of (1)'s
frames both ways and of the drive's and the master's record columns).
The CPU model and ``uptime`` are printed.

``--baseline TREE`` runs the same on another checkout (a ``git worktree`` of
main) in the same run, repeat by repeat in turn; both trees must offer the same
``Master`` / ``DriveNode`` interface.

Usage: python benchmarks/bench_cycle_logic.py [--cycles N] [--repeat K] [--baseline TREE]
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from collections import deque
from collections.abc import Sequence
from pathlib import Path
from typing import Any

HERE = Path(__file__).resolve().parent
TS_S = 250e-6
LAWS = ("2dof-ppi", "ppi", "ppi-afb", "hinf", "hinf-afb")


def _one(tree: Path, cycles: int, law_name: str, law_calls: int) -> dict[str, Any]:
    """One repeat in this interpreter, on the code of ``tree``."""
    sys.path.insert(0, str(tree))
    import can

    import bench
    from bench.controller.__main__ import CycleTimer, RecordSpool
    from bench.controller.laws import CascadeLaw
    from bench.controller.master import Master, MasterConfig, load_process_data
    from bench.design import catalog
    from bench.records import SPILL_ROWS, RecordWriter, take
    from bench.reference import SCurve
    from drive_emulator.axis import Axis, AxisConfig
    from drive_emulator.node import DriveNode
    from drive_emulator.plant import Load, arm_params
    from drive_emulator.runner import _columns, serve

    Frame = tuple[int, bytes]

    class LoopbackBus(can.BusABC):
        """The master's bus: its other end a callable that answers each frame sent."""

        def __init__(self, answer: Any, fd: bool) -> None:
            super().__init__(channel="loopback")
            self._answer = answer
            self._fd = fd
            self._rx: deque[can.Message] = deque()
            self.channel_info = "in-process loopback"

        def send_frames(self, frames: Sequence[Frame], fd: bool = False,
                        timeout: float | None = None) -> None:
            answer, rx = self._answer, self._rx
            for cid, data in frames:
                rx.extend(answer(cid, data))

        def send(self, msg: can.Message, timeout: float | None = None) -> None:
            self.send_frames([(msg.arbitration_id, bytes(msg.data))], msg.is_fd)

        def recv(self, timeout: float | None = None) -> can.Message | None:
            return self._rx.popleft() if self._rx else None

        def _recv_internal(self, timeout: float | None) -> tuple[can.Message | None, bool]:
            return (self._rx.popleft() if self._rx else None), False

    def new_drive(tmp: Path) -> tuple[DriveNode, Any, Any]:
        node = DriveNode(1, Axis(arm_params(Load.KG15), AxisConfig()), heartbeat_ms=100,
                         record=True)
        writer = RecordWriter(tmp / "drive.rec")
        assert node.record is not None
        columns = _columns(node.record)
        time_s = node.record.time_s

        def spill() -> None:
            if len(time_s) >= SPILL_ROWS:
                take(writer, columns)

        def finish() -> None:
            take(writer, columns)
            writer.close({})

        node.boot()  # power on, as serve does before its loop (boot-up dropped)
        return node, spill, finish

    process_data = load_process_data(1)
    cfg = MasterConfig(node_id=1, ts_s=TS_S, fd=True, probe_after_s=None,
                       loss_timeout_s=5.0, max_lost_cycles=1)
    max_torque_nm = process_data.units.override(cfg).max_torque_nm
    ref = SCurve(2.0, 0.01, 0.1)
    specs = {name: catalog.build(name, Load.KG15, TS_S) for name in LAWS}

    def run_master(bus: can.BusABC, tmp: Path, law: Any) -> tuple[Master, float, int, int]:
        """The master as the process runs it; CPU s from the first cycle's hook to the
        end of the run, cycles in that span, frames sent before it."""
        master = Master(bus, law, lambda t: ref.motor_side_rad(t, cfg.gear_ratio), cfg,
                        log_frames=True, process_data=process_data)
        spool = RecordSpool(tmp / "controller.rec", master.record, None)
        timer = CycleTimer()
        first: list[tuple[float, int]] = []
        count = [0]

        def on_cycle(cycle: int) -> None:
            timer.on_cycle(cycle)
            spool.on_cycle(cycle)
            if not first:
                first.append((time.thread_time(), len(sent)))
            count[0] += 1

        master.on_cycle = on_cycle
        try:
            master.run(cycles * TS_S)
        finally:
            cpu1 = time.thread_time()
            bus.shutdown()
        spool.close({})
        # The closing cycle (SHUTDOWN + SYNC) after the last hook counts as one.
        return master, cpu1 - first[0][0], count[0], first[0][1]

    with tempfile.TemporaryDirectory(prefix="bench-cycle-") as name:
        tmp = Path(name)
        # (1) Both ends: the master's frames to the node, its answers back.
        sent: list[Frame] = []
        answers: list[list[Frame]] = []
        (tmp / "a").mkdir()
        node, spill, finish = new_drive(tmp / "a")

        def drive_answer(cid: int, data: bytes) -> list[can.Message]:
            sent.append((cid, bytes(data)))
            out = node.on_frame(cid, bytes(data))
            spill()
            answers.append(out)
            return [can.Message(arbitration_id=c, data=d, is_extended_id=False, is_fd=True,
                                bitrate_switch=True) for c, d in out]

        law = CascadeLaw(specs[law_name], max_torque_nm)
        inputs: list[tuple[float, float, float, float, float]] = []
        update = law.update

        def recording_update(t: float, r: float, n_theta_a: float, w_m: float,
                             n_acc_a: float = 0.0) -> float:
            inputs.append((t, r, n_theta_a, w_m, n_acc_a))
            return update(t, r, n_theta_a, w_m, n_acc_a)

        law.update = recording_update  # type: ignore[method-assign]
        _, both_s, n, start = run_master(LoopbackBus(drive_answer, True), tmp / "a", law)
        finish()
        # What the run gave: every frame both ways and both records' columns.
        sha = hashlib.sha256(repr((sent, answers)).encode())
        for path in sorted((tmp / "a").glob("*.rec/*.npy")):
            sha.update(path.name.encode() + path.read_bytes())
        digest = sha.hexdigest()[:16]

        # (2) The drive alone: the same frames into a fresh node, its spill included.
        (tmp / "b").mkdir()
        node, spill, _ = new_drive(tmp / "b")
        on_frame = node.on_frame
        for cid, data in sent[:start]:
            on_frame(cid, data)
            spill()
        t0 = time.thread_time()
        for cid, data in sent[start:]:
            on_frame(cid, data)
            spill()
        drive_s = time.thread_time() - t0

        # (2b) The drive process's loop: drive_emulator.runner.serve on a bus that
        # hands over the same frames (built as messages beforehand) and takes what
        # the node sends without a look.
        (tmp / "s").mkdir()
        loop_node = DriveNode(1, Axis(arm_params(Load.KG15), AxisConfig()), heartbeat_ms=100,
                              record=True)
        stop = threading.Event()
        feed = deque(can.Message(arbitration_id=c, data=d, is_extended_id=False, is_fd=True,
                                 bitrate_switch=True) for c, d in sent)
        loop_cpu: list[float] = []
        first_timed = len(sent) - start

        class FeedBus(LoopbackBus):
            def send_frames(self, frames: Sequence[Frame], fd: bool = False,
                            timeout: float | None = None) -> None:
                pass

            def recv(self, timeout: float | None = None) -> can.Message | None:
                if len(feed) == first_timed or not feed:
                    loop_cpu.append(time.thread_time())
                if not feed:
                    stop.set()
                    return None
                return feed.popleft()

        serve(FeedBus(None, True), loop_node, tmp / "s" / "drive.rec", stop=stop, fd=True)
        loop_s = loop_cpu[-1] - loop_cpu[0]

        # (3) The master alone: the node's answers of (1), messages built beforehand,
        # handed over frame for frame as the node gave them.
        (tmp / "c").mkdir()
        ready = deque([can.Message(arbitration_id=c, data=d, is_extended_id=False, is_fd=True,
                                   bitrate_switch=True) for c, d in out] for out in answers)
        expected = deque(sent)
        sent = []

        def replayed(cid: int, data: bytes) -> list[can.Message]:
            sent.append((cid, data))
            if expected.popleft()[0] != cid:
                raise RuntimeError("the master sent other frames than in the closed loop")
            return ready.popleft()

        law = CascadeLaw(specs[law_name], max_torque_nm)
        _, master_s, n_c, _ = run_master(LoopbackBus(replayed, True), tmp / "c", law)

        # (4) Each law alone, on the inputs it had in (1) (each from rest).
        laws: dict[str, float] = {}
        feed = inputs[:law_calls] if law_calls else inputs
        for law_id in LAWS:
            step = CascadeLaw(specs[law_id], max_torque_nm).update
            t0 = time.thread_time()
            for args in feed:
                step(*args)
            laws[law_id] = (time.thread_time() - t0) / len(feed) * 1e6
    return {"tree": str(tree), "module": str(Path(bench.__file__).parent.parent),
            "cycles": n, "drive_us": drive_s / n * 1e6, "drive_loop_us": loop_s / n * 1e6,
            "master_us": master_s / n_c * 1e6,
            "both_us": both_s / n * 1e6, "laws_us": laws, "frames_sha256": digest,
            "frames": len(sent)}


def _run_child(tree: Path, cycles: int, law: str, law_calls: int) -> dict[str, Any]:
    out = subprocess.run(
        [sys.executable, str(Path(__file__).resolve()), "--child", str(tree),
         "--cycles", str(cycles), "--law", law, "--law-calls", str(law_calls)],
        capture_output=True, text=True, check=False, env={**os.environ, "PYTHONHASHSEED": "0"})
    if out.returncode:
        raise RuntimeError(f"repeat on {tree} failed:\n{out.stderr[-3000:]}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _uptime() -> str:
    return subprocess.run(["uptime"], capture_output=True, text=True,
                          check=False).stdout.strip()


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0],
                                epilog="Usage: see the module docstring.")
    p.add_argument("--cycles", type=int, default=4000,
                   help="lockstep cycles per repeat after enable (default: %(default)s)")
    p.add_argument("--repeat", type=int, default=5, help="repeats (default: %(default)s)")
    p.add_argument("--law", default="2dof-ppi", choices=LAWS,
                   help="the master's law (default: %(default)s, as hilbench run)")
    p.add_argument("--law-calls", type=int, default=0,
                   help="law.update calls timed per law (default: every cycle of the run)")
    p.add_argument("--baseline", type=Path,
                   help="another checkout (e.g. a git worktree of main), measured in the "
                   "same run, repeat by repeat")
    p.add_argument("--json", action="store_true", help="print the repeats as JSON too")
    p.add_argument("--child", type=Path, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.cycles < 10 or args.repeat < 1:
        p.error("need --cycles >= 10 and --repeat >= 1")
    if args.child is not None:
        print(json.dumps(_one(args.child, args.cycles, args.law, args.law_calls)))
        return 0
    sys.path.insert(0, str(HERE))
    from _machine import cpu_model

    this = HERE.parent
    trees = [("this tree", this)]
    if args.baseline is not None:
        if not (args.baseline / "drive_emulator" / "node.py").is_file():
            print(f"error: {args.baseline} is no hilbench checkout", file=sys.stderr)
            return 2
        trees.insert(0, ("baseline", args.baseline.resolve()))
    print(f"CPU: {cpu_model()}")
    print(f"before: {_uptime()}")
    print(f"{args.repeat} repeats x {args.cycles} cycles, law {args.law}")
    runs: dict[str, list[dict[str, Any]]] = {label: [] for label, _ in trees}
    for _ in range(args.repeat):
        for label, tree in trees:
            runs[label].append(_run_child(tree, args.cycles, args.law, args.law_calls))
    print(f"after:  {_uptime()}")
    med: dict[str, dict[str, float]] = {}
    for label, rs in runs.items():
        med[label] = {k: statistics.median(r[k] for r in rs)
                      for k in ("drive_us", "drive_loop_us", "master_us", "both_us")}
        for name in LAWS:
            med[label][f"law {name}"] = statistics.median(r["laws_us"][name] for r in rs)
    keys = ["drive_us", "drive_loop_us", "master_us", "both_us",
            *(f"law {name}" for name in LAWS)]
    header = f"{'us per cycle (median)':28}" + "".join(f"{label:>14}" for label in med)
    if len(med) == 2:
        header += f"{'new / old':>12}"
    print(header)
    for k in keys:
        line = f"{k.removesuffix('_us'):28}" + "".join(f"{m[k]:14.1f}" for m in med.values())
        if len(med) == 2:
            old, new = med["baseline"][k], med["this tree"][k]
            line += f"{new / old:12.2f}" if old else ""
        print(line)
    for label, rs in runs.items():
        spread = ", ".join(f"{r['drive_us']:.1f}/{r['master_us']:.1f}" for r in rs)
        print(f"{label}: drive/master per repeat: {spread}")
    digests = {r["frames_sha256"] for rs in runs.values() for r in rs}
    print("frames and records of every repeat" + (" and tree" if len(runs) > 1 else "")
          + (f" identical (sha256 {digests.pop()})" if len(digests) == 1
             else f" DIFFER: {sorted(digests)}"))
    if args.json:
        print(json.dumps(runs))
    return 0


if __name__ == "__main__":
    sys.exit(main())
