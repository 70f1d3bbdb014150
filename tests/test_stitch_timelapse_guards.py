"""What stitching and the time-lapse keep and refuse: earlier panoramas of sessions that fail now, option
values, output folders, full disks."""

from __future__ import annotations

import pytest

from ptl_core import stitch as st
from ptl_core import timelapse as tl
from ptl_core.cli import main
from ptl_core.project import DiskFullError
from tests.test_stitch_helpers import make_project


@pytest.fixture
def stitched(tmp_path):
    sp = make_project(tmp_path, n_sessions=3, per_session=2, image_size=(96, 72))
    st.Stitcher(output=st.OutputOptions(format="png")).run(sp.project, progress=False)
    return sp


def test_force_keeps_the_earlier_panorama_of_a_session_that_fails_now(stitched):
    project = stitched.project
    before = project.read("panoramas").set_index("session")
    for name in stitched.truth.loc[stitched.truth["session"] == 1, "image"]:
        project.image_path(name).unlink()  # session 1's photos are gone: it cannot be stitched again
    report = st.Stitcher(output=st.OutputOptions(format="png")).run(project, force=True, progress=False)
    assert 1 in report.failed and "kept the earlier panorama" in report.failed[1] and report.kept == [1]
    after = project.read("panoramas").set_index("session")
    assert sorted(after.index) == [0, 1, 2]  # still listed, with its files
    assert after.loc[1, "file"] == before.loc[1, "file"] and (project.root / after.loc[1, "file"]).exists()
    assert sorted(report.stitched) == [0, 2]


@pytest.mark.parametrize("argv, message", [
    (["--fps", "0"], "argument --fps: expected a positive number, not '0'"),
    (["--fps", "-5"], "argument --fps: expected a positive number"),
    (["--fps", "nan"], "argument --fps: expected a positive number"),
    (["--width", "3"], "argument --width: expected a frame width in pixels of at least 16"),
    (["--even", "0"], "argument --even: expected a whole number >= 1"),
    (["--segment-frames", "-1"], "argument --segment-frames: expected a number of frames of at least 0"),
])
def test_timelapse_options_are_checked(stitched, tmp_path, capsys, argv, message):
    with pytest.raises(SystemExit) as exc:
        main(["timelapse", str(stitched.project.root), "--out", str(tmp_path / "t.mp4"), *argv])
    assert exc.value.code == 2 and message in capsys.readouterr().err
    assert not (tmp_path / "t.mp4").exists()
    with pytest.raises(ValueError, match="TimelapseOptions.fps=0"):
        tl.TimelapseOptions(fps=0)
    with pytest.raises(ValueError, match="TimelapseOptions.width=3"):
        tl.TimelapseOptions(width=3)


def test_timelapse_output_folders(stitched, tmp_path, capsys):
    root = stitched.project.root
    assert main(["timelapse", str(root), "--out", "/nonexistent/dir/x.mp4", "--quiet"]) == 1
    assert "the folder /nonexistent does not exist" in capsys.readouterr().err
    assert not __import__("os").path.exists("/nonexistent")
    # the file's own folder is made when the folder above it exists
    assert main(["timelapse", str(root), "--out", str(tmp_path / "videos" / "x.gif"), "--quiet"]) == 0
    assert (tmp_path / "videos" / "x.gif").is_file()


def test_timelapse_on_a_full_disk_is_one_line_and_writes_nothing(stitched, tiny_disk, capsys):
    disk = tiny_disk("64k")
    out = disk / "t.mp4"
    out.write_bytes(b"an earlier video")
    free = __import__("shutil").disk_usage(disk).free
    (disk / "filler").write_bytes(b"\0" * max(0, free - 4096))  # the disk is all but full
    assert main(["timelapse", str(stitched.project.root), "--out", str(out), "--fps", "2", "--quiet"]) == 1
    err = capsys.readouterr().err.strip()
    assert err == f"ptl timelapse: error: no space left on device while writing {out}"
    assert out.read_bytes() == b"an earlier video"
    assert sorted(p.name for p in disk.iterdir()) == ["filler", "t.mp4"]  # no half-written video
    with pytest.raises(DiskFullError):
        tl.make_timelapse(stitched.project, disk / "u.gif", progress=False)
