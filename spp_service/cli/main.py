"""Entry point of the ``spp`` command.

Each subcommand group lives in its own module of this package and exposes
``register(subparsers)``, which adds its parser and sets ``func`` (a callable
taking the parsed namespace and returning the exit status). Logging is
configured here, once, on stderr: stdout is reserved for results (``--json``
prints exactly one JSON document there).
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence

from spp_service.cli.common import configure_logging

# Subcommand modules, in the order they appear in ``spp --help``.
_MODULES = (
    "reproduce",
    "bench",
    "epf",
    "cell",
    "service",
    "config",
    "ops",
    "acl",
    "sim_controller",
)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="spp",
        description="Strategy-based on-line path planning for robot arms sharing a cell.",
    )
    parser.add_argument(
        "-v", "--verbose", action="count", default=0, help="more log output on stderr"
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    for name in _MODULES:
        try:
            module = importlib.import_module(f"spp_service.cli.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"spp_service.cli.{name}":
                raise
            continue  # subcommand not built yet
        module.register(subparsers)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    configure_logging(args.verbose)
    try:
        status: int = args.func(args)
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return status


if __name__ == "__main__":
    sys.exit(main())
