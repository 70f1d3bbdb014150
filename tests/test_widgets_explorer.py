"""SampleExplorer, Python side: traits, binary serialisation, selection both ways, thumbnails; the JS typechecks."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from ipywidgets.widgets.widget import _remove_buffers

sys.path.insert(0, str(Path(__file__).resolve().parent / "browser"))
from sample_data import make_project, sample_tables  # noqa: E402

from ptl_core.filters import FilterError  # noqa: E402
from ptl_core.user_labels import edit_user_labels  # noqa: E402
from ptl_widgets._util import ThumbnailServer, as_id_array, ids_from_json, pack_column, thumbnail_path  # noqa: E402
from ptl_widgets.explorer import SampleExplorer  # noqa: E402

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture()
def project(tmp_path):
    return make_project(tmp_path, n=40, n_images=10)


def test_loads_project_views_and_columns(project):
    ex = SampleExplorer(project.root)
    assert ex.n == 40
    assert ex.views == [["day_of_year", "time_of_day"], ["sun_azimuth", "sun_altitude"], ["time", "session"]]
    assert {"cloud_cover", "registered"} <= set(ex.histograms)
    assert ex.color_by == "cloud_cover"
    ids = np.frombuffer(ex.columns["image_id"]["data"], "<f8")
    assert ids.tolist() == ex.table["image_id"].tolist()
    # a Project object and a DataFrame work too
    assert SampleExplorer(project).n == 40
    catalog, labels = sample_tables(15)
    assert SampleExplorer(catalog.merge(labels.drop(columns=["session", "lat", "lon"]), on="image_id")).n == 15


def test_tags_become_histograms_and_colourable(project):
    edit_user_labels(project, [1001, 1002], add=["snow"])
    ex = SampleExplorer(project.root, color_by="tag_snow")
    assert "tag_snow" in ex.histograms and ex.color_by == "tag_snow"
    col = ex.columns["tag_snow"]
    codes = np.frombuffer(col["codes"], "<i4")
    assert col["categories"] == ["False", "True"] and codes.sum() == 2


def test_columns_are_binary_buffers_not_json_lists():
    catalog, labels = sample_tables(50_000)
    df = catalog.merge(labels.drop(columns=["session", "lat", "lon"]), on="image_id")
    ex = SampleExplorer(df)
    ex.select(df["image_id"].iloc[::2])
    state = ex.get_state()
    stripped, _paths, buffers = _remove_buffers(state)
    text = json.dumps(stripped)
    # 50k samples x ~20 columns travel as buffers; the JSON part holds only names and categories
    assert sum(b.nbytes if isinstance(b, memoryview) else len(b) for b in buffers) > 50_000 * 4 * 10
    assert len(text) < 200_000, len(text)
    assert ["selected_ids"] in _paths
    sel = np.frombuffer(state["selected_ids"], "<i8")
    assert sel.tolist() == sorted(df["image_id"].iloc[::2])


def test_pack_column_types():
    t = pd.Series(pd.to_datetime(["2024-01-01T00:00:00Z", None], utc=True))
    p = pack_column(t)
    ms = np.frombuffer(p["data"], "<f8")
    assert p["time"] and ms[0] == pd.Timestamp("2024-01-01", tz="UTC").value / 1e6 and np.isnan(ms[1])
    p = pack_column(pd.Series([True, False, True]))
    assert p["kind"] == "cat" and np.frombuffer(p["codes"], "<i4").tolist() == [1, 0, 1]
    p = pack_column(pd.Series(["b", None, "a"]))
    assert p["categories"] == ["a", "b"] and np.frombuffer(p["codes"], "<i4").tolist() == [1, -1, 0]
    p = pack_column(pd.Series([1.5, np.nan]))
    assert p["dtype"] == "float32" and np.isnan(np.frombuffer(p["data"], "<f4")[1])
    assert pack_column(pd.Series([[1], [2]])) is None


def test_selection_from_python_and_from_browser(project):
    ex = SampleExplorer(project.root)
    got = ex.select("cloud_cover >= 50 and time_of_day < 12")
    want = ex.table.query("cloud_cover >= 50 and time_of_day < 12")["image_id"].sort_values().to_numpy()
    assert np.array_equal(got, want) and np.array_equal(ex.selected["image_id"].sort_values(), want)
    ex.select([1005, 1003, 1003, 99999])  # unknown ids dropped, duplicates merged, sorted
    assert ex.selected_ids.tolist() == [1003, 1005]
    # what the browser sends: int64 bytes as a memoryview
    ex.set_state({"selected_ids": memoryview(np.array([1010, 1001], "<i8").tobytes())})
    assert ex.selected_ids.tolist() == [1001, 1010]
    assert sorted(ex.selected["image_id"]) == [1001, 1010]
    ex.clear()
    assert len(ex.selected) == 0
    with pytest.raises(FilterError):
        ex.select("no_such_column > 3")
    with pytest.raises(Exception, match="boolean mask"):
        ex.selected_ids = np.ones(40, bool)


def test_id_conversions():
    assert as_id_array([3, 1, 2, 3]).tolist() == [1, 2, 3]
    assert as_id_array(np.array([2.0, 1.0])).dtype == np.int64
    with pytest.raises(ValueError, match="whole numbers"):
        as_id_array([1.5])
    assert ids_from_json(None).size == 0
    assert ids_from_json(np.array([7, 5], "<i8").tobytes()).tolist() == [5, 7]


def test_thumbnails_made_once_and_cached(project, caplog):
    catalog = project.read("catalog").set_index("image_id")
    server = ThumbnailServer(project, catalog["image"], size=64)
    msg, buffers = server.reply([1000, 1001, 1035])  # 1035 has no image file
    assert msg == {"type": "thumbnails", "ids": [1000, 1001, 1035], "has": [True, True, False]}
    assert len(buffers) == 2 and all(b[:2] == b"\xff\xd8" for b in buffers)  # JPEG
    cached = thumbnail_path(project, 1000, 64)
    assert cached.exists() and cached.parent.parent == project.thumbnails_dir
    mtime = cached.stat().st_mtime_ns
    msg2, again = server.reply([1000])
    assert again[0] == buffers[0] and cached.stat().st_mtime_ns == mtime
    assert "img_00035.jpg: file not found" in caplog.text
    from PIL import Image

    with Image.open(cached) as im:
        assert max(im.size) == 64


def test_missing_build_message(monkeypatch, tmp_path):
    """Without a bundle the module still imports; the widget's output and a warning say how to build it."""
    from ptl_widgets import _util

    assert _util.esm_file("explorer") == _util.STATIC_DIR / "explorer.js"  # a Path: anywidget's HMR watches it
    monkeypatch.setattr(_util, "STATIC_DIR", tmp_path)
    with pytest.warns(RuntimeWarning, match="npm ci && npm run build") as warned:
        esm = _util.esm_file("explorer")
    message = str(warned[0].message)
    assert str(tmp_path / "explorer.js") in message and "Reinstall pocket-timelapse" in message
    assert "repository root" not in message
    assert isinstance(esm, str) and esm.startswith("export default") and json.dumps(message) in esm


def test_typescript_typechecks():
    """`npm run typecheck` (tsc --noEmit over js/) passes."""
    if shutil.which("npm") is None:
        pytest.skip("npm not found (install Node 20)")
    if not (REPO / "node_modules" / "typescript").exists():
        pytest.skip("node_modules absent: run `npm ci` in the repository root")
    r = subprocess.run(["npm", "run", "--silent", "typecheck"], cwd=REPO, capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, r.stdout + r.stderr
