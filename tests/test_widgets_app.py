"""The App's Python side: one selection across the four parts (links made in Python; a change the browser made
is left to the browser's link), the filter box, tags reaching the explorer's histograms, the scrubber's step
list and player frames, the explorer's default colour, the themed stylesheet, and `ptl app`'s notebook."""

from __future__ import annotations

import io
import json
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from PIL import Image

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO / "tests" / "browser"))
from sample_data import make_app_project, make_project  # noqa: E402

from ptl_core.user_labels import read_user_labels  # noqa: E402


@pytest.fixture()
def app_project(tmp_path):
    return make_app_project(tmp_path / "p", n=24)


def test_app_links_a_python_selection_to_every_part(app_project):
    from ptl_widgets import App

    app = App(app_project)
    assert [type(p).__name__ for p in app.parts[1:]] == ["SampleExplorer", "LabelTool", "AlignmentGraphView",
                                                        "SplatScrubber"]
    assert app.labels.follow_selection and "no time-splatting model" in app.scrubber.model_status
    app.explorer.select([1003, 1001, 1001, 9999])  # unknown ids are dropped, the rest sorted and unique
    for part in app.parts:
        assert part.selected_ids.tolist() == [1001, 1003]
    app.graph.selected_ids = [1010]
    assert all(p.selected_ids.tolist() == [1010] for p in app.parts)
    app.clear()
    assert all(len(p.selected_ids) == 0 for p in app.parts)


def test_a_selection_from_the_browser_is_left_to_the_browser_link(app_project):
    from ptl_widgets import App

    app = App(app_project)
    # what ipywidgets does with a state message from the page: the property is locked while observers run
    app.labels.set_state({"selected_ids": np.array([1002, 1004], "<i8").tobytes()})
    assert app.labels.selected_ids.tolist() == [1002, 1004]
    assert len(app.explorer.selected_ids) == 0 and len(app.scrubber.selected_ids) == 0


def test_filter_box_selects_and_reports_errors(app_project):
    from ptl_widgets import App

    app = App(app_project, where="session == 2")
    labels = app_project.read("catalog")
    expected = sorted(labels.loc[labels["session"] == 2, "image_id"])
    assert app.graph.selected_ids.tolist() == expected and app.where_status == f"{len(expected)} photos match"
    app.where = "no_such_column > 3"
    assert app.where_status.startswith("error:") and "no_such_column" in app.where_status
    assert app.labels.selected_ids.tolist() == expected  # a bad filter leaves the selection
    with pytest.raises(ValueError, match="unknown sections"):
        App(app_project, collapsed=["nope"])


def test_tags_saved_in_the_app_reach_the_explorer_and_the_filter(app_project):
    from ptl_widgets import App

    app = App(app_project)
    assert "tag_fog" not in app.explorer.histograms
    app.labels.add_tags([1000, 1005], ["Fog"])
    assert read_user_labels(app_project).set_index("image_id").loc[[1000, 1005], "tags"].tolist() == ["fog"] * 2
    assert "tag_fog" in app.explorer.histograms and "tag_fog" in app.explorer.columns
    app.where = "tag_fog"
    assert app.explorer.selected_ids.tolist() == [1000, 1005]
    app.labels.remove_tags([1000, 1005], ["fog"])
    assert "tag_fog" not in app.explorer.histograms


def test_scrubber_steps_and_player_frames(app_project):
    from ptl_widgets.scrubber import SplatScrubber

    sc = SplatScrubber(app_project, require_model=False, frame_size=48)
    cat = app_project.read("catalog")
    sc.selected_ids = [1001, 1002, 1009, 1017]
    steps = sc.steps
    sessions = sorted(cat.set_index("image_id").loc[[1001, 1002, 1009, 1017], "session"].unique())
    assert steps["session"].tolist() == sessions
    assert sum(len(v) for v in steps["image_ids"]) == 4 and steps["has_panorama"].all()
    frames = sc.player_jpegs(steps["session"].tolist(), smooth=0)
    first = np.asarray(Image.open(io.BytesIO(frames[0])))
    assert first.shape == (36, 48, 3)
    assert (app_project.thumbnails_dir / "panoramas_48" / f"session_{sessions[0]:06d}.jpg").exists()
    # smoothing over one step blends neighbours (ptl_core.timelapse): the middle frame differs from its panorama
    smooth = sc.player_jpegs(steps["session"].tolist(), smooth=1.0)
    a = np.asarray(Image.open(io.BytesIO(frames[1]))).astype(float)
    b = np.asarray(Image.open(io.BytesIO(smooth[1]))).astype(float)
    assert b.shape == a.shape and np.abs(a - b).mean() > 5
    sc.remove_step(sessions[0])
    assert sessions[0] not in sc.steps["session"].tolist()
    assert sc.player_jpegs([99999], smooth=0) == [None]  # a session without a panorama


def test_cursor_moves_the_model_to_the_session(tmp_path):
    pytest.importorskip("torch")
    from ptl_widgets.scrubber import SplatScrubber

    project = make_app_project(tmp_path / "p", n=12, model=True)
    sc = SplatScrubber(project)
    cat = project.read("catalog")
    t = cat[cat["session"] == 2]["time"].min()
    sc.step_to(2)
    assert sc.time_ms == pytest.approx(t.value / 1e6)
    cloud = project.read("labels").groupby("session")["cloud_cover"].median()[2]
    assert sc.cloud_cover == pytest.approx(cloud)


def test_explorer_colours_by_a_known_label_and_says_why_a_histogram_is_empty(tmp_path):
    from ptl_widgets import SampleExplorer

    project = make_project(tmp_path / "p", n=20, n_images=0)
    labels = project.read("labels")
    assert SampleExplorer(project).color_by == "cloud_cover"
    project.write("labels", labels.assign(cloud_cover=np.nan, cloud_source="none"))
    ex = SampleExplorer(project)
    assert ex.color_by == "sun_altitude"
    assert ex.histogram_notes == {"cloud_cover": "no cloud cover (offline)"}
    project.write("labels", labels.assign(cloud_cover=np.nan, cloud_source="file:x"))
    assert SampleExplorer(project).histogram_notes == {"cloud_cover": "no cloud cover known"}
    assert SampleExplorer(project, color_by="session").color_by == "session"


def test_stylesheet_is_scoped_and_themed():
    from ptl_widgets import AlignmentGraphView, LabelTool, SampleExplorer, SplatScrubber
    from ptl_widgets.app import App

    css_path = REPO / "js" / "lib" / "widgets.css"
    css = css_path.read_text()
    built = REPO / "ptl_widgets" / "static" / "widgets.css"
    if built.exists():  # every widget loads the one stylesheet (the build's copy of js/lib/widgets.css)
        assert built.read_text() == css
        for cls in (SampleExplorer, LabelTool, AlignmentGraphView, SplatScrubber, App):
            assert str(cls._css) == css, cls
    import re

    body = re.sub(r"/\*.*?\*/", "", css, flags=re.S)
    rules = [r.split("{")[0].strip() for r in body.split("}") if "{" in r]
    assert rules and all(all(part.strip().startswith(".ptl-") for part in r.split(",")) for r in rules), rules
    assert "--jp-layout-color0" in css and "--jp-ui-font-color0" in css and "--vscode-editor-background" in css
    # no fixed colours written into the page head by the bundles any more
    for ts in (REPO / "js").rglob("*.ts"):
        assert "document.head" not in ts.read_text(), ts


def test_ptl_app_notebook_and_command(tmp_path, monkeypatch):
    from ptl_core.commands import app as app_cmd

    nb = app_cmd.app_notebook()
    source = nb["cells"][0]["source"]
    assert "os.environ['PTL_APP_PROJECT']" in source and "App(" in source
    json.dumps(nb)  # plain JSON, valid nbformat 4 shape
    cmd = app_cmd.voila_command(Path("x.ipynb"), 8123, "127.0.0.1", browser=False, theme="dark")
    assert cmd[1:3] == ["-m", "voila"] and "--port=8123" in cmd and "--Voila.ip=127.0.0.1" in cmd
    assert "--no-browser" in cmd and "--theme=dark" in cmd
    from ptl_core.cli import main

    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["app", str(empty), "--no-browser"]) == 1  # no catalog: one clear line, no server


def test_the_same_ids_reach_a_dataframe_table():
    from ptl_widgets._util import as_id_array

    assert as_id_array(pd.DataFrame({"image_id": [3, 1, 3]})).tolist() == [1, 3]
