"""The replay of an MCAP recording in a real headless browser (one browser, one console).

``spp console --trace run.mcap`` on a short simulated run recorded through
the cell runner's hooks (:mod:`.recorded_run`): the page opens paused at
t = 0, shows every robot's mode, job, strategy and clearance, names the
tables, marks the closest approach on the timeline and in 3-D at the tick
the planner's clearance function finds, and jumps to an event when it is
clicked. Waits are on conditions polled in the page, never sleeps.
"""

from __future__ import annotations

import signal
from collections.abc import Iterator
from typing import Any

import numpy as np
import pytest
from selenium import webdriver
from selenium.webdriver.common.by import By

from spp_service.console.scene import Scene
from spp_service.model.cell import load_cell

from .recorded_run import JOBS, ROBOTS, TICK_S, TICKS, record_run
from .test_console_browser import ConsoleProcess, load, page, wait

pytestmark = pytest.mark.timeout(240)


@pytest.fixture(scope="module")
def replay(
    browser: webdriver.Chrome, tmp_path_factory: pytest.TempPathFactory
) -> Iterator[dict[str, Any]]:
    """The console replaying the recording, the page open on it, and the run's motion."""
    path = tmp_path_factory.mktemp("replay") / "run.mcap"
    q = record_run(path)
    console = ConsoleProcess("--trace", str(path), "--bind", "127.0.0.1:0")
    try:
        load(browser, console.url)
        # the page as it opened, before any test moves the play position
        frames = page(browser, "window.sppConsole.frames")
        wait(browser, lambda d: page(d, "window.sppConsole.frames") >= frames + 5, 30)
        opened = {
            "replay": page(browser, "window.sppConsole.last.replay"),
            "play": browser.find_element(By.ID, "replay-play").text,
            "time": browser.find_element(By.ID, "replay-time").text,
            "r1": _row(browser, "r1"),
        }
        yield {"q": q, "console": console, "opened": opened}
    finally:
        status = console.close()
        assert status == 128 + signal.SIGTERM, console.stderr()


def _row(driver: webdriver.Chrome, robot: str) -> dict[str, str]:
    tr = driver.find_element(By.CSS_SELECTOR, f'#robots tr[data-robot="{robot}"]')
    return {
        k: tr.find_element(By.CSS_SELECTOR, f".{k}").text
        for k in ("mode", "job", "strategy", "clearance", "robot-clearance")
    }


def _at(driver: webdriver.Chrome, t_s: float) -> None:
    wait(driver, lambda d: page(d, "window.sppConsole.last.replay.t_s") == t_s, 30)


def _click(driver: webdriver.Chrome, css: str) -> None:
    element = driver.find_element(By.CSS_SELECTOR, css)
    driver.execute_script("arguments[0].scrollIntoView({block: 'center'});", element)
    element.click()


def test_the_replay_opens_paused_at_the_beginning(
    browser: webdriver.Chrome, replay: dict[str, Any]
) -> None:
    opened = replay["opened"]
    assert opened["replay"]["t_s"] == 0.0 and not opened["replay"]["playing"], opened
    assert opened["play"] == "play" and opened["time"].startswith("0.0 /")
    assert opened["r1"]["mode"] == "idle"  # the first state is shown at the first tick
    # the tables have their names
    tables = page(browser, "window.sppConsole.hello.scene.tables.map((t) => t.name)")
    assert tables == ["L1", "L2", "L3", "C"]


def test_every_robot_shows_its_mode_job_strategy_and_clearance(
    browser: webdriver.Chrome, replay: dict[str, Any]
) -> None:
    k = 15  # every robot on its job
    browser.execute_script(
        "const s = document.getElementById('replay-slider');"
        "s.value = arguments[0]; s.dispatchEvent(new Event('input'));",
        k * TICK_S,
    )
    _at(browser, k * TICK_S)
    for robot, job, _, _, strategy in JOBS:
        row = wait(browser, lambda d, r=robot: (x := _row(d, r))["job"] != "–" and x, 30)
        assert row["mode"] == "moving"
        assert row["job"] == job
        assert row["strategy"] == f"{strategy} (p2)"
        assert row["clearance"] == f"{1000 * (0.05 + 0.01 * ((k + len(robot)) % 20)):.0f}"
        assert row["robot-clearance"] not in ("", "–")
    # the recorded outcomes so far, per robot
    jobs = browser.find_element(By.CSS_SELECTOR, '#jobs .robot-jobs[data-robot="r1"]').text
    assert "started r1-j1" in jobs and "accepted r1-j1" in jobs


def test_the_closest_approach_is_marked_at_its_tick(
    browser: webdriver.Chrome, replay: dict[str, Any]
) -> None:
    q = replay["q"]
    scene = Scene.from_cell(load_cell("paper-1.1"))
    per_tick = [
        min(r["distance_m"] for r in scene.robot_distances({x: q[x][k].tolist() for x in ROBOTS}))
        for k in range(TICKS)
    ]
    expected_t = round(int(np.argmin(per_tick)) * TICK_S, 3)
    marker = browser.find_element(By.ID, "closest-marker")
    assert float(marker.get_attribute("data-t-s") or "nan") == pytest.approx(expected_t)
    assert f"{1000 * min(per_tick):.0f} mm" in (marker.get_attribute("title") or "")
    # on the timeline where the slider has that time: between its ends, in proportion
    track = browser.find_element(By.ID, "timeline").rect
    x = marker.rect["x"] + marker.rect["width"] / 2 - track["x"]
    share = (x - 8) / (track["width"] - 16)
    assert share == pytest.approx(expected_t / ((TICKS - 1) * TICK_S), abs=0.02)
    # in 3-D: drawn (faint) away from that moment, solid at it
    assert page(browser, "window.sppConsole.closest") == {"shown": True, "now": False}
    _click(browser, "#closest-jump")
    _at(browser, expected_t)
    wait(browser, lambda d: page(d, "window.sppConsole.closest.now"), 30)


def test_clicking_an_event_jumps_there(browser: webdriver.Chrome, replay: dict[str, Any]) -> None:
    events = page(browser, "window.sppConsole.hello.replay.events")
    done = next(i for i, e in enumerate(events) if e["event"] == "done" and e["robot"] == "r1")
    t = events[done]["t_s"]
    assert t == pytest.approx(25 * TICK_S + 0.02, abs=1e-3)
    assert page(browser, "window.sppConsole.last.replay.t_s") != t
    _click(browser, f'#event-list button[data-index="{done}"]')
    _at(browser, t)
    latest = browser.find_element(By.CSS_SELECTOR, "#event-list button.latest")
    assert latest.get_attribute("data-index") == str(done)
    assert browser.find_element(By.ID, "replay-time").text.startswith("5.0 /")
    # and from the timeline's own mark of another event (the last: drawn on top)
    last = len(events) - 1
    _click(browser, f'#timeline .mark.ev[data-index="{last}"]')
    _at(browser, events[last]["t_s"])


def test_the_rate_counts_the_frames_of_the_last_second(
    browser: webdriver.Chrome, replay: dict[str, Any]
) -> None:
    rule = "window.sppConsole.framesInLastSecond"
    # [arrived ms, sent s]: one frame every 100 ms, the first two 1 ms apart
    steady = [[0.0, 0.0], [1.0, 0.1]] + [[100.0 * i, 0.1 * i] for i in range(2, 31)]
    assert page(browser, f"{rule}({steady}, 3000)") == 10  # the last second only
    assert page(browser, f"{rule}({steady}, 1000)") == 10  # 1..1000 ms: ten frames
    assert page(browser, f"{rule}({steady}, 5000)") == 0  # frames stopped: nothing
    # a busy page gets 2 s of frames in one burst: still 10 Hz, not 20
    burst = [[1000.0 + i, 0.1 * i] for i in range(20)]
    assert page(browser, f"{rule}({burst}, 1100)") == 10
    # a frame lost in every two: 5 Hz
    assert page(browser, f"{rule}({steady[::2]}, 3000)") == 5
    # and the page's own: frames of --rate 10, once it has listened for a second
    wait(browser, lambda d: 0 < page(d, "window.sppConsole.rate") <= 11, 30)
