"""Time splatting corrected by what it gets wrong at its own training captures (regression kriging).

A render at a moment nobody photographed (``SplatModel.render`` with the weather unknown) is a smooth
function of the labels; what the labels do not explain (that day's haze, a wet square, the snow line) is
missing from it. The training captures hold exactly that: each one's *residual*, the capture over the model's
render at the capture's labels with the weather unknown, as the held-out render would be made. Regression
kriging adds the residuals of the captures nearest in the labels to the model's render::

    log(I(l) + eps) = log(M(l) + eps) + sum_k w_k(l) r_k,   r_k = log(I_k + eps) - log(M(l_k) + eps) - c_k

``M(l)`` the model's render, ``I_k`` training capture ``k`` and ``c_k`` its per-channel mean log ratio over
the pixels it covers (the camera's auto-exposure and white balance, which no label carries: the residuals
keep only where and how the capture differs, so captures that cover different parts of the canvas do not
leave their exposure behind as a seam); ``w_k`` the
inverse-distance weights of the ``k`` captures nearest in the shading labels, as label-kNN uses
(``baselines.label_knn``), each pixel averaged over the captures that cover it. The residual is a ratio
(additive in log light), so a correction learned in a bright capture does not overshoot a dark one. ``k`` is
chosen by leave-one-out over the training captures' residuals (``tune_residual_k``); the correction is not
shrunk, because leave-one-out on residuals the model was fitted to would always ask for shrinkage (their
residuals are smaller than a held-out moment's).

This is beyond the paper, whose renders come from the model alone; ``evaluate.heldout_scores`` reports both
(``splat`` and ``splat_residual``).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np

from ptl_core.splat import baselines
from ptl_core.splat.data import TrainingSet
from ptl_core.splat.evaluate import fit_gain, render_like

EPS = 1e-3  # linear light; keeps log() finite in black pixels
RESIDUAL_KS = (1, 2, 3, 5, 8, 13)


def capture_residuals(renders: np.ndarray, train: TrainingSet) -> np.ndarray:
    """Log residuals ``r_k`` (M, H, W, 3) of the training captures against ``renders`` (M, H, W, 3), the
    model's renders at their labels with the weather unknown (linear light, the captures' size), each
    channel's mean over the covered pixels removed; 0 where a capture does not cover the canvas."""
    out = np.zeros(train.images.shape, np.float32)
    for k in range(len(train)):
        m = train.masks[k]
        if m.sum() < 16:
            continue
        r = np.log(np.maximum(train.images[k], 0) + EPS) - np.log(np.maximum(renders[k], 0) + EPS)
        out[k] = np.where(m[..., None], r - r[m].mean(0), 0.0)
    return out


def correct(render: np.ndarray, residuals: np.ndarray, train: TrainingSet, shading_labels: np.ndarray,
            k: int, exclude: int | None = None) -> np.ndarray:
    """``render`` (H, W, 3) times the exponentiated inverse-distance-weighted mean residual of the ``k``
    training captures nearest in ``shading_labels`` (normalised; ``exclude``: a capture left out)."""
    order, w = baselines._knn_weights(train, shading_labels, k, exclude)
    corr = baselines._weighted_mean(residuals[order], train.masks[order], w)
    return ((np.maximum(render, 0) + EPS) * np.exp(corr) - EPS).astype(np.float32)


def tune_residual_k(renders: np.ndarray, residuals: np.ndarray, train: TrainingSet,
                    ks: Sequence[int] = RESIDUAL_KS) -> tuple[int, dict[int, float]]:
    """The ``k`` of ``correct`` with the lowest leave-one-out masked MSE on the training captures (each
    capture's render corrected by the others' residuals, after its per-channel gain), and every ``k``'s MSE."""
    scores = {}
    for k in ks:
        errs = []
        for j in range(len(train)):
            m = train.masks[j]
            if m.sum() < 16:
                continue
            pred = correct(renders[j], residuals, train, train.shading_labels[j], k, exclude=j)
            pred = fit_gain(pred, train.images[j], m)
            errs.append(float(((pred[m] - train.images[j][m]) ** 2).mean()))
        scores[int(k)] = float(np.mean(errs)) if errs else float("inf")
    return min(scores, key=scores.get), scores


@dataclass
class ResidualCorrection:
    """The training captures' residuals against a model and the ``k`` chosen for them (``fit``)."""

    train: TrainingSet
    residuals: np.ndarray  # (M, H, W, 3) float32
    k: int
    loo_mse: dict[int, float]

    @classmethod
    def fit(cls, model, train: TrainingSet, ks: Sequence[int] = RESIDUAL_KS) -> ResidualCorrection:
        """Render ``model`` at every training capture's labels (weather unknown), take the residuals and
        choose ``k`` by leave-one-out. Costs one render per capture (and per latent sample)."""
        renders = np.stack([render_like(model, train, j)["image"] for j in range(len(train))])
        residuals = capture_residuals(renders, train)
        k, scores = tune_residual_k(renders, residuals, train, ks)
        return cls(train, residuals, k, scores)

    def apply(self, render: np.ndarray, shading_labels: np.ndarray) -> np.ndarray:
        """``render`` (the model's, at normalised ``shading_labels``, the captures' size) corrected."""
        if render.shape != self.residuals.shape[1:]:
            raise ValueError(f"render of shape {render.shape} does not match the captures' "
                             f"{self.residuals.shape[1:]}: render at the training set's size")
        return correct(render, self.residuals, self.train, shading_labels, self.k)
