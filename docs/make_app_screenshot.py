"""Take the README's picture of the App: a real JupyterLab in headless Chromium, the App on a finished project,
a brush in the explorer (the same photos then selected in the grid, the graph and the player), a step of the
player showing its real panorama next to the model's render.

    PYTHONPATH=. python3 docs/make_app_screenshot.py demo/project [--out docs/img/app.png] [--theme dark]

Needs /usr/bin/chromium, playwright and the built widgets (npm run build), as the browser tests do.
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "browser"))

from harness import CHROMIUM, CHROMIUM_ARGS, LabSession, real_errors, start_lab, stop_lab  # noqa: E402

APP = ".ptl-app[data-rendered='1']"


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("project", type=Path)
    ap.add_argument("--out", type=Path, default=REPO / "docs" / "img" / "app.png")
    ap.add_argument("--theme", choices=("light", "dark"), default="light")
    ap.add_argument("--where", default="12 <= time_of_day <= 17",
                    help="what to select before the picture (the filter box's language)")
    args = ap.parse_args(argv)
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory(prefix="ptl-shot-") as tmp:
        server = start_lab(Path(tmp) / "lab")
        try:
            with sync_playwright() as p:
                browser = p.chromium.launch_persistent_context(
                    str(Path(tmp) / "profile"), executable_path=str(CHROMIUM), headless=True, args=CHROMIUM_ARGS,
                    viewport={"width": 1480, "height": 2000})
                lab = LabSession(server, browser, Path(tmp))
                nb = lab.open_notebook(["from ptl_widgets import App",
                                        f"app = App({str(args.project.resolve())!r})\napp"], name="app.ipynb")
                page = nb.page
                page.evaluate("window.jupyterapp.shell.collapseLeft()")
                if args.theme == "dark":
                    page.evaluate("window.jupyterapp.commands.execute('apputils:change-theme', "
                                  "{theme: 'JupyterLab Dark'})")
                nb.run_all(timeout_s=300)
                page.wait_for_selector(APP, timeout=300_000)
                page.wait_for_selector(".ptl-app .ptl-graph canvas[data-frames]", timeout=60_000)
                # hide the code cells: the picture is of the App
                page.add_style_tag(content=".jp-Cell-inputWrapper, .jp-OutputPrompt, .jp-InputPrompt"
                                           " { display: none !important; }")
                page.fill(".ptl-app .ptl-where", args.where)
                page.press(".ptl-app .ptl-where", "Enter")
                page.wait_for_function("() => Number(document.querySelector('.ptl-app .ptl-scrub')"
                                       ".dataset.steps) > 1", timeout=60_000)
                page.click(".ptl-app .ptl-scrub .ptl-next-step")
                page.wait_for_selector(".ptl-app .ptl-scrub img.ptl-player-frame[data-loaded]", timeout=60_000)
                page.wait_for_timeout(3000)  # the graph's and the model's next frames
                args.out.parent.mkdir(parents=True, exist_ok=True)
                page.locator(".ptl-app").screenshot(path=str(args.out))
                errors = real_errors(nb.console_errors)
                lab.close()
                browser.close()
        finally:
            stop_lab(server)
    print(f"wrote {args.out}" + (f" (console errors: {errors})" if errors else ""))
    return 1 if errors else 0


if __name__ == "__main__":
    sys.exit(main())
