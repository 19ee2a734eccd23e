"""The dashboard page in a real browser (headless Chromium driven by selenium) while a run directory's files grow:
what a person sees. Skipped where chromium, chromedriver or selenium is missing (Debian: `apt-get install chromium
chromium-driver`; `pip install -e '.[test]'` brings selenium)."""

from __future__ import annotations

import shutil

import pytest
from dashboard_synth import LaunchRun, TrainRun

from momarl.launch.dashboard import DashboardConfig, start_in_thread

webdriver = pytest.importorskip("selenium.webdriver", reason="selenium not installed (the test extra)")

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = shutil.which("chromedriver")
pytestmark = pytest.mark.skipif(not (CHROMIUM and CHROMEDRIVER), reason="chromium / chromedriver not installed")

WAIT_S = 20.0  # the page polls every second; every wait ends as soon as the condition holds


def start_browser(width: int = 1400, height: int = 1000):
    from selenium.webdriver.chrome.options import Options
    from selenium.webdriver.chrome.service import Service

    opts = Options()
    for a in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage",
              f"--window-size={width},{height}", "--disable-extensions", "--no-first-run"):
        opts.add_argument(a)
    opts.binary_location = CHROMIUM
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})  # the page's console: its JS errors
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    driver.set_page_load_timeout(30)
    driver.set_script_timeout(30)
    return driver


@pytest.fixture
def browser():
    driver = start_browser()
    try:
        yield driver
    finally:
        driver.quit()


def wait_for(driver, cond, what: str):
    from selenium.common.exceptions import StaleElementReferenceException, TimeoutException
    from selenium.webdriver.support.ui import WebDriverWait

    try:  # an element found just before a redraw is stale after it: poll again
        return WebDriverWait(driver, WAIT_S, poll_frequency=0.1,
                             ignored_exceptions=(StaleElementReferenceException,)).until(lambda d: cond(d))
    except TimeoutException:
        raise AssertionError(f"the page did not show {what} within {WAIT_S} s") from None


def css(driver, sel):
    return driver.find_elements("css selector", sel)


def curve_points(driver, chart: str, series: str) -> int:
    """Markers a person sees on one curve: drawn with a size, inside the chart's box (read in one script, so that
    a redraw of the page between queries cannot mix two states); the polyline's vertex count must agree."""
    got = driver.execute_script("""
        const svg = document.getElementById(arguments[0]), box = svg.getBoundingClientRect();
        const pts = [...svg.querySelectorAll(`circle.pt[data-series='${arguments[1]}']`)].filter(c => {
            const r = c.getBoundingClientRect();
            return r.width > 0 && r.left >= box.left - 1 && r.right <= box.right + 1 && r.top >= box.top - 1
                   && r.bottom <= box.bottom + 1 && getComputedStyle(c).visibility !== "hidden";
        });
        const lines = svg.querySelectorAll(`polyline.curve[data-series='${arguments[1]}']`);
        return [pts.length, lines.length, lines.length ? lines[0].getAttribute("points").trim().split(/\\s+/)
                .filter(x => x).length : -1, lines.length ? +lines[0].getAttribute("data-n") : -1];
    """, chart, series)
    n_pts, n_lines, vertices, data_n = got
    assert n_lines == 1 and vertices == n_pts == data_n, got
    return n_pts


def stable(check, tries: int = 10):
    """Run a block of reads and assertions again if the page redrew under it (the page redraws its SVG when new
    data comes, and an element found before a redraw is stale after it); the last attempt's error stands."""
    from selenium.common.exceptions import StaleElementReferenceException

    for attempt in range(tries):
        try:
            return check()
        except StaleElementReferenceException:
            if attempt == tries - 1:
                raise


def node(driver, i: int):
    found = css(driver, f"#graph g.node[data-agent='{i}']")
    return found[0] if found else None


def test_launched_run_grows_crash_and_lossy_link_as_seen_in_the_browser(tmp_path, browser):
    run = LaunchRun(tmp_path / "launch-N4", n=4, iterations=8, drop=0.2,
                    crashes=[{"agent": 2, "at_iteration": 3, "restart_after_s": 2.0}])
    run.ready()
    for t in (1, 2):
        run.full_iteration(t, dropped={(0, 1): 40 + t, (1, 0): 30})  # only the link 0 - 1 loses messages
    srv = start_in_thread(DashboardConfig(run_dirs=[run.dir], port=0))
    try:
        browser.get(srv.url)
        wait_for(browser, lambda d: len(css(d, "#graph g.node")) == 4, "4 agent nodes")
        wait_for(browser, lambda d: curve_points(d, "chart-j", "J1") == 2, "2 points on the J1 curve")

        def first_two():
            assert all(n.is_displayed() for n in css(browser, "#graph g.node"))
            assert len(css(browser, "#graph line.link")) == 4  # the ring's 4 edges
            for m in (1, 2, 3):
                assert curve_points(browser, "chart-j", f"J{m}") == 2
            assert curve_points(browser, "chart-g", "g") == 2
            # the lossy link is marked, the others are not
            lossy = [e.get_attribute("data-link") for e in css(browser, "#graph line.link.lossy")]
            assert lossy == ["0-1"]
            labels = {e.get_attribute("data-link"): e.text for e in css(browser, "#graph text.linklabel")}
            assert set(labels) == {"0>1", "1>0"} and all(v.endswith("%") for v in labels.values())
            # 0 -> 1: 41 + 42 of 2 * 804 / 2 messages lost
            assert labels["0>1"] == f"{round(100 * 83 / 804)}%"
            assert all(e.text.startswith("iteration 3") for e in css(browser, "#graph g.node text.state"))

        stable(first_two)

        # the run goes on: agent 2 is killed in iteration 3
        run.crash(2, 3)
        run.full_iteration(3, dropped={(0, 1): 50}, absent=(2,))
        wait_for(browser, lambda d: node(d, 2).get_attribute("data-state") == "crashed", "agent 2 crashed")
        wait_for(browser, lambda d: curve_points(d, "chart-j", "J1") == 3, "3 points on the J1 curve")

        def crashed():
            label = node(browser, 2).find_element("css selector", "text.state")
            assert label.is_displayed() and label.text == "crashed"
            assert [node(browser, i).get_attribute("data-state") for i in (0, 1, 3)] == ["running"] * 3
            assert curve_points(browser, "chart-g", "g") == 3
            assert len(css(browser, "#timeline .ev-crash")) == 1
            assert "agent 2 crashed" in browser.find_element("css selector", "#events").text
            row = css(browser, "#agents tr[data-agent='2'] td")
            assert row[1].text == "crashed" and row[3].text == "1"

        stable(crashed)

        # restarted: it sits out 3..4 and takes part again from 5
        run.restart(2, 4)
        run.skipped(2, 3, restored_from=2)
        run.env(4)
        for i in (0, 1, 3):
            run.report(i, 4)
        run.skipped(2, 4, restored_from=2)
        wait_for(browser, lambda d: node(d, 2).get_attribute("data-state") == "sitting_out", "agent 2 sitting out")

        def sitting_out():
            assert node(browser, 2).find_element("css selector", "text.state").text == "sitting out"
            assert "↻1" in node(browser, 2).text

        stable(sitting_out)
        for t in (5, 6):
            run.full_iteration(t)
        wait_for(browser, lambda d: curve_points(d, "chart-j", "J2") == 6, "6 points on the J2 curve")

        def running_again():
            assert curve_points(browser, "chart-g", "g") == 6
            assert node(browser, 2).get_attribute("data-state") == "running"
            assert len(css(browser, "#timeline .satout")) == 2

        stable(running_again)
    finally:
        srv.close()


def test_finished_train_run_and_switching_runs(tmp_path, browser):
    a = TrainRun(tmp_path / "runs" / "a", n=6, iterations=4, drop=0.1)
    for t in range(1, 5):
        a.iteration(t, dropped={(0, 1): 3, (1, 0): 1})
    a.finish()
    b = LaunchRun(tmp_path / "runs" / "b", n=3, iterations=5)
    b.ready()
    b.full_iteration(1)
    srv = start_in_thread(DashboardConfig(run_dirs=[tmp_path / "runs"], port=0))
    try:
        browser.get(srv.url)
        wait_for(browser, lambda d: len(css(d, "#graph g.node")) == 6, "6 agent nodes")

        def finished_run():
            assert [n.get_attribute("data-state") for n in css(browser, "#graph g.node")] == ["done"] * 6
            assert curve_points(browser, "chart-j", "J3") == 4
            assert "Final J (Monte Carlo to absorption" in browser.find_element("css selector", "#j-note").text
            buttons = css(browser, "#runs button")
            assert len(buttons) == 2 and "finished" in buttons[0].text
            buttons[1].click()

        stable(finished_run)
        wait_for(browser, lambda d: len(css(d, "#graph g.node")) == 3, "3 agent nodes of run b")
        assert curve_points(browser, "chart-j", "J1") == 1
        b.full_iteration(2)
        wait_for(browser, lambda d: curve_points(d, "chart-j", "J1") == 2, "run b's second point")
    finally:
        srv.close()


def page_errors(driver) -> list[str]:
    """The page's JS errors and failed loads so far (the console's SEVERE entries; the missing favicon aside)."""
    return [e["message"] for e in driver.get_log("browser")
            if e["level"] == "SEVERE" and "favicon.ico" not in e["message"]]


def test_a_finished_study_as_seen_in_the_browser(tmp_path, browser):
    """A tiny in-process study (two conditions, one seed, N = 3, T = 2) run by `momarl study`, then its folder in the
    dashboard: the study panel names the study and its baseline, lists every cell with its condition and state,
    shows the report's plots (comparison.png, curves.png) loaded; the cells are runs whose curves the run view
    draws; no JS error."""
    from momarl.launch.cli import main

    study = tmp_path / "s.toml"
    study.write_text('name = "tiny"\nbaseline = "fault-free"\nseeds = [0]\neval_episodes = 10\n'
                     "[base.env]\nn_agents = 3\n[base.params]\niterations = 2\nhorizon = 5\nactor_episodes = 2\n"
                     "critic_episodes = 2\nconsensus_rounds = 3\nk_lambda = 2\n"
                     '[[condition]]\nname = "fault-free"\n[[condition]]\nname = "drop-0.3"\n'
                     "faults = { links = { drop = 0.3 } }\n")
    out = tmp_path / "study"
    assert main(["study", str(study), "--out", str(out), "--no-progress", "--workers", "2"]) == 0
    srv = start_in_thread(DashboardConfig(run_dirs=[out], port=0))

    def rows(sel: str) -> list:  # the panel is redrawn on every poll: one script reads a whole drawing
        return browser.execute_script(
            "return [...document.querySelectorAll(arguments[0])].map(r => [...r.children].map(c => c.innerText))", sel)

    try:
        browser.get(srv.url)
        wait_for(browser, lambda d: d.find_element("id", "study-panel").is_displayed(), "the study panel")
        assert browser.find_element("id", "study-title").text == "Study tiny (baseline fault-free)"
        wait_for(browser, lambda d: sorted(rows("#study-cells tr")[1:]) == [
            ["drop-0.3-s0", "drop-0.3", "0", "train", "done", "2"],
            ["fault-free-s0", "fault-free", "0", "train", "done", "2"]], "both cells with condition and state")
        assert rows("#study-cells tr")[0] == ["cell", "condition", "seed", "engine", "state", "iterations"]
        assert "2 done" in browser.execute_script("return document.getElementById('study-note').innerText")
        # the report's plots, loaded (an image the server refused or the browser cannot decode has no width)
        wait_for(browser, lambda d: sorted(d.execute_script(
            "return [...document.querySelectorAll('#study-plots img')].filter(i => i.complete && i.naturalWidth > 0)"
            ".map(i => i.alt)")) == ["comparison.png", "curves.png"], "the study's two plots loaded")
        runs = browser.execute_script("return [...document.querySelectorAll('#runs button')].map(b => b.innerText)")
        assert sorted(b.split(" · ")[0] for b in runs) == ["drop-0.3-s0", "fault-free-s0"]
        wait_for(browser, lambda d: curve_points(d, "chart-j", "J1") == 2, "the selected cell's J curve")
        assert page_errors(browser) == []
    finally:
        srv.close()
