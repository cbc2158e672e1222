"""``hilbench run --robot two-link``: the two-link arm's run, its metrics and plots.

Processes: the embedded bus's broker (on that interface), the drive emulator
with both joint nodes (``python -m drive_emulator --robot two-link``) and the
MIMO master (``python -m bench.controller.two_link``). Scored from the drives'
records (the true joint angles and currents), against the reference the
master ran.

Metrics (``metrics.json``)
--------------------------
- ``step``: per joint, the overshoot past 60 deg (deg, 0 if none), the time to
  enter and stay within 2 % of the 30 deg step (``settling_time_s``, from the
  step), and the error at the end; the worse joint's also at the top level
  (``overshoot_deg``, ``settling_time_s``, ``final_error_deg``), the keys of a
  single-axis run.
- ``sine``: per joint, the largest and RMS tracking error (deg) after the
  first two seconds, and the phase lag of the response's fundamental (deg, and
  ms) from a least-squares sine fit.
- ``m2_step`` (when ``--m2-step``): the largest error after the mass changed,
  the largest deviation from the error just before it, and the time back
  within 0.1 deg of that error.
- ``peak_current_a``, ``peak_command_v`` per joint, the bus load per cycle,
  ``cycles_per_s`` of the loop (wall clock), and the ``verdict`` (``valid``,
  ``reasons``: ``diverged`` when an angle ends more than 10 deg off the
  reference or leaves the finite numbers; ``late_cycles`` in real time).
- ``clock``; ``late_cycles``, ``missing_rpdo_cycles``, ``plant_dropped_cycles``,
  ``held_cycles``,
  ``stale_frames``, ``max_late_fraction``, ``sync_period`` (the master's SYNC
  send period's deviation from Ts, us) and ``sim_per_wall``: the real-time
  accounting, as for the single axis (all zero in lockstep).
"""

from __future__ import annotations

import contextlib
import json
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from bench.commands._args import EXIT_FAILED, EXIT_INVALID, EXIT_OK
from bench.config import BusConfig
from bench.metrics import MAX_LATE_FRACTION
from bench.runner import (
    RecorderOutcome,
    RecordingPlan,
    RunError,
    _bus_service,
    _child_env,
    _judge_telemetry,
    _processes,
    _start_telemetry,
    _tees,
    _telemetry_metrics,
    _wait_for,
    _with_recording_error,
)
from bench.telemetry.config import safe_chunk
from bench.two_link_reference import STEP_AT_S

#: A joint further than this from its reference at the end has diverged (deg).
DIVERGED_DEG = 10.0
#: The step's settling band (fraction of the 30 deg step).
STEP_BAND = 0.02
#: After an m2 step: back within this of the error before it (deg).
RECOVERY_DEG = 0.1
#: The sine metrics leave out the first seconds (the arm rises from hanging down).
SINE_SKIP_S = 2.0


@dataclass(frozen=True)
class TwoLinkScenario:
    """One two-link run.

    Attributes
    ----------
    law : "h2" or "pid2" (ignored with ``controller_file``)
    controller_file : a MIMO controller file
    reference : "step" or "sine"
    duration_s : simulated seconds after enable
    ts_us : cycle time (us)
    m2_step : (simulated time s, new m2 kg) or None
    params_file : the arm's parameter file (default: the bundled one)
    reference_filter : "on", "off", or "auto" (on for the step, off for the sine): the
        controller's reference filter (:mod:`bench.design.h2`)
    clock : "lockstep" or "realtime" (SYNC every Ts on the wall clock; late cycles
        counted, see :func:`metrics`)
    spin_us : real time: the master busy-waits this long before each SYNC
    """

    law: str = "h2"
    controller_file: str | None = None
    reference: str = "step"
    duration_s: float = 2.0
    ts_us: float = 1000.0
    m2_step: tuple[float, float] | None = None
    params_file: str | None = None
    reference_filter: str = "auto"
    clock: str = "lockstep"
    spin_us: float = 200.0

    @property
    def filtered(self) -> bool:
        """Whether the master feeds the reference through the reference filter."""
        if self.reference_filter == "auto":
            return self.reference == "step"
        return self.reference_filter == "on"

    def drive_args(self, bus: BusConfig, record: Path) -> list[str]:
        """The drive emulator's arguments."""
        args = ["-m", "drive_emulator", "--robot", "two-link", *bus.to_args(),
                "--ts-us", f"{self.ts_us:g}", "--record", str(record)]
        if self.clock == "realtime":
            args += ["--clock", "realtime", "--plant-time", "wall"]
        if self.m2_step is not None:
            args += ["--m2-step", f"{self.m2_step[0]:.17g}:{self.m2_step[1]:.17g}"]
        if self.params_file is not None:
            args += ["--params", self.params_file]
        return args

    def controller_args(self, bus: BusConfig, record: Path) -> list[str]:
        """The master's arguments."""
        args = ["-m", "bench.controller.two_link", *bus.to_args(), "--law", self.law,
                "--reference", self.reference, "--duration", f"{self.duration_s:.17g}",
                "--ts-us", f"{self.ts_us:g}", "--record", str(record),
                "--reference-filter", "on" if self.filtered else "off"]
        if self.clock == "realtime":
            args += ["--clock", "realtime", "--spin-us", f"{self.spin_us:g}"]
        if self.controller_file is not None:
            args += ["--controller", self.controller_file]
        return args


def execute(s: TwoLinkScenario, bus: BusConfig, out_dir: Path,
            timeout_s: float | None = None, recording: RecordingPlan | None = None,
            run_name: str | None = None) -> RecorderOutcome | None:
    """Start the broker, (the recorder,) the drives and the master; wait for the master;
    stop the drives.

    With ``recording`` (telemetry on) both drives publish ``drive1/state`` and
    ``drive2/state``, the master ``controller/state``, a tap on the bus
    ``bus/frames`` and ``bus/load``, and the recorder writes them to
    ``OUT/recording.mcap``; returns its outcome (None without a recording).

    Raises
    ------
    RunError
        A process failed or the run timed out.
    """
    import os
    import sys

    out_dir.mkdir(parents=True, exist_ok=True)
    env = _child_env()
    timeout = timeout_s if timeout_s is not None else 120.0 + 200.0 * s.duration_s
    logs = {name: out_dir / f"{name}.log" for name in ("drive", "controller", "recorder")}
    plan = recording if recording is not None and recording.telemetry else None
    name = safe_chunk(run_name or out_dir.name)
    with _bus_service(bus), _tees(logs) as tees, contextlib.ExitStack() as stack, \
            _processes() as procs:
        started = _start_telemetry(s, bus, plan, out_dir, name, env, tees, procs, stack,
                                   sources=("drive1", "drive2", "controller", "bus"))
        recorder, tap, telemetry = started.recorder, started.tap, started.args
        pid = ["--parent-pid", str(os.getpid())]
        drive = tees["drive"].start(
            [sys.executable, *s.drive_args(bus, out_dir / "drive.npz"), *pid, *telemetry], env)
        procs.append(drive)
        ctrl = tees["controller"].start(
            [sys.executable, *s.controller_args(bus, out_dir / "controller.npz"), *pid,
             *telemetry], env)
        procs.append(ctrl)
        try:
            _wait_for(drive, ctrl, tees, timeout)
            if tap is not None:
                tap.close()  # after the drives' last frame, before the recorder stops
        except RunError as err:
            wrapped = _with_recording_error(err, recorder)
            if wrapped is err:
                raise
            raise wrapped from err
        return recorder.stop() if recorder is not None else None


def _load(path: Path, who: str) -> dict[str, np.ndarray]:
    if not path.exists():
        raise RunError(f"{who} wrote no record ({path})")
    with np.load(path) as data:
        return {k: data[k] for k in data.files}


def aligned(out_dir: Path) -> dict[str, Any]:
    """The drives' truth on the master's cycles: arrays per cycle of the law.

    The master's cycle k sees the samples of SYNC ``enable_cycle + k``; the
    drives recorded every SYNC from 1 on (index ``enable_cycle + k - 1``).
    """
    drive = _load(out_dir / "drive.npz", "drive emulator")
    ctrl = _load(out_dir / "controller.npz", "controller")
    meta = json.loads(str(ctrl["meta_json"]))
    first = int(meta["enable_cycle"]) - 1
    n = len(ctrl["time_s"])
    sl = slice(first, first + n)
    return {
        "t_s": ctrl["time_s"],
        "ref_rad": np.stack([ctrl["ref1_rad"], ctrl["ref2_rad"]], axis=1),
        "counts": np.stack([ctrl["counts1"], ctrl["counts2"]], axis=1),
        "command": np.stack([ctrl["command1"], ctrl["command2"]], axis=1),
        "q_rad": np.stack([drive["drive1_theta_a"][sl], drive["drive2_theta_a"][sl]], axis=1),
        "drive_counts": np.stack([drive["drive1_arm_counts"][sl],
                                  drive["drive2_arm_counts"][sl]], axis=1),
        "current_a": np.stack([drive["drive1_current_a"][sl],
                               drive["drive2_current_a"][sl]], axis=1),
        "drive_time_s": drive["drive1_time_s"][sl],
        "meta": meta,
        "stats": json.loads(str(drive["stats_json"])),
    }


def step_metrics(t: np.ndarray, q_deg: np.ndarray, step_at_s: float = STEP_AT_S,
                 start_deg: float = 30.0, target_deg: float = 60.0) -> dict[str, Any]:
    """Overshoot, settling time and final error of the 30 -> 60 deg step, per joint."""
    after = t >= step_at_s - 1e-12
    ta, qa = t[after] - step_at_s, q_deg[after]
    band = STEP_BAND * abs(target_deg - start_deg)
    out: dict[str, Any] = {"overshoot_deg": [], "settling_time_s": [], "final_error_deg": []}
    for j in range(q_deg.shape[1]):
        out["overshoot_deg"].append(max(0.0, float(qa[:, j].max() - target_deg)))
        outside = np.nonzero(np.abs(qa[:, j] - target_deg) > band)[0]
        if len(outside) == 0:
            out["settling_time_s"].append(0.0)
        elif outside[-1] == len(ta) - 1:
            out["settling_time_s"].append(None)
        else:
            out["settling_time_s"].append(float(ta[outside[-1] + 1]))
        out["final_error_deg"].append(float(target_deg - qa[-1, j]))
    out["band_deg"] = band
    return out


def sine_metrics(t: np.ndarray, ref_deg: np.ndarray, q_deg: np.ndarray,
                 w_rad_s: tuple[float, float] = (1.0, 2.0)) -> dict[str, Any]:
    """Tracking error and the phase lag of the fundamental, per joint."""
    keep = t >= SINE_SKIP_S
    out: dict[str, Any] = {"max_error_deg": [], "rms_error_deg": [], "phase_lag_deg": [],
                           "phase_lag_ms": [], "amplitude_ratio": []}
    for j, w in enumerate(w_rad_s):
        tt, e = t[keep], (ref_deg - q_deg)[keep, j]
        out["max_error_deg"].append(float(np.abs(e).max()))
        out["rms_error_deg"].append(float(np.sqrt(np.mean(e ** 2))))
        basis = np.stack([np.sin(w * tt), np.cos(w * tt), np.ones_like(tt)], axis=1)
        (a_r, b_r, _), *_ = np.linalg.lstsq(basis, ref_deg[keep, j], rcond=None)
        (a_q, b_q, _), *_ = np.linalg.lstsq(basis, q_deg[keep, j], rcond=None)
        lag = math.atan2(b_r, a_r) - math.atan2(b_q, a_q)
        lag = (lag + math.pi) % (2 * math.pi) - math.pi
        out["phase_lag_deg"].append(math.degrees(lag))
        out["phase_lag_ms"].append(1e3 * lag / w)
        out["amplitude_ratio"].append(float(math.hypot(a_q, b_q) / math.hypot(a_r, b_r)))
    return out


def m2_metrics(t: np.ndarray, err_deg: np.ndarray, at_s: float) -> dict[str, Any]:
    """Largest error after the mass step and the time back within RECOVERY_DEG of before."""
    before = (t >= at_s - 0.1) & (t < at_s)
    after = t >= at_s
    out: dict[str, Any] = {"at_s": at_s, "max_error_deg": [], "max_deviation_deg": [],
                           "recovery_s": []}
    for j in range(err_deg.shape[1]):
        ref = float(err_deg[before, j].mean()) if before.any() else 0.0
        ea = err_deg[after, j]
        out["max_error_deg"].append(float(np.abs(ea).max()))
        out["max_deviation_deg"].append(float(np.abs(ea - ref).max()))
        off = np.nonzero(np.abs(ea - ref) > RECOVERY_DEG)[0]
        if len(off) == 0:
            out["recovery_s"].append(0.0)
        elif off[-1] == len(ea) - 1:
            out["recovery_s"].append(None)
        else:
            out["recovery_s"].append(float(t[after][off[-1] + 1] - at_s))
    return out


def bus_load(ts_s: float, bus: BusConfig, tpdo2_every: int = 4,
             heartbeat_ms: int = 100) -> dict[str, Any]:
    """Wire time per cycle of the two-link process data (both nodes), from the frame model."""
    from bench.embedded_bus.wire import frame_bits

    def seconds(cob_id: int, n: int) -> float:
        return frame_bits(cob_id, bytes(n), fd=bus.fd, brs=bus.fd).duration_s(
            bus.bitrate, bus.data_bitrate)

    every = seconds(0x080, 0) + 2 * (seconds(0x201, 4) + seconds(0x181, 8))
    tpdo2 = 2 * seconds(0x281, 4)
    beats = 2 * seconds(0x701, 1)
    worst = every + tpdo2 + beats
    mean = every + tpdo2 / tpdo2_every + beats * ts_s / (heartbeat_ms / 1000.0)
    return {"bitrate": bus.bitrate, "fd": bus.fd,
            "data_bitrate": bus.data_bitrate if bus.fd else None,
            "mean_pct": 100 * mean / ts_s, "max_pct": 100 * worst / ts_s,
            "frames_per_cycle": 5 + 2 / tpdo2_every}


def metrics(s: TwoLinkScenario, bus: BusConfig, data: dict[str, Any],
            max_late_fraction: float = MAX_LATE_FRACTION) -> dict[str, Any]:
    """``metrics.json`` of a run (see the module docstring).

    Real time, as for the single axis: a cycle is late when the master did not
    get all the TPDOs due before the next SYNC (``late_cycles``) or a drive got
    no command for it (``missing_rpdo_cycles``, the larger of the two nodes');
    cycles of plant time the drives dropped because their plant could not keep
    the wall clock (``plant_dropped_cycles``) count as late too; the largest
    share above ``max_late_fraction`` makes the verdict ``late_cycles`` (not
    valid)."""
    t = data["t_s"]
    q_deg = np.degrees(data["q_rad"])
    ref_deg = np.degrees(data["ref_rad"])
    err = ref_deg - q_deg
    m: dict[str, Any] = {"robot": "two-link", "law": s.law, "reference": s.reference,
                         "reference_filter": bool(data["meta"].get("reference_filter", False)),
                         "cycles": len(t), "ts_us": s.ts_us, "clock": s.clock}
    notes: list[str] = []
    text: dict[str, str] = {}
    if s.reference == "step" and not np.any(t >= STEP_AT_S - 1e-12):
        notes.append("step_not_in_run")
        text["step_not_in_run"] = (f"the run ends before the 30 -> 60 deg step at "
                                   f"{STEP_AT_S:g} s: no step metrics")
        m["overshoot_deg"] = m["settling_time_s"] = m["final_error_deg"] = None
    elif s.reference == "step":
        m["step"] = st = step_metrics(t, q_deg)
        # The worse joint, under the single-axis run's keys (scenario criteria read these).
        m["overshoot_deg"] = max(st["overshoot_deg"])
        settle = st["settling_time_s"]
        m["settling_time_s"] = None if None in settle else max(settle)
        m["final_error_deg"] = max(st["final_error_deg"], key=abs)
    else:
        m["sine"] = sine_metrics(t, ref_deg, q_deg)
    if s.m2_step is not None:
        # The drive's clock counts from power-on; the law's from enable.
        offset = float(data["drive_time_s"][0] - t[0]) if len(t) else 0.0
        m["m2_step"] = m2_metrics(t, err, s.m2_step[0] - offset) | {"m2_kg": s.m2_step[1]}
    m["peak_current_a"] = np.abs(data["current_a"]).max(axis=0).tolist()
    m["peak_command_v"] = (np.abs(data["command"]).max(axis=0) * 0.01).tolist()
    wall = float(data["meta"]["loop_wall_s"])
    m["cycles_per_s"] = len(t) / wall if wall > 0 else None
    m["bus_load"] = bus_load(s.ts_us * 1e-6, bus)
    reasons: list[str] = []
    final = np.abs(err[-1]) if len(t) else np.zeros(2)
    if not np.all(np.isfinite(q_deg)) or np.any(final > DIVERGED_DEG):
        reasons.append("diverged")
        text["diverged"] = (f"a joint ends {float(np.nanmax(final)):.3g} deg from its reference "
                            f"(more than {DIVERGED_DEG:g})")
    meta, stats = data["meta"], data.get("stats", {})
    late = int(meta.get("late_cycles", 0))
    missing = max((int(v.get("rpdo_missed", 0)) for v in stats.values()
                   if isinstance(v, dict)), default=0)
    dropped = max((int(v.get("wall_dropped_cycles", 0)) for v in stats.values()
                   if isinstance(v, dict)), default=0)
    m.update({"late_cycles": late, "missing_rpdo_cycles": missing,
              "plant_dropped_cycles": dropped,
              "held_cycles": int(meta.get("held_cycles", 0)),
              "stale_frames": int(meta.get("stale_frames", 0)),
              "max_late_fraction": max_late_fraction,
              "sync_period": meta.get("sync_period", {}) if s.clock == "realtime" else {},
              "sim_per_wall": len(t) * s.ts_us * 1e-6 / wall if wall > 0 else None})
    worst = max(late, missing, dropped)
    if s.clock == "realtime" and len(t) and worst / len(t) > max_late_fraction:
        reasons.append("late_cycles")
        text["late_cycles"] = (f"{worst} of {len(t)} cycles late "
                               f"(more than {100 * max_late_fraction:g} %; --max-late-pct)")
    if m["bus_load"]["max_pct"] > 100:
        reasons.append("bus_overload")
        text["bus_overload"] = f"the cycle's frames need {m['bus_load']['max_pct']:.0f} % of it"
    m["verdict"] = {"valid": not reasons, "reasons": reasons, "notes": notes,
                    "explanations": text}
    return m


def plot(s: TwoLinkScenario, data: dict[str, Any], path: Path) -> None:
    """Angles against the reference (Figs 5 / 7), the error, and the currents (Figs 6 / 8)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    t = data["t_s"]
    q, r = np.degrees(data["q_rad"]), np.degrees(data["ref_rad"])
    fig, ax = plt.subplots(3, 1, figsize=(8, 9), sharex=True)
    for j, color in enumerate(("C0", "C1")):
        ax[0].plot(t, r[:, j], "--", color=color, lw=1, label=f"q{j + 1}* (reference)")
        ax[0].plot(t, q[:, j], color=color, label=f"q{j + 1}")
        ax[1].plot(t, r[:, j] - q[:, j], color=color, label=f"e{j + 1} = q{j + 1}* - q{j + 1}")
        ax[2].plot(t, data["current_a"][:, j], color=color, label=f"I{j + 1}")
    ax[0].set_ylabel("angle (deg)")
    ax[1].set_ylabel("tracking error (deg)")
    ax[2].set_ylabel("motor current (A)")
    ax[2].set_xlabel("time since enable (s)")
    if s.m2_step is not None:
        for a in ax:
            a.axvline(s.m2_step[0], color="grey", lw=0.8, ls=":")
    for a in ax:
        a.grid(True, alpha=0.3)
        a.legend(loc="best", fontsize=8)
    if s.reference == "step":
        ax[1].set_ylim(-3, 3)
    clock = "in lockstep" if s.clock == "lockstep" else "in real time"
    fig.suptitle(f"two-link arm, {s.law}, {s.reference} reference, over CAN {clock}")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def run(s: TwoLinkScenario, bus: BusConfig, out_dir: Path,
        timeout_s: float | None = None, recording: RecordingPlan | None = None,
        max_late_fraction: float = MAX_LATE_FRACTION) -> tuple[dict[str, Any], int]:
    """Execute, score and plot; returns (metrics, exit code). With a recording, its
    counts and gaps go under ``telemetry``; lost or refused samples make the verdict
    ``telemetry_incomplete`` (not valid) unless the plan allows loss.

    Raises
    ------
    RunError
        A process failed.
    """
    start = time.monotonic()
    outcome = execute(s, bus, out_dir, timeout_s, recording)
    data = aligned(out_dir)
    m = metrics(s, bus, data, max_late_fraction)
    if outcome is not None:
        assert recording is not None
        m["telemetry"] = _telemetry_metrics(outcome, None)
        if outcome.error:
            m["verdict"]["reasons"].append("telemetry_incomplete")
            m["verdict"].setdefault("explanations", {})["telemetry_incomplete"] = outcome.error
        else:
            _judge_telemetry(m["verdict"], m["telemetry"], recording.allow_loss)
        m["verdict"]["valid"] = not m["verdict"]["reasons"]
    m["wall_s"] = time.monotonic() - start
    (out_dir / "metrics.json").write_text(json.dumps(m, indent=2))
    plot(s, data, out_dir / "run.png")
    return m, EXIT_OK if m["verdict"]["valid"] else EXIT_INVALID


def summary(m: dict[str, Any]) -> str:
    """A few lines for the terminal."""
    lines = [f"two-link, {m['law']}, {m['reference']}: {m['cycles']} cycles, "
             f"{m['cycles_per_s'] or 0:.0f} cycles/s, bus load {m['bus_load']['mean_pct']:.1f} % "
             f"(max {m['bus_load']['max_pct']:.1f} %)"]
    if m.get("clock") == "realtime":
        lines.append(f"real time: late {m['late_cycles']}, missing RPDO "
                     f"{m['missing_rpdo_cycles']}, held {m['held_cycles']}, stale frames "
                     f"{m['stale_frames']} of {m['cycles']} cycles")
    if "step" in m:
        st = m["step"]
        lines.append("step 30 -> 60 deg: overshoot " + ", ".join(
            f"{v:.3f}" for v in st["overshoot_deg"]) + " deg; settling (2 %) " + ", ".join(
            "-" if v is None else f"{v:.3f}" for v in st["settling_time_s"]) + " s")
    if "sine" in m:
        sn = m["sine"]
        lines.append("sine: max |e| " + ", ".join(f"{v:.3f}" for v in sn["max_error_deg"])
                     + " deg; phase lag " + ", ".join(f"{v:.2f}" for v in sn["phase_lag_deg"])
                     + " deg")
    if "m2_step" in m:
        ms = m["m2_step"]
        lines.append(f"m2 -> {ms['m2_kg']:g} kg at {ms['at_s']:.3f} s: max |e| " + ", ".join(
            f"{v:.3f}" for v in ms["max_error_deg"]) + " deg; recovery " + ", ".join(
            "-" if v is None else f"{v:.3f}" for v in ms["recovery_s"]) + " s")
    lines.append(f"peak current {', '.join(f'{v:.1f}' for v in m['peak_current_a'])} A")
    v = m["verdict"]
    lines.append("verdict: valid" if v["valid"]
                 else f"verdict: NOT valid ({', '.join(v['reasons'])})")
    return "\n".join(lines)


__all__ = ["EXIT_FAILED", "TwoLinkScenario", "run", "summary"]


def plot_recording(path: Path, out_dir: Path) -> list[Path]:
    """``run.png`` of a two-link run from its recording alone (``hilbench inspect --plot``):
    the drives' true angles against the references, the error and the currents.

    The master's rows are matched to the drives' by the joint encoder counts the
    master used (the drives' cycles before enable have no master row).

    Raises
    ------
    RecordingError
        A channel is missing or the two sides never agree on the counts.
    """
    from bench.recording import RecordingError, read_columns, read_metadata

    topics = {c.rsplit("/", 2)[-2]: c for c in _topics(path)}
    missing = [x for x in ("controller", "drive1", "drive2") if x not in topics]
    if missing:
        raise RecordingError(f"{path}: no {', '.join(missing)} state channel to plot")
    ctrl = read_columns(path, topics["controller"])
    d1, d2 = read_columns(path, topics["drive1"]), read_columns(path, topics["drive2"])
    n, m = len(ctrl), min(len(d1), len(d2))
    counts = np.stack([ctrl["counts1"], ctrl["counts2"]], axis=1)
    drive_counts = np.stack([d1["arm_counts"][:m], d2["arm_counts"][:m]], axis=1)
    first = next((o for o in range(0, m - n + 1)
                  if np.array_equal(drive_counts[o:o + n], counts)), None)
    if first is None:
        raise RecordingError(f"{path}: the controller's counts match no stretch of the drives'")
    sl = slice(first, first + n)
    scen = read_metadata(path).get("scenario", {})
    m2 = scen.get("m2_step")
    s = TwoLinkScenario(law=str(scen.get("law", "?")), reference=str(scen.get("reference", "?")),
                        m2_step=None if m2 is None else (float(m2[0]), float(m2[1])))
    data = {"t_s": ctrl["t"],
            "ref_rad": np.stack([ctrl["ref1_rad"], ctrl["ref2_rad"]], axis=1),
            "q_rad": np.stack([d1["theta_a"][sl], d2["theta_a"][sl]], axis=1),
            "current_a": np.stack([d1["current_a"][sl], d2["current_a"][sl]], axis=1)}
    out_dir.mkdir(parents=True, exist_ok=True)
    target = out_dir / "run.png"
    plot(s, data, target)
    return [target]


def _topics(path: Path) -> list[str]:
    from bench.recording import channels

    return [c.topic for c in channels(path)]
