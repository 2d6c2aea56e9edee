"""The operator console's page in a real headless Chromium (Debian's `chromium` and
`chromium-driver`, which .ci/run installs), driven by selenium: it shows the state and the
images of a simulated run, its Pause holds the simulated arm within its limits and Resume
completes the cycle; exposed on the network it is read-only until the token is entered."""
import time

import numpy as np
import pytest
from selenium.webdriver.common.by import By
from selenium.webdriver.support.ui import WebDriverWait

from cell.console.browser import BrowserMissing, headless_chromium
from cell.console.server import Console
from cell.states import State
from console_helpers import start_console_run


@pytest.fixture
def browser(tmp_path):
    try:
        driver = headless_chromium(tmp_path / "chromium-profile")
    except BrowserMissing as err:
        pytest.fail(str(err))          # never a skip: CI installs the browser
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
        time.sleep(0.5)         # the joint servos settle on the held setpoint (CI: 0.11 mrad in the next 1 s)
        q_held = run.arm.world.arm_q()
        time.sleep(1.0)
        assert np.abs(run.arm.world.arm_q() - q_held).max() < 1e-4 and run.runner.state is State.HOVER
        browser.find_element(By.ID, "btn-resume").click()
        wait.until(lambda d: text(d, "state") == "DONE")
        summary = run.finish()
        assert "identified" in text(browser, "cycles")
        stats = browser.execute_script("return window.consoleStats")
        assert stats["images"]["live"] >= 10 and stats["latencies"]      # pushed, not polled
        parts = np.array(stats["latencyParts"])           # read by the console, push waited, to the page (s)
        assert parts.shape == (len(stats["latencies"]), 3) and (parts > -0.002).all()   # Date.now(): 1 ms steps
    finally:
        run.close()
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
