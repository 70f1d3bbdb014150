"""Training options: the groups, the flat names files record, checks when the options are made."""

from __future__ import annotations

import pytest

from ptl_core.splat.data import SplatDataError
from ptl_core.splat.options import DensifyOptions, ModelOptions, OptimOptions, PriorOptions, TrainOptions

# The names checkpoints (their fingerprint), report.json and model.train_options have always recorded.
FLAT_NAMES = {
    "gaussians", "iterations", "long_side", "device", "seed", "full_covariance", "moving_mean", "reflectance_share",
    "reflectance_uniform_share", "shading_uniform_share", "ssim_weight", "label_noise", "reflectance_min_sigma_t",
    "shading_min_sigma", "initial_label_sigma", "gauge_weight", "shading_l1", "exposure_weight", "coarse_fraction",
    "densify_every", "densify_until", "densify_fraction", "max_gaussians", "checkpoint_every", "min_weight",
    "lr_scale", "threads", "method", "loss_space", "reflectance_tv", "reflectance_init_percentile",
    "reflectance_prior", "reflectance_prior_percentile", "reflectance_prior_window", "reflectance_prior_lowpass",
    "reflectance_prior_days", "prior_decay", "reflectance_labels", "shading_channels", "shading_chroma",
    "trim_fraction", "latent_cloud_cover", "latent_lr", "validation_every", "relight_validation_every",
}


def test_flat_names_are_the_recorded_ones_and_round_trip():
    flat = TrainOptions().flat()
    assert set(flat) == FLAT_NAMES
    assert flat["densify_every"] == 250 and flat["reflectance_labels"] == ("t",) and flat["prior_decay"] == 0.3
    opts = TrainOptions(gaussians=500, model=ModelOptions(shading_channels=3), optim=OptimOptions(ssim_weight=0.5),
                        priors=PriorOptions(reflectance_prior_days=60.0), densify=DensifyOptions(every=0))
    assert TrainOptions.from_flat(opts.flat()) == opts
    assert TrainOptions.from_flat({"densify_every": 0}, gaussians=500).densify.every == 0
    with pytest.raises(ValueError, match=r"unknown training option\(s\) \['densify_evry'\]"):
        TrainOptions.from_flat({"densify_evry": 0})


def test_replace_takes_flat_names_and_whole_groups():
    base = TrainOptions(iterations=100, priors=PriorOptions(reflectance_tv=0.2))
    changed = base.replace(reflectance_prior=0.0, densify_every=0, iterations=50)
    assert changed.priors.reflectance_prior == 0.0 and changed.priors.reflectance_tv == 0.2  # the rest kept
    assert changed.densify.every == 0 and changed.iterations == 50
    assert base.priors.reflectance_prior == 0.3 and base.densify.every == 250  # the original is unchanged
    grouped = base.replace(densify=DensifyOptions(fraction=0.1), densify_every=10)
    assert (grouped.densify.fraction, grouped.densify.every) == (0.1, 10)


@pytest.mark.parametrize(("make", "name"), [
    (lambda: TrainOptions(gaussians=0), "gaussians"),
    (lambda: TrainOptions(iterations=0), "iterations"),
    (lambda: TrainOptions(method="gpu"), "method"),
    (lambda: TrainOptions(threads=0), "threads"),
    (lambda: TrainOptions(model=ModelOptions(shading_channels=2)), "shading_channels"),
    (lambda: TrainOptions(model=ModelOptions(reflectance_share=1.5)), "reflectance_share"),
    (lambda: ModelOptions(shading_min_sigma=0.0), "shading_min_sigma"),
    (lambda: OptimOptions(ssim_weight=-0.1), "ssim_weight"),
    (lambda: OptimOptions(loss_space="lab"), "loss_space"),
    (lambda: OptimOptions(lr_scale=0.0), "lr_scale"),
    (lambda: PriorOptions(prior_decay=0.0), "prior_decay"),
    (lambda: PriorOptions(reflectance_tv=-1.0), "reflectance_tv"),
    (lambda: PriorOptions(reflectance_prior_days=0.0), "reflectance_prior_days"),
    (lambda: PriorOptions(reflectance_prior_percentile=101), "reflectance_prior_percentile"),
    (lambda: DensifyOptions(every=-1), "densify_every"),
    (lambda: DensifyOptions(until=2.0), "densify_until"),
    (lambda: DensifyOptions(max_gaussians=0), "max_gaussians"),
    (lambda: TrainOptions.from_flat({"densify_fraction": 1.5}), "densify_fraction"),
    (lambda: TrainOptions(densify={"every": 10}), "densify"),
])
def test_bad_values_are_refused_when_the_options_are_made(make, name):
    with pytest.raises(ValueError, match=rf"^{name} must be"):
        make()


def test_reflectance_labels_are_checked_and_kept_as_a_tuple():
    assert ModelOptions(reflectance_labels=["t", "cloud_cover"]).reflectance_labels == ("t", "cloud_cover")
    with pytest.raises(SplatDataError, match="start with 't'"):
        ModelOptions(reflectance_labels=("cloud_cover",))
    with pytest.raises(SplatDataError, match=r"unknown label\(s\) \['rain'\]"):
        ModelOptions(reflectance_labels=("t", "rain"))
