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

``relight_weight`` (``a``; 1 unless validation sessions chose another, ``select.fit_correction``) says how
far the model's light is trusted: the residuals are taken against ``a log M`` and the render enters as
``a log M(l)``, so the prediction is::

    log I(l) = sum_k w_k (log I_k - c_k) + a (log M(l) - sum_k w_k log M(l_k))

(up to a constant per channel, which the exposure takes): the nearest captures, exposure removed, moved by
``a`` times the model's change of light from their labels to ``l``. 1 is the regression kriging above; 0
keeps of the model only its exposure estimates, for scenes whose labels do not say what the light was (a
webcam serving stale frames under new time stamps). Leave-one-out cannot choose it (the model was fitted to
those captures, so its light always looks right there); ``ptl_core.splat.select.choose_relight_weight``
chooses it on validation sessions of a model trained without them.

This is beyond the paper, whose renders come from the model alone; ``evaluate.heldout_scores`` reports both
(``splat`` and ``splat_residual``).
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ptl_core.splat import baselines
from ptl_core.splat.data import TrainingSet, evenly_spaced

EPS = 1e-3  # linear light; keeps log() finite in black pixels
RESIDUAL_KS = (1, 2, 3, 5, 8, 13)
RELIGHT_WEIGHTS = (1.0, 0.75, 0.5, 0.25, 0.0)  # choose_relight_weight's candidates; ties keep the first
LOO_MAX_CAPTURES = 256  # leave-one-out on at most this many captures: six k's need no more to be told apart


def capture_residuals(renders: np.ndarray, train: TrainingSet, relight_weight: float = 1.0) -> np.ndarray:
    """Log residuals ``r_k`` (M, H, W, 3) of the training captures against ``renders`` (M, H, W, 3), the
    model's renders at their labels with the weather unknown (linear light, the captures' size; in log light
    weighted by ``relight_weight``), each channel's mean over the covered pixels removed; 0 where a capture
    does not cover the canvas."""
    out = np.zeros(train.images.shape, np.float32)
    for k in range(len(train)):
        m = train.masks[k]
        if m.sum() < 16:
            continue
        r = np.log(np.maximum(train.images[k], 0) + EPS) - relight_weight * np.log(np.maximum(renders[k], 0) + EPS)
        out[k] = np.where(m[..., None], r - r[m].mean(0), 0.0)
    return out


def correct(render: np.ndarray, residuals: np.ndarray, train: TrainingSet, shading_labels: np.ndarray,
            k: int, exclude: int | None = None, relight_weight: float = 1.0) -> np.ndarray:
    """``render`` (H, W, 3; raised to ``relight_weight``, that of the ``residuals``) times the exponentiated
    inverse-distance-weighted mean residual of the ``k`` training captures nearest in ``shading_labels``
    (normalised; ``exclude``: a capture left out)."""
    order, w = baselines._knn_weights(train, shading_labels, k, exclude)
    return apply_log_factor(render, baselines._weighted_mean(residuals[order], train.masks[order], w),
                            relight_weight)


def tune_residual_k(renders: np.ndarray, residuals: np.ndarray, train: TrainingSet,
                    ks: Sequence[int] = RESIDUAL_KS, max_captures: int = LOO_MAX_CAPTURES,
                    relight_weight: float = 1.0) -> tuple[int, dict[int, float]]:
    """The ``k`` of ``correct`` with the lowest leave-one-out masked MSE on the training captures (each
    capture's render corrected by the others' residuals, after its per-channel gain), and every ``k``'s MSE.

    With more than ``max_captures`` captures, the left-out ones are that many spread evenly over them (their
    neighbours are still all the others): the cost stops growing with the project (2857 sessions: 6 x 2857
    corrected renders otherwise, most of the 10k scale run's splat stage)."""
    from ptl_core.splat.evaluate import fit_gain  # torch: only the fitting needs it, not reading a saved one

    left_out = evenly_spaced(len(train), max_captures)
    scores = {}
    for k in ks:
        errs = []
        for j in left_out:
            m = train.masks[j]
            if m.sum() < 16:
                continue
            pred = correct(renders[j], residuals, train, train.shading_labels[j], k, exclude=j,
                           relight_weight=relight_weight)
            pred = fit_gain(pred, train.images[j], m)
            errs.append(float(((pred[m] - train.images[j][m]) ** 2).mean()))
        scores[int(k)] = float(np.mean(errs)) if errs else float("inf")
    return min(scores, key=scores.get), scores


@dataclass
class ResidualCorrection:
    """The training captures' residuals against a model and the ``k`` chosen for them (``fit``).

    It holds what ``correct`` needs and nothing of the training images, so it can be saved beside the model
    (``save``, ``load``: ``ptl splat train`` writes ``PROJECT/splat/residuals.npz``) and sent to the browser.

    Attributes
    ----------
    residuals : (M, H, W, 3) float32
        Log residuals ``r_k`` (``capture_residuals``), 0 where a capture does not cover the canvas.
    masks : (M, H, W) bool
        Where each capture covers the canvas.
    labels : (M, n) float32
        The captures' normalised shading labels, under ``names`` (``periodic`` wraps).
    k : int
        Captures averaged per query (chosen by leave-one-out).
    loo_mse : dict
        Every tried ``k``'s leave-one-out MSE.
    sessions : (M,) int
        The captures' sessions.
    relight_weight : float
        How far the model's light is trusted (the module docstring): the residuals are against the renders
        raised to it, and so is the render it corrects. 1: regression kriging.
    """

    residuals: np.ndarray
    masks: np.ndarray
    labels: np.ndarray
    names: tuple[str, ...]
    periodic: tuple[bool, ...]
    k: int
    loo_mse: dict[int, float]
    sessions: np.ndarray
    relight_weight: float = 1.0

    @classmethod
    def fit(cls, model, train: TrainingSet, ks: Sequence[int] = RESIDUAL_KS,
            relight_weight: float = 1.0) -> ResidualCorrection:
        """Render ``model`` at every training capture's labels (weather unknown), take the residuals and
        choose ``k`` by leave-one-out. Costs one render per capture (and per latent sample)."""
        return cls.from_renders(capture_renders(model, train), train, ks, relight_weight)

    @classmethod
    def from_renders(cls, renders: np.ndarray, train: TrainingSet, ks: Sequence[int] = RESIDUAL_KS,
                     relight_weight: float = 1.0) -> ResidualCorrection:
        """As ``fit``, from the model's renders at the captures' labels (``capture_renders``) made already."""
        from ptl_core.splat.data import label_spec

        residuals = capture_residuals(renders, train, relight_weight)
        k, scores = tune_residual_k(renders, residuals, train, ks, relight_weight=relight_weight)
        return cls(residuals, train.masks.copy(), train.shading_labels.astype(np.float32),
                   tuple(train.shading_names), tuple(bool(v) for v in label_spec(train.shading_names).periodic),
                   k, scores, np.asarray(train.sessions, np.int64), float(relight_weight))

    def log_factor(self, shading_labels: np.ndarray) -> np.ndarray:
        """The correction's log factor (H, W, 3) at normalised ``shading_labels`` (under ``names``): the
        inverse-distance-weighted mean residual of the ``k`` captures nearest, 0 where none of them covers."""
        order, w = baselines.knn_weights(self.labels, self.periodic, shading_labels, self.k)
        return baselines._weighted_mean(self.residuals[order].astype(np.float32), self.masks[order], w)

    def apply(self, render: np.ndarray, shading_labels: np.ndarray) -> np.ndarray:
        """``render`` (the model's, at normalised ``shading_labels``, the captures' size) corrected."""
        if render.shape != self.residuals.shape[1:]:
            raise ValueError(f"render of shape {render.shape} does not match the captures' "
                             f"{self.residuals.shape[1:]}: render at the training set's size")
        return apply_log_factor(render, self.log_factor(shading_labels), self.relight_weight)

    def save(self, path: str | os.PathLike, **meta) -> Path:
        """Write to ``path`` (``.npz``, atomically): residuals as float16 (half the memory; 1e-3 relative in
        log light, far below a JPEG's step), the rest as is; ``meta`` (JSON values) kept beside."""
        from ptl_core.project import atomic_write_with

        def writer(tmp: Path) -> None:
            with open(tmp, "wb") as f:
                np.savez_compressed(f, residuals=self.residuals.astype(np.float16), masks=self.masks,
                                    labels=self.labels, sessions=self.sessions,
                                    meta=np.array(json.dumps({"names": list(self.names),
                                                              "periodic": list(self.periodic), "k": int(self.k),
                                                              "relight_weight": float(self.relight_weight),
                                                              "loo_mse": {str(a): b for a, b in
                                                                          self.loo_mse.items()},
                                                              **meta})))

        atomic_write_with(Path(path), writer, suffix=".npz")
        return Path(path)

    @classmethod
    def load(cls, path: str | os.PathLike) -> tuple[ResidualCorrection, dict]:
        """A correction written by ``save``, and the ``meta`` saved with it."""
        with np.load(path, allow_pickle=False) as z:
            meta = json.loads(str(z["meta"]))
            out = cls(z["residuals"].astype(np.float32), z["masks"].astype(bool), z["labels"].astype(np.float32),
                      tuple(meta.pop("names")), tuple(bool(v) for v in meta.pop("periodic")), int(meta.pop("k")),
                      {int(a): float(b) for a, b in meta.pop("loo_mse").items()}, z["sessions"].astype(np.int64),
                      float(meta.pop("relight_weight", 1.0)))  # files from before the weight: 1
        return out, meta


def apply_log_factor(render: np.ndarray, log_factor: np.ndarray, relight_weight: float = 1.0) -> np.ndarray:
    """``render`` (linear) raised to ``relight_weight``, times ``exp(log_factor)``, in the ``EPS``-offset light
    the residuals are taken in."""
    return apply_factor(render, np.exp(log_factor), relight_weight)


def apply_factor(render: np.ndarray, factor: np.ndarray, relight_weight: float = 1.0) -> np.ndarray:
    """``apply_log_factor`` with the factor already exponentiated (as the browser's, resized, is)."""
    lit = np.maximum(render, 0) + EPS
    if relight_weight != 1.0:
        lit = lit ** np.float32(relight_weight)
    return (lit * factor - EPS).astype(np.float32)


def capture_renders(model, train: TrainingSet) -> np.ndarray:
    """``model``'s renders (M, H, W, 3, linear) at every training capture's labels, the weather unknown (as a
    held-out render is made): what the residuals are taken against."""
    from ptl_core.splat.evaluate import render_like

    return np.stack([render_like(model, train, j)["image"] for j in range(len(train))])


RESIDUALS_FILE = "residuals.npz"  # in PROJECT/splat/: the training captures' residuals (ResidualCorrection)


def model_stamp(model_path: str | os.PathLike) -> dict:
    """Size and modification time of a saved model: ``residuals.npz`` records its model's, so a model
    trained again (or replaced by hand) is not corrected with another model's residuals."""
    st = Path(model_path).stat()
    return {"size": st.st_size, "mtime_ns": st.st_mtime_ns}


def load_residuals(project) -> ResidualCorrection | None:
    """``PROJECT/splat/residuals.npz`` if it was written for the ``model.pt`` there now, else None (no
    torch needed); ValueError naming the file where it cannot be read."""
    from ptl_core.project import as_project

    project = as_project(project)
    path, model_path = project.splat_dir / RESIDUALS_FILE, project.splat_dir / "model.pt"
    if not path.exists() or not model_path.exists():
        return None
    try:
        correction, meta = ResidualCorrection.load(path)
    except Exception as exc:  # a truncated or foreign file (zipfile, JSON or key errors): say which and why
        raise ValueError(f"{path}: unreadable residuals ({exc.__class__.__name__}: {exc}); "
                         "`ptl splat train` writes them again") from exc
    return correction if meta.get("model") == model_stamp(model_path) else None
