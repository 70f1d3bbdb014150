"""`ptl app` serves the App with a real Voila server: the page loads, draws all four parts, and a mouse brush on
the explorer's canvas selects the same photos in the grid (linked in the browser) and in the page's kernel."""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import time
from urllib.parse import urlparse

import pytest
from harness import REPO, brush, free_port, real_errors, require_browser_stack
from sample_data import make_app_project

pytestmark = [pytest.mark.browser, pytest.mark.slow]

APP = ".ptl-app[data-rendered='1']"
DAY_TOD = ".ptl-app .ptl-scatter[data-x='day_of_year'][data-y='time_of_day']"


def wait_port(port: int, proc: subprocess.Popen, log, timeout_s: float = 120) -> None:
    deadline = time.time() + timeout_s
    while time.time() < deadline:
        if proc.poll() is not None:
            raise RuntimeError(f"ptl app exited with {proc.returncode}:\n{log.read_text()[-3000:]}")
        try:
            socket.create_connection(("127.0.0.1", port), 1).close()
            return
        except OSError:
            time.sleep(0.3)
    raise RuntimeError(f"ptl app did not listen on {port} within {timeout_s} s:\n{log.read_text()[-3000:]}")


@pytest.fixture()
def served(tmp_path):
    require_browser_stack()
    pytest.importorskip("voila", reason="Voila is not installed (pip install voila)")
    project = make_app_project(tmp_path / "p", n=40)
    port = free_port()
    home = tmp_path / "home"
    home.mkdir()
    env = dict(os.environ, HOME=str(home), JUPYTER_CONFIG_DIR=str(home / ".jupyter"),
               JUPYTER_RUNTIME_DIR=str(home / "runtime"), IPYTHONDIR=str(home / ".ipython"),
               PYTHONPATH=os.pathsep.join([str(REPO), *filter(None, [os.environ.get("PYTHONPATH")])]))
    log = tmp_path / "voila.log"
    proc = subprocess.Popen([sys.executable, "-m", "ptl_core.cli", "app", str(project.root), "--port", str(port),
                             "--no-browser"], env=env, cwd=tmp_path, stdout=open(log, "wb"), stderr=subprocess.STDOUT)
    try:
        wait_port(port, proc, log)
        yield project, f"http://127.0.0.1:{port}/", log
    finally:
        proc.terminate()  # ptl app takes its Voila server down with it
        try:
            proc.wait(20)
        except subprocess.TimeoutExpired:
            proc.kill()


def test_ptl_app_serves_the_linked_app(served, browser):
    project, url, log = served
    labels = project.read("labels")
    page = browser.new_page()
    errors: list[str] = []
    failed: list[str] = []
    page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
    page.on("pageerror", lambda e: errors.append(f"page error: {e}"))
    page.on("requestfailed", lambda r: failed.append(r.url))
    try:
        page.goto(url, timeout=180_000)
        page.wait_for_selector(APP, timeout=180_000)
        for part in ("explorer", "labeltool", "graph", "scrub"):
            page.wait_for_selector(f".ptl-app .ptl-{part}", timeout=30_000)
        assert page.get_attribute(DAY_TOD, "data-drawn") == "40"
        page.wait_for_selector(".ptl-app .ptl-graph canvas[data-frames]", timeout=30_000)
        page.wait_for_selector(".ptl-app .ptl-labeltool .ptl-tile img[data-loaded]", timeout=30_000)
        # no model in this project: the scrubber says how to train one and keeps the player
        assert "no time-splatting model" in page.inner_text(".ptl-app .ptl-scrub .ptl-model-status")
        assert page.locator(".jp-OutputArea-output pre").count() == 0  # no traceback in the page

        brush(page, DAY_TOD, 45, 14.5, 185, 5.5)
        expected = sorted(labels.query("45 <= day_of_year <= 185 and 5.5 <= time_of_day <= 14.5")["image_id"])
        n = len(expected)
        assert 0 < n < 40
        page.wait_for_selector(f".ptl-app .ptl-labeltool[data-selected='{n}'][data-total='{n}']", timeout=15_000)
        tiles = sorted(int(float(v)) for v in page.eval_on_selector_all(
            ".ptl-app .ptl-labeltool .ptl-tile.ptl-selected", "els => els.map(e => e.dataset.id)"))
        assert tiles == expected
        page.wait_for_selector(f".ptl-app .ptl-graph[data-highlighted='{n}']", timeout=15_000)
        page.wait_for_selector(".ptl-app .ptl-scrub[data-steps]:not([data-steps='0'])", timeout=15_000)
        # the page's kernel hears of it: the filter box's count follows the one selection
        page.wait_for_selector(f".ptl-app[data-selected='{n}']", timeout=15_000)
        page.screenshot(path=str(log.parent / "voila_brushed.png"), full_page=True)
    finally:
        page.close()
    # Voila's page asks a few outside hosts for fonts and such, which this offline machine cannot reach;
    # every local request (the widgets' bundles, the kernel) must have worked
    local = [u for u in failed if urlparse(u).hostname in ("127.0.0.1", "localhost")]
    assert local == [], local
    outside = [e for e in real_errors(errors) if "net::ERR_NAME_NOT_RESOLVED" not in e]
    assert outside == [], outside
