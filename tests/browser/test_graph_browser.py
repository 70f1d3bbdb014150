"""AlignmentGraphView in a real JupyterLab + Chromium: renders, a click reports the right image id and path to
Python, ctrl-click selection reaches Python, Python's selection and the tree toggle reach the page."""

from __future__ import annotations

import base64
import io

import numpy as np
import pytest
from harness import real_errors
from PIL import Image

from tests.test_widgets_graph import make_graph_project

pytestmark = [pytest.mark.browser, pytest.mark.slow]

CANVAS = ".ptl-graph canvas[data-frames]"


def node_page_xy(page, xy: np.ndarray, i: int) -> tuple[float, float]:
    """Page coordinates (CSS px) of node ``i`` through the renderer's own world -> screen transform."""
    return tuple(page.eval_on_selector(CANVAS, """(el, [x, y]) => {
        const [sx, sy] = el.ptlGraph.worldToScreen(x, y);
        const r = el.getBoundingClientRect();
        return [r.left + sx * r.width / el.width, r.top + sy * r.height / el.height];
    }""", [float(xy[i, 0]), float(xy[i, 1])]))


def canvas_pixels(page) -> np.ndarray:
    url = page.eval_on_selector(CANVAS, "el => el.toDataURL('image/png')")
    return np.asarray(Image.open(io.BytesIO(base64.b64decode(url.split(",", 1)[1]))).convert("RGB"))


def count_color(px: np.ndarray, rgb: tuple[int, int, int], tol: int = 40) -> int:
    return int((np.abs(px.astype(int) - rgb).max(axis=2) < tol).sum())


def test_graph_renders_click_reports_path_and_selection_syncs(lab, tmp_path):
    project = make_graph_project(tmp_path)
    nb = lab.show([
        "import numpy as np\nfrom ptl_widgets.graphview import AlignmentGraphView",
        f"view = AlignmentGraphView({str(project.root)!r}, node_size=14)\nview",
    ], wait_for=CANVAS, timeout_s=60)
    page = nb.page
    assert nb.wait_for("view.render_ms > 0", timeout_s=20)
    assert "8 images, 5 registered, 3 components" in page.inner_text(".ptl-graph")
    before = canvas_pixels(page)
    assert count_color(before, (255, 255, 255), 3) < before.shape[0] * before.shape[1]  # something drawn
    assert count_color(before, (255, 89, 13)) < 10  # no path highlighted yet (a rim pixel may come close)
    nb.screenshot("graph_initial", ".ptl-graph")

    xy = np.array(nb.eval("np.frombuffer(view.node_xy, np.float32).reshape(-1, 2).tolist()"))
    ids = nb.eval("np.frombuffer(view.node_ids, np.float64).astype(int).tolist()")
    i12 = ids.index(12)
    page.mouse.click(*node_page_xy(page, xy, i12))
    assert nb.wait_for("view.clicked == 12 and view.path == [12, 11, 10]", timeout_s=20)
    assert nb.eval("view.info['path_inliers']") == [120, 300]
    page.wait_for_selector(".ptl-graph .side img[alt='warped']", timeout=20_000)
    side = page.inner_text(".ptl-graph .side")
    assert "img12.png" in side and "12 -(120)-> 11 -(300)-> 10" in side
    page.wait_for_function(f"document.querySelector('{CANVAS}').dataset.frames > 1")
    after = canvas_pixels(page)
    assert count_color(after, (255, 89, 13)) > 50  # the path, in orange
    nb.screenshot("graph_clicked", ".ptl-graph")

    # ctrl-click two nodes: the selection reaches Python
    for image_id in (13, 16):
        page.keyboard.down("Control")
        page.mouse.click(*node_page_xy(page, xy, ids.index(image_id)))
        page.keyboard.up("Control")
    assert nb.wait_for("view.selected_ids.tolist() == [13, 16]", timeout_s=20)
    assert nb.eval("view.selected['image_id'].tolist()") == [13, 16]
    page.wait_for_selector(".ptl-graph[data-selected='2']", timeout=5000)

    # Python's selection reaches the page (magenta rings), the tree toggle too
    nb.execute("view.selected_ids = [10, 14, 15]")
    page.wait_for_selector(".ptl-graph[data-selected='3']", timeout=5000)
    page.wait_for_timeout(500)
    assert count_color(canvas_pixels(page), (255, 0, 217)) > 50
    page.click(".ptl-graph .bar button >> nth=0")
    assert nb.wait_for("view.tree_only", timeout_s=10)
    assert "show all verified edges" in page.inner_text(".ptl-graph .bar")
    nb.screenshot("graph_selected_tree", ".ptl-graph")

    # the colour menu re-colours from Python without moving anything
    frames_before = int(page.get_attribute(CANVAS, "data-frames"))
    page.select_option(".ptl-graph .bar select", "component")
    assert nb.wait_for("view.color_by == 'component' and view.value_range == [0.0, 2.0]", timeout_s=10)
    page.wait_for_function(f"document.querySelector('{CANVAS}').dataset.frames > {frames_before}")
    moved = nb.eval("np.frombuffer(view.node_xy, np.float32).reshape(-1, 2).tolist()")
    np.testing.assert_allclose(moved, xy)
    assert real_errors(nb.console_errors) == []
