"""Search for an arm (and H2 weights) on which the paper's loop alone meets its step claim.

``python -m bench.design.h2_search --samples 400 --seed 1`` draws arms at
random within physical ranges (every free parameter of eqs 1-7, per joint,
log-uniform over the ranges of :data:`RANGES`) and H2 weights of eq 30's form
(``W1 = w1 / (s + eps) I``, ``W2 = w2 I``: only the ratio ``w1 / w2`` shapes
the optimal controller, so ``w2`` is fixed and ``w1`` drawn), designs the
reduced-order H2 controller for each (:func:`bench.design.h2.design`, no
reference filter), and scores the bench's sampled loop (ZOH at 1 ms, the
one-cycle command delay) around the full linear 8th-order model:

- the Hankel property: ``sigma2 / sigma3`` (two states carry the input-output
  behaviour; the paper's eq 28 gives about 1900);
- the step overshoot (% of a step on both references) and the 2 % settling
  time of each joint;
- the damping ratio of the loop's least damped pole pair.

It prints a summary: how many arms keep the Hankel property, the smallest
overshoot found among them, and the best few. docs/two-link.md ("Is there an
arm on which the bare loop does not overshoot?") gives the result and the
argument behind it.
"""

from __future__ import annotations

import argparse
import math
import sys
from dataclasses import dataclass, replace

import numpy as np
import scipy.linalg

from bench.controller.mimo import h2_spec
from bench.design.h2 import TWO_LINK_TS_S, H2Options, design
from bench.design.two_link_offline import simulate
from bench.two_link_reference import STEP_AT_S, joint_reference
from drive_emulator.two_link import TwoLinkParams, load_params, substeps_for

#: Physical ranges searched (low, high), log-uniform, per joint.
RANGES: dict[str, tuple[float, float]] = {
    "length_m": (0.2, 1.0),
    "mass_kg": (0.3, 10.0),
    "inertia_kgm2": (5e-6, 2e-3),
    "gear_ratio": (5.0, 300.0),
    "resistance_ohm": (0.2, 10.0),
    "inductance_h": (1e-4, 1e-2),
    "emf_v_s_per_rad": (0.02, 0.5),
    "amp_gain": (0.3, 3.0),
    "amp_time_constant_s": (5e-5, 2e-3),
}
#: ``w1 / w2`` of eq 30's weights (the paper: 1e6 / 1e-2 = 1e8).
WEIGHT_RATIO = (1e2, 1e10)
#: Step of the score's simulation (the bench's cycle) and its horizon (s).
HORIZON_S = 1.5


@dataclass(frozen=True)
class Score:
    """One arm and weight: the Hankel ratio, overshoot (%), settling (s), damping."""

    hankel_ratio: float
    overshoot_pct: tuple[float, float]
    settling_s: tuple[float, float]
    min_damping: float
    stable: bool


def sampled_step(full_a: np.ndarray, full_b: np.ndarray, full_c: np.ndarray,
                 kd_a: np.ndarray, kd_b: np.ndarray, kd_c: np.ndarray, kd_d: np.ndarray,
                 ts_s: float, cycles: int) -> tuple[np.ndarray, np.ndarray]:
    """Step on both references through the bench's sampled loop (ZOH plant, one-cycle delay).

    Returns ``(y, poles)``: the angles per cycle (cycles x 2) and the loop's
    poles as ``s = ln(z) / ts``.
    """
    n, nu = full_a.shape[0], full_b.shape[1]
    m = np.zeros((n + nu, n + nu))
    m[:n, :n], m[:n, n:] = full_a * ts_s, full_b * ts_s
    e = scipy.linalg.expm(m)
    ap, bp = e[:n, :n], e[:n, n:]
    nk = kd_a.shape[0]
    size = n + nk + nu
    a = np.zeros((size, size))
    a[:n, :n], a[:n, n + nk:] = ap, bp
    a[n:n + nk, :n], a[n:n + nk, n:n + nk] = -kd_b @ full_c, kd_a
    a[n + nk:, :n], a[n + nk:, n:n + nk] = -kd_d @ full_c, kd_c
    b = np.zeros((size, 2))
    b[n:n + nk], b[n + nk:] = kd_b, kd_d
    z = np.linalg.eigvals(a)
    y = np.zeros((cycles, 2))
    if np.max(np.abs(z)) < 1.0:  # an unstable loop is not simulated
        x = np.zeros(size)
        r = np.ones(2)
        for k in range(cycles):
            y[k] = full_c @ x[:n]
            x = a @ x + b @ r
    z = z[np.abs(z) > 1e-12]
    return y, np.log(z.astype(complex)) / ts_s


def score(params: TwoLinkParams, w1_over_w2: float, eps: float = 1e-3,
          ts_s: float = TWO_LINK_TS_S) -> Score:
    """The bare H2 loop's figures on ``params`` (raises ValueError if the design fails)."""
    opts = H2Options(w1_gain=w1_over_w2 * 1e-2, w2_gain=1e-2, w1_eps=eps, ts_s=ts_s,
                     reference_filter=False)
    d = design(opts, params)
    hsv = d.balanced.hsv
    full = d.full
    cycles = round(HORIZON_S / ts_s)
    y, s = sampled_step(np.asarray(full.A, float), np.asarray(full.B, float),
                        np.asarray(full.C, float), d.discrete.a, d.discrete.b,
                        d.discrete.c, d.discrete.d, ts_s, cycles)
    stable = bool(np.all(np.abs(np.exp(s * ts_s)) < 1.0))
    final = y[-1]
    over, settle = [], []
    for j in range(2):
        over.append(float(max(0.0, (np.max(y[:, j]) - 1.0) * 100.0)))
        outside = np.nonzero(np.abs(y[:, j] - 1.0) > 0.02)[0]
        settle.append(float((outside[-1] + 1) * ts_s) if outside.size else 0.0)
        if abs(final[j] - 1.0) > 0.02:
            settle[-1] = math.inf
    osc = [p for p in s if p.imag > 1e-6 and p.imag < 0.99 * math.pi / ts_s]
    damping = min((-p.real / abs(p) for p in osc), default=1.0)
    return Score(float(hsv[1] / hsv[2]), (over[0], over[1]), (settle[0], settle[1]),
                 float(damping), stable)


def bench_step(params: TwoLinkParams, w1_over_w2: float, eps: float = 1e-3,
               ts_s: float = TWO_LINK_TS_S) -> tuple[tuple[float, float], tuple[float, float]]:
    """The bench's own loop (:func:`bench.design.two_link_offline.simulate`: the nonlinear
    arm, 100 V limit, quantization) on the paper's 30 -> 60 deg step, without the
    reference filter: ``(overshoot % of the step, 2 % settling s)`` per joint."""
    opts = H2Options(w1_gain=w1_over_w2 * 1e-2, w2_gain=1e-2, w1_eps=eps, ts_s=ts_s,
                     reference_filter=False)
    d = design(opts, params)
    step = round(STEP_AT_S / ts_s)
    run = simulate(h2_spec(d), params, joint_reference("step"), 2 * step,
                   substeps=substeps_for(params, ts_s))
    q = np.degrees(run.q_rad[step:])
    over = np.maximum(0.0, (q.max(axis=0) - 60.0) / 30.0 * 100.0)
    settle = []
    for j in range(2):
        outside = np.nonzero(np.abs(q[:, j] - 60.0) > 0.6)[0]
        settle.append(math.inf if outside.size and outside[-1] == len(q) - 1
                      else float((outside[-1] + 1) * ts_s) if outside.size else 0.0)
    return (float(over[0]), float(over[1])), (settle[0], settle[1])


def draw(rng: np.random.Generator, base: TwoLinkParams) -> tuple[TwoLinkParams, float]:
    """A random arm within :data:`RANGES` and a random weight ratio."""
    def pick(lo: float, hi: float) -> float:
        return float(math.exp(rng.uniform(math.log(lo), math.log(hi))))

    joints = []
    for joint in base.joints:
        joints.append(replace(joint, **{k: pick(*v) for k, v in RANGES.items()}))
    return replace(base, joint1=joints[0], joint2=joints[1]), pick(*WEIGHT_RATIO)


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m bench.design.h2_search",
                                 description=__doc__.split("\n\n")[0])
    ap.add_argument("--samples", type=int, default=300, help="random arms to try (300)")
    ap.add_argument("--seed", type=int, default=1, help="random seed (1)")
    ap.add_argument("--hankel-ratio", type=float, default=100.0,
                    help="sigma2/sigma3 an arm needs to count (100)")
    ap.add_argument("--no-sweep", action="store_true",
                    help="leave out the bundled arm's sweep of w1/w2 over 1e2..1e10")
    ap.add_argument("--top", type=int, default=8, help="best arms to print (8)")
    ap.add_argument("--bench-check", type=int, default=4,
                    help="of the best, how many to run through the bench's nonlinear "
                         "loop (4)")
    args = ap.parse_args(argv)
    if args.samples < 0 or (args.samples == 0 and args.no_sweep):
        print("error: --samples must be at least 1 (or 0 with the sweep)", file=sys.stderr)
        return 2
    rng = np.random.default_rng(args.seed)
    base = load_params()
    rows: list[tuple[float, Score, TwoLinkParams, float]] = []
    failed = unstable = 0
    # The bundled arm first, over the weight ratios, then the random arms.
    trials = [] if args.no_sweep else [(base, 10.0 ** e) for e in range(2, 11)]
    trials += [draw(rng, base) for _ in range(args.samples)]
    for i, (p, ratio) in enumerate(trials):
        try:
            sc = score(p, ratio)
        except (ValueError, np.linalg.LinAlgError):
            failed += 1
            continue
        if not sc.stable:
            unstable += 1
            continue
        rows.append((max(sc.overshoot_pct), sc, p, ratio))
        if i == len(trials) - 1 or (i + 1) % 50 == 0:
            print(f"... {i + 1}/{len(trials)}", file=sys.stderr)
    kept = [r for r in rows if r[1].hankel_ratio >= args.hankel_ratio]
    print(f"trials {len(trials)}: design failed {failed}, sampled loop unstable {unstable}, "
          f"stable {len(rows)}, with sigma2/sigma3 >= {args.hankel_ratio:g}: {len(kept)}")
    for label, group in (("all stable", rows), ("Hankel property", kept)):
        if group:
            overs = np.array([r[0] for r in group])
            damp = np.array([r[1].min_damping for r in group])
            print(f"{label}: overshoot (worse joint) min {overs.min():.2f} %, median "
                  f"{np.median(overs):.2f} %; least damping min {damp.min():.3f}, "
                  f"max {damp.max():.3f}")
    met = [r for r in kept if r[0] < 0.5 and max(r[1].settling_s) < 0.5]
    print(f"meeting overshoot < 0.5 % and settling < 0.5 s with the Hankel property: "
          f"{len(met)}")
    best = sorted(kept, key=lambda r: r[0])
    for _over, sc, p, ratio in best[:args.top]:
        j1, j2 = p.joints
        print(f"  overshoot {sc.overshoot_pct[0]:.2f}/{sc.overshoot_pct[1]:.2f} %  settling "
              f"{sc.settling_s[0]:.3f}/{sc.settling_s[1]:.3f} s  damping "
              f"{sc.min_damping:.3f}  s2/s3 {sc.hankel_ratio:.3g}  w1/w2 {ratio:.2g}  "
              f"n {j1.gear_ratio:.0f}/{j2.gear_ratio:.0f}  m {j1.mass_kg:.2g}/"
              f"{j2.mass_kg:.2g} kg  J {j1.inertia_kgm2:.2g}/{j2.inertia_kgm2:.2g}")
    for over, _sc, p, ratio in best[:args.bench_check]:
        bo, bs = bench_step(p, ratio)
        print(f"  bench loop (nonlinear, 100 V, 30 -> 60 deg), linear {over:.2f} %: overshoot "
              f"{bo[0]:.2f}/{bo[1]:.2f} %  settling {bs[0]:.3f}/{bs[1]:.3f} s")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
