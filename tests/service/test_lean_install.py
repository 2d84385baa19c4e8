"""A robot PC's install: ``spp service`` runs with none of the extras importable.

The service runs in a subprocess through ``without_extras.py``, which makes
scipy, Dask, OMPL, python-fcl and matplotlib unimportable before spp is
imported, against the emulated controller on a pty and real Zenoh on
loopback. A command that needs an extra names it instead of a traceback.
"""

from __future__ import annotations

import json
import os
import selectors
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from sim_backend import SimConfig
from sim_backend.pty_controller import SimController
from spp_service.model.cell import load_cell

pytestmark = pytest.mark.timeout(1200)  # a hang guard: each wait below is one too

WITHOUT_EXTRAS = Path(__file__).with_name("without_extras.py")
BAUD = 115200


def _spp(*args: str) -> list[str]:
    return [sys.executable, str(WITHOUT_EXTRAS), *args]


def _events_until(proc: subprocess.Popen[bytes], event: str, timeout_s: float) -> list[str]:
    """The service's log events (stderr, JSON lines) up to ``event``; AssertionError on timeout."""
    assert proc.stderr is not None
    events: list[str] = []
    buffer = b""
    deadline = time.monotonic() + timeout_s
    with selectors.DefaultSelector() as sel:
        sel.register(proc.stderr, selectors.EVENT_READ)
        while event not in events:
            remaining = deadline - time.monotonic()
            assert remaining > 0, f"no {event!r} within {timeout_s} s; saw {events}"
            if not sel.select(remaining):
                continue
            chunk = os.read(proc.stderr.fileno(), 65536)
            assert chunk, f"spp service ended ({proc.wait()}) before {event!r}: {buffer!r}"
            buffer += chunk
            *lines, buffer = buffer.split(b"\n")
            for line in lines:
                if line.startswith(b"{"):
                    events.append(json.loads(line).get("event", ""))
                else:
                    assert b"Traceback" not in line, line
    return events


def test_spp_service_starts_and_stops_without_the_extras(tmp_path: Path, endpoint: str) -> None:
    q1, q2, q3, q4, q5 = (float(x) for x in np.degrees(load_cell("paper-1.1").spot("r1", "L1")))
    sim_config = SimConfig(baud=BAUD, homing_s=0.2, initial_deg=(q1, q2, q3, q4, q5))
    with SimController(sim_config, link=tmp_path / "scorbot") as sim:
        config = tmp_path / "r1.toml"
        config.write_text(
            "\n".join(
                [
                    'robot = "r1"',
                    f'state_dir = "{tmp_path / "state"}"',
                    "[cell]",
                    'name = "lean"',
                    'layout = "paper-1.1"',
                    "[serial]",
                    f'port = "{sim.port}"',
                    f"baud = {BAUD}",
                    "[zenoh]",
                    f'listen = ["{endpoint}"]',
                    "multicast_scouting = false",
                    "",
                ]
            )
        )
        proc = subprocess.Popen(
            _spp("service", "--config", str(config)),
            stdin=subprocess.DEVNULL,
            stdout=subprocess.DEVNULL,
            stderr=subprocess.PIPE,
        )
        try:
            # hang guards (a loaded machine), not measurements
            assert "service.ready" in _events_until(proc, "service.ready", 600)
            proc.send_signal(signal.SIGTERM)
            assert "service.stopped" in _events_until(proc, "service.stopped", 120)
            assert proc.wait(timeout=120) == 0
        finally:
            if proc.poll() is None:
                proc.kill()
                proc.wait()
            assert proc.stderr is not None
            proc.stderr.close()


def test_the_warm_up_and_its_progress_run_without_tqdm(tmp_path: Path) -> None:
    """tqdm is an extra (progress): a robot PC's ``spp warm-up`` runs without it."""
    run = (
        "import sys; sys.path.insert(0, sys.argv[1]); import without_extras as w; "
        "w.ABSENT = w.ABSENT | {'tqdm'}; sys.argv = ['spp', *sys.argv[2:]]; sys.exit(w.main())"
    )
    result = subprocess.run(
        [sys.executable, "-c", run, str(WITHOUT_EXTRAS.parent), "warm-up", "--json"],
        capture_output=True,
        text=True,
        timeout=900,
        check=False,
    )
    assert result.returncode == 0, result.stderr
    assert json.loads(result.stdout)["seconds"] > 0
    assert "Traceback" not in result.stderr


def test_a_command_that_needs_an_extra_names_it() -> None:
    result = subprocess.run(
        _spp("epf", "nmin", "--p0", "0.5", "--pa", "0.45", "--alpha", "0.3", "--beta", "0.3"),
        capture_output=True,
        text=True,
        timeout=300,  # a hang guard
        check=False,
    )
    assert result.returncode == 2, result.stderr
    assert "install spp[offline]" in result.stderr
    assert "Traceback" not in result.stderr
