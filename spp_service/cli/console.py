"""``spp console``: the operator console in a browser page.

``spp console [--connect ENDPOINT] [--cell lab] [--layout paper-1.1]`` joins a
running cell over Zenoh with the same connection flags (and the same session
opening) as ``spp dispatch`` / ``status`` / ``estop`` / ``watch``;
``spp console --trace FILE`` (``--replay``; an ``.mcap`` recording or a
``.jsonl`` trace) replays a recording instead. Either way it prints the
page's URL on stdout and serves until Ctrl-C/SIGTERM.

Binding: ``--bind`` defaults to ``127.0.0.1:8765``; any address other than the
loopback needs ``--allow-remote`` and ``--token-file`` (see
:mod:`spp_service.console.server`). There is always a login token: the file's,
else a random one for this run, in the printed URL's fragment
(``http://HOST:PORT/login#token=...``). Requests must name the console in
``Host``: the loopback's names, the bind address, and each ``--allow-host``.
Exit status: 0 after a clean stop (130 on Ctrl-C, 143 on SIGTERM), 2 bad
arguments, 3 the cell's Zenoh session could not be opened.
"""

from __future__ import annotations

import argparse
import asyncio
import signal
from pathlib import Path

# The connection flags and the session options are the operator tools' own:
# whatever identity flags those gain, the console gains with them.
from spp_service.cli.common import fail, say
from spp_service.cli.ops import EXIT_UNREACHABLE, EXIT_USAGE, _add_connect_flags, _options
from spp_service.console.access import allowed_names, new_token
from spp_service.console.app import ConsoleApp, Source
from spp_service.console.server import (
    BindOptions,
    login_url,
    parse_address,
    read_token,
    serve,
    url_of,
)
from spp_service.errors import ConfigError, ServiceError


def _rate(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"not a number: {text!r}") from None
    if not 1.0 <= value <= 50.0:
        raise argparse.ArgumentTypeError(f"must be 1..50 frames per second, got {text!r}")
    return value


def _observer(args: argparse.Namespace) -> bool:
    """Whether ``--pki DIR --as NAME`` names an observer (its console views only)."""
    if args.pki is None or args.identity is None:
        return False
    from spp_service.security.pki import Pki, Role

    return Pki.open(args.pki).identity(args.identity).role is Role.OBSERVER


async def _serve_until_signal(
    console: ConsoleApp, bind: BindOptions, show_token: bool
) -> int | None:
    """Serve until the first SIGINT/SIGTERM; returns that signal's number (None: ended)."""
    loop = asyncio.get_running_loop()
    task = asyncio.current_task()
    assert task is not None
    caught: list[int] = []

    def on_signal(signum: int) -> None:
        if not caught:
            caught.append(signum)
            task.cancel()

    sock = bind.bind()
    url = login_url(url_of(sock), console.token) if show_token else url_of(sock)
    print(f"spp console: open {url}", flush=True)
    for signum in (signal.SIGINT, signal.SIGTERM):
        loop.add_signal_handler(signum, on_signal, signum)
    try:
        await serve(console, sock)
    except asyncio.CancelledError:
        if not caught:
            raise
        return caught[0]
    finally:
        for signum in (signal.SIGINT, signal.SIGTERM):
            loop.remove_signal_handler(signum)
        sock.close()
    return None


def _console(args: argparse.Namespace) -> int:
    try:
        host, port = parse_address(args.bind)
        if args.token_file is not None and args.take_token_file is not None:
            raise ConfigError("--token-file and --take-token-file: give one")
        given = args.token_file or args.take_token_file
        token = (
            read_token(given, remove=args.take_token_file is not None)
            if given is not None
            else None
        )
        bind = BindOptions(host=host, port=port, allow_remote=args.allow_remote, token=token)
        bind.check()
        hosts = allowed_names(host, args.allow_host or ())
    except ConfigError as exc:
        return fail(str(exc), EXIT_USAGE)
    if args.trace is not None and args.connect:
        return fail("--trace replays a file: it takes no --connect", EXIT_USAGE)
    client = None
    try:
        source: Source
        if args.trace is not None:
            from spp_service.console.replay import TracePlayer

            source = TracePlayer.load(args.trace)
        else:
            from spp_service.console.live import LiveCell
            from spp_service.console.scene import Scene
            from spp_service.model.cell import load_cell
            from spp_service.ops.client import OperatorClient

            scene = Scene.from_cell(load_cell(args.layout), name=args.cell)
            client = OperatorClient(args.cell, _options(args))
            source = LiveCell(client, scene, read_only=_observer(args))
        console = ConsoleApp(
            source, token=token or new_token(), period_s=1.0 / args.rate, allowed_hosts=hosts
        )
        # A token of the operator's own file is not printed; a drawn one is the way in.
        show = args.token_file is None
        signum = asyncio.run(_serve_until_signal(console, bind, show))
    except ConfigError as exc:
        return fail(str(exc), EXIT_USAGE)
    except ServiceError as exc:
        return fail(str(exc), EXIT_UNREACHABLE)
    finally:
        if client is not None:
            client.close()
    say("spp console: stopped")
    return 0 if signum is None else 128 + signum


def register(subparsers: argparse._SubParsersAction[argparse.ArgumentParser]) -> None:
    """Add ``spp console``."""
    p = subparsers.add_parser(
        "console",
        help="the operator console in a browser: live 3-D view, jobs, e-stop, trace replay",
        description="Serve the operator console page for a running cell (or replay a trace).",
    )
    _add_connect_flags(p)
    p.add_argument(
        "--layout",
        default="paper-1.1",
        help="built-in cell or cell TOML file: robots, tables and spots (default paper-1.1)",
    )
    p.add_argument(
        "--trace",
        "--replay",
        type=Path,
        default=None,
        dest="trace",
        help="replay this file with a time slider: an MCAP recording or a JSON Lines trace",
    )
    p.add_argument(
        "--bind",
        default="127.0.0.1:8765",
        metavar="HOST:PORT",
        help="where the page is served (default 127.0.0.1:8765; port 0 = any free port)",
    )
    p.add_argument(
        "--allow-remote",
        action="store_true",
        help="allow a --bind address other than the loopback (needs --token-file)",
    )
    p.add_argument(
        "--token-file",
        type=Path,
        default=None,
        help="file holding the login token (>= 16 characters) the page asks for",
    )
    p.add_argument(
        "--take-token-file", type=Path, default=None, help=argparse.SUPPRESS
    )  # spp cell's hand-over: read the token, then delete the file
    p.add_argument(
        "--allow-host",
        action="append",
        metavar="NAME",
        help="a host name or address the page is reached by (the Host header), repeatable; "
        "the loopback's names and the --bind address are always allowed",
    )
    p.add_argument(
        "--rate", type=_rate, default=10.0, help="frames per second sent to the page (default 10)"
    )
    p.set_defaults(func=_console)
