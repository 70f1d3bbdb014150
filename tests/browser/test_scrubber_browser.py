"""SplatScrubber in a real JupyterLab + Chromium (SwiftShader WebGL2): the WebGL render of a small model matches
the Python (torch) render pixel for pixel within a small tolerance, the browser's sun matches pvlib, moving a
slider changes the canvas and reaches Python, side by side shows three views, no console errors."""

from __future__ import annotations

import numpy as np
import pytest
from harness import real_errors
from PIL import Image

pytestmark = [pytest.mark.browser, pytest.mark.slow]

CANVAS = ".ptl-scrub canvas[data-frames]"

SETUP = """
import numpy as np
from tests.test_widgets_scrubber import random_model
from ptl_widgets.scrubber import SplatScrubber, sun_at
model = random_model(n_refl=400, n_shade=200, height=48, width=64, seed=3)
s = SplatScrubber(model, long_side=96, lat=46.52, lon=6.63, utc_offset_min=60,
                  time_range=("2024-01-01", "2024-12-31"), view="image", zoom=3)
s
"""


def canvas_rgb(page) -> np.ndarray:
    """The canvas pixels read back from WebGL (top row first), as (H, W, 3) uint8."""
    info = page.eval_on_selector(CANVAS, "el => [el.width, el.height, el.ptlScrubber.readPixels()]")
    w, h, px = info
    return np.array(px, np.uint8).reshape(h, w, 4)[..., :3]


def wait_frames_after(page, n: int, errors: list[str]) -> None:
    try:
        page.wait_for_function(f"document.querySelector('{CANVAS}').dataset.frames > {n}", timeout=20_000)
    except Exception as exc:
        raise AssertionError(f"no new frame after {n}; console: {errors}") from exc


def frames(page) -> int:
    return int(page.get_attribute(CANVAS, "data-frames"))


def open_scrubber(lab, setup: str):
    """The notebook of ``setup`` run, its scrubber's canvas in the page: (notebook, page, WebGL precision)."""
    nb = lab.open_notebook([setup])
    nb.run_all()
    nb.page.wait_for_selector(CANVAS, timeout=60_000)
    assert nb.cell_errors() == []
    return nb, nb.page, nb.wait_for("s.webgl", timeout_s=20)


def test_webgl_render_matches_python_and_sliders_work(lab, tmp_path):
    nb, page, precision = open_scrubber(lab, SETUP)
    assert precision in ("float32", "float16"), precision

    # The browser computed the sun for the start moment: it matches pvlib.
    nb.wait_for("abs(s.sun_azimuth - 180.0) > 1e-9", timeout_s=20)
    az, alt, paz, palt = nb.eval("[s.sun_azimuth, s.sun_altitude, *sun_at("
                                 "__import__('pandas').Timestamp(s.time_ms, unit='ms', tz='UTC'), 46.52, 6.63)]")
    assert abs((az - paz + 180) % 360 - 180) < 0.05 and abs(alt - palt) < 0.05

    # Direct sun and a fixed moment, then compare the WebGL pixels with the torch renderer's.
    n = frames(page)
    nb.execute("s.sun_mode = 'direct'; s.sun_azimuth = 135.0; s.sun_altitude = 40.0; s.cloud_cover = 30.0")
    wait_frames_after(page, n, nb.console_errors)
    page.wait_for_timeout(300)
    gl = canvas_rgb(page).astype(int)
    py = np.array(nb.eval("s.render_srgb().tolist()"), dtype=int)
    assert gl.shape == py.shape == (72, 96, 3)
    diff = np.abs(gl - py)
    Image.fromarray(np.concatenate([gl, py, np.clip(diff * 8, 0, 255)], 1).astype(np.uint8)).save(
        tmp_path / "scrubber_webgl_vs_python.png")
    assert py.std() > 10  # a real picture, not a flat field
    tol_mean, tol_max = (0.6, 3) if precision == "float32" else (1.5, 8)
    assert diff.mean() < tol_mean, diff.mean()
    assert np.percentile(diff, 99.9) <= tol_max, np.percentile(diff, 99.9)
    nb.screenshot("scrubber_image", ".ptl-scrub")

    # Moving the time-of-day slider re-renders in the browser and reaches Python.
    nb.execute("s.sun_mode = 'time'")
    page.wait_for_timeout(300)
    before = canvas_rgb(page)
    t_before = nb.eval("s.time_ms")
    n = frames(page)
    page.locator(".ptl-scrub input[data-name='time of day']").fill("9")
    wait_frames_after(page, n, nb.console_errors)
    after = canvas_rgb(page)
    assert np.abs(after.astype(int) - before).mean() > 1
    assert nb.wait_for(f"s.time_ms != {t_before} and abs(s.raw_labels()['time_of_day'] - 9) < 0.01", timeout_s=10)

    # The day sweep moves the time of day on its own (and Python hears about it); pressing again stops it.
    t_before = nb.eval("s.time_ms")
    page.click(".ptl-scrub button:has-text('day')")
    assert nb.wait_for(f"abs(s.time_ms - {t_before}) > 3600e3", timeout_s=30)
    page.click(".ptl-scrub button:has-text('day')")
    assert page.inner_text(".ptl-scrub button:has-text('day')").startswith("▶")
    page.wait_for_timeout(600)  # the last throttled update may still be on its way
    t_stop = nb.eval("s.time_ms")
    page.wait_for_timeout(1500)
    assert nb.eval("s.time_ms") == t_stop

    # Side by side: image, reflectance and shading, three panels wide.
    n = frames(page)
    nb.execute("s.view = 'side by side'")
    page.wait_for_function(f"document.querySelector('{CANVAS}').width === 288", timeout=10_000)
    wait_frames_after(page, n, nb.console_errors)
    page.wait_for_timeout(300)
    three = canvas_rgb(page).astype(int)
    py3 = np.array(nb.eval("s.render_srgb().tolist()"), dtype=int)
    assert three.shape == py3.shape == (72, 288, 3)
    assert np.abs(three - py3).mean() < tol_mean * 2
    nb.screenshot("scrubber_side_by_side", ".ptl-scrub")
    assert real_errors(nb.console_errors) == []


def test_python_frames_where_webgl_is_not_used(lab, tmp_path):
    nb = lab.open_notebook([SETUP.replace("view=\"image\", zoom=3", "view=\"image\", zoom=3, renderer=\"python\"")
                            .replace("long_side=96", "long_side=48")])
    nb.run_all()
    page = nb.page
    frame = ".ptl-scrub img.frame[data-frames]"
    page.wait_for_selector(frame, timeout=60_000)
    assert nb.cell_errors() == []
    assert nb.eval("s.webgl").startswith("unavailable")
    assert page.eval_on_selector(frame, "el => [el.naturalWidth, el.naturalHeight]") == [48, 36]
    assert not page.is_visible(".ptl-scrub canvas")
    n = int(page.get_attribute(frame, "data-frames"))
    page.locator(".ptl-scrub input[data-name='time of day']").fill("8")
    page.wait_for_function(f"document.querySelector('{frame}').dataset.frames > {n}", timeout=30_000)
    assert nb.wait_for("abs(s.raw_labels()['time_of_day'] - 8) < 0.01", timeout_s=10)
    nb.screenshot("scrubber_python_frames", ".ptl-scrub")
    assert real_errors(nb.console_errors) == []


CORRECTED = """
import numpy as np
from tests.test_widgets_scrubber import random_correction, random_model
from ptl_core.images import linear_to_srgb
from ptl_widgets.scrubber import SplatScrubber, render_views
plain = lambda: np.round(linear_to_srgb(render_views(s.export, *s.label_vectors(), s.long_side)["image"]) * 255)
model = random_model(n_refl=400, n_shade=200, height=48, width=64, seed=3)
s = SplatScrubber(model, long_side=96, lat=46.52, lon=6.63, utc_offset_min=60,
                  time_range=("2024-01-01", "2024-12-31"), view="image", zoom=3,
                  residuals=random_correction(m=6, height=24, width=32, seed=1, relight_weight=0.6))
s
"""


def test_webgl_corrected_render_matches_python_and_the_box_turns_it_off(lab, tmp_path):
    """The image corrected by the captures' residuals (factor computed in JS at the captures' size, sampled
    bilinearly in the shader; the render raised to the correction's relight weight, 0.6 here) is the Python
    side's corrected render; unticking the box shows the model alone."""
    nb, page, precision = open_scrubber(lab, CORRECTED)
    n = frames(page)
    nb.execute("s.sun_mode = 'direct'; s.sun_azimuth = 135.0; s.sun_altitude = 40.0")
    wait_frames_after(page, n, nb.console_errors)
    page.wait_for_timeout(300)
    assert page.is_checked(".ptl-scrub .ptl-corrected input")
    gl = canvas_rgb(page).astype(int)
    py = np.array(nb.eval("s.render_srgb().tolist()"), dtype=int)
    plain_py = np.array(nb.eval("plain().tolist()"), dtype=int)  # the model alone, the trait untouched
    diff = np.abs(gl - py)
    Image.fromarray(np.concatenate([gl, py, plain_py, np.clip(diff * 8, 0, 255)], 1).astype(np.uint8)).save(
        tmp_path / "scrubber_corrected_webgl_vs_python.png")
    assert np.abs(py - plain_py).mean() > 5  # the correction shows
    tol_mean, tol_max = (0.8, 4) if precision == "float32" else (1.5, 8)
    assert diff.mean() < tol_mean, diff.mean()
    assert np.percentile(diff, 99.9) <= tol_max, np.percentile(diff, 99.9)

    n = frames(page)
    page.uncheck(".ptl-scrub .ptl-corrected input")
    wait_frames_after(page, n, nb.console_errors)
    assert nb.wait_for("s.corrected == False", timeout_s=10)
    page.wait_for_timeout(300)
    plain_gl = canvas_rgb(page).astype(int)
    assert np.abs(plain_gl - plain_py).mean() < tol_mean
    nb.screenshot("scrubber_corrected", ".ptl-scrub")
    assert real_errors(nb.console_errors) == []
