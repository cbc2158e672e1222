"""Drive-side fault hooks: what a fault schedule does to the drive at each SYNC.

Kept apart from the node: the hooks act on the node's public parts (its
axis, its encoders, its boot) and on its EMCY producer, once per received
SYNC, before the node handles that SYNC. Cycle ``k`` is the ``k``-th SYNC the
drive received, which is the master's SYNC ``k`` unless SYNCs were lost.

Faults (see :mod:`bench.faults.spec` for the grammar):

- ``power-cycle``: the node boots again (:meth:`DriveNode.boot`): boot-up
  heartbeat, object dictionary and plant parameters back to their power-on
  values, CiA 402 back to SWITCH ON DISABLED; the arm keeps its motion.
- ``encoder-jump``: the encoder reads ``counts`` more from then on.
- ``encoder-stuck``: it repeats the count it read when the window opened.
- ``encoder-noise``: uniform integer noise of +-``counts`` while active.
- ``derate``: the torque limit is ``nm`` while active, then restored.
- ``dead-time``: the dead time becomes ``us`` (the torque in the old delay
  line is lost, as :meth:`Axis.reconfigure` documents), restored after ``for``.
- ``emcy-storm``: ``per`` EMCY ``code`` per active cycle (error register set,
  history written), through the node's EMCY producer.
- ``boot-delay``: the process waits ``ms`` of wall time before it boots.

Draws (``p``, noise) come from one generator per fault seeded with its seed,
one draw per active cycle, so a lockstep run stays deterministic.
"""

from __future__ import annotations

import random
from dataclasses import replace
from typing import TYPE_CHECKING, Any

from bench.faults.spec import DRIVE, FaultSpec, Window

if TYPE_CHECKING:
    from drive_emulator.node import DriveNode
    from drive_emulator.sensors import Encoder

Frame = tuple[int, bytes]


class _FaultyEncoder:
    """An encoder whose reading the active faults bend."""

    def __init__(self, inner: Encoder) -> None:
        self.inner = inner
        self.counts_per_rev = inner.counts_per_rev
        self.offset = 0
        self.stuck: int | None = None
        self.noise = 0

    def counts(self, angle_rad: float) -> int:
        if self.stuck is not None:
            return self.stuck
        return self.inner.counts(angle_rad) + self.offset + self.noise

    def angle(self, counts: int) -> float:
        return self.inner.angle(counts)


class _Active:
    def __init__(self, spec: FaultSpec, window: Window) -> None:
        self.spec = spec
        self.window = window
        self.rng = random.Random(window.seed)
        self.on = False
        self.saved: Any = None
        self.fired = 0


class DriveFaults:
    """The drive-side part of a fault schedule.

    Parameters
    ----------
    specs : the run's faults (other sides are ignored)
    ts_s : cycle time (s)
    seed : the run's seed, for faults without their own
    """

    def __init__(self, specs: tuple[FaultSpec, ...], ts_s: float, seed: int = 0) -> None:
        self.faults = [_Active(s, s.window(ts_s, seed)) for s in specs if s.side == DRIVE]
        self.cycle = 0
        self.events: list[tuple[int, str]] = []

    def boot_delay_s(self) -> float:
        """Wall time to wait before the first boot (s)."""
        return sum(f.spec.params["ms"] for f in self.faults
                   if f.spec.kind == "boot-delay") / 1000.0

    def _encoders(self, node: DriveNode) -> dict[str, _FaultyEncoder]:
        axis = node.axis
        out = {}
        for name in ("motor", "arm"):
            enc = getattr(axis, f"{name}_encoder")
            if not isinstance(enc, _FaultyEncoder):
                enc = _FaultyEncoder(enc)
                setattr(axis, f"{name}_encoder", enc)
            out[name] = enc
        return out

    def before_sync(self, node: DriveNode) -> list[Frame]:
        """Apply the faults of the SYNC about to be handled; frames to send first."""
        self.cycle += 1
        k = self.cycle
        out: list[Frame] = []
        if not self.faults:
            return out
        encoders = self._encoders(node)
        for f in self.faults:
            active = f.window.active(k) and (f.window.p >= 1.0 or f.rng.random() < f.window.p)
            kind, params = f.spec.kind, f.spec.params
            opening, closing = active and not f.on, f.on and not active
            if opening or (active and kind in ("encoder-noise", "emcy-storm")):
                f.fired += 1
                node.stats[f"fault_{kind}"] += 1
            if opening:
                self.events.append((k, kind))
            enc = encoders.get(params.get("enc", "arm"))
            if kind == "power-cycle" and opening:
                out += node.boot()
                encoders = self._encoders(node)
            elif kind == "encoder-jump" and opening and enc is not None:
                enc.offset += params["counts"]
            elif kind == "encoder-stuck" and enc is not None:
                if opening:
                    enc.stuck = enc.counts(_angle(node, params.get("enc", "arm")))
                elif closing:
                    enc.stuck = None
            elif kind == "encoder-noise" and enc is not None:
                n = params["counts"]
                enc.noise = f.rng.randint(-n, n) if active else 0
            elif kind == "derate":
                if opening:
                    f.saved = node.axis.max_torque_nm
                    node.axis.max_torque_nm = min(f.saved, params["nm"])
                elif closing:
                    node.axis.max_torque_nm = f.saved
            elif kind == "dead-time":
                if opening:
                    f.saved = node.axis.config
                    node.axis.reconfigure(config=replace(f.saved, dead_time_s=params["us"] * 1e-6))
                    encoders = self._encoders(node)
                elif closing:
                    node.axis.reconfigure(config=f.saved)
                    encoders = self._encoders(node)
            elif kind == "emcy-storm" and active:
                for _ in range(params.get("per", 1)):
                    node._emergency(params.get("code", 0xFF00))
                out += node.poll()
            f.on = active
        return out


def _angle(node: DriveNode, enc: str) -> float:
    arm = node.axis.arm
    return float(arm.theta_a if enc == "arm" else arm.theta_m)
