"""The compiled backend against the numpy reference, end to end (prints numbers, asserts nothing).

For each scene backend (``SPP_SCENE_BACKEND=numpy`` and ``numba``, each in
fresh processes) this runs, ``--repeats`` times, and prints the median wall
time and the numpy/numba ratio, all measured in this one run:

- ``start``: a fresh process that imports the scene and scores one batch of
  candidates. For numba twice: with an empty compilation cache
  (``NUMBA_CACHE_DIR`` a new directory: the first start on a machine, it
  compiles) and again with that cache (every later start);
- ``table3``: ``spp reproduce table3 --tasks N --json`` (Table III, both rows);
- ``sweep``: ``benchmarks/bench_sweep.py`` (the Problem-1 sweep and its
  no-solution band at the paper's size, 30 strategies x 157 situations).

It also says whether both backends gave the same Table III and the same
sweep results (the JSON documents minus their timings): bit for bit
(``same_results``), and with numbers equal to 1e-6 (``same_to_rounding``).
The strategy rows and the sweep agree bit for bit; the centralised potential
field's row agrees to rounding only, its compiled gradient's forward-difference
Jacobians turning the kinematics' last digits into 1e-10
(tests/planner/test_backends_simulation.py).

Usage::

    .venv/bin/python benchmarks/bench_backends.py [--tasks 300] [--repeats 1]
        [--skip table3,sweep] [--workers 2]

On a shared machine wall times carry the other jobs' load; the ratios
within one run are the meaningful part.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

ROOT = Path(__file__).resolve().parent.parent
SPP = str(Path(sys.executable).with_name("spp"))

_START = (
    "import time; t0 = time.perf_counter(); import numpy as np; "
    "from spp_service.model.cell import load_cell; "
    "from spp_service.model.scene import Scene; "
    "cell = load_cell('paper-1.1'); "
    "scene = Scene.in_cell(cell, 'r1'); "
    "scene.evaluate(np.zeros((10, 5))); "
    "print(time.perf_counter() - t0)"
)

# Keys whose values are timings (differ from run to run, not results).
_TIMING_KEYS = {"wall_s", "cpu_s", "compute_s_mean", "planning_s_mean", "ticks_per_s"}


def _run(cmd: list[str], env: dict[str, str]) -> tuple[float, str]:
    t0 = time.perf_counter()
    out = subprocess.run(cmd, env=env, cwd=ROOT, capture_output=True, text=True, check=True)
    return time.perf_counter() - t0, out.stdout


def _env(backend: str, cache_dir: str | None = None) -> dict[str, str]:
    env = dict(os.environ, SPP_SCENE_BACKEND=backend)
    if cache_dir is not None:
        env["NUMBA_CACHE_DIR"] = cache_dir
    return env


def _strip(doc: Any) -> Any:
    """``doc`` without timing fields (what must agree between backends)."""
    if isinstance(doc, dict):
        return {
            k: _strip(v)
            for k, v in doc.items()
            if k not in _TIMING_KEYS and not k.endswith(("_s", "_ms", "_us"))
        }
    if isinstance(doc, list):
        return [_strip(v) for v in doc]
    return doc


def _close(a: Any, b: Any, tol: float = 1e-6) -> bool:
    """Whether two documents agree, numbers to ``tol`` (absolute or relative)."""
    if isinstance(a, dict) and isinstance(b, dict):
        return a.keys() == b.keys() and all(_close(a[k], b[k], tol) for k in a)
    if isinstance(a, list) and isinstance(b, list):
        return len(a) == len(b) and all(_close(x, y, tol) for x, y in zip(a, b, strict=True))
    if isinstance(a, float) and isinstance(b, float):
        return abs(a - b) <= tol * max(1.0, abs(a), abs(b))
    return bool(a == b)


def _median(values: list[float]) -> float:
    return round(statistics.median(values), 3)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", type=int, default=300)
    parser.add_argument("--repeats", type=int, default=1)
    parser.add_argument("--workers", type=int, default=2)
    parser.add_argument("--skip", default="", help="comma-separated: start, table3, sweep")
    args = parser.parse_args()
    skip = set(filter(None, args.skip.split(",")))
    out: dict[str, Any] = {"tasks": args.tasks, "repeats": args.repeats}

    if "start" not in skip:
        start: dict[str, list[float]] = {"numpy": [], "numba cold": [], "numba warm": []}
        for _ in range(args.repeats):
            start["numpy"].append(float(_run([sys.executable, "-c", _START], _env("numpy"))[1]))
            with tempfile.TemporaryDirectory(prefix="spp-numba-") as cache:
                env = _env("numba", cache)
                start["numba cold"].append(float(_run([sys.executable, "-c", _START], env)[1]))
                start["numba warm"].append(float(_run([sys.executable, "-c", _START], env)[1]))
        out["start_s"] = {k: _median(v) for k, v in start.items()}

    jobs = {
        "table3": [
            SPP,
            "reproduce",
            "table3",
            "--tasks",
            str(args.tasks),
            "--workers",
            str(args.workers),
            "--json",
        ],
        "sweep": [sys.executable, str(ROOT / "benchmarks" / "bench_sweep.py")],
    }
    for name, cmd in jobs.items():
        if name in skip:
            continue
        walls: dict[str, list[float]] = {"numpy": [], "numba": []}
        docs: dict[str, Any] = {}
        for _ in range(args.repeats):
            for backend in ("numpy", "numba"):
                wall, stdout = _run(cmd, _env(backend))
                walls[backend].append(wall)
                docs[backend] = json.loads(
                    stdout.strip().splitlines()[-1] if name == "sweep" else stdout
                )
        med = {k: _median(v) for k, v in walls.items()}
        out[name] = {
            "wall_s": med,
            "numpy_over_numba": round(med["numpy"] / med["numba"], 2),
            "same_results": _strip(docs["numpy"]) == _strip(docs["numba"]),
            "same_to_rounding": _close(_strip(docs["numpy"]), _strip(docs["numba"])),
        }
        if name == "sweep":
            out[name]["numba_report"] = docs["numba"]
    out["load_average_1min"] = round(os.getloadavg()[0], 2)
    print(json.dumps(out, indent=2))


if __name__ == "__main__":
    main()
