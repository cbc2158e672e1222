"""Every command answers --help, and the CLI's exit codes are the documented ones."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

from bench import cli
from bench.cli import SUBCOMMANDS

ROOT = Path(__file__).resolve().parents[1]

#: Fresh interpreters: ``hilbench --help`` builds every subcommand's parser there.
COMMANDS = [
    ["-m", "bench.cli"],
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


@pytest.mark.parametrize("name", SUBCOMMANDS)
def test_subcommand_help(name: str, capsys: pytest.CaptureFixture[str]) -> None:
    # The parsers are the ones `hilbench --help` built in a fresh interpreter above; a
    # subcommand's --help stops at its parser, so it runs here without a process start.
    with pytest.raises(SystemExit) as exit_:
        cli.main([name, "--help"])
    out = capsys.readouterr().out
    assert exit_.value.code == 0, out
    assert out.startswith(f"usage: hilbench {name}")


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
         "--max-late-pct", "2.5", "--out", str(tmp_path / "rt")], cwd=ROOT,
        capture_output=True, text=True, timeout=120)
    m = json.loads((tmp_path / "rt" / "metrics.json").read_text())
    assert m["max_late_fraction"] == 0.025
    # On a busy machine real time may fall behind: then the run says it is not valid.
    if max(m["late_cycles"], m["missing_rpdo_cycles"]) > 0.025 * m["cycles"]:
        assert proc.returncode == 3 and "late_cycles" in m["verdict"]["reasons"], proc.stdout
        assert "NOT VALID (exit code 3)" in proc.stdout and "--max-late-pct" in proc.stdout
    else:
        assert proc.returncode == 0, proc.stdout + proc.stderr
    assert m["cycles"] == 1000
    assert 0 <= m["late_cycles"] <= m["cycles"]
    assert m["scenario"]["clock"] == "realtime"
    # Real time means about 0.25 s of wall time for the control cycles.
    assert m["loop_wall_s"] >= 0.24


def test_master_takes_its_process_data_from_the_eds(tmp_path: Path) -> None:
    from bench.controller.master import load_process_data
    from protocols import pdo
    from protocols.od import EDS_PATH

    data = load_process_data(1)
    assert (data.rpdo1, data.tpdo1, data.tpdo2) == (
        pdo.RPDO1_DEFAULT, pdo.TPDO1_DEFAULT, pdo.TPDO2_DEFAULT)
    # The encoder counts at every SYNC, the statusword at every 4th (EDS 0x1801:2).
    assert (data.tpdo1_every, data.tpdo2_every) == (1, 4)
    assert [data.due(k) for k in range(1, 9)] == [1, 1, 1, 3, 1, 1, 1, 3]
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


@pytest.mark.parametrize(("comm", "tt", "why"), [
    ("1801", 255, "needs a synchronous cyclic TPDO2"),
    ("1801", 0, "needs a synchronous cyclic TPDO2"),
    ("1800", 2, "needs TPDO1 at every SYNC"),
    ("1400", 254, "needs a synchronous RPDO1"),
])
def test_master_refuses_transmission_types_it_cannot_run_on(
        tmp_path: Path, comm: str, tt: int, why: str) -> None:
    from protocols.od import EDS_PATH

    text = Path(EDS_PATH).read_text()
    start = text.index(f"[{comm}sub2]")
    end = text.index("\n\n", start)
    section = text[start:end]
    default = next(line for line in section.splitlines() if line.startswith("DefaultValue="))
    eds = tmp_path / "other.eds"
    eds.write_text(text[:start] + section.replace(default, f"DefaultValue={tt}") + text[end:])
    proc = subprocess.run(
        [sys.executable, "-m", "bench.controller", "--eds", str(eds), "--channel", "x",
         "--boot-timeout", "1"], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert why in proc.stderr and f"type {tt}" in proc.stderr and "Traceback" not in proc.stderr
