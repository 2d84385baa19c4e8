"""A real headless browser (Debian's chromium + chromedriver, driven by selenium).

Where no browser is installed the browser tests are skipped with the reason;
under CI (``CI=true``) that skip is an error instead: CI installs the browser
(``.ci/run``), so a missing one there is a broken set-up, not a reason to pass.
"""

from __future__ import annotations

import os
import shutil
from collections.abc import Iterator

import pytest
from selenium import webdriver
from selenium.webdriver.chrome.service import Service

#: Where Debian's packages put the browser and its driver (no browser is ever downloaded).
CHROMIUM = os.environ.get("SPP_CHROMIUM", "/usr/bin/chromium")
CHROMEDRIVER = os.environ.get("SPP_CHROMEDRIVER", "/usr/bin/chromedriver")
#: A host name the browser resolves to 127.0.0.1 (an attacker's name after DNS rebinding).
REBIND_NAME = "rebind.test"


def _browser_missing() -> str | None:
    missing = [p for p in (CHROMIUM, CHROMEDRIVER) if shutil.which(p) is None]
    if not missing:
        return None
    return (
        f"no headless browser: {', '.join(missing)} not installed "
        "(apt-get install chromium chromium-driver)"
    )


@pytest.fixture(scope="module")
def browser() -> Iterator[webdriver.Chrome]:
    """One headless Chromium for the module (WebGL through SwiftShader, on the CPU)."""
    reason = _browser_missing()
    if reason is not None:
        if os.environ.get("CI", "").lower() == "true":
            pytest.fail(f"{reason}; CI must run the browser tests", pytrace=False)
        pytest.skip(reason)
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for arg in (
        "--headless=new",
        "--no-sandbox",  # running as root in a container
        "--disable-dev-shm-usage",
        "--window-size=1400,800",
        "--enable-unsafe-swiftshader",  # WebGL on the CPU: there is no GPU here
        "--use-angle=swiftshader",
        # the page composited in software: through SwiftShader, repainting the
        # tables ten times a second kept a core busy
        "--disable-gpu-compositing",
        "--disable-extensions",
        "--no-first-run",
        # a name that resolves to the loopback: what a DNS-rebinding page looks like
        f"--host-resolver-rules=MAP {REBIND_NAME} 127.0.0.1",
    ):
        options.add_argument(arg)
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
    # hang guards, not measurements: a loaded machine loads a page in seconds, not minutes
    driver.set_page_load_timeout(180)
    driver.set_script_timeout(90)
    try:
        yield driver
    finally:
        driver.quit()
