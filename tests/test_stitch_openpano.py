"""The real OpenPano photo sets (../shared/data/openpano) stitch with their own SIFT + RANSAC registration.

Each set is registered here (OpenCV SIFT, ratio test, RANSAC homographies between neighbours, chained to the
middle image), written as a one-session project and stitched by ``ptl_core.stitch``. Only the middle images are
used for the two wide sets: a planar canvas cannot hold a rotation of more than about 120 degrees, and a pocket
time-lapse never needs one.
"""

from __future__ import annotations

import cv2
import numpy as np
import pandas as pd
import pytest

from ptl_core import stitch as st
from ptl_core.homography import H_COLS
from ptl_core.images import read_image
from tests.test_stitch_helpers import write_project

SETS = {"flower": slice(0, 4), "apartment": slice(4, 9), "myself": slice(3, 7)}


def _pair(sift, a, b):
    ka, da = sift.detectAndCompute(cv2.cvtColor(a, cv2.COLOR_RGB2GRAY), None)
    kb, db = sift.detectAndCompute(cv2.cvtColor(b, cv2.COLOR_RGB2GRAY), None)
    good = [m for m, n in cv2.BFMatcher().knnMatch(da, db, k=2) if m.distance < 0.75 * n.distance]
    pa = np.float32([ka[m.queryIdx].pt for m in good])
    pb = np.float32([kb[m.trainIdx].pt for m in good])
    H, inliers = cv2.findHomography(pa, pb, cv2.RANSAC, 3.0)  # OpenCV keypoints: pixel centres at integers
    assert H is not None and inliers.sum() > 30
    return H


def _register(files):
    imgs = [read_image(f) for f in files]
    sift = cv2.SIFT_create(2000)
    steps = [_pair(sift, imgs[i], imgs[i + 1]) for i in range(len(imgs) - 1)]
    ref = len(imgs) // 2
    H = [None] * len(imgs)
    H[ref] = np.eye(3)
    for i in range(ref - 1, -1, -1):
        H[i] = H[i + 1] @ steps[i]
    for i in range(ref + 1, len(imgs)):
        H[i] = H[i - 1] @ np.linalg.inv(steps[i - 1])
    return imgs, [h / h[2, 2] for h in H], ref


def _project(tmp_path, folder, files, H, ref, imgs):
    t0 = pd.Timestamp("2024-06-01 12:00", tz="UTC")
    rows = []
    for i, (f, h, im) in enumerate(zip(files, H, imgs, strict=True)):
        rows.append({"image_id": i, "image": f.name, "session": 0, "is_primary": i == ref,
                     "time": t0 + pd.Timedelta(seconds=3 * i), "utc_offset": np.nan,
                     "width": im.shape[1], "height": im.shape[0], "registered": True,
                     "reference": files[ref].name, "hops": abs(i - ref), "component": 0,
                     **dict(zip(H_COLS, h.ravel(), strict=True))})
    return write_project(tmp_path, folder, pd.DataFrame(rows))


def _consistency(pano_lin, coverage, img, H, gain, canvas):
    """PSNR (sRGB) of one gain-corrected photo against the panorama over the photo's interior."""
    lin = st.as_linear(img) * gain
    warped = cv2.warpPerspective(lin, H, (canvas.width, canvas.height), flags=cv2.INTER_LINEAR)
    inside = cv2.warpPerspective(np.ones(img.shape[:2], np.uint8), H, (canvas.width, canvas.height),
                                 flags=cv2.INTER_NEAREST)
    m = cv2.erode(inside, np.ones((15, 15), np.uint8)).astype(bool) & (coverage > 0)
    a = st.linear_to_srgb(warped[m])
    b = st.linear_to_srgb(pano_lin[m])
    return float(10 * np.log10(1 / np.mean((a - b) ** 2)))


@pytest.mark.shared_data
@pytest.mark.parametrize("name", list(SETS))
def test_openpano_sets_stitch_with_their_registration(shared_data, tmp_path, name):
    folder = shared_data / "openpano" / name
    files = sorted(folder.glob("*.jpg"))[SETS[name]]
    imgs, H, ref = _register(files)
    project = _project(tmp_path, folder, files, H, ref, imgs)
    seen = {}
    stitcher = st.Stitcher(canvas=st.CanvasOptions(extent="sessions", margin=0.02, min_session_fraction=1.0,
                                                   max_extent=2.5))
    report = stitcher.run(project, progress=False, on_session=lambda s, p: seen.setdefault(s, p))
    assert report.stitched == [0] and not report.failed and not report.skipped_images, report.summary()
    pano = seen[0]
    canvas = report.canvas
    assert pano.used == list(range(len(files)))
    assert canvas.width > 1.5 * imgs[ref].shape[1]  # the panorama is wider than one photo
    assert np.all((pano.gains > 0.5) & (pano.gains < 2.0))  # one camera: auto-exposure differences only
    # every photo agrees with the panorama where it lies; a 12-pixel misregistration would not
    scores, shifted = [], []
    for i, img in enumerate(imgs):
        Hc = canvas.image_to_canvas(H[i])
        scores.append(_consistency(pano.color, pano.coverage, img, Hc, pano.gains[i], canvas))
        shifted.append(_consistency(pano.color, pano.coverage, img, np.array(
            [[1, 0, 12], [0, 1, 0], [0, 0, 1.0]]) @ Hc, pano.gains[i], canvas))
    # measured: 21-37 dB registered vs 16-21 dB shifted (parallax and JPEG keep real photos from agreeing exactly)
    assert min(scores) > 20.0, scores
    assert np.mean(scores) > np.mean(shifted) + 4.0, (scores, shifted)
    rgb, alpha = st.read_panorama(project, st.panorama_table(project).iloc[0])
    assert rgb.shape[:2] == alpha.shape == (canvas.height, canvas.width)
    assert (alpha == 255).mean() > 0.5


@pytest.mark.shared_data
def test_too_wide_for_a_plane_is_reported_per_image(shared_data, tmp_path):
    # 11 apartment photos (the 12th matches too weakly) span more than a plane can hold: the far ones are named
    # and skipped, the rest stitch
    folder = shared_data / "openpano" / "apartment"
    files = sorted(folder.glob("*.jpg"))[:11]
    imgs, H, ref = _register(files)
    project = _project(tmp_path, folder, files, H, ref, imgs)
    report = st.Stitcher(canvas=st.CanvasOptions(margin=1.0)).run(project, progress=False)
    assert report.stitched == [0], report.summary()
    skipped = report.skipped_images
    assert skipped and all(("infinity" in s or "flips" in s or "folds" in s or "scales" in s or "outside" in s)
                           for s in skipped), skipped
    assert all(files[ref].name not in s for s in skipped)  # the reference and its neighbours are kept
    assert len(skipped) <= len(files) - 3
    names = {f.name for f in files}
    assert all(any(n in s for n in names) for s in skipped)  # each message names its photo
