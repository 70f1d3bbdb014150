"""The App in a real JupyterLab + Chromium: all four parts draw without console errors; a mouse brush on the
explorer's canvas selects the same photos in the grid, the graph's highlighted nodes and the scrubber's step
list (linked in the browser) and in Python; the player shows the real panorama of the step under its cursor and
moves the model to that session; the filter box selects; a tag added in the grid is on disk at once and shows
in the explorer's histograms; JupyterLab's dark theme re-colours the widgets (CSS and canvases)."""

from __future__ import annotations

import numpy as np
import pytest
from harness import brush, real_errors
from sample_data import make_app_project

from ptl_core.user_labels import read_user_labels

pytestmark = [pytest.mark.browser, pytest.mark.slow]

APP = ".ptl-app[data-rendered='1']"
DAY_TOD = ".ptl-app .ptl-scatter[data-x='day_of_year'][data-y='time_of_day']"


def ids_attr(page, selector: str, attr: str) -> list[int]:
    text = page.get_attribute(selector, attr) or ""
    return [int(float(v)) for v in text.split(",") if v]


def selected_tiles(page) -> list[int]:
    return sorted(int(float(v)) for v in page.eval_on_selector_all(
        ".ptl-app .ptl-labeltool .ptl-tile.ptl-selected", "els => els.map(e => e.dataset.id)"))


def rgb(css: str) -> tuple[int, int, int]:
    nums = [float(v) for v in css[css.index("(") + 1: css.index(")")].replace("/", ",").split(",")[:3]]
    return tuple(int(round(v)) for v in nums)


def luminance(c: tuple[int, int, int]) -> float:
    return (0.2126 * c[0] + 0.7152 * c[1] + 0.0722 * c[2]) / 255


def test_app_links_one_selection_plays_it_and_tags(lab, tmp_path):
    project = make_app_project(tmp_path / "p", n=32, model=True)
    labels = project.read("labels")
    catalog = project.read("catalog")
    nb = lab.show(["from ptl_widgets import App", f"app = App({str(project.root)!r})\napp"], wait_for=APP, timeout_s=90)
    page = nb.page
    for part in ("explorer", "labeltool", "graph", "scrub"):
        page.wait_for_selector(f".ptl-app .ptl-{part}", timeout=30_000)
    assert page.get_attribute(".ptl-app .ptl-explorer", "data-n") == "32"
    assert page.get_attribute(DAY_TOD, "data-drawn") == "32"
    page.wait_for_selector(".ptl-app .ptl-graph canvas[data-frames]", timeout=30_000)
    page.wait_for_selector(".ptl-app .ptl-scrub canvas[data-frames]", timeout=30_000)
    assert nb.wait_for("app.scrubber.webgl", timeout_s=30) in ("float32", "float16")
    assert page.get_attribute(".ptl-app .ptl-labeltool", "data-total") == "32"
    assert nb.wait_for("app.render_ms > 0", timeout_s=30)

    # a mouse brush on the explorer's canvas: day 45..185, hour 5.5..14.5
    brush(page, DAY_TOD, 45, 14.5, 185, 5.5)
    expected = sorted(labels.query("45 <= day_of_year <= 185 and 5.5 <= time_of_day <= 14.5")["image_id"])
    assert 0 < len(expected) < 32
    n = len(expected)
    # in the page: the grid shows and selects them, the graph highlights them, the scrubber lists them
    page.wait_for_selector(f".ptl-app .ptl-labeltool[data-selected='{n}'][data-total='{n}']", timeout=10_000)
    page.wait_for_selector(f".ptl-app .ptl-graph[data-highlighted='{n}']", timeout=10_000)
    page.wait_for_selector(f".ptl-app .ptl-scrub[data-selected='{n}']", timeout=10_000)
    assert selected_tiles(page) == expected
    assert ids_attr(page, ".ptl-app .ptl-graph", "data-selected-ids") == expected
    assert ids_attr(page, ".ptl-app .ptl-scrub .ptl-steps", "data-ids") == expected
    sessions = sorted(set(catalog.set_index("image_id").loc[expected, "session"]))
    assert page.get_attribute(".ptl-app .ptl-scrub", "data-steps") == str(len(sessions))
    # and in Python, every part holds the same ids
    got = nb.wait_for(f"all(len(w.selected_ids) == {n} for w in app.parts) and "
                      "[w.selected_ids.tolist() for w in app.parts]", timeout_s=20)
    assert all(ids == expected for ids in got)
    nb.screenshot("app_brushed", ".ptl-app")

    # the player: the step under the cursor shows its real panorama, the model moves to that session
    page.click(".ptl-app .ptl-scrub .ptl-next-step")
    second = sessions[1 % len(sessions)]
    page.wait_for_selector(f".ptl-app .ptl-scrub img.ptl-player-frame[data-loaded='{second}']", timeout=20_000)
    assert nb.wait_for(f"app.scrubber.cursor_session == {second}", timeout_s=20)
    t_session = catalog[catalog["session"] == second]["time"].min().value / 1e6
    assert abs(nb.eval("app.scrubber.time_ms") - t_session) < 1
    # smoothing re-renders the frame from the kernel (Gaussian over the steps)
    page.select_option(".ptl-app .ptl-scrub .ptl-smooth", "1")
    assert nb.wait_for("app.scrubber.smooth == 1.0", timeout_s=10)
    page.wait_for_function("() => document.querySelector('.ptl-app .ptl-scrub figcaption')"
                           " && [...document.querySelectorAll('.ptl-app .ptl-scrub figcaption')]"
                           ".some(e => e.textContent.includes('smoothed'))", timeout=20_000)
    # removing a step in the scrubber's list drops its images from the one selection
    first_ids = ids_attr(page, ".ptl-app .ptl-scrub .ptl-step >> nth=0", "data-ids")
    page.click(".ptl-app .ptl-scrub .ptl-step >> nth=0 >> .ptl-step-remove")
    left = sorted(set(expected) - set(first_ids))
    assert nb.wait_for(f"app.explorer.selected_ids.tolist() == {left} and app.labels.selected_ids.tolist()"
                       f" == {left}", timeout_s=20)
    page.wait_for_selector(f".ptl-app .ptl-explorer[data-selected='{len(left)}']", timeout=10_000)

    # the filter box (the safe filter language, evaluated by the kernel) sets the selection everywhere
    page.fill(".ptl-app .ptl-where", "cloud_cover >= 50 and is_primary")
    page.press(".ptl-app .ptl-where", "Enter")
    cloudy = sorted(labels.merge(catalog[["image_id", "is_primary"]])
                    .query("cloud_cover >= 50 and is_primary")["image_id"])
    page.wait_for_selector(f".ptl-app .ptl-graph[data-highlighted='{len(cloudy)}']", timeout=15_000)
    assert ids_attr(page, ".ptl-app .ptl-graph", "data-selected-ids") == cloudy
    page.wait_for_selector(f".ptl-app .ptl-labeltool[data-total='{len(cloudy)}']", timeout=10_000)
    page.fill(".ptl-app .ptl-where", "no_such_column > 1")
    page.press(".ptl-app .ptl-where", "Enter")
    page.wait_for_selector(".ptl-app[data-where-status^='error']", timeout=10_000)
    assert nb.eval("app.explorer.selected_ids.tolist()") == cloudy  # a bad filter leaves the selection

    # a tag added in the grid: on disk at once, and a histogram of it in the explorer
    page.fill(".ptl-app .ptl-labeltool .ptl-tag-input", "fog")
    page.click(".ptl-app .ptl-labeltool .ptl-add")
    page.wait_for_selector(".ptl-app .ptl-labeltool[data-status^='saved']", timeout=15_000)
    saved = read_user_labels(project)
    assert sorted(saved.loc[saved["tags"].str.contains("fog"), "image_id"]) == cloudy
    hist = ".ptl-app .ptl-hist[data-column='tag_fog']"
    page.wait_for_selector(hist, timeout=15_000)
    assert page.get_attribute(hist, "data-drawn") == "32"
    nb.screenshot("app_tagged", ".ptl-app")
    assert real_errors(nb.console_errors) == []


def test_widgets_follow_jupyterlab_dark_theme(lab, tmp_path):
    project = make_app_project(tmp_path / "p", n=16)
    nb = lab.open_notebook(["from ptl_widgets import App", f"app = App({str(project.root)!r})\napp"])
    nb.run_all()
    page = nb.page
    page.wait_for_selector(APP, timeout=90_000)
    page.wait_for_selector(".ptl-app .ptl-graph canvas[data-frames]", timeout=30_000)

    def colours():
        return page.evaluate("""() => {
          const q = (s) => document.querySelector(s);
          const cs = (s) => getComputedStyle(q(s));
          const scatter = q('.ptl-app .ptl-scatter canvas.ptl-base');
          const px = scatter.getContext('2d').getImageData(2, 2, 1, 1).data;
          const g = q('.ptl-app .ptl-graph canvas');
          const gl = g.getContext('webgl2');
          const gp = new Uint8Array(4);
          gl.readPixels(2, 2, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, gp);
          return { app_bg: cs('.ptl-app').backgroundColor, app_fg: cs('.ptl-app').color,
                   tile_fg: cs('.ptl-app .ptl-tile .ptl-cap').color,
                   panel_bg: cs('.ptl-app .ptl-panel').backgroundColor,
                   lab_bg: getComputedStyle(document.body).getPropertyValue('--jp-layout-color0').trim(),
                   scatter: [px[0], px[1], px[2]], graph: [gp[0], gp[1], gp[2]] };
        }""")

    light = colours()
    assert luminance(rgb(light["app_bg"])) > 0.8 and luminance(rgb(light["app_fg"])) < 0.3
    assert min(light["scatter"]) > 200 and min(light["graph"]) > 200
    page.evaluate("window.jupyterapp.commands.execute('apputils:change-theme', {theme: 'JupyterLab Dark'})")
    try:
        page.wait_for_function("document.body.dataset.jpThemeLight === 'false'", timeout=30_000)
        # the canvases redraw once the theme's stylesheet is in: wait for the explorer's background to darken
        page.wait_for_function("""() => {
          const c = document.querySelector('.ptl-app .ptl-scatter canvas.ptl-base');
          return c.getContext('2d').getImageData(2, 2, 1, 1).data[0] < 100;
        }""", timeout=15_000)
        page.wait_for_timeout(500)  # the graph's next animation frame
        dark = colours()
        assert luminance(rgb(dark["app_bg"])) < 0.25, dark
        assert luminance(rgb(dark["app_fg"])) > 0.6 and luminance(rgb(dark["tile_fg"])) > 0.5, dark
        assert luminance(rgb(dark["panel_bg"])) < 0.25, dark
        assert rgb(dark["app_bg"]) != rgb(light["app_bg"])
        assert max(dark["scatter"]) < 100 and max(dark["graph"]) < 100, dark
        nb.screenshot("app_dark", ".ptl-app")
    finally:  # the lab is shared by the tests that follow: give it back in its light theme
        page.evaluate("window.jupyterapp.commands.execute('apputils:change-theme', {theme: 'JupyterLab Light'})")
        page.wait_for_function("document.body.dataset.jpThemeLight === 'true'", timeout=30_000)
    assert real_errors(nb.console_errors) == []
    assert np.isfinite(nb.eval("app.render_ms"))
