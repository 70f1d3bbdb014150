"""The dask.distributed path (``--workers`` / ``--scheduler``) against a one-process run, on a real LocalCluster.

The synthetic time-lapse of tests/registration (exact truth) is registered once in this process and once with
extraction and matching on 2 worker processes; the results must agree. A worker killed while running a task
must not change the result (the scheduler gives the task to another worker), and without dask the flags must
name the extra to install.
"""

from __future__ import annotations

import os
import shutil
import sqlite3
import subprocess
import sys
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from ptl_core.cli import main as cli_main
from ptl_core.homography import H_COLS, apply_homography
from ptl_core.project import Project
from ptl_core.registration import register
from tests.registration.test_registration import VIEW_H, VIEW_W, corner_errors, make_timelapse, small_options

dd = pytest.importorskip("dask.distributed", reason="dask.distributed not installed (pocket-timelapse[distributed])")

REPO = Path(__file__).resolve().parents[1]
CORNERS = np.array([[0, 0], [VIEW_W - 1, 0], [VIEW_W - 1, VIEW_H - 1], [0, VIEW_H - 1]], float)


def _project(root: Path, images: Path, cat: pd.DataFrame) -> Project:
    p = Project.create(root, images)
    p.write("catalog", cat)
    return p


def _corner_gap(a: pd.DataFrame, b: pd.DataFrame) -> float:
    """Largest distance between where two registrations map the corners of the same images (reference px)."""
    a, b = a.set_index("image_id"), b.set_index("image_id").loc[a.index]
    gap = 0.0
    for i in a.index[a["registered"]]:
        ha = a.loc[i, H_COLS].to_numpy(float).reshape(3, 3)
        hb = b.loc[i, H_COLS].to_numpy(float).reshape(3, 3)
        gap = max(gap, float(np.abs(apply_homography(ha, CORNERS) - apply_homography(hb, CORNERS)).max()))
    return gap


def _keypoints_by_name(db: Path) -> dict[str, bytes]:
    con = sqlite3.connect(f"file:{db}?mode=ro", uri=True)
    try:
        return dict(con.execute("SELECT i.name, k.data FROM images i JOIN keypoints k USING (image_id)"))
    finally:
        con.close()


@pytest.fixture(scope="module")
def timelapse(tmp_path_factory):
    folder = tmp_path_factory.mktemp("dist") / "images"
    cat, truth = make_timelapse(folder, n_sessions=4, per_session=3, seed=5)
    return folder, cat, truth


@pytest.fixture(scope="module")
def one_process(timelapse, tmp_path_factory):
    images, cat, truth = timelapse
    p = _project(tmp_path_factory.mktemp("one") / "project", images, cat)
    return p, register(p, small_options())


def test_two_workers_register_like_one_process(timelapse, one_process, tmp_path):
    from ptl_core.distributed import Distributed

    images, cat, truth = timelapse
    p1, r1 = one_process
    p2 = _project(tmp_path / "project", images, cat)
    opt = small_options()
    opt.distributed = Distributed(workers=2)
    r2 = register(p2, opt)
    assert r2.counts["workers"] == 2 and r2.counts["tasks"] >= 4  # extraction and matching really went out
    assert r2.counts["extracted"] == len(cat) and r2.counts["pairs_matched"] == r1.counts["pairs_matched"]
    # the same SIFT bytes for every image, written by the driver under the same names
    assert _keypoints_by_name(p2.colmap_db) == _keypoints_by_name(p1.colmap_db)
    t1, t2 = r1.table, r2.table
    assert t1["registered"].all()
    assert (t1["registered"].to_numpy() == t2["registered"].to_numpy()).all()
    assert r2.reference_image == r1.reference_image
    assert _corner_gap(t1, t2) < 0.01
    assert corner_errors(t2, truth).max() < 2.0
    # the graph the driver wrote is the same
    e1 = pd.read_parquet(p1.graph_dir / "edges.parquet")
    e2 = pd.read_parquet(p2.graph_dir / "edges.parquet")
    assert e1[["image_id1", "image_id2"]].equals(e2[["image_id1", "image_id2"]])


class _KillOnce(dd.WorkerPlugin):
    """Kills the worker process the first time any worker starts a task whose key starts with ``prefix``."""

    def __init__(self, marker: str, prefix: str) -> None:
        self.marker, self.prefix = marker, prefix

    def transition(self, key, start, finish, **kwargs):
        if finish == "executing" and str(key).startswith(self.prefix):
            try:
                fd = os.open(self.marker, os.O_CREAT | os.O_EXCL | os.O_WRONLY)
            except FileExistsError:
                return  # killed once already: let it run
            os.write(fd, str(key).encode())
            os.close(fd)
            os._exit(1)  # the process dies with the task running; its nanny starts a fresh worker


def test_a_killed_worker_is_retried_and_the_result_is_the_same(timelapse, one_process, tmp_path):
    import cloudpickle

    from ptl_core.distributed import Distributed

    images, cat, _ = timelapse
    _, r1 = one_process
    marker = tmp_path / "killed"
    cloudpickle.register_pickle_by_value(sys.modules[__name__])  # workers need not import the tests
    with dd.LocalCluster(n_workers=2, threads_per_worker=1, processes=True, dashboard_address=None) as cluster, \
            dd.Client(cluster) as client:
        plugin = _KillOnce(str(marker), "_match_task")
        (client.register_plugin if hasattr(client, "register_plugin") else client.register_worker_plugin)(plugin)
        p2 = _project(tmp_path / "project", images, cat)
        opt = small_options()
        opt.distributed = Distributed(scheduler=cluster.scheduler_address)
        r2 = register(p2, opt)
    assert marker.exists(), "no worker was killed: the test did not test anything"
    assert marker.read_text().startswith("_match_task")
    assert r2.counts["pairs_matched"] == r1.counts["pairs_matched"]
    assert (r1.table["registered"].to_numpy() == r2.table["registered"].to_numpy()).all()
    assert _corner_gap(r1.table, r2.table) < 0.01


def test_stitch_with_workers_writes_the_same_panoramas(one_process, tmp_path):
    p1, _ = one_process
    p2 = Project.create(tmp_path / "project", p1.images_dir)
    shutil.copy(p1.path("catalog"), p2.path("catalog"))
    shutil.copy(p1.path("registration"), p2.path("registration"))
    assert cli_main(["stitch", str(p1.root), "--quiet", "--max-size", "600"]) == 0
    assert cli_main(["stitch", str(p2.root), "--quiet", "--max-size", "600", "--workers", "2"]) == 0
    a, b = pd.read_parquet(p1.path("panoramas")), pd.read_parquet(p2.path("panoramas"))
    assert len(a) == 4
    pd.testing.assert_frame_equal(a, b)
    for rel in [*a["file"], *a["alpha_file"]]:
        assert (p1.root / rel).read_bytes() == (p2.root / rel).read_bytes(), rel
    # up to date: nothing is sent out again
    assert cli_main(["stitch", str(p2.root), "--quiet", "--max-size", "600", "--workers", "2"]) == 0


SHIM = """
import sys
for name in ("dask", "dask.distributed", "distributed"):
    sys.modules[name] = None  # as if not installed: importing them raises ImportError
from ptl_core.cli import main
sys.exit(main(sys.argv[1:]))
"""


@pytest.mark.parametrize("argv", [["register", "{p}", "--workers", "2"],
                                  ["stitch", "{p}", "--scheduler", "tcp://127.0.0.1:8786"],
                                  ["run", "--demo", "{p}/demo", "--workers", "2"]])
def test_without_dask_the_flags_name_the_extra(argv, tmp_path):
    (tmp_path / "images").mkdir()
    p = Project.create(tmp_path / "project", tmp_path / "images")
    env = dict(os.environ, PYTHONPATH=os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")]))
    r = subprocess.run([sys.executable, "-c", SHIM, *[a.format(p=p.root) for a in argv]], capture_output=True,
                       text=True, env=env, timeout=120)
    assert r.returncode == 1, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, r.stderr
    assert "pip install 'pocket-timelapse[distributed]'" in lines[0]
    assert not (p.root / "demo").exists() and not p.colmap_db.exists()  # failed before doing any work
