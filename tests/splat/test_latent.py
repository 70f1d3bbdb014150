"""Latent cloud cover: where no weather was recorded, shading is conditioned on a cloud cover learned per
capture, and a render that does not know it averages over the captures' values."""

from __future__ import annotations

import numpy as np
import pandas as pd
import pytest
import torch

from ptl_core.splat import train
from ptl_core.splat.data import TrainingSet, estimated_cloud_cover, moving_shadow_scene, with_estimated_cloud_cover
from ptl_core.splat.evaluate import heldout_scores, render_like, with_unknown_latents
from ptl_core.splat.export import read_export, render_export, write_export
from ptl_core.splat.model import load_model, save_model


def _without_weather(data: TrainingSet) -> TrainingSet:
    """``data`` as a project without a weather record holds it: no cloud_cover column, no such label."""
    return TrainingSet(data.images, data.masks, data.labels.drop(columns=["cloud_cover"]), data.reflectance_names,
                       tuple(n for n in data.shading_names if n != "cloud_cover"), data.canvas_size)


@pytest.fixture(scope="module")
def latent_fit():
    data, _, _ = moving_shadow_scene(n_images=14, height=24, width=32, seed=4)
    data = _without_weather(data)
    tr, te = data.split([3, 9])
    opts = train.TrainOptions(gaussians=600, iterations=200, long_side=32, checkpoint_every=0)
    return train.fit(tr, opts), tr, te


def test_overcast_index_ranks_the_flattest_capture_cloudiest():
    rng = np.random.default_rng(0)
    base = rng.uniform(0.2, 0.6, (12, 16, 3)).astype(np.float32)
    shadowed = base.copy()
    shadowed[:, :8] *= 0.2  # a hard cast shadow: far more spread of log luminance
    flat = np.full_like(base, 0.4)
    images = np.stack([shadowed, base, flat])
    index = estimated_cloud_cover(images, np.ones(images.shape[:3], bool))
    assert index.tolist() == [0.0, 50.0, 100.0]
    # a set with the column but no values gets the estimate as its last shading label
    labels = pd.DataFrame({"session": [0, 1, 2], "t": [0.0, 0.5, 1.0], "sun_azimuth": [180.0] * 3,
                           "sun_altitude": [40.0] * 3, "cloud_cover": [np.nan] * 3})
    data = TrainingSet(images, np.ones(images.shape[:3], bool), labels,
                       shading_names=("t", "sun_azimuth", "sun_altitude"))
    filled = with_estimated_cloud_cover(data)
    assert filled.shading_names[-1] == "cloud_cover" and filled.labels["cloud_cover"].tolist() == [0.0, 50.0, 100.0]


def test_a_set_without_weather_learns_a_cloud_cover_per_capture(latent_fit):
    model, tr, _ = latent_fit
    assert model.config.latent_labels == ("cloud_cover",)
    assert model.shading.spec.names[-1] == "cloud_cover"
    learned = model.latent_values().detach()[:, 0].numpy()
    start = estimated_cloud_cover(tr.images, tr.masks) / 100.0
    assert learned.shape == (len(tr),) and ((learned > 0) & (learned < 1)).all()
    assert np.abs(learned - np.clip(start, 0.02, 0.98)).max() > 1e-3  # trained, not left at the estimate
    # an explicit option turns it off: the shading labels are the data's, no latent parameter
    off = train.fit(tr, train.TrainOptions(gaussians=200, iterations=5, long_side=32, checkpoint_every=0)
                    .replace(latent_cloud_cover=False))
    assert off.config.latent_labels == () and off.latent_raw is None
    assert off.shading.spec.names == tr.shading_names
    # a latent learning rate of 0 keeps the estimate
    fixed = train.fit(tr, train.TrainOptions(gaussians=200, iterations=20, long_side=32, checkpoint_every=0)
                      .replace(latent_lr=0.0))
    np.testing.assert_allclose(fixed.latent_values().detach()[:, 0].numpy(), np.clip(start, 0.02, 0.98), atol=1e-5)


def test_a_render_without_the_latent_averages_over_the_learned_values(latent_fit):
    model, tr, te = latent_fit
    row = with_unknown_latents(model, te.labels.iloc[[0]])
    assert np.isnan(row["cloud_cover"].iloc[0])
    marginal = render_like(model, te, 0)["image"]
    from ptl_core.splat.data import normalise_labels

    r = normalise_labels(row, model.reflectance.spec.names)[0]
    s = normalise_labels(row, model.shading.spec.names)[0]
    renders = []
    with torch.no_grad():
        for z in model._latent_support(float(r[0]))[:, 0].tolist():  # the season of the render's t
            s[-1] = z
            renders.append(model.render(r, s, long_side=32)["image"].permute(1, 2, 0).numpy())
    np.testing.assert_allclose(marginal, np.mean(renders, 0), atol=1e-6)
    assert np.abs(renders[0] - renders[-1]).max() > 1e-4  # the latent changes the render
    # a given cloud cover is used as it is
    known = te.labels.iloc[[0]].assign(cloud_cover=100.0 * float(model._latent_support(float(r[0]))[0, 0]))
    with torch.no_grad():
        out = model.render(r, normalise_labels(known, model.shading.spec.names)[0], long_side=32)["image"]
    np.testing.assert_allclose(out.permute(1, 2, 0).numpy(), renders[0], atol=1e-6)
    scores = heldout_scores(model, tr, te)
    assert np.isfinite(scores["splat"]["psnr"])


def test_latent_model_saves_loads_and_exports(latent_fit, tmp_path):
    model, tr, te = latent_fit
    save_model(model, tmp_path / "model.pt")
    again = load_model(tmp_path / "model.pt")
    assert again.config.latent_labels == ("cloud_cover",)
    torch.testing.assert_close(again.latent_values(), model.latent_values())
    np.testing.assert_allclose(render_like(again, te, 1)["image"], render_like(model, te, 1)["image"], atol=1e-6)
    # the export (what the scrubber reads, no torch) gives the latent's learned range and renders with it
    write_export(model, tmp_path / "export", tr)
    exp = read_export(tmp_path / "export")
    block = exp["labels"]["shading"]
    assert block["latent"] == ["cloud_cover"]
    learned = 100.0 * model.latent_values().detach()[:, 0].numpy()
    assert block["min"][-1] == pytest.approx(learned.min(), abs=1e-3)
    assert block["max"][-1] == pytest.approx(learned.max(), abs=1e-3)
    from ptl_core.splat.data import normalise_labels

    row = te.labels.iloc[[0]].assign(cloud_cover=40.0)
    img = render_export(exp, normalise_labels(row, model.reflectance.spec.names)[0],
                        normalise_labels(row, model.shading.spec.names)[0])
    with torch.no_grad():
        ref = model.render(normalise_labels(row, model.reflectance.spec.names)[0],
                           normalise_labels(row, model.shading.spec.names)[0])["image"].numpy()
    np.testing.assert_allclose(img, ref, atol=2e-3)


def test_the_season_of_the_latent_is_chosen_on_the_training_captures():
    from ptl_core.splat.model import seasonal_width

    t = np.linspace(0, 1, 40)
    seasonal = np.where((t > 0.3) & (t < 0.7), 0.9, 0.1)  # a cloudy season in the middle of the year
    assert seasonal_width(t, seasonal) is not None and seasonal_width(t, seasonal) <= 0.2
    alike = np.random.default_rng(0).uniform(size=40)  # weather unrelated to the season: no narrow season
    assert seasonal_width(t, alike) in (None, 0.4)
    assert seasonal_width(t, np.full(40, 0.5)) is None  # a tie keeps every capture alike


def test_a_seasonal_marginal_weights_the_captures_near_the_render_time(latent_fit):
    model, tr, te = latent_fit
    assert model.latent_t.shape == (len(tr),)
    np.testing.assert_allclose(model.latent_t.numpy(), tr.reflectance_labels[:, 0], atol=1e-6)
    width = model.config.latent_season_width
    try:
        model.config.latent_season_width = None
        plain = model._latent_support(0.0)
        model.config.latent_season_width = 0.05
        early, late = model._latent_support(0.0)[:, 0], model._latent_support(1.0)[:, 0]
    finally:
        model.config.latent_season_width = width
    z, t = model.latent_values().detach()[:, 0], model.latent_t
    # the support at t = 0 comes from the earliest captures' values, at t = 1 from the latest
    assert set(early.tolist()) <= set(z[t < 0.35].tolist())
    assert set(late.tolist()) <= set(z[t > 0.65].tolist())
    assert len(plain) == min(model.config.latent_samples, len(tr))
