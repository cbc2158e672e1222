"""tools/canopennode-check: its arguments, checked before anything is built or booted.

The check itself (canopend from CANopenNode's sources under the conformance
suite in tools/vcan-vm) runs outside CI: its sources come from no package
registry. Its verdict table is in docs/conformance.md, section "CANopenNode".
"""

from __future__ import annotations

import subprocess
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
TOOL = REPO / "tools" / "canopennode-check"


def run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([str(TOOL), *args], capture_output=True, text=True, timeout=30,
                          stdin=subprocess.DEVNULL)


def test_help_names_the_steps_and_exit_codes() -> None:
    proc = run("--help")
    assert proc.returncode == 0
    for word in ("CANOPENLINUX_DIR", "0x1010:01", "--no-fd", "verdicts.md", "Exit codes"):
        assert word in proc.stdout


def fake_tree(root: Path, *, submodule: bool, eds: bool) -> Path:
    tree = root / "CANopenLinux"
    (tree / "CANopenNode" / "example").mkdir(parents=True)
    (tree / "Makefile").write_text("canopend:\n\tfalse\n")
    (tree / "CO_main_basic.c").write_text("")
    if submodule:
        (tree / "CANopenNode" / "CANopen.c").write_text("")
    if eds:
        (tree / "CANopenNode" / "example" / "DS301_profile.eds").write_text("")
    return tree


@pytest.mark.parametrize(
    ("args", "message"),
    [
        ((), "missing CANOPENLINUX_DIR"),
        (("--frobnicate", "x"), "unknown option --frobnicate"),
        (("--node", "0", "."), "--node 0: not a number 1-127"),
        (("--node", "x", "."), "--node x: not a number 1-127"),
        (("--timeout", "1.5", "."), "--timeout 1.5: not a whole number"),
        (("/nonexistent-tree",), "is not a CANopenLinux tree"),
    ],
)
def test_bad_arguments_exit_2_with_one_line(args: tuple[str, ...], message: str) -> None:
    proc = run(*args)
    assert proc.returncode == 2
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and message in lines[0], proc.stderr


def test_tree_without_submodule_or_eds_is_refused(tmp_path: Path) -> None:
    bare = fake_tree(tmp_path / "a", submodule=False, eds=False)
    proc = run(str(bare))
    assert proc.returncode == 2 and "git submodule update --init" in proc.stderr
    no_eds = fake_tree(tmp_path / "b", submodule=True, eds=False)
    proc = run(str(no_eds))
    assert proc.returncode == 2 and "DS301_profile.eds" in proc.stderr


def test_failed_build_exits_2_before_the_vm(tmp_path: Path) -> None:
    tree = fake_tree(tmp_path, submodule=True, eds=True)
    out = tmp_path / "out"
    proc = run("--out", str(out), str(tree))
    assert proc.returncode == 2
    assert "make canopend failed" in proc.stderr
    assert "tools/vcan-vm" not in proc.stderr and not out.exists()
