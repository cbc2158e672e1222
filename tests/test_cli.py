"""Every command answers --help, and the CLI's exit codes are the documented ones."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from bench.cli import SUBCOMMANDS

ROOT = Path(__file__).resolve().parents[1]

COMMANDS = [
    ["-m", "bench.cli"],
    *[["-m", "bench.cli", name] for name in SUBCOMMANDS],
    ["-m", "drive_emulator"],
    ["-m", "bench.controller"],
    ["-m", "bench.embedded_bus"],
]


@pytest.mark.parametrize("command", COMMANDS, ids=lambda c: " ".join(c[1:]))
def test_help(command: list[str]) -> None:
    proc = subprocess.run([sys.executable, *command, "--help"], cwd=ROOT, capture_output=True,
                          text=True, timeout=60)
    assert proc.returncode == 0, proc.stderr
    assert "usage:" in proc.stdout


def test_controller_without_a_drive_fails_cleanly(tmp_path: Path) -> None:
    # A lone master on an empty bus: a clear error and exit code 1, no traceback.
    proc = subprocess.run(
        [sys.executable, "-m", "bench.controller", "--channel", f"empty{tmp_path.name}",
         "--boot-timeout", "1"],
        cwd=ROOT, capture_output=True, text=True, timeout=60,
        env={**__import__("os").environ, "HILBENCH_BUS_DIR": str(tmp_path)})
    assert proc.returncode == 1, proc.stderr
    assert "no boot-up" in proc.stderr and "Traceback" not in proc.stderr


def test_realtime_run_completes_and_counts_late_cycles(tmp_path: Path) -> None:
    proc = subprocess.run(
        [sys.executable, "-m", "bench.cli", "run", "--clock", "realtime", "--duration", "0.25",
         "--out", str(tmp_path / "rt")], cwd=ROOT, capture_output=True, text=True, timeout=120)
    m = json.loads((tmp_path / "rt" / "metrics.json").read_text())
    # On a busy machine real time may fall behind: then the run says it is not valid.
    if m["late_cycles"] > 0.05 * m["cycles"]:
        assert proc.returncode == 3 and "late_cycles" in m["verdict"]["reasons"], proc.stdout
    else:
        assert proc.returncode == 0, proc.stdout + proc.stderr
    assert m["cycles"] == 1000
    assert 0 <= m["late_cycles"] <= m["cycles"]
    assert m["scenario"]["clock"] == "realtime"
    # Real time means about 0.25 s of wall time for the control cycles.
    assert m["loop_wall_s"] >= 0.24


def test_master_takes_its_process_data_from_the_eds(tmp_path: Path) -> None:
    from bench.controller.master import process_data_maps
    from protocols import pdo
    from protocols.od import EDS_PATH

    rpdo1, tpdo1, tpdo2 = process_data_maps(1)
    assert (rpdo1, tpdo1, tpdo2) == (pdo.RPDO1_DEFAULT, pdo.TPDO1_DEFAULT, pdo.TPDO2_DEFAULT)
    # An EDS whose TPDO1 maps other objects: the controller refuses it clearly (exit 2).
    text = Path(EDS_PATH).read_text()
    start = text.index("[1A00sub1]")
    entry = text[start:text.index("[1A00sub2]")]
    other = entry.replace("0x60640020", "0x606C0020")
    assert other != entry, "test needs the EDS's default TPDO1 entry"
    eds = tmp_path / "other.eds"
    eds.write_text(text.replace(entry, other))
    proc = subprocess.run(
        [sys.executable, "-m", "bench.controller", "--eds", str(eds), "--channel", "x",
         "--boot-timeout", "1"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "EDS maps 0x1A00" in proc.stderr and "Traceback" not in proc.stderr
