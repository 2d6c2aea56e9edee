"""Debian's headless chromium driven by selenium, for the console's browser test and bench
(selenium is a dev dependency: imported here only when called)."""
from __future__ import annotations

import os
import shutil
from pathlib import Path

CHROMIUM, CHROMEDRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"
# the cell's machines may have no network: without these chromium stalls on its background services
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync")


class BrowserMissing(RuntimeError):
    """chromium or chromedriver is not installed."""


def require_chromium() -> None:
    """Raise BrowserMissing, with the fix, unless Debian's chromium and chromedriver are installed."""
    missing = [p for p in (CHROMIUM, CHROMEDRIVER) if shutil.which(p) is None]
    if missing:
        raise BrowserMissing(f"{', '.join(missing)} not found: apt-get install -y chromium chromium-driver "
                             "(.ci/run installs them before the tests)")


def headless_chromium(user_data_dir: Path, window: tuple[int, int] = (1600, 1100), raise_priority: bool = True):
    """A selenium Chrome driver on Debian's chromium and its chromedriver (never a downloaded one),
    with a fresh profile in `user_data_dir` and a window of `window` (w, h) px.

    Chromium run by root raises its compositor and IO threads to nice -8 (above everything else
    at 0, a cell's streaming thread included); a user's browser cannot. `raise_priority=False`
    runs it as a user's would: without the capability to raise its priority (setpriv)."""
    require_chromium()
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    options = webdriver.ChromeOptions()
    as_user = not raise_priority and os.geteuid() == 0
    options.binary_location = _without_nice_capability(user_data_dir) if as_user else CHROMIUM
    for flag in CHROMIUM_FLAGS:
        options.add_argument(flag)
    options.add_argument(f"--window-size={window[0]},{window[1]}")
    options.add_argument(f"--user-data-dir={user_data_dir}")
    driver = webdriver.Chrome(service=Service(executable_path=CHROMEDRIVER), options=options)
    driver.set_page_load_timeout(20)
    return driver


def _without_nice_capability(user_data_dir: Path) -> str:
    """A launcher (written beside the profile) that runs chromium without CAP_SYS_NICE."""
    setpriv = shutil.which("setpriv")
    if setpriv is None:
        raise BrowserMissing("setpriv (util-linux) not found: it runs chromium without the capability to raise its "
                             "priority; apt-get install -y util-linux")
    launcher = Path(user_data_dir).parent / f"{Path(user_data_dir).name}-chromium"
    launcher.write_text(f'#!/bin/sh\nexec {setpriv} --inh-caps=-sys_nice --bounding-set=-sys_nice {CHROMIUM} "$@"\n')
    launcher.chmod(0o755)
    return str(launcher)
