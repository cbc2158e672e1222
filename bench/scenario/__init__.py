"""Scenario files: one TOML file (stdlib ``tomllib``) holds a whole bench run.

Every flag of ``hilbench run`` has a key, derived from the run parser itself
(the flag's ``dest``) and grouped in a table: ``[plant]``, ``[bus]``,
``[clock]``, ``[reference]``, ``[controller]``, ``[telemetry]`` (see
:data:`TABLE_OF`; a flag of the plain option group that no table claims lives
in ``[run]``). A flag added to ``hilbench run`` thus gets its key without a
change here. Besides the flags:

- ``[scenario]``: ``name`` and ``description``;
- ``[reference]``: ``kind`` (scurve, trapezoid, step, sine, sequence, csv) and its
  parameters, joined into ``--reference``;
- ``[[fault]]``: each table is one ``--fault`` spec, ``{kind = "drop", cob =
  "0x181", at = 0.5}`` = ``drop:cob=0x181,at=0.5``;
- ``[criteria]``: pass/fail limits checked against ``metrics.json``
  (:mod:`bench.scenario.criteria`);
- ``[matrix]``: key paths with lists of values (``"plant.load" = [15, 10]``),
  expanded into cells (their product);
- ``[[relation]]``: comparisons between the cells of the matrix (the paper's
  trends), checked by ``hilbench test``.

Everything is checked before anything starts: unknown keys, wrong types and
impossible values raise :class:`ScenarioError` naming the file, the line where
it can be found, the key path and the reason.
"""

from __future__ import annotations

import argparse
import itertools
import json
import re
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from protocols.errors import ConfigError

#: Tables of the flags of the plain option group (the other groups are tables of their
#: own: ``bus``, ``telemetry``). A dest that none names is a key of ``[run]``.
TABLE_OF: dict[str, str] = {
    "load": "plant", "dead_time_us": "plant", "coulomb_nm": "plant", "seed": "plant",
    "robot": "plant", "m2_step": "plant", "arm_params": "plant",
    "joint_reference": "reference",
    "law": "controller", "controller": "controller", "ff_load": "controller",
    "controller_cmd": "controller", "external": "controller",
    "amplitude_deg": "reference", "move_time": "reference", "move_start": "reference",
    "reference": "reference",
    "clock": "clock", "duration": "clock", "max_late_pct": "clock",
}
#: Tables of the run parser's argument groups, by group title.
GROUP_TABLES = {"bus": "bus", "recording": "telemetry", "telemetry network (Zenoh)": "telemetry"}
#: Exit codes a scenario may expect of its run (``[scenario] expect_exit``): 0 valid and
#: every criterion met (the default), 1 a failed verdict, 3 a run that is no measurement
#: (a killed master); anything else is never a pass.
EXPECTABLE_EXITS = (0, 1, 3)
#: Flags that are no scenario's business.
NOT_KEYS = {"help", "scenario", "scenario_record"}
#: Path flags that name outputs: relative to the working directory, not to the file.
OUTPUTS = {"out", "recording"}
#: Tables that are not flags.
SPECIAL = {"scenario", "criteria", "matrix", "relation", "fault"}
#: ``[reference]`` keys of a ``kind`` and the spec keys they become.
REFERENCE_KEYS = {"amplitude_deg": "amplitude", "start_s": "start", "time_s": "time",
                  "ramp": "ramp", "freq_hz": "freq", "cycles": "cycles", "path": "path",
                  "segments": "segments"}


class ScenarioError(ConfigError):
    """A scenario file that cannot run; the message names file, line, key and reason."""


@dataclass(frozen=True)
class Key:
    """One scenario key: the table, the key and the run flag it stands for."""

    table: str
    name: str
    action: argparse.Action

    @property
    def path(self) -> str:
        """``table.key``."""
        return f"{self.table}.{self.name}"

    @property
    def flag(self) -> str:
        """The long option (``--dead-time-us``)."""
        return next(o for o in self.action.option_strings if o.startswith("--"))


def run_parser() -> argparse.ArgumentParser:
    """The parser of ``hilbench run`` (as the CLI builds it)."""
    from bench.cli import build_parser

    parser = build_parser(("run",))
    sub = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    run: argparse.ArgumentParser = sub.choices["run"]
    return run


def keys(parser: argparse.ArgumentParser | None = None) -> dict[str, Key]:
    """Every scenario key of the run flags, by ``table.key``."""
    parser = parser or run_parser()
    out: dict[str, Key] = {}
    for group in parser._action_groups:
        for action in group._group_actions:
            if action.dest in NOT_KEYS or not action.option_strings:
                continue
            table = GROUP_TABLES.get(group.title or "") or TABLE_OF.get(action.dest, "run")
            if action.dest == "fault":
                table = "fault"
            key = Key(table, action.dest, action)
            out[key.path] = key
    return out


@dataclass
class Cell:
    """One run of a scenario: its flags, criteria and where it sits in the matrix."""

    name: str
    argv: list[str]
    values: dict[str, Any]
    matrix: dict[str, Any] = field(default_factory=dict)


@dataclass
class ScenarioFile:
    """A loaded, checked scenario file."""

    path: Path
    text: str
    name: str
    description: str
    cells: list[Cell]
    criteria: dict[str, Any]
    relations: list[dict[str, Any]]
    expect_exit: int = 0

    def record(self, cell: Cell) -> dict[str, Any]:
        """What a run stores about its scenario (recording metadata, metrics.json)."""
        return {"path": str(self.path), "name": self.name, "cell": cell.name,
                "matrix": cell.matrix, "values": cell.values, "argv": cell.argv,
                "criteria": self.criteria, "text": self.text,
                "expect_exit": self.expect_exit}


class _Where:
    """Line numbers of keys in a TOML text, found by a light scan (tomllib has none)."""

    _HEADER = re.compile(r"^\s*\[\[?\s*([^\]]+?)\s*\]\]?\s*(#.*)?$")
    _KEY = re.compile(r"""^\s*("([^"]+)"|'([^']+)'|[A-Za-z0-9_.-]+)\s*=""")

    def __init__(self, text: str) -> None:
        self.lines: dict[str, int] = {}
        table = ""
        arrays: dict[str, int] = {}
        for n, line in enumerate(text.splitlines(), start=1):
            h = self._HEADER.match(line)
            if h:
                table = h.group(1).replace('"', "").replace("'", "").replace(" ", "")
                self.lines.setdefault(table, n)
                if line.lstrip().startswith("[["):
                    arrays[table] = arrays.get(table, -1) + 1
                    table = f"{table}[{arrays[table]}]"
                    self.lines.setdefault(table, n)
                continue
            k = self._KEY.match(line)
            if k:
                name = k.group(2) or k.group(3) or k.group(1)
                self.lines.setdefault(f"{table}.{name}" if table else name, n)

    def line(self, path: str) -> int | None:
        """The line of ``path`` (or of its nearest enclosing table)."""
        bare = re.sub(r"\[\d+\]", "", path)
        for p in (path, bare):
            found = self._find(p)
            if found is not None:
                return found
        return None

    def _find(self, path: str) -> int | None:
        while path:
            if path in self.lines:
                return self.lines[path]
            path = path.rpartition(".")[0]
        return None


def load(path: Path) -> ScenarioFile:
    """Read, check and expand a scenario file.

    Raises
    ------
    ScenarioError
        On anything that would not run, before anything starts.
    """
    try:
        text = path.read_text()
    except OSError as err:
        raise ScenarioError(f"scenario {path}: {err.strerror or err}") from err
    except UnicodeDecodeError as err:
        raise ScenarioError(f"scenario {path}: not UTF-8 text ({err.reason})") from err
    return loads(text, path)


def loads(text: str, path: Path = Path("<string>")) -> ScenarioFile:
    """:func:`load` from a string; relative paths in it are relative to ``path``'s folder."""
    where = _Where(text)

    def error(key: str, reason: str) -> ScenarioError:
        line = where.line(key)
        at = f"{path}:{line}" if line else str(path)
        return ScenarioError(f"{at}: {key}: {reason}" if key else f"{at}: {reason}")

    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as err:
        raise ScenarioError(f"{path}: not valid TOML: {err}") from None
    known = keys()
    tables = {k.table for k in known.values()} | SPECIAL
    for name, value in data.items():
        if name not in tables:
            raise error(name, f"unknown table (tables: {', '.join(sorted(tables))})")
        if name in ("fault", "relation"):
            if not isinstance(value, list):
                raise error(name, f"must be an array of tables: [[{name}]]")
        elif not isinstance(value, dict):
            raise error(name, f"must be a table: [{name}]")
    meta = data.get("scenario", {})
    for k in meta:
        if k not in ("name", "description", "expect_exit"):
            raise error(f"scenario.{k}", "unknown key (keys: name, description, expect_exit)")
        if k == "expect_exit":
            if meta[k] not in EXPECTABLE_EXITS or isinstance(meta[k], bool):
                raise error(f"scenario.{k}", f"must be one of "
                            f"{', '.join(map(str, EXPECTABLE_EXITS))}, not {meta[k]!r}")
        elif not isinstance(meta[k], str):
            raise error(f"scenario.{k}", f"must be a string, not {_type(meta[k])}")
    base = {t: dict(v) for t, v in data.items() if t not in SPECIAL}
    faults = data.get("fault", [])
    matrix = _flatten(data.get("matrix", {}))
    for key, values in matrix.items():
        if not isinstance(values, list) or not values:
            raise error(f"matrix.{key}", "must be a non-empty array of values")
        table, _, name = key.partition(".")
        if table in SPECIAL or not name:
            raise error(f"matrix.{key}", "must name a run key as TABLE.KEY, e.g. plant.load")
        if key in known:
            for value in values:
                _flag(known[key], value, path, error, f"matrix.{key}")
    from bench.scenario.criteria import check_criteria

    criteria = data.get("criteria", {})
    try:
        check_criteria(criteria)
    except ValueError as err:
        key, _, reason = str(err).partition(": ")
        raise error(f"criteria.{key}", reason) from None
    cells: list[Cell] = []
    combos = list(itertools.product(*matrix.values())) or [()]
    stem = meta.get("name") or path.stem
    for combo in combos:
        tables_ = {t: dict(v) for t, v in base.items()}
        chosen: dict[str, Any] = {}
        for key, value in zip(matrix, combo, strict=True):
            table, _, name = key.partition(".")
            tables_.setdefault(table, {})[name] = value
            chosen[key] = value
        argv = _argv(tables_, faults, known, path, error)
        label = ",".join(f"{k.rpartition('.')[2]}={_short(v)}" for k, v in chosen.items())
        values = {t: v for t, v in tables_.items()}
        cells.append(Cell(f"{stem}[{label}]" if label else stem, argv, values, chosen))
    relations = data.get("relation", [])
    for i, rel in enumerate(relations):
        _check_relation(rel, matrix, lambda r, i=i: error(f"relation[{i}]", r))
    parse_check = run_parser()
    for cell in cells:
        _parse(parse_check, cell.argv, path, cell.name)
    return ScenarioFile(path, text, stem, meta.get("description", ""), cells, criteria,
                        relations, int(meta.get("expect_exit", 0)))


def _short(value: Any) -> str:
    return f"{value:g}" if isinstance(value, float) else str(value)


def _type(value: Any) -> str:
    return {bool: "a boolean", int: "an integer", float: "a number", str: "a string",
            list: "an array", dict: "a table"}.get(type(value), type(value).__name__)


def _flatten(table: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    out: dict[str, Any] = {}
    for k, v in table.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}."))
        else:
            out[f"{prefix}{k}"] = v
    return out


def _argv(tables: dict[str, dict[str, Any]], faults: list[Any], known: dict[str, Key],
          path: Path, error: Any) -> list[str]:
    """The run flags of a scenario's tables."""
    argv: list[str] = []
    by_dest = {k.name: k for k in known.values()}
    for table, entries in tables.items():
        if table == "reference" and "kind" in entries:
            entries = dict(entries)
            argv += ["--reference", _reference_spec(entries, path, error)]
        for name, value in entries.items():
            key_path = f"{table}.{name}"
            key = known.get(key_path)
            if key is None:
                other = by_dest.get(name)
                hint = f" (it is {other.path})" if other and other.table != "fault" else ""
                raise error(key_path, f"unknown key{hint}")
            argv += _flag(key, value, path, error)
    if faults:
        key = known.get("fault.fault")
        if key is None:
            raise error("fault", "this bench's `hilbench run` has no --fault")
        for i, f in enumerate(faults):
            if not isinstance(f, dict) or not isinstance(f.get("kind"), str):
                raise error(f"fault[{i}]", "needs kind = \"...\" (e.g. kind = \"drop\")")
            rest = ",".join(f"{k}={_short(v)}" for k, v in f.items() if k != "kind")
            argv += _flag(key, f["kind"] + (f":{rest}" if rest else ""), path, error,
                          f"fault[{i}]")
    return argv


def _reference_spec(entries: dict[str, Any], path: Path, error: Any) -> str:
    from bench.reference import KINDS, SPEC_KEYS

    kind = entries.pop("kind")
    if kind not in KINDS:
        raise error("reference.kind", f"unknown kind {kind!r} (use {', '.join(KINDS)})")
    for legacy in ("move_time", "move_start", "reference"):
        if legacy in entries:
            raise error(f"reference.{legacy}", f"not with kind = {kind!r} (use start_s / "
                        "time_s)")
    parts = []
    for k in list(entries):
        spec_key = REFERENCE_KEYS.get(k)
        if spec_key is None or spec_key not in SPEC_KEYS[kind]:
            allowed = [t for t, s in REFERENCE_KEYS.items() if s in SPEC_KEYS[kind]]
            raise error(f"reference.{k}", f"{kind} has no such key (keys: kind, "
                        f"{', '.join(allowed)})")
        value = entries.pop(k)
        if spec_key == "segments":
            value = _segments(value, error)
        elif spec_key == "path":
            if not isinstance(value, str):
                raise error(f"reference.{k}", f"must be a string, not {_type(value)}")
            value = str((path.parent / value).resolve())
        elif isinstance(value, bool) or not isinstance(value, int | float):
            raise error(f"reference.{k}", f"must be a number, not {_type(value)}")
        parts.append(f"{spec_key}={_short(value) if not isinstance(value, str) else value}")
    spec = kind + (":" + ",".join(parts) if parts else "")
    from bench.reference import parse_reference

    try:
        parse_reference(spec)
    except ValueError as err:
        raise error("reference", str(err)) from None
    return spec


def _segments(value: Any, error: Any) -> str:
    if not isinstance(value, list) or not value:
        raise error("reference.segments", "must be an array of tables {shape, to_deg, time_s}")
    out = []
    for i, seg in enumerate(value):
        where = f"reference.segments[{i}]"
        if not isinstance(seg, dict):
            raise error(where, f"must be a table, not {_type(seg)}")
        extra = set(seg) - {"shape", "to_deg", "time_s"}
        if extra:
            raise error(where, f"unknown key {sorted(extra)[0]!r} (keys: shape, to_deg, time_s)")
        to = seg.get("to_deg", "")
        for k in ("to_deg", "time_s"):
            v = seg.get(k, 0)
            if isinstance(v, bool) or not isinstance(v, int | float):
                raise error(f"{where}.{k}", f"must be a number, not {_type(v)}")
        out.append(f"{seg.get('shape', '')}/{'' if to == '' else _short(to)}/"
                   f"{_short(seg.get('time_s', 0))}")
    return ";".join(out)


def _flag(key: Key, value: Any, path: Path, error: Any, where: str | None = None) -> list[str]:
    """The argv of one key, its value checked the way the flag checks it."""
    where = where or key.path
    action = key.action
    if isinstance(action, argparse.BooleanOptionalAction):
        if not isinstance(value, bool):
            raise error(where, f"must be true or false, not {_type(value)}")
        return [key.flag if value else "--no-" + key.flag[2:]]
    if action.nargs == 0:  # store_true / store_const
        if not isinstance(value, bool):
            raise error(where, f"must be true or false, not {_type(value)}")
        return [key.flag] if value else []
    values = value if isinstance(action, argparse._AppendAction) and isinstance(value, list) \
        else [value]
    out: list[str] = []
    for v in values:
        out += [key.flag, _value(key, v, path, error, where)]
    return out


def _value(key: Key, value: Any, path: Path, error: Any, where: str) -> str:
    action = key.action
    typ = action.type
    numeric = typ in (int, float) or getattr(typ, "__name__", "") in ("number", "integer")
    if isinstance(value, bool | list | dict):
        raise error(where, f"must be {'a number' if numeric else 'a string'}, not "
                    f"{_type(value)}")
    if numeric and not isinstance(value, int | float):
        raise error(where, f"must be a number, not {_type(value)}")
    if getattr(typ, "__name__", "") == "integer" and not isinstance(value, int):
        raise error(where, f"must be an integer, not {_type(value)}")
    if not numeric and not isinstance(value, str):
        raise error(where, f"must be a string, not {_type(value)}")
    text = value if isinstance(value, str) else repr(value)
    if typ is Path and action.dest not in OUTPUTS:
        text = str((path.parent / text).resolve())
    if callable(typ):
        try:
            converted = typ(text)
        except (argparse.ArgumentTypeError, ValueError, TypeError) as err:
            raise error(where, str(err) or f"invalid value {text!r}") from None
    else:
        converted = text
    if action.choices is not None and converted not in action.choices:
        choices = ", ".join(_short(c) for c in action.choices)
        raise error(where, f"{_short(value)!s} is not one of {choices}")
    return text


def _check_relation(rel: Any, matrix: dict[str, Any], error: Any) -> None:
    from bench.scenario.criteria import RELATION_METRICS

    if not isinstance(rel, dict):
        raise error("must be a table")
    allowed = {"name", "metric", "where", "a", "b", "op", "factor"}
    extra = set(rel) - allowed
    if extra:
        raise error(f"unknown key {sorted(extra)[0]!r} (keys: {', '.join(sorted(allowed))})")
    if rel.get("metric") not in RELATION_METRICS:
        raise error(f"metric {rel.get('metric')!r}: use one of {', '.join(RELATION_METRICS)}")
    if rel.get("op", "<") not in ("<", ">"):
        raise error("op must be '<' or '>'")
    factor = rel.get("factor", 1.0)
    if isinstance(factor, bool) or not isinstance(factor, int | float) or factor <= 0:
        raise error("factor must be a positive number")
    for part in ("where", "a", "b"):
        sel = rel.get(part, {})
        if not isinstance(sel, dict) or (part != "where" and not sel):
            raise error(f"{part} must be a table of matrix keys and values")
        for k, v in _flatten(sel).items():
            if k not in matrix:
                raise error(f"{part}: {k} is not a key of [matrix] ({', '.join(matrix)})")
            if v not in matrix[k]:
                raise error(f"{part}: {k} = {v!r} is not among the matrix's values")
    if set(_flatten(rel["a"])) != set(_flatten(rel["b"])):
        raise error("a and b must set the same matrix keys")


def _parse(parser: argparse.ArgumentParser, argv: list[str], path: Path, cell: str) -> None:
    """The cell's flags through the run parser (mutual exclusions, last checks)."""
    import contextlib
    import io

    from bench.commands.run import scenario_of

    err = io.StringIO()
    try:
        with contextlib.redirect_stderr(err):
            args = parser.parse_args(argv)
    except SystemExit:
        message = err.getvalue().strip().splitlines()[-1:] or ["invalid"]
        raise ScenarioError(f"{path}: {cell}: {message[0].removeprefix('error: ')}") from None
    try:
        scenario_of(args)  # what the runner refuses (a run that ends before its move, ...)
    except ConfigError as e:
        raise ScenarioError(f"{path}: {cell}: {e}") from None


def merge(scenario_argv: list[str], cli_argv: list[str],
          parser: argparse.ArgumentParser | None = None) -> list[str]:
    """The scenario's flags with the command line's on top: a flag given on the command
    line replaces the file's (and the file's flags that exclude it, such as ``--law``
    for ``--controller``)."""
    parser = parser or run_parser()
    given = {a.dest for a in parser._actions if any(
        tok == o or tok.startswith(o + "=") for tok in cli_argv for o in a.option_strings)}
    for group in parser._mutually_exclusive_groups:
        dests = {a.dest for a in group._group_actions}
        if dests & given:
            given |= dests
    by_flag = {o: a for a in parser._actions for o in a.option_strings}
    kept: list[str] = []
    i = 0
    while i < len(scenario_argv):
        tok = scenario_argv[i]
        action = by_flag.get(tok)
        if action is None and tok.startswith("--no-"):
            action = by_flag.get("--" + tok[5:])
        width = 1 if action is None or action.nargs == 0 else 2
        if action is None or action.dest not in given:
            kept += scenario_argv[i:i + width]
        i += width
    return kept + cli_argv


def dump_keys() -> str:
    """The keys of the run flags, one per line (``docs/scenarios.md`` lists them)."""
    lines = []
    for key in sorted(keys().values(), key=lambda k: k.path):
        help_text = (key.action.help or "").split(" (default")[0].replace("\n", " ")
        lines.append(f"{key.path:28} {key.flag:20} {help_text}")
    return "\n".join(lines)


def canonical(record: dict[str, Any]) -> str:
    """A scenario record as one JSON line (recording metadata)."""
    return json.dumps(record, sort_keys=True)
