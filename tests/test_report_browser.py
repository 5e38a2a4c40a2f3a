"""The HTML report opens in headless Chromium with all its images and no console errors."""

from __future__ import annotations

import os
import shutil

import pytest

CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")


@pytest.fixture(scope="module")
def report_dir(tmp_path_factory):
    from scape_sim.runner import run_scenario
    from scape_sim.scenario import load_scenario

    d = tmp_path_factory.mktemp("report")
    scn = d / "s.toml"
    scn.write_text("name = 'browser <check> & \"quotes\"'\ndescription = '<script>window.__pwned = 1</script>'\n"
                   "[subjects]\nposes = 2\nbodies = 2\n[report]\nrenders = 2\nimage_width = 80\n"
                   "image_height = 120\nspp = 2\n")
    run_scenario(load_scenario(scn), d / "run")
    return d / "run"


def test_report_loads_in_headless_chromium_with_images_and_no_errors(report_dir):
    if CHROMIUM is None or not _has_playwright():
        if os.environ.get("CI"):
            pytest.fail("CI must have Debian's chromium and playwright (scripts/install.sh --test installs them)")
        pytest.skip("chromium or playwright not installed (scripts/install.sh --test installs them)")
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=CHROMIUM, args=[
            "--no-sandbox", "--disable-gpu", "--disable-quic", "--no-first-run", "--disable-background-networking",
            "--disable-component-update", "--disable-sync"])
        page = browser.new_page()
        problems: list[str] = []
        page.on("console", lambda m: problems.append(f"console {m.type}: {m.text}") if m.type in ("error", "warning") else None)
        page.on("pageerror", lambda e: problems.append(f"page error: {e}"))
        page.on("requestfailed", lambda r: problems.append(f"request failed: {r.url}"))
        page.goto((report_dir / "report.html").as_uri())
        page.wait_for_load_state("load")
        images = page.evaluate("[...document.images].map(i => [i.getAttribute('src'), i.complete && i.naturalWidth > 0])")
        pwned = page.evaluate("window.__pwned === 1")
        title = page.title()
        browser.close()
    assert images and all(ok for _, ok in images), images
    assert not problems, problems
    assert not pwned  # strings from the scenario are escaped, never run
    assert "browser <check>" in title


def _has_playwright() -> bool:
    try:
        import playwright  # noqa: F401
    except ImportError:
        return False
    return True
