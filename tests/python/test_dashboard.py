"""The dashboard in headless Chromium: upload a scenario, submit it, see the live
figures (drawn by the server, with real axes and ticks) and the side view of the particles,
see the job finish with its verdict and links to every result."""

import json
import shutil
import time
from pathlib import Path

import pytest
from selenium import webdriver
from selenium.webdriver.chrome.options import Options
from selenium.webdriver.chrome.service import Service
from selenium.common.exceptions import StaleElementReferenceException
from selenium.webdriver.common.by import By

from test_service import ROOT, server  # noqa: F401  (the server fixture)

CHROMEDRIVER = shutil.which("chromedriver")


def chromium():
    """Debian's Chromium, headless, driven by its chromedriver."""
    opts = Options()
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage"):
        opts.add_argument(a)
    opts.binary_location = shutil.which("chromium") or "/usr/bin/chromium"
    return webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)


def props(driver, css, prop="innerText"):
    """A property (the text by default) of every element matching `css`, read in one script:
    the page redraws its job list, verdict, links and members' table while the test polls
    them, so an element found in one call can be gone by the next."""
    return driver.execute_script(
        "return [...document.querySelectorAll(arguments[0])].map(e => e[arguments[1]])", css, prop
    )


def text(driver, css):
    """The text of the elements matching `css`, joined; empty when there are none."""
    return " ".join(props(driver, css))


@pytest.mark.skipif(CHROMEDRIVER is None, reason="Debian chromium-driver is not installed")
def test_dashboard_submits_and_follows_a_job(server):  # noqa: F811
    driver = chromium()
    try:
        driver.get(server + "/dashboard")
        presets = [o.get_attribute("value") for o in driver.find_elements(By.CSS_SELECTOR, "#preset option")]
        assert presets[:2] == ["el-shamy", "quick-levee"]
        driver.find_element(By.ID, "file").send_keys(str(ROOT / "tests" / "data" / "tiny-levee.json"))
        driver.find_element(By.ID, "submit-file").click()
        t = time.time()
        while True:
            status = driver.find_element(By.ID, "status").get_attribute("data-status")
            n = driver.execute_script("return series ? series.time_s.length : 0")
            if status == "successful":
                break
            assert status != "failed", driver.find_element(By.ID, "status").text
            assert time.time() - t < 120, f"status {status}, {n} samples"
            time.sleep(0.2)
        n = driver.execute_script("return series.time_s.length")
        assert n > 5, f"{n} probe samples plotted"
        assert driver.execute_script("return side !== null && side.x.length") == 100 + driver.execute_script(
            "return side.structure.length"
        )
        # quick-levee is the preset chosen by default; el-shamy says how long it takes
        assert driver.execute_script("return document.getElementById('preset').value") == "quick-levee"
        labels = {o.get_attribute("value"): o.text for o in driver.find_elements(By.CSS_SELECTOR, "#preset option")}
        assert "min on 2 cores" in labels["el-shamy"], labels
        # the figures were drawn by the server: each loaded, each an SVG with numbered ticks
        t = time.time()
        while driver.execute_script(
            "return [...document.querySelectorAll('.plots img')].filter(i => i.dataset.loaded === '1').length"
        ) < 5:
            assert time.time() - t < 20, "the five figures load"
            time.sleep(0.2)
        ticks = driver.execute_async_script(
            """const done = arguments[arguments.length - 1];
               Promise.all([...document.querySelectorAll('.plots img')].map(i => fetch(i.src).then(r => r.text())))
                 .then(svgs => done(svgs.map(t => {
                   const d = new DOMParser().parseFromString(t, 'image/svg+xml');
                   return [...d.querySelectorAll('text')].filter(e => /^-?[0-9.]+(e-?[0-9]+)?$/.test(e.textContent.trim())).length;
                 })));"""
        )
        assert len(ticks) == 5 and min(ticks) >= 8, f"numbered tick labels per figure: {ticks}"
        # the verdict of the finished job, from its summary: the tiny levee first settles and
        # does not fail
        t = time.time()
        while "at H =" not in text(driver, "#verdict [data-k=first]"):
            assert time.time() - t < 10, text(driver, "#verdict")
            time.sleep(0.2)
        assert "none by H =" in text(driver, "#verdict [data-k=failure]")
        assert " at H = " in text(driver, "#verdict [data-k=fs]")
        # links to every result
        hrefs = props(driver, "#links a", "href")
        for want in ("/results", "/probes?f=csv", "format=pi-xml", "/trajectory.mcap", "app.foxglove.dev"):
            assert any(want in h for h in hrefs), (want, hrefs)
        t = time.time()
        while not any("successful" in r for r in props(driver, "#jobs tr.job")):
            assert time.time() - t < 5, "the job list shows the job successful"
            time.sleep(0.1)
        assert driver.find_element(By.ID, "msg").text == ""
    finally:
        driver.quit()


@pytest.mark.skipif(CHROMEDRIVER is None, reason="Debian chromium-driver is not installed")
def test_dashboard_shows_an_ensemble_filling_in(server):  # noqa: F811
    import requests

    doc = json.loads((ROOT / "tests" / "data" / "tiny-levee.json").read_text())
    doc["failure"]["failure_tilt_deg"] = 0.5
    doc["ensemble"] = {
        "members": 3,
        "perturb": [
            {"field": "/water_levels/upstream/rise_rate_pa_s", "distribution": "uniform", "min": 800, "max": 1200}
        ],
    }
    r = requests.post(server + "/processes/levee-fragility/execution", json={"inputs": {"ensemble": doc}})
    assert r.status_code == 201, r.text
    job = r.json()["jobID"]
    driver = chromium()
    try:
        driver.get(server + "/dashboard")
        t = time.time()
        while not driver.find_elements(By.CSS_SELECTOR, f"#jobs tr.job[data-id='{job}']"):
            assert time.time() - t < 10, "the ensemble is listed"
            time.sleep(0.2)
        # the list is redrawn every 2 s: a row may go stale between finding and clicking it
        for _ in range(20):
            try:
                driver.find_element(By.CSS_SELECTOR, f"#jobs tr.job[data-id='{job}']").click()
                break
            except StaleElementReferenceException:
                time.sleep(0.1)
        # the members' table fills in and the curve is drawn from the members that ended
        t = time.time()
        while True:
            rows = props(driver, "#e-members tr")
            done = [r for r in rows if "successful" in r]
            if len(rows) == 3 and len(done) == 3 and driver.execute_script(
                "return document.querySelectorAll('#e-curve polyline').length"
            ) == 2 and "successful" in driver.find_element(By.ID, "status").text:
                break
            assert time.time() - t < 120, (driver.find_element(By.ID, "status").text, rows)
            time.sleep(0.3)
        assert driver.find_element(By.ID, "single").get_attribute("hidden") is not None
        assert "3 of 3 finished" in text(driver, "#e-fit")
        # the job list shows the ensemble as one row, none of its members
        members = {m["job"]["jobID"] for m in requests.get(server + f"/jobs/{job}/fragility").json()["members"]}
        assert len(members) == 3, members
        listed = set(driver.execute_script("return [...document.querySelectorAll('#jobs tr.job')].map(e => e.dataset.id)"))
        assert job in listed and not (members & listed), (listed, members)
        hrefs = props(driver, "#e-links a", "href")
        assert any("/fragility?f=csv" in h for h in hrefs), hrefs
        assert driver.execute_script("return document.querySelectorAll('#e-curve line[stroke=\"#be1e1e\"]').length") >= 1
    finally:
        driver.quit()
