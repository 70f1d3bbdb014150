"""user_labels.parquet: atomic read-modify-write, undo, locking between processes, corrupt files kept."""

from __future__ import annotations

import multiprocessing as mp
import sys
from pathlib import Path

import pandas as pd
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent / "browser"))
from sample_data import make_project  # noqa: E402

from ptl_core.filters import sample_table, select  # noqa: E402
from ptl_core.user_labels import (  # noqa: E402
    USER_LABEL_COLUMNS,
    UserLabelsError,
    edit_user_labels,
    format_tags,
    normalise_tag,
    parse_tags,
    read_user_labels,
    undo_user_labels,
    write_user_labels,
)


@pytest.fixture()
def project(tmp_path):
    return make_project(tmp_path, n=20, n_images=0)


def test_tag_normalisation():
    assert normalise_tag(" Snow Day ") == "snow_day"
    assert normalise_tag("fog-bank!") == "fog_bank"
    assert parse_tags("snow, Fog,snow,,") == ["fog", "snow"]
    assert parse_tags(None) == [] and parse_tags(float("nan")) == []
    assert format_tags(["b", "A", "a"]) == "a,b"
    with pytest.raises(ValueError, match="no letters"):
        normalise_tag(" -- ")


def test_edit_saves_at_once_and_reloads(project):
    assert read_user_labels(project).empty
    t0 = pd.Timestamp("2025-01-02 03:04:05", tz="UTC")
    edit = edit_user_labels(project, [1001, 1002], add=["Snow"], now=t0)
    assert edit.before.empty
    disk = pd.read_parquet(project.path("user_labels"))  # on disk right away, contract columns
    assert list(disk.columns)[:4] == USER_LABEL_COLUMNS  # the documented columns, then the photo identity
    assert disk["image_id"].tolist() == [1001, 1002]
    assert disk["tags"].tolist() == ["snow", "snow"]
    assert (pd.to_datetime(disk["updated"], utc=True) == t0).all()

    edit_user_labels(project, [1002, 1003], add=["fog"], remove=["snow"], note="hazy")
    table = read_user_labels(project).set_index("image_id")
    assert table.loc[1001, "tags"] == "snow"
    assert table.loc[1002, "tags"] == "fog" and table.loc[1002, "note"] == "hazy"
    assert table.loc[1003, "tags"] == "fog"
    assert table.loc[1002, "updated"] > t0

    # clearing everything of an image drops its row
    edit_user_labels(project, [1001], remove=["snow"])
    assert 1001 not in read_user_labels(project)["image_id"].tolist()


def test_undo_takes_back_one_change_only(project):
    edit_user_labels(project, [1001], add=["snow"], note="first")
    edit = edit_user_labels(project, [1001, 1005], add=["night"], remove=["snow"], note="second")
    assert edit.before["image_id"].tolist() == [1001]
    # someone else changes 1005 after the edit: undo must keep their work
    edit_user_labels(project, [1005], add=["fog"], note="theirs")
    undo_user_labels(project, edit)
    table = read_user_labels(project).set_index("image_id")
    assert table.loc[1001, "tags"] == "snow" and table.loc[1001, "note"] == "first"
    assert table.loc[1005, "tags"] == "fog" and table.loc[1005, "note"] == "theirs"


def test_undo_keeps_tags_that_were_already_there(project):
    edit_user_labels(project, [1001], add=["snow"])
    edit = edit_user_labels(project, [1001, 1002], add=["snow"])
    undo_user_labels(project, edit)
    assert read_user_labels(project).set_index("image_id")["tags"].to_dict() == {1001: "snow"}


def test_labels_flow_into_filters(project):
    edit_user_labels(project, [1003, 1004], add=["Snow day"])
    samples = sample_table(project)
    assert samples["tag_snow_day"].sum() == 2
    picked = select(samples, "tag_snow_day and cloud_cover >= 0")
    assert sorted(picked["image_id"]) == [1003, 1004]
    assert len(select(samples, "not tag_snow_day")) == 18


def _add_many(root: str, tag: str, count: int) -> None:
    for k in range(count):
        edit_user_labels(root, [1000 + (k % 5)], add=[f"{tag}{k}"])


def test_concurrent_processes_lose_nothing(project):
    ctx = mp.get_context("fork")
    procs = [ctx.Process(target=_add_many, args=(str(project.root), tag, 12)) for tag in ("a", "b")]
    for p in procs:
        p.start()
    for p in procs:
        p.join(60)
        assert p.exitcode == 0
    table = read_user_labels(project)
    tags = {t for cell in table["tags"] for t in parse_tags(cell)}
    assert tags == {f"{tag}{k}" for tag in ("a", "b") for k in range(12)}


def test_corrupt_file_is_reported_and_never_overwritten(project):
    path = project.path("user_labels")
    garbage = b"PAR1 this is not a parquet file"
    path.write_bytes(garbage)
    with pytest.raises(UserLabelsError, match=r"user_labels\.parquet: cannot read the user labels.*untouched"):
        read_user_labels(project)
    with pytest.raises(UserLabelsError, match="user_labels.parquet"):
        edit_user_labels(project, [1001], add=["snow"])
    assert path.read_bytes() == garbage


def test_wrong_columns_are_a_clear_error(project):
    pd.DataFrame({"image_id": [1], "label": ["x"]}).to_parquet(project.path("user_labels"))
    with pytest.raises(UserLabelsError, match="missing column.*tags"):
        read_user_labels(project)
    with pytest.raises(UserLabelsError, match="appears more than once"):
        write_user_labels(project, pd.DataFrame({"image_id": [1, 1], "tags": ["a", "b"], "note": ["", ""],
                                                 "updated": [pd.Timestamp.now(tz="UTC")] * 2}))


# -- tags follow the photo ----------------------------------------------------------------------------------

def _photos(folder, names_hours):
    from datetime import datetime

    from .test_catalog import _jpeg

    for k, (name, hour) in enumerate(names_hours):
        _jpeg(folder / name, datetime(2024, 6, 1, hour), "+02:00", seed=10 + k)


def _tagged(project):
    table = sample_table(project)
    return sorted(table.loc[table["tag_snow"], "image"]) if "tag_snow" in table else []


def test_tags_follow_their_photo_after_a_rebuilt_catalog(tmp_path):
    from ptl_core.catalog import ingest
    from ptl_core.project import Project

    photos, root = tmp_path / "photos", tmp_path / "p"
    _photos(photos, [("a.jpg", 8), ("b.jpg", 9), ("c.jpg", 10)])
    ingest(photos, root)
    project = Project(root)
    b = int(project.read("catalog").set_index("image").loc["b.jpg", "image_id"])
    edit_user_labels(project, [b], add=["snow"], note="first snow")
    row = read_user_labels(project).iloc[0]
    assert row["image"] == "b.jpg" and len(row["sha1"]) == 40  # the photo's identity is stored with the tag

    # the catalog is rebuilt (the recovery from a corrupt one) and a new photo sorts first: ids shift
    project.path("catalog").unlink()
    _photos(photos, [("early.jpg", 6)])
    report = ingest(photos, root)
    assert project.read("catalog").set_index("image").loc["b.jpg", "image_id"] != b
    assert _tagged(project) == ["b.jpg"]
    assert any("followed their photo" in w for w in report.warnings)
    assert sample_table(project).set_index("image").loc["b.jpg", "note"] == "first snow"

    # the photo goes away: the row is kept (nothing a person wrote is dropped) and named
    (photos / "b.jpg").rename(tmp_path / "b.jpg")
    project.path("catalog").unlink()
    report = ingest(photos, root)
    assert any("tags of b.jpg kept" in w for w in report.warnings)
    kept = read_user_labels(project)
    assert kept["image_id"].tolist() == [-1] and kept["tags"].tolist() == ["snow"]
    assert _tagged(project) == []
    # ... and comes back: attached again
    (tmp_path / "b.jpg").rename(photos / "b.jpg")
    report = ingest(photos, root)
    assert any("attached again" in w for w in report.warnings)
    assert _tagged(project) == ["b.jpg"]


def test_an_older_table_gets_its_identity_from_the_catalog_it_was_made_for(tmp_path):
    from ptl_core.catalog import ingest
    from ptl_core.project import Project

    photos, root = tmp_path / "photos", tmp_path / "p"
    _photos(photos, [("a.jpg", 8), ("b.jpg", 9)])
    ingest(photos, root)
    project = Project(root)
    b = int(project.read("catalog").set_index("image").loc["b.jpg", "image_id"])
    # a table as earlier versions wrote it: image_id, tags, note, updated only
    pd.DataFrame({"image_id": [b], "tags": ["snow"], "note": [""],
                  "updated": [pd.Timestamp.now(tz="UTC")]}).to_parquet(project.path("user_labels"))
    assert _tagged(project) == ["b.jpg"]
    _photos(photos, [("early.jpg", 6)])
    ingest(photos, root)  # the ids of the old catalog still hold: identities filled in from it
    assert read_user_labels(project).iloc[0]["image"] == "b.jpg"
    project.path("catalog").unlink()
    ingest(photos, root)
    assert _tagged(project) == ["b.jpg"]
