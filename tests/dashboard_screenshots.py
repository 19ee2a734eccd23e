"""Screenshots of the dashboard page (docs/dashboard*.png): headless Chromium on a dashboard of RUN_DIR.

    python tests/dashboard_screenshots.py RUN_DIR OUT.png [--run K] [--width 1400]

Not a test: it is how the pictures in docs/DASHBOARD.md were taken (full page, once the page has drawn)."""

from __future__ import annotations

import argparse
import shutil
import sys
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))


def main() -> int:
    from selenium import webdriver
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service
    from selenium.webdriver.support.ui import WebDriverWait

    from momarl.launch.dashboard import DashboardConfig, start_in_thread

    p = argparse.ArgumentParser()
    p.add_argument("run_dir", type=Path)
    p.add_argument("out", type=Path)
    p.add_argument("--run", type=int, default=0, help="which run of a folder of runs")
    p.add_argument("--width", type=int, default=1400)
    a = p.parse_args()
    srv = start_in_thread(DashboardConfig(run_dirs=[a.run_dir], port=0))
    opts = Options()
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
                f"--window-size={a.width},1000", "--hide-scrollbars"):
        opts.add_argument(arg)
    opts.binary_location = shutil.which("chromium") or shutil.which("chromium-browser")
    driver = webdriver.Chrome(service=Service(shutil.which("chromedriver")), options=opts)
    try:
        driver.get(srv.url)
        WebDriverWait(driver, 20).until(lambda d: d.find_elements("css selector", "#graph g.node"))
        if a.run:
            driver.find_elements("css selector", "#runs button")[a.run].click()
            WebDriverWait(driver, 20).until(
                lambda d: "sel" in d.find_elements("css selector", "#runs button")[a.run].get_attribute("class"))
        height = driver.execute_script("return document.documentElement.scrollHeight")
        driver.set_window_size(a.width, height + 20)
        time.sleep(1.5)  # one more poll of the page after the resize, so the picture is the drawn state
        driver.save_screenshot(str(a.out))
        errors = [e for e in driver.get_log("browser") if e.get("level") == "SEVERE"]
        if errors:
            print("browser errors:", errors, file=sys.stderr)
            return 1
    finally:
        driver.quit()
        srv.close()
    print(a.out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
