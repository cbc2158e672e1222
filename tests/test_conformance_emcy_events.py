"""The EMCY checks take the behaviours CiA 301 allows for an RPDO of the wrong length.

A synchronous RPDO is processed at the next SYNC, and a device may judge its
length there rather than on reception (CANopenNode does); a device may also
signal a persisting error once (one EMCY per error event) however many bad
RPDOs follow. Both must not fail the suite; a node that never answers a bad
RPDO with an EMCY still must. The nodes are the emulator's, served from a
thread on the embedded bus, with one behaviour changed.
"""

from __future__ import annotations

from collections.abc import Callable

import can

from bench.conformance import run_suite
from drive_emulator.axis import Axis
from drive_emulator.node import DriveNode, Frame, NodeClock
from drive_emulator.plant import arm_params
from protocols import cob, emcy

NODE = 3
EMCY_ID = cob.emcy_id(NODE)


def _is_length_emcy(frame: Frame) -> bool:
    cob_id, data = frame
    return cob_id == EMCY_ID and int.from_bytes(data[:2], "little") == emcy.PDO_LENGTH


class LengthJudgedAtSync(DriveNode):
    """Answers an RPDO of the wrong length with its EMCY only at the next SYNC."""

    def __init__(self) -> None:
        super().__init__(NODE, Axis(arm_params()), record=False, clock=NodeClock.REALTIME)
        self.held: list[Frame] = []

    def _filter(self, frames: list[Frame], sync: bool) -> list[Frame]:
        self.held += [f for f in frames if _is_length_emcy(f)]
        out = [f for f in frames if not _is_length_emcy(f)]
        if sync:
            out, self.held = self.held + out, []
        return out

    def on_frame(self, cob_id: int, data: bytes, now_s: float | None = None) -> list[Frame]:
        return self._filter(super().on_frame(cob_id, data, now_s), cob_id == cob.SYNC_ID)

    def poll(self, now_s: float | None = None) -> list[Frame]:
        return self._filter(super().poll(now_s), False)


class OneEmcyPerEvent(DriveNode):
    """Sends one EMCY 0x8210 for a run of bad RPDOs (the error persists), until a reset;
    with ``silent`` none at all."""

    def __init__(self, silent: bool = False) -> None:
        super().__init__(NODE, Axis(arm_params()), record=False, clock=NodeClock.REALTIME)
        self.silent = silent
        self.sent = False

    def _filter(self, frames: list[Frame]) -> list[Frame]:
        out = []
        for frame in frames:
            if _is_length_emcy(frame):
                if self.silent or self.sent:
                    continue
                self.sent = True
            out.append(frame)
        return out

    def on_frame(self, cob_id: int, data: bytes, now_s: float | None = None) -> list[Frame]:
        if cob_id == cob.NMT_ID and data[:1] in (b"\x81", b"\x82"):
            self.sent = False  # a reset ends the error event
        return self._filter(super().on_frame(cob_id, data, now_s))

    def poll(self, now_s: float | None = None) -> list[Frame]:
        return self._filter(super().poll(now_s))


def test_an_rpdo_length_judged_at_the_next_sync_passes(
    serve_node: Callable[[DriveNode], can.BusABC],
) -> None:
    result = run_suite(serve_node(LengthJudgedAtSync()), NODE,
                       only=["emcy.on_error", "emcy.error_history"])
    for case in result.cases:
        assert case.result.passed, f"{case.check.name}: {case.result.reason}"


def test_one_emcy_for_a_persisting_error_skips_the_inhibit_time(
    serve_node: Callable[[DriveNode], can.BusABC],
) -> None:
    (case,) = run_suite(serve_node(OneEmcyPerEvent()), NODE, only=["emcy.inhibit_time"]).cases
    assert case.result.skipped, case.result.reason
    assert "one EMCY per error event" in case.result.reason


def test_no_emcy_for_a_flood_of_bad_rpdos_fails_the_inhibit_time(
    serve_node: Callable[[DriveNode], can.BusABC],
) -> None:
    (case,) = run_suite(serve_node(OneEmcyPerEvent(silent=True)), NODE,
                        only=["emcy.inhibit_time"]).cases
    assert case.result.status == "FAIL", case.result.reason
    assert "no EMCY" in case.result.reason
