"""Error paths of the CLI: why, in one line, with the exit codes ``--help`` promises.

0 the run completed and is valid; 1 a process failed (named, with its reason);
2 bad arguments, refused before any process starts or any file is written;
3 the run completed but its result is not valid (diverged, saturated).
Every case runs the real console script in its own process, except the tables of
bad arguments: those are refused by ``main`` before anything starts, so each row runs
``main`` in the test process (the same exit code and stderr), and the first row of
each table runs the console script too.
"""

from __future__ import annotations

import contextlib
import io
import json
import os
import resource
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from bench import cli
from bench.metrics import MAX_SATURATED_FRACTION, move_metrics, verdict

ROOT = Path(__file__).resolve().parents[1]
_SCRIPT = Path(sys.executable).parent / "hilbench"
HILBENCH = [str(_SCRIPT)] if _SCRIPT.exists() else [sys.executable, "-m", "bench.cli"]


def hilbench(*args: str, timeout: float = 300.0, env: dict[str, str] | None = None,
             **kw: object) -> subprocess.CompletedProcess[str]:
    return subprocess.run([*HILBENCH, *args], cwd=ROOT, capture_output=True, text=True,
                          timeout=timeout, env={**os.environ, **(env or {})},
                          **kw)  # type: ignore[call-overload]


def assert_usage_error(proc: subprocess.CompletedProcess[str], *words: str) -> None:
    """Exit code 2 and exactly one line, ``error: ...``, that says what is wrong."""
    assert proc.returncode == 2, proc.stdout + proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: "), proc.stderr
    assert "Traceback" not in proc.stderr + proc.stdout
    for word in words:
        assert word in lines[0], lines[0]


def in_process(*args: str) -> subprocess.CompletedProcess[str]:
    """``hilbench ARGS`` through ``main`` in this process, stdout and stderr captured;
    an argument error's ``SystemExit`` is its exit code."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            code = cli.main(list(args))
        except SystemExit as exit_:
            code = exit_.code if isinstance(exit_.code, int) else 2
    return subprocess.CompletedProcess(list(args), code, out.getvalue(), err.getvalue())


def write_controller(path: Path, **change: object) -> Path:
    """The shipped 1-DoF P-PI controller file, with some of its fields changed."""
    from bench.design import catalog

    data = catalog.build("ppi").to_dict()
    for key, value in change.items():
        section, _, field = key.partition("__")
        if field:
            data[section] = {**data[section], field: value}
        else:
            data[section] = value
    path.write_text(json.dumps(data))
    return path


# -- hilbench run: every bad argument exits 2 before anything starts ------------------------

BAD_RUN_ARGS = [
    (["--duration", "-1"], "--duration"),
    (["--duration", "0"], "--duration"),
    (["--duration", "nan"], "--duration"),
    (["--duration", "inf"], "--duration"),
    (["--duration", "1e-9"], "two cycles"),
    (["--duration", "0.05"], "ends before the move"),
    (["--bitrate", "0"], "--bitrate"),
    (["--bitrate", "-500000"], "--bitrate"),
    (["--bitrate", "fast"], "--bitrate"),
    (["--fd", "--data-bitrate", "0"], "--data-bitrate"),
    (["--channel", "bad/chan"], "channel"),
    (["--channel", ""], "channel"),
    (["--amplitude-deg", "nan"], "--amplitude-deg"),
    (["--amplitude-deg", "-inf"], "--amplitude-deg"),
    (["--move-time", "0"], "--move-time"),
    (["--move-time", "-0.1"], "--move-time"),
    (["--move-start", "-1"], "--move-start"),
    (["--dead-time-us", "-5"], "--dead-time-us"),
    (["--dead-time-us", "nan"], "--dead-time-us"),
    (["--coulomb-nm", "-0.1"], "--coulomb-nm"),
    (["--coulomb-nm", "inf"], "--coulomb-nm"),
    (["--seed", "-1"], "--seed"),
    (["--load", "11"], "--load"),
    (["--flush-ms", "0"], "--flush-ms"),
    (["--flush-ms", "nan"], "--flush-ms"),
    (["--telemetry-batch", "0"], "--telemetry-batch"),
    (["--telemetry-queue", "-3"], "--telemetry-queue"),
    (["--connect", "nonsense"], "Zenoh endpoint"),
    (["--zenoh-config", "/nonexistent/zenoh.json5"], "no such file"),
    (["--controller", "/nonexistent/ctl.json"], "no such file"),
    (["--recording", "/nonexistent/dir/rec.mcap"], "no such directory"),
]


@pytest.mark.parametrize(("args", "word"), BAD_RUN_ARGS, ids=lambda a: " ".join(a)
                         if isinstance(a, list) else None)
def test_run_refuses_bad_arguments_before_starting(args: list[str], word: str,
                                                   tmp_path: Path) -> None:
    out = tmp_path / "out"
    assert_usage_error(in_process("run", "--out", str(out), *args), word)
    # The output directory is made just before the first process starts: nothing ran.
    assert not out.exists()


def test_the_console_script_refuses_bad_arguments_in_its_own_process(tmp_path: Path) -> None:
    # The first row of each table, as a user types it: the exit code and the one line
    # come out of the real process.
    (args, word), out = BAD_RUN_ARGS[0], tmp_path / "out"
    assert_usage_error(hilbench("run", "--out", str(out), *args, timeout=60), word)
    assert not out.exists()
    (args, word), d = OTHER_BAD[0], tmp_path / "other"
    d.mkdir()
    proc = subprocess.run([*HILBENCH, *args], cwd=d, capture_output=True, text=True,
                          timeout=120)
    assert_usage_error(proc, word)
    assert not list(d.iterdir()), "files were written"


def test_run_refuses_a_bad_environment_default(tmp_path: Path) -> None:
    proc = hilbench("run", "--out", str(tmp_path / "o"), env={"HILBENCH_BITRATE": "1M"},
                    timeout=60)
    assert_usage_error(proc, "--bitrate", "'1M'")
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("where", ["proc", "file"])
def test_run_refuses_an_output_directory_it_cannot_write(where: str, tmp_path: Path) -> None:
    existing = tmp_path / "a-file"
    existing.write_text("keep me\n")
    out = Path("/proc/hilbench-out") if where == "proc" else existing
    proc = hilbench("run", "--out", str(out), timeout=60)
    assert_usage_error(proc, str(out))
    assert existing.read_text() == "keep me\n"
    assert list(tmp_path.iterdir()) == [existing]


@pytest.mark.parametrize("content", ["not json {", '{"name": "x"}', "TS"])
def test_run_checks_the_controller_file_before_starting(content: str, tmp_path: Path) -> None:
    ctl = tmp_path / "ctl.json"
    if content == "TS":
        write_controller(ctl, ts_s=0.0005, cp__ts_s=0.0005, cv__ts_s=0.0005)
        word = "designed for Ts = 500 us"
    else:
        ctl.write_text(content)
        word = str(ctl)
    out = tmp_path / "out"
    proc = hilbench("run", "--out", str(out), "--controller", str(ctl), timeout=60)
    assert_usage_error(proc, word)
    assert not out.exists(), "a process was started for a controller file that cannot run"


def test_run_help_lists_every_exit_code() -> None:
    proc = hilbench("run", "--help", timeout=60)
    assert proc.returncode == 0
    text = " ".join(proc.stdout.split())
    for code in ("0 the run completed", "1 a process failed", "2 bad arguments",
                 "3 the run completed but its result is not valid", "130 interrupted"):
        assert code in text, code
    readme = " ".join((ROOT / "README.md").read_text().split())
    assert "3 the run completed but its result is not valid" in readme


def test_controller_process_refuses_bad_numbers_alone() -> None:
    proc = subprocess.run([sys.executable, "-m", "bench.controller", "--duration", "nan"],
                          cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert_usage_error(proc, "--duration")


# -- a result that is not valid is loud ----------------------------------------------------


@pytest.mark.parametrize("loop", ["velocity", "position"])
def test_an_unstable_controller_is_not_a_valid_result(loop: str, tmp_path: Path) -> None:
    # Positive feedback: the arm runs away with the torque at its limit; with the
    # position gain's sign flipped it runs away from the target and never reaches it.
    change: dict[str, object] = {"cv__d": [[-0.04]]} if loop == "velocity" else {
        "cp__d": [[-25.1327]]}
    ctl = write_controller(tmp_path / "unstable.json", name="unstable", **change)
    out = tmp_path / "run"
    proc = hilbench("run", "--out", str(out), "--controller", str(ctl))
    assert proc.returncode == 3, proc.stdout + proc.stderr
    assert "NOT VALID" in proc.stdout and "runs away" in proc.stdout
    m = json.loads((out / "metrics.json").read_text())
    v = m["verdict"]
    assert v["valid"] is False
    assert {"diverged", "saturated_fraction"} <= set(v["reasons"])
    assert m["saturated_fraction"] > MAX_SATURATED_FRACTION
    assert m["settled"] is False and m["settling_time_s"] is None
    if loop == "position":
        # Not "overshoot 0.0": there is no overshoot to measure.
        assert m["overshoot_deg"] is None and m["overshoot_true_deg"] is None
        assert "never_reached_band" in v["notes"] and m["reached_band"] is False
        assert "overshoot n/a" in proc.stdout
    else:
        assert m["overshoot_deg"] > 1.0
    assert (out / "recording.mcap").exists() and (out / "run.png").exists()


def test_a_slow_loop_that_does_not_settle_is_still_valid(tmp_path: Path) -> None:
    # The README's 1-DoF P-PI at 15 kg: rings, does not settle within 1 s; a measurement.
    out = tmp_path / "run"
    proc = hilbench("run", "--out", str(out), "--law", "ppi")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    m = json.loads((out / "metrics.json").read_text())
    assert m["verdict"] == {"valid": True, "reasons": [], "notes": ["not_settled"],
                            "explanations": m["verdict"]["explanations"]}
    assert m["settled"] is False and m["reached_band"] is True and not m["diverged"]
    assert m["saturated_fraction"] == 0.0
    assert 0.3 < m["overshoot_deg"] < 0.5
    assert "verdict: valid" in proc.stdout


def _ring(t: np.ndarray, growth: float) -> np.ndarray:
    """A 2 deg step that rings at 5 Hz, decaying (growth < 0) or growing (> 0)."""
    return 2.0 - 2.0 * np.exp(growth * t) * np.cos(2 * np.pi * 5 * t)


def test_metrics_tell_divergence_from_a_slow_decay() -> None:
    t = np.arange(4000) * 250e-6
    ref = np.full_like(t, 2.0)
    tau = np.zeros_like(t)
    slow = move_metrics(t, _ring(t, -1.0), ref, tau, 0.0, move_end_s=0.0)
    assert not slow.diverged and not slow.settled and slow.reached_band
    assert slow.overshoot_deg == pytest.approx(2.0 * np.exp(-0.1), rel=0.01)
    assert verdict(slow)["valid"] and verdict(slow)["notes"] == ["not_settled"]
    fast = move_metrics(t, _ring(t, +3.0), ref, tau, 0.0, move_end_s=0.0)
    assert fast.diverged
    assert verdict(fast)["reasons"] == ["diverged"]


def test_a_run_that_never_reaches_the_target_has_no_overshoot() -> None:
    t = np.arange(4000) * 250e-6
    ref = np.minimum(t / 0.1, 1.0) * 2.0
    arm = -0.5 * t  # moving away from the target
    tau = np.where(t > 0.2, 3.8, 1.0)
    m = move_metrics(t, arm, ref, tau, 0.0, move_end_s=0.1, torque_limit_nm=3.8)
    assert m.overshoot_deg is None and m.overshoot_pct is None
    assert not m.reached_band and not m.settled
    assert m.saturated_fraction == pytest.approx(0.8, abs=0.001)
    v = verdict(m)
    assert not v["valid"] and "saturated_fraction" in v["reasons"]
    assert "never_reached_band" in v["notes"]
    # Open loop (an identification chirp): only the torque limit is judged.
    assert verdict(m, closed_loop=False)["reasons"] == ["saturated_fraction"]


# -- a disk that fills during a run ---------------------------------------------------------


def _mount_tmpfs(where: Path, size: str) -> None:
    if os.geteuid() != 0:
        pytest.skip("mounting a small tmpfs needs root (the file-size limit test runs anyway)")
    where.mkdir()
    proc = subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", str(where)],
                          capture_output=True, text=True)
    if proc.returncode != 0:
        pytest.skip(f"cannot mount a tmpfs here: {proc.stderr.strip()}")


def _check_what_is_left(out: Path) -> None:
    """No temporary files; metrics.json absent or whole; the recording recoverable."""
    names = [p.name for p in out.iterdir()]
    assert not [n for n in names if ".tmp" in n], names
    if (out / "metrics.json").exists():
        json.loads((out / "metrics.json").read_text())
    rec = out / "recording.mcap"
    assert rec.exists()
    fixed = out.parent / "recovered.mcap"
    proc = hilbench("inspect", "--recover", "--out", str(fixed), str(rec), timeout=120)
    assert proc.returncode == 0, proc.stdout + proc.stderr
    assert "recovered" in proc.stdout
    assert int(proc.stdout.split("recovered ")[1].split()[0]) > 1000


def test_a_full_disk_is_named_and_leaves_readable_files(tmp_path: Path) -> None:
    # A 1 MiB tmpfs: the recording fills it mid-run, then the records cannot be written.
    disk = tmp_path / "disk"
    _mount_tmpfs(disk, "1m")
    try:
        out = disk / "run"
        proc = hilbench("run", "--out", str(out))
        assert proc.returncode == 1, proc.stdout + proc.stderr
        first = proc.stdout.splitlines()[0]
        assert first.startswith("error: ") and "No space left on device" in first
        assert str(out) in first and "Traceback" not in proc.stdout + proc.stderr
        # Whichever file the disk refused first (the recording, or a per-cycle
        # record, which go to disk as the run goes) is named; a refused recording
        # says how to recover it.
        assert "recover" in first or "record:" in first, first
        saved = tmp_path / "saved"
        shutil.copytree(out, saved)  # out of the full disk, for the recovery
    finally:
        subprocess.run(["umount", "-l", str(disk)], check=False)
    _check_what_is_left(saved)


def test_a_file_size_limit_is_named_and_leaves_readable_files(tmp_path: Path) -> None:
    # RLIMIT_FSIZE (no root needed) makes every write past 200 kB fail with EFBIG, in the
    # run and in every process it starts: a portable stand-in for a full disk. (Per
    # file: the records' columns of a 1 s run stay well under it; the recording, about
    # 800 kB, does not. Its chunks are bounded (about 40 kB compressed) however far the
    # recorder falls behind, so the part before the limit holds whole chunks.)
    limit = 200_000

    def cap() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    out = tmp_path / "run"
    proc = hilbench("run", "--out", str(out), preexec_fn=cap)
    assert proc.returncode == 1, proc.stdout + proc.stderr
    # The run's other files fit: the recording's failure is named (how to recover it
    # too) beside the run's own summary.
    errors = [line for line in proc.stdout.splitlines() if line.startswith("error: ")]
    assert len(errors) == 1 and "File too large" in errors[0], proc.stdout
    assert "recording.mcap" in errors[0] and "--recover" in errors[0], errors[0]
    assert "Traceback" not in proc.stdout + proc.stderr
    _check_what_is_left(out)


# -- the other commands --------------------------------------------------------------------


def test_conformance_refuses_an_eds_that_does_not_load(tmp_path: Path) -> None:
    eds = tmp_path / "garbage.eds"
    eds.write_text("garbage\n")
    proc = hilbench("conformance", "--eds", str(eds), timeout=60)
    assert_usage_error(proc, str(eds), "no section headers")


def test_an_emulator_that_cannot_start_says_why(tmp_path: Path) -> None:
    # The emulator fed an EDS it refuses (the command checks first; a library user may not).
    from bench.config import BusConfig
    from bench.conformance.emulator import emulator
    from protocols.errors import PeerLostError

    eds = tmp_path / "garbage.eds"
    eds.write_text("garbage\n")
    with pytest.raises(PeerLostError) as err, emulator(
            BusConfig(channel=f"conf{os.getpid()}"), 1, eds=eds, boot_timeout_s=60):
        pass
    text = str(err.value)
    assert "exited with code 2" in text and "no section headers" in text


OTHER_BAD = [
    (["inspect", "/nonexistent.mcap"], "no such file"),
    (["inspect", "EDS"], "MCAP"),
    (["inspect", "--recover", "EDS"], "not an MCAP file"),
    (["record", "--out", "/nonexistent/dir/r.mcap"], "no such directory"),
    (["record", "--out", "r.mcap", "--duration", "-1"], "--duration"),
    (["record", "--out", "r.mcap", "--flush-ms", "nan"], "--flush-ms"),
    (["design", "ppi", "--ts-us", "0"], "--ts-us"),
    (["design", "hinf", "--starts", "0"], "--starts"),
    (["design", "ppi", "--out", "/nonexistent/dir/c.json"], "no such directory"),
    (["analyze", "--hinf", "/nonexistent.json"], "no such file"),
    (["analyze", "--hinf", "EDS"], "cannot read controller file"),
    (["analyze", "--grid", "0"], "--grid"),
    (["sweep", "--duration", "nan"], "--duration"),
    (["sweep", "--duration", "0.05"], "ends before the move"),
    (["sweep", "--jobs", "0"], "--jobs"),
    (["conformance", "--node", "0"], "--node"),
    (["conformance", "--eds", "/nonexistent.eds"], "no such file"),
    (["conformance", "--junit", "/nonexistent/dir/j.xml"], "no such directory"),
    (["conformance", "--width", "-1"], "--width"),
]


@pytest.mark.parametrize(("args", "word"), OTHER_BAD, ids=lambda a: " ".join(a)
                         if isinstance(a, list) else None)
def test_other_commands_refuse_bad_input(args: list[str], word: str, tmp_path: Path,
                                         monkeypatch: pytest.MonkeyPatch) -> None:
    eds = tmp_path / "garbage.eds"
    eds.write_text("garbage\n")
    args = [str(eds) if a == "EDS" else a for a in args]
    monkeypatch.chdir(tmp_path)
    assert_usage_error(in_process(*args), word)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["garbage.eds"], "files were written"
