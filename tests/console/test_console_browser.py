"""The operator console in a real headless browser, against a real cell.

One idle three-robot cell (``spp cell --jobs 0 --console``) and one browser
serve the whole module: the page loads and draws the arms, a job sent from
the form ends done while the arm moves on screen, the e-stop button stops
every robot within 1 s, the release asks first, and the page says so when
the cell goes away. A trace replay with its time slider comes first (it
needs no cell). Waits are on conditions polled in the page, never sleeps.
"""

from __future__ import annotations

import io
import json
import math
import os
import queue
import re
import signal
import socket
import subprocess
import sys
import tempfile
import time
import urllib.error
import urllib.request
from collections.abc import Callable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image, ImageChops
from selenium import webdriver
from selenium.common.exceptions import WebDriverException
from selenium.webdriver.common.by import By
from selenium.webdriver.support.ui import Select, WebDriverWait

from spp_service.cellrun.process import CellProcess
from spp_service.console.scene import Scene
from spp_service.model.cell import load_cell
from spp_service.ops.client import ConnectOptions, OperatorClient
from spp_service.sim.simulation import trace_header
from spp_service.sim.trace import read_trace, write_trace
from spp_service.wire import messages as msg

from .conftest import REBIND_NAME

pytestmark = pytest.mark.timeout(900)  # a hang guard (waits are guards too: LOADED_FACTOR)

ROBOTS = ("r1", "r2", "r3")
#: Hue bands (PIL's 0..255 hue) of the robots' colours on screen: blue, orange, green.
HUES = {"r1": 145, "r2": 20, "r3": 85}


class ConsoleProcess:
    """``spp console ARGS`` as a child process; :attr:`url` once it listens."""

    def __init__(self, *args: str) -> None:
        # Its stderr goes to a file: a pipe nobody reads could fill up. Closed in close().
        self._log = tempfile.TemporaryFile()  # noqa: SIM115
        self._text: str | None = None
        self.proc = subprocess.Popen(
            [sys.executable, "-m", "spp_service.cli.main", "console", *args],
            stdin=subprocess.DEVNULL,
            stdout=subprocess.PIPE,
            stderr=self._log,
            text=True,
        )
        assert self.proc.stdout is not None
        line = self.proc.stdout.readline()  # blocks until the URL or the end
        if "open http" not in line:
            self.close()
            raise AssertionError(f"spp console did not start: {line!r}; stderr: {self.stderr()}")
        self.url = line.split("open ", 1)[1].strip()

    def close(self) -> int:
        if self.proc.poll() is None:
            self.proc.terminate()
        try:
            self.proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            self.proc.wait()
        if self.proc.stdout is not None:
            self.proc.stdout.close()
        if self._text is None:
            self._text = self.stderr()
            self._log.close()
        return self.proc.returncode

    def stderr(self) -> str:
        """What it wrote on stderr (all of it, once closed)."""
        if self._text is not None:
            return self._text
        self._log.seek(0)
        return self._log.read().decode("utf-8", "replace")


def image(png: bytes) -> Image.Image:
    """A screenshot as an RGB image."""
    return Image.open(io.BytesIO(png)).convert("RGB")


def docs_screenshot_path() -> Path | None:
    """``docs/console.png`` when ``SPP_WRITE_DOCS_SCREENSHOT=1`` (to refresh the README's)."""
    if os.environ.get("SPP_WRITE_DOCS_SCREENSHOT") != "1":
        return None
    return Path(__file__).resolve().parents[2] / "docs" / "console.png"


#: How many times its written timeout a wait in the page allows: a hang guard, not a
#: measurement (the timeouts are what an unloaded machine needs; the suite's is loaded).
LOADED_FACTOR = 3


def wait(driver: webdriver.Chrome, what: Callable[[webdriver.Chrome], Any], timeout: float) -> Any:
    """Poll ``what`` in the page until it is truthy (its value); TimeoutException after
    :data:`LOADED_FACTOR` times ``timeout`` s."""
    return WebDriverWait(driver, LOADED_FACTOR * timeout, poll_frequency=0.1).until(what)


def page(driver: webdriver.Chrome, expr: str) -> Any:
    """Evaluate ``expr`` in the page (``window.sppConsole`` is the page's own record)."""
    return driver.execute_script(f"return {expr};")


def _on_console_page(driver: webdriver.Chrome) -> bool:
    try:
        return bool(page(driver, "location.pathname === '/' && Boolean(window.sppConsole)"))
    except WebDriverException:  # the page was being replaced (the login's redirect)
        return False


def load(driver: webdriver.Chrome, url: str, frames: int = 3) -> None:
    """Open ``url`` (a login URL logs in and goes on to the page) and wait for frames."""
    driver.get(url)
    wait(driver, _on_console_page, 60)
    start = page(driver, "window.sppConsole.frames")
    wait(driver, lambda d: page(d, "window.sppConsole.frames") >= start + frames, 60)


def split_login(url: str) -> tuple[str, str]:
    """``http://HOST:PORT/`` and the token of a printed login URL."""
    base, token = url.split("login#token=")
    return base, token


def post(url: str, body: dict[str, Any], token: str | None = None) -> tuple[int, dict[str, Any]]:
    headers = {"Content-Type": "application/json"}
    if token is not None:
        headers["Authorization"] = f"Bearer {token}"
    request = urllib.request.Request(url, json.dumps(body).encode(), headers=headers)
    try:
        with urllib.request.urlopen(request, timeout=30) as reply:
            return reply.status, json.loads(reply.read())
    except urllib.error.HTTPError as exc:
        return exc.code, json.loads(exc.read())


def robot_pixels(png: bytes) -> dict[str, int]:
    """Pixels of each robot's colour (saturated, in its hue band) in a screenshot."""
    hsv = np.asarray(image(png).convert("HSV")).astype(int)
    h, s, v = hsv[..., 0], hsv[..., 1], hsv[..., 2]
    strong = (s > 110) & (v > 60)
    return {
        rid: int(np.count_nonzero(strong & (np.abs(((h - hue + 128) % 256) - 128) <= 12)))
        for rid, hue in HUES.items()
    }


def tool_tip(driver: webdriver.Chrome, robot: str) -> list[float] | None:
    caps = page(driver, f"window.sppConsole.last && window.sppConsole.last.robots.{robot}.capsules")
    return None if caps is None else caps[3][3:]


# --- replay ------------------------------------------------------------------------


@dataclass(frozen=True)
class Replay:
    """``spp console --trace`` of a six-second trace: r1 from L1 to L2, r2 and r3 parked."""

    console: ConsoleProcess
    path: Path
    ticks: np.ndarray[Any, np.dtype[np.float64]]


@pytest.fixture(scope="module")
def replay(tmp_path_factory: pytest.TempPathFactory) -> Iterator[Replay]:
    """One replay console for the module's replay and login tests; SIGTERM ends it."""
    cell = load_cell("paper-1.1")
    q = np.stack([cell.spot(r, cell.placement(r).tables[0]) for r in ROBOTS])
    goal = cell.spot("r1", "L2")
    ticks = np.repeat(q[None], 31, axis=0)
    ticks[:, 0] = np.linspace(q[0], goal, 31)  # r1 from L1 to L2 in 6 s; r2, r3 parked
    path = tmp_path_factory.mktemp("replay") / "run.jsonl"
    write_trace(path, trace_header(cell, ROBOTS, 0.2), ticks)
    console = ConsoleProcess("--trace", str(path), "--bind", "127.0.0.1:0")
    try:
        yield Replay(console, path, ticks)
    finally:
        status = console.close()
        assert status == 128 + signal.SIGTERM, console.stderr()


def test_replay_slider_moves_the_arms(browser: webdriver.Chrome, replay: Replay) -> None:
    console, path, ticks = replay.console, replay.path, replay.ticks
    load(browser, console.url)
    assert browser.find_element(By.ID, "replay").is_displayed()
    assert not browser.find_element(By.ID, "dispatch").is_displayed()
    # Paused through the page's own API: its play button toggles on the last frame
    # the page has, which races with the replay reaching its end by itself.
    status = browser.execute_async_script(
        "const done = arguments[arguments.length - 1];"
        "fetch('/api/replay', {method: 'POST', headers: {'Content-Type': 'application/json'},"
        " body: JSON.stringify({type: 'pause'})})"
        ".then((r) => done(r.status), (e) => done(String(e)));"
    )
    assert status == 200, status
    wait(browser, lambda d: not page(d, "window.sppConsole.last.replay.playing"), 30)

    def seek(t_s: float) -> dict[str, Any]:
        browser.execute_script(
            "const s = document.getElementById('replay-slider');"
            "s.value = arguments[0]; s.dispatchEvent(new Event('input'));",
            t_s,
        )
        wait(browser, lambda d: page(d, "window.sppConsole.last.replay.t_s") == t_s, 30)
        return page(browser, "window.sppConsole.last.robots")  # type: ignore[no-any-return]

    start, end = seek(0.0), seek(6.0)
    moved = math.dist(start["r1"]["capsules"][3][3:], end["r1"]["capsules"][3][3:])
    assert moved > 0.3, f"r1's tool moved {moved:.3f} m between the slider's ends"
    assert start["r2"]["capsules"] == end["r2"]["capsules"]  # parked
    # The page draws what the planner's kinematics give at the trace's last line.
    expected = Scene.from_trace(read_trace(path).header, "run").capsules(
        {r: ticks[-1, i].tolist() for i, r in enumerate(ROBOTS)}
    )
    assert end["r1"]["capsules"] == expected["r1"]


# --- who may use it ----------------------------------------------------------------


def _login_with(driver: webdriver.Chrome, token: str) -> str:
    """Submit ``token`` on the login page; the page's answer (or '' once it left)."""
    box = driver.find_element(By.ID, "token")
    box.clear()
    box.send_keys(token)
    driver.find_element(By.CSS_SELECTOR, "#login button").click()
    try:
        result = driver.find_element(By.ID, "login-result")
        return str(wait(driver, lambda d: result.text or None, 30))
    except WebDriverException:  # the page went on to the console
        return ""


def test_the_page_needs_its_token_and_its_own_name(
    browser: webdriver.Chrome, replay: Replay
) -> None:
    console = replay.console
    base, token = split_login(console.url)
    port = base.rstrip("/").rsplit(":", 1)[1]
    # Without the token: the login page, and no frame ever.
    browser.delete_all_cookies()
    browser.get(base)
    wait(browser, lambda d: page(d, "location.pathname") == "/login", 30)
    assert page(browser, "window.sppConsole === undefined")
    # A wrong token: refused, in words.
    assert "wrong token" in _login_with(browser, "not-the-token-at-all")
    # Guesses from the page, back to back: after a failure even the right token
    # waits (each failure doubles the wait), and the server says how long.
    answers = browser.execute_async_script(
        "const [token, done] = [arguments[0], arguments[arguments.length - 1]];"
        "const ask = (t) => fetch('/api/login', {method: 'POST',"
        " headers: {'Content-Type': 'application/json'}, body: JSON.stringify({token: t})})"
        ".then((r) => r.json().then((b) => [r.status, b.error, r.headers.get('Retry-After')]));"
        "(async () => { const out = [];"
        " out.push(await ask('another-wrong-token'));"
        " out.push(await ask(token)); done(out); })();",
        token,
    )
    assert answers[0][:2] == [429, "throttled"] or answers[0][:2] == [401, "bad_token"]
    assert answers[1][:2] == [429, "throttled"] and int(answers[1][2]) >= 1, answers
    # The right one once the wait is over (resubmitted until the server takes it).
    wait(browser, lambda d: _login_with(d, token) == "" or _on_console_page(d), 60)
    wait(browser, _on_console_page, 60)
    # The session cookie is a random id, not the token; the page's script cannot read it.
    cookies = {c["name"]: c for c in browser.get_cookies()}
    session = cookies["spp_session"]
    assert session["value"] != token and token not in session["value"]
    assert session["httpOnly"] and session["sameSite"] == "Strict"
    assert "spp_session" not in page(browser, "document.cookie")
    assert page(browser, "document.referrer") == ""
    # DNS rebinding: a name that resolves here is not this console.
    browser.get(f"http://{REBIND_NAME}:{port}/login#token={token}")
    wait(browser, lambda d: "bad_host" in d.find_element(By.TAG_NAME, "body").text, 30)
    # Log out: the page goes to the login, and the old cookie opens nothing.
    load(browser, console.url)
    current = browser.get_cookie("spp_session")
    assert current is not None
    browser.find_element(By.ID, "logout").click()
    wait(browser, lambda d: page(d, "location.pathname") == "/login", 30)
    status, _ = post(base + "api/replay", {"type": "pause"})
    assert status == 401
    browser.add_cookie({"name": "spp_session", "value": current["value"], "path": "/"})
    browser.get(base)
    wait(browser, lambda d: page(d, "location.pathname") == "/login", 30)


# --- a live cell -------------------------------------------------------------------


@dataclass(frozen=True)
class LiveCell:
    process: CellProcess
    endpoint: str
    name: str
    pki: str
    url: str  #: the printed login URL (the token in its fragment)
    client: OperatorClient

    @property
    def base(self) -> str:
        return split_login(self.url)[0]

    @property
    def token(self) -> str:
        return split_login(self.url)[1]

    def flags(self) -> list[str]:
        """The operator flags of the secured cell (mutual TLS, as ``operator``)."""
        return [
            "--cell",
            self.name,
            "--connect",
            self.endpoint,
            "--pki",
            self.pki,
            "--as",
            "operator",
        ]


@pytest.fixture(scope="module")
def cell() -> Iterator[LiveCell]:
    """The secured ``spp cell --jobs 0 --console 127.0.0.1:0`` and an operator client."""
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        endpoint = f"tls/127.0.0.1:{sock.getsockname()[1]}"
    name = "consoletest"
    # the run outlasts the module on a loaded machine (it ends with the fixture)
    args = ["--jobs", "0", "--duration", "900", "--name", name, "--listen", endpoint]
    with CellProcess([*args, "--console", "127.0.0.1:0", "--quiet"]) as process:
        ready = process.wait_ready()
        pki = re.search(r"--pki (\S+) --as", ready)
        assert pki is not None, ready
        url = process.wait_line(r"spp cell: console at http", 60).split(" at ", 1)[1].strip()
        options = ConnectOptions(
            endpoints=(endpoint,), mode="peer", pki=Path(pki[1]), identity="operator"
        )
        with OperatorClient(name, options) as client:
            yield LiveCell(process, endpoint, name, pki[1], url, client)


def test_page_loads_and_draws_every_arm(browser: webdriver.Chrome, cell: LiveCell) -> None:
    load(browser, cell.url, frames=5)
    assert browser.find_element(By.ID, "cell-name").text == cell.name
    wait(browser, lambda d: page(d, "window.sppConsole.rate") >= 5.0, 30)
    rows = browser.find_elements(By.CSS_SELECTOR, "#robots tbody tr")
    assert [r.get_attribute("data-robot") for r in rows] == list(ROBOTS)
    modes = browser.find_elements(By.CSS_SELECTOR, "#robots td.mode")
    wait(browser, lambda d: [m.text for m in modes] == ["idle"] * 3, 30)
    # The arms stand still: frames keep coming, and the view is not drawn again.
    renders, frames = (
        page(browser, "window.sppConsole.renders"),
        page(browser, "window.sppConsole.frames"),
    )
    wait(browser, lambda d: page(d, "window.sppConsole.frames") >= frames + 5, 30)
    assert page(browser, "window.sppConsole.renders") == renders
    assert not browser.find_element(By.ID, "banner").is_displayed()
    shot = browser.find_element(By.ID, "view").screenshot_as_png
    pixels = robot_pixels(shot)
    assert all(n > 500 for n in pixels.values()), f"arm pixels per robot: {pixels}"
    # Robot-robot distances: every pair, as the planner's capsules give them.
    wait(
        browser, lambda d: len(d.find_elements(By.CSS_SELECTOR, "#distances [data-pair]")) == 3, 30
    )
    pairs = page(browser, "window.sppConsole.last.robot_distances")
    q = {r: page(browser, f"window.sppConsole.last.robots.{r}.capsules") for r in ROBOTS}
    assert [(p["a"], p["b"]) for p in pairs] == [("r1", "r2"), ("r1", "r3"), ("r2", "r3")]
    assert all(p["distance_m"] > 0.1 for p in pairs), pairs
    assert all(q[r] is not None for r in ROBOTS)
    near = browser.find_elements(By.CSS_SELECTOR, "#robots td.robot-clearance")
    assert [round(float(n.text)) for n in near] == [
        round(1000 * min(p["distance_m"] for p in pairs if r in (p["a"], p["b"]))) for r in ROBOTS
    ]
    # The form offers each robot's own tables only.
    Select(browser.find_element(By.ID, "job-robot")).select_by_value("r2")
    options = browser.find_elements(By.CSS_SELECTOR, "#job-pick option")
    assert [o.get_attribute("value") for o in options] == list(
        load_cell("paper-1.1").placement("r2").tables
    )


def test_job_from_the_form_ends_done_while_the_arm_moves(
    browser: webdriver.Chrome, cell: LiveCell
) -> None:
    load(browser, cell.url)
    before = browser.find_element(By.ID, "view").screenshot_as_png
    start_tip = tool_tip(browser, "r1")
    assert start_tip is not None
    Select(browser.find_element(By.ID, "job-robot")).select_by_value("r1")
    Select(browser.find_element(By.ID, "job-pick")).select_by_value("L1")
    Select(browser.find_element(By.ID, "job-place")).select_by_value("L2")
    browser.find_element(By.ID, "job-send").click()
    result = browser.find_element(By.ID, "job-result")
    job = wait(browser, lambda d: result.get_attribute("data-job"), 30)
    # The arm is drawn moving: its tool leaves the start and the picture changes.
    wait(browser, lambda d: math.dist(tool_tip(d, "r1") or start_tip, start_tip) > 0.1, 60)
    during = browser.find_element(By.ID, "view").screenshot_as_png
    changed = (
        ImageChops.difference(image(before), image(during))
        .convert("L")
        .point(lambda v: 255 if v > 30 else 0)
    )
    assert changed.getbbox() is not None and sum(changed.histogram()[255:]) > 200
    target = docs_screenshot_path()
    if target is not None:
        target.write_bytes(browser.get_screenshot_as_png())
    # The jobs panel is rebuilt when it changes: read it in one go, in the page.
    entry = f"#jobs [data-robot='r1'] .history li[data-job='{job}']"
    finished = f'(document.querySelector("{entry}") || {{dataset: {{}}}}).dataset.event'
    assert wait(browser, lambda d: page(d, finished), 120) == "done"


def _states_queue(client: OperatorClient) -> tuple[queue.SimpleQueue[msg.RobotState], Any]:
    inbox: queue.SimpleQueue[msg.RobotState] = queue.SimpleQueue()
    return inbox, client.subscribe_states(lambda s, _t: inbox.put(s))


def test_estop_button_stops_every_robot_and_they_stay_still(
    browser: webdriver.Chrome, cell: LiveCell
) -> None:
    load(browser, cell.url)
    for robot, pick, place in (("r1", "L2", "L1"), ("r2", "L3", "L2"), ("r3", "L1", "L3")):
        cell.client.dispatch(robot, pick, place)
    _, slow = cell.client.wait_states(ROBOTS, lambda s: s.mode == msg.Mode.MOVING, 60)
    assert not slow, f"robots never moving: {slow}"
    inbox, sub = _states_queue(cell.client)
    with sub:
        clicked = time.time()
        browser.find_element(By.ID, "estop").click()
        stopped: dict[str, float] = {}
        after: dict[str, list[tuple[float, ...]]] = {r: [] for r in ROBOTS}
        deadline = time.monotonic() + 30
        while any(len(v) < 8 for v in after.values()) and time.monotonic() < deadline:
            state = inbox.get(timeout=max(deadline - time.monotonic(), 0.01))
            if state.mode == msg.Mode.ESTOPPED:
                stopped.setdefault(state.robot, state.stamp)
                after[state.robot].append(state.q)
    # The click's time is the page's own (when its handler ran): the driver's command
    # reaching the browser is not part of the console.
    took = page(browser, "window.sppConsole.estopClickedAt") / 1000.0
    delays = {r: round(t - took, 3) for r, t in stopped.items()}
    print(
        f"e-stop: page took the click {took - clicked:.3f} s after the driver sent it; "
        f"click to estopped state, s: {delays}"
    )
    assert sorted(stopped) == list(ROBOTS), f"estopped: {delays}"
    # how fast is benchmarks/bench_console.py's to measure, not a test's to assert
    for robot, qs in after.items():  # and they stay still
        spread = np.ptp(np.array(qs[3:]), axis=0).max()
        assert spread < 0.005, f"{robot} still moving after the e-stop: {spread:.4f} rad"
    body = browser.find_element(By.TAG_NAME, "body")
    wait(browser, lambda d: "estopped" in (body.get_attribute("class") or ""), 30)
    modes = browser.find_elements(By.CSS_SELECTOR, "#robots td.mode")
    wait(browser, lambda d: all(m.text == "estopped" for m in modes), 30)
    # Said page-wide, with the reason the services keep and who engaged it (the console,
    # as the runner's identity).
    banner = browser.find_element(By.ID, "estop-banner")
    wait(browser, lambda d: banner.is_displayed() and "operator console" in banner.text, 30)
    assert "by cell" in banner.text, banner.text


def test_release_needs_its_confirmation(browser: webdriver.Chrome, cell: LiveCell) -> None:
    load(browser, cell.url)
    cell.client.estop(True, "release test")
    _, slow = cell.client.wait_states(ROBOTS, lambda s: s.mode == msg.Mode.ESTOPPED, 30)
    assert not slow
    release = browser.find_element(By.ID, "release")
    wait(browser, lambda d: release.is_displayed(), 30)
    # The server refuses a release without its confirmation, whoever sends it.
    status, body = post(cell.base + "api/estop", {"engage": False}, cell.token)
    assert (status, body["error"]) == (400, "confirm")
    # In the page: the dialog opens; "keep stopped" leaves every robot stopped.
    dialog = browser.find_element(By.ID, "release-dialog")
    release.click()
    wait(browser, lambda d: dialog.get_attribute("open") is not None, 10)
    browser.find_element(By.ID, "release-cancel").click()
    wait(browser, lambda d: dialog.get_attribute("open") is None, 10)
    inbox, sub = _states_queue(cell.client)
    with sub:
        seen = {r: 0 for r in ROBOTS}
        while min(seen.values()) < 10:  # two seconds of every robot's ticks
            state = inbox.get(timeout=30)
            assert state.mode == msg.Mode.ESTOPPED, f"{state.robot} released without confirmation"
            seen[state.robot] += 1
    # Confirmed, the e-stop is released.
    release.click()
    wait(browser, lambda d: dialog.get_attribute("open") is not None, 10)
    browser.find_element(By.ID, "release-confirm").click()
    _, slow = cell.client.wait_states(ROBOTS, lambda s: s.mode != msg.Mode.ESTOPPED, 30)
    assert not slow, f"still estopped after the release: {slow}"
    wait(browser, lambda d: not release.is_displayed(), 30)


def test_page_says_when_the_cell_goes_away(browser: webdriver.Chrome) -> None:
    # A one-robot cell and a console of their own, so that the console outlives the
    # cell (spp cell stops its own console with it). Plain TCP and the default client
    # session of the operator tools: the secured cell is the module's.
    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{sock.getsockname()[1]}"
    args = ["--jobs", "0", "--duration", "120", "--name", "gone", "--listen", endpoint]
    with CellProcess([*args, "--robots", "1", "--insecure", "--quiet"]) as process:
        process.wait_ready()
        console = ConsoleProcess("--cell", "gone", "--connect", endpoint, "--bind", "127.0.0.1:0")
        try:
            load(browser, console.url)
            banner = browser.find_element(By.ID, "banner")
            wait(browser, lambda d: page(d, "window.sppConsole.last.connected"), 60)
            assert not banner.is_displayed()
            send = browser.find_element(By.ID, "job-send")
            assert send.is_enabled()
            process.signal(signal.SIGTERM)
            wait(browser, lambda d: "the cell has gone" in banner.text, 90)
            # Its controls greyed and disabled, the E-STOP still there to press.
            body = browser.find_element(By.TAG_NAME, "body")
            wait(browser, lambda d: "gone" in (body.get_attribute("class") or ""), 30)
            assert not send.is_enabled()
            assert browser.find_element(By.ID, "estop").is_enabled()
            status, _ = process.finish(60)
            assert status == 128 + signal.SIGTERM
        finally:
            status = console.close()
            assert status == 128 + signal.SIGTERM, console.stderr()
