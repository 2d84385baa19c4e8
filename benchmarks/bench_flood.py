"""Two operators flood one robot with jobs while e-stops are tried: abort latency, overruns.

A real cell: three ``spp service`` processes (robots r1, r2, r3 of the
paper's cell, real 0.2 s tick, 9600 baud), each on an emulated controller
(:class:`sim_backend.pty_controller.SimController`, on a pty, run in this
process so that its command log -- the time the controller *ran* each
command line -- can be read), real Zenoh on loopback (free ports), secured
by default (mutual TLS and the cell's access control; ``--insecure``: plain
TCP). r2 and r3 work through a queue of jobs of their own.

Two operator processes (identities ``op-a`` and ``op-b``, each its own
Zenoh peer session on r1's endpoint) each send ``--rate`` valid job requests
a second (default 200) to r1 on ``robots/r1/jobs/<identity>`` for at least
``--seconds`` (default 20), plus ``--status-rate`` status queries a second
(default 2) on ``robots/*/status/<identity>``; every answer is counted
(``ok``, ``busy``, ``queue_full``, ..., ``timeout`` for a query no robot
answered in time).

An operator (identity ``bench``, a peer session linked to every robot) first
tries ``--baseline`` e-stops without the flood (default 10), then
``--trials`` during it (default 40), one every ``seconds / trials`` at most:
engage, wait until every robot says ``estopped`` and every controller ran
``A``, release, wait until none says so. The flood lasts ``--seconds`` or
until the last trial is done. For each robot the latency is the time from
the engage put to the controller running the abort ``A`` (its command log;
the same monotonic clock as the put); ``lost`` counts trials whose ``A``
did not run within 5 s.

Prints, for both phases, p50/p99/max of that latency per robot and over all
beside the target (p99 <= 50 ms) and each robot's ticks and tick overruns
(its status reply before and after the phase); then the answers each flooder
got, every service's CPU seconds per thread during the flood (Linux
``/proc``), whether a service process ended, and the 1-minute load average
sampled every second during the run. Usage::

    .venv/bin/python benchmarks/bench_flood.py [--seconds 20] [--rate 200] [--trials 40]
        [--baseline 10] [--status-rate 2] [--insecure] [--nice -10] [--keep DIR] [--json]

Numbers only, no pass/fail. The machine's load is printed beside them.
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import platform
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np

from sim_backend.config import SimConfig
from sim_backend.pty_controller import SimController
from spp_service.cellrun import layout as lay
from spp_service.cellrun.supervisor import log_tail, spp_command
from spp_service.cli.common import configure_logging
from spp_service.model.cell import load_cell
from spp_service.ops.client import ConnectOptions, OperatorClient
from spp_service.security.pki import Pki, Role
from spp_service.wire import messages as m

CELL = "flood"
ROBOTS = ("r1", "r2", "r3")
FLOODERS = ("op-a", "op-b")
OPERATOR = "bench"
TARGET_MS = 50.0
TICK_S = 0.2

#: One flooding operator, its own process. argv: endpoint, cell, robot, identity, pki dir
#: ("" for plain TCP), jobs per s, status queries per s, longest run s. It prints
#: ``ready`` once linked, floods until its stdin closes (or the longest run is over),
#: then prints one JSON line with what it sent and every answer's count.
_FLOODER = r"""
import json, sys, threading, time, zenoh
endpoint, cell, robot, me, pki = sys.argv[1:6]
rate, status_rate, longest = float(sys.argv[6]), float(sys.argv[7]), float(sys.argv[8])
conf = zenoh.Config()
conf.insert_json5("mode", '"peer"')
conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
conf.insert_json5("listen/endpoints", "[]")
conf.insert_json5("scouting/multicast/enabled", "false")
if pki:
    from pathlib import Path
    from spp_service.security.zenoh_security import ZenohSecurity
    ZenohSecurity(Path(pki), me, cell).apply(conf)
lock = threading.Lock()
counts = {"jobs": {}, "status": {}}
def counter(kind):
    def on_reply(reply):
        err = reply.err
        if err is None:
            code = "ok"
        else:
            text = err.payload.to_bytes()
            try:
                code = json.loads(text)["error"]
            except Exception:
                code = "timeout" if b"imeout" in text else "other"
        with lock:
            counts[kind][code] = counts[kind].get(code, 0) + 1
    return on_reply
done = threading.Event()
def watch_stdin():
    sys.stdin.read()
    done.set()
threading.Thread(target=watch_stdin, daemon=True).start()
jobs_key = f"spp/{cell}/robots/{robot}/jobs/{me}"
status_key = f"spp/{cell}/robots/*/status/{me}"
with zenoh.open(conf) as session:
    t0 = time.monotonic()
    while not list(session.info.peers_zid()) and time.monotonic() - t0 < 20:
        time.sleep(0.05)
    time.sleep(0.5)  # the queryables' declarations reach us
    print("ready", flush=True)
    start, sent, asked = time.monotonic(), 0, 0
    on_job, on_status = counter("jobs"), counter("status")
    while not done.is_set() and time.monotonic() - start < longest:
        now = time.monotonic() - start
        if status_rate > 0 and asked < now * status_rate:
            session.get(status_key, on_status, timeout=2.0)
            asked += 1
        delay = sent / rate - now
        if delay > 0:
            time.sleep(min(delay, 0.01))
            continue
        pick, place = ("L2", "L1") if sent % 2 else ("L1", "L2")
        doc = {"job_id": f"{me}-{sent}", "pick": pick, "place": place}
        session.get(jobs_key, on_job, payload=json.dumps(doc).encode(), timeout=10.0)
        sent += 1
    seconds = time.monotonic() - start
    deadline = time.monotonic() + 12
    while time.monotonic() < deadline:
        with lock:
            if sum(counts["jobs"].values()) >= sent:
                break
        time.sleep(0.05)
    time.sleep(2.5)  # the status queries' own timeout
    with lock:
        print(json.dumps({"identity": me, "seconds": round(seconds, 2), "jobs_sent": sent,
                          "status_sent": asked, "answers": counts}), flush=True)
"""


def _percentiles(seconds: list[float]) -> dict[str, float]:
    ms = np.asarray(seconds, dtype=np.float64) * 1e3
    if ms.size == 0 or np.all(np.isnan(ms)):
        return {"n": 0, "p50_ms": float("nan"), "p99_ms": float("nan"), "max_ms": float("nan")}
    return {
        "n": int(np.sum(~np.isnan(ms))),
        "lost": int(np.sum(np.isnan(ms))),
        "p50_ms": round(float(np.nanpercentile(ms, 50)), 1),
        "p99_ms": round(float(np.nanpercentile(ms, 99)), 1),
        "max_ms": round(float(np.nanmax(ms)), 1),
    }


class LoadSampler:
    """The 1-minute load average, sampled every second on a thread."""

    def __init__(self) -> None:
        self.samples: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, name="load", daemon=True)
        self._thread.start()

    def _run(self) -> None:
        while not self._stop.wait(1.0):
            self.samples.append(os.getloadavg()[0])

    def stop(self) -> dict[str, float]:
        self._stop.set()
        self._thread.join(2)
        s = self.samples or [os.getloadavg()[0]]
        return {"min": min(s), "median": float(np.median(s)), "max": max(s)}


class Cell:
    """Three controllers here, three ``spp service`` processes, their endpoints."""

    def __init__(self, folder: Path, secured: bool) -> None:
        self.folder = folder
        self.pki: Pki | None = None
        if secured:
            identities = [(OPERATOR, Role.OPERATOR), *((f, Role.OPERATOR) for f in FLOODERS)]
            identities += [(r, Role.ROBOT) for r in ROBOTS]
            self.pki = Pki.init(folder / "pki", CELL, identities)
        proto = "tls" if secured else "tcp"
        ports = lay.free_tcp_ports(len(ROBOTS))
        self.endpoints = {r: f"{proto}/127.0.0.1:{p}" for r, p in zip(ROBOTS, ports, strict=True)}
        self.sims: dict[str, SimController] = {}
        self.processes: dict[str, subprocess.Popen[bytes]] = {}
        self._stack = contextlib.ExitStack()

    def start(self) -> None:
        cell = load_cell("paper-1.1")
        for rid in ROBOTS:
            files = lay.RobotFiles(rid, self.folder / rid)
            files.state_dir.mkdir(parents=True, exist_ok=True)
            start = np.degrees(cell.spot(rid, cell.placement(rid).tables[0]))
            sim = SimController(
                SimConfig(homing_s=0.2, initial_deg=tuple(float(v) for v in start)),  # type: ignore[arg-type]
                link=files.link,
            )
            self.sims[rid] = self._stack.enter_context(sim)
            pki_dir = None
            if self.pki is not None:
                pki_dir = lay.robot_pki(self.pki.folder, rid, files.pki)
            connect = [self.endpoints[o] for o in ROBOTS if o != rid]
            config = lay.service_config(
                rid, CELL, "paper-1.1", files, self.endpoints[rid], connect, TICK_S, pki_dir
            )
            lay.write_service_config(config, files.config)
            log = files.service_log.open("wb")
            self._stack.callback(log.close)
            self.processes[rid] = subprocess.Popen(
                spp_command("service", "--config", str(files.config)),
                stdout=log,
                stderr=subprocess.STDOUT,
                stdin=subprocess.DEVNULL,
            )

    def ended(self) -> dict[str, int | None]:
        return {r: p.poll() for r, p in self.processes.items()}

    def close(self) -> None:
        for p in self.processes.values():
            if p.poll() is None:
                p.terminate()
        for p in self.processes.values():
            try:
                p.wait(30)
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait()
        self._stack.close()

    def client(self, identity: str) -> OperatorClient:
        pki = self.pki.folder if self.pki is not None else None
        return OperatorClient(
            CELL,
            ConnectOptions(
                endpoints=tuple(self.endpoints.values()),
                mode="peer",
                timeout_s=2.0,
                pki=pki,
                identity=identity if pki is not None else None,
                requester=None if pki is not None else identity,
            ),
        )


def thread_cpu(pid: int) -> dict[str, float]:
    """CPU seconds (user + system) of every thread of process ``pid``, summed by thread
    name (Linux ``/proc``; empty elsewhere or once the process is gone)."""
    out: dict[str, float] = {}
    tick = os.sysconf("SC_CLK_TCK")
    with contextlib.suppress(OSError):
        for task in Path(f"/proc/{pid}/task").iterdir():
            with contextlib.suppress(OSError, ValueError, IndexError):
                stat = (task / "stat").read_text()
                name = stat[stat.index("(") + 1 : stat.rindex(")")]
                fields = stat[stat.rindex(")") + 2 :].split()
                cpu = (int(fields[11]) + int(fields[12])) / tick
                out[name] = out.get(name, 0.0) + cpu
    return out


def _cpu_window(a: dict[str, float], b: dict[str, float]) -> dict[str, float]:
    """The CPU seconds each thread name used between two :func:`thread_cpu` samples,
    the largest first (at most 6)."""
    used = {k: round(b[k] - a.get(k, 0.0), 2) for k in b}
    return dict(sorted(used.items(), key=lambda kv: -kv[1])[:6])


def _abort_after(sim: SimController, t_put: float) -> float | None:
    """When the controller first ran ``A`` at or after ``t_put`` (monotonic s), or None."""
    return next((t for t, line in sim.command_log() if t >= t_put and line == "A"), None)


def _ticks(client: OperatorClient) -> dict[str, m.TickStats]:
    """Every robot's tick statistics from its status reply (asked until all answered)."""
    out: dict[str, m.TickStats] = {}
    deadline = time.monotonic() + 20.0
    while set(out) != set(ROBOTS) and time.monotonic() < deadline:
        with contextlib.suppress(Exception):
            for robot, status in client.status(None, 2.0, ()).items():
                if status.reply.tick is not None:
                    out[robot] = status.reply.tick
    return out


def _trial(cell: Cell, client: OperatorClient) -> dict[str, float]:
    """One e-stop: engage, every robot estopped, every abort run, release. Latencies s.

    The controllers' command logs are read after the robots said ``estopped``
    (and then every 50 ms): the times in them are the controllers' own, so
    reading late changes nothing, and this process stays out of the way of
    the emulators' threads meanwhile.
    """
    t_put = time.monotonic()
    client.estop(True, "bench")
    _, missing = client.wait_states(ROBOTS, lambda s: s.mode is m.Mode.ESTOPPED, 5.0)
    latency: dict[str, float] = {}
    deadline = t_put + 5.0
    while True:
        for rid, sim in cell.sims.items():
            if rid not in latency:
                t = _abort_after(sim, t_put)
                if t is not None:
                    latency[rid] = t - t_put
        if len(latency) == len(ROBOTS) or time.monotonic() > deadline:
            break
        time.sleep(0.05)
    client.estop(False, "bench")
    client.wait_states(
        ROBOTS,
        lambda s: s.mode is not m.Mode.ESTOPPED,
        5.0,
        on_idle=lambda: client.estop(False, "bench"),
    )
    return {r: latency.get(r, float("nan")) for r in ROBOTS} | {"not_estopped": len(missing)}


def run(
    seconds: float,
    rate: float,
    status_rate: float,
    trials: int,
    secured: bool,
    baseline: int = 10,
    keep: Path | None = None,
) -> dict[str, Any]:
    load = LoadSampler()
    with tempfile.TemporaryDirectory(prefix="bench-flood-") as tmp:
        folder = Path(tmp) if keep is None else keep
        folder.mkdir(parents=True, exist_ok=True)
        cell = Cell(folder, secured)
        flooders: list[subprocess.Popen[str]] = []
        try:
            cell.start()
            with cell.client(OPERATOR) as client:
                _, missing = client.wait_states(ROBOTS, lambda s: s.mode is m.Mode.IDLE, 60.0)
                if missing:
                    tails = {
                        r: log_tail(lay.RobotFiles(r, cell.folder / r).service_log) for r in ROBOTS
                    }
                    raise SystemExit(f"no idle state from {missing}: {cell.ended()} {tails}")
                layout = load_cell("paper-1.1")
                for rid in ("r2", "r3"):  # the other two work meanwhile
                    a, b = layout.placement(rid).tables[:2]
                    for i in range(20):
                        pick, place = (a, b) if i % 2 == 0 else (b, a)
                        client.dispatch(rid, pick, place, job_id=f"work-{rid}-{i}")
                quiet_start = _ticks(client)
                quiet: list[dict[str, float]] = []
                for _ in range(baseline):  # the same trials without the flood, first
                    t_next = time.monotonic() + seconds / trials
                    quiet.append(_trial(cell, client))
                    time.sleep(max(0.0, t_next - time.monotonic()))
                before = _ticks(client)
                pids = {r: p.pid for r, p in cell.processes.items()}
                cpu_before = {r: thread_cpu(pid) for r, pid in pids.items()}
                pki = str(cell.pki.folder) if cell.pki is not None else ""
                for me in FLOODERS:
                    argv = [cell.endpoints["r1"], CELL, "r1", me, pki, str(rate)]
                    argv += [str(status_rate), str(seconds * 4 + 60)]
                    flooders.append(
                        subprocess.Popen(
                            [sys.executable, "-c", _FLOODER, *argv],
                            stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE,
                            text=True,
                            preexec_fn=_plain_priority,  # the load, not the cell
                        )
                    )
                for f in flooders:
                    assert f.stdout is not None
                    if f.stdout.readline().strip() != "ready":
                        raise SystemExit("a flooder did not start")
                flood_start = time.monotonic()
                results: list[dict[str, float]] = []
                slot = seconds / trials
                for k in range(trials):
                    pause = flood_start + 0.5 + k * slot - time.monotonic()
                    if pause > 0:
                        time.sleep(pause)
                    results.append(_trial(cell, client))
                left = flood_start + seconds - time.monotonic()
                if left > 0:
                    time.sleep(left)
                flood_s = time.monotonic() - flood_start
                cpu_after = {r: thread_cpu(pid) for r, pid in pids.items()}
                after = _ticks(client)
                reports = []
                for f in flooders:
                    out, _ = f.communicate("", timeout=60)
                    reports.append(json.loads(out.strip().splitlines()[-1]))
                ended = cell.ended()
        finally:
            for f in flooders:
                if f.poll() is None:
                    f.kill()
                    f.wait()
            cell.close()

    def latencies(rows: list[dict[str, float]]) -> dict[str, dict[str, float]]:
        every = _percentiles([t[r] for t in rows for r in ROBOTS])
        return {"all": every} | {r: _percentiles([t[r] for t in rows]) for r in ROBOTS}

    def window(a: dict[str, m.TickStats], b: dict[str, m.TickStats]) -> dict[str, Any]:
        return {
            r: {"ticks": b[r].ticks - a[r].ticks, "overruns": b[r].overruns - a[r].overruns}
            for r in ROBOTS
            if r in a and r in b
        }

    return {
        "secured": secured,
        "flood_s": round(flood_s, 2),
        "rate_per_flooder": rate,
        "trials": len(results),
        "not_estopped_in_time": int(sum(t["not_estopped"] for t in results)),
        "abort_latency": latencies(results),
        "baseline_trials": len(quiet),
        "baseline_abort_latency": latencies(quiet),
        "target_p99_ms": TARGET_MS,
        "ticks": window(before, after),
        "baseline_ticks": window(quiet_start, before),
        "compute_us_p99_at_end": {r: after[r].compute_us_p99 for r in after},
        "flooders": reports,
        "thread_cpu_s": {r: _cpu_window(cpu_before[r], cpu_after[r]) for r in ROBOTS},
        "services_ended": {r: c for r, c in ended.items() if c is not None},
        "load_1min": load.stop(),
        "cpu": platform.processor() or platform.machine(),
        "cores": os.cpu_count(),
    }


def _print(result: dict[str, Any]) -> None:
    print(
        f"cell {'secured (TLS + ACL)' if result['secured'] else 'plain TCP'}, "
        f"flood {result['flood_s']} s, {len(result['flooders'])} operators x "
        f"{result['rate_per_flooder']:g} jobs/s to r1, {result['trials']} e-stop trials, "
        f"services and controllers at niceness {os.getpriority(os.PRIO_PROCESS, 0)}"
    )
    phases = (
        (
            f"without flood ({result['baseline_trials']} trials)",
            "baseline_abort_latency",
            "baseline_ticks",
        ),
        (f"during the flood ({result['trials']} trials)", "abort_latency", "ticks"),
    )
    for phase, key, ticks in phases:
        print(f" {phase}:")
        for who, row in result[key].items():
            print(
                f"  put -> controller ran A, {who:>3}: "
                + "  ".join(f"{k} {v}" for k, v in row.items())
                + f"  (target p99 <= {TARGET_MS:g} ms)"
            )
        for robot, row in result[ticks].items():
            cells = "  ".join(f"{k} {v}" for k, v in row.items())
            print(f"  {robot}: {cells}  (target 0 overruns)")
    print(f"  robots not estopped within 5 s: {result['not_estopped_in_time']}")
    for report in result["flooders"]:
        print(
            f"  {report['identity']}: {report['jobs_sent']} jobs in {report['seconds']} s "
            f"-> {report['answers']['jobs']}; {report['status_sent']} status -> "
            f"{report['answers']['status']}"
        )
    for robot, threads in result["thread_cpu_s"].items():
        print(f"  {robot} CPU s by thread during the flood: {threads}")
    print(f"  services ended: {result['services_ended'] or 'none'}")
    load = result["load_1min"]
    print(
        f"  load average (1 min) during the run: min {load['min']:.2f} median "
        f"{load['median']:.2f} max {load['max']:.2f} on {result['cores']} cores"
    )


def _plain_priority() -> None:
    """In a flooder's child process: the default niceness, whatever this process runs at."""
    os.setpriority(os.PRIO_PROCESS, 0, 0)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument(
        "--seconds", type=float, default=20.0, help="flood length, s (>= the trials)"
    )
    parser.add_argument("--rate", type=float, default=200.0, help="jobs/s per flooding operator")
    parser.add_argument(
        "--status-rate", type=float, default=2.0, help="status queries/s per operator"
    )
    parser.add_argument("--trials", type=int, default=40, help="e-stops during the flood")
    parser.add_argument("--baseline", type=int, default=10, help="e-stops before the flood")
    parser.add_argument("--keep", type=Path, help="keep the run's folder (logs) here")
    parser.add_argument("--insecure", action="store_true", help="plain TCP, no access control")
    parser.add_argument("--json", action="store_true", help="print one JSON document")
    parser.add_argument(
        "--nice",
        type=int,
        default=0,
        help="niceness of the services (the unit's Nice= is -10) and of this process, whose "
        "emulated controllers stand for hardware that shares no core with the PC's other "
        "work; the flooding operators stay at 0 (default 0: everything at 0)",
    )
    args = parser.parse_args(argv)
    # before any thread starts: Linux keeps a niceness per thread, and new ones inherit it
    os.setpriority(os.PRIO_PROCESS, 0, args.nice)
    configure_logging(0)
    result = run(
        args.seconds,
        args.rate,
        args.status_rate,
        args.trials,
        not args.insecure,
        args.baseline,
        args.keep,
    )
    if args.json:
        print(json.dumps(result))
    else:
        _print(result)
    return 0


if __name__ == "__main__":
    sys.exit(main())
