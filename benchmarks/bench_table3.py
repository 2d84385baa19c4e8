"""``spp reproduce table3`` as the operator runs it, before and now, as processes.

Usage::

    .venv/bin/python benchmarks/bench_table3.py BEFORE [--tasks 300] [--rounds 3]
                                                [--argv "" --argv "--workers 1"]

``BEFORE`` is a checkout of the simulator to compare with (e.g. ``git archive <commit> |
tar -x -C BEFORE``; its numba cache fills in the untimed first round).
``spp reproduce table3 --tasks N --json`` plus each ``--argv`` (default: nothing, i.e.
the default ``--workers``, and ``--workers 1``) runs as a process of its own with the
sources at ``BEFORE`` and at this checkout alternately, ``--rounds`` times after one
untimed run of each. Printed, as one JSON document, per command, checkout and round: the
process's wall and user + system CPU seconds (its children included), the document's own
``wall_s`` (the "wall time" the command prints: from its start after the imports to its
last row), the 1-minute load average just before it; the medians; and whether the two
checkouts' documents are the same once the wall times are left out.

Nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
import shlex
import statistics
import subprocess
import sys
import time
from typing import Any


def _load() -> float:
    return round(os.getloadavg()[0], 2)


def _without_walls(doc: Any) -> Any:
    if isinstance(doc, dict):
        return {k: _without_walls(v) for k, v in doc.items() if k != "wall_s"}
    if isinstance(doc, list):
        return [_without_walls(v) for v in doc]
    return doc


def _timed(argv: list[str], tree: str) -> tuple[dict[str, Any], Any]:
    """Run ``argv`` with the package at ``tree``: its timing and its document."""
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([tree, os.path.join(tree, "drivers")])
    load = _load()
    before = resource.getrusage(resource.RUSAGE_CHILDREN)
    t0 = time.perf_counter()
    done = subprocess.run(argv, env=env, capture_output=True, text=True, check=True)
    wall = time.perf_counter() - t0
    after = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    doc = json.loads(done.stdout)
    timing = {
        "process_wall_s": round(wall, 2),
        "cpu_s": round(cpu, 2),
        "wall_s": doc["wall_s"],
        "load_1min": load,
    }
    return timing, doc


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("before", help="a checkout of the simulator to compare with")
    parser.add_argument("--tasks", type=int, default=300)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument(
        "--argv",
        action="append",
        default=None,
        help='extra arguments of one command, e.g. "--workers 1" (repeatable)',
    )
    args = parser.parse_args()
    spp = os.path.join(os.path.dirname(sys.executable), "spp")
    now = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    trees = {"before": os.path.abspath(args.before), "now": now}
    out: dict[str, Any] = {**trees, "commands": []}
    for extra in args.argv if args.argv is not None else ["", "--workers 1"]:
        argv = [spp, "reproduce", "table3", "--tasks", str(args.tasks), "--json"]
        argv += shlex.split(extra)
        runs: dict[str, list[dict[str, Any]]] = {"before": [], "now": []}
        docs: dict[str, Any] = {}
        for rnd in range(args.rounds + 1):
            for label, tree in trees.items():
                timing, doc = _timed(argv, tree)
                docs[label] = _without_walls(doc)
                if rnd:  # the first round fills numba's cache
                    runs[label].append(timing)
        medians = {
            key: {k: statistics.median(r[key] for r in v) for k, v in runs.items()}
            for key in ("wall_s", "process_wall_s", "cpu_s")
        }
        out["commands"].append(
            {
                "argv": argv[1:],
                **runs,
                "median": medians,
                "same_document": docs["before"] == docs["now"],
            }
        )
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
