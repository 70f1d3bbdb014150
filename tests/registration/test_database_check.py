"""The COLMAP database check: a full SQLite quick_check once, then only while the file is unchanged a query."""

from __future__ import annotations

import sqlite3
import time

import pytest

from ptl_core.registration import database
from ptl_core.registration.database import DatabaseError, check_database, record_database_checked


def make_db(path, rows: int = 4000) -> None:
    con = sqlite3.connect(path)
    con.execute("CREATE TABLE images (image_id INTEGER PRIMARY KEY, name TEXT UNIQUE)")
    con.execute("CREATE TABLE blobs (id INTEGER PRIMARY KEY, data BLOB)")
    con.executemany("INSERT INTO images VALUES (?, ?)", [(i, f"{i}.jpg") for i in range(rows)])
    con.executemany("INSERT INTO blobs VALUES (?, ?)", [(i, bytes(200)) for i in range(rows)])
    con.commit()
    con.close()


@pytest.fixture
def statements(monkeypatch):
    """Every SQL statement check_database runs."""
    seen: list[str] = []
    connect = sqlite3.connect

    def traced(*args, **kw):
        con = connect(*args, **kw)
        con.set_trace_callback(seen.append)
        return con

    monkeypatch.setattr(database.sqlite3, "connect", traced)
    return seen


def test_an_unchanged_database_is_not_read_through_again(tmp_path, statements):
    db = tmp_path / "colmap.db"
    make_db(db)
    check_database(db)
    assert any("quick_check" in s for s in statements)  # first sight: the full check, then recorded
    assert (tmp_path / ".colmap.db.checked").exists()
    statements.clear()
    check_database(db)
    assert statements and not any("quick_check" in s for s in statements)


def test_a_database_changed_since_the_check_is_checked_in_full_and_a_damaged_one_refused(tmp_path, statements):
    db = tmp_path / "colmap.db"
    make_db(db)
    check_database(db)
    time.sleep(0.02)  # a later mtime for the write below
    data = bytearray(db.read_bytes())
    page = 4096
    assert len(data) > 40 * page
    # garbage over pages of the blobs table, same size: the images query alone still answers
    data[20 * page:30 * page] = b"\xa5" * (10 * page)
    db.write_bytes(bytes(data))
    statements.clear()
    with pytest.raises(DatabaseError, match="corrupt"):
        check_database(db)
    assert any("quick_check" in s for s in statements)


def test_the_last_writer_records_the_file_it_left(tmp_path, statements):
    db = tmp_path / "colmap.db"
    make_db(db)
    check_database(db)
    con = sqlite3.connect(db)  # this program's own transaction (matching writes the database like this)
    con.execute("INSERT INTO images VALUES (999999, 'new.jpg')")
    con.commit()
    con.close()
    record_database_checked(db)
    statements.clear()
    check_database(db)
    assert not any("quick_check" in s for s in statements)
    db.with_name(".colmap.db.checked").write_text("not json")  # a damaged record counts as none
    statements.clear()
    check_database(db)
    assert any("quick_check" in s for s in statements)


def test_the_finer_half_of_each_pairs_inliers_by_keypoint_scale(tmp_path):
    """``read_inlier_points(finest=True)``: the matches whose larger keypoint scale is in the finer half (coarse
    SIFT blobs are localised with a bias under foreshortening), in index order, OpenCV pixel centres."""
    import numpy as np
    import pycolmap

    from ptl_core.registration.database import read_inlier_points

    path = tmp_path / "colmap.db"
    with pycolmap.Database.open(str(path)) as db:
        cam = db.write_camera(pycolmap.Camera.create_from_model_id(1, pycolmap.CameraModelId.SIMPLE_RADIAL, 500.0,
                                                                    640, 480))
        ids = [db.write_image(pycolmap.Image(name=n, camera_id=cam)) for n in ("a.jpg", "b.jpg")]
        k = np.zeros((10, 6), np.float32)
        k[:, 0], k[:, 1] = np.arange(10) * 10 + 5.5, 20.5
        scale_a = np.array([9, 1, 8, 2, 7, 3, 6, 4, 5, 10], np.float32)  # the affine shape's sqrt(|det|)
        k[:, 2], k[:, 5] = scale_a, scale_a
        db.write_keypoints(ids[0], k)
        kb = k.copy()
        kb[:, 2] = kb[:, 5] = 1.0  # image b's are all fine: image a's decide
        db.write_keypoints(ids[1], kb)
        g = pycolmap.TwoViewGeometry()
        g.config = pycolmap.TwoViewGeometryConfiguration.PLANAR
        g.H = np.eye(3)
        g.inlier_matches = np.c_[np.arange(10), np.arange(10)].astype(np.uint32)
        db.write_two_view_geometry(ids[0], ids[1], g)
    names = {"a.jpg": 0, "b.jpg": 1}
    every = read_inlier_points(path, names, [(0, 1)])[(0, 1)][0]
    fine = read_inlier_points(path, names, [(0, 1)], finest=True)[(0, 1)][0]
    assert len(every) == 10 and np.allclose(every[:, 1], 20.0)  # COLMAP's corner convention to OpenCV's
    assert np.allclose(fine[:, 0], np.arange(10)[np.sort(np.flatnonzero(scale_a <= 5))] * 10 + 5.0)
    assert len(read_inlier_points(path, names, [(0, 1)], finest=True, max_per_pair=3)[(0, 1)][0]) == 3


def test_reading_the_image_ids_leaves_the_file_and_its_record_as_they_were(tmp_path):
    """``database_images`` reads read-only (pycolmap's read-write open changed the file's mtime, so the check
    record went stale and the next run read the whole file through)."""
    db = tmp_path / "colmap.db"
    make_db(db, rows=50)
    record_database_checked(db)
    before = database._stamp(db)
    time.sleep(0.01)
    ids = database.database_images(db)
    assert ids == {f"{i}.jpg": i for i in range(50)}
    assert database._stamp(db) == before == database._recorded_stamp(db)
    (tmp_path / "bad.db").write_bytes(b"not a database" * 100)
    with pytest.raises(DatabaseError, match="bad.db"):
        database.database_images(tmp_path / "bad.db")
