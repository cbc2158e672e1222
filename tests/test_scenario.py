"""Scenario files: keys from the run flags, refusals before anything starts, references,
criteria and the campaign's report; one real run from a scenario file."""

from __future__ import annotations

import json
import math
import os
import subprocess
import sys
import xml.etree.ElementTree as ET
from pathlib import Path

import numpy as np
import pytest

from bench import cli
from bench import scenario as sc
from bench.campaign import Outcome
from bench.campaign.report import cases_of, write_junit, write_report
from bench.lifeline import child_env
from bench.reference import CsvReference, Move, Segment, Sequence, Sine, parse_reference
from bench.scenario.criteria import apply, evaluate, evaluate_relation

ROOT = Path(__file__).resolve().parents[1]


def write(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def refused(tmp_path: Path, text: str) -> str:
    with pytest.raises(sc.ScenarioError) as err:
        sc.load(write(tmp_path, text))
    return str(err.value)


# -- keys ----------------------------------------------------------------------------------

def test_every_run_flag_has_a_key_in_its_table() -> None:
    parser = sc.run_parser()
    keys = sc.keys(parser)
    flags = {a.dest for a in parser._actions if a.option_strings and a.dest != "help"}
    assert {k.name for k in keys.values()} == flags - sc.NOT_KEYS
    for path in ("plant.load", "plant.dead_time_us", "controller.law", "controller.controller",
                 "reference.amplitude_deg", "clock.clock", "clock.duration", "bus.fd",
                 "bus.interface", "telemetry.no_telemetry", "telemetry.connect"):
        assert path in keys, path


def test_a_flag_added_to_the_run_parser_gets_a_key_without_a_change_here() -> None:
    parser = sc.run_parser()
    present = {s for a in parser._actions for s in a.option_strings}
    for flag, kw in (("--controller-cmd", {}), ("--robot", {"choices": ["flex", "two-link"]})):
        if flag not in present:  # flags that other parts of the bench add
            parser.add_argument(flag, **kw)  # type: ignore[arg-type]
    parser.add_argument("--something-new", type=int)
    keys = sc.keys(parser)
    assert keys["controller.controller_cmd"].flag == "--controller-cmd"
    assert "two-link" in keys["plant.robot"].action.choices
    assert keys["run.something_new"].flag == "--something-new"


def test_a_scenario_becomes_the_run_flags(tmp_path: Path) -> None:
    ctrl = tmp_path / "ctrl.json"
    ctrl.write_text("{}")
    sf = sc.load(write(tmp_path, """
[scenario]
name = "n"
[plant]
load = 10
dead_time_us = 500
[controller]
controller = "ctrl.json"
[bus]
fd = false
bitrate = 500000
[clock]
duration = 0.5
[telemetry]
no_telemetry = true
"""))
    (cell,) = sf.cells
    args = sc.run_parser().parse_args(cell.argv)
    assert (args.load, args.dead_time_us, args.fd, args.bitrate, args.duration) == (
        10.0, 500.0, False, 500000, 0.5)
    assert args.controller == ctrl.resolve() and args.no_telemetry and args.law == "2dof-ppi"
    assert sf.name == cell.name == "n"


def test_flags_override_the_file() -> None:
    file_argv = ["--load", "10", "--law", "hinf", "--no-fd", "--duration", "0.5"]
    parser = sc.run_parser()
    merged = parser.parse_args(sc.merge(file_argv, ["--load", "12.5", "--controller", "c.json",
                                                    "--fd"], parser))
    assert merged.load == 12.5 and merged.fd and merged.duration == 0.5
    # --controller excludes the file's --law instead of clashing with it.
    assert merged.controller == Path("c.json") and merged.law == "2dof-ppi"


@pytest.mark.parametrize(("text", "line", "needle"), [
    ("[plant]\nload = 15\nwheels = 4\n", 3, "plant.wheels: unknown key"),
    ("[plant]\nlaw = 'hinf'\n", 2, "plant.law: unknown key (it is controller.law)"),
    ("[gearbox]\nratio = 50\n", 1, "gearbox: unknown table"),
    ("[plant]\nload = 11\n", 2, "plant.load: 11 is not one of 15, 12.5, 10"),
    ("[plant]\nload = '15'\n", 2, "plant.load: must be a number, not a string"),
    ("[plant]\n\ndead_time_us = -5\n", 3, "plant.dead_time_us: -5 us is out of range"),
    ("[plant]\nseed = 1.5\n", 2, "plant.seed: must be an integer"),
    ("[bus]\nfd = 1\n", 2, "bus.fd: must be true or false"),
    ("[controller]\nlaw = 'pid'\n", 2, "controller.law: pid is not one of"),
    ("[clock]\nduration = 0\n", 2, "clock.duration: 0 s is out of range"),
    ("[reference]\nkind = 'spline'\n", 2, "reference.kind: unknown kind 'spline'"),
    ("[reference]\nkind = 'sine'\nramp = 0.2\n", 3, "reference.ramp: sine has no such key"),
    ("[reference]\nkind = 'trapezoid'\nramp = 0.7\n", 1, "reference: reference 'trapezoid:"
     "ramp=0.7': ramp 0.7 must be in (0, 0.5]"),
    ("[criteria]\novershoot_pct = -1\n", 2, "criteria.overshoot_pct: -1 is impossible"),
    ("[criteria]\nwobble = 1\n", 2, "criteria.wobble: unknown criterion"),
    ("[criteria]\nemcy = 'some'\n", 2, "criteria.emcy: use \"none\" or an array"),
    ("[matrix]\n'plant.load' = []\n", 2, "matrix.plant.load: must be a non-empty array"),
    ("[matrix]\n'plant.load' = [15, 11]\n", 2, "matrix.plant.load: 11 is not one of"),
    ("[[fault]]\ncob = '0x181'\n", 1, 'fault[0]: needs kind = "..."'),
    ("[matrix]\n'plant.load' = [15, 10]\n[[relation]]\nmetric = 'overshoot_deg'\n"
     "a = {'plant.load' = 12.5}\nb = {'plant.load' = 15.0}\n", 3,
     "relation[0]: a: plant.load = 12.5 is not among the matrix's values"),
    ("[plant\nload = 15\n", None, "not valid TOML"),
])
def test_bad_scenarios_are_refused_with_file_line_key_and_reason(
        tmp_path: Path, text: str, line: int | None, needle: str) -> None:
    message = refused(tmp_path, text)
    path = str(tmp_path / "s.toml")
    assert message.startswith(f"{path}:{line}:" if line else path), message
    assert needle in message, message


def test_a_controller_file_and_the_run_flags_cannot_clash_in_one_file(tmp_path: Path) -> None:
    (tmp_path / "c.json").write_text("{}")
    message = refused(tmp_path, "[controller]\nlaw = 'hinf'\ncontroller = 'c.json'\n")
    assert "not allowed with argument" in message


def test_a_matrix_expands_into_named_cells(tmp_path: Path) -> None:
    sf = sc.load(write(tmp_path, """
[scenario]
name = "m"
[clock]
duration = 0.2
[matrix]
plant.load = [15.0, 10.0]
"controller.law" = ["ppi", "hinf"]
"""))
    assert [c.name for c in sf.cells] == ["m[load=15,law=ppi]", "m[load=15,law=hinf]",
                                          "m[load=10,law=ppi]", "m[load=10,law=hinf]"]
    parser = sc.run_parser()
    got = [(a.load, a.law) for a in (parser.parse_args(c.argv) for c in sf.cells)]
    assert got == [(15.0, "ppi"), (15.0, "hinf"), (10.0, "ppi"), (10.0, "hinf")]
    assert sf.cells[3].matrix == {"plant.load": 10.0, "controller.law": "hinf"}


def test_fault_tables_are_fault_specs(tmp_path: Path) -> None:
    sf = sc.load(write(tmp_path, """
[[fault]]
kind = "drop"
cob = "0x181"
at = 0.5
for = 0.02
[[fault]]
kind = "busoff"
node = "drive"
"""))
    args = sc.run_parser().parse_args(sf.cells[0].argv)
    assert args.fault == ["drop:cob=0x181,at=0.5,for=0.02", "busoff:node=drive"]


def test_the_shipped_scenarios_load() -> None:
    from bench.commands.test import plan, scenario_files

    loaded, jobs, serial = plan(scenario_files([ROOT / "scenarios"]), None)
    names = {sf.name for sf in loaded}
    assert {"fig8", "fig21", "chirp"} <= names
    assert len(jobs) == sum(len(sf.cells) for sf in loaded)
    # Each cell on the embedded bus has a channel of its own.
    channels = [j.argv[j.argv.index("--channel") + 1] for j in jobs]
    assert len(set(channels)) == len(jobs) and serial == [None] * len(jobs)


# -- references ----------------------------------------------------------------------------

@pytest.mark.parametrize("shape", ["scurve", "trapezoid"])
def test_moves_start_and_end_where_they_should_and_are_continuous(shape: str) -> None:
    m = Move(shape, 2.0, 0.01, 0.1)
    t = np.linspace(0, 0.2, 4001)
    x = np.array([m.arm_deg(v) for v in t])
    assert x[0] == 0.0 and x[-1] == 2.0 and m.end_s == pytest.approx(0.11)
    assert np.max(np.abs(np.diff(x))) < 2.0 * 0.01  # no jump
    assert np.all(np.diff(x) >= -1e-12)  # monotonic
    assert m.arm_deg(0.06) == pytest.approx(1.0)  # symmetric: half way at half time


def test_a_trapezoid_has_a_flat_top_speed() -> None:
    m = Move("trapezoid", 2.0, 0.0, 0.1, ramp=0.25)
    v = [(m.arm_deg(t + 1e-5) - m.arm_deg(t)) / 1e-5 for t in (0.03, 0.05, 0.07)]
    assert v == pytest.approx([2.0 / 0.075] * 3, rel=1e-6)


def test_a_step_a_sine_and_a_sequence() -> None:
    s = Move("step", 0.5, 0.02)
    assert s.arm_deg(0.0199) == 0.0 and s.arm_deg(0.02) == 0.5 and s.end_s == 0.02
    sine = Sine(1.0, 5.0, 0.0, cycles=2)
    assert sine.arm_deg(0.05) == pytest.approx(1.0) and sine.end_s == pytest.approx(0.4)
    assert sine.arm_deg(0.41) == 0.0
    seq = Sequence((Segment("scurve", 2.0, 0.1), Segment("hold", None, 0.1),
                    Segment("ramp", 1.0, 0.1), Segment("step", -1.0, 0.0)), start_s=0.0)
    assert seq.arm_deg(0.1) == pytest.approx(2.0) and seq.arm_deg(0.15) == 2.0
    assert seq.arm_deg(0.25) == pytest.approx(1.5) and seq.arm_deg(0.31) == -1.0
    assert seq.end_s == pytest.approx(0.3)


def test_a_csv_reference(tmp_path: Path) -> None:
    p = tmp_path / "r.csv"
    p.write_text("time_s,arm_deg\n0,0\n0.1,1\n0.2,1\n")
    r = CsvReference.load(p)
    assert r.arm_deg(0.05) == pytest.approx(0.5) and r.arm_deg(1.0) == 1.0 and r.end_s == 0.2
    assert parse_reference(f"csv:path={p}").arm_deg(0.05) == pytest.approx(0.5)
    p.write_text("time_s,arm_deg\n0,0\n0,1\n")
    with pytest.raises(ValueError, match="row 3: time 0 s does not increase"):
        CsvReference.load(p)
    p.write_text("t,x\n0,0\n")
    with pytest.raises(ValueError, match="first line must be 'time_s,arm_deg'"):
        CsvReference.load(p)


def test_reference_specs_name_what_is_wrong() -> None:
    assert parse_reference("sequence:segments=scurve/2/0.1;hold//0.2").end_s == pytest.approx(
        0.31)
    for spec, needle in (("sine:freq=0", "freq 0 is out of range"),
                         ("step:width=2", "step has no key 'width'"),
                         ("scurve:time=x", "time='x' is not a number"),
                         ("sequence:segments=wiggle/1/0.1", "segment shape 'wiggle'"),
                         ("csv", "csv needs path=FILE")):
        with pytest.raises(ValueError, match=needle):
            parse_reference(spec)


def test_a_csv_reference_in_a_scenario_is_relative_to_the_file(tmp_path: Path) -> None:
    (tmp_path / "ref.csv").write_text("time_s,arm_deg\n0,0\n0.1,1\n")
    sf = sc.load(write(tmp_path, "[reference]\nkind = 'csv'\npath = 'ref.csv'\n"))
    args = sc.run_parser().parse_args(sf.cells[0].argv)
    assert args.reference == f"csv:path={(tmp_path / 'ref.csv').resolve()}"


# -- criteria and the report ---------------------------------------------------------------

METRICS = {"overshoot_pct": 2.5, "overshoot_deg": 0.05, "settling_time_s": None,
           "iae_deg_s": 0.04, "final_error_deg": -0.01, "peak_following_error_deg": 0.6,
           "peak_torque_nm": 0.9, "peak_torque_applied_nm": 0.95, "late_cycles": 0,
           "missing_rpdo_cycles": 3, "bus_load": {"max_pct": 70.0},
           "emergencies": [[10, 0x8130, 0x11]], "verdict": {"valid": True, "reasons": [],
                                                           "notes": [], "explanations": {}}}


def test_criteria_pass_and_fail_on_the_metrics() -> None:
    criteria = {"overshoot_pct": 5, "settling_time_s": 0.5, "iae_deg_s": 0.01,
                "steady_state_error_deg": 0.02, "peak_torque_nm": 0.9, "late_cycles": 0,
                "bus_load_pct": 80, "emcy": [0x8130], "peak_following_error_deg": 1}
    by = {r["name"]: r for r in evaluate(criteria, METRICS)}
    assert by["overshoot_pct"]["passed"] and by["overshoot_pct"]["measured"] == 2.5
    assert not by["settling_time_s"]["passed"] and "never settled" in by["settling_time_s"][
        "reason"]
    assert not by["iae_deg_s"]["passed"] and by["iae_deg_s"]["limit"] == 0.01
    assert by["steady_state_error_deg"]["measured"] == 0.01
    # The drive's applied torque is the truth, not the command.
    assert not by["peak_torque_nm"]["passed"] and by["peak_torque_nm"]["measured"] == 0.95
    # A cycle without its RPDO at the drive is late too.
    assert not by["late_cycles"]["passed"] and by["late_cycles"]["measured"] == 3
    assert by["bus_load_pct"]["passed"] and by["emcy"]["passed"]
    assert not evaluate({"emcy": "none"}, METRICS)[0]["passed"]
    m = json.loads(json.dumps(METRICS))
    assert not apply(m, evaluate(criteria, m))
    assert set(m["verdict"]["failed_criteria"]) == {"settling_time_s", "iae_deg_s",
                                                     "peak_torque_nm", "late_cycles"}
    assert {"name", "passed", "limit", "measured", "reason"} == set(m["criteria"][0])


def test_relations_compare_cells() -> None:
    cells = [({"plant.load": 15.0}, {"overshoot_deg": 0.04}),
             ({"plant.load": 10.0}, {"overshoot_deg": 0.2})]
    rel = {"metric": "overshoot_deg", "op": ">", "factor": 2, "a": {"plant": {"load": 10.0}},
           "b": {"plant": {"load": 15.0}}}
    (r,) = evaluate_relation(rel, cells)
    assert r["passed"] and r["measured"] == 0.2
    (r,) = evaluate_relation({**rel, "factor": 6}, cells)
    assert not r["passed"]
    # A cell that never settled is worse than any that did.
    (r,) = evaluate_relation({**rel, "metric": "settling_time_s", "op": "<"},
                             [(v, {"settling_time_s": None if v["plant.load"] == 10 else 0.3})
                              for v, _ in cells])
    assert not r["passed"] and r["measured"] == math.inf


def test_junit_and_report_name_the_failed_criterion(tmp_path: Path) -> None:
    run = tmp_path / "runs" / "01-x"
    run.mkdir(parents=True)
    (run / "run.png").write_bytes(b"png")
    (run / "recording.mcap").write_bytes(b"mcap")
    m = json.loads(json.dumps(METRICS))
    apply(m, evaluate({"iae_deg_s": 0.01, "late_cycles": 5}, m))
    ok = json.loads(json.dumps(METRICS))
    apply(ok, [])
    outcomes = [Outcome(0, "s[load=15]", 0, ok, 1.5, str(tmp_path / "runs" / "00-x")),
                Outcome(1, "s[load=10]", 1, m, 2.5, str(run))]
    cases = cases_of("s.toml", outcomes, [{"name": "trend", "passed": False, "reason": "no"}])
    write_junit(tmp_path / "j.xml", cases)
    root = ET.parse(tmp_path / "j.xml").getroot()
    tcs = root.findall("./testsuite/testcase")
    assert [t.get("name") for t in tcs] == ["s[load=15]", "s[load=10]", "trend"]
    assert tcs[0].find("failure") is None
    failure = tcs[1].find("failure")
    assert failure is not None
    assert failure.get("message") == ("criterion iae_deg_s: limit 0.01, measured 0.04: IAE "
                                      "0.04 deg s > limit 0.01 deg s")
    assert root.get("failures") == "2"
    md, page = write_report(tmp_path / "report", cases, "t", "")
    text = md.read_text()
    assert "[png](../runs/01-x/run.png)" in text and "[mcap](../runs/01-x/recording.mcap)" in text
    assert "FAIL | s[load=10]" in text and "PASS | s[load=15]" in text
    assert 'href="../runs/01-x/recording.mcap"' in page.read_text()


# -- the command line ----------------------------------------------------------------------

def hilbench(*args: str, cwd: Path = ROOT) -> subprocess.CompletedProcess[str]:
    return subprocess.run([sys.executable, "-m", "bench.cli", *args], capture_output=True,
                          text=True, cwd=cwd, env=child_env(), timeout=300)


def test_bad_scenarios_exit_2_before_anything_starts(
        tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    # Refused by hilbench's main before anything starts: run here, in the test process.
    def here(*args: str) -> tuple[int, str]:
        code = cli.main(list(args))
        return code, capsys.readouterr().err

    bad = write(tmp_path, "[plant]\nload = 15\nwheels = 4\n")
    out = tmp_path / "out"
    run = here("run", str(bad), "--out", str(out))
    test = here("test", str(bad), str(ROOT / "scenarios"), "--results", str(out))
    for code, err in (run, test):
        assert code == 2, err
        assert err.strip() == f"error: {bad}:3: plant.wheels: unknown key"
    assert not out.exists()
    matrix = write(tmp_path, "[matrix]\n'plant.load' = [15, 10]\n", "m.toml")
    code, err = here("run", str(matrix))
    assert code == 2 and "hilbench test" in err


def test_a_scenario_file_runs_with_its_criteria_and_is_stored(tmp_path: Path) -> None:
    from bench.recording import read_metadata

    sf = write(tmp_path, """
[scenario]
name = "steps"
[plant]
load = 12.5
[clock]
duration = 0.3
[reference]
kind = "sequence"
start_s = 0.01
[[reference.segments]]
shape = "scurve"
to_deg = 1.0
time_s = 0.1
[[reference.segments]]
shape = "hold"
time_s = 0.05
[[reference.segments]]
shape = "trapezoid"
to_deg = 0.5
time_s = 0.1
[criteria]
late_cycles = 0
emcy = "none"
peak_torque_nm = 3.8
iae_deg_s = 1e-9
""")
    out = tmp_path / "out"
    # The command line's --load wins over the file's.
    proc = hilbench("run", str(sf), "--out", str(out), "--load", "10")
    assert proc.returncode == 1, proc.stdout + proc.stderr
    assert "criterion FAILED: iae_deg_s" in proc.stdout
    m = json.loads((out / "metrics.json").read_text())
    assert m["scenario"]["load_kg"] == 10.0
    assert m["scenario"]["reference"] == ("sequence:start=0.01,segments=scurve/1/0.1;hold//0.05;"
                                          "trapezoid/0.5/0.1")
    by = {r["name"]: r for r in m["criteria"]}
    assert by["late_cycles"]["passed"] and by["emcy"]["passed"] and by["peak_torque_nm"]["passed"]
    assert not by["iae_deg_s"]["passed"] and by["iae_deg_s"]["measured"] > 1e-9
    assert m["verdict"]["valid"] and m["verdict"]["failed_criteria"] == ["iae_deg_s"]
    assert m["scenario_file"]["name"] == "steps" and m["scenario_file"]["cli"][-2:] == [
        "--load", "10"]
    # The run followed the sequence: the reference the controller logged is the file's.
    from bench.recording import read_columns

    ctrl = read_columns(out / "recording.mcap", "controller/state")
    ref = parse_reference(m["scenario"]["reference"])
    assert np.allclose(ctrl["ref_deg"], [ref.arm_deg(t) for t in ctrl["time_s"]], atol=1e-9)
    stored = read_metadata(out / "recording.mcap")["scenario_file"]
    assert stored["text"] == sf.read_text() and stored["criteria"]["iae_deg_s"] == 1e-9
    assert os.path.basename(stored["path"]) == "s.toml"


def test_a_run_that_ends_before_its_move_is_refused_at_load(tmp_path: Path) -> None:
    message = refused(tmp_path, "[clock]\nduration = 0.05\n[reference]\nkind = 'scurve'\n"
                                "time_s = 0.2\n")
    assert "ends before the reference" in message and message.startswith(str(tmp_path))
