"""Calibration: checkerboard photos with known intrinsics, the JSON file, fitting to other image sizes."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from ptl_core import calibrate as cb

K_TRUE = np.array([[260.0, 0, 161.0], [0, 262.0, 118.0], [0, 0, 1]])
DIST_TRUE = np.array([-0.18, 0.04, 0, 0, 0])
SIZE = (320, 240)
PATTERN = (7, 5)


@pytest.fixture(scope="module")
def board_photos(tmp_path_factory):
    """Eight rendered, distorted photos of a 7x5-corner board in varied poses, written as PNG."""
    rng = np.random.default_rng(3)
    folder = tmp_path_factory.mktemp("boards")
    paths = []
    for i in range(8):
        rvec = rng.normal(0, 0.3, 3)
        # put the board's middle (3, 2) in front of the camera, then tilt it about that point
        R, _ = cv2.Rodrigues(rvec)
        tvec = np.array([rng.normal(0, 0.4), rng.normal(0, 0.3), 11 + rng.normal(0, 0.8)]) - R @ [3, 2, 0]
        img = cb.render_checkerboard_view(K_TRUE, DIST_TRUE, SIZE, rvec, tvec, PATTERN, supersample=2)
        p = folder / f"board_{i}.png"
        cv2.imwrite(str(p), img)
        paths.append(p)
    (folder / "blank.png").write_bytes(cv2.imencode(".png", np.full((240, 320), 128, np.uint8))[1].tobytes())
    return folder, paths


def test_checkerboard_calibration_recovers_known_intrinsics(board_photos):
    folder, paths = board_photos
    cal = cb.calibrate_checkerboard([*paths, folder / "blank.png"], PATTERN)
    assert cal.n_images == 8 and cal.source == "checkerboard"
    assert len(cal.rejected) == 1 and "blank.png" in cal.rejected[0] and "no 7x5 checkerboard" in cal.rejected[0]
    assert cal.rms < 0.5
    np.testing.assert_allclose(np.diag(cal.K)[:2], np.diag(K_TRUE)[:2], rtol=0.02)
    np.testing.assert_allclose(cal.K[:2, 2], K_TRUE[:2, 2], atol=3.0)
    assert cal.dist[0] == pytest.approx(DIST_TRUE[0], abs=0.03)
    assert cal.image_size == SIZE


def test_too_few_boards_is_a_clear_error(board_photos):
    folder, paths = board_photos
    with pytest.raises(cb.CalibrationError, match="found in 1 photo.*need at least 3.*blank.png"):
        cb.calibrate_checkerboard([paths[0], folder / "blank.png", folder / "blank.png"], PATTERN)


def test_json_round_trip_and_bad_files(tmp_path):
    cal = cb.calibration_from_values(500, 505, 319.5, 239.5, 640, 480, dist=[-0.1, 0.01])
    path = cb.save_calibration(cal, tmp_path / "cal.json")
    d = json.loads(path.read_text())
    assert d["K"][0][0] == 500 and d["dist"] == [-0.1, 0.01, 0, 0, 0] and d["image_size"] == [640, 480]
    back = cb.load_calibration(path)
    np.testing.assert_array_equal(back.K, cal.K)
    assert back.rms is None and back.source == "user"
    (tmp_path / "broken.json").write_text("{not json")
    with pytest.raises(cb.CalibrationError, match="broken.json: not a JSON"):
        cb.load_calibration(tmp_path / "broken.json")
    (tmp_path / "partial.json").write_text('{"K": [[1, 0, 0], [0, 1, 0], [0, 0, 1]]}')
    with pytest.raises(cb.CalibrationError, match="partial.json: missing key 'image_size'"):
        cb.load_calibration(tmp_path / "partial.json")
    with pytest.raises(cb.CalibrationError, match="not found"):
        cb.load_calibration(tmp_path / "nope.json")
    with pytest.raises(cb.CalibrationError, match="positive focal"):
        cb.calibration_from_values(-1, 1, 0, 0, 10, 10)


def test_scaling_to_other_sizes():
    cal = cb.calibration_from_values(500, 500, 319.5, 239.5, 640, 480)
    half = cal.scaled_to(320, 240)
    # pixel centres at integers: the centre (319.5, 239.5) of a 640x480 image is (159.5, 119.5) at half size
    np.testing.assert_allclose(half.K, [[250, 0, 159.5], [0, 250, 119.5], [0, 0, 1]])
    assert cal.fits(1280, 960) and not cal.fits(480, 640)
    with pytest.raises(cb.CalibrationError, match="photo.jpg: calibration is for 640x480.*480x640"):
        cal.scaled_to(480, 640, name="photo.jpg")


def test_cli_calibrate(board_photos, tmp_path, capsys):
    from ptl_core.cli import main

    folder, _ = board_photos
    out = tmp_path / "c.json"
    rc = main(["calibrate", str(folder), "--pattern", "7x5", "--out", str(out)])
    text = capsys.readouterr().out
    assert rc == 3 and "skipped:" in text and "RMS" in text  # blank.png skipped
    assert cb.load_calibration(out).n_images == 8
    rc = main(["calibrate", "--fx", "100", "--fy", "100", "--cx", "50", "--cy", "40", "--size", "101x81",
               "--out", str(tmp_path / "u.json")])
    assert rc == 0 and cb.load_calibration(tmp_path / "u.json").image_size == (101, 81)
    assert main(["calibrate", "--fx", "100", "--out", str(tmp_path / "v.json")]) == 1
