"""The project's synthetic pocket time-lapse (ptl_core.synthetic) stitched from its truth, scored against the truth.

registration.parquet is built from truth.parquet (image -> reference = inv(H_ref) @ H_image->canvas), so this
tests the stitcher alone on realistic photos: JPEG, noise, sun and weather per session.
"""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from ptl_core import stitch as st
from ptl_core.images import linear_to_srgb
from ptl_core.project import Project

synthetic = pytest.importorskip("ptl_core.synthetic")


@pytest.fixture(scope="module")
def synth_project(tmp_path_factory):
    root = tmp_path_factory.mktemp("synth")
    out = synthetic.generate(root / "data", "demo", n_sessions=3, width=160, height=120, mini_timelapse=0,
                             vignetting=0.0)
    truth = synthetic.load_truth(out)
    meta = json.loads((out / "scene.json").read_text())
    H_ref = np.asarray(meta["H_ref"], dtype=np.float64)
    project = Project.create(root / "project", out / "images")
    truth = truth.sort_values(["session", "time"]).reset_index(drop=True)
    cat = truth[["image", "session", "is_primary", "time", "utc_offset"]].copy()
    cat.insert(0, "image_id", np.arange(len(cat), dtype=np.int64))
    cat["width"], cat["height"] = meta["image_size"]
    project.write("catalog", cat)
    reg = cat[["image_id", "image", "session", "is_primary"]].copy()
    reg["registered"] = True
    hs = []
    for _, r in truth.iterrows():
        H = np.linalg.inv(H_ref) @ np.array([r[f"h{i}"] for i in range(9)], dtype=np.float64).reshape(3, 3)
        hs.append((H / H[2, 2]).ravel())
    hs = np.array(hs)
    for i in range(9):
        reg[f"h{i}"] = hs[:, i]
    reg["reference"] = truth.loc[truth["is_primary"], "image"].iloc[0]
    reg["hops"], reg["component"] = 1, 0
    project.write("registration", reg)
    return project, truth, synthetic.load_scene(out), H_ref


def test_synthetic_sessions_match_the_truth_render(synth_project):
    project, truth, scene, H_ref_truth = synth_project
    report = st.Stitcher(output=st.OutputOptions(format="png")).run(project, progress=False)
    assert report.stitched == sorted(truth["session"].unique().tolist()) and not report.failed
    c = report.canvas
    truth_to_canvas = c.H_ref @ np.linalg.inv(H_ref_truth)
    scores = []
    for _, row in st.panorama_table(project).iterrows():
        prim = truth[(truth["session"] == row["session"]) & truth["is_primary"]].iloc[0]
        if prim["night"]:
            continue  # night photos are mostly noise; the benchmark reports them
        render = scene.render(prim["time"], prim["sun_azimuth"], prim["sun_altitude"], prim["cloud_cover"])["image"]
        wb = np.array([prim["wb_r"], prim["wb_g"], prim["wb_b"]], np.float32)
        expected = linear_to_srgb(np.clip(render * np.float32(prim["exposure"]) * wb, 0, 1))
        expected = cv2.warpPerspective(expected, truth_to_canvas, (c.width, c.height), flags=cv2.INTER_LINEAR)
        rgb, alpha = st.read_panorama(project, row)
        m = cv2.erode((alpha == 255).astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
        got = rgb.astype(np.float32) / 255
        scores.append(10 * np.log10(1 / np.mean((got[m] - expected[m]) ** 2)))
        shifted = cv2.warpPerspective(expected, np.array([[1, 0, 3], [0, 1, 0], [0, 0, 1.0]]), (c.width, c.height))
        wrong = 10 * np.log10(1 / np.mean((got[m] - shifted[m]) ** 2))
        assert scores[-1] > wrong + 2, (scores[-1], wrong)
    assert scores, "no daytime session generated"
    # measured 23.5 and 25.6 dB at 160x120: JPEG, sensor noise and two resamplings of fine texture limit it
    assert min(scores) > 21.0, scores
