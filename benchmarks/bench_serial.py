"""Per-tick use of the serial line by waypoint streaming, against the emulator at 9600 baud.

    .venv/bin/python benchmarks/bench_serial.py [--ticks 50] [--baud 9600] [--json]

Streams N waypoints (one per 0.2 s tick, on absolute deadlines) to the
emulated controller on a real pty, paced at the configured baud, and prints
per-tick bytes each way and seconds used, for three paths: all five joints
moving (worst case), two joints moving, and standing still. The line carries
baud/10 bytes per second each way (192 bytes per 0.2 s tick at 9600); the
budget is 80 % of that.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import sys
import tempfile
from collections.abc import Callable
from pathlib import Path
from typing import Any

from scorbot_acl import DriverConfig, ScorbotDriver

from sim_backend import SimConfig, SimController

TICK_S = 0.2

Path_ = Callable[[int], list[float]]


def _five(k: int) -> list[float]:
    t = k * TICK_S
    return [
        math.radians(40.0) * math.sin(0.4 * t),
        math.radians(30.0) + math.radians(20.0) * math.sin(0.3 * t),
        math.radians(-30.0) * math.sin(0.5 * t),
        math.radians(25.0) * math.sin(0.6 * t),
        math.radians(90.0) * math.sin(0.2 * t),
    ]


def _two(k: int) -> list[float]:
    t = k * TICK_S
    return [math.radians(30.0) * math.sin(0.4 * t), math.radians(30.0), 0.0, 0.0, 0.0]


def _still(k: int) -> list[float]:
    return [0.1, 0.5, -0.3, 0.2, 0.0]


PATHS: dict[str, Path_] = {"five_joints": _five, "two_joints": _two, "still": _still}


async def _stream(url: str, path: Path_, ticks: int, config: DriverConfig) -> dict[str, Any]:
    async with ScorbotDriver(url, config=config) as arm:
        await arm.connect()
        await arm.servo(True)
        await arm.move_to(path(0), 1.0)
        loop = asyncio.get_running_loop()
        deadline = loop.time()
        for k in range(1, ticks + 1):
            await arm.send_waypoint(path(k), TICK_S)
            deadline = max(deadline + TICK_S, loop.time())
            await asyncio.sleep(deadline - loop.time())
        await arm.read_joints()  # the last streamed LISTPV reply is in after this
        stats = arm.stats
        per_tick = [
            (t.bytes_out, t.bytes_in, t.seconds, t.read, t.line_s) for t in arm.tick_history()
        ]
    outs = [t[0] for t in per_tick]
    ins = [t[1] for t in per_tick]
    secs = [t[2] for t in per_tick]
    read_secs = [t[2] for t in per_tick if t[3]] or [0.0]
    plain_secs = [t[2] for t in per_tick if not t[3]] or [0.0]
    line = [t[4] for t in per_tick]
    return {
        "ticks": len(per_tick),
        "bytes_out_mean": sum(outs) / len(outs),
        "bytes_out_max": max(outs),
        "bytes_in_mean": sum(ins) / len(ins),
        "bytes_in_max": max(ins),
        "seconds_mean": sum(secs) / len(secs),
        "seconds_max": max(secs),
        "seconds_max_read_ticks": max(read_secs),
        "seconds_max_other_ticks": max(plain_secs),
        "line_s_mean": sum(line) / len(line),
        "line_s_max": max(line),
        "over_budget_ticks": stats.over_budget_ticks,
        "capacity_bytes_per_tick": stats.capacity_bytes_per_tick,
        "budget_bytes_per_tick": stats.budget_bytes_per_tick,
    }


async def _main(args: argparse.Namespace) -> dict[str, Any]:
    config = DriverConfig(baud=args.baud, tick_period_s=TICK_S, read_every=args.read_every)
    results: dict[str, Any] = {}
    with tempfile.TemporaryDirectory() as tmp:
        for name, path in PATHS.items():
            link = Path(tmp) / f"scorbot-{name}"
            with SimController(SimConfig(baud=args.baud, homing_s=0.2), link=link) as sim:
                results[name] = await _stream(sim.port, path, args.ticks, config)
    return results


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--ticks", type=int, default=50, help="ticks per path, 2..250 (default 50)")
    parser.add_argument("--baud", type=int, default=9600, help="line rate (default 9600)")
    parser.add_argument("--read-every", type=int, default=2, help="LISTPV every n-th tick")
    parser.add_argument("--json", action="store_true", help="print one JSON document")
    args = parser.parse_args()
    if not 2 <= args.ticks <= 250:
        parser.error(f"--ticks {args.ticks} must be within 2..250 (the driver keeps 250 ticks)")
    results = asyncio.run(_main(args))
    if args.json:
        print(json.dumps({"baud": args.baud, "tick_s": TICK_S, "paths": results}))
        return 0
    any_path = next(iter(results.values()))
    print(
        f"baud {args.baud}, tick {TICK_S} s: capacity {any_path['capacity_bytes_per_tick']:.0f} "
        f"bytes/tick each way, budget (80 %) {any_path['budget_bytes_per_tick']:.1f}; "
        f"LISTPV every {args.read_every} ticks"
    )
    header = (
        f"{'path':<12} {'ticks':>5} {'out mean':>9} {'out max':>8} {'in mean':>8} "
        f"{'in max':>7} {'s mean':>7} {'s max':>6} {'s max read':>10} {'s max other':>11} "
        f"{'line s max':>10} {'over':>5}"
    )
    print(header)
    for name, r in results.items():
        print(
            f"{name:<12} {r['ticks']:>5} {r['bytes_out_mean']:>9.1f} {r['bytes_out_max']:>8} "
            f"{r['bytes_in_mean']:>8.1f} {r['bytes_in_max']:>7} {r['seconds_mean']:>7.3f} "
            f"{r['seconds_max']:>6.3f} {r['seconds_max_read_ticks']:>10.3f} "
            f"{r['seconds_max_other_ticks']:>11.3f} {r['line_s_max']:>10.3f} "
            f"{r['over_budget_ticks']:>5}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
