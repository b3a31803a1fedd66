"""The ``needlesim`` command line.

Each subcommand is a small function that parses nothing itself; argument parsing lives in
:func:`build_parser`. Errors a user can fix (a bad value, an unknown name) print one line,
``needlesim: error: ...``, and exit with status 2.
"""

from __future__ import annotations

import argparse
import sys

from needlesim import __version__


def _cmd_demo(args: argparse.Namespace) -> int:
    from needlesim.demo import demo_report

    print(demo_report())
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="needlesim",
        description="Physics-simulated testbed for needle insertion and steering in soft tissue.",
    )
    parser.add_argument("--version", action="version", version=f"needlesim {__version__}")
    commands = parser.add_subparsers(dest="command", metavar="COMMAND")
    demo = commands.add_parser("demo", help="print a short demonstration of the Chapter 3-5 models")
    demo.set_defaults(handler=_cmd_demo)
    return parser


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if not getattr(args, "handler", None):
        parser.print_help()
        return 0
    try:
        return args.handler(args)
    except ValueError as error:
        print(f"needlesim: error: {error}", file=sys.stderr)
        return 2
