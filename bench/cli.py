"""The ``hilbench`` command: one console script, one module per subcommand.

Each subcommand module has ``add_subparser(subparsers)`` and a ``run(args) -> int``.
User mistakes (bad flags, missing or malformed files, unwritable outputs) print
one line ``error: ...`` on stderr and exit with 2 before anything starts; a
failed run exits with 1 and names the process and its reason; a run that
completed with a result that is not valid exits with 3 (``hilbench run``); a
traceback appears only with ``--debug``.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from bench.commands._args import (
    EXIT_CODES_HELP,
    EXIT_FAILED,
    EXIT_INTERRUPTED,
    EXIT_USAGE,
    Parser,
)
from protocols.errors import ConfigError, HilBenchError

SUBCOMMANDS = ("run", "conformance", "record", "inspect", "design", "analyze", "sweep",
               "replay", "compare", "test")


def build_parser(commands: tuple[str, ...] = SUBCOMMANDS) -> argparse.ArgumentParser:
    """The parser with every subcommand (or only ``commands``, for a lighter start)."""
    parser = Parser(
        prog="hilbench",
        description="Hardware-in-the-loop bench over CAN for servo-driven flexible robot arms.",
        epilog=EXIT_CODES_HELP,
    )
    parser.add_argument("--debug", action="store_true", help="show tracebacks on errors")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in commands:
        importlib.import_module(f"bench.commands.{name}").add_subparser(sub)
    return parser


def main(argv: list[str] | None = None, commands: tuple[str, ...] = SUBCOMMANDS) -> int:
    """Entry point of ``hilbench``; returns the exit code."""
    parser = build_parser(commands)
    args = parser.parse_args(argv)
    # The words as given: `hilbench run scenario.toml FLAGS` lays the flags over the file's.
    args.argv = list(sys.argv[1:] if argv is None else argv)
    try:
        code: int = args.func(args)
        return code
    except ConfigError as err:
        if args.debug:
            raise
        print(f"error: {_one_line(err)}", file=sys.stderr)
        return EXIT_USAGE
    except (HilBenchError, OSError) as err:
        # OSError: a file the command writes or reads failed (disk full, permissions)
        # after its arguments were checked.
        if args.debug:
            raise
        print(f"error: {_one_line(err)}", file=sys.stderr)
        return EXIT_FAILED
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return EXIT_INTERRUPTED


def _one_line(err: BaseException) -> str:
    # Some parsers (configparser, json) explain over several lines.
    return "; ".join(line.strip() for line in str(err).splitlines() if line.strip())


if __name__ == "__main__":
    sys.exit(main())
