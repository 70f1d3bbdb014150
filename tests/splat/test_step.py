"""Training a project folder: what ``train_project`` writes and the ``TrainResult`` it returns."""

from __future__ import annotations

import json

import numpy as np

from ptl_core.splat.model import load_model
from ptl_core.splat.options import TrainOptions
from ptl_core.splat.residual import load_residuals
from ptl_core.splat.step import TrainResult, train_project


def test_train_project_returns_what_it_wrote(project):
    # relight_validation_every=0: the model's light in full, no second training (the next test has the choice)
    opts = TrainOptions(gaussians=100, iterations=10, long_side=32, checkpoint_every=0, relight_validation_every=0)
    result = train_project(project, opts, holdout=[2], progress=False, project_id=project.identity())
    assert isinstance(result, TrainResult)
    assert result.model_path == project.splat_dir / "model.pt"
    assert load_model(result.model_path, project_id=project.identity()).shading.count == result.train.n_shading
    assert (result.export_dir / "splat.json").exists() and (result.export_dir / "splat.bin").exists()
    written = json.loads(result.report_path.read_text())
    assert written == json.loads(json.dumps(result.report))  # the report object is what report.json holds
    assert written["holdout"] == [2] and 2 not in written["training_sessions"]
    assert written["options"] == json.loads(json.dumps(opts.flat()))  # flat, as report.json always had
    assert np.isfinite(result.heldout_scores["splat"]["psnr"]) and result.heldout_scores["n_heldout"] == 1
    assert result.skipped == []
    assert result.train.steps == 10
    assert result.summary().startswith("trained 10 steps in ") and "resumed" not in result.summary()
    assert f"{result.train.n_reflectance} reflectance + {result.train.n_shading} shading" in result.summary()
    assert result.summary().endswith("; residual correction trusts the model's light by 1")
    # the training captures' residuals against this model, saved beside it; the report's k is theirs
    saved = load_residuals(project)
    assert saved is not None and saved.k == written["residual_k"] == result.heldout_scores["residual_k"]
    assert saved.relight_weight == written["relight_weight"] == 1.0 and "relight_weight_choice" not in written
    assert sorted(saved.sessions.tolist()) == sorted(written["training_sessions"])
    assert saved.residuals.shape[1:3] == saved.masks.shape[1:] and max(saved.residuals.shape[1:3]) == 32
    again = train_project(project, opts, progress=False, project_id=project.identity())
    assert (project.splat_dir / "model.prev.pt").exists()  # the previous model is kept
    assert again.heldout_scores is None and "heldout_scores" not in again.report
    assert len(load_residuals(project).sessions) == len(again.report["training_sessions"])
    # a model.pt that is not the one they were fitted to gets no residuals
    (project.splat_dir / "model.pt").write_bytes((project.splat_dir / "model.prev.pt").read_bytes())
    assert load_residuals(project) is None


def test_validation_sessions_choose_the_saved_relight_weight(project):
    from ptl_core.splat.residual import RELIGHT_WEIGHTS

    opts = TrainOptions(gaussians=100, iterations=10, long_side=32, checkpoint_every=0, relight_validation_every=2)
    result = train_project(project, opts, holdout=[2], progress=False, project_id=project.identity())
    choice = result.report["relight_weight_choice"]
    assert 2 not in choice["validation_sessions"] and len(choice["validation_sessions"]) >= 3
    assert set(choice["validation_sessions"]) <= set(result.report["training_sessions"])
    saved = load_residuals(project)
    assert saved.relight_weight == result.report["relight_weight"] == choice["chosen"] in RELIGHT_WEIGHTS
    assert len(saved.sessions) == len(result.report["training_sessions"])  # the final model's, on every session
    assert np.isfinite(result.heldout_scores["splat_residual"]["psnr"])
    assert result.summary().endswith(f"by {choice['chosen']:g} (chosen on {len(choice['validation_sessions'])} "
                                     "validation sessions)")


def test_unreadable_panoramas_are_skipped_and_named(project):
    panoramas = project.read("panoramas")
    broken = project.root / panoramas["file"].iloc[1]
    good = broken.read_bytes()
    try:
        broken.write_bytes(b"not a png")
        result = train_project(project, TrainOptions(gaussians=60, iterations=3, long_side=32, checkpoint_every=0),
                               progress=False)
    finally:
        broken.write_bytes(good)
    assert len(result.skipped) == 1 and broken.name in result.skipped[0]
    assert 1 not in result.report["training_sessions"] and len(result.report["training_sessions"]) == 7
