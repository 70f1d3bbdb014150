"""Stitching: blending weights, gains, homography checks, a synthetic session against truth, the project step."""

from __future__ import annotations

import errno

import cv2
import numpy as np
import pandas as pd
import pytest

from ptl_core import stitch as st
from ptl_core.calibrate import calibration_from_values, save_calibration
from ptl_core.homography import H_COLS, apply_homography, image_corners
from ptl_core.project import ProjectError
from ptl_core.threaded import in_order
from tests.test_stitch_helpers import (
    make_project,
    psnr,
    render_view,
    srgb8_to_linear,
    texture,
    translate,
    truth_on_canvas,
)

# -- radial alpha ------------------------------------------------------------------------------

def test_radial_alpha_known_values():
    a = st.radial_alpha(5, 5, power=1.0, floor=0.0)
    # centre (2, 2); farthest corner edge (-0.5, -0.5) at distance 2.5 * sqrt(2)
    rmax = 2.5 * np.sqrt(2)
    assert a[2, 2] == pytest.approx(1.0)
    assert a[2, 4] == pytest.approx(1 - 2 / rmax, abs=1e-6)
    assert a[0, 0] == pytest.approx(1 - np.sqrt(8) / rmax, abs=1e-6)
    np.testing.assert_allclose(a, a[::-1, ::-1], atol=1e-7)  # symmetric about the centre
    sq = st.radial_alpha(5, 5, power=2.0, floor=0.0)
    np.testing.assert_allclose(sq, a ** 2, atol=1e-6)


def test_radial_alpha_inner_floor_and_off_centre():
    a = st.radial_alpha(11, 21, centre=(5.0, 5.0), power=3.0, inner=0.3, floor=0.01)
    assert a[5, 5] == 1.0
    assert a[5, 6] == 1.0  # inside the flat top
    assert a.min() == pytest.approx(0.01)
    assert a[5, 20] < a[5, 0]  # the far side (from the off-centre optical centre) falls off more
    assert np.all(np.diff(a[5, 5:]) <= 1e-7)  # monotone away from the centre


# -- gains ------------------------------------------------------------------------------------

def test_estimate_gains_known_ratio():
    rng = np.random.default_rng(0)
    img = rng.uniform(0.1, 0.45, (20, 30, 3)).astype(np.float32)
    canvas_colour = img * np.array([2.0, 1.5, 0.5], np.float32)
    canvas_alpha = np.full((20, 30), 0.7, np.float32)
    g = st.estimate_gains(img, np.ones((20, 30), np.float32), canvas_colour * canvas_alpha[..., None],
                          canvas_alpha)
    np.testing.assert_allclose(g, [2.0, 1.5, 0.5], rtol=1e-5)


def test_estimate_gains_only_overlap_and_unsaturated_pixels_count():
    img = np.full((10, 10, 3), 0.4, np.float32)
    can = np.zeros((10, 10, 3), np.float32)
    ca = np.zeros((10, 10), np.float32)
    can[:, :5], ca[:, :5] = 0.2, 1.0           # overlap: canvas is half as bright
    img[:, 8:] = 0.999                          # saturated, and outside the overlap anyway
    can[:2, :5] = 1.0                            # saturated on the canvas: ignored
    g = st.estimate_gains(img, np.ones((10, 10), np.float32), can, ca, min_pixels=10)
    np.testing.assert_allclose(g, [0.5, 0.5, 0.5], rtol=1e-6)
    # too little overlap -> gain 1
    g1 = st.estimate_gains(img, np.ones((10, 10), np.float32), can, ca, min_pixels=1000)
    np.testing.assert_array_equal(g1, [1, 1, 1])


# -- homography checks ---------------------------------------------------------------------------

def test_check_homography_rejects_bad_maps():
    w, h = 100, 80
    st.check_homography(np.eye(3), w, h)
    with pytest.raises(st.BadHomographyError, match="img.jpg.*infinity"):
        st.check_homography(np.array([[1, 0, 0], [0, 1, 0], [-0.02, 0, 1.0]]), w, h, "img.jpg")
    with pytest.raises(st.BadHomographyError, match="flips"):
        st.check_homography(np.diag([-1.0, 1, 1]), w, h)
    with pytest.raises(st.BadHomographyError, match="scales"):
        st.check_homography(np.diag([100.0, 100, 1]), w, h)
    with pytest.raises(st.BadHomographyError, match="finite"):
        st.check_homography(np.full((3, 3), np.nan), w, h)


# -- canvas ----------------------------------------------------------------------------------------

def test_canvas_reference_extent_and_scale():
    c = st.CanvasOptions(margin=0.25).make((200, 100))
    assert (c.width, c.height) == (300, 150)
    # the reference's top-left pixel centre lands 50 px (a quarter of 200) right, 25 px down
    np.testing.assert_allclose(apply_homography(c.H_ref, np.array([[0.0, 0.0], [199, 99]])), [[50, 25], [249, 124]])
    half = st.CanvasOptions(margin=0.0, scale=0.5).make((200, 100))
    assert (half.width, half.height) == (100, 50)
    # pixel edges map to pixel edges: (-0.5, -0.5) -> (-0.5, -0.5)
    np.testing.assert_allclose(apply_homography(half.H_ref, np.array([[-0.5, -0.5]])), [[-0.5, -0.5]])
    capped = st.CanvasOptions(margin=0.0, max_size=50).make((200, 100))
    assert (capped.width, capped.height) == (50, 25)


def test_canvas_sessions_extent_follows_what_most_sessions_cover():
    ref = (100, 100)
    corners = image_corners(100, 100, outer=True)
    shifted = corners + [60, 0]
    far = corners + [150, 0]
    quads = [[corners, shifted], [corners, shifted], [corners, far]]  # 2 of 3 sessions reach x = 160
    c = st.CanvasOptions(extent="sessions", margin=0.0, min_session_fraction=0.6).make(ref, quads)
    assert 155 <= c.width <= 165 and 95 <= c.height <= 105
    everything = st.CanvasOptions(extent="sessions", margin=0.0, min_session_fraction=0.3).make(ref, quads)
    assert 245 <= everything.width <= 255
    # a wild registration cannot blow the canvas up: at most max_extent reference sizes beyond the reference
    wild = [[corners, corners + [5000, 0]]] * 3
    clamped = st.CanvasOptions(extent="sessions", margin=0.0, max_extent=2.0).make(ref, wild)
    assert clamped.width <= 301


# -- one synthetic session against truth ---------------------------------------------------------

def _session(gains, seed=1, size=(160, 120)):
    rng = np.random.default_rng(seed)
    scene = texture(300, 400, seed)
    w, h = size
    offs = [(120, 90), (40, 40), (200, 140), (60, 150), (190, 30)][: len(gains)]
    Hs = [translate(ox, oy) @ np.array([[1, rng.normal(0, 0.02), 0], [rng.normal(0, 0.02), 1, 0],
                                        [0, 0, 1.0]]) for ox, oy in offs]
    imgs = [np.clip(render_view(scene, H, (w, h)) * np.asarray(g, np.float32), 0, 1)
            for H, g in zip(Hs, gains, strict=True)]
    return scene, imgs, Hs


def _interior(pano, erode=7):
    m = (pano.coverage > 0.999).astype(np.uint8)
    return cv2.erode(m, np.ones((erode, erode), np.uint8)).astype(bool)


def test_synthetic_session_matches_truth_and_beats_plain_averaging():
    gains = [(1, 1, 1), (1.3, 1.1, 0.8), (0.7, 0.8, 1.2), (1.2, 1.2, 1.2), (0.8, 1.0, 0.9)]
    scene, imgs, Hs = _session(gains)
    canvas = st.Canvas(400, 300, np.eye(3))
    ours = st.stitch_session(imgs, Hs, canvas, st.BlendOptions())
    plain = st.stitch_session(imgs, Hs, canvas, st.BlendOptions(gains=False, primary_over=False))
    m = _interior(ours)
    assert m.sum() > 0.4 * m.size
    p_ours, p_plain = psnr(ours.color, scene, m), psnr(plain.color, scene, m)
    assert p_ours > 35.0, p_ours
    assert p_ours > p_plain + 5.0, (p_ours, p_plain)
    np.testing.assert_allclose(ours.gains[1], 1 / np.array(gains[1]), rtol=0.03)
    assert ours.used == [0, 1, 2, 3, 4] and not ours.skipped


def test_exposure_mismatch_blends_without_a_step():
    # two copies of one scene, the second 1.8x brighter, overlapping by half: the seam must disappear
    scene = texture(120, 300, 3) * np.float32(0.5)  # dark enough that 1.8x does not clip
    w, h = 200, 120
    Ha, Hb = translate(0, 0), translate(100, 0)
    a = render_view(scene, Ha, (w, h))
    b = np.clip(render_view(scene, Hb, (w, h)) * 1.8, 0, 1)
    canvas = st.Canvas(300, 120, np.eye(3))
    pano = st.stitch_session([a, b], [Ha, Hb], canvas, st.BlendOptions(primary_over=False))
    plain = st.stitch_session([a, b], [Ha, Hb], canvas, st.BlendOptions(gains=False, primary_over=False))
    ratio = pano.color[10:-10].mean(axis=(0, 2)) / scene[10:-10].mean(axis=(0, 2))
    assert np.abs(ratio - 1).max() < 0.01  # no step anywhere along the width
    ratio_plain = plain.color[10:-10].mean(axis=(0, 2)) / scene[10:-10].mean(axis=(0, 2))
    assert ratio_plain[250:].mean() > 1.5  # without gains the right side stays bright
    np.testing.assert_allclose(pano.gains[1], 1 / 1.8, rtol=0.01)


def test_primary_over_keeps_the_primary_centre_exact():
    scene = texture(150, 250, 5)
    w, h = 150, 100
    H0, H1 = translate(50, 25), translate(90, 40)
    a = render_view(scene, H0, (w, h))
    b = render_view(scene, H1, (w, h)) * np.float32(0.9) + np.float32(0.05)  # not a pure gain: blend differs
    canvas = st.Canvas(250, 150, np.eye(3))
    with_over = st.stitch_session([a, b], [H0, H1], canvas, st.BlendOptions(primary_inner=0.2), primary=0)
    without = st.stitch_session([a, b], [H0, H1], canvas, st.BlendOptions(primary_over=False), primary=0)
    centre = (slice(70, 80), slice(120, 130))  # the primary's centre on the canvas is (124.5, 74.5)
    err_over = np.abs(with_over.color[centre] - scene[centre]).max()
    err_without = np.abs(without.color[centre] - scene[centre]).max()
    assert err_over < 2e-3 < err_without


def test_bad_images_are_skipped_with_reasons_and_all_bad_raises():
    scene, imgs, Hs = _session([(1, 1, 1), (1, 1, 1), (1, 1, 1)])
    bad = [Hs[0], np.diag([-1.0, 1, 1]), translate(5000, 0)]
    pano = st.stitch_session(imgs, bad, st.Canvas(400, 300, np.eye(3)), names=["a.jpg", "b.jpg", "c.jpg"])
    assert pano.used == [0]
    assert "b.jpg" in pano.skipped[1] and "flips" in pano.skipped[1]
    assert "outside the canvas" in pano.skipped[2]
    with pytest.raises(st.StitchError, match="no image could be placed"):
        st.stitch_session(imgs[1:2], bad[1:2], st.Canvas(400, 300, np.eye(3)))


def test_undistorter_inverts_known_distortion():
    K = np.array([[150.0, 0, 79.5], [0, 150, 59.5], [0, 0, 1]])
    dist = np.array([-0.25, 0.05, 0, 0, 0])
    cal = calibration_from_values(150, 150, 79.5, 59.5, 160, 120, dist)
    clean = texture(120, 160, 7)
    # distort: each distorted pixel samples the clean image at its undistorted position
    ys, xs = np.mgrid[0:120, 0:160].astype(np.float64)
    pts = np.stack([xs.ravel(), ys.ravel()], axis=1).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 1e-9)
    und = cv2.undistortPoints(pts, K, dist, None, None, K, crit).reshape(120, 160, 2).astype(np.float32)
    distorted = cv2.remap(clean, und[..., 0], und[..., 1], cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)
    u = st.Undistorter(cal)
    back = u(distorted)
    inner = (slice(15, -15), slice(20, -20))
    assert psnr(back[inner], clean[inner]) > psnr(distorted[inner], clean[inner]) + 8
    # scaled to a half-size image: same model
    half = st.Undistorter(cal)(cv2.resize(distorted, (80, 60), interpolation=cv2.INTER_AREA))
    assert half.shape == (60, 80, 3)
    assert u.optical_centre(80, 60) == pytest.approx((39.5, 29.5))
    with pytest.raises(Exception, match="160x120.*100x100"):
        u(np.zeros((100, 100, 3), np.float32), "square.jpg")


# -- the project step ------------------------------------------------------------------------------

def _psnr_vs_truth(sp, row, canvas):
    rgb, alpha = st.read_panorama(sp.project, row)
    truth = truth_on_canvas(sp, int(row["session"]), canvas.H_ref, (canvas.width, canvas.height))
    m = cv2.erode((alpha == 255).astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
    return psnr(srgb8_to_linear(rgb), truth, m), m.mean()


def test_stitch_project_writes_aligned_panoramas_against_truth(tmp_path):
    sp = make_project(tmp_path, n_sessions=3, per_session=3, unregistered_sessions=(2,))
    stitcher = st.Stitcher(output=st.OutputOptions(format="png"))
    report = stitcher.run(sp.project, progress=False)
    assert report.stitched == [0, 1] and report.unregistered == [2] and not report.failed
    assert "did not register" in report.summary() and "not undistorted" in report.summary()
    df = st.panorama_table(sp.project)
    assert list(df["session"]) == [0, 1]
    for c in ["session", "file", "alpha_file", "time", *H_COLS, "width", "height", "settings_hash"]:
        assert c in df.columns
    assert str(df["time"].dt.tz) == "UTC"
    assert df[H_COLS].nunique().max() == 1  # the same canvas on every row
    canvas = report.canvas
    w, h = sp.image_size
    assert (canvas.width, canvas.height) == (round(1.5 * w), round(1.5 * h))
    for _, row in df.iterrows():
        rgb, alpha = st.read_panorama(sp.project, row)
        assert rgb.shape == (canvas.height, canvas.width, 3) and alpha.shape == rgb.shape[:2]
        p, frac = _psnr_vs_truth(sp, row, canvas)
        assert frac > 0.3
        assert p > 30.0, (row["session"], p)


def test_stitch_project_is_resumable_and_notices_changes(tmp_path):
    sp = make_project(tmp_path, n_sessions=3, per_session=2)
    r1 = st.stitch_project(sp.project, progress=False)
    assert r1.stitched == [0, 1, 2]
    files = {f: (sp.project.root / f).stat().st_mtime_ns for f in st.panorama_table(sp.project)["file"]}
    r2 = st.stitch_project(sp.project, progress=False)
    assert r2.stitched == [] and r2.up_to_date == [0, 1, 2]
    assert {f: (sp.project.root / f).stat().st_mtime_ns for f in files} == files  # nothing rewritten
    # a changed homography in session 1 re-stitches session 1 only
    reg = sp.project.read("registration")
    reg.loc[reg["session"] == 1, "h2"] += 1.0
    sp.project.write("registration", reg)
    r3 = st.stitch_project(sp.project, progress=False)
    assert r3.stitched == [1] and r3.up_to_date == [0, 2]
    # a deleted panorama file is re-made
    (sp.project.root / st.panorama_table(sp.project)["file"].iloc[2]).unlink()
    assert st.stitch_project(sp.project, progress=False).stitched == [2]
    # other settings -> everything again
    r5 = st.Stitcher(blend=st.BlendOptions(gains=False)).run(sp.project, progress=False)
    assert r5.stitched == [0, 1, 2]


def test_full_disk_leaves_no_partial_files_and_keeps_finished_sessions(tmp_path, monkeypatch):
    sp = make_project(tmp_path, n_sessions=3, per_session=2)
    real = st.atomic_write_bytes
    calls = {"n": 0}

    def failing(path, data):
        calls["n"] += 1
        if calls["n"] == 4:  # session 1's alpha mask: its colour file is already written
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real(path, data)

    monkeypatch.setattr(st, "atomic_write_bytes", failing)
    with pytest.raises(OSError, match="No space left"):
        st.stitch_project(sp.project, progress=False)
    pano_dir = sp.project.panoramas_dir
    names = sorted(p.name for p in pano_dir.iterdir())
    assert names == ["session_000000.jpg", "session_000000_alpha.png"]  # no half session 1, no temp files
    df = st.panorama_table(sp.project)
    assert list(df["session"]) == [0]  # finished work is recorded
    monkeypatch.setattr(st, "atomic_write_bytes", real)
    r = st.stitch_project(sp.project, progress=False)
    assert r.up_to_date == [0] and r.stitched == [1, 2]


def test_bad_input_is_reported_and_the_run_goes_on(tmp_path):
    sp = make_project(tmp_path, n_sessions=4, per_session=2)
    reg = sp.project.read("registration")
    # session 1: its second image is mirrored; session 2: one image only; session 3: its photo is corrupt
    i = reg.index[(reg["session"] == 1) & ~reg["is_primary"]][0]
    H = np.diag([-1.0, 1, 1]) @ reg.loc[i, H_COLS].to_numpy(float).reshape(3, 3)
    reg.loc[i, H_COLS] = (H / H[2, 2]).ravel()
    reg = reg.drop(reg.index[(reg["session"] == 2) & ~reg["is_primary"]])
    sp.project.write("registration", reg)
    for name in reg.loc[reg["session"] == 3, "image"]:
        (sp.project.images_dir / name).write_bytes(b"not an image")
    report = st.stitch_project(sp.project, progress=False)
    assert report.stitched == [0, 1, 2]
    assert "no readable image" in report.failed[3]
    text = report.summary()
    assert "flips" in text and "img_01.png" in text
    assert "session 2 has one image only" in text
    assert "cannot decode" in text


def test_calibration_that_does_not_fit_is_named(tmp_path):
    sp = make_project(tmp_path, n_sessions=1, per_session=2)
    cal = calibration_from_values(100, 100, 49.5, 49.5, 100, 100)  # square images: wrong aspect
    path = save_calibration(cal, tmp_path / "cal.json")
    report = st.Stitcher(undistorter=st.Undistorter.from_file(path)).run(sp.project, progress=False)
    assert report.failed and "no readable image" in report.failed[0]
    assert any("calibration is for 100x100" in s and "160x120" in s for s in report.skipped_images)
    # a fitting one (same aspect, other resolution) is used
    good = save_calibration(calibration_from_values(300, 300, 159.5, 119.5, 320, 240), tmp_path / "good.json")
    ok = st.Stitcher(undistorter=st.Undistorter.from_file(good)).run(sp.project, progress=False)
    assert ok.stitched == [0] and "undistorting" in ok.summary()
    assert "does not mark its homographies as fitted to undistorted keypoints" in ok.summary()
    reg = sp.project.read("registration")
    sp.project.write("registration", reg.assign(undistorted=True))
    again = st.Stitcher(undistorter=st.Undistorter.from_file(good)).run(sp.project, progress=False)
    assert "does not mark" not in again.summary()


def test_missing_tables_give_clear_errors(tmp_path):
    sp = make_project(tmp_path, n_sessions=1, per_session=1)
    with pytest.raises(ProjectError, match="no panoramas yet"):
        st.panorama_table(sp.project)
    sp.project.path("registration").unlink()
    with pytest.raises(ProjectError, match="registration.parquet: not there yet; run `ptl register"):
        st.stitch_project(sp.project, progress=False)


def test_cli_stitch(tmp_path, capsys):
    from ptl_core.cli import main

    sp = make_project(tmp_path, n_sessions=2, per_session=2, unregistered_sessions=(1,))
    rc = main(["stitch", str(sp.project.root), "--quiet", "--format", "png", "--margin", "0.1"])
    out = capsys.readouterr().out
    assert rc == 3 and "stitched 1 session" in out and "did not register" in out
    df = pd.read_parquet(sp.project.path("panoramas"))
    assert df["file"].iloc[0].endswith(".png")
    assert main(["stitch", str(tmp_path / "nowhere")]) == 1


def test_downscaled_inputs_stay_aligned(tmp_path):
    # photos read at half size: the homographies are rescaled (pixel-centre convention) and still land right
    sp = make_project(tmp_path, n_sessions=1, per_session=3)
    report = st.Stitcher(output=st.OutputOptions(format="png"), max_image_size=80).run(sp.project, progress=False)
    row = st.panorama_table(sp.project).iloc[0]
    p, frac = _psnr_vs_truth(sp, row, report.canvas)
    assert frac > 0.3 and p > 27.0, p  # half-resolution detail only, but no misalignment
    c = report.canvas
    off_by_two = st.Canvas(c.width, c.height, translate(2, 0) @ c.H_ref)  # what a 2-pixel error would score
    p_bad, _ = _psnr_vs_truth(sp, row, off_by_two)
    assert p > p_bad + 3


def test_threads_give_the_same_files_and_messages_in_session_order(tmp_path):
    outs = {}
    for threads in (1, 3):
        sp = make_project(tmp_path / f"t{threads}", n_sessions=5, per_session=3)
        for name in sp.project.read("registration").query("session in (1, 3) and not is_primary")["image"]:
            (sp.project.images_dir / name).write_bytes(b"not an image")  # a skipped image in two sessions
        report = st.Stitcher(threads=threads).run(sp.project, progress=False)
        assert report.stitched == [0, 1, 2, 3, 4]
        df = st.panorama_table(sp.project)
        outs[threads] = (report.skipped_images, report.notes,
                         [(sp.project.root / f).read_bytes() for f in [*df["file"], *df["alpha_file"]]],
                         df.drop(columns=["time"]).to_dict("list"))
    assert outs[1][0] and [m.split("/t1/")[-1] for m in outs[1][0]] == [m.split("/t3/")[-1] for m in outs[3][0]]
    assert outs[1][1] == outs[3][1]
    assert outs[1][2] == outs[3][2]  # byte-identical panoramas
    assert outs[1][3] == outs[3][3]


def test_in_order_keeps_order_and_computes_only_a_window_ahead():
    import threading
    import time

    started = []
    lock = threading.Lock()

    def slow(x):
        with lock:
            started.append(x)
        time.sleep(0.01 * (x % 3))  # finish out of order
        return x * x

    gen = in_order(slow, range(40), threads=3)
    assert next(gen) == 0
    time.sleep(0.1)
    assert len(started) <= 2 * 3 + 1  # a slow consumer: the rest has not started
    assert [next(gen) for _ in range(5)] == [1, 4, 9, 16, 25]
    gen.close()  # stopped early: the pool is shut down, what had not started does not run
    n = len(started)
    time.sleep(0.1)
    assert len(started) == n < 40
    assert list(in_order(slow, range(10), threads=1)) == [x * x for x in range(10)]
