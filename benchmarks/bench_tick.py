"""Time one planning tick on every scene backend: numpy, numba, python-fcl (prints numbers only).

Usage::

    .venv/bin/python benchmarks/bench_tick.py [--ticks 2000] [--seed 1] [--cell paper-1.1]

The same as ``spp bench tick --json``; the measuring code lives in
:mod:`spp_service.planner.bench` so the installed command has it too.
"""

from __future__ import annotations

import argparse

from spp_service.cli.common import print_json
from spp_service.planner.bench import bench_tick


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--ticks", type=int, default=2000)
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--cell", default="paper-1.1")
    args = parser.parse_args()
    print_json(bench_tick(ticks=args.ticks, seed=args.seed, cell=args.cell))


if __name__ == "__main__":
    main()
