"""Time splatting ("Pocket Time-Lapse", Sec. 6): reflectance x shading Gaussians over the canvas and labels.

Modules: ``model`` (parameters, LDL^T label covariances, render formula, save/load), ``raster`` (binned
additive rasterisers + dense reference; ``compiled``: the C++ one), ``data`` (training sets from a project or
a synthetic scene), ``options`` (``TrainOptions`` and its model / optimiser / prior / densification groups),
``train`` (initialisation, loss, the training loop, checkpoints), ``densify`` (pruning and splitting),
``step`` (training a project folder: ``train_project``), ``baselines`` (nearest/low-pass/label-NN
reconstructions, Weiss intrinsic images), ``evaluate`` (held-out and intrinsic scores), ``relight``
(relighting, day/year sweeps, video) and ``export`` (the browser format).

Typical use::

    from ptl_core.splat import fit, TrainOptions, load_project, relight
    data = load_project("PROJECT")
    model = fit(data, TrainOptions(gaussians=20000, iterations=3000))
    out = model.render(data.reflectance_labels[0], data.shading_labels[0])   # image, reflectance, shading
"""

from ptl_core.splat.data import TrainingSet, load_project, moving_shadow_scene
from ptl_core.splat.export import read_export, render_export, render_export_layers, write_export
from ptl_core.splat.model import SplatModel, load_model, save_model
from ptl_core.splat.options import DensifyOptions, ModelOptions, OptimOptions, PriorOptions, TrainOptions
from ptl_core.splat.relight import relight
from ptl_core.splat.step import TrainResult, train_project
from ptl_core.splat.train import fit

__all__ = ["DensifyOptions", "ModelOptions", "OptimOptions", "PriorOptions", "SplatModel", "TrainOptions",
           "TrainResult", "TrainingSet", "fit", "load_model", "load_project", "moving_shadow_scene",
           "read_export", "relight", "render_export", "render_export_layers", "save_model", "train_project",
           "write_export"]
