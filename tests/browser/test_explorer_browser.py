"""SampleExplorer in a real JupyterLab + Chromium: renders every point, brushing reaches Python exactly,
Python's selection reaches the page, hovering loads a cached thumbnail, no console errors."""

from __future__ import annotations

import json

import numpy as np
import pytest
from harness import brush, panel_point, real_errors
from sample_data import make_project

pytestmark = [pytest.mark.browser, pytest.mark.slow]

ROOT = ".ptl-explorer[data-rendered='1']"


def test_explorer_renders_brushes_and_syncs(lab, tmp_path):
    project = make_project(tmp_path / "p", n=60)
    _, labels = project.read("catalog"), project.read("labels")
    nb = lab.show([
        "from ptl_widgets import SampleExplorer",
        f"ex = SampleExplorer({str(project.root)!r}, color_by='cloud_cover')\nex",
    ], wait_for=ROOT, timeout_s=60)
    page = nb.page
    root = page.locator(ROOT)
    assert root.get_attribute("data-n") == "60"
    scatters = page.locator(".ptl-explorer .ptl-scatter")
    assert scatters.count() == 3
    for k in range(3):
        assert scatters.nth(k).get_attribute("data-drawn") == "60"
    hists = page.locator(".ptl-explorer .ptl-hist")
    assert hists.count() >= 3
    assert hists.first.get_attribute("data-drawn") == "60"

    # brush day 45..185, hour 5.5..14.5 (grid values are multiples of 10 days and whole hours)
    sel = ".ptl-scatter[data-x='day_of_year'][data-y='time_of_day']"
    brush(page, sel, 45, 14.5, 185, 5.5)
    expected = sorted(labels.query("45 <= day_of_year <= 185 and 5.5 <= time_of_day <= 14.5")["image_id"])
    assert 0 < len(expected) < 60
    got = nb.wait_for(f"len(ex.selected_ids) == {len(expected)} and ex.selected_ids.tolist()", timeout_s=20)
    assert got == expected
    assert nb.eval("sorted(ex.selected['image_id'].tolist())") == expected
    assert root.get_attribute("data-selected") == str(len(expected))

    # shift-brush adds a second box in the sun view
    sel_sun = ".ptl-scatter[data-x='sun_azimuth'][data-y='sun_altitude']"
    brush(page, sel_sun, 300, 70, 370, -70, modifier="Shift")
    more = sorted(set(expected) | set(labels.query("sun_azimuth >= 300")["image_id"]))
    got = nb.wait_for(f"len(ex.selected_ids) == {len(more)} and ex.selected_ids.tolist()", timeout_s=20)
    assert got == more
    page.wait_for_selector(f".ptl-explorer[data-selected='{len(more)}']", timeout=5000)
    nb.screenshot("explorer_brushed", ".ptl-explorer")

    # selection set from Python shows in the page
    n_cloudy = int((labels["cloud_cover"] >= 50).sum())
    nb.execute("ex.select('cloud_cover >= 50')")
    page.wait_for_selector(f".ptl-explorer[data-selected='{n_cloudy}']", timeout=10_000)

    # hovering a point shows its labels and its thumbnail, cached in PROJECT/thumbnails
    nb.execute("ex.clear()")
    page.wait_for_selector(".ptl-explorer[data-selected='0']", timeout=10_000)
    row = labels.iloc[7]
    hx, hy = panel_point(page, sel, row["day_of_year"], row["time_of_day"])
    page.mouse.move(hx, hy)
    page.wait_for_selector(".ptl-tooltip img[data-loaded='1']", timeout=20_000)
    hovered = int(float(root.get_attribute("data-hover")))
    hovered_row = labels.set_index("image_id").loc[hovered]
    assert (hovered_row["day_of_year"], hovered_row["time_of_day"]) == (row["day_of_year"], row["time_of_day"])
    assert (project.thumbnails_dir / "images_256" / f"{hovered}.jpg").exists()
    assert "cloud_cover" in page.locator(".ptl-tooltip").inner_text()
    nb.screenshot("explorer_hover", ".ptl-explorer")
    assert real_errors(nb.console_errors) == []


def in_polygon(x: float, y: float, poly: list[tuple[float, float]]) -> bool:
    inside = False
    for (xi, yi), (xj, yj) in zip(poly, poly[-1:] + poly[:-1], strict=True):
        if (yi > y) != (yj > y) and x < (xj - xi) * (y - yi) / (yj - yi) + xi:
            inside = not inside
    return inside


def test_lasso_and_histogram_brush(lab, tmp_path):
    project = make_project(tmp_path / "p", n=80, n_images=0)
    labels = project.read("labels")
    nb = lab.show([
        "from ptl_widgets import SampleExplorer",
        f"ex = SampleExplorer({str(project.root)!r}, color_by='registered')\nex",
    ], wait_for=ROOT, timeout_s=60)
    page = nb.page
    sel = ".ptl-scatter[data-x='day_of_year'][data-y='time_of_day']"

    # an L-shaped lasso (edges half-way between grid values) selects exactly the points inside the L
    poly = [(25, 2.5), (255, 2.5), (255, 9.5), (105, 9.5), (105, 20.5), (25, 20.5)]
    page.locator(".ptl-mode").select_option("lasso")
    pts = [panel_point(page, sel, x, y) for x, y in poly]
    page.mouse.move(*pts[0])
    page.mouse.down()
    for a, b in zip(pts, pts[1:] + pts[:1], strict=True):
        for t in np.linspace(0, 1, 6)[1:]:
            page.mouse.move(a[0] + t * (b[0] - a[0]), a[1] + t * (b[1] - a[1]))
    page.mouse.up()
    expected = sorted(int(r.image_id) for r in labels.itertuples() if in_polygon(r.day_of_year, r.time_of_day, poly))
    box = labels.query("25 <= day_of_year <= 255 and 2.5 <= time_of_day <= 20.5")
    assert 0 < len(expected) < len(box)  # the L is not its bounding box
    got = nb.wait_for(f"len(ex.selected_ids) == {len(expected)} and ex.selected_ids.tolist()", timeout_s=20)
    assert got == expected
    nb.screenshot("explorer_lasso", ".ptl-explorer")

    # dragging across the first bins of the cloud-cover histogram selects the samples in those bins
    hist = page.locator(".ptl-hist[data-column='cloud_cover']")
    plot = json.loads(hist.get_attribute("data-plot"))
    hb = hist.bounding_box()
    edges = np.asarray(plot["edges"])
    k1 = 6  # bins 0..6
    x_of = lambda k: hb["x"] + plot["x"] + (k + 0.5) / plot["nbins"] * plot["w"]  # noqa: E731
    y = hb["y"] + plot["y"] + plot["h"] / 2
    page.mouse.move(x_of(0), y)
    page.mouse.down()
    page.mouse.move(x_of(k1), y, steps=4)
    page.mouse.up()
    step = (edges[-1] - edges[0]) / plot["nbins"]
    bins = np.minimum(plot["nbins"] - 1, np.floor((labels["cloud_cover"] - edges[0]) / step))
    expected = sorted(labels.loc[bins <= k1, "image_id"].tolist())
    got = nb.wait_for(f"len(ex.selected_ids) == {len(expected)} and ex.selected_ids.tolist()", timeout_s=20)
    assert got == expected
    # the clear button clears
    page.locator(".ptl-clear").click()
    nb.wait_for("len(ex.selected_ids) == 0", timeout_s=20)
    assert real_errors(nb.console_errors) == []
