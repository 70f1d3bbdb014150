"""LabelTool, Python side: edits from the browser are saved at once, reopening restores them, two tools on one
project stay consistent, undo, the explorer link, and a damaged label file is reported and kept."""

from __future__ import annotations

import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

sys.path.insert(0, str(Path(__file__).resolve().parent / "browser"))
from sample_data import make_project  # noqa: E402

from ptl_core.user_labels import UserLabelsError, edit_user_labels, read_user_labels  # noqa: E402
from ptl_widgets.explorer import SampleExplorer  # noqa: E402
from ptl_widgets.labeltool import LabelTool, pack_tags  # noqa: E402


@pytest.fixture()
def project(tmp_path):
    return make_project(tmp_path, n=16, n_images=0)


def browser_edit(tool: LabelTool, ids, **content) -> None:
    """What the page sends: a message with the ids as one int64 buffer."""
    tool._on_message(tool, content, [memoryview(np.asarray(ids, "<i8").tobytes())])


def tags_of(tool: LabelTool) -> dict[int, list[str]]:
    t = tool.tags
    offsets = np.frombuffer(t["offsets"], "<i4")
    codes = np.frombuffer(t["codes"], "<i4")
    return {int(i): [t["vocab"][c] for c in codes[offsets[k]:offsets[k + 1]]]
            for k, i in enumerate(tool._ids) if offsets[k + 1] > offsets[k]}


def test_pack_tags_csr():
    labels = pd.DataFrame({"image_id": [2, 5], "tags": ["a,b", "b"], "note": ["hi", ""],
                           "updated": [pd.Timestamp.now(tz="UTC")] * 2})
    packed, notes = pack_tags(np.array([5, 1, 2]), labels)
    offsets = np.frombuffer(packed["offsets"], "<i4").tolist()
    codes = np.frombuffer(packed["codes"], "<i4").tolist()
    assert offsets == [0, 1, 1, 3]
    assert [packed["vocab"][c] for c in codes] == ["b", "a", "b"]
    assert notes == {"2": "hi"}


def test_browser_edits_are_saved_at_once_and_restored(project):
    tool = LabelTool(project.root)
    assert tool.n == 16 and tool.group == "image"
    browser_edit(tool, [1001, 1002], type="edit", add=["Snow"], remove=[])
    assert read_user_labels(project).set_index("image_id")["tags"].to_dict() == {1001: "snow", 1002: "snow"}
    assert tool.status.startswith("saved +snow on 2")
    browser_edit(tool, [1002], type="note", note="first snow")
    browser_edit(tool, [1001], type="edit", add=["night"], remove=["snow"])
    assert tags_of(tool) == {1001: ["night"], 1002: ["snow"]}
    assert tool.notes == {"1002": "first snow"}
    # a new tool (a reopened notebook, a restarted kernel) shows the same
    again = LabelTool(project.root)
    assert tags_of(again) == {1001: ["night"], 1002: ["snow"]} and again.notes == {"1002": "first snow"}
    assert again.quick_tags == ["night", "snow"] or again.quick_tags == ["snow", "night"]


def test_two_tools_stay_consistent_and_undo(project):
    a = LabelTool(project.root)
    b = LabelTool(project.root, group="session")
    a.add_tags([1003], ["fog"])
    assert tags_of(b) == {1003: ["fog"]}
    b.add_tags([1003, 1004], ["snow"])
    assert tags_of(a) == {1003: ["fog", "snow"], 1004: ["snow"]}
    # undo in a undoes a's own change only
    browser_edit(a, [], type="undo")
    assert tags_of(a) == {1003: ["snow"], 1004: ["snow"]} == tags_of(b)
    assert a.undo_depth == 0 and a.undo() is False and "nothing to undo" in a.status
    assert b.undo() is True
    assert read_user_labels(project).empty and tags_of(a) == {}


def test_selection_and_explorer_link(project):
    ex = SampleExplorer(project.root)
    tool = LabelTool(project.root, explorer=ex)
    assert tool.use_filter is False
    ex.select([1002, 1005])
    assert tool.use_filter is True and tool.filter_ids.tolist() == [1002, 1005]
    ex.clear()
    assert tool.use_filter is False
    tool.set_state({"selected_ids": memoryview(np.array([1007, 1006], "<i8").tobytes())})
    assert sorted(tool.selected["image_id"]) == [1006, 1007]


def test_bad_input(project):
    with pytest.raises(TypeError, match="project folder"):
        LabelTool(project.read("catalog"))
    with pytest.raises(ValueError, match="group"):
        LabelTool(project.root, group="day")
    tool = LabelTool(project.root)
    tool.add_tags([424242], ["snow"])  # not in the project
    assert tool.status == "no images selected" and read_user_labels(project).empty
    tool.add_tags([1001], ["!!"])
    assert tool.status.startswith("error:") and "no letters" in tool.status


def test_corrupt_label_file_is_reported_and_kept(project):
    tool = LabelTool(project.root)
    tool.add_tags([1001], ["snow"])
    path = project.path("user_labels")
    damaged = path.read_bytes()[:40]
    path.write_bytes(damaged)
    # an open tool reports the problem and writes nothing
    browser_edit(tool, [1002], type="edit", add=["fog"], remove=[])
    assert tool.status.startswith("error:") and "user_labels.parquet" in tool.status
    assert path.read_bytes() == damaged
    # a new tool refuses to open, naming the file
    with pytest.raises(UserLabelsError, match=r"user_labels\.parquet: cannot read the user labels"):
        LabelTool(project.root)
    assert path.read_bytes() == damaged


def test_sync_picks_up_changes_from_elsewhere(project):
    tool = LabelTool(project.root)
    tool._on_message(tool, {"type": "sync"}, [])
    assert tags_of(tool) == {}
    edit_user_labels(project, [1009], add=["rain"])  # another kernel or process
    tool._on_message(tool, {"type": "sync"}, [])
    assert tags_of(tool) == {1009: ["rain"]}
    assert tool.sync() is False  # nothing new
