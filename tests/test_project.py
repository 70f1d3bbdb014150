"""The project folder's guards: one lock per kind of writer, full disks, `--out` checks, one message for a
folder without a catalog."""

from __future__ import annotations

import errno
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import pandas as pd
import pytest

from ptl_core.cli import main
from ptl_core.project import (
    DiskFullError,
    Project,
    ProjectBusyError,
    ProjectError,
    atomic_write_bytes,
    atomic_write_parquet,
    check_output_path,
)

REPO = Path(__file__).resolve().parents[1]


@pytest.fixture
def project(tmp_path):
    images = tmp_path / "photos"
    images.mkdir()
    proj = Project.create(tmp_path / "proj", images)
    proj.write("catalog", pd.DataFrame({"image_id": [0], "image": ["a.jpg"]}))
    return proj


def _hold(project: Project, scope: str = "project", step: str = "register"):
    """A separate process holding one of the project's locks until its stdin closes."""
    code = ("import sys; from ptl_core.project import Project\n"
            f"p = Project({str(project.root)!r})\n"
            f"with p.lock({step!r}, scope={scope!r}):\n"
            "    print('held', flush=True); sys.stdin.read()\n")
    proc = subprocess.Popen([sys.executable, "-c", code, "fake", "register", "P"], stdin=subprocess.PIPE,
                            stdout=subprocess.PIPE, text=True, env={**os.environ, "PYTHONPATH": str(REPO)})
    assert proc.stdout.readline().strip() == "held"
    return proc


def test_a_second_writer_names_the_holder_and_exits_non_zero(project, capsys):
    holder = _hold(project)
    try:
        info = json.loads((project.root / ".ptl.lock.json").read_text())
        assert info["pid"] == holder.pid and info["step"] == "register" and info["since"]
        for argv in (["register", str(project.root)], ["labels", str(project.root), "--offline"],
                     ["stitch", str(project.root)]):
            assert main(argv) == 1
            err = capsys.readouterr().err
            assert f"process {holder.pid}" in err and "register" in err and "is writing this project" in err
            assert "since" in err and len(err.strip().splitlines()) == 1
        with pytest.raises(ProjectBusyError, match=f"process {holder.pid}"):
            with project.lock("ingest"):
                pass
        # another kind of writer is not held up: time splatting and user labels have their own locks
        with project.lock("splat train", scope="splat"), project.lock("labels", scope="user_labels"):
            pass
    finally:
        holder.stdin.close()
        holder.wait(30)
    with project.lock("register"):  # released with the process
        assert (project.root / ".ptl.lock.json").exists()
    assert not (project.root / ".ptl.lock.json").exists()


def test_lock_is_reentrant_in_a_thread_and_exclusive_between_threads(project):
    errors = []
    inside = threading.Event()
    leave = threading.Event()

    def other():
        try:
            with project.lock("stitch"):
                pass
        except ProjectBusyError as exc:
            errors.append(str(exc))

    with project.lock("register"), project.lock("register (nested)"):
        t = threading.Thread(target=other)
        t.start()
        t.join(10)
    assert errors and "this process" in errors[0]
    del inside, leave


def test_user_labels_lock_waits_instead_of_failing(project):
    from ptl_core.user_labels import edit_user_labels, read_user_labels

    holder = _hold(project, scope="user_labels", step="edit user labels")
    done = []
    t = threading.Thread(target=lambda: done.append(edit_user_labels(project, [0], add=["snow"])))
    t.start()
    time.sleep(0.5)
    assert not done  # waiting for the other writer
    holder.stdin.close()
    holder.wait(30)
    t.join(30)
    assert read_user_labels(project)["tags"].tolist() == ["snow"]


def test_user_labels_import_without_fcntl(tmp_path):
    # the POSIX-only fcntl made filters, widgets and `ptl timelapse` unimportable on Windows
    code = ("import sys; sys.modules['fcntl'] = None\n"
            "import ptl_core.user_labels, ptl_core.filters, ptl_core.project\n"
            "print('ok')\n")
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": str(REPO)})
    assert r.returncode == 0 and r.stdout.strip() == "ok", r.stderr


# -- full disks --------------------------------------------------------------------------------------------

def test_atomic_writes_on_a_full_disk_name_the_file_and_keep_the_old_one(tiny_disk):
    disk = tiny_disk("64k")
    target = disk / "table.parquet"
    atomic_write_bytes(target, b"old contents")
    with pytest.raises(DiskFullError) as err:
        atomic_write_bytes(target, os.urandom(400_000))
    assert str(err.value) == f"no space left on device while writing {target}"
    assert err.value.errno == errno.ENOSPC
    assert target.read_bytes() == b"old contents"
    assert sorted(p.name for p in disk.iterdir()) == ["table.parquet"]  # no temporary file left behind
    with pytest.raises(DiskFullError, match="while writing .*big.parquet"):
        atomic_write_parquet(pd.DataFrame({"x": [os.urandom(100).hex() for _ in range(2000)]}), disk / "big.parquet")
    assert sorted(p.name for p in disk.iterdir()) == ["table.parquet"]


def test_disk_full_from_any_writer_is_one_line(tmp_path, monkeypatch):
    # a writer that fails with ENOSPC deep inside a library (monkeypatched: no tmpfs needed)
    def writer(tmp):
        Path(tmp).write_bytes(b"partial")
        raise OSError(errno.ENOSPC, "No space left on device")

    from ptl_core.project import atomic_write_with

    (tmp_path / "out.bin").write_bytes(b"good")
    with pytest.raises(DiskFullError, match=r"^no space left on device while writing .*out\.bin$"):
        atomic_write_with(tmp_path / "out.bin", writer)
    assert (tmp_path / "out.bin").read_bytes() == b"good"
    assert [p.name for p in tmp_path.iterdir()] == ["out.bin"]


# -- --out, missing catalogs, files for folders -------------------------------------------------------------

@pytest.mark.parametrize("name", ["user_labels.parquet", "catalog.parquet", "labels.parquet", "project.json",
                                  "colmap.db", "panoramas.parquet", "graph/edges.parquet", "splat/model.pt",
                                  "panoramas/session_000000.jpg", "calibration.json"])
def test_out_never_names_a_project_file(project, name):
    (project.root / name).parent.mkdir(parents=True, exist_ok=True)
    (project.root / name).write_bytes(b"a person's work")
    with pytest.raises(ProjectError, match="is part of the project"):
        check_output_path(project.root / name)
    assert (project.root / name).read_bytes() == b"a person's work"


def test_out_checks_of_every_command(project, tmp_path, capsys):
    labels = project.root / "user_labels.parquet"
    labels.write_bytes(b"tags")
    cases = [
        ["register", str(project.root), "--out", str(labels)],
        ["register", str(project.root), "--out", str(project.root / "catalog.parquet")],
        ["timelapse", str(project.root), "--out", str(project.root / "splat" / "t.mp4")],
        ["timelapse", str(project.root), "--out", "/nonexistent/dir/x.mp4"],
        ["calibrate", "--fx", "1", "--fy", "1", "--cx", "1", "--cy", "1", "--size", "4x4", "--out", str(labels)],
        ["splat", "render", str(project.root), "--like", "0", "--out", str(project.root / "panoramas.parquet")],
        ["splat", "export", str(project.root), "--out", str(project.root / "graph")],
    ]
    for argv in cases:
        assert main(argv) == 1, argv
        err = capsys.readouterr().err
        assert "is part of the project" in err or "does not exist" in err, (argv, err)
    assert labels.read_bytes() == b"tags"
    assert not Path("/nonexistent").exists()
    # its own outputs are fine: calibration.json in a project, a file whose folder's parent exists
    assert main(["calibrate", "--fx", "1", "--fy", "1", "--cx", "1", "--cy", "1", "--size", "4x4",
                 "--out", str(project.root / "calibration.json")]) == 0
    out = check_output_path(tmp_path / "new folder" / "x.mp4")
    assert out.parent.is_dir()
    with pytest.raises(ProjectError, match="is a folder, not a file"):
        check_output_path(tmp_path)


def test_every_step_says_the_same_about_a_folder_without_a_catalog(tmp_path, capsys):
    empty = tmp_path / "not a project"
    empty.mkdir()
    steps = [["labels", str(empty), "--offline"], ["register", str(empty)], ["stitch", str(empty)],
             ["timelapse", str(empty), "--out", str(tmp_path / "t.mp4")], ["splat", "train", str(empty)],
             ["splat", "export", str(empty)]]
    messages = set()
    for argv in steps:
        assert main(argv) == 1, argv
        err = capsys.readouterr().err.strip()
        messages.add(err.split(": error: ", 1)[1])
    assert messages == {f"{empty}: no catalog here; run `ptl ingest IMAGES_DIR {empty}` first"}
    assert not any(empty.iterdir())  # nothing was written into it


def test_a_file_given_for_a_folder_is_named(tmp_path, capsys):
    f = tmp_path / "photo.jpg"
    f.write_bytes(b"x")
    assert main(["ingest", str(f), str(tmp_path / "p")]) == 1
    assert f"{f} is a file, not a folder" in capsys.readouterr().err
    (tmp_path / "photos").mkdir()
    assert main(["ingest", str(tmp_path / "photos"), str(f)]) == 1
    assert f"{f} is a file, not a folder" in capsys.readouterr().err
    for argv in (["register", str(f)], ["labels", str(f)], ["stitch", str(f)]):
        assert main(argv) == 1
        assert f"{f} is a file, not a folder" in capsys.readouterr().err
