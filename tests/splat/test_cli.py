"""`ptl splat` on a small project folder: train with held-out sessions, render like a session, export."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pandas as pd
import pytest

from ptl_core.cli import main
from ptl_core.images import linear_to_srgb
from ptl_core.project import Project
from ptl_core.splat.data import moving_shadow_scene
from ptl_core.splat.export import read_export


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    root = tmp_path_factory.mktemp("splat_cli")
    (root / "images").mkdir()
    proj = Project.create(root / "proj", root / "images")
    data, _, _ = moving_shadow_scene(n_images=8, height=24, width=32, seed=3)
    proj.panoramas_dir.mkdir(parents=True, exist_ok=True)
    rows, labels = [], []
    for i in range(len(data)):
        rgb = (linear_to_srgb(np.clip(data.images[i], 0, 1)) * 255 + 0.5).astype(np.uint8)
        cv2.imwrite(str(proj.panoramas_dir / f"session_{i:04d}.png"), rgb[..., ::-1])
        cv2.imwrite(str(proj.panoramas_dir / f"session_{i:04d}_alpha.png"), data.masks[i].astype(np.uint8) * 255)
        rows.append({"session": i, "file": f"panoramas/session_{i:04d}.png",
                     "alpha_file": f"panoramas/session_{i:04d}_alpha.png",
                     "time": pd.Timestamp("2026-01-01", tz="UTC") + pd.Timedelta(days=365 * data.labels["t"][i]),
                     **{f"h{k}": float(v) for k, v in enumerate(np.eye(3).ravel())},
                     "width": 32, "height": 24, "settings_hash": "x"})
        lab = data.labels.iloc[i]
        labels.append({"image_id": i, "session": i, "sun_azimuth": lab.sun_azimuth, "sun_altitude": lab.sun_altitude,
                       "t": lab.t, "cloud_cover": lab.cloud_cover, "lat": 47.0, "lon": 8.0})
    proj.write("panoramas", pd.DataFrame(rows))
    proj.write("labels", pd.DataFrame(labels))
    return proj


def test_train_holds_out_sessions_then_render_and_export(project, tmp_path, capsys):
    rc = main(["splat", "train", str(project.root), "--size", "32", "--gaussians", "200", "--iterations", "30",
               "--holdout", "2,5"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "held-out splat" in out
    report = json.loads((project.splat_dir / "report.json").read_text())
    assert report["holdout"] == [2, 5]
    assert 2 not in report["training_sessions"] and 5 not in report["training_sessions"]
    assert len(report["training_sessions"]) == 6
    assert not (project.splat_dir / "checkpoint.pt").exists()  # finished runs leave no checkpoint behind
    meta = read_export(project.splat_dir / "export")
    assert meta["canvas"] == {"width": 32, "height": 24}
    for part in ("image", "shading"):
        png = tmp_path / f"{part}.png"
        assert main(["splat", "render", str(project.root), "--like", "2", "--out", str(png), "--part", part]) == 0
        img = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
        assert img.shape[:2] == (24, 32)
        assert img.std() > 0
    assert main(["splat", "render", str(project.root), "--like", "99", "--out", str(tmp_path / "x.png")]) == 1
    assert "no session 99" in capsys.readouterr().err


def test_missing_device_and_foreign_model_are_one_line_errors(project, tmp_path, capsys):
    import torch

    if not torch.cuda.is_available():
        rc = main(["splat", "train", str(project.root), "--size", "32", "--gaussians", "50", "--iterations", "2",
                   "--device", "cuda"])
        assert rc == 1
        assert "CUDA is not available" in capsys.readouterr().err
    other = Project.create(tmp_path / "other", tmp_path / "imgs")
    other.splat_dir.mkdir(parents=True)
    model = project.splat_dir / "model.pt"
    if model.exists():
        (other.splat_dir / "model.pt").write_bytes(model.read_bytes())
        assert main(["splat", "export", str(other.root)]) == 1
        assert "another project" in capsys.readouterr().err


def test_train_with_reflectance_over_cloud_cover_renders_like_a_session(project, tmp_path, capsys):
    rc = main(["splat", "train", str(project.root), "--size", "32", "--gaussians", "200", "--iterations", "20",
               "--reflectance-labels", "t,cloud_cover", "--restart"])
    assert rc == 0
    meta = read_export(project.splat_dir / "export")
    assert meta["labels"]["reflectance"]["names"] == ["t", "cloud_cover"]
    png = tmp_path / "like.png"
    assert main(["splat", "render", str(project.root), "--like", "3", "--out", str(png)]) == 0
    assert cv2.imread(str(png)).shape[:2] == (24, 32)
    with pytest.raises(SystemExit):
        main(["splat", "train", str(project.root), "--reflectance-labels", "cloud_cover"])
    assert "t first" in capsys.readouterr().err


def test_train_with_rgb_shading_exports_three_shading_channels(project, tmp_path, capsys):
    rc = main(["splat", "train", str(project.root), "--size", "32", "--gaussians", "200", "--iterations", "20",
               "--shading-channels", "3", "--ssim-weight", "0.5", "--restart"])
    assert rc == 0
    meta = read_export(project.splat_dir / "export")
    assert meta["sets"]["shading"]["channels"] == 3 and meta["arrays"]["shading"]["amp"].shape[1] == 3
    report = json.loads((project.splat_dir / "report.json").read_text())
    assert report["options"]["shading_channels"] == 3 and report["options"]["ssim_weight"] == 0.5
    png = tmp_path / "shading.png"
    assert main(["splat", "render", str(project.root), "--like", "3", "--part", "shading", "--out", str(png)]) == 0
    assert cv2.imread(str(png)).shape == (24, 32, 3)
    with pytest.raises(SystemExit):
        main(["splat", "train", str(project.root), "--shading-channels", "2"])
    assert "invalid choice" in capsys.readouterr().err


def test_prior_in_days_reads_capture_times_from_the_catalog(project, caplog):
    from ptl_core.splat.data import load_project

    assert load_project(project, long_side=32).capture_days is None  # no catalog yet
    labels = project.read("labels")
    times = [pd.Timestamp("2026-01-01", tz="UTC") + pd.Timedelta(days=365 * t) for t in labels["t"]]
    # two images in session 0, one of them without a time: the session keeps the other's
    catalog = pd.DataFrame({"image_id": list(range(len(labels))) + [99],
                            "session": labels["session"].tolist() + [0], "time": times + [pd.NaT]})
    project.write("catalog", catalog)
    data = load_project(project, long_side=32)
    assert np.allclose(data.capture_days, 365 * (data.labels["t"] - data.labels["t"].min()), atol=1e-6)
    rc = main(["splat", "train", str(project.root), "--size", "32", "--gaussians", "200", "--iterations", "20",
               "--prior-days", "30", "--prior-lowpass", "0.05", "--shading-chroma", "0.2", "--prior-decay", "0.1",
               "--restart"])
    assert rc == 0
    report = json.loads((project.splat_dir / "report.json").read_text())
    opts = report["options"]
    chosen = (opts["reflectance_prior_days"], opts["reflectance_prior_lowpass"], opts["shading_chroma"],
              opts["prior_decay"])
    assert chosen == (30, 0.05, 0.2, 0.1)
    assert "no capture times" not in caplog.text
