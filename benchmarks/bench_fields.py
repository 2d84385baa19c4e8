"""The potential-field rows of ``spp reproduce table3``, before and now, as processes.

Usage::

    .venv/bin/python benchmarks/bench_fields.py BEFORE [--tasks 300] [--rounds 3]
                                                [--workers 1,2]

``BEFORE`` is a checkout of the simulator to compare with (e.g. ``git archive <commit> |
tar -x -C BEFORE``). ``spp reproduce table3 --tasks N --json --workers W`` runs as a
process of its own (imports, numba's cache, pool start-up included), with the sources at
``BEFORE`` and at this checkout alternately, ``--rounds`` times after one untimed run of
each (which fills a cold cache). Printed, as one JSON document, per command and checkout
and round: the wall and user + system CPU seconds of the process and its children, the
1-minute load average just before it, the rows' own ``wall_s`` from the document (the
field rows' and their alone runs'), and whether the two checkouts' documents are the
same once the wall times are left out (the outcomes, bit for bit as JSON prints them).

Nothing is asserted.
"""

from __future__ import annotations

import argparse
import json
import os
import resource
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


def _row_walls(doc: dict[str, Any]) -> dict[str, float]:
    """Each row's ``wall_s`` (and its alone runs', ``<name> / alone``), seconds."""
    out: dict[str, float] = {}
    for row in doc["rows"]:
        out[row["name"]] = round(float(row["wall_s"]), 3)
        if row.get("alone"):
            out[f"{row['name']} / alone"] = round(float(row["alone"]["wall_s"]), 3)
    return out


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
        "wall_s": round(wall, 2),
        "cpu_s": round(cpu, 2),
        "load_1min": load,
        "rows_wall_s": _row_walls(doc),
    }
    return timing, doc


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("before", help="a checkout of the simulator to compare with")
    parser.add_argument("--tasks", type=int, default=300)
    parser.add_argument("--rounds", type=int, default=3)
    parser.add_argument("--workers", default="1,2", help="comma-separated pool sizes")
    args = parser.parse_args()
    spp = os.path.join(os.path.dirname(sys.executable), "spp")
    now = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
    trees = {"before": os.path.abspath(args.before), "now": now}
    out: dict[str, Any] = {**trees, "commands": []}
    for workers in [int(w) for w in args.workers.split(",") if w]:
        argv = [spp, "reproduce", "table3", "--tasks", str(args.tasks), "--json"]
        argv += ["--workers", str(workers)]
        runs: dict[str, list[dict[str, Any]]] = {"before": [], "now": []}
        docs: dict[str, Any] = {}
        for rnd in range(args.rounds + 1):
            for label, tree in trees.items():
                timing, doc = _timed(argv, tree)
                docs[label] = _without_walls(doc)
                if rnd:  # the first round fills numba's cache
                    runs[label].append(timing)
        out["commands"].append(
            {
                "argv": argv[1:],
                **runs,
                "median_wall_s": {
                    k: statistics.median(r["wall_s"] for r in v) for k, v in runs.items()
                },
                "median_cpu_s": {
                    k: statistics.median(r["cpu_s"] for r in v) for k, v in runs.items()
                },
                "same_document": docs["before"] == docs["now"],
            }
        )
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
