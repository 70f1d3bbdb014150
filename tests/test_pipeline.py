"""`ptl run` end to end on a tiny synthetic time-lapse: every step's output, resumability, truth accuracy."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest

from ptl_core import synthetic
from ptl_core.cli import main as cli_main
from ptl_core.project import Project


@pytest.fixture(scope="module")
def tiny_synth(tmp_path_factory):
    out = tmp_path_factory.mktemp("synth") / "photos"
    synthetic.generate(out, "demo", n_sessions=4, width=320, height=240, night_fraction=0.0, seed=3,
                       secondaries=(1, 2))
    return out


def _corner_error(H_est: np.ndarray, H_true: np.ndarray, w: int, h: int) -> float:
    corners = np.array([[0, 0, 1], [w - 1, 0, 1], [w - 1, h - 1, 1], [0, h - 1, 1]], float).T
    a = H_est @ corners
    b = H_true @ corners
    return float(np.linalg.norm(a[:2] / a[2] - b[:2] / b[2], axis=0).max())


def test_ptl_run_end_to_end(tiny_synth, tmp_path, capsys):
    project_dir = tmp_path / "project"
    code = cli_main(["run", str(tiny_synth / "images"), str(project_dir), "--no-splat", "--quiet",
                     "--weather-file", str(tiny_synth / "weather_hourly.csv.gz"), "--max-image-size", "320"])
    out = capsys.readouterr().out
    assert code == 0, out
    proj = Project(project_dir)
    cat = proj.read("catalog")
    truth = synthetic.load_truth(tiny_synth)
    assert len(cat) == len(truth)
    # sessions and primaries recovered exactly
    merged = cat.merge(truth, on="image", suffixes=("", "_true"))
    assert (merged.groupby("session")["session_true"].nunique() == 1).all()
    assert (merged["is_primary"] == merged["is_primary_true"]).all()
    labels = proj.read("labels")
    assert labels["cloud_cover"].notna().all() and labels["sun_altitude"].notna().all()
    reg = proj.read("registration")
    assert reg["registered"].all()
    # registration against the synthetic truth: image -> reference = inv(H_ref_true) @ H_img_true
    ref = reg["reference"].iloc[0]
    t = truth.set_index("image")
    Ht = {name: synthetic.truth_homography(t.loc[name]) for name in t.index}
    errors = []
    for r in reg.itertuples():
        H = np.array([getattr(r, f"h{k}") for k in range(9)]).reshape(3, 3)
        H_true = np.linalg.inv(Ht[ref]) @ Ht[r.image]
        errors.append(_corner_error(H, H_true / H_true[2, 2], 320, 240))
    # every session within 2 px of the truth (the bar), sub-pixel typically
    assert np.median(errors) < 0.5 and max(errors) < 2.0, errors
    panos = proj.read("panoramas")
    assert sorted(panos["session"]) == sorted(cat["session"].unique())
    video = project_dir / "timelapse.mp4"
    import av

    with av.open(str(video)) as container:
        n_frames = sum(1 for _ in container.decode(video=0))
    assert n_frames == cat["session"].nunique()
    assert "results:" in out and str(video) in out

    # re-running does no new work and changes nothing
    before = pd.read_parquet(proj.path("registration"))
    code = cli_main(["run", str(tiny_synth / "images"), str(project_dir), "--no-splat", "--quiet",
                     "--weather-file", str(tiny_synth / "weather_hourly.csv.gz"), "--max-image-size", "320"])
    out = capsys.readouterr().out
    assert code == 0
    assert "0 new" in out and "0 matched now" in out
    after = proj.read("registration")
    np.testing.assert_allclose(after[[f"h{k}" for k in range(9)]].to_numpy(),
                               before[[f"h{k}" for k in range(9)]].to_numpy(), atol=1e-6)


def test_ptl_run_needs_two_paths(capsys):
    assert cli_main(["run", "only_one"]) == 1
    assert "IMAGES_DIR PROJECT_DIR" in capsys.readouterr().err
