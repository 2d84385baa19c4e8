"""E-stop latency: the put on Zenoh -> the abort ``A`` on the serial wire, per case.

One robot service (robot r1 of the paper's cell, real 0.2 s tick, 9600 baud)
runs in this process on an emulated controller. Its serial port is
``socket://`` to a relay thread here that passes the bytes to the emulator's
pty and timestamps every ``A`` line the service writes: that is "on the wire".
An operator Zenoh session puts the e-stop. Cases:

- ``idle``: no job;
- ``mid-exchange``: a job runs; the put is made the moment the service has
  written a command and waits for its reply;
- ``flood``: a job runs while another process sends 200 valid job requests a
  second (four queriers of 50/s);
- ``silent``: a job runs and the controller's answers stop reaching the
  service just before the put (the exchange in flight never completes);
- ``garbling``: a job runs and the controller's output has 1 % garbled bytes.

Prints p50/p99/max per case (ms) and the target (p99 <= 50 ms), and the largest
step between two waypoints the service sent over all cases. Usage::

    .venv/bin/python benchmarks/bench_estop.py [--reps 20] [--json]

Numbers only, no pass/fail. On a shared machine the numbers are noisy: the
ratios between cases, measured in one run, mean more than the absolutes.
"""

from __future__ import annotations

import argparse
import asyncio
import contextlib
import json
import select
import socket
import sys
import tempfile
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import serial
import zenoh

from sim_backend.config import SimConfig
from sim_backend.pty_controller import SimController
from spp_service.cli.common import configure_logging
from spp_service.model.cell import load_cell
from spp_service.service.build import build_service
from spp_service.service.config import parse_config
from spp_service.wire import messages as m
from spp_service.wire.zenoh_config import session_config

CELL = "bench"
BAUD = 9600
TARGET_MS = 50.0
FLOOD = """
import json, sys, threading, time, zenoh
from spp_service.wire.zenoh_config import session_config
endpoint, key, rate, seconds = sys.argv[1], sys.argv[2], float(sys.argv[3]), float(sys.argv[4])
conf = session_config("peer", connect=[endpoint])
with zenoh.open(conf) as session:
    start, sent = time.monotonic(), 0
    while time.monotonic() - start < seconds:
        delay = start + sent / rate - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        doc = {"job_id": f"flood-{sent}", "pick": "L2", "place": "L1"}
        session.get(key, lambda reply: None, payload=json.dumps(doc).encode(),
                    attachment=f"querier-{sent % 4}".encode(), timeout=30.0)
        sent += 1
"""


def _free_port() -> int:
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port: int = sock.getsockname()[1]
        return port


class Relay:
    """service <-> TCP <-> this thread <-> pty <-> emulator; timestamps each ``A`` line.

    ``silent``: the controller's bytes are not passed on. ``on_command``: called
    (in this thread) with each other complete command line the service writes.
    """

    def __init__(self, pty_path: str) -> None:
        self.port = _free_port()
        self._pty_path = pty_path
        self.silent = False
        self.on_command: Callable[[], None] | None = None
        self.aborts: list[float] = []
        self.abort_seen = threading.Event()
        self._stop = threading.Event()
        self._listener = socket.create_server(("127.0.0.1", self.port))
        self._thread = threading.Thread(target=self._run, name="relay", daemon=True)
        self._thread.start()

    def close(self) -> None:
        self._stop.set()
        self._listener.close()
        self._thread.join(5)

    def _run(self) -> None:
        # the pty stays open across the service's reconnects (as a cable does)
        with serial.serial_for_url(self._pty_path, baudrate=BAUD, timeout=0) as line:
            while not self._stop.is_set():
                try:
                    conn, _ = self._listener.accept()
                except OSError:
                    return
                with conn:
                    self._pump(conn, line)

    def _pump(self, conn: socket.socket, line: serial.Serial) -> None:
        pending = b""
        while not self._stop.is_set():
            ready, _, _ = select.select([conn, line.fileno()], [], [], 0.2)
            if conn in ready:
                data = conn.recv(4096)
                if not data:
                    return  # the service closed the port (reconnect or end)
                line.write(data)
                pending += data
                while b"\r" in pending:
                    text, pending = pending.split(b"\r", 1)
                    if text.strip() == b"A":
                        self.aborts.append(time.perf_counter())
                        self.abort_seen.set()
                    elif self.on_command is not None:
                        self.on_command()
            if line.fileno() in ready:
                data = line.read(4096)
                if data and not self.silent:
                    conn.sendall(data)


class Bench:
    """The service, the relay, the operator session; one e-stop at a time."""

    def __init__(self, folder: Path, sim: SimController) -> None:
        self.folder = folder
        self.sim = sim
        self.relay = Relay(sim.port)
        self.endpoint = f"tcp/127.0.0.1:{_free_port()}"
        config = parse_config(
            {
                "robot": "r1",
                "state_dir": str(folder / "state"),
                "cell": {"name": CELL, "layout": "paper-1.1"},
                "serial": {"port": f"socket://127.0.0.1:{self.relay.port}", "baud": BAUD},
                "zenoh": {"mode": "peer", "listen": [self.endpoint]},
                "planner": {"delta_rad": 0.1},
            }
        )
        self.service = build_service(config)
        self.session: zenoh.Session | None = None
        self.loop = asyncio.get_running_loop()
        self.states: asyncio.Queue[m.RobotState] = asyncio.Queue()
        self.put_at = 0.0

    async def start(self) -> asyncio.Task[None]:
        task = asyncio.create_task(self.service.run())
        await asyncio.wait_for(self.service.ready.wait(), 60)
        conf = session_config("peer", connect=[self.endpoint])
        self.session = await asyncio.to_thread(zenoh.open, conf)

        def on_state(sample: zenoh.Sample) -> None:
            state = m.decode(m.RobotState, sample.payload.to_bytes())
            self.loop.call_soon_threadsafe(self.states.put_nowait, state)

        self.session.declare_subscriber(m.state_key(CELL, "r1"), on_state)
        return task

    def put_estop(self, engage: bool) -> None:
        assert self.session is not None
        self.put_at = time.perf_counter()
        self.session.put(
            m.estop_key(CELL), m.encode(m.EStop(engage=engage, reason="bench")), encoding=m.ENCODING
        )

    async def state(self, predicate: Callable[[m.RobotState], bool], wait_s: float = 60) -> None:
        async with asyncio.timeout(wait_s):
            while not predicate(await self.states.get()):
                pass

    def queue_jobs(self, n: int) -> None:
        assert self.session is not None
        for i in range(n):
            pick, place = ("L2", "L1") if i % 2 else ("L1", "L2")
            doc = {"job_id": f"b-{time.monotonic_ns()}-{i}", "pick": pick, "place": place}
            list(self.session.get(m.jobs_key(CELL, "r1"), payload=json.dumps(doc).encode()))

    async def one(self, case: str) -> float:
        """One e-stop: put -> ``A`` on the wire, s. Leaves the e-stop released."""
        if case != "idle":
            await self.state(lambda s: s.mode is m.Mode.MOVING)
        self.relay.abort_seen.clear()
        if case == "mid-exchange":
            fired = threading.Event()

            def on_command() -> None:
                if not fired.is_set():
                    fired.set()
                    self.relay.on_command = None
                    self.put_estop(True)

            self.relay.on_command = on_command
        else:
            if case == "silent":
                self.relay.silent = True
            self.put_estop(True)
        await asyncio.to_thread(self.relay.abort_seen.wait, 30)
        abort = next((t for t in self.relay.aborts if t >= self.put_at), None)
        latency = (abort - self.put_at) if abort is not None else float("nan")
        self.relay.silent = False
        await self.state(lambda s: s.mode is m.Mode.ESTOPPED)
        self.put_estop(False)
        await self.state(lambda s: s.mode not in (m.Mode.ESTOPPED, m.Mode.FAULTED), 120)
        return latency


def _summary(values: list[float]) -> dict[str, float]:
    ms = np.asarray(values) * 1e3
    return {
        "n": float(len(ms)),
        "p50_ms": float(np.nanpercentile(ms, 50)),
        "p99_ms": float(np.nanpercentile(ms, 99)),
        "max_ms": float(np.nanmax(ms)),
        "lost": float(np.isnan(ms).sum()),
    }


async def _main(reps: int, cases: list[str]) -> dict[str, dict[str, float]]:
    cell = load_cell("paper-1.1")
    a, b, c, d, e = (float(x) for x in np.degrees(cell.spot("r1", "L1")))
    results: dict[str, dict[str, float]] = {}
    with tempfile.TemporaryDirectory(prefix="bench-estop-") as tmp:
        sim_config = SimConfig(baud=BAUD, homing_s=0.2, initial_deg=(a, b, c, d, e))
        with SimController(sim_config, link=Path(tmp) / "scorbot") as sim:
            bench = Bench(Path(tmp), sim)
            task = await bench.start()
            try:
                for case in cases:
                    flood: asyncio.subprocess.Process | None = None
                    if case != "idle":
                        await asyncio.to_thread(bench.queue_jobs, reps + 5)
                    if case == "flood":
                        flood = await asyncio.create_subprocess_exec(
                            sys.executable,
                            "-c",
                            FLOOD,
                            bench.endpoint,
                            m.jobs_key(CELL, "r1"),
                            "200",
                            str(reps * 10 + 60),
                        )
                        await asyncio.sleep(1.0)
                    if case == "garbling":
                        sim.set_faults(garble_rate=0.01, seed=7)
                    latencies = []
                    try:
                        for _ in range(reps):
                            latencies.append(await bench.one(case))
                    finally:
                        sim.clear_faults()
                        if flood is not None:
                            flood.kill()
                            await flood.wait()
                    results[case] = _summary(latencies)
                    print(
                        f"{case:>13}: "
                        + "  ".join(f"{k} {v:.1f}" for k, v in results[case].items())
                        + f"  (target p99 <= {TARGET_MS:g} ms)",
                        flush=True,
                    )
                step = bench.service.largest_step_rad
                results["waypoints"] = {"largest_step_rad": step, "delta_rad": 0.1}
                print(f"largest step between two waypoints: {step:.4f} rad (delta 0.1)")
            finally:
                bench.service.request_stop()
                with contextlib.suppress(Exception):
                    await asyncio.wait_for(task, 30)
                if bench.session is not None:
                    bench.session.close()  # type: ignore[no-untyped-call]
                bench.relay.close()
    return results


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--reps", type=int, default=20, help="e-stops per case (default 20)")
    parser.add_argument(
        "--cases", default="idle,mid-exchange,flood,silent,garbling", help="comma-separated"
    )
    parser.add_argument("--json", action="store_true", help="print one JSON document")
    args = parser.parse_args(argv)
    configure_logging(0)  # warnings on stderr: stdout carries the numbers
    results = asyncio.run(_main(args.reps, args.cases.split(",")))
    if args.json:
        print(json.dumps(results))
    return 0


if __name__ == "__main__":
    sys.exit(main())
