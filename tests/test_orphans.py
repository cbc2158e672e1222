"""No orphans: whatever kills ``hilbench run`` (SIGKILL included), its children go too."""

from __future__ import annotations

import contextlib
import os
import shutil
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader

from bench.config import timing_slack
from tests.procs import alive, children

ROOT = Path(__file__).resolve().parents[1]




def _where_they_hang(left: dict[int, str], out: Path) -> str:
    """The stacks of the children still running (they dump them on SIGUSR1 into their
    logs, bench.lifeline) and the end of every log of the run."""
    for pid in left:
        with contextlib.suppress(ProcessLookupError):
            os.kill(pid, signal.SIGUSR1)
    time.sleep(1.0)
    parts = []
    for log in sorted(out.glob("*.log")) + sorted(out.glob("recorder.json")):
        parts.append(f"--- {log.name}\n" + "\n".join(log.read_text(errors="replace")
                                                     .splitlines()[-40:]))
    return "\n".join(parts)


@pytest.mark.slow
@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="reads /proc")
@pytest.mark.parametrize("sig", [signal.SIGKILL, signal.SIGTERM], ids=["SIGKILL", "SIGTERM"])
def test_killing_the_run_takes_every_child_along(tmp_path: Path, sig: signal.Signals) -> None:
    out = tmp_path / "run"
    bus_dir = Path(f"/tmp/hb-orphans-{os.getpid()}")  # short: it holds Unix sockets
    env = {**os.environ, "PYTHONPATH": str(ROOT), "HILBENCH_BUS_DIR": str(bus_dir)}
    with open(tmp_path / "run.log", "wb") as log:
        run = subprocess.Popen([sys.executable, "-m", "bench.cli", "run", "--duration", "120",
                                "--out", str(out)], env=env, stdout=log,
                               stderr=subprocess.STDOUT, start_new_session=True)
    try:
        deadline = time.monotonic() + 60 * timing_slack()
        kids: dict[int, str] = {}
        while time.monotonic() < deadline:
            kids = children(run.pid)
            names = " ".join(kids.values())
            recording = out / "recording.mcap"
            if all(n in names for n in ("drive_emulator", "bench.controller",
                                        "bench.commands.record", "bench.embedded_bus")) \
                    and recording.exists() and recording.stat().st_size > 200_000:
                # The loop runs: per-cycle telemetry reaches the file (the EDS
                # attachment and the metadata alone are about 30 kB).
                break
            assert run.poll() is None, (tmp_path / "run.log").read_text()
            time.sleep(0.1)
        else:
            pytest.fail(f"the run's four children did not come up: {kids}")
        time.sleep(1.0)  # mid-run
        os.kill(run.pid, sig)
        killed = time.monotonic()
        run.wait(30)
        # The promise is 1 s; the bound leaves room for a loaded machine (an orphan
        # lives on for good, so it still fails).
        bound = 10 * timing_slack()
        while any(alive(p) for p in kids) and time.monotonic() - killed < bound:
            time.sleep(0.02)
        gone_after = time.monotonic() - killed
        left = {p: c for p, c in kids.items() if alive(p)}
        assert not left, (f"still running {gone_after:.1f} s after {sig.name}: {left}\n"
                          + _where_they_hang(left, out))
        # What the bench promises: within a second (with the slack of a loaded machine).
        assert gone_after < 1.0 * timing_slack(), f"children took {gone_after:.2f} s"
    finally:
        for p in children(run.pid):
            os.kill(p, signal.SIGKILL)
        if run.poll() is None:
            run.kill()
            run.wait()
        shutil.rmtree(bus_dir, ignore_errors=True)
    # The recorder finished its file on the way out: a complete MCAP.
    recording = out / "recording.mcap"
    with open(recording, "rb") as f:
        summary = make_reader(f).get_summary()
    assert summary is not None and summary.statistics is not None
    assert summary.statistics.message_count > 0
