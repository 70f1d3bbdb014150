"""Whose SIFT: OpenCV's (``extractor="opencv"``) writes COLMAP's conventions, and a database keeps the extractor it
began with."""

from __future__ import annotations

import shutil
import sqlite3

import cv2
import numpy as np
import pycolmap
import pytest

from ptl_core.catalog import ingest
from ptl_core.project import Project
from ptl_core.registration.features import (
    FeatureOptions,
    colmap_extract,
    database_extractor,
    extract_features,
    opencv_extract,
)


def _keypoints(db, name: str) -> np.ndarray:
    with pycolmap.Database.open(str(db)) as d:
        image = d.read_image_with_name(name)
        return d.read_keypoints(image.image_id)


def _descriptors(db, name: str) -> np.ndarray:
    with pycolmap.Database.open(str(db)) as d:
        return d.read_descriptors(d.read_image_with_name(name).image_id).data


def _offsets(a: np.ndarray, b: np.ndarray, within: float = 1.0) -> np.ndarray:
    """(dx, dy) from each keypoint of ``a`` to the nearest of ``b``, for those with one within ``within`` px."""
    d = a[:, None, :2] - b[None, :, :2]
    nearest = np.argmin((d ** 2).sum(-1), axis=1)
    off = a[:, :2] - b[nearest, :2]
    return off[np.hypot(off[:, 0], off[:, 1]) < within]


@pytest.fixture(scope="module")
def photo(tiny_synth, tmp_path_factory):
    """One synthetic photo (320x240) in a folder of its own."""
    folder = tmp_path_factory.mktemp("one")
    src = sorted((tiny_synth / "images").glob("*.jpg"))[0]
    shutil.copy(src, folder / "a.jpg")
    return folder


def test_opencv_keypoints_sit_where_colmaps_do(photo, tmp_path):
    opt = FeatureOptions(max_image_size=320, max_features=1500, extractor="opencv")
    opencv_extract(tmp_path / "cv.db", photo, ["a.jpg"], opt)
    colmap_extract(tmp_path / "colmap.db", photo, ["a.jpg"], opt)
    ours, theirs = _keypoints(tmp_path / "cv.db", "a.jpg"), _keypoints(tmp_path / "colmap.db", "a.jpg")
    assert ours.shape[1] == 6 and len(ours) > 200
    off = _offsets(ours, theirs)
    # the same corners found by both, in the same (pixel-corner) convention: without the half-pixel shift from
    # OpenCV's pixel centres the median offset would be -0.5 px
    assert len(off) > 0.3 * len(ours)
    assert np.all(np.abs(np.median(off, axis=0)) < 0.1), np.median(off, axis=0)
    # the scale of COLMAP's affine shape: sqrt(|det|) is the keypoint's scale, as in COLMAP's own rows
    scale = np.sqrt(np.abs(ours[:, 2] * ours[:, 5] - ours[:, 3] * ours[:, 4]))
    assert 0.5 < np.median(scale) / np.median(np.sqrt(np.abs(theirs[:, 2] * theirs[:, 5]
                                                               - theirs[:, 3] * theirs[:, 4]))) < 2
    desc = _descriptors(tmp_path / "cv.db", "a.jpg")
    assert desc.dtype == np.uint8 and desc.shape == (len(ours), 128)
    # RootSIFT bytes as COLMAP stores its own: unit L2 norm before the factor of 512
    assert np.allclose(np.linalg.norm(desc.astype(float), axis=1) / 512, 1, atol=0.05)


def test_a_photo_larger_than_the_sift_size_gets_keypoints_in_its_own_pixels(photo, tmp_path):
    big = tmp_path / "big"
    big.mkdir()
    pixels = cv2.imread(str(photo / "a.jpg"))
    cv2.imwrite(str(big / "b.png"), cv2.resize(pixels, (640, 480), interpolation=cv2.INTER_CUBIC))
    opt = FeatureOptions(max_image_size=320, max_features=1500, extractor="opencv")
    opencv_extract(tmp_path / "big.db", big, ["b.png"], opt)
    opencv_extract(tmp_path / "small.db", photo, ["a.jpg"], opt)
    with pycolmap.Database.open(str(tmp_path / "big.db")) as d:
        camera = d.read_camera(d.read_image_with_name("b.png").camera_id)
    assert (camera.width, camera.height) == (640, 480)
    off = _offsets(_keypoints(tmp_path / "big.db", "b.png") / 2, _keypoints(tmp_path / "small.db", "a.jpg"))
    assert len(off) > 100
    assert np.all(np.abs(np.median(off, axis=0)) < 0.15), np.median(off, axis=0)


def _project(tiny_synth, root) -> tuple[Project, object]:
    ingest(tiny_synth / "images", root)
    project = Project(root)
    return project, project.read("catalog")


def test_a_database_keeps_the_extractor_it_began_with(tiny_synth, tmp_path):
    cv = FeatureOptions(max_image_size=320, max_features=1500, extractor="opencv")
    default = FeatureOptions(max_image_size=320, max_features=1500)
    assert default.extractor == "colmap"
    project, cat = _project(tiny_synth, tmp_path / "cv")
    first, rest = cat.iloc[:3], cat
    report = extract_features(project, first, cv)
    assert report.extractor == "opencv" and report.extractor_kept is None
    assert database_extractor(project.colmap_db) == "opencv"
    report = extract_features(project, rest, default)  # COLMAP's asked for: the database's OpenCV kept
    assert report.extractor == "opencv" and report.extractor_kept == "opencv"
    assert len(report.extracted) == len(rest) - 3
    name = f"{int(rest['image_id'].iloc[-1])}.jpg"
    opencv_extract(tmp_path / "check.db", project.colmap_images_dir, [name], cv)
    assert np.array_equal(_descriptors(project.colmap_db, name), _descriptors(tmp_path / "check.db", name))

    # a database of an earlier version (features, no record) holds COLMAP's: new photos get COLMAP's
    old, _ = _project(tiny_synth, tmp_path / "old")
    extract_features(old, first, default)
    assert database_extractor(old.colmap_db) == "colmap"
    con = sqlite3.connect(old.colmap_db)
    with con:
        con.execute("DELETE FROM ptl_meta WHERE key = 'extractor'")
    con.close()
    assert database_extractor(old.colmap_db) == "colmap"
    report = extract_features(old, rest, cv)
    assert report.extractor == "colmap" and report.extractor_kept == "colmap"
    colmap_extract(tmp_path / "check2.db", old.colmap_images_dir, [name], default)
    assert np.array_equal(_descriptors(old.colmap_db, name), _descriptors(tmp_path / "check2.db", name))


def test_the_register_summary_says_when_the_database_keeps_its_extractor(tiny_synth, tmp_path):
    from ptl_core.registration import RegistrationOptions, register

    project, cat = _project(tiny_synth, tmp_path / "p")
    extract_features(project, cat.iloc[:3], FeatureOptions(max_image_size=320, max_features=1500,
                                                           extractor="opencv"))
    reg = RegistrationOptions()
    reg.features.max_image_size, reg.features.max_features = 320, 1500
    result = register(project, reg)
    assert any("holds OpenCV's SIFT features" in p and f"{len(cat) - 3} new images" in p for p in result.problems)
    assert result.table["registered"].all()


def test_options_say_what_opencvs_sift_cannot_do():
    with pytest.raises(ValueError, match="first_octave"):
        FeatureOptions(first_octave=0, extractor="opencv")
    with pytest.raises(ValueError, match="extractor"):
        FeatureOptions(extractor="vlfeat")
    assert FeatureOptions(first_octave=0).first_octave == 0


def test_a_cluster_task_extracts_with_opencv_into_its_own_id_range(photo, tmp_path):
    from ptl_core.distributed import _extract_task

    opt = FeatureOptions(max_image_size=320, max_features=1500, extractor="opencv")
    rows = _extract_task(str(photo), ["a.jpg"], 100, opt, {})
    cols, data = rows["images"]
    assert [r[cols.index("image_id")] for r in data] == [101]
    kcols, kdata = rows["keypoints"]
    task_kp = np.frombuffer(kdata[0][kcols.index("data")], np.float32).reshape(-1, 6)
    opencv_extract(tmp_path / "one.db", photo, ["a.jpg"], opt)
    assert np.array_equal(task_kp, _keypoints(tmp_path / "one.db", "a.jpg"))  # the same as in one process


def test_an_extraction_cut_short_is_done_again(tiny_synth, tmp_path):
    """OpenCV's path writes the image rows before the keypoints: rows without keypoints are extracted again."""
    from ptl_core.registration.database import keypoint_counts
    from ptl_core.registration.features import colmap_names

    cv = FeatureOptions(max_image_size=320, max_features=1500, extractor="opencv")
    project, cat = _project(tiny_synth, tmp_path / "cut")
    extract_features(project, cat.iloc[:2], cv)
    names = colmap_names(cat)
    cut = [names[i] for i in cat["image_id"].iloc[2:4]]
    for name, image in zip(cut, cat["image"].iloc[2:4], strict=True):
        (project.colmap_images_dir / name).symlink_to(project.image_path(image).resolve())
    pycolmap.import_images(str(project.colmap_db), str(project.colmap_images_dir), pycolmap.CameraMode.PER_IMAGE,
                           cut)  # the rows a killed run left, without keypoints
    assert all(keypoint_counts(project.colmap_db)[n] == 0 for n in cut)
    report = extract_features(project, cat, cv)
    assert sorted(report.extracted) == sorted(int(i) for i in cat["image_id"].iloc[2:])
    counts = keypoint_counts(project.colmap_db)
    assert all(counts[n] > 100 for n in names), counts


def test_a_cluster_run_extracts_the_rows_cut_short_on_the_driver(photo, tmp_path):
    """Image rows without keypoints would collide with a task's rows: the driver extracts those itself."""
    from ptl_core.distributed import Pool

    cv = FeatureOptions(max_image_size=320, max_features=1500, extractor="opencv")
    db = tmp_path / "cut.db"
    pycolmap.Database.open(str(db)).close()
    pycolmap.import_images(str(db), str(photo), pycolmap.CameraMode.PER_IMAGE, ["a.jpg"])
    pool = object.__new__(Pool)  # no tasks are sent, so no client is needed
    pool.extract(db, photo, ["a.jpg"], cv)
    assert len(_keypoints(db, "a.jpg")) > 100
