"""The dashboard in headless Chromium: upload a scenario, submit it, see the live
plots fill and the side view of the particles drawn, see the job finish."""

import shutil
import time
from pathlib import Path

import pytest
from selenium import webdriver
from selenium.webdriver.chrome.options import Options
from selenium.webdriver.chrome.service import Service
from selenium.webdriver.common.by import By

from test_service import ROOT, server  # noqa: F401  (the server fixture)

CHROMEDRIVER = shutil.which("chromedriver")


@pytest.mark.skipif(CHROMEDRIVER is None, reason="Debian chromium-driver is not installed")
def test_dashboard_submits_and_follows_a_job(server):  # noqa: F811
    opts = Options()
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage"):
        opts.add_argument(a)
    opts.binary_location = shutil.which("chromium") or "/usr/bin/chromium"
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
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
        # the plots were drawn: the level plot's canvas has coloured pixels
        coloured = driver.execute_script(
            """const c = document.getElementById('p-level').getContext('2d');
               const d = c.getImageData(0, 0, 520, 260).data; let k = 0;
               for (let i = 0; i < d.length; i += 4) if (d[i + 2] > 150 && d[i] < 120) k++;
               return k;"""
        )
        assert coloured > 50, coloured
        t = time.time()
        while not any("successful" in r.text for r in driver.find_elements(By.CSS_SELECTOR, "#jobs tr.job")):
            assert time.time() - t < 5, "the job list shows the job successful"
            time.sleep(0.1)
        assert driver.find_element(By.ID, "msg").text == ""
    finally:
        driver.quit()
