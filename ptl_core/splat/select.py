"""Choosing training settings on validation sessions held back from the training set.

Where no weather was recorded, time splatting learns a cloud cover per capture (``ModelOptions.
latent_cloud_cover``). How far to trust that learned weather may differ between scenes: on the scored frames
of ``benchmarks/splat_real.py``, learning it won on a mountain webcam whose snow comes and goes, while on a
city webcam whose time stamps are wrong for a third of its frames (``ptl_core.splat.data.daylight_at_night``)
the weather fixed at its overcast estimate, with a steadier reflectance, scored higher. With
``TrainOptions.validation_every`` set (off by default), ``fit`` chooses between ``WEATHERLESS_CANDIDATES``
where the latent is used: every n-th training session is held back, each candidate is trained on the rest
and scored on them (PSNR after a per-channel gain, the benchmark's first metric), and the winner is then
trained on every session. Held-out sessions a caller scores later are never looked at.

Measured on those two webcams (4 and 6 validation frames), the choice went the wrong way on both: validation
differences of a few tenths of a dB are below what the choice of frames moves, so it is not the default.

``choose_relight_weight`` (``TrainOptions.relight_validation_every``, every 3rd session by default) chooses,
the same way, how far the residual correction trusts the model's light (``residual.ResidualCorrection.
relight_weight``): one model is trained without the validation sessions, and each weight corrects its renders
of them. Leave-one-out on the training captures cannot choose it: the model was fitted to them, so its light
always looks right there. ``fit_correction`` makes the correction as ``ptl splat train`` saves it.
"""

from __future__ import annotations

import logging

import numpy as np

from ptl_core.splat.data import TrainingSet
from ptl_core.splat.evaluate import render_like, score_image
from ptl_core.splat.options import TrainOptions
from ptl_core.splat.residual import RELIGHT_WEIGHTS, ResidualCorrection, capture_renders
from ptl_core.splat.train import fit

log = logging.getLogger(__name__)

# label -> option changes (flat names) on top of the options given. "as given" first: ties keep it.
WEATHERLESS_CANDIDATES: dict[str, dict] = {
    "as given": {},
    # the overcast index kept as estimated, reflectance held steadier over time, the worst-fitted 5 % of
    # pixels (people, cars) out of the data term, and more Gaussians for a city's fine detail
    "steady": {"latent_lr": 0.0, "reflectance_tv": 1.0, "trim_fraction": 0.05, "gaussians": 40000},
}

MIN_VALIDATION = 3  # fewer validation sessions than this: no choice, the options as given


def validation_sessions(sessions: np.ndarray, every: int) -> list[int]:
    """Every ``every``-th of the sorted ``sessions``, starting in the middle of the first stride (so the
    first and last sessions, which bound the time range, stay in training)."""
    ordered = np.sort(np.unique(np.asarray(sessions)))
    return [int(s) for s in ordered[every // 2::every]] if every > 0 else []


def validation_scores(model, validation: TrainingSet) -> list[float]:
    """PSNR (dB, per-channel gain fitted) of ``model``'s render at each validation capture's labels, its
    weather unknown (averaged over, as a held-out render's)."""
    return [float(score_image(render_like(model, validation, i)["image"], validation.images[i],
                              validation.masks[i], True, False)["psnr"]) for i in range(len(validation))]


def choose_options(data: TrainingSet, options: TrainOptions, candidates: dict[str, dict] | None = None,
                   progress: bool = False) -> tuple[TrainOptions, dict] | None:
    """The candidate options that render ``data``'s validation sessions best, and a record of the choice.

    Parameters
    ----------
    data : TrainingSet
        The training set (validation sessions are taken from it).
    options : TrainOptions
        The options given; each candidate changes some of them. ``options.validation_every`` sets the
        validation sessions (``validation_sessions``).
    candidates : dict, optional
        Label -> flat option changes; ``WEATHERLESS_CANDIDATES`` by default.

    Returns
    -------
    (options, record) or None
        None where there are fewer than ``MIN_VALIDATION`` validation sessions or one candidate. ``record``
        holds the validation sessions, each candidate's changes and mean PSNR, and the chosen label.
    """
    candidates = WEATHERLESS_CANDIDATES if candidates is None else candidates
    held = validation_sessions(data.sessions, options.validation_every)
    if len(held) < MIN_VALIDATION or len(candidates) < 2:
        return None
    train, validation = data.split(held)
    scores: dict[str, float] = {}
    for label, change in candidates.items():
        trial = options.replace(validation_every=0, checkpoint_every=0, **change)
        model = fit(train, trial, progress=progress)
        scores[label] = float(np.mean(validation_scores(model, validation)))
        log.info("validation on sessions %s: %s %.2f dB", held, label, scores[label])
    chosen = max(scores, key=scores.get)  # ties: the earlier one (max keeps the first)
    record = {"validation_sessions": held, "candidates": {k: dict(v) for k, v in candidates.items()},
              "psnr": scores, "chosen": chosen}
    return options.replace(**candidates[chosen]), record


def choose_relight_weight(data: TrainingSet, options: TrainOptions, weights=RELIGHT_WEIGHTS, fit_model=fit,
                          progress: bool = False) -> tuple[float, dict] | None:
    """The ``relight_weight`` of the residual correction that renders ``data``'s validation sessions best.

    Every ``options.relight_validation_every``-th session (``validation_sessions``) is held back, one model
    is trained on the rest with ``options`` (by ``fit_model``, ``train.fit``'s signature), and its renders of
    them, corrected by its training captures' residuals at each weight, are scored (PSNR after a per-channel
    gain, as ``validation_scores``). Costs one more training.

    Returns
    -------
    (weight, record) or None
        None where there are fewer than ``MIN_VALIDATION`` validation sessions. ``record`` holds the
        validation sessions, each weight's mean PSNR and the chosen weight (ties: the earlier in ``weights``,
        so the model's light in full where nothing tells them apart).
    """
    held = validation_sessions(data.sessions, options.relight_validation_every)
    if len(held) < MIN_VALIDATION:
        return None
    train, validation = data.split(held)
    model = fit_model(train, options.replace(relight_validation_every=0, validation_every=0, checkpoint_every=0),
                      progress=progress)
    renders = capture_renders(model, train)
    held_renders = [render_like(model, validation, i)["image"] for i in range(len(validation))]
    scores: dict[float, float] = {}
    for weight in weights:
        correction = ResidualCorrection.from_renders(renders, train, relight_weight=weight)
        scores[float(weight)] = float(np.mean([
            score_image(correction.apply(held_renders[i], validation.shading_labels[i]), validation.images[i],
                        validation.masks[i], True, False)["psnr"] for i in range(len(validation))]))
    chosen = max(scores, key=scores.get)  # ties: the earlier one
    log.info("relight weight on validation sessions %s: %s, chose %g", held,
             {k: round(v, 2) for k, v in scores.items()}, chosen)
    return chosen, {"validation_sessions": held, "psnr": {f"{k:g}": v for k, v in scores.items()},
                    "chosen": chosen}


def fit_correction(model, data: TrainingSet, options: TrainOptions, fit_model=fit, progress: bool = False
                   ) -> tuple[ResidualCorrection, dict | None]:
    """The residual correction of ``model`` (trained on ``data`` with ``options``) by ``data``'s captures, as
    ``ptl splat train`` saves it: its ``relight_weight`` chosen by ``choose_relight_weight`` where
    ``options.relight_validation_every`` is set and there are enough sessions, else 1.

    Returns
    -------
    (correction, record)
        ``record``: ``choose_relight_weight``'s, or None where no choice was made.
    """
    weight, record = 1.0, None
    if options.relight_validation_every:
        chosen = choose_relight_weight(data, options, fit_model=fit_model, progress=progress)
        if chosen is not None:
            weight, record = chosen
    return ResidualCorrection.fit(model, data, relight_weight=weight), record
