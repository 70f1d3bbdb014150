"""Choosing how far to trust the learned weather on validation sessions held back from the training set."""

from __future__ import annotations

import numpy as np
import pytest

from ptl_core.splat import select, train
from ptl_core.splat.data import TrainingSet, moving_shadow_scene


def _without_weather(data: TrainingSet) -> TrainingSet:
    return TrainingSet(data.images, data.masks, data.labels.drop(columns=["cloud_cover"]), data.reflectance_names,
                       tuple(n for n in data.shading_names if n != "cloud_cover"), data.canvas_size)


OPTS = train.TrainOptions(gaussians=500, iterations=150, long_side=32, checkpoint_every=0, validation_every=6)
# a candidate that cannot win: one step of training renders the validation captures far worse
CANDIDATES = {"as given": {}, "one step": {"iterations": 1}, "fixed weather": {"latent_lr": 0.0}}


@pytest.fixture(scope="module")
def weatherless():
    data, _, _ = moving_shadow_scene(n_images=20, height=24, width=32, seed=5)
    return _without_weather(data)


def test_validation_sessions_are_every_nth_from_mid_stride_and_keep_the_ends():
    assert select.validation_sessions(np.arange(20), 6) == [3, 9, 15]
    assert select.validation_sessions(np.array([7, 3, 3, 1, 9, 12, 20]), 3) == [3, 12]
    assert select.validation_sessions(np.arange(20), 0) == []


def test_choice_is_made_on_validation_sessions_only_and_the_bad_candidate_loses(weatherless):
    chosen, record = select.choose_options(weatherless, OPTS, CANDIDATES)
    assert record["validation_sessions"] == [3, 9, 15]
    assert set(record["psnr"]) == set(CANDIDATES)
    assert record["psnr"]["one step"] < record["psnr"]["as given"] - 1.0
    assert record["chosen"] != "one step"
    assert chosen == OPTS.replace(**CANDIDATES[record["chosen"]])
    # too few sessions for three validation captures: no choice
    assert select.choose_options(weatherless.subset(np.arange(12)), OPTS, CANDIDATES) is None


def test_fit_chooses_where_the_weather_is_unknown_and_records_it(weatherless, monkeypatch):
    monkeypatch.setattr(select, "WEATHERLESS_CANDIDATES", {"as given": {}, "one step": {"iterations": 1}})
    model = train.fit(weatherless, OPTS)
    sel = model.report.selection
    assert sel is not None and sel["chosen"] == "as given" and sel["validation_sessions"] == [3, 9, 15]
    assert model.report.steps == OPTS.iterations and model.train_options["iterations"] == OPTS.iterations
    # the final model is trained on every session, validation ones included
    assert model.config.n_images == len(weatherless)
    # switched off (the default), or with a weather record: no choice is made
    assert train.fit(weatherless, OPTS.replace(validation_every=0)).report.selection is None
    assert train.TrainOptions().validation_every == 0
    with_weather, _, _ = moving_shadow_scene(n_images=20, height=24, width=32, seed=5)
    assert train.fit(with_weather, OPTS.replace(iterations=5)).report.selection is None
