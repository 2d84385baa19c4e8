"""``spp warm-up``: compile the planner into numba's cache now, not at a service's first start.

The simulator's kernels too (``spp reproduce``, the EPF stage), unless
``--planner-only`` (a robot PC, which runs no simulation: half the time).

Run at install as the service's user with the unit's cache folder (deploy/INSTALL.md)::

    sudo install -d -o spp -g spp -m 0750 /var/cache/spp
    sudo -u spp NUMBA_CACHE_DIR=/var/cache/spp/numba /opt/spp/.venv/bin/spp warm-up

The cache is chosen as ``spp service`` chooses it
(:func:`spp_service.service.warmup.choose_cache_dir`). ``--json`` prints
``{"cache_dir", "source", "seconds", "simulator"}``. A bar shows the time on a terminal.
"""

from __future__ import annotations

import argparse
from typing import Any

from spp_service.cli.common import print_json, say


def _run(args: argparse.Namespace) -> int:
    from spp_service.cli.progress import progress
    from spp_service.service.warmup import choose_cache_dir, warm_up

    cache = choose_cache_dir()
    simulator = not args.planner_only
    what = "the planner and the simulator" if simulator else "the planner"
    if not args.json:
        say(f"spp warm-up: compiling {what} into {cache.folder or cache.source}")
    with progress(None, f"compiling {what}", unit="s", json=args.json) as bar:
        seconds = warm_up(lambda _elapsed: bar.set_elapsed(), 1.0, simulator=simulator)
    if args.json:
        print_json(
            {
                "cache_dir": cache.folder,
                "source": cache.source,
                "seconds": seconds,
                "simulator": simulator,
            }
        )
    else:
        print(f"compiled in {seconds:.1f} s into {cache.folder or cache.source}")
    return 0


def register(subparsers: Any) -> None:
    parser: argparse.ArgumentParser = subparsers.add_parser(
        "warm-up",
        help="compile the planner into numba's cache (at install; $NUMBA_CACHE_DIR)",
        description="Compile the planner's hot path into numba's on-disk cache, so that a "
        "service's first start loads it in a second or two.",
    )
    parser.add_argument("--json", action="store_true", help="print one JSON document on stdout")
    parser.add_argument(
        "--planner-only",
        action="store_true",
        help="only what a robot's service runs, not the simulator's kernels",
    )
    parser.set_defaults(func=_run)
