"""A headless Chromium (Debian's chromium and chromium-driver, through selenium) for the
operator page: the page test opens one, and benchmarks/bench_ui.py opens several."""

from __future__ import annotations

import shutil
from pathlib import Path
from typing import Any

CHROMIUM = "/usr/bin/chromium"
CHROMEDRIVER = "/usr/bin/chromedriver"


def have_chromium() -> bool:
    """Whether Debian's chromium and its driver are installed."""
    return bool(shutil.which(CHROMIUM) and shutil.which(CHROMEDRIVER))


def open_chromium(profile_dir: Path, *, console_log: bool = False,
                  page_load_timeout_s: float = 60.0) -> Any:
    """A headless Chromium WebDriver with its profile in `profile_dir` and no network of
    its own (no updates, sync or QUIC); `console_log` keeps the page's console messages
    for `driver.get_log("browser")`. The caller quits it."""
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                 "--disable-quic", "--no-first-run", "--disable-background-networking",
                 "--disable-component-update", "--disable-sync", "--window-size=1200,800",
                 f"--user-data-dir={profile_dir}"):
        options.add_argument(flag)
    if console_log:
        options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=options)
    driver.set_page_load_timeout(page_load_timeout_s)
    return driver
