"""The drive node as a reactor: lockstep latching, NMT, bad input."""

from __future__ import annotations

import pytest

from drive_emulator.axis import Axis, AxisConfig
from drive_emulator.node import DriveNode
from drive_emulator.plant import arm_params
from protocols import cia402, emcy, pdo, sdo
from protocols.cia402 import State
from protocols.nmt import NmtState

NODE = 1
SYNC, RPDO1, TPDO1, TPDO2, EMCY, HB = 0x080, 0x201, 0x181, 0x281, 0x081, 0x701


def make_node(tpdo2_every_sync: bool = True, **axis: float) -> DriveNode:
    """A booted node; by default TPDO2 set to every SYNC (type 1) by SDO, so that
    each SYNC shows the statusword and torque the tests look at."""
    node = DriveNode(NODE, Axis(arm_params(), AxisConfig(**axis)), heartbeat_ms=100)  # type: ignore[arg-type]
    assert node.boot() == [(HB, b"\x00")]
    if tpdo2_every_sync:
        answer = node.on_frame(0x601, sdo.encode_expedited_download(0x1801, 2, b"\x01"))
        assert answer == [(0x581, bytes((0x60, 0x01, 0x18, 0x02)) + bytes(4))], answer
    return node


def cycle(node: DriveNode, controlword: int, torque: int = 0) -> list[tuple[int, bytes]]:
    node.on_frame(RPDO1, pdo.RPDO1_DEFAULT.pack(controlword, torque))
    return node.on_frame(SYNC, b"")


def enabled_node(**axis: float) -> DriveNode:
    node = make_node(**axis)
    node.on_frame(0x000, bytes((0x01, NODE)))
    for cw in (0x06, 0x07, 0x0F):
        cycle(node, cw)
    assert node.sm.state == State.OPERATION_ENABLED
    return node


def status_of(frames: list[tuple[int, bytes]]) -> tuple[int, int]:
    (data,) = [d for i, d in frames if i == TPDO2]
    sw, torque = pdo.TPDO2_DEFAULT.unpack(data)
    return sw, torque


def test_boot_up_then_pre_operational_without_pdos() -> None:
    node = make_node()
    assert node.nmt_state == NmtState.PRE_OPERATIONAL
    out = node.on_frame(SYNC, b"")
    assert [i for i, _ in out] == [HB]  # heartbeat only: no PDOs before START
    assert out[0][1] == bytes((NmtState.PRE_OPERATIONAL,))


def test_default_tpdos_when_operational() -> None:
    # EDS defaults: TPDO1 (encoder counts) at every SYNC, TPDO2 (statusword,
    # torque) at every 4th, counted from the NMT start.
    node = make_node(tpdo2_every_sync=False)
    node.on_frame(0x000, bytes((0x01, 0)))  # start all nodes
    pattern = []
    for _ in range(12):
        ids = [i for i, _ in node.on_frame(SYNC, b"")]
        assert ids.count(TPDO1) == 1
        pattern.append(ids.count(TPDO2))
    assert pattern == [0, 0, 0, 1] * 3


def test_rpdo_takes_effect_at_the_next_sync() -> None:
    node = enabled_node(dead_time_s=0.0)
    node.on_frame(RPDO1, pdo.RPDO1_DEFAULT.pack(0x0F, 500))
    # The torque received before SYNC k is latched at SYNC k, so the axis has
    # not moved by SYNC k, and the applied torque is seen one SYNC later.
    out = node.on_frame(SYNC, b"")
    assert status_of(out)[1] == 0
    theta_after_latch = node.axis.arm.theta_m
    out = node.on_frame(SYNC, b"")
    assert status_of(out)[1] == 500
    assert node.axis.arm.theta_m > theta_after_latch


def test_newest_rpdo_wins() -> None:
    node = enabled_node(dead_time_s=0.0)
    for torque in (100, 200, 300):
        node.on_frame(RPDO1, pdo.RPDO1_DEFAULT.pack(0x0F, torque))
    node.on_frame(SYNC, b"")
    assert status_of(node.on_frame(SYNC, b""))[1] == 300


def test_torque_only_in_operation_enabled() -> None:
    node = make_node(dead_time_s=0.0)
    node.on_frame(0x000, bytes((0x01, NODE)))
    cycle(node, 0x06, 1000)
    cycle(node, 0x07, 1000)
    out = cycle(node, 0x07, 1000)
    assert status_of(out)[1] == 0 and node.axis.arm.theta_m == 0.0


@pytest.mark.parametrize("payload", [b"", b"\x0f", b"\x0f\x00\x10", b"\x0f\x00\x10\x00\x00"])
def test_rpdo_with_wrong_length_answers_emcy_and_keeps_running(payload: bytes) -> None:
    node = enabled_node(dead_time_s=0.0)
    cycle(node, 0x0F, 250)
    out = node.on_frame(RPDO1, payload)
    assert len(out) == 1 and out[0][0] == EMCY
    e = emcy.Emergency.decode(out[0][1])
    assert e.error_code == emcy.PDO_LENGTH and e.error_register & emcy.ER_COMMUNICATION
    # The old command stays in force, the drive stays enabled and keeps cycling.
    frames = node.on_frame(SYNC, b"")
    sw, torque = status_of(frames)
    assert cia402.state_from_statusword(sw) == State.OPERATION_ENABLED
    assert torque == 250
    assert node.stats["malformed_rpdo"] == 1
    assert sw & cia402.SW_WARNING  # error register set


@pytest.mark.parametrize("cob_id", [0x123, 0x202, 0x601, 0x7FF, 0x182])
def test_unknown_cob_ids_are_ignored(cob_id: int) -> None:
    node = enabled_node()
    assert node.on_frame(cob_id, b"\x01\x02\x03") == []
    assert node.sm.state == State.OPERATION_ENABLED
    assert node.stats["ignored_frames"] == 1


@pytest.mark.parametrize("payload", [b"", b"\x01", b"\x07\x01", b"\x01\x80", b"\x01\x01\x00"])
def test_malformed_nmt_is_ignored(payload: bytes) -> None:
    node = enabled_node()
    assert node.on_frame(0x000, payload) == []
    assert node.nmt_state == NmtState.OPERATIONAL


def test_invalid_controlword_leaves_a_defined_state() -> None:
    node = make_node()
    node.on_frame(0x000, bytes((0x01, NODE)))
    out = cycle(node, 0x0F)  # enable operation from SWITCH ON DISABLED: no such transition
    sw, _ = status_of(out)
    assert cia402.state_from_statusword(sw) == State.SWITCH_ON_DISABLED
    assert node.stats["controlword_ignored"] == 1


def test_nmt_stop_silences_pdos_and_reset_reboots() -> None:
    node = enabled_node()
    node.on_frame(0x000, bytes((0x02, NODE)))
    assert [i for i, _ in node.on_frame(SYNC, b"")] in ([], [HB])
    out = node.on_frame(0x000, bytes((0x81, NODE)))
    assert out == [(HB, b"\x00")]
    assert node.nmt_state == NmtState.PRE_OPERATIONAL
    assert node.sm.state == State.SWITCH_ON_DISABLED


def test_nmt_for_another_node_is_ignored() -> None:
    node = enabled_node()
    node.on_frame(0x000, bytes((0x02, 5)))
    assert node.nmt_state == NmtState.OPERATIONAL


def test_quick_stop_brakes_then_disables() -> None:
    node = enabled_node(dead_time_s=0.0)
    for _ in range(200):
        cycle(node, 0x0F, 800)
    assert node.axis.motor_velocity_rad_s > 1.0
    cycle(node, 0x02)
    assert node.sm.state == State.QUICK_STOP_ACTIVE
    for _ in range(4000):
        node.on_frame(SYNC, b"")
        if node.sm.state != State.QUICK_STOP_ACTIVE:
            break
    assert node.sm.state == State.SWITCH_ON_DISABLED
    assert abs(node.axis.motor_velocity_rad_s) < 0.5


def test_missing_rpdos_are_counted_and_raise_emcy() -> None:
    node = enabled_node()
    out: list[tuple[int, bytes]] = []
    for _ in range(node.rpdo_miss_limit):
        out += node.on_frame(SYNC, b"")
    assert node.stats["rpdo_missed"] == node.rpdo_miss_limit
    codes = [emcy.Emergency.decode(d).error_code for i, d in out if i == EMCY]
    assert codes == [emcy.RPDO_TIMEOUT]


def test_heartbeat_every_100_ms_of_simulated_time() -> None:
    node = make_node()
    beats = sum(1 for _ in range(4000) for i, _ in node.on_frame(SYNC, b"") if i == HB)
    assert beats == 10  # 4000 cycles x 250 us = 1 s
