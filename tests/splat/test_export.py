"""The browser export: written, read back and rendered as the model renders."""

from __future__ import annotations

import numpy as np
import torch

from ptl_core.splat import export, train
from ptl_core.splat.options import DensifyOptions, ModelOptions


def test_export_round_trip_matches_model_render(shadow_fit, tmp_path):
    model, tr, _, _ = shadow_fit
    export.write_export(model, tmp_path / "exp", tr)
    meta = export.read_export(tmp_path / "exp")
    assert meta["sets"]["shading"]["arrays"]["amp"]["dtype"] == "float16"
    for i in (0, 7):
        for long_side in (None, 80):
            with torch.no_grad():
                ref = model.render(tr.reflectance_labels[i], tr.shading_labels[i], long_side=long_side)["image"]
            got = export.render_export(meta, tr.reflectance_labels[i], tr.shading_labels[i], long_side)
            assert got.shape == tuple(ref.shape)
            assert np.abs(got - ref.numpy()).max() < 5e-3 * max(1.0, float(ref.max()))


def test_moving_mean_export_round_trip(two_image_set, tmp_path):
    data = two_image_set
    opts = train.TrainOptions(gaussians=200, iterations=30, long_side=20, model=ModelOptions(moving_mean=True),
                              densify=DensifyOptions(every=0), checkpoint_every=0)
    model = train.fit(data, opts)
    assert model.shading.shift.abs().max() > 0  # the option really trains the shift
    export.write_export(model, tmp_path, data)
    meta = export.read_export(tmp_path)
    with torch.no_grad():
        ref = model.render([0.3], data.shading_labels[0] + 0.05)["image"].numpy()
    got = export.render_export(meta, [0.3], data.shading_labels[0] + 0.05)
    assert np.abs(got - ref).max() < 5e-3

