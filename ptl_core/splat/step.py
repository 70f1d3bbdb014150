"""Time splatting as a project step: fit a model to a project's panoramas and write ``PROJECT/splat/``.

``train_project`` is what ``ptl splat train`` and the pipeline's splat step run: the training set from the
project's stitched sessions (``ptl_core.splat.data.load_project``), ``fit`` ("Pocket Time-Lapse", Sec. 6)
on all but the held-out sessions, the model, its browser export, and ``report.json`` with the held-out
scores against the baselines (``ptl_core.splat.evaluate``).

Files in ``PROJECT/splat/``: ``checkpoint.pt`` while training (a killed run resumes from it), ``model.pt``
(the previous one kept as ``model.prev.pt``), ``export/`` (``splat.json`` + ``splat.bin``),
``residuals.npz`` (the training captures' residuals against the model, ``residual.ResidualCorrection``: what
``ptl splat render --residuals`` and the scrubber correct renders with) and ``report.json`` (``train``: the
``TrainReport``; ``options``: every option under its flat name; ``holdout``; ``training_sessions``;
``residual_k`` and ``relight_weight`` of the correction, with ``relight_weight_choice`` where validation
sessions chose it (``TrainOptions.relight_validation_every``: every 3rd training session by default, with a
second model trained without them; too few sessions, or 0: the model's light in full); ``heldout_scores``
where sessions were held out).
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch

from ptl_core.project import Project, as_project, atomic_write_json, writes_project
from ptl_core.splat import data as sdata
from ptl_core.splat import evaluate, export
from ptl_core.splat.model import save_model
from ptl_core.splat.residual import RESIDUALS_FILE, model_stamp
from ptl_core.splat.select import fit_correction
from ptl_core.splat.train import TrainingError, TrainOptions, TrainReport, fit, resolve_device


@dataclass
class TrainResult:
    """What ``train_project`` did and wrote.

    Attributes
    ----------
    model_path, export_dir, report_path : Path
        ``PROJECT/splat/model.pt``, ``export/`` and ``report.json``.
    report : dict
        What ``report.json`` holds.
    train : TrainReport
        Steps, time, final loss, Gaussian counts, the step a run resumed at.
    skipped : list of str
        Images left out of the training set, each with its reason.
    """

    model_path: Path
    export_dir: Path
    report_path: Path
    report: dict
    train: TrainReport
    skipped: list[str] = field(default_factory=list)

    @property
    def heldout_scores(self) -> dict | None:
        """Held-out scores of the model and the baselines (``evaluate.heldout_scores``), None without
        held-out sessions."""
        return self.report.get("heldout_scores")

    def summary(self) -> str:
        """One line: steps, time, Gaussians, final loss (and where a resumed run started), and the residual
        correction's relight weight (and how many validation sessions chose it)."""
        r = self.train
        line = (f"trained {r.steps} steps in {r.seconds:.0f} s ({r.steps_per_second:.2f} steps/s), "
                f"{r.n_reflectance} reflectance + {r.n_shading} shading Gaussians, final loss {r.final_loss:.4f}"
                + (f" (resumed at step {r.resumed_from})" if r.resumed_from else ""))
        if "relight_weight" in self.report:
            choice = self.report.get("relight_weight_choice")
            line += (f"; residual correction trusts the model's light by {self.report['relight_weight']:g}"
                     + (f" (chosen on {len(choice['validation_sessions'])} validation sessions)" if choice else ""))
        return line


@writes_project("splat train", scope="splat")
def train_project(project: Project | str | Path, options: TrainOptions | None = None,
                  holdout: Sequence[int] = (), restart: bool = False, progress: bool = True,
                  project_id: str | None = None) -> TrainResult:
    """Fit a model to a project's panoramas and write ``PROJECT/splat/`` (see the module docstring).

    Parameters
    ----------
    project : Project or path
    options : TrainOptions
    holdout : sessions
        Never shown to training; scored against the baselines.
    restart : bool
        Ignore a checkpoint left by a killed run (by default it is resumed).
    progress : bool
        Show a progress bar.
    project_id : str, optional
        Recorded in the model so a model from another project is refused later.
    """
    project = as_project(project)
    options = options or TrainOptions()
    full = sdata.load_project(project, long_side=options.long_side)
    holdout = list(holdout)
    tr, held = full.split(holdout) if holdout else (full, None)
    resolve_device(options.device)  # fail before any work
    ckpt = project.splat_dir / "checkpoint.pt"
    if restart and ckpt.exists():
        ckpt.unlink()
    model = fit(tr, options, checkpoint=ckpt, progress=progress, project_id=project_id)
    model_path = project.splat_dir / "model.pt"
    _check_finite(model, model_path)
    # the new model is written in full before anything moves; only then model.pt -> model.prev.pt, so a failed
    # or diverged run never costs the model that was there
    fresh = project.splat_dir / "model.new.pt"
    save_model(model, fresh, project_id=project_id)
    if model_path.exists():
        os.replace(model_path, project.splat_dir / "model.prev.pt")
    os.replace(fresh, model_path)
    export_dir = project.splat_dir / "export"
    export.write_export(model, export_dir, tr)
    report = {"train": asdict(model.report), "options": options.flat(), "holdout": holdout,
              "training_sessions": tr.sessions.tolist()}
    correction = None
    if len(tr) >= 2:  # what the model misses at its own captures, for renders corrected by them (residual.py)
        # how far to trust the model's light: chosen on validation sessions (a second training)
        correction, choice = fit_correction(model.cpu(), tr, _as_trained(model, options), progress=progress)
        if choice is not None:
            report["relight_weight_choice"] = choice
        correction.save(project.splat_dir / RESIDUALS_FILE, model=model_stamp(model_path))
        report["residual_k"], report["relight_weight"] = correction.k, correction.relight_weight
    if held is not None and len(held):
        report["heldout_scores"] = evaluate.heldout_scores(model.cpu(), tr, held,
                                                           residual=correction if correction else True)
    report_path = project.splat_dir / "report.json"
    atomic_write_json(report_path, report)
    if ckpt.exists():
        ckpt.unlink()  # finished: the next train starts fresh (the model is saved)
    return TrainResult(model_path=model_path, export_dir=export_dir, report_path=report_path, report=report,
                       train=model.report, skipped=list(full.skipped))


def _as_trained(model, options: TrainOptions) -> TrainOptions:
    """``options`` with what ``fit`` chose on validation sessions applied (``validation_every``), so a model
    trained again without other sessions is trained as ``model`` was."""
    selection = model.report.selection
    if not selection:
        return options
    return options.replace(validation_every=0, **selection["candidates"][selection["chosen"]])


def _check_finite(model, model_path: Path) -> None:
    """TrainingError (and nothing written) unless the trained model and its final loss are finite."""
    loss = float(model.report.final_loss)
    bad = [name for name, p in model.state_dict().items()
           if torch.is_tensor(p) and p.is_floating_point() and not torch.isfinite(p).all()]
    if not np.isfinite(loss) or bad:
        what = f"parameters {', '.join(bad[:3])} are not finite" if bad else f"the final loss is {loss}"
        raise TrainingError(f"training gave no usable model ({what}, {model.report.steps} steps); "
                            f"{model_path} was left as it was")
