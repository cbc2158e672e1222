"""The lean cycle: each fast path gives the same bits as the plain one it replaces.

The laws step their controllers with floats and no state copies
(:meth:`bench.design.discrete.Stepper.step_scalar`), the drive's PDOs are
packed and unpacked by plans compiled from the mapping, the plant is stepped
without per-step allocations. Each test drives the fast path and a reference
(the straightforward array code, or the generic encoder) with the same inputs
and compares exact values; a cache is tested where it must follow a change (a
PDO remapped by SDO packs the new objects from the next SYNC on).
"""

from __future__ import annotations

import math
import struct

import numpy as np
import pytest

from bench.controller.__main__ import CycleTimer
from bench.controller.laws import CascadeLaw, ControllerSpec
from bench.controller.master import ArmAccelerationEstimator
from bench.design import catalog
from bench.design.discrete import DiscreteSS, Stepper
from bench.design.names import LAWS
from drive_emulator.axis import Axis
from drive_emulator.node import DriveNode
from drive_emulator.plant import Load, arm_params, state_space, zoh
from drive_emulator.runner import SyncPeriods
from drive_emulator.sensors import Encoder, wrap_int32
from protocols import sdo

N_INPUTS = 10_000


@pytest.fixture(scope="module")
def specs() -> dict[str, ControllerSpec]:
    return {law: catalog.build(law, Load.KG15) for law in LAWS}


class ReferenceLaw:
    """The cascade stepped with arrays (``Stepper.step``), the state saved and restored
    by copies: the plain form of :class:`CascadeLaw`."""

    def __init__(self, spec: ControllerSpec, max_torque_nm: float) -> None:
        self.spec, self.max_torque_nm = spec, max_torque_nm
        self.cp, self.cv = Stepper(spec.cp), Stepper(spec.cv)
        self.ff = Stepper(spec.ff) if spec.ff else None
        self.u = np.zeros(1)

    def update(self, r: float, n_theta_a: float, w_m: float, n_acc_a: float) -> tuple[
            float, float, float, float]:
        u = self.u
        if self.ff is not None:
            u[0] = r
            r_arm, w_ff, tau_ff = self.ff.step(u)
        else:
            r_arm, w_ff, tau_ff = r, 0.0, 0.0
        u[0] = r_arm - n_theta_a
        w_ref = float(self.cp.step(u)[0]) + w_ff
        u[0] = w_ref - w_m
        x_before = self.cv.x
        tau = float(tau_ff + self.cv.step(u)[0] - self.spec.afb_gain * n_acc_a)
        clamped = max(-self.max_torque_nm, min(self.max_torque_nm, tau))
        if clamped != tau:
            self.cv.x = x_before
        return clamped, float(r_arm), float(w_ref), float(tau_ff)


def _bits(*values: float) -> bytes:
    """The values' IEEE bits: ``==`` would take -0.0 for 0.0."""
    return struct.pack(f"<{len(values)}d", *values)


def _inputs(seed: int) -> np.ndarray:
    """Random law inputs over many decades, with runs that saturate the torque and
    a start at rest, where signed zeros go through the law."""
    rng = np.random.default_rng(seed)
    x = rng.standard_normal((N_INPUTS, 4)) * 10.0 ** rng.integers(-4, 3, (N_INPUTS, 1))
    x[N_INPUTS // 2: N_INPUTS // 2 + 300] *= 1e4  # a stretch at the torque limit
    zeros = rng.random((200, 4))
    x[:200][zeros < 0.4] = 0.0
    x[:200][zeros > 0.7] = -0.0
    return x


@pytest.mark.parametrize("law", LAWS)
def test_a_law_s_fast_step_equals_its_reference_step_bit_for_bit(
        specs: dict[str, ControllerSpec], law: str) -> None:
    spec = specs[law]
    fast, ref = CascadeLaw(spec, 3.8), ReferenceLaw(spec, 3.8)
    clamped = 0
    for k, (r, n_theta_a, w_m, n_acc_a) in enumerate(_inputs(LAWS.index(law)).tolist()):
        tau = fast.update(k * 250e-6, r, n_theta_a, w_m, n_acc_a)
        want = ref.update(r, n_theta_a, w_m, n_acc_a)
        assert _bits(tau, fast.r_arm, fast.w_ref, fast.tau_ff) == _bits(*want), f"cycle {k}"
        clamped += abs(tau) == 3.8
    for name in ("cp", "cv", "ff"):
        a, b = getattr(fast, f"_{name}"), getattr(ref, name)
        if a is not None:
            assert a.x.tobytes() == b.x.tobytes(), name
    assert clamped > 50, "the inputs never drove the law to its torque limit"


def test_step_scalar_and_undo_match_step_and_a_restored_state() -> None:
    rng = np.random.default_rng(7)
    sys = DiscreteSS(rng.standard_normal((4, 4)) * 0.3, rng.standard_normal((4, 1)),
                     rng.standard_normal((1, 4)), rng.standard_normal((1, 1)), 1e-3)
    fast, ref = Stepper(sys), Stepper(sys)
    inputs = rng.standard_normal(N_INPUTS)
    inputs[::50] = 0.0
    inputs[::70] = -0.0
    for k, u in enumerate(inputs.tolist()):
        y = fast.step_scalar(u)
        saved = ref.x
        assert _bits(y) == _bits(float(ref.step(np.array([u]))[0]))
        if k % 7 == 0:
            fast.undo()
            ref.x = saved
        assert fast.x.tobytes() == ref.x.tobytes()


def test_a_pure_gain_steps_as_a_product() -> None:
    gain = DiscreteSS(np.zeros((0, 0)), np.zeros((0, 1)), np.zeros((1, 0)),
                      np.array([[2.5]]), 1e-3)
    st = Stepper(gain)
    assert st.step_scalar(3.0) == 7.5
    assert st.step_scalar(-1.0) == -2.5
    assert len(st.x) == 0
    ref = Stepper(gain)
    for d in (2.5, -2.5, 0.0, -0.0, 1e-300):
        st._gain = d  # the same product as the array step's, signed zeros included
        ref._m[0, 0] = d
        for u in (0.0, -0.0, 1.0, -1e-310, 3.3e-5, 1e300):
            assert _bits(st.step_scalar(u)) == _bits(float(ref.step(np.array([u]))[0]))


@pytest.mark.parametrize("load", list(Load))
def test_the_plant_s_cycle_equals_the_plain_product_bit_for_bit(load: Load) -> None:
    axis = Axis(arm_params(load))
    assert axis._fast
    a, b = state_space(axis.params)
    ad, bd = zoh(a, b, axis.config.ts_s)
    m = np.hstack([ad, bd[:, :1]])
    x, line = np.zeros(6), [0.0]  # one cycle of dead time
    rng = np.random.default_rng(3)
    for k, tau in enumerate((rng.standard_normal(N_INPUTS) * 2.0).tolist()):
        if k == N_INPUTS // 2:
            # A state set from outside between two cycles is the one integrated.
            x = rng.standard_normal(6)
            axis.arm.x = x.copy()
        axis.cycle(tau)
        line.append(max(-3.8, min(3.8, tau)))
        x = m @ np.append(x, line.pop(0))
        assert axis.arm.x.tobytes() == x.tobytes(), f"cycle {k}"
        if k == 100:
            x = np.array([0.0, -0.0, 0.0, -0.0, 0.0, -0.0])  # at rest: signed zeros
            axis.arm.x = x.copy()
    assert axis.counts() == (axis.motor_counts, axis.arm_counts)


def test_encoder_counts_wrap_as_a_32_bit_counter() -> None:
    enc = Encoder(2**20)
    turn = 2.0 * math.pi
    for revs in (0.0, 1e-9, -1e-9, 2047.999, 2048.0, 2048.5, -2048.0, -2048.001, 1e6, -1e6):
        angle = revs * turn
        assert enc.counts(angle) == wrap_int32(math.floor(angle * (2**20 / turn)))


def test_the_acceleration_estimate_equals_its_steps() -> None:
    # update() inlines lowpass_step: the same estimate, bit for bit, wrap-around included.
    fast = ArmAccelerationEstimator(250e-6, 50.0, 2**20)
    ref = ArmAccelerationEstimator(250e-6, 50.0, 2**20)
    fast.reset(2**31 - 50)
    ref.reset(2**31 - 50)
    last, last_step = 2**31 - 50, 0
    rng = np.random.default_rng(5)
    counts = 2**31 - 50
    for step in rng.integers(-40, 41, N_INPUTS).tolist():
        counts = wrap_int32(counts + step)
        d = wrap_int32(counts - last)
        want = ref.lowpass_step((d - last_step) * ref._scale)
        last, last_step = counts, d
        assert fast.update(counts) == want


# -- the drive's TPDO plans follow the mapping ------------------------------

SDO_RX, SDO_TX, SYNC_ID, TPDO1 = 0x601, 0x581, 0x080, 0x181


def _sdo(node: DriveNode, frame: bytes) -> bytes:
    answers = [d for c, d in node.on_frame(SDO_RX, frame) if c == SDO_TX]
    assert len(answers) == 1, answers
    return answers[0]


def _write(node: DriveNode, index: int, sub: int, value: int, size: int) -> None:
    answer = _sdo(node, sdo.encode_expedited_download(index, sub, value.to_bytes(size, "little")))
    assert answer[0] == 0x60, f"0x{index:04X}:{sub} refused: {answer.hex()}"


def _read(node: DriveNode, index: int, sub: int, size: int, signed: bool) -> int:
    decoded = sdo.decode_response(_sdo(node, sdo.encode_upload_request(index, sub)))
    assert isinstance(decoded, sdo.UploadResponse)
    return int.from_bytes(decoded.data[:size], "little", signed=signed)


def _tpdo1_at_sync(node: DriveNode) -> bytes:
    payloads = [d for c, d in node.on_frame(SYNC_ID, b"") if c == TPDO1]
    assert len(payloads) == 1
    return payloads[0]


def test_a_tpdo_remapped_by_sdo_packs_its_new_objects_from_the_next_sync() -> None:
    node = DriveNode(1, Axis(arm_params()), record=False)
    node.boot()
    node.on_frame(0x000, bytes((0x01, 1)))  # NMT start
    for cw in (0x06, 0x07, 0x0F):
        _write(node, 0x6040, 0, cw, 2)
    _write(node, 0x6071, 0, 300, 2)  # the arm moves: counts and velocity change
    for _ in range(20):
        node.on_frame(SYNC_ID, b"")
    default = _tpdo1_at_sync(node)
    assert default == struct.pack("<ii", _read(node, 0x6064, 0, 4, True),
                                  _read(node, 0x60E4, 1, 4, True))

    # CiA 301 remap in PRE-OPERATIONAL: statusword, velocity (live) and the torque
    # limit 0x6072 (a plain dictionary value), then started again.
    node.on_frame(0x000, bytes((0x80, 1)))
    _write(node, 0x1800, 1, 0x80000181, 4)
    _write(node, 0x1A00, 0, 0, 1)
    _write(node, 0x1A00, 1, 0x60410010, 4)
    _write(node, 0x1A00, 2, 0x606C0020, 4)
    _write(node, 0x1A00, 3, 0x60720010, 4)
    _write(node, 0x1A00, 0, 3, 1)
    _write(node, 0x1800, 1, 0x00000181, 4)
    _write(node, 0x6072, 0, 1234, 2)
    node.on_frame(0x000, bytes((0x01, 1)))
    remapped = _tpdo1_at_sync(node)
    assert remapped == struct.pack("<HiH", _read(node, 0x6041, 0, 2, False),
                                   _read(node, 0x606C, 0, 4, True), 1234)
    _write(node, 0x6072, 0, 2000, 2)  # a plain object's new value, at the next SYNC
    assert _tpdo1_at_sync(node)[-2:] == struct.pack("<H", 2000)

    # Reset communication: the default mapping again, from the next SYNC on.
    node.on_frame(0x000, bytes((0x82, 1)))
    node.on_frame(0x000, bytes((0x01, 1)))
    again = _tpdo1_at_sync(node)
    assert len(again) == 8
    assert again == struct.pack("<ii", _read(node, 0x6064, 0, 4, True),
                                _read(node, 0x60E4, 1, 4, True))


# -- the loops' timing histograms ------------------------------------------------


def test_the_histograms_hold_what_a_bincount_over_every_bin_would() -> None:
    rng = np.random.default_rng(13)
    periods = SyncPeriods(250e-6)
    timer = CycleTimer()
    arrivals = np.cumsum(250e-6 + rng.exponential(20e-6, 10_000) * rng.integers(0, 2, 10_000))
    arrivals[5000] += 0.5  # one beyond the last bin
    for t in arrivals.tolist():
        periods.arrival(t)
    dev_us = np.abs(np.diff(arrivals)[1:] - 250e-6) * 1e6
    want = np.bincount(np.minimum((dev_us / 0.1).astype(np.int64), SyncPeriods._BINS),
                       minlength=SyncPeriods._BINS + 1)
    assert np.array_equal(periods._counts, want)
    intervals = rng.exponential(300e-6, 9000)
    for x in intervals.tolist():
        timer.add(x)
    want = np.bincount(np.minimum((intervals * 1e6).astype(np.int64), CycleTimer._BINS),
                       minlength=CycleTimer._BINS + 1)
    assert np.array_equal(timer._counts, want)
