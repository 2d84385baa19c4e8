"""Entry point of the ``spp`` command.

Each subcommand group lives in its own module of this package and exposes
``register(subparsers)``, which adds its parser and sets ``func`` (a callable
taking the parsed namespace and returning the exit status). Logging is
configured here, once, on stderr: stdout is reserved for results (``--json``
prints exactly one JSON document there). ``--log-format console|json|journald|journal``
may stand anywhere on the line (before or after the subcommand); the default
is journald when stderr is the journal ($JOURNAL_STREAM), console on a
terminal, json otherwise, and a command may choose its own default
(``spp cell``: console, its stderr being a progress display).
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys
from collections.abc import Sequence

from spp_service import __version__
from spp_service.cli.common import LOG_FORMATS, configure_logging, fail, say
from spp_service.extras import missing_extra
from spp_service.service.warmup import choose_cache_dir

# Subcommand modules, in the order they appear in ``spp --help``, with the
# commands each registers. Only the module of the command being run is
# imported (the others pull in numpy, Zenoh or matplotlib for nothing).
_MODULES: dict[str, tuple[str, ...]] = {
    "reproduce": ("reproduce",),
    "bench": ("bench",),
    "epf": ("epf",),
    "cell": ("cell",),
    "layout": ("layout",),
    "router": ("router",),
    "service": ("service",),
    "config": ("config",),
    "ops": ("dispatch", "status", "estop", "watch"),
    "recovery": ("reset", "cancel", "journal"),
    "console": ("console",),
    "record": ("record",),
    "trace_cmd": ("trace",),
    "pki": ("pki",),
    "acl": ("acl",),
    "sim_controller": ("sim-controller",),
    "warmup": ("warm-up",),
}


def _modules_for(argv: Sequence[str]) -> list[str]:
    """The subcommand modules needed to parse ``argv``: one, or all for help."""
    command = next((arg for arg in argv if not arg.startswith("-")), None)
    for module, commands in _MODULES.items():
        if command in commands:
            return [module]
    return list(_MODULES)


def build_parser(argv: Sequence[str] | None = None) -> argparse.ArgumentParser:
    """The ``spp`` parser; with ``argv``, only the subcommand it names is loaded."""
    parser = argparse.ArgumentParser(
        prog="spp",
        description="Strategy-based on-line path planning for robot arms sharing a cell.",
    )
    parser.add_argument(
        "-v", "--verbose", action="count", default=0, help="more log output on stderr"
    )
    parser.add_argument("--version", action="version", version=f"spp {__version__}")
    parser.add_argument(
        "--log-format",
        choices=LOG_FORMATS,
        default=None,
        help="log lines on stderr: console (people), json (one object a line), journald "
        "(json with a <N> priority prefix), journal (each event an entry of the native "
        "systemd journal, its keys as fields; priority lines on stderr without its socket); "
        "default journald under systemd's journal, console on a terminal, json otherwise "
        "(anywhere on the command line)",
    )
    subparsers = parser.add_subparsers(dest="command", metavar="COMMAND", required=True)
    names = list(_MODULES) if argv is None else _modules_for(argv)
    for name in names:
        try:
            module = importlib.import_module(f"spp_service.cli.{name}")
        except ImportError as exc:
            if len(names) > 1 and missing_extra(exc) is not None:
                continue  # --version, --help: a command whose extra is missing is left out
            raise
        module.register(subparsers)
    return parser


def _take_log_format(arguments: list[str]) -> tuple[list[str], str | None]:
    """``--log-format X`` (or ``=X``) from anywhere on the line, and the rest."""
    rest: list[str] = []
    fmt: str | None = None
    items = iter(arguments)
    for arg in items:
        if arg == "--":
            rest.append(arg)
            rest.extend(items)
            break
        if arg == "--log-format":
            fmt = next(items, "")
        elif arg.startswith("--log-format="):
            fmt = arg.split("=", 1)[1]
        else:
            rest.append(arg)
    return rest, fmt


def expand_tilde(arguments: Sequence[str]) -> list[str]:
    """``~`` and ``~/...`` (also as ``--flag=~/...``) expanded to the home folder.

    A shell expands a tilde only outside quotes, so ``Z="--pki ~/.config/spp/pki"``
    hands ``~/...`` to the program; the tools expand it themselves.
    """
    out = []
    for arg in arguments:
        flag, eq, value = arg.partition("=") if arg.startswith("--") else ("", "", arg)
        if value == "~" or value.startswith("~/"):
            value = os.path.expanduser(value)
            arg = f"{flag}{eq}{value}" if eq else value
        out.append(arg)
    return out


def main(argv: Sequence[str] | None = None) -> int:
    # numba reads its cache folder at import, and a read-only install has none of
    # its own: choose one before any command imports the planner
    choose_cache_dir()
    arguments, fmt = _take_log_format(expand_tilde(sys.argv[1:] if argv is None else argv))
    if fmt is not None and fmt not in LOG_FORMATS:
        return fail(f"--log-format {fmt!r}: one of {', '.join(LOG_FORMATS)}")
    try:
        parser = build_parser(arguments)
        args = parser.parse_args(arguments)
        # a command's own default (spp cell: console) counts as asked for by name
        args.log_format = fmt or getattr(args, "default_log_format", None)
        configure_logging(args.verbose, args.log_format)
        status: int = args.func(args)
    except KeyboardInterrupt:
        say("interrupted", level="warning")
        return 130
    except ImportError as exc:
        missing = missing_extra(exc)  # an optional part the install left out
        if missing is None:
            raise
        say(f"spp: {missing}", level="error")
        return 2
    return status


if __name__ == "__main__":
    sys.exit(main())
