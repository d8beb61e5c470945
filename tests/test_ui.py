"""The jobs page, ``GET /ui``, used as a person would: in headless Chromium (Debian's ``chromium``
and ``chromium-driver``, which ``.ci/run`` and the README's set-up install), against a real
``densitrack serve`` with API keys on."""

from __future__ import annotations

import shutil
import time
from pathlib import Path

import httpx
import pytest
from selenium import webdriver
from selenium.common.exceptions import StaleElementReferenceException
from selenium.webdriver.chrome.options import Options
from selenium.webdriver.chrome.service import Service
from selenium.webdriver.common.by import By
from selenium.webdriver.support.ui import Select, WebDriverWait

from tests.conftest import UI_KEY, start_bound
from tests.test_jobs import GAUSS, geodesic

# the module on one xdist worker with the access tests: one browser, one keyed server for both
pytestmark = pytest.mark.xdist_group("keyed")

KEY = UI_KEY
CHROMIUM, DRIVER = (
    shutil.which("chromium") or "/usr/bin/chromium",
    shutil.which("chromedriver") or "/usr/bin/chromedriver",
)


@pytest.fixture(scope="module")
def server(keyed_server):
    return keyed_server[1]


@pytest.fixture(scope="module")
def browser(tmp_path_factory):
    assert Path(CHROMIUM).exists() and Path(DRIVER).exists(), "install Debian's chromium and chromium-driver"
    options = Options()
    options.binary_location = CHROMIUM
    # the flags of a closed network: no background connections, no first-run work
    for flag in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-dev-shm-usage",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--window-size=1200,900",
        f"--user-data-dir={tmp_path_factory.mktemp('chromium')}",
    ):
        options.add_argument(flag)
    options.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    driver = webdriver.Chrome(service=Service(DRIVER), options=options)
    yield driver
    driver.quit()


def _wait(driver, condition, what: str, timeout: float | None = None):
    """Wait for ``condition(driver)`` (truthy), bounded by what this session measured of starts. The
    job table is re-rendered as jobs report, so an element found may be replaced before it is read
    or clicked (stale): that attempt counts as not yet."""
    wait = WebDriverWait(driver, timeout or start_bound(), 0.05, ignored_exceptions=[StaleElementReferenceException])
    return wait.until(condition, what)


def _click(driver, selector: str, what: str) -> None:
    """Click the element of ``selector``, found again if the table replaced it first."""
    _wait(driver, lambda d: d.find_element(By.CSS_SELECTOR, selector).click() or True, what)


def _listed(driver) -> bool:
    return "shown" in driver.find_element(By.ID, "count").text


def _login(driver, url: str) -> None:
    """Open the page; the first time in this browser's session it asks for the key (kept for the
    tab after that)."""
    driver.get(f"{url}/ui")
    _wait(driver, lambda d: d.find_element(By.ID, "key").is_displayed() or _listed(d), "the page asks for a key")
    if not _listed(driver):
        driver.find_element(By.ID, "key-input").send_keys(KEY)
        driver.find_element(By.CSS_SELECTOR, "#key-form button").click()
    _wait(driver, _listed, "the jobs are listed")
    assert not driver.find_element(By.ID, "key").is_displayed()


def _state(driver, job_id: str) -> str | None:
    rows = driver.find_elements(By.CSS_SELECTOR, f'tr[data-job="{job_id}"]')
    return rows[0].get_attribute("data-state") if rows else None


def test_the_page_is_its_own_origin_only(server):
    r = httpx.get(f"{server}/ui")
    assert r.status_code == 200 and r.headers["content-type"].startswith("text/html")
    policy = r.headers["content-security-policy"]
    assert "default-src 'none'" in policy and "script-src 'self'" in policy and "connect-src 'self'" in policy
    assert "http" not in policy  # no other origin
    for path in ("/ui/app.js", "/ui/app.css"):
        assert httpx.get(f"{server}{path}").status_code == 200
    assert "http" not in r.text.replace('href="/docs"', "")  # nothing fetched from elsewhere


def test_a_submitted_example_runs_to_success_and_shows_its_figure(server, browser):
    _login(browser, server)
    select = Select(browser.find_element(By.ID, "example"))
    options = {(o.get_attribute("data-kind"), o.get_attribute("data-name")): o for o in select.options}
    assert ("geodesic", "gaussians_2d") in options and len(options) >= 20  # every endpoint's examples
    select.select_by_value(options["geodesic", "gaussians_2d"].get_attribute("value"))
    browser.find_element(By.ID, "submit-button").click()
    _wait(browser, lambda d: d.find_element(By.ID, "submit-message").text.startswith("job "), "submitted")
    job_id = browser.find_element(By.CSS_SELECTOR, "#job-rows tr[data-job]").get_attribute("data-job")
    _wait(browser, lambda d: _state(d, job_id) == "succeeded", "the job succeeds")
    bar = browser.find_element(By.CSS_SELECTOR, f'tr[data-job="{job_id}"] progress')
    assert float(bar.get_attribute("value")) == 1.0
    img = _wait(
        browser,
        lambda d: d.find_elements(By.CSS_SELECTOR, f'tr[data-figure-of="{job_id}"] img.figure'),
        "the figure is shown",
    )[0]
    _wait(
        browser, lambda d: d.execute_script("return arguments[0].complete && arguments[0].naturalWidth", img), "loaded"
    )
    width, height = browser.execute_script("return [arguments[0].naturalWidth, arguments[0].naturalHeight]", img)
    assert (width, height) == (800, 600)
    # the API agrees: the job the page made is the example's, and succeeded
    job = httpx.get(f"{server}/v1/jobs/{job_id}", headers={"Authorization": f"Bearer {KEY}"}).json()
    assert job["kind"] == "geodesic" and job["state"] == "succeeded"
    # no script error, no resource refused by the policy; the one 401 is the page's first look,
    # which made it ask for the key
    problems = [
        e for e in browser.get_log("browser") if e["level"] == "SEVERE" and "(Unauthorized)" not in e["message"]
    ]
    assert not problems, problems


def test_a_running_jobs_progress_bar_moves_and_its_cancel_button_stops_it(server, browser):
    auth = {"Authorization": f"Bearer {KEY}"}
    job_id = httpx.post(
        f"{server}/v1/jobs", json={"kind": "geodesic", "request": geodesic(48, long=True)}, headers=auth
    ).json()["id"]
    _login(browser, server)
    _wait(browser, lambda d: _state(d, job_id) == "running", "the job runs")
    bar = f'tr[data-job="{job_id}"] progress'
    seen: list[float] = []
    t0 = time.monotonic()
    while len(set(seen)) < 3 and time.monotonic() - t0 < start_bound():
        try:
            value = browser.find_element(By.CSS_SELECTOR, bar).get_attribute("value")
        except StaleElementReferenceException:  # the row was re-rendered between the two calls
            continue
        if value not in (None, "", "0") and (not seen or float(value) != seen[-1]):
            seen.append(float(value))
        time.sleep(0.1)
    assert len(seen) >= 3 and seen == sorted(seen) and 0 < seen[-1] < 1, seen  # it moved, forward
    _click(browser, f'tr[data-job="{job_id}"] button.cancel', "the cancel button is clicked")
    _wait(browser, lambda d: _state(d, job_id) == "cancelled", "the job is cancelled")
    assert httpx.get(f"{server}/v1/jobs/{job_id}", headers=auth).json()["state"] == "cancelled"


def test_hundreds_of_jobs_are_paged_newest_first(server, browser):
    auth = {"Authorization": f"Bearer {KEY}"}
    ids = []
    with httpx.Client(base_url=server, headers=auth) as c:
        for i in range(60):
            body = {**GAUSS, "target": {**GAUSS["target"], "mean": [float(i), 0.0]}}
            ids.append(c.post("/v1/jobs", json={"kind": "wasserstein", "request": body}).json()["id"])
    _login(browser, server)
    rows = browser.find_elements(By.CSS_SELECTOR, "#job-rows tr[data-job]")
    assert len(rows) == 25 and rows[0].get_attribute("data-job") == ids[-1]
    older = browser.find_element(By.ID, "older")
    assert older.is_displayed()
    older.click()
    _wait(browser, lambda d: len(d.find_elements(By.CSS_SELECTOR, "#job-rows tr[data-job]")) == 50, "a second page")
    shown = [r.get_attribute("data-job") for r in browser.find_elements(By.CSS_SELECTOR, "#job-rows tr[data-job]")]
    assert shown[:50] == ids[::-1][:50]
