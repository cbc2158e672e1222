"""``hilbench test``: a campaign of real runs on the local pool and on a real Dask cluster
(a ``dask scheduler`` and two ``dask worker`` processes on loopback), with the same
verdicts and per-cycle data; JUnit read back with ElementTree."""

from __future__ import annotations

import json
import subprocess
import sys
import time
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pytest

from bench.lifeline import child_env
from bench.recording import read_columns
from bench.records import load_record

ROOT = Path(__file__).resolve().parents[1]

#: Six cells of 0.15 s (600 cycles) each, the S-curve done by 0.11 s: the campaign's
#: cost is the processes' start.
SIX = """
[scenario]
name = "six"
[clock]
duration = 0.15
[matrix]
"plant.load" = [15.0, 12.5, 10.0]
"controller.law" = ["2dof-ppi", "ppi"]
[criteria]
late_cycles = 0
emcy = "none"
peak_torque_nm = 3.8
[[relation]]
name = "the 15 kg feedforward pushes the 10 kg arm harder"
metric = "peak_torque_nm"
op = ">"
where = {"controller.law" = "2dof-ppi"}
a = {"plant.load" = 10.0}
b = {"plant.load" = 15.0}
"""
#: One cell that fails a criterion on purpose.
STRICT = """
[scenario]
name = "strict"
[clock]
duration = 0.15
[criteria]
iae_deg_s = 1e-9
"""

# Twenty real runs (seven local cells, six Dask tasks, the seven shipped cells), each
# a few seconds of process start-up on an idle machine and minutes under heavy load.
pytestmark = [pytest.mark.slow, pytest.mark.timeout(1800)]


def hilbench(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "bench.cli", *args], capture_output=True,
                          text=True, cwd=ROOT, env=child_env(), timeout=1200)


@pytest.fixture(scope="module")
def files(tmp_path_factory: pytest.TempPathFactory) -> tuple[Path, Path]:
    d = tmp_path_factory.mktemp("scenarios")
    (d / "six.toml").write_text(SIX)
    (d / "strict.toml").write_text(STRICT)
    return d / "six.toml", d / "strict.toml"


@pytest.fixture(scope="module")
def local(files: tuple[Path, Path], tmp_path_factory: pytest.TempPathFactory
          ) -> tuple[subprocess.CompletedProcess[str], Path]:
    out = tmp_path_factory.mktemp("local")
    proc = hilbench("test", *map(str, files), "-j", "2", "--results", str(out / "runs"),
                    "--report", str(out / "report"), "--junit", str(out / "junit.xml"))
    return proc, out


def test_the_campaign_judges_every_cell(local: tuple[subprocess.CompletedProcess[str], Path]
                                        ) -> None:
    proc, out = local
    assert proc.returncode == 1, proc.stdout + proc.stderr  # the strict cell fails
    lines = [ln for ln in proc.stdout.splitlines() if ln.startswith(("PASS", "FAIL"))]
    assert len(lines) == 8  # 7 cells and the relation, one line each as they finish
    assert sum(ln.startswith("PASS  six[") for ln in lines) == 6
    assert any(ln.startswith("FAIL  strict") for ln in lines)
    assert "the 15 kg feedforward pushes the 10 kg arm harder" in proc.stdout
    assert "test: 100%" in proc.stderr  # the progress bar
    summary = json.loads((out / "runs" / "campaign.json").read_text())
    assert [c["passed"] for c in summary["cells"]] == [True] * 6 + [False]


def test_junit_has_a_testcase_per_cell_and_names_the_failure(
        local: tuple[subprocess.CompletedProcess[str], Path]) -> None:
    _, out = local
    root = ET.parse(out / "junit.xml").getroot()
    cases = root.findall("./testsuite/testcase")
    assert len(cases) == 8 and root.get("failures") == "1"
    (failed,) = [c for c in cases if c.find("failure") is not None]
    assert failed.get("name") == "strict"
    failure = failed.find("failure")
    assert failure is not None
    message = failure.get("message") or ""
    assert message.startswith("criterion iae_deg_s: limit 1e-09, measured ")
    measured = float(message.split("measured ")[1].split(":")[0])
    assert measured > 1e-9


def test_the_report_links_every_run(local: tuple[subprocess.CompletedProcess[str], Path]
                                    ) -> None:
    _, out = local
    text = (out / "report" / "summary.md").read_text()
    assert "7 of 8 passed" in text
    for line in (ln for ln in text.splitlines() if ln.startswith("| PASS | six[")):
        png = line.split("[png](")[1].split(")")[0]
        mcap = line.split("[mcap](")[1].split(")")[0]
        assert (out / "report" / png).stat().st_size > 10_000
        assert len(read_columns(out / "report" / mcap, "controller/state")) == 600
    assert "<table>" in (out / "report" / "summary.html").read_text()


@pytest.fixture
def cluster(tmp_path: Path) -> Iterator[tuple[str, list[int]]]:
    """A Dask scheduler and two workers, bound to 127.0.0.1 only."""
    file = tmp_path / "scheduler.json"
    env = child_env()
    procs = [subprocess.Popen(
        [sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
         "--port", "0", "--no-dashboard", "--scheduler-file", str(file)],
        env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    try:
        deadline = time.monotonic() + 120
        while not file.exists() and time.monotonic() < deadline:
            time.sleep(0.2)
        address = json.loads(file.read_text())["address"]
        assert address.startswith("tcp://127.0.0.1:")
        for _ in range(2):
            procs.append(subprocess.Popen(
                [sys.executable, "-m", "distributed.cli.dask_worker", address, "--host",
                 "127.0.0.1", "--nthreads", "1", "--no-nanny", "--no-dashboard"],
                env=env, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
        # Waited for from another process: a client here would leave its threads behind.
        subprocess.run([sys.executable, "-c", "import sys; from distributed import Client; "
                        "Client(sys.argv[1], timeout='60s').wait_for_workers(2, timeout=120)",
                        address], env=env, check=True, timeout=240, capture_output=True)
        yield address, [p.pid for p in procs[1:]]
    finally:
        for p in reversed(procs):
            p.terminate()
        for p in procs:
            try:
                p.wait(timeout=20)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()


def per_cycle(run: Path) -> dict[str, np.ndarray]:
    with load_record(run / "drive.rec") as drive, load_record(run / "controller.rec") as ctrl:
        out = {**{f"drive.{k}": drive[k] for k in drive.files if k != "stats_json"},
               **{f"ctrl.{k}": ctrl[k] for k in ctrl.files
                  if k not in ("meta_json", "loop_wall_s")}}
    rec = read_columns(run / "recording.mcap", "controller/state")
    out.update({f"rec.{k}": rec[k] for k in rec.dtype.names or () if k != "t"})
    return out


def test_a_dask_cluster_gives_the_local_verdicts_and_per_cycle_data(
        files: tuple[Path, Path], local: tuple[subprocess.CompletedProcess[str], Path],
        cluster: tuple[str, list[int]], tmp_path: Path) -> None:
    address, workers = cluster
    proc = hilbench("test", str(files[0]), "--scheduler", address, "--results",
                    str(tmp_path / "runs"), "--junit", str(tmp_path / "junit.xml"), "--quiet")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    remote = json.loads((tmp_path / "runs" / "campaign.json").read_text())["cells"]
    here = json.loads((local[1] / "runs" / "campaign.json").read_text())["cells"][:6]
    # Each cell ran as a task in a worker process, and both workers took some.
    assert {c["runner_pid"] for c in remote} == set(workers)
    assert [(c["name"], c["passed"]) for c in remote] == [(c["name"], c["passed"]) for c in here]
    for r, h in zip(remote, here, strict=True):
        a, b = per_cycle(Path(r["out_dir"])), per_cycle(Path(h["out_dir"]))
        assert a.keys() == b.keys() and len(a["ctrl.time_s"]) == 600
        for k in a:
            assert np.array_equal(a[k], b[k]), (r["name"], k)
        ma = json.loads((Path(r["out_dir"]) / "metrics.json").read_text())
        mb = json.loads((Path(h["out_dir"]) / "metrics.json").read_text())
        assert ma["criteria"] == mb["criteria"] and ma["verdict"] == mb["verdict"]


def test_the_shipped_scenarios_pass(tmp_path: Path) -> None:
    # The bench's own self-tests: the paper's claims as criteria and relations.
    # The paper's cases at the top of scenarios/ (faults/, two-link/ and external/ have
    # tests of their own).
    shipped = sorted(str(p) for p in (ROOT / "scenarios").glob("*.toml"))
    proc = hilbench("test", *shipped, "--results", str(tmp_path / "runs"),
                    "--junit", str(tmp_path / "junit.xml"), "--quiet")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    root = ET.parse(tmp_path / "junit.xml").getroot()
    names = {c.get("name") for c in root.iter("testcase")}
    assert root.get("failures") == "0"
    assert {"chirp", "fig8[load=10]", "fig21[load=10,law=hinf-afb]",
            "Fig. 8: the 15 kg feedforward fits 10 kg worse",
            "Fig. 21: H-inf+AFB settles sooner than P-PI [load=10.0]"} <= names


def test_the_fault_scenarios_pass(tmp_path: Path) -> None:
    # One scenario per fault class, each with the reactions it must cause: every one
    # ends as its scenario expects (the killed master: no measurement, exit 3).
    proc = hilbench("test", str(ROOT / "scenarios" / "faults"), "-j", "2", "--results",
                    str(tmp_path / "runs"), "--junit", str(tmp_path / "junit.xml"), "--quiet")
    assert proc.returncode == 0, proc.stdout + proc.stderr
    root = ET.parse(tmp_path / "junit.xml").getroot()
    assert root.get("failures") == "0"
    assert len(list(root.iter("testcase"))) == len(list((ROOT / "scenarios" / "faults")
                                                        .glob("*.toml")))
    died = json.loads(next((tmp_path / "runs").glob("*master-dies*/metrics.json")).read_text())
    assert died["verdict"]["reasons"] == ["controller_died"]
    assert died["fault_reactions"] and all(r["passed"] for r in died["fault_reactions"])
