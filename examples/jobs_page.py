"""A screenshot of the jobs page (``GET /ui``) of a running service, as the README shows it.

    densitrack serve &
    python examples/jobs_page.py [--url http://127.0.0.1:8000] [--key KEY] [--out docs/figures/jobs_page.png]

Submits a few of the endpoints' own examples as jobs (and one long geodesic, so that a progress
bar is seen moving), opens the page in headless Chromium (Debian's ``chromium`` and
``chromium-driver``, with Selenium), shows a geodesic's figure, saves the screenshot and cancels
the long job.
"""

from __future__ import annotations

import argparse
import json
import tempfile
import time
import urllib.request

from selenium import webdriver
from selenium.webdriver.chrome.options import Options
from selenium.webdriver.chrome.service import Service
from selenium.webdriver.common.by import By
from selenium.webdriver.support.ui import WebDriverWait

SHOWN = [("covariance_steering", "double_integrator"), ("density_steering", "samples"), ("geodesic", "gaussians_2d")]
LONG = {
    "source": {"kind": "gaussian", "mean": [-0.8, -0.8], "cov": [[0.05, 0.0], [0.0, 0.05]]},
    "target": {"kind": "gaussian", "mean": [0.8, 0.6], "cov": [[0.1, 0.0], [0.0, 0.1]]},
    "grid": {"lower": [-2.0, -2.0], "upper": [2.0, 2.0], "shape": [48, 48]},
    "tolerance": 1e-9,
    "max_iterations": 100000,
}


def call(url: str, path: str, key: str | None, body: dict | None = None, method: str | None = None) -> dict:
    headers = {"content-type": "application/json"} | ({"authorization": f"Bearer {key}"} if key else {})
    data = None if body is None else json.dumps(body).encode()
    with urllib.request.urlopen(urllib.request.Request(url + path, data, headers, method=method), timeout=120) as r:
        return json.load(r)


def main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--url", default="http://127.0.0.1:8000")
    ap.add_argument("--key", default=None, help="an API key, if the service asks for one")
    ap.add_argument("--out", default="docs/figures/jobs_page.png")
    args = ap.parse_args(argv)
    examples = {(e["kind"], e["name"]): e for e in call(args.url, "/ui/config.json", None)["examples"]}
    ids = {}
    for kind, name in SHOWN:
        ids[kind] = call(
            args.url, "/v1/jobs?wait=60", args.key, {"kind": kind, "request": examples[kind, name]["value"]}
        )["id"]
    long = call(args.url, "/v1/jobs", args.key, {"kind": "geodesic", "request": LONG})["id"]

    options = Options()
    options.binary_location = "/usr/bin/chromium"
    for flag in (
        "--headless=new",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        "--no-first-run",
        "--window-size=1150,1000",
        f"--user-data-dir={tempfile.mkdtemp()}",
    ):
        options.add_argument(flag)
    driver = webdriver.Chrome(service=Service("/usr/bin/chromedriver"), options=options)
    try:
        driver.get(f"{args.url}/ui")
        wait = WebDriverWait(driver, 60)
        if args.key:
            wait.until(lambda d: d.find_element(By.ID, "key").is_displayed())
            driver.find_element(By.ID, "key-input").send_keys(args.key)
            driver.find_element(By.CSS_SELECTOR, "#key-form button").click()
        wait.until(lambda d: d.find_elements(By.CSS_SELECTOR, f'tr[data-job="{ids["geodesic"]}"] button.show-figure'))
        driver.find_element(By.CSS_SELECTOR, f'tr[data-job="{ids["geodesic"]}"] button.show-figure').click()
        wait.until(
            lambda d: d.execute_script(
                "const i = document.querySelector('img.figure'); return i && i.complete && i.naturalWidth"
            )
        )
        time.sleep(2)  # the long job's bar moves a little
        driver.save_screenshot(args.out)
    finally:
        driver.quit()
        call(args.url, f"/v1/jobs/{long}", args.key, method="DELETE")
    print(f"screenshot in {args.out}")


if __name__ == "__main__":
    main()
