"""The ``hilbench`` command: one console script, one module per subcommand.

Each subcommand module has ``add_subparser(subparsers)`` and a ``run(args) -> int``.
User mistakes print ``error: ...`` on stderr and exit with 2; a failed run
exits with 1; a traceback appears only with ``--debug``.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from protocols.errors import HilBenchError

SUBCOMMANDS = ("run", "conformance", "record", "inspect", "design", "analyze", "sweep",
               "replay", "compare")


def build_parser(commands: tuple[str, ...] = SUBCOMMANDS) -> argparse.ArgumentParser:
    """The parser with every subcommand (or only ``commands``, for a lighter start)."""
    parser = argparse.ArgumentParser(
        prog="hilbench",
        description="Hardware-in-the-loop bench over CAN for servo-driven flexible robot arms.",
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
    try:
        code: int = args.func(args)
        return code
    except HilBenchError as err:
        if args.debug:
            raise
        print(f"error: {err}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("error: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
