"""Time splatting ("Pocket Time-Lapse", Sec. 6): reflectance x shading Gaussians over the canvas and labels.

Modules: ``model`` (parameters, LDL^T label covariances, render formula, save/load), ``raster`` (binned
additive rasterisers + dense reference; ``compiled``: the C++ one), ``data`` (training sets from a project or
a synthetic scene), ``options`` (``TrainOptions`` and its model / optimiser / prior / densification groups),
``train`` (initialisation, loss, the training loop, checkpoints), ``densify`` (pruning and splitting),
``step`` (training a project folder: ``train_project``), ``baselines`` (nearest/low-pass/label-NN
reconstructions, Weiss intrinsic images), ``evaluate`` (held-out and intrinsic scores), ``residual`` (a
render corrected by the training captures' residuals: regression kriging), ``relighting``
(relighting, day/year sweeps, video) and ``export`` (the browser format).

Typical use::

    from ptl_core.splat import fit, TrainOptions, load_project, relight
    data = load_project("PROJECT")
    model = fit(data, TrainOptions(gaussians=20000, iterations=3000))
    out = model.render(data.reflectance_labels[0], data.shading_labels[0])   # image, reflectance, shading

Everything but ``export``'s readers (``read_export``, ``render_export``, ``render_export_layers``: numpy)
needs PyTorch, the ``[splat]`` extra. The names below are imported on first use, so ``import ptl_core.splat``
and reading an export work without torch, and a missing torch is reported with the extra to install.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING

# public name -> the module that defines it
_WHERE = {
    "TrainingSet": "data", "load_project": "data", "moving_shadow_scene": "data",
    "read_export": "export", "render_export": "export", "render_export_layers": "export", "write_export": "export",
    "SplatModel": "model", "load_model": "model", "save_model": "model",
    "DensifyOptions": "options", "ModelOptions": "options", "OptimOptions": "options", "PriorOptions": "options",
    "TrainOptions": "options",
    "relight": "relighting",
    "TrainResult": "step", "train_project": "step",
    "fit": "train",
}

__all__ = ["DensifyOptions", "ModelOptions", "OptimOptions", "PriorOptions", "SplatModel", "TrainOptions",
           "TrainResult", "TrainingSet", "fit", "load_model", "load_project", "moving_shadow_scene",
           "read_export", "relight", "render_export", "render_export_layers", "save_model", "train_project",
           "write_export"]

if TYPE_CHECKING:
    from ptl_core.splat.data import TrainingSet, load_project, moving_shadow_scene
    from ptl_core.splat.export import read_export, render_export, render_export_layers, write_export
    from ptl_core.splat.model import SplatModel, load_model, save_model
    from ptl_core.splat.options import DensifyOptions, ModelOptions, OptimOptions, PriorOptions, TrainOptions
    from ptl_core.splat.relighting import relight
    from ptl_core.splat.step import TrainResult, train_project
    from ptl_core.splat.train import fit


def __getattr__(name: str):
    where = _WHERE.get(name)
    if where is None:
        # a submodule (``ptl_core.splat.evaluate``) is found by the import system, not here
        raise AttributeError(f"module {__name__!r} has no attribute {name!r}")
    if where not in ("export", "options"):
        from ptl_core.extras import require

        require("torch", f"ptl_core.splat.{name} (time splatting)")
    value = getattr(importlib.import_module(f"{__name__}.{where}"), name)
    globals()[name] = value  # next time a plain attribute
    return value


def __dir__() -> list[str]:
    return sorted(set(globals()) | set(__all__))
