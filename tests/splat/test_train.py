"""Training: what a fit learns, the priors, resuming a killed run, bad input, the label and shading options."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from ptl_core.splat import train
from ptl_core.splat.data import SplatDataError, TrainingSet, moving_shadow_scene
from ptl_core.splat.evaluate import heldout_scores, intrinsic_scores
from ptl_core.splat.options import DensifyOptions, ModelOptions, OptimOptions, PriorOptions


def test_tiny_model_learns_a_two_image_blend(two_image_set):
    data = two_image_set
    opts = train.TrainOptions(gaussians=300, iterations=200, long_side=20, checkpoint_every=0,
                              model=ModelOptions(reflectance_min_sigma_t=0.05),
                              optim=OptimOptions(coarse_fraction=0, label_noise=0.0), densify=DensifyOptions(every=0))
    model = train.fit(data, opts)
    from ptl_core.splat.evaluate import render_like

    for i in range(2):
        img = render_like(model, data, i)["image"]
        other = data.images[1 - i]
        err_own = np.abs(img - data.images[i]).mean()
        assert err_own < 0.03
        assert err_own < 0.5 * np.abs(img - other).mean()  # it tells the two moments apart


def test_reflectance_times_shading_beats_baselines_on_a_moving_shadow(shadow_fit):
    model, tr, te, truth = shadow_fit
    scores = heldout_scores(model, tr, te)
    for name in ("nearest_time", "lowpass_time", "nearest_labels"):
        assert scores["splat"]["psnr"] > scores[name]["psnr"], (name, scores)
    # Intrinsic images: better than Weiss (2001) overall and inside cast shadows (the temporal TV prior on R
    # is what wins the shadows; benchmarks/splat.py measures it at size), and sane: shading is darker inside
    # cast shadows than outside.
    intrinsic = intrinsic_scores(model, tr, truth)
    assert np.isfinite(intrinsic["splat"]["si_mse_shad"])
    for key in ("si_mse_refl", "si_mse_shad", "si_mse_refl_shadow"):
        assert intrinsic["splat"][key] < intrinsic["weiss"][key], (key, intrinsic)
    from ptl_core.splat.evaluate import render_like

    inside, outside = [], []
    for i in range(len(tr)):
        shading = render_like(model, tr, i)["shading"][..., 0]
        sh, m = truth["shadow"][i] & tr.masks[i], ~truth["shadow"][i] & tr.masks[i]
        if sh.sum() > 5 and tr.labels["cloud_cover"].iloc[i] < 50:
            inside.append(shading[sh].mean())
            outside.append(shading[m].mean())
    assert inside and np.mean(inside) < 0.8 * np.mean(outside)


def test_reflectance_priors_keep_shadows_out_of_reflectance(shadow_fit):
    model, tr, _, truth = shadow_fit
    opts = train.TrainOptions.from_flat(model.train_options, reflectance_tv=0.0, reflectance_prior=0.0)
    plain = train.fit(tr, opts)
    with_priors = intrinsic_scores(model, tr, truth)["splat"]["si_mse_refl_shadow"]
    without = intrinsic_scores(plain, tr, truth)["splat"]["si_mse_refl_shadow"]
    assert with_priors < 0.8 * without, (with_priors, without)


def test_killed_run_resumes_from_checkpoint(two_image_set, tmp_path, monkeypatch):
    data = two_image_set
    opts = train.TrainOptions(gaussians=150, iterations=40, long_side=20, densify=DensifyOptions(every=15),
                              checkpoint_every=20)
    straight = train.fit(data, opts)
    real_save = train._save_checkpoint

    def save_then_die(*args, **kwargs):
        real_save(*args, **kwargs)
        raise KeyboardInterrupt  # the process is killed right after its checkpoint

    monkeypatch.setattr(train, "_save_checkpoint", save_then_die)
    ckpt = tmp_path / "checkpoint.pt"
    with pytest.raises(KeyboardInterrupt):
        train.fit(data, opts, checkpoint=ckpt)
    monkeypatch.setattr(train, "_save_checkpoint", real_save)
    assert ckpt.exists()
    resumed = train.fit(data, opts, checkpoint=ckpt)
    assert resumed.report.resumed_from == 20
    with torch.no_grad():
        a = straight.render([0.5], data.shading_labels[0])["image"]
        b = resumed.render([0.5], data.shading_labels[0])["image"]
    assert torch.allclose(a, b, atol=1e-4)
    other = opts.replace(gaussians=151)
    with pytest.raises(train.TrainingError, match="other data or options"):
        train.fit(data, other, checkpoint=ckpt)


def test_bad_input_messages(two_image_set):
    data = two_image_set
    with pytest.raises(train.TrainingError, match="CUDA is not available") if not torch.cuda.is_available() \
            else pytest.raises(train.TrainingError, match="unknown device"):
        train.fit(data, train.TrainOptions(device="cuda" if not torch.cuda.is_available() else "tpu",
                                           iterations=1))
    with pytest.raises(SplatDataError, match="at least 2"):
        train.fit(data.subset([0]), train.TrainOptions(iterations=1))
    bad = data.subset([0, 1])
    bad.labels.loc[1, "sun_altitude"] = np.nan
    with pytest.raises(SplatDataError, match="NaN"):
        train.fit(bad, train.TrainOptions(iterations=1))
    with pytest.raises(SplatDataError, match=r"holdout sessions \[7\]"):
        data.split([7])


def test_nan_during_training_stops_with_the_step(two_image_set):
    data = two_image_set
    with pytest.raises(train.TrainingError, match="diverged at step"):
        train.fit(data, train.TrainOptions(gaussians=100, iterations=20, long_side=20, checkpoint_every=0,
                                           optim=OptimOptions(lr_scale=1e30), densify=DensifyOptions(every=0)))


def test_coarse_to_fine_handles_odd_canvas_sizes():
    data, _, _ = moving_shadow_scene(n_images=4, height=15, width=20, seed=5)
    opts = train.TrainOptions(gaussians=200, iterations=12, long_side=20, optim=OptimOptions(coarse_fraction=0.5),
                              densify=DensifyOptions(every=0), checkpoint_every=0)
    model = train.fit(data, opts)
    assert model.report.steps == 12 and np.isfinite(model.report.final_loss)


def test_reflectance_over_time_and_cloud_cover_is_an_option_the_model_keeps(caplog):
    from ptl_core.splat.evaluate import render_like

    data, _, _ = moving_shadow_scene(n_images=8, height=16, width=24, seed=2)
    opts = dict(gaussians=120, iterations=6, long_side=24, densify=DensifyOptions(every=0), checkpoint_every=0,
                optim=OptimOptions(coarse_fraction=0))
    model = train.fit(data, train.TrainOptions(model=ModelOptions(reflectance_labels=("t", "cloud_cover")), **opts))
    assert model.reflectance.spec.names == ("t", "cloud_cover") and model.reflectance.label_mean.shape[1] == 2
    assert data.reflectance_names == ("t",)  # the caller's set is not changed
    out = render_like(model, data, 3)  # labels looked up by the model's own names
    assert out["image"].shape == (16, 24, 3) and np.isfinite(out["image"]).all()
    # A label the data lacks is left out with a warning; t must come first.
    no_cloud = TrainingSet(data.images, data.masks, data.labels, shading_names=("t", "sun_azimuth", "sun_altitude"))
    with caplog.at_level("WARNING"):
        model = train.fit(no_cloud, train.TrainOptions(model=ModelOptions(reflectance_labels=("t", "cloud_cover")),
                                                       **opts))
    assert model.reflectance.spec.names == ("t",) and "cloud_cover" in caplog.text
    with pytest.raises(SplatDataError, match="start with 't'"):
        train.fit(data, train.TrainOptions(model=ModelOptions(reflectance_labels=("cloud_cover",)), **opts))


def test_rgb_shading_carries_a_coloured_light_that_grey_shading_cannot():
    """Same moment, two sun positions; in the second, half the scene is lit by bluish light. Reflectance
    (over t) cannot tell the two apart and white balance is one gain per image, so only RGB shading fits."""
    import pandas as pd

    from ptl_core.splat.evaluate import grey_split, render_like

    h, w = 16, 20
    rng = np.random.default_rng(0)
    refl = cv2.resize(rng.uniform(0.2, 0.8, (4, 5, 3)).astype(np.float32), (w, h), interpolation=cv2.INTER_LINEAR)
    cast = np.ones((h, w, 3), np.float32)
    cast[:, : w // 2] = (0.45, 0.65, 1.0)
    labels = pd.DataFrame({"session": [0, 1], "t": [0.5, 0.5], "sun_azimuth": [90.0, 270.0],
                           "sun_altitude": [40.0, 40.0], "cloud_cover": [50.0, 50.0]})
    data = TrainingSet(np.stack([refl, refl * cast]), np.ones((2, h, w), bool), labels)
    errors, colour = {}, {}
    for channels, chroma in ((1, 0.0), (3, 0.0), (3, 0.5)):
        opts = train.TrainOptions(gaussians=400, iterations=250, long_side=w, checkpoint_every=0,
                                  model=ModelOptions(shading_channels=channels),
                                  optim=OptimOptions(coarse_fraction=0, label_noise=0.0),
                                  priors=PriorOptions(shading_chroma=chroma), densify=DensifyOptions(every=0))
        model = train.fit(data, opts)
        out = render_like(model, data, 1)
        assert out["shading"].shape == (h, w, channels)
        errors[channels, chroma] = np.abs(out["image"] - data.images[1]).mean()
        r, s = grey_split(out["reflectance"], out["shading"])  # the product is kept
        np.testing.assert_allclose(r * s[..., None], out["reflectance"] * out["shading"], rtol=1e-5)
        log_s = np.log(out["shading"])
        colour[channels, chroma] = np.abs(log_s - log_s.mean(-1, keepdims=True)).mean()
    assert errors[3, 0.0] < 0.02 and errors[3, 0.0] < 0.5 * errors[1, 0.0]
    # The chroma prior keeps shading nearer grey: less colour, a looser fit of the coloured light.
    assert colour[3, 0.5] < 0.7 * colour[3, 0.0] and errors[3, 0.5] > errors[3, 0.0]
    with pytest.raises(ValueError, match="shading_channels"):  # checked when the options are made
        train.fit(data, train.TrainOptions(iterations=2, model=ModelOptions(shading_channels=2)))



def test_trimmed_loss_leaves_the_worst_fitted_pixels_out_of_the_data_term():
    """With ``trim_fraction`` a transient (a patch the render cannot match) gets no gradient from the L1
    (SSIM windows of the pixels around it still see it)."""
    h, w = 24, 32
    target = torch.full((3, h, w), 0.4)
    target[:, 8:12, 10:14] = 1.0  # 16 of 768 pixels: a passer-by
    mask = torch.ones(1, h, w)

    class _Exposure:
        def exposure(self, j):
            return torch.tensor(1.0)

    grads = {}
    for trim in (0.0, 0.05):
        opts = train.TrainOptions().replace(trim_fraction=trim, ssim_weight=0.0, reflectance_tv=0.0,
                                               reflectance_prior=0.0)
        pred = torch.full((3, h, w), 0.4, requires_grad=True)
        out = {"image": pred, "shading": torch.ones(1, h, w), "reflectance": torch.full((3, h, w), 0.4)}
        train._loss(_Exposure(), out, target, mask, None, 0, opts, 1.0).backward()
        grads[trim] = pred.grad[:, 8:12, 10:14].abs().sum().item()
    assert grads[0.0] > 0 and grads[0.05] == 0.0, grads
    with pytest.raises(ValueError, match="trim_fraction"):
        train.TrainOptions().replace(trim_fraction=1.0)
