"""The drive node's CiA 301 services and CiA 402 drive function, frame by frame.

Request and response bytes are written out where the node adds behaviour to
the pure SDO server of tests/test_sdo.py: live objects, guards that depend on
the NMT or CiA 402 state, PDO remapping, timers on both clocks, EMCY with
0x1001 / 0x1003, the option codes and the modes.
"""

from __future__ import annotations

import struct

import pytest

from drive_emulator.axis import Axis, AxisConfig
from drive_emulator.cia402_drive import STANDSTILL_RAD_S
from drive_emulator.node import DriveNode, NodeClock
from drive_emulator.plant import Load, arm_params
from protocols import cia402, emcy, pdo, sdo
from protocols.cia402 import Mode, State
from protocols.nmt import NmtState
from protocols.od import load_default

NODE = 1
SYNC, RPDO1, TPDO1, TPDO2, TPDO3, EMCY, HB = 0x080, 0x201, 0x181, 0x281, 0x381, 0x081, 0x701
SDO_RX, SDO_TX = 0x601, 0x581
Frames = list[tuple[int, bytes]]


def h(text: str) -> bytes:
    return bytes.fromhex(text)


def make_node(clock: NodeClock = NodeClock.LOCKSTEP, **axis: float) -> DriveNode:
    node = DriveNode(NODE, Axis(arm_params(), AxisConfig(**axis)), record=False,  # type: ignore[arg-type]
                     clock=clock)
    node.boot(0.0)
    return node


def request(node: DriveNode, frame: bytes, now_s: float | None = None) -> Frames:
    return node.on_frame(SDO_RX, frame, now_s)


def response(node: DriveNode, frame: bytes, now_s: float | None = None) -> bytes:
    sdo_frames = [d for i, d in request(node, frame, now_s) if i == SDO_TX]
    assert len(sdo_frames) == 1, sdo_frames
    return sdo_frames[0]


def write(node: DriveNode, index: int, sub: int, value: int, size: int,
          signed: bool = False) -> bytes:
    return response(node, sdo.encode_expedited_download(
        index, sub, value.to_bytes(size, "little", signed=signed)))


def write_ok(node: DriveNode, index: int, sub: int, value: int, size: int,
             signed: bool = False) -> None:
    answer = write(node, index, sub, value, size, signed)
    assert answer == bytes([0x60, index & 0xFF, index >> 8, sub]) + bytes(4), answer.hex()


def read(node: DriveNode, index: int, sub: int = 0, signed: bool = False) -> int:
    answer = response(node, sdo.encode_upload_request(index, sub))
    decoded = sdo.decode_response(answer)
    assert isinstance(decoded, sdo.UploadResponse) and decoded.expedited, decoded
    return int.from_bytes(decoded.data, "little", signed=signed)


def start(node: DriveNode) -> Frames:
    return node.on_frame(0x000, bytes((0x01, NODE)))


def sync(node: DriveNode, count: int = 1) -> Frames:
    out: Frames = []
    for _ in range(count):
        out += node.on_frame(SYNC, b"")
    return out


def enable(node: DriveNode) -> None:
    for cw in (0x06, 0x07, 0x0F):
        write_ok(node, 0x6040, 0, cw, 2)
    assert node.sm.state == State.OPERATION_ENABLED


def abort_frame(index: int, sub: int, code: int) -> bytes:
    return sdo.encode_abort(index, sub, code)


# -- SDO on the node ----------------------------------------------------------


def test_the_default_process_data_of_design_is_the_eds_default() -> None:
    od = load_default(NODE)
    assert pdo.from_od(od, 0x1600) == pdo.RPDO1_DEFAULT
    assert pdo.from_od(od, 0x1A00) == pdo.TPDO1_DEFAULT
    assert pdo.from_od(od, 0x1A01) == pdo.TPDO2_DEFAULT



def test_sdo_upload_and_download_frames() -> None:
    node = make_node()
    assert request(node, h("40 00 10 00 00 00 00 00")) == [(SDO_TX, h("43 00 10 00 92 01 02 00"))]
    assert request(node, h("2B 17 10 00 F4 01 00 00")) == [(SDO_TX, h("60 17 10 00 00 00 00 00"))]
    assert request(node, h("40 17 10 00 00 00 00 00")) == [(SDO_TX, h("4B 17 10 00 F4 01 00 00"))]
    assert node.heartbeat_ms == 500


def test_sdo_in_stopped_is_silent_and_short_frames_are_ignored() -> None:
    node = make_node()
    node.on_frame(0x000, bytes((0x02, NODE)))
    assert request(node, h("40 00 10 00 00 00 00 00")) == []
    node.on_frame(0x000, bytes((0x80, NODE)))
    assert request(node, h("40 00 10 00 00 00 00")) == []  # 7 bytes
    assert node.stats["sdo_bad_length"] == 1
    assert request(node, h("E0 00 10 00 00 00 00 00")) == [(SDO_TX, h("80 00 00 00 01 00 04 05"))]


def test_live_objects_by_sdo() -> None:
    node = make_node(dead_time_s=0.0)
    assert read(node, 0x6041) == 0x0240  # SWITCH ON DISABLED, remote
    assert read(node, 0x6061, signed=True) == 10
    enable(node)
    assert read(node, 0x6041) & 0x6F == 0x27
    write_ok(node, 0x6071, 0, 300, 2, signed=True)
    sync(node, 200)
    assert read(node, 0x6077, signed=True) == 300
    assert read(node, 0x6064, signed=True) == node.axis.motor_counts > 0
    assert read(node, 0x60E4, 1, signed=True) == node.axis.arm_counts > 0
    assert read(node, 0x606C, signed=True) > 0


def test_controlword_by_sdo_acts_at_once() -> None:
    node = make_node()
    write_ok(node, 0x6040, 0, 0x06, 2)
    assert node.sm.state == State.READY_TO_SWITCH_ON  # no SYNC needed
    assert read(node, 0x6040) == 0x06


# -- NMT ------------------------------------------------------------------------


def test_reset_communication_restores_comm_objects_only() -> None:
    node = make_node()
    write_ok(node, 0x1017, 0, 500, 2)
    write_ok(node, 0x605A, 0, 6, 2, signed=True)
    write_ok(node, 0x6040, 0, 0x06, 2)
    assert node.on_frame(0x000, bytes((0x82, NODE))) == [(HB, b"\x00")]
    assert node.nmt_state == NmtState.PRE_OPERATIONAL
    assert read(node, 0x1017) == 100
    assert read(node, 0x605A, signed=True) == 6
    assert node.sm.state == State.READY_TO_SWITCH_ON


def test_reset_node_restores_everything_and_the_plant() -> None:
    node = make_node()
    write_ok(node, 0x605A, 0, 6, 2, signed=True)
    write_ok(node, 0x2000, 0, 2, 1)
    assert node.axis.params.jl_kgm2 == arm_params(Load.KG10).jl_kgm2
    write_ok(node, 0x6040, 0, 0x06, 2)
    assert node.on_frame(0x000, bytes((0x81, NODE))) == [(HB, b"\x00")]
    assert read(node, 0x605A, signed=True) == 2 and read(node, 0x2000) == 0
    assert node.axis.params == arm_params(Load.KG15)
    assert node.sm.state == State.SWITCH_ON_DISABLED


def test_power_on_values_come_from_the_emulator_configuration() -> None:
    axis = Axis(arm_params(Load.KG12_5), AxisConfig(dead_time_s=500e-6, motor_counts_per_rev=4096))
    node = DriveNode(NODE, axis, heartbeat_ms=40, record=False)
    node.boot()
    assert (read(node, 0x1017), read(node, 0x2000), read(node, 0x2001), read(node, 0x2002, 1)) \
        == (40, 1, 500, 4096)
    write_ok(node, 0x2000, 0, 0, 1)
    node.on_frame(0x000, bytes((0x81, NODE)))
    assert read(node, 0x2000) == 1 and node.axis.params == arm_params(Load.KG12_5)


def test_leaving_operational_while_enabled_quick_stops() -> None:
    node = make_node()
    write_ok(node, 0x605A, 0, 6, 2, signed=True)  # stay in QUICK STOP ACTIVE
    start(node)
    enable(node)
    node.on_frame(0x000, bytes((0x80, NODE)))
    assert node.sm.state == State.QUICK_STOP_ACTIVE


def test_emcy_is_not_sent_in_stopped_but_recorded() -> None:
    node = make_node(clock=NodeClock.REALTIME)
    write_ok(node, 0x1016, 1, 0x7F0064, 4)
    node.on_frame(0x77F, b"\x05", 10.0)
    node.on_frame(0x000, bytes((0x02, NODE)), 10.01)
    assert [i for i, _ in node.poll(10.2)] in ([], [HB])
    assert node.sm.state == State.FAULT and node.stats["emcy_8130"] == 1
    node.on_frame(0x000, bytes((0x80, NODE)), 10.3)
    assert read(node, 0x1001) == 0x11 and read(node, 0x1003, 1) == emcy.HEARTBEAT_ERROR


# -- PDOs -----------------------------------------------------------------------


def test_remap_tpdo1_by_the_cia301_procedure() -> None:
    node = make_node()
    answers = [
        response(node, h("23 00 18 01 81 01 00 80")),  # invalidate
        response(node, h("2F 00 1A 00 00 00 00 00")),  # clear the count
        response(node, h("23 00 1A 01 10 00 41 60")),  # 0x6041, 16 bits
        response(node, h("23 00 1A 02 08 00 61 60")),  # 0x6061, 8 bits
        response(node, h("2F 00 1A 00 02 00 00 00")),  # count 2
        response(node, h("23 00 18 01 81 01 00 00")),  # valid again
    ]
    assert [a[0] for a in answers] == [0x60] * 6
    start(node)
    (tpdo1,) = [d for i, d in sync(node) if i == TPDO1]
    assert tpdo1 == h("40 02 0A")  # SWITCH ON DISABLED | remote, mode 10


def test_mapping_is_refused_outside_pre_operational() -> None:
    node = make_node()
    start(node)
    response(node, h("23 00 18 01 81 01 00 80"))  # invalidating is allowed
    assert response(node, h("2F 00 1A 00 00 00 00 00")) == abort_frame(0x1A00, 0, 0x08000022)
    assert node.od.get(0x1A00, 0) == 2  # rolled back


def test_restricted_and_duplicate_cob_ids_are_refused() -> None:
    node = make_node()
    assert write(node, 0x1802, 1, 0x701, 4) == abort_frame(0x1802, 1, 0x06090030)
    assert write(node, 0x1802, 1, 0x181, 4) == abort_frame(0x1802, 1, 0x06090030)  # TPDO1's
    write_ok(node, 0x1802, 1, 0x381, 4)
    assert write(node, 0x1800, 2, 252, 1) == abort_frame(0x1800, 2, 0x06090030)  # RTR only
    assert write(node, 0x1800, 3, 10, 2) == abort_frame(0x1800, 3, 0x06090030)  # valid PDO


def test_transmission_type_n_sends_every_nth_sync() -> None:
    node = make_node()
    write_ok(node, 0x1800, 2, 3, 1)
    start(node)
    frames = [sync(node) for _ in range(12)]
    assert [sum(1 for i, _ in f if i == TPDO1) for f in frames] == [0, 0, 1] * 4
    # TPDO2 keeps its own EDS default, type 4, on the same SYNC count.
    assert [sum(1 for i, _ in f if i == TPDO2) for f in frames] == [0, 0, 0, 1] * 3


def test_event_timer_and_inhibit_time_in_simulated_time() -> None:
    node = make_node()
    write_ok(node, 0x1800, 2, 255, 1)
    write_ok(node, 0x1800, 5, 1, 2)  # event timer 1 ms = 4 cycles
    write_ok(node, 0x1801, 1, 0x80000281, 4)
    write_ok(node, 0x1801, 2, 254, 1)
    write_ok(node, 0x1801, 3, 20, 2)  # inhibit 2 ms = 8 cycles
    write_ok(node, 0x1801, 1, 0x281, 4)
    # Event-driven PDOs go out on entering OPERATIONAL ...
    assert sorted(i for i, _ in start(node)) == [TPDO1, TPDO2]
    # ... then TPDO1 on its event timer, 1 ms of SYNC time.
    tpdo1 = [k for k in range(1, 13) if any(i == TPDO1 for i, _ in sync(node))]
    assert tpdo1 == [4, 8, 12]
    # TPDO2 on a change of the statusword at once, but not again within 2 ms.
    out = request(node, sdo.encode_expedited_download(0x6040, 0, b"\x06\x00"))
    assert [i for i, _ in out] == [SDO_TX, TPDO2]
    out = request(node, sdo.encode_expedited_download(0x6040, 0, b"\x07\x00"))
    assert [i for i, _ in out] == [SDO_TX]
    changes = [k for k in range(1, 13) if any(i == TPDO2 for i, _ in sync(node))]
    assert changes == [8]  # the change waited out the inhibit time


def test_asynchronous_rpdo_acts_on_reception() -> None:
    node = make_node()
    write_ok(node, 0x1400, 2, 255, 1)
    start(node)
    node.on_frame(RPDO1, pdo.RPDO1_DEFAULT.pack(0x06, 0))
    assert node.sm.state == State.READY_TO_SWITCH_ON  # no SYNC


def test_rpdo_deadline_monitoring() -> None:
    node = make_node()
    write_ok(node, 0x1400, 5, 1, 2)  # 1 ms
    start(node)
    node.on_frame(RPDO1, pdo.RPDO1_DEFAULT.pack(0x06, 0))
    codes = [emcy.Emergency.decode(d).error_code for i, d in sync(node, 12) if i == EMCY]
    assert codes == [emcy.RPDO_TIMEOUT]  # once, until the next RPDO
    node.on_frame(RPDO1, pdo.RPDO1_DEFAULT.pack(0x06, 0))
    assert not [i for i, _ in sync(node, 3) if i == EMCY]


def test_rpdo_values_outside_the_limits_are_dropped() -> None:
    node = make_node()
    for r in ("23 00 14 01 01 02 00 80", "2F 00 16 00 00 00 00 00", "23 00 16 01 10 00 72 60",
              "2F 00 16 00 01 00 00 00", "23 00 14 01 01 02 00 00"):
        assert response(node, h(r))[0] == 0x60
    start(node)
    node.on_frame(RPDO1, (5000).to_bytes(2, "little"))  # 0x6072 HighLimit is 3000
    sync(node)
    assert read(node, 0x6072) == 2992 and node.stats["rpdo_value_refused"] == 1
    node.on_frame(RPDO1, (1000).to_bytes(2, "little"))
    sync(node)
    assert read(node, 0x6072) == 1000 and node.axis.max_torque_nm == pytest.approx(1.27)


def test_sync_cob_id_can_move() -> None:
    node = make_node()
    # CAN-IDs CiA 301 restricts (NMT, LSS, SDO, heartbeat...) are refused.
    for restricted in (0x000, 0x07F, 0x101, 0x5FF, 0x601, 0x6E0, 0x701, 0x7FF):
        assert write(node, 0x1005, 0, restricted, 4) == abort_frame(0x1005, 0, 0x06090030)
    write_ok(node, 0x1005, 0, 0x6A0, 4)
    start(node)
    assert node.on_frame(SYNC, b"") == []
    assert {i for i, _ in node.on_frame(0x6A0, b"")} >= {TPDO1}
    assert TPDO2 in {i for _ in range(3) for i, _ in node.on_frame(0x6A0, b"")}
    assert write(node, 0x1005, 0, 0x40000080, 4) == abort_frame(0x1005, 0, 0x06090030)


# -- heartbeat on the wall clock -------------------------------------------------


def test_realtime_heartbeat_runs_without_sync() -> None:
    node = DriveNode(NODE, Axis(arm_params()), heartbeat_ms=50, record=False,
                     clock=NodeClock.REALTIME)
    assert node.boot(100.0) == [(HB, b"\x00")]
    assert node.poll(100.0) == [(HB, b"\x7f")]
    assert node.next_deadline_s() == pytest.approx(100.05)
    assert node.poll(100.049) == []
    assert node.poll(100.050) == [(HB, b"\x7f")]
    assert node.axis.time_s == 0.0  # the plant did not move


def test_lockstep_timers_do_not_see_the_wall_clock() -> None:
    node = make_node()
    assert node.poll(1e9) == [] and node.next_deadline_s() is not None
    assert [i for i, _ in sync(node)] == [HB]


def test_sdo_timeout_on_both_clocks() -> None:
    node = make_node()
    first = response(node, sdo.encode_upload_request(0x1008, 0))
    assert first[0] == 0x41
    frames = sync(node, 4004)  # 1 s of simulated time
    assert (SDO_TX, abort_frame(0x1008, 0, 0x05040000)) in frames
    rt = make_node(NodeClock.REALTIME)
    response(rt, sdo.encode_upload_request(0x1008, 0), 5.0)
    assert not [f for f in rt.poll(5.9) if f[0] == SDO_TX]
    assert (SDO_TX, abort_frame(0x1008, 0, 0x05040000)) in rt.poll(6.01)


def test_heartbeat_consumer_loss_faults_with_emcy_8130() -> None:
    node = make_node(NodeClock.REALTIME)
    enable(node)
    write_ok(node, 0x1016, 1, 0x7F << 16 | 100, 4)
    node.on_frame(0x77F, b"\x05", 1.0)  # first heartbeat: monitoring starts
    node.on_frame(0x77F, b"\x05", 1.09)
    assert [i for i, _ in node.poll(1.189)] in ([], [HB])
    out = node.poll(1.191)
    assert (EMCY, h("30 81 11 00 00 00 00 00")) in out
    assert node.sm.state == State.FAULT  # at standstill the reaction is over at once
    assert read(node, 0x1001) == 0x11 and read(node, 0x603F) == 0x8130
    assert read(node, 0x1003, 0) == 1 and read(node, 0x1003, 1) == 0x8130
    assert node.statusword & cia402.SW_FAULT and node.statusword & cia402.SW_WARNING
    # Fault reset: transition 15, EMCY "error reset", 0x1001 / 0x603F clear, history kept.
    write_ok(node, 0x1016, 1, 0, 4)
    write_ok(node, 0x6040, 0, 0x00, 2)
    out = request(node, sdo.encode_expedited_download(0x6040, 0, b"\x80\x00"), 1.3)
    assert out[0][0] == SDO_TX and (EMCY, bytes(8)) in out
    assert node.sm.state == State.SWITCH_ON_DISABLED
    assert read(node, 0x1001) == 0 and read(node, 0x603F) == 0 and read(node, 0x1003, 0) == 1


def test_consumer_refuses_its_own_node_id() -> None:
    node = make_node()
    assert write(node, 0x1016, 1, NODE << 16 | 100, 4) == abort_frame(0x1016, 1, 0x06040043)


# -- CiA 402 ----------------------------------------------------------------------


def run_velocity(node: DriveNode, counts_s: int, cycles: int) -> None:
    write_ok(node, 0x60FF, 0, counts_s, 4, signed=True)
    sync(node, cycles)


def csv_node(**axis: float) -> DriveNode:
    node = make_node(dead_time_s=0.0, **axis)
    write_ok(node, 0x6060, 0, 9, 1, signed=True)
    enable(node)
    return node


def test_modes_follow_0x6060_and_refuse_unsupported() -> None:
    node = make_node()
    for mode in (8, 9, -1, 10):
        write_ok(node, 0x6060, 0, mode, 1, signed=True)
        assert read(node, 0x6061, signed=True) == mode
    assert write(node, 0x6060, 0, 1, 1) == abort_frame(0x6060, 0, 0x06090030)
    assert read(node, 0x6061, signed=True) == 10 and read(node, 0x6060, signed=True) == 10
    assert read(node, 0x6502) == 0x00010380


def test_csv_tracks_the_target_velocity() -> None:
    node = csv_node()
    run_velocity(node, 200_000, 2000)
    assert read(node, 0x606C, signed=True) == pytest.approx(200_000, rel=0.05)
    assert node.statusword & cia402.SW_TARGET_REACHED


def test_csp_holds_and_moves() -> None:
    node = make_node(dead_time_s=0.0)
    write_ok(node, 0x6060, 0, 8, 1, signed=True)
    enable(node)
    write_ok(node, 0x607A, 0, 500, 4, signed=True)
    sync(node, 6000)
    assert abs(read(node, 0x6064, signed=True) - 500) <= 5
    assert node.statusword & cia402.SW_TARGET_REACHED


def test_a_mode_switch_while_enabled_is_bumpless() -> None:
    node = csv_node()
    run_velocity(node, 100_000, 2000)
    torque = read(node, 0x6077, signed=True)
    write_ok(node, 0x6071, 0, torque, 2, signed=True)
    write_ok(node, 0x6060, 0, 10, 1, signed=True)  # to CST at the torque in force
    sync(node, 2)
    assert abs(read(node, 0x6077, signed=True) - torque) <= 2
    write_ok(node, 0x6060, 0, 9, 1, signed=True)  # and back to CSV
    sync(node, 2)
    assert abs(read(node, 0x6077, signed=True) - torque) <= 5


def test_halt_brakes_and_holds_in_operation_enabled() -> None:
    node = csv_node()
    run_velocity(node, 300_000, 2000)
    write_ok(node, 0x6040, 0, 0x010F, 2)
    sync(node, 3000)
    assert node.sm.state == State.OPERATION_ENABLED
    assert abs(node.axis.motor_velocity_rad_s) < STANDSTILL_RAD_S
    assert node.statusword & cia402.SW_TARGET_REACHED
    write_ok(node, 0x6040, 0, 0x000F, 2)
    sync(node, 2000)
    assert read(node, 0x606C, signed=True) == pytest.approx(300_000, rel=0.05)


def test_disable_operation_slows_down_first_with_option_1() -> None:
    node = csv_node()
    run_velocity(node, 300_000, 2000)
    write_ok(node, 0x6040, 0, 0x0007, 2)  # transition 5, 0x605C = 1 (default)
    assert node.sm.state == State.OPERATION_ENABLED  # braking first
    braking = 0
    while node.sm.state == State.OPERATION_ENABLED and braking < 4000:
        sync(node)
        braking += 1
    assert node.sm.state == State.SWITCHED_ON and braking > 10
    assert abs(node.axis.motor_velocity_rad_s) < STANDSTILL_RAD_S


def test_shutdown_with_option_0_coasts_at_once() -> None:
    node = csv_node()
    run_velocity(node, 300_000, 2000)
    write_ok(node, 0x6040, 0, 0x0006, 2)  # transition 8, 0x605B = 0
    assert node.sm.state == State.READY_TO_SWITCH_ON
    sync(node)
    assert node.drive.torque(0, 0, 0, 0, 10.0, 3.8) == 0.0


@pytest.mark.parametrize(("option", "final"), [(0, State.SWITCH_ON_DISABLED),
                                               (2, State.SWITCH_ON_DISABLED),
                                               (7, State.QUICK_STOP_ACTIVE)])
def test_quick_stop_options(option: int, final: State) -> None:
    node = csv_node()
    write_ok(node, 0x605A, 0, option, 2, signed=True)
    run_velocity(node, 300_000, 2000)
    write_ok(node, 0x6040, 0, 0x0002, 2)
    sync(node, 3000)
    assert node.sm.state == final
    if option:
        assert abs(node.axis.motor_velocity_rad_s) < STANDSTILL_RAD_S


def test_fault_reaction_option_0_goes_to_fault_at_once() -> None:
    node = csv_node()
    write_ok(node, 0x605E, 0, 0, 2, signed=True)
    run_velocity(node, 300_000, 2000)
    node.raise_fault(emcy.HEARTBEAT_ERROR)
    assert node.sm.state == State.FAULT
    assert abs(node.axis.motor_velocity_rad_s) > STANDSTILL_RAD_S  # coasting


def test_a_mode_change_waits_for_the_end_of_a_quick_stop() -> None:
    node = csv_node()
    write_ok(node, 0x605A, 0, 6, 2, signed=True)
    run_velocity(node, 300_000, 2000)
    write_ok(node, 0x6040, 0, 0x0002, 2)
    write_ok(node, 0x6060, 0, 10, 1, signed=True)
    assert node.mode == Mode.CYCLIC_SYNC_VELOCITY
    write_ok(node, 0x6040, 0, 0x0000, 2)  # transition 12
    assert node.mode == Mode.CYCLIC_SYNC_TORQUE


def test_voltage_mode_turns_the_motor_and_clamps_to_the_supply() -> None:
    node = make_node(dead_time_s=0.0)
    write_ok(node, 0x6060, 0, -1, 1, signed=True)
    enable(node)
    write_ok(node, 0x6071, 0, 6000, 2, signed=True)  # 6 V
    sync(node, 12000)
    # Steady state: Kt (V - Kt w) / R = D w, D the viscous damping seen at the motor.
    p, r, kt = node.axis.params, 0.5, 0.06
    damping = p.dm_nms_per_rad + (p.da_nms_per_rad + p.dl_nms_per_rad) / p.n**2
    w_ss = kt * 6.0 / r / (kt * kt / r + damping)
    assert node.axis.motor_velocity_rad_s == pytest.approx(w_ss, rel=0.02)
    write_ok(node, 0x6071, 0, 30000, 2, signed=True)  # 30 V, above the 24 V supply
    sync(node, 2)
    assert node.statusword & cia402.SW_INTERNAL_LIMIT


def test_plant_objects_only_while_the_power_stage_is_off() -> None:
    node = make_node()
    enable(node)
    assert write(node, 0x2000, 0, 1, 1) == abort_frame(0x2000, 0, 0x08000022)
    write_ok(node, 0x6040, 0, 0x0000, 2)
    write_ok(node, 0x2000, 0, 1, 1)
    write_ok(node, 0x2001, 0, 0, 4)
    write_ok(node, 0x2002, 1, 4096, 4)
    assert response(node, sdo.encode_expedited_download(0x2003, 0, struct.pack("<f", 0.1)))[0] \
        == 0x60
    axis = node.axis
    assert axis.params.jl_kgm2 == arm_params(Load.KG12_5).jl_kgm2
    assert axis.config.dead_time_s == 0.0 and axis.motor_encoder.counts_per_rev == 4096
    assert axis.params.coulomb_nm == pytest.approx(0.1)


def test_lockstep_is_deterministic_with_sdo_traffic() -> None:
    def script() -> Frames:
        node = make_node()
        out = node.boot()
        out += request(node, sdo.encode_expedited_download(0x6060, 0, b"\x09"))
        start(node)
        for cw in (0x06, 0x07, 0x0F):
            out += node.on_frame(RPDO1, pdo.RPDO1_DEFAULT.pack(cw, 0)) + sync(node)
        velocity = (50_000).to_bytes(4, "little")
        out += request(node, sdo.encode_expedited_download(0x60FF, 0, velocity))
        out += sync(node, 500)
        out += request(node, sdo.encode_upload_request(0x1008, 0)) + sync(node, 4100)
        return out

    assert script() == script()


# -- EMCY: inhibit time, COB-ID, generic error bit ---------------------------------


def test_emcy_inhibit_time_spaces_and_coalesces_a_flood() -> None:
    node = DriveNode(NODE, Axis(arm_params()), record=False, clock=NodeClock.REALTIME)
    node.boot(10.0)
    assert read(node, 0x1015) == 100  # 10 ms in units of 100 us (the EDS default)
    node.on_frame(0x000, bytes([0x01, NODE]), 10.0)
    sent = []
    for k in range(200):  # 200 short RPDOs in 20 ms
        now = 10.0 + k * 1e-4
        sent += [(now, d) for i, d in node.on_frame(RPDO1, b"\x06", now) if i == EMCY]
        sent += [(now, d) for i, d in node.poll(now) if i == EMCY]
    # The first at once, one waiting copy every 10 ms; the rest coalesced into it.
    assert [t for t, _ in sent] == pytest.approx([10.0, 10.01])
    assert all(emcy.Emergency.decode(d).error_code == emcy.PDO_LENGTH for _, d in sent)
    assert read(node, 0x1003) == 3 and node.stats["emcy_coalesced"] == 197
    assert node.next_deadline_s() == pytest.approx(10.02)  # the third one waits
    assert [i for i, _ in node.poll(10.02)] == [EMCY]
    write_ok(node, 0x1015, 0, 0, 2)
    node.on_frame(0x000, bytes([0x01, NODE]), 10.02)
    flood = [i for k in range(20) for i, _ in node.on_frame(RPDO1, b"\x06", 10.03 + k * 1e-4)]
    assert flood.count(EMCY) == 20  # inhibit time 0: one EMCY per error, as before


def test_emcy_cob_id_rules_and_generic_error_bit() -> None:
    node = make_node()
    assert read(node, 0x1014) == 0x80 + NODE
    # The CAN-ID of a valid EMCY object does not change; restricted ones never.
    assert write(node, 0x1014, 0, 0x0A0, 4) == abort_frame(0x1014, 0, 0x06090030)
    write_ok(node, 0x1014, 0, 0x80000000 | 0x81, 4)
    for restricted in (0x000, 0x07F, 0x5FF, 0x601, 0x701):
        assert write(node, 0x1014, 0, restricted, 4) == abort_frame(0x1014, 0, 0x06090030)
    assert write(node, 0x1014, 0, 0x181, 4) == abort_frame(0x1014, 0, 0x06090030)  # TPDO1's
    write_ok(node, 0x1014, 0, 0x0A0, 4)
    start(node)
    out = node.on_frame(RPDO1, b"\x06")
    (frame,) = [d for i, d in out if i == 0x0A0]
    e = emcy.Emergency.decode(frame)
    assert e.error_register & emcy.ER_GENERIC and read(node, 0x1001) & emcy.ER_GENERIC
    # Invalid (bit 31): no EMCY frame, the error still in 0x1001 / 0x1003.
    write_ok(node, 0x1014, 0, 0x800000A0, 4)
    write_ok(node, 0x1015, 0, 0, 2)
    assert not [i for i, _ in node.on_frame(RPDO1, b"\x06") if i in (0x0A0, EMCY)]
    assert read(node, 0x1003) == 2  # recorded without a frame
