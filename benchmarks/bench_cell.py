"""Speed of the live three-robot cell: peer-state latency, tick jitter, tick compute.

Runs ``spp cell`` (three robots, real Zenoh on loopback, emulated controllers
on ptys, back-and-forth jobs) and, while it runs, an outside Zenoh client on
its ``--listen`` endpoint. Prints:

- peer-state latency, publish -> receiver: state ``stamp`` (set by the
  publishing service) against the receive time, at the cell monitor (a
  direct peer link, like a planner's) and at this outside client (one extra
  hop through the runner's peer); targets p99 <= 5 ms;
- tick jitter: spacing of consecutive state stamps minus the tick period
  (monitor), and the services' own wake-up jitter when they report it;
  target p99 <= 5 ms;
- tick compute p50/p99 inside the running services (their status replies).

Usage::

    .venv/bin/python benchmarks/bench_cell.py [--jobs 3] [--seed 1] [--json]

Numbers only; no pass/fail (the targets are printed next to them).
"""

from __future__ import annotations

import argparse
import json
import os
import queue
import socket
import subprocess
import sys
import time
from typing import Any

import numpy as np

from spp_service.ops.client import ConnectOptions, OperatorClient
from spp_service.service.messages import RobotState


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port: int = s.getsockname()[1]
        return port


def _pct(values: list[float]) -> dict[str, float | int | None]:
    if not values:
        return {"p50": None, "p99": None, "max": None, "samples": 0}
    arr = np.asarray(values)
    return {
        "p50": float(np.percentile(arr, 50)),
        "p99": float(np.percentile(arr, 99)),
        "max": float(arr.max()),
        "samples": len(values),
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--jobs", type=int, default=3, help="jobs per robot (default 3)")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--json", action="store_true", help="print one JSON document")
    args = parser.parse_args()

    listen = f"tcp/127.0.0.1:{_free_port()}"
    cmd = [
        sys.executable, "-m", "spp_service.cli.main", "cell", "--robots", "3",
        "--jobs", str(args.jobs), "--seed", str(args.seed), "--listen", listen,
        "--json", "--quiet", "--name", "bench",
    ]  # fmt: skip
    started = time.monotonic()
    cell = subprocess.Popen(cmd, stdout=subprocess.PIPE, text=True)
    outside: list[float] = []
    inbox: queue.SimpleQueue[tuple[RobotState, float]] = queue.SimpleQueue()
    client = None
    try:
        # The cell's listener comes up within a second or two; retry until it does.
        while client is None and cell.poll() is None:
            try:
                client = OperatorClient("bench", ConnectOptions(endpoints=(listen,)))
            except Exception:
                time.sleep(0.2)  # polling a port that is not open yet
        if client is not None:
            with client.subscribe_states(lambda s, t: inbox.put((s, t))):
                while cell.poll() is None:
                    try:
                        state, received = inbox.get(timeout=0.5)
                    except queue.Empty:
                        continue
                    outside.append((received - state.stamp) * 1e3)
        out, _ = cell.communicate()
    finally:
        if client is not None:
            client.close()
        if cell.poll() is None:
            cell.terminate()
            cell.wait()
    wall = time.monotonic() - started
    try:
        summary: dict[str, Any] = json.loads(out)
    except ValueError:
        print(f"spp cell printed no summary (exit {cell.returncode})", file=sys.stderr)
        return 1
    result = {
        "command": " ".join(cmd),
        "exit": cell.returncode,
        "wall_s": wall,
        "jobs": summary["jobs"],
        "overlaps": summary["overlaps"],
        "peer_latency_ms": {
            "monitor": summary.get("peer_latency_ms"),
            "outside_client": _pct(outside),
            "target_p99": 5.0,
        },
        "tick_jitter_ms": {
            "stamps": summary.get("tick_jitter_ms"),
            "services": summary.get("tick_wakeup_jitter_ms"),
            "target_p99": 5.0,
        },
        "tick_compute_us": summary.get("tick_compute_us"),
        "serial_per_tick": summary.get("serial_per_tick"),
    }
    if args.json:
        print(json.dumps(result, allow_nan=False))
        return 0

    def f(d: Any, key: str, unit: str) -> str:
        value = None if not isinstance(d, dict) else d.get(key)
        return "n/a" if value is None else f"{value:.3f} {unit}"

    lat = result["peer_latency_ms"]
    jit = result["tick_jitter_ms"]
    tc = result["tick_compute_us"]
    jobs = summary["jobs"]
    print(
        f"spp cell: exit {cell.returncode}, {wall:.1f} s, jobs {jobs['done']}/{jobs.get('total')} "
        f"done, {jobs['failed']} failed, overlaps {summary['overlaps']}; "
        f"load average {os.getloadavg()[0]:.1f} on {os.cpu_count()} CPUs"
    )
    print("peer-state latency (publish -> receiver), target p99 <= 5 ms")
    for name in ("monitor", "outside_client"):
        d = lat[name]
        line = f"  {name:<15} p50 {f(d, 'p50', 'ms')}  p99 {f(d, 'p99', 'ms')}"
        print(f"{line}  max {f(d, 'max', 'ms')}")
    print("tick jitter, target p99 <= 5 ms")
    st = jit["stamps"]
    print(f"  stamp spacing   p50 {f(st, 'p50', 'ms')}  p99 {f(st, 'p99', 'ms')}")
    if jit["services"] is not None:
        print(
            f"  service wake-up p50 {f(jit['services'], 'p50', 'ms')}  "
            f"p99 {f(jit['services'], 'p99', 'ms')}"
        )
    print(f"tick compute (worst robot)  p50 {f(tc, 'p50', 'us')}  p99 {f(tc, 'p99', 'us')}")
    if isinstance(tc, dict):
        for robot, d in sorted(tc.get("per_robot", {}).items()):
            line = f"  {robot}  p50 {f(d, 'p50', 'us')}  p99 {f(d, 'p99', 'us')}"
            print(f"{line}  ticks {d.get('ticks')}")
    ser = result["serial_per_tick"]
    if isinstance(ser, dict):
        share = ser.get("busy_fraction_max")
        print(
            f"serial per tick (sampled): mean {ser['bytes_mean']:.0f} B, max {ser['bytes_max']} B, "
            f"max {f(ser, 's_max', 's')}"
            + ("" if share is None else f" ({100 * share:.0f} % of the tick)")
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
