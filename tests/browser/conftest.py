"""Fixtures of the browser tests (the machinery is in harness.py).

``jupyter_lab`` (session)
    A ``LabServer``: JupyterLab started on a free localhost port with a temporary HOME, settings, runtime and
    notebook folder (news and update checks off), the kernel's PYTHONPATH holding this checkout.
``browser`` (session)
    A Playwright persistent Chromium context (/usr/bin/chromium, headless, SwiftShader WebGL).
``lab`` (function)
    A ``LabSession``: ``lab.open_notebook(cells)`` writes a notebook, opens it in a new page and returns a
    ``NotebookPage`` with ``run_all()``, ``run_cell(i, wait_for=selector)``, ``execute(code)`` / ``eval(expr)``
    / ``wait_for(expr)`` in the notebook's own kernel, ``screenshot(name)`` and ``console_errors``. Pages
    are closed and kernels shut down after each test. Set PTL_KEEP_SCREENSHOTS=DIR to keep the PNGs.
"""

from __future__ import annotations

import os
import shutil
from pathlib import Path

import pytest
from harness import (
    CHROMIUM,
    CHROMIUM_ARGS,
    LabSession,
    real_errors,  # noqa: F401  (kept importable from conftest for older tests)
    require_browser_stack,
    start_lab,
    stop_lab,
)


@pytest.fixture(scope="session")
def jupyter_lab(tmp_path_factory):
    require_browser_stack()
    server = start_lab(tmp_path_factory.mktemp("lab"))
    yield server
    stop_lab(server)


@pytest.fixture(scope="session")
def browser(tmp_path_factory):
    require_browser_stack()
    from playwright.sync_api import sync_playwright

    with sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(
            str(tmp_path_factory.mktemp("chromium-profile")), executable_path=str(CHROMIUM),
            headless=True, args=CHROMIUM_ARGS, viewport={"width": 1400, "height": 1000})
        yield ctx
        ctx.close()


@pytest.fixture()
def lab(jupyter_lab, browser, tmp_path):
    """A LabSession for one test; screenshots go to the test's tmp_path."""
    session = LabSession(jupyter_lab, browser, tmp_path)
    yield session
    session.close()
    if os.environ.get("PTL_KEEP_SCREENSHOTS"):
        keep = Path(os.environ["PTL_KEEP_SCREENSHOTS"])
        keep.mkdir(parents=True, exist_ok=True)
        for png in tmp_path.glob("*.png"):
            shutil.copy(png, keep / png.name)
