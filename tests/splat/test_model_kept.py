"""A training run replaces model.pt only with a usable model, and keeps the one before as model.prev.pt."""

from __future__ import annotations

import shutil

import pytest
import torch

from ptl_core.cli import main
from ptl_core.project import DiskFullError, Project
from ptl_core.splat import step as splat_step
from ptl_core.splat.options import TrainOptions
from ptl_core.splat.train import TrainingError

OPTS = dict(gaussians=60, iterations=4, long_side=32, checkpoint_every=0)


def test_bad_runs_never_cost_the_good_model(project, monkeypatch):
    splat_step.train_project(project, TrainOptions(**OPTS), progress=False)
    model_path, prev_path = project.splat_dir / "model.pt", project.splat_dir / "model.prev.pt"
    good = model_path.read_bytes()
    prev = prev_path.read_bytes() if prev_path.exists() else None
    real_fit = splat_step.fit

    def diverged(*args, **kwargs):  # what a run whose parameters went NaN (or that ran no step) hands back
        model = real_fit(*args, **kwargs)
        with torch.no_grad():
            model.reflectance.amps.fill_(float("nan"))
        return model

    monkeypatch.setattr(splat_step, "fit", diverged)
    for _ in range(2):  # two bad runs in a row
        with pytest.raises(TrainingError, match="no usable model .*model.pt was left as it was"):
            splat_step.train_project(project, TrainOptions(**OPTS), progress=False)
        assert model_path.read_bytes() == good
        assert (prev_path.read_bytes() if prev_path.exists() else None) == prev
        assert not (project.splat_dir / "model.new.pt").exists()
    monkeypatch.setattr(splat_step, "fit", real_fit)
    splat_step.train_project(project, TrainOptions(**OPTS), progress=False)
    assert prev_path.read_bytes() == good  # rotated on success only


@pytest.mark.parametrize("value", ["0", "-3"])
def test_iterations_below_one_are_refused(project, capsys, value):
    before = sorted(p.name for p in project.splat_dir.iterdir()) if project.splat_dir.exists() else []
    with pytest.raises(SystemExit) as exc:
        main(["splat", "train", str(project.root), "--iterations", value])
    assert exc.value.code == 2
    assert f"argument --iterations: expected a whole number >= 1, not '{value}'" in capsys.readouterr().err
    after = sorted(p.name for p in project.splat_dir.iterdir()) if project.splat_dir.exists() else []
    assert after == before


def test_training_on_a_full_disk_is_one_line(project, tmp_path, tiny_disk, capsys):
    copy = Project(shutil.copytree(project.root, tmp_path / "p"))
    shutil.rmtree(copy.splat_dir, ignore_errors=True)
    copy.splat_dir.mkdir()
    disk = tiny_disk("32k", name="p/splat")
    assert disk == copy.splat_dir
    rc = main(["splat", "train", str(copy.root), "--iterations", "4", "--gaussians", "400", "--size", "32"])
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 1 and err[-1].startswith("ptl splat: error: no space left on device while writing ")
    assert str(copy.splat_dir) in err[-1]
    assert not (copy.splat_dir / "model.pt").exists()
    assert not [p for p in copy.splat_dir.iterdir() if p.name.startswith(".")]  # no temporary file left
    with pytest.raises(DiskFullError):
        splat_step.train_project(copy, TrainOptions(**{**OPTS, "gaussians": 400}), progress=False)
