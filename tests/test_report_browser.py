"""The report in a real headless Chromium (Debian's chromium, driven by Playwright for Python): it
loads offline with no console errors, shows the metrics table and every figure, and the slider
moves the step-through view.

Needs /usr/bin/chromium; CI installs it (.ci/run). Skipped, with the reason, where it is missing.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest
from test_plots import small_run
from test_report import CONFIG, VALIDATION, metrics_for

from comparisons.report import write_report

pytestmark = pytest.mark.browser

CHROMIUM = Path("/usr/bin/chromium")
ARGS = ["--headless", "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run",
        "--disable-background-networking", "--disable-component-update", "--disable-sync"]


@pytest.fixture(scope="module")
def page_and_log(tmp_path_factory):
    sync_api = pytest.importorskip("playwright.sync_api",
                                   reason="playwright for Python is not installed")
    if not CHROMIUM.exists():
        pytest.skip(f"Debian chromium not found at {CHROMIUM} (CI installs it with .ci/run)")
    log, traces = small_run()
    out = tmp_path_factory.mktemp("browser")
    report = write_report(out, log, traces, metrics_for(traces), CONFIG, validation=VALIDATION)
    # Opened from a folder of its own: nothing beside it to load by accident.
    alone = tmp_path_factory.mktemp("alone") / "report.html"
    shutil.copy(report, alone)
    problems: list[str] = []
    requests: list[str] = []
    with sync_api.sync_playwright() as pw:
        browser = pw.chromium.launch(executable_path=str(CHROMIUM), args=ARGS)
        try:
            context = browser.new_context(offline=True, viewport={"width": 1200, "height": 900})
            page = context.new_page()
            page.on("console", lambda m: problems.append(f"console {m.type}: {m.text}")
                    if m.type in ("error", "warning") else None)
            page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
            page.on("requestfailed", lambda r: problems.append(f"request failed: {r.url}"))
            page.on("request", lambda r: requests.append(r.url))
            page.goto(alone.as_uri(), wait_until="load")
            yield page, log, traces, problems, requests
        finally:
            browser.close()


def test_page_loads_offline_without_errors(page_and_log):
    _, _, _, problems, requests = page_and_log
    assert problems == []
    # The page itself and data: URIs only; nothing fetched from anywhere else.
    assert all(u.startswith(("file:", "data:")) for u in requests), requests


def test_table_and_figures_are_shown(page_and_log):
    page, _, traces, _, _ = page_and_log
    table = page.locator("#metrics-table")
    assert table.is_visible()
    names = table.locator("thead th[scope=col]").all_text_contents()
    assert [n.strip() for n in names] == list(traces)
    metrics = [m.strip() for m in table.locator("tbody th").all_text_contents()]
    assert "ATE [mm]" in metrics and "ms / step" in metrics
    row = table.locator("tbody tr", has_text="ATE online [mm]").locator("td")
    assert row.all_text_contents() == ["12.5", "13.5"]
    imgs = page.locator("#figures img")
    assert imgs.count() == 7
    for i in range(imgs.count()):
        img = imgs.nth(i)
        img.scroll_into_view_if_needed()
        assert img.evaluate("el => el.complete && el.naturalWidth > 100 && el.naturalHeight > 100")
        assert img.bounding_box()["width"] > 200
    assert page.locator("#validation-status").text_content() == "passed"


def _canvas(page) -> str:
    return page.evaluate("document.getElementById('step-canvas').toDataURL()")


def test_slider_moves_the_step_view(page_and_log):
    page, log, traces, problems, _ = page_and_log
    label = page.locator("#step-label")
    slider = page.locator("#step-slider")
    slider.scroll_into_view_if_needed()
    assert label.text_content().startswith(f"step 0 of {log.num_steps - 1}")
    n_first = len(traces["fastslam"].maps[0].landmarks)
    legend = page.locator("#step-legend").text_content()
    assert f"fastslam + particles ({n_first} landmarks)" in legend
    before = _canvas(page)
    slider.focus()
    for _ in range(5):
        page.keyboard.press("ArrowRight")
    assert label.text_content().startswith("step 5 of")
    after = _canvas(page)
    assert after != before
    page.keyboard.press("End")
    assert label.text_content().startswith(f"step {log.num_steps - 1} of")
    n_last = len(traces["fastslam"].maps[-1].landmarks)
    assert f"({n_last} landmarks)" in page.locator("#step-legend").text_content()
    end = _canvas(page)
    assert end not in (before, after)
    # Hiding an estimator changes the drawing too.
    page.locator("#step-legend input").nth(1).uncheck()
    assert _canvas(page) != end
    page.locator("#step-legend input").nth(1).check()
    assert _canvas(page) == end
    assert problems == []
