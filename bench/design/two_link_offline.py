"""The two-link bench loop without the bus: the same discrete loop, in one process.

What the bench does in lockstep, cycle by cycle, from the cycle the master
first runs its law (both drives OPERATION ENABLED, the arm at rest hanging
down): at SYNC k the drives sample the joint encoders (2^20 counts/rev), the
master computes ``u_k = K(F(q*)(t_k) - q_k)`` (``F`` the law's reference
filter, if it has one), rounds it to 10 mV and sends it;
the drives latch it at SYNC k+1 and the plant integrates [k+1, k+2] with it.
Used to check a bench run count for count and to predict results quickly.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from bench.controller.mimo import MimoLaw, MimoSpec
from bench.two_link_reference import (
    VOLT_PER_COUNT,
    JointReference,
    counts_to_rad,
    volts_to_command,
)
from drive_emulator.sensors import ARM_COUNTS_PER_REV, Encoder
from drive_emulator.two_link import TwoLinkArm, TwoLinkParams


@dataclass
class OfflineRun:
    """Per-cycle arrays (cycle k of the law): time (s), references (rad), joint counts,
    commands (0x6071 counts), true angles (rad) and armature currents (A)."""

    t_s: np.ndarray
    ref_rad: np.ndarray
    counts: np.ndarray
    command: np.ndarray
    q_rad: np.ndarray
    current_a: np.ndarray


def simulate(spec: MimoSpec, params: TwoLinkParams, reference: JointReference,
             cycles: int, m2_step: tuple[float, float] | None = None,
             substeps: int = 1) -> OfflineRun:
    """Run the bench's discrete loop for ``cycles`` cycles.

    Parameters
    ----------
    spec : the controller
    params : the arm
    reference : ``t -> (q1*, q2*)`` (rad), t from the law's first cycle
    cycles : how many
    m2_step : (time s, new m2 kg): the gripper's mass changes at that time
    substeps : RK4 sub-steps per cycle, at least
    """
    ts = spec.ts_s
    arm = TwoLinkArm(params, ts, substeps)
    enc = Encoder(ARM_COUNTS_PER_REV)
    law = MimoLaw(spec)
    latched = (0.0, 0.0)  # the command in force over the cycle being integrated
    out = {k: np.zeros((cycles, 2)) for k in ("ref", "counts", "cmd", "q", "i")}
    t = np.arange(cycles) * ts
    stepped = False
    for k in range(cycles):
        c = (enc.counts(arm.x[0]), enc.counts(arm.x[2]))
        r = reference(k * ts)
        rf = law.reference(r)
        u = law.update((rf[0] - counts_to_rad(c[0]), rf[1] - counts_to_rad(c[1])))
        cmd = (volts_to_command(u[0]), volts_to_command(u[1]))
        out["ref"][k], out["counts"][k], out["cmd"][k] = r, c, cmd
        out["q"][k], out["i"][k] = (arm.x[0], arm.x[2]), (arm.x[4], arm.x[5])
        # SYNC k+1: integrate [k, k+1] with the command latched at SYNC k.
        if m2_step is not None and not stepped and arm.time_s + 1e-12 >= m2_step[0]:
            arm.set_params(params.with_m2(m2_step[1]))
            stepped = True
        arm.cycle(latched)
        latched = (cmd[0] * VOLT_PER_COUNT, cmd[1] * VOLT_PER_COUNT)
    return OfflineRun(t, out["ref"], out["counts"].astype(np.int64),
                      out["cmd"].astype(np.int64), out["q"], out["i"])
