"""The operator console's page in a real headless Chromium (Debian's `chromium` and
`chromium-driver`, which .ci/run installs), driven by selenium: it shows the state and the
images of a simulated run, its Pause holds the simulated arm within its limits and Resume
completes the cycle; exposed on the network it is read-only until the token is entered."""
import shutil
import time

import numpy as np
import pytest
from selenium import webdriver
from selenium.webdriver.chrome.service import Service
from selenium.webdriver.common.by import By
from selenium.webdriver.support.ui import WebDriverWait

from cell.console.server import Console
from cell.states import State
from console_helpers import start_console_run

CHROMIUM, CHROMEDRIVER = "/usr/bin/chromium", "/usr/bin/chromedriver"
# the machine has no network: without these chromium stalls on its background services
CHROMIUM_FLAGS = ("--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
                  "--disable-background-networking", "--disable-component-update", "--disable-sync",
                  "--window-size=1600,1100")


def headless_chromium(user_data_dir) -> webdriver.Chrome:
    """Debian's chromium through its chromedriver (selenium's manager never downloads one)."""
    missing = [p for p in (CHROMIUM, CHROMEDRIVER) if shutil.which(p) is None]
    if missing:
        pytest.fail(f"{', '.join(missing)} not found: apt-get install -y chromium chromium-driver "
                    "(.ci/run installs them before the tests)")
    options = webdriver.ChromeOptions()
    options.binary_location = CHROMIUM
    for flag in CHROMIUM_FLAGS:
        options.add_argument(flag)
    options.add_argument(f"--user-data-dir={user_data_dir}")
    return webdriver.Chrome(service=Service(executable_path=CHROMEDRIVER), options=options)


@pytest.fixture
def browser(tmp_path):
    driver = headless_chromium(tmp_path / "chromium-profile")
    driver.set_page_load_timeout(20)
    yield driver
    driver.quit()


def text(driver, element_id):
    return driver.find_element(By.ID, element_id).text


def image_width(driver, element_id):
    return driver.execute_script(f"return document.getElementById('{element_id}').naturalWidth")


def test_the_page_pauses_and_resumes_a_simulated_run(tmp_path, browser):
    run = start_console_run(tmp_path)
    try:
        browser.get(run.console.url)
        wait = WebDriverWait(browser, 20, poll_frequency=0.05)
        wait.until(lambda d: text(d, "state") == "INIT" and image_width(d, "live") == 1280)
        assert not browser.find_element(By.ID, "btn-start").get_property("disabled")
        assert browser.find_element(By.ID, "btn-resume").get_property("disabled")     # not paused: refused
        browser.find_element(By.ID, "btn-start").click()
        run.wait_for(lambda: run.runner.state is State.HOVER and np.abs(run.arm.world.arm_qd()).max() > 0.05,
                     40.0, "the arm moving in HOVER")
        wait.until(lambda d: text(d, "state") == "HOVER" and image_width(d, "decision") == 1280)
        assert "nut_g" in text(browser, "recognitions")
        browser.find_element(By.ID, "btn-pause").click()
        wait.until(lambda d: d.find_element(By.ID, "paused").is_displayed())
        run.wait_for(lambda: np.abs(run.arm.world.arm_qd()).max() < 1e-3, 3.0, "the paused arm at rest")
        q_held = run.arm.world.arm_q()
        time.sleep(1.0)
        assert np.abs(run.arm.world.arm_q() - q_held).max() < 1e-4 and run.runner.state is State.HOVER
        browser.find_element(By.ID, "btn-resume").click()
        wait.until(lambda d: text(d, "state") == "DONE")
        summary = run.finish()
        assert "identified" in text(browser, "cycles")
    finally:
        run.console.close()
    assert summary["final_state"] == "DONE" and summary["identified"] == 1
    assert summary["limit_violations"] == 0 and summary["faults"] == []


def test_an_exposed_page_is_read_only_until_the_token_is_entered(browser):
    console = Console(host="0.0.0.0", port=0).start()
    try:
        browser.get(console.url)
        wait = WebDriverWait(browser, 20, poll_frequency=0.05)
        wait.until(lambda d: text(d, "state") == "INIT")
        assert "read-only" in text(browser, "access")
        assert browser.find_element(By.ID, "btn-start").get_property("disabled")
        # a request from the page without the token is refused by the server, not only greyed out
        reply = browser.execute_async_script(
            "const done = arguments[0]; fetch('/api/control/start', {method: 'POST', headers: "
            "{'Content-Type': 'application/json'}, body: '{}'}).then(r => r.json()).then(done);")
        assert not reply["accepted"] and "token" in reply["reason"]
        token = browser.find_element(By.ID, "token")
        token.send_keys(console.token)
        browser.execute_script("arguments[0].dispatchEvent(new Event('change'))", token)
        wait.until(lambda d: not d.find_element(By.ID, "btn-start").get_property("disabled"))
        browser.find_element(By.ID, "btn-start").click()
        wait.until(lambda d: "start: accepted" in text(d, "reply"))
        assert console.controls.status()["refusals"]["start"] == "the cell has already been started"
    finally:
        console.close()
