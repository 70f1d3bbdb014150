"""Registration of real photo folders: names COLMAP could misread, big photos, photos deleted since, an older
project's database, and a database that is locked rather than corrupt."""

from __future__ import annotations

import shutil
import sqlite3

import numpy as np
import pandas as pd
import pytest

from ptl_core.catalog import ingest
from ptl_core.homography import H_COLS
from ptl_core.project import Project, ProjectError
from ptl_core.registration import RegistrationOptions, register
from ptl_core.registration.database import DatabaseUnreadable, database_images
from ptl_core.registration.features import SMALL_SUFFIX, colmap_names, legacy_colmap_names
from ptl_core.registration.graph import build_graph
from ptl_core.synthetic.truth import registration_errors

from ..fixtures.messy_folder import build_messy_folder


def options() -> RegistrationOptions:
    opt = RegistrationOptions()
    opt.features.max_image_size = 320
    opt.features.max_features = 1500
    return opt


@pytest.fixture(scope="module")
def folder(tiny_synth, tmp_path_factory):
    """The messy folder (names with spaces, a name that is not UTF-8, a 48 MP photo, ...), ingested once."""
    base = tmp_path_factory.mktemp("real_folder")
    messy = build_messy_folder(tiny_synth, base / "photos", big_size=(8000, 6000))
    ingest(messy.root, base / "project")
    return messy, Project(base / "project")


@pytest.fixture(scope="module")
def registered(folder):
    messy, project = folder
    result = register(project, options())
    return messy, project, result


def _copy(project: Project, dest) -> Project:
    shutil.copytree(project.root, dest, symlinks=True)
    return Project(dest)


def test_every_photo_registers_whatever_its_name_and_size(registered):
    messy, project, result = registered
    table = result.table.set_index("image")
    assert table.loc[messy.valid["image"], "registered"].all(), table["note"].to_dict()
    names = colmap_names(project.read("catalog"))
    in_db = database_images(project.colmap_db)
    assert set(names) <= set(in_db) and all(" " not in n and n.isascii() for n in in_db)
    assert all(len(line.split()) == 2 and set(line.split()) <= set(in_db)
               for line in project.pairs_txt.read_text().splitlines())
    # the big photo went through a downscaled copy; its keypoints are back in its own pixels
    big = messy.valid.loc[messy.valid["kind"] == "big", "image"].iloc[0]
    big_id = int(project.read("catalog").set_index("image").loc[big, "image_id"])
    assert names[big_id] == f"{big_id}{SMALL_SUFFIX}"
    import pycolmap

    with pycolmap.Database.open(str(project.colmap_db)) as db:
        kp = db.read_keypoints(in_db[names[big_id]])
        cam = db.read_camera(db.read_image(in_db[names[big_id]]).camera_id)
    assert (cam.width, cam.height) == (8000, 6000) and kp[:, 0].max() > 4000
    errors = registration_errors(result.table, messy.valid, sizes=project.read("catalog")).set_index("image")
    big_error = errors.loc[big, "error"]
    # within the paper's 2 px; the big photo (its SIFT from a 25x smaller copy of a 25x upscale) within 4 px
    assert errors.loc[messy.valid["image"], "error"].drop(index=big).max() < 2.0, errors["error"].to_dict()
    assert big_error < 4.0


def test_a_database_of_an_earlier_version_is_renamed_in_place(registered, tmp_path):
    _, project, result = registered
    p = _copy(project, tmp_path / "old")
    cat = p.read("catalog")
    new, old = colmap_names(cat), legacy_colmap_names(cat)
    con = sqlite3.connect(p.colmap_db)
    with con:  # back to the earlier naming: the catalog's image names, no ptl_meta
        for i in cat["image_id"]:
            con.execute("UPDATE images SET name = ? WHERE name = ?", (old[i], new[i]))
        con.execute("DROP TABLE ptl_meta")
    con.close()
    again = register(p, options())
    assert again.counts["extracted"] == 0 and again.counts["pairs_matched"] == 0  # nothing done again
    assert any(f"{len(cat)} images renamed" in q and "nothing extracted again" in q for q in again.problems)
    assert again.table["registered"].sum() == result.table["registered"].sum()
    assert set(database_images(p.colmap_db)) >= set(new)
    assert not any("renamed" in q for q in register(p, options()).problems)  # once only


def test_a_deleted_photo_never_becomes_the_reference(registered, tmp_path):
    messy, project, result = registered
    photos = tmp_path / "photos"
    shutil.copytree(messy.root, photos, symlinks=True)
    p = _copy(project, tmp_path / "p")
    p.update_meta(images_dir=str(photos))
    reference = result.reference_image
    p.image_path(reference).unlink()
    from ptl_core.stitch import Stitcher

    report = Stitcher(max_image_size=160).run(p, progress=False)  # registered before the photo went
    assert any(f"the reference image {reference} is no longer on disk" in n for n in report.notes)
    again = register(p, options())
    t = again.table.set_index("image")
    assert again.reference_image != reference
    assert not t.loc[reference, "registered"] and "file not found" in t.loc[reference, "note"]
    assert any(reference in q and "file not found" in q for q in again.problems)
    assert t.drop(index=reference)["registered"].all()


def test_a_locked_database_is_not_taken_for_corrupt(registered, tmp_path):
    _, project, _ = registered
    p = _copy(project, tmp_path / "p")
    before = p.colmap_db.read_bytes()
    con = sqlite3.connect(p.colmap_db, isolation_level=None)
    con.execute("PRAGMA journal_mode=DELETE")  # COLMAP's WAL lets readers in; a rollback journal does not
    con.execute("BEGIN EXCLUSIVE")  # another program is writing it
    try:
        with pytest.raises(DatabaseUnreadable, match="cannot read the COLMAP database now .*left as it is"):
            register(p, options())
    finally:
        con.execute("ROLLBACK")
        con.close()
    assert not list(p.root.glob("colmap.db.corrupt-*"))
    assert register(p, options()).counts["extracted"] == 0  # intact: nothing extracted again
    # a folder where the database should be is not "corrupt" either
    p.colmap_db.rename(tmp_path / "db")
    p.colmap_db.mkdir()
    with pytest.raises(DatabaseUnreadable, match="is not a file"):
        register(p, options())
    assert not list(p.root.glob("colmap.db.corrupt-*")) and len(before)


def test_an_empty_catalog_says_so(folder, tmp_path):
    _, project = folder
    p = _copy(project, tmp_path / "p")
    p.write("catalog", p.read("catalog").iloc[:0])
    with pytest.raises(ProjectError, match="the catalog is empty, nothing to register"):
        register(p, options())


def test_the_scale_limit_compares_views_not_pixel_counts():
    # a 200 MP and a 12 MP photo of one view: 4.1x the pixels along each side, the same zoom
    nodes = pd.DataFrame({"image_id": [0, 1], "image": ["200mp.jpg", "12mp.jpg"], "session": [0, 0],
                          "is_primary": [True, False], "width": [16320, 4000], "height": [12240, 3000]})
    s = 4000 / 16320
    h = np.array([[s, 0.002, 30.0], [-0.002, s, -12.0], [0, 0, 1]])
    pairs = pd.DataFrame([[0, 1, 500, True, *h.ravel()]], columns=["image_id1", "image_id2", "inliers",
                                                                   "is_homography", *H_COLS])
    graph = build_graph(nodes, pairs)
    assert len(graph.edges) == 1 and graph.rejected.empty
    # a real zoom of more than 4x between equally sized photos is still refused
    nodes["width"], nodes["height"] = 4000, 3000
    assert len(build_graph(nodes, pairs).edges) == 0


def test_register_on_a_full_disk_is_one_line(folder, tiny_disk, capsys):
    from ptl_core.cli import main

    _, project = folder
    disk = tiny_disk("160k")
    p = Project(disk / "p")  # the catalog only: no features yet
    p.root.mkdir()
    for name in ("project.json", "catalog.parquet"):
        shutil.copyfile(project.root / name, p.root / name)
    rc = main(["register", str(p.root), "--max-image-size", "320", "--max-features", "1500"])
    err = capsys.readouterr().err.strip()
    assert rc == 1 and err == f"ptl register: error: no space left on device while writing {p.colmap_db}"
    assert not p.has("registration")


def test_two_registers_on_one_project(registered, tmp_path):
    import os
    import subprocess
    import sys
    import time
    from pathlib import Path

    _, project, _ = registered
    p = _copy(project, tmp_path / "p")
    go = tmp_path / "go"
    repo = Path(__file__).resolve().parents[2]
    env = {**os.environ, "PYTHONPATH": str(repo)}
    args = ["register", str(p.root), "--max-image-size", "320"]
    # the first `ptl register`, held inside its work until the second has tried (a slow extraction, made sure)
    code = ("import sys, time, pathlib\n"
            "import ptl_core.registration.step as step\n"
            "real = step.extract_features\n"
            "def slow(*a, **k):\n"
            f"    while not pathlib.Path({str(go)!r}).exists(): time.sleep(0.05)\n"
            "    return real(*a, **k)\n"
            "step.extract_features = slow\n"
            "from ptl_core.cli import main\n"
            "sys.exit(main(sys.argv[1:]))\n")
    first = subprocess.Popen([sys.executable, "-c", code, *args], env=env, stdout=subprocess.DEVNULL,
                             stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 120
        while not (p.root / ".ptl.lock.json").exists() and time.monotonic() < deadline:
            assert first.poll() is None, first.stderr.read()
            time.sleep(0.05)
        second = subprocess.run([sys.executable, "-m", "ptl_core.cli", *args], env=env, capture_output=True,
                                text=True, timeout=120)
    finally:
        go.touch()
        first.wait(120)
    assert first.returncode == 0
    assert second.returncode == 1
    err = second.stderr.strip().splitlines()
    assert len(err) == 1 and f"process {first.pid}" in err[0] and "register" in err[0], second.stderr
