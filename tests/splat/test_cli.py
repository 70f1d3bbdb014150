"""`ptl splat` on a small project folder: train with held-out sessions, render like a session, export."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pandas as pd
import pytest

from ptl_core.cli import build_parser, main
from ptl_core.commands.splat import train_options
from ptl_core.project import Project
from ptl_core.splat.export import read_export
from ptl_core.splat.options import TrainOptions


def test_train_holds_out_sessions_then_render_and_export(project, tmp_path, capsys):
    rc = main(["splat", "train", str(project.root), "--size", "32", "--gaussians", "200", "--iterations", "30",
               "--holdout", "2,5"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "held-out splat" in out and "residuals.npz" in out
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
    # a held-out session corrected by the training sessions' residuals, at the training size
    fixed = tmp_path / "fixed.png"
    assert main(["splat", "render", str(project.root), "--like", "2", "--out", str(fixed), "--residuals"]) == 0
    assert "residuals" in capsys.readouterr().out
    corrected, plain = (cv2.imread(str(p), cv2.IMREAD_UNCHANGED).astype(float) for p in (fixed, tmp_path / "image.png"))
    assert corrected.shape == plain.shape and np.abs(corrected - plain).mean() > 0.5
    # without residuals.npz (a model trained before it existed) they are fitted on the spot: the same image
    (project.splat_dir / "residuals.npz").unlink()
    refit = tmp_path / "refit.png"
    assert main(["splat", "render", str(project.root), "--like", "2", "--out", str(refit), "--residuals"]) == 0
    capsys.readouterr()
    again = cv2.imread(str(refit), cv2.IMREAD_UNCHANGED).astype(float)
    assert np.abs(again - corrected).mean() < 0.002 * corrected.max()  # float16 on disk, float32 fitted
    assert main(["splat", "render", str(project.root), "--like", "2", "--out", str(fixed), "--residuals",
                 "--part", "shading"]) == 1
    assert "drop --part" in capsys.readouterr().err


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


def _train_args(*flags):
    return build_parser().parse_args(["splat", "train", "PROJECT", *flags])


def test_train_flags_map_onto_the_option_groups_and_keep_their_defaults():
    # No flags: exactly the options' own defaults (the flags' defaults and the dataclasses' agree).
    assert train_options(_train_args()) == TrainOptions()
    opts = train_options(_train_args("--size", "64", "--gaussians", "500", "--iterations", "30", "--seed", "3",
                                     "--threads", "2", "--diagonal", "--moving-mean", "--lr-scale", "0.5",
                                     "--reflectance-labels", "t,cloud_cover", "--shading-channels", "3",
                                     "--ssim-weight", "0.5", "--shading-chroma", "0.2", "--prior-days", "30",
                                     "--prior-lowpass", "0.05", "--prior-decay", "0.1", "--no-latent-cloud",
                                     "--validation-every", "6", "--relight-validation-every", "5"))
    assert (opts.long_side, opts.gaussians, opts.iterations, opts.seed, opts.threads) == (64, 500, 30, 3, 2)
    assert not opts.model.full_covariance and opts.model.moving_mean
    assert opts.model.reflectance_labels == ("t", "cloud_cover") and opts.model.shading_channels == 3
    assert not opts.model.latent_cloud_cover and TrainOptions().model.latent_cloud_cover
    assert opts.validation_every == 6 and TrainOptions().validation_every == 0
    assert opts.relight_validation_every == 5 and TrainOptions().relight_validation_every == 3
    assert train_options(_train_args("--relight-validation-every", "0")).relight_validation_every == 0
    assert opts.optim.lr_scale == 0.5 and opts.optim.ssim_weight == 0.5
    p = opts.priors
    assert (p.shading_chroma, p.reflectance_prior_days, p.reflectance_prior_lowpass, p.prior_decay) == \
        (0.2, 30.0, 0.05, 0.1)
    assert opts.densify == TrainOptions().densify  # no flags for densification: its defaults


def test_bad_option_values_are_one_line_errors_naming_the_option(project, capsys):
    rc = main(["splat", "train", str(project.root), "--prior-decay", "0", "--iterations", "2"])
    assert rc == 1
    assert "prior_decay must be in (0, 1]" in capsys.readouterr().err


def test_sweep_renders_a_year_at_noon_as_a_gif(project, tmp_path):
    assert main(["splat", "train", str(project.root), "--size", "32", "--gaussians", "100", "--iterations", "5",
                 "--restart"]) == 0
    labels = project.read("labels")
    times = [pd.Timestamp("2026-01-01", tz="UTC") + pd.Timedelta(days=365 * t) for t in labels["t"]]
    project.write("catalog", pd.DataFrame({"image_id": labels["image_id"], "session": labels["session"],
                                           "time": times, "utc_offset": 60.0}))
    out = tmp_path / "year.gif"
    assert main(["splat", "sweep", str(project.root), "--year", "2026", "--hour", "12", "--frames", "3",
                 "--out", str(out)]) == 0
    import imageio.v2 as imageio

    frames = imageio.mimread(out)
    assert len(frames) == 3 and frames[0].shape[:2] == (24, 32)
