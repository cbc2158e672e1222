"""What a campaign writes: JUnit XML for CI, and a report directory (Markdown and HTML).

JUnit: one ``testsuite`` per scenario file, one ``testcase`` per cell (and per
relation between cells); a cell that did not pass has a ``failure`` whose
message names each failed criterion with its limit and measured value. The
report's summary table links each run's plot and recording, relative to the
report directory.
"""

from __future__ import annotations

import html
import os
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from bench.atomic import write_whole
from bench.campaign import Outcome


@dataclass
class Case:
    """One line of the report: a cell's outcome, or a relation's result."""

    suite: str
    name: str
    passed: bool
    time_s: float
    failures: list[str]
    outcome: Outcome | None = None


def cases_of(suite: str, outcomes: list[Outcome],
             relations: list[dict[str, Any]]) -> list[Case]:
    """The cases of one scenario file: its cells, then its relations."""
    out = [Case(suite, o.name, o.passed, o.wall_s, o.failures(), o) for o in outcomes]
    for r in relations:
        out.append(Case(suite, r["name"], r["passed"], 0.0,
                        [] if r["passed"] else [f"relation {r['name']}: {r['reason']}"]))
    return out


def write_junit(path: Path, cases: list[Case]) -> None:
    """JUnit XML: a testsuite per scenario file, a testcase per cell or relation."""
    root = ET.Element("testsuites", name="hilbench test", tests=str(len(cases)),
                      failures=str(sum(not c.passed for c in cases)))
    for suite in dict.fromkeys(c.suite for c in cases):
        mine = [c for c in cases if c.suite == suite]
        s = ET.SubElement(root, "testsuite", name=suite, tests=str(len(mine)),
                          failures=str(sum(not c.passed for c in mine)),
                          time=f"{sum(c.time_s for c in mine):.3f}")
        for c in mine:
            tc = ET.SubElement(s, "testcase", classname=suite, name=c.name,
                               time=f"{c.time_s:.3f}")
            if not c.passed:
                f = ET.SubElement(tc, "failure", message=c.failures[0] if c.failures else
                                  "failed")
                f.text = "\n".join(c.failures)
            if c.outcome is not None:
                ET.SubElement(tc, "system-out").text = f"run directory: {c.outcome.out_dir}"
    tree = ET.ElementTree(root)
    ET.indent(tree)
    write_whole(path, lambda tmp: tree.write(tmp, encoding="utf-8", xml_declaration=True))


def _row(c: Case, report: Path) -> dict[str, str]:
    m = (c.outcome.metrics if c.outcome else None) or {}

    def link(name: str) -> str:
        if c.outcome is None:
            return ""
        target = Path(c.outcome.out_dir) / name
        if not target.exists():
            return ""
        return os.path.relpath(target, report)

    over, st = m.get("overshoot_deg"), m.get("settling_time_s")
    return {
        "verdict": "PASS" if c.passed else "FAIL",
        "name": c.name,
        "overshoot": "" if not m else "n/a" if over is None else f"{over * 1000:.1f}",
        "settling": "" if not m else "not settled" if st is None else f"{st * 1000:.1f}",
        "iae": f"{m['iae_deg_s'] * 1000:.2f}" if "iae_deg_s" in m else "",
        "torque": f"{m['peak_torque_nm']:.3f}" if "peak_torque_nm" in m else "",
        "why": "; ".join(c.failures),
        "plot": link("run.png"),
        "recording": link("recording.mcap"),
        "metrics": link("metrics.json"),
    }


HEAD = ["verdict", "cell", "overshoot (mdeg)", "settling ±0.02° (ms)", "IAE (mdeg·s)",
        "peak torque (Nm)", "plot", "recording", "why not"]


def write_report(report: Path, cases: list[Case], title: str, note: str) -> list[Path]:
    """``summary.md`` and ``summary.html`` in ``report``; returns their paths."""
    report.mkdir(parents=True, exist_ok=True)
    rows = [_row(c, report) for c in cases]
    passed = sum(c.passed for c in cases)
    md = [f"# {title}", "", f"{passed} of {len(cases)} passed. {note}", "",
          "| " + " | ".join(HEAD) + " |", "|" + "---|" * len(HEAD)]
    for r in rows:
        cells = [r["verdict"], r["name"].replace("|", "\\|"), r["overshoot"], r["settling"],
                 r["iae"], r["torque"], f"[png]({r['plot']})" if r["plot"] else "",
                 f"[mcap]({r['recording']})" if r["recording"] else "",
                 r["why"].replace("|", "\\|")]
        md.append("| " + " | ".join(cells) + " |")
    md_path = report / "summary.md"
    text = "\n".join(md) + "\n"
    write_whole(md_path, lambda tmp: tmp.write_text(text))
    e = html.escape
    body = []
    for r in rows:
        color = "#d4edda" if r["verdict"] == "PASS" else "#f8d7da"
        links = [f'<a href="{e(r[k])}">{k}</a>' for k in ("plot", "recording", "metrics")
                 if r[k]]
        body.append(
            f'<tr style="background:{color}"><td>{r["verdict"]}</td><td>{e(r["name"])}</td>'
            f'<td>{r["overshoot"]}</td><td>{r["settling"]}</td><td>{r["iae"]}</td>'
            f'<td>{r["torque"]}</td><td>{" ".join(links[:1])}</td>'
            f'<td>{" ".join(links[1:])}</td><td>{e(r["why"])}</td></tr>')
    page = (f"<!doctype html><html><head><meta charset='utf-8'><title>{e(title)}</title>"
            "<style>body{font-family:sans-serif}td,th{padding:3px 8px;border:1px solid #ccc}"
            "table{border-collapse:collapse}</style></head><body>"
            f"<h1>{e(title)}</h1><p>{passed} of {len(cases)} passed. {e(note)}</p><table>"
            "<tr>" + "".join(f"<th>{e(h)}</th>" for h in HEAD) + "</tr>"
            + "".join(body) + "</table></body></html>\n")
    html_path = report / "summary.html"
    write_whole(html_path, lambda tmp: tmp.write_text(page))
    return [md_path, html_path]
