"""What time splatting is measured against: simple reconstructions and Weiss (2001) intrinsic images.

Reconstruction of an unseen moment from the training images (each fills a pixel only from images that
cover it):

``nearest_in_time``
    The training image closest in capture time ``t``, pixel by pixel the closest one that covers it.
``temporal_lowpass``
    A Gaussian-weighted average over ``t`` (``width`` in normalised time); ``tune_lowpass_width`` picks the
    width by leave-one-out on the training images (so held-out images never tune it).
``nearest_in_labels``
    The training image closest in the shading label space (time, sun, cloud; periodic labels wrapped).
``label_knn``
    The inverse-distance-weighted mean of the ``k`` training images closest in the shading labels;
    ``tune_knn`` picks ``k`` by leave-one-out on the training images.
``weiss_relit``
    Weiss's single reflectance (below) times the ``k``-nearest-in-labels mean of the training images'
    Weiss (grey) shadings: the intrinsic-image baseline made to predict an unseen moment.

Intrinsic images:

``weiss_intrinsic``
    Weiss, "Deriving intrinsic images from image sequences" (ICCV 2001): the median over the sequence of the
    log-image derivatives is the reflectance's derivative (shadows move, reflectance does not); integrating
    it with a Poisson solve (Neumann boundary, DCT) gives log reflectance; shading is image / reflectance.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence

import numpy as np
from scipy import fft

from ptl_core.splat.data import TrainingSet


def _fill_in_order(images: np.ndarray, masks: np.ndarray, order: np.ndarray) -> np.ndarray:
    out = np.zeros(images.shape[1:], np.float32)
    filled = np.zeros(masks.shape[1:], bool)
    for i in order:
        new = masks[i] & ~filled
        out[new] = images[i][new]
        filled |= new
        if filled.all():
            break
    return out


def nearest_in_time(train: TrainingSet, t: float) -> np.ndarray:
    """Per pixel, the covering training image nearest in ``t`` (normalised capture time)."""
    ts = train.reflectance_labels[:, 0]
    return _fill_in_order(train.images, train.masks, np.argsort(np.abs(ts - t), kind="stable"))


def label_distance(labels: np.ndarray, query: np.ndarray, periodic: Sequence[bool]) -> np.ndarray:
    """Euclidean distance in normalised label space with wrapped periodic dimensions."""
    d = labels - np.asarray(query)[None, :]
    d = np.where(np.asarray(periodic)[None, :], d - np.round(d), d)
    return np.sqrt((d * d).sum(1))


def nearest_in_labels(train: TrainingSet, shading_labels: np.ndarray) -> np.ndarray:
    """Per pixel, the covering training image nearest in the shading labels (t, sun, cloud)."""
    from ptl_core.splat.data import label_spec

    spec = label_spec(train.shading_names)
    dist = label_distance(train.shading_labels, shading_labels, spec.periodic)
    return _fill_in_order(train.images, train.masks, np.argsort(dist, kind="stable"))


def _knn_weights(train: TrainingSet, shading_labels: np.ndarray, k: int, exclude: int | None = None
                 ) -> tuple[np.ndarray, np.ndarray]:
    """(indices, weights) of the ``k`` training images nearest in the shading labels, inverse-distance
    weighted (an exact label match takes all the weight)."""
    from ptl_core.splat.data import label_spec

    return knn_weights(train.shading_labels, label_spec(train.shading_names).periodic, shading_labels, k, exclude)


def knn_weights(labels: np.ndarray, periodic: Sequence[bool], query: np.ndarray, k: int,
                exclude: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """(indices, weights) of the ``k`` rows of ``labels`` (M, n, normalised) nearest ``query``,
    inverse-distance weighted (an exact match takes all the weight); ``exclude``: a row left out."""
    dist = label_distance(labels, query, periodic)
    if exclude is not None:
        dist[exclude] = np.inf
    order = np.argsort(dist, kind="stable")[:max(1, min(k, len(labels) - (exclude is not None)))]
    w = 1.0 / np.maximum(dist[order], 1e-6)
    return order, (w / w.sum()).astype(np.float32)


def _weighted_mean(images: np.ndarray, masks: np.ndarray, w: np.ndarray) -> np.ndarray:
    """Per pixel, the ``w``-weighted mean of ``images`` (K, H, W[, C]) over those that cover it
    (``masks`` (K, H, W)); uncovered pixels 0."""
    wm = w[:, None, None] * masks
    den = np.maximum(wm.sum(0), 1e-8)
    if images.ndim == 4:
        return (np.einsum("mhw,mhwc->hwc", wm, images) / den[..., None]).astype(np.float32)
    return ((wm * images).sum(0) / den).astype(np.float32)


def label_knn(train: TrainingSet, shading_labels: np.ndarray, k: int, exclude: int | None = None) -> np.ndarray:
    """Inverse-distance-weighted mean of the ``k`` covering training images nearest in the shading labels."""
    order, w = _knn_weights(train, shading_labels, k, exclude)
    out = _weighted_mean(train.images[order], train.masks[order], w)
    hole = ~train.masks[order].any(0)
    if hole.any():  # none of the k covers it: the nearest image that does
        out[hole] = nearest_in_labels(train, shading_labels)[hole]
    return out


def tune_knn(train: TrainingSet, ks: Sequence[int] = (1, 2, 3, 5, 8)) -> tuple[int, dict[int, float]]:
    """The ``k`` of ``label_knn`` with the lowest leave-one-out masked MSE on the training images."""
    scores = {}
    for k in ks:
        errs = []
        for i in range(len(train)):
            pred = label_knn(train, train.shading_labels[i], k, exclude=i)
            m = train.masks[i]
            errs.append(float(((pred[m] - train.images[i][m]) ** 2).mean()))
        scores[int(k)] = float(np.mean(errs))
    return min(scores, key=scores.get), scores


def weiss_relit(train: TrainingSet, shading_labels: np.ndarray, k: int,
                intrinsic: tuple[np.ndarray, np.ndarray] | None = None) -> np.ndarray:
    """Weiss reflectance times the ``k``-nearest-in-labels mean Weiss shading (``intrinsic``: the
    ``weiss_intrinsic`` of ``train``, computed here when not given)."""
    refl, shad = intrinsic if intrinsic is not None else weiss_intrinsic(train.images, train.masks)
    order, w = _knn_weights(train, shading_labels, k)
    return refl * _weighted_mean(shad[order], train.masks[order], w)[..., None]


def temporal_lowpass(train: TrainingSet, t: float, width: float, exclude: int | None = None) -> np.ndarray:
    """Gaussian-weighted mean over capture time of the covering training images."""
    ts = train.reflectance_labels[:, 0]
    w = np.exp(-0.5 * ((ts - t) / width) ** 2).astype(np.float32)
    if exclude is not None:
        w[exclude] = 0.0
    wm = w[:, None, None] * train.masks
    den = wm.sum(0)
    num = np.einsum("mhw,mhwc->hwc", wm, train.images)
    # Where every weight underflows (far from all covering images), fall back to the nearest in time.
    fallback = den < 1e-8
    out = num / np.maximum(den, 1e-8)[..., None]
    if fallback.any():
        out[fallback] = nearest_in_time(train, t)[fallback]
    return out.astype(np.float32)


def tune_lowpass_width(train: TrainingSet, widths: Sequence[float] = (0.005, 0.01, 0.02, 0.04, 0.08, 0.16, 0.32)
                       ) -> tuple[float, dict[float, float]]:
    """The width with the lowest leave-one-out masked MSE on the training images, and every width's MSE."""
    ts = train.reflectance_labels[:, 0]
    scores = {}
    for w in widths:
        errs = []
        for i in range(len(train)):
            pred = temporal_lowpass(train, float(ts[i]), w, exclude=i)
            m = train.masks[i]
            errs.append(float(((pred[m] - train.images[i][m]) ** 2).mean()))
        scores[float(w)] = float(np.mean(errs))
    best = min(scores, key=scores.get)
    return best, scores


def poisson_integrate(gx: np.ndarray, gy: np.ndarray) -> np.ndarray:
    """Least-squares surface whose forward differences are (gx, gy); Neumann boundary, DCT solve.

    ``gx[y, x]`` = f[y, x+1] - f[y, x] (last column ignored), ``gy`` likewise along rows. Mean zero.
    """
    h, w = gx.shape
    gx = gx.copy()
    gy = gy.copy()
    gx[:, -1] = 0.0
    gy[-1, :] = 0.0
    # Divergence with backward differences (the adjoint of the forward difference).
    div = gx.copy()
    div[:, 1:] -= gx[:, :-1]
    div += gy
    div[1:, :] -= gy[:-1, :]
    d = fft.dctn(div, type=2, norm="ortho")
    ky = 2 * np.cos(np.pi * np.arange(h) / h) - 2
    kx = 2 * np.cos(np.pi * np.arange(w) / w) - 2
    denom = ky[:, None] + kx[None, :]
    denom[0, 0] = 1.0
    d = d / denom
    d[0, 0] = 0.0
    return fft.idctn(d, type=2, norm="ortho")


def weiss_intrinsic(images: np.ndarray, masks: np.ndarray, eps: float = 1e-3) -> tuple[np.ndarray, np.ndarray]:
    """Weiss (2001) intrinsic images of a registered sequence.

    Parameters
    ----------
    images : (M, H, W, 3) float array, linear light
    masks : (M, H, W) bool array, coverage

    Returns
    -------
    reflectance : (H, W, 3)
        Up to one global scale per channel (normalised to the images' mean).
    shading : (M, H, W)
        ``mean_c(image / reflectance)`` per image, 0 where uncovered.
    """
    logs = np.log(np.maximum(images, 0) + eps)
    ok_x = masks[:, :, 1:] & masks[:, :, :-1]
    ok_y = masks[:, 1:, :] & masks[:, :-1, :]
    refl = np.zeros(images.shape[1:], np.float64)
    for c in range(3):
        gx = np.where(ok_x, logs[:, :, 1:, c] - logs[:, :, :-1, c], np.nan)
        gy = np.where(ok_y, logs[:, 1:, :, c] - logs[:, :-1, :, c], np.nan)
        # pixels no capture covers are all-NaN: their gradient is 0 (nan_to_num), not worth a warning
        with np.errstate(all="ignore"), warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            mx = np.nan_to_num(np.nanmedian(gx, axis=0))
            my = np.nan_to_num(np.nanmedian(gy, axis=0))
        fx = np.zeros(images.shape[1:3])
        fy = np.zeros(images.shape[1:3])
        fx[:, :-1] = mx
        fy[:-1, :] = my
        refl[..., c] = np.exp(poisson_integrate(fx, fy))
    cover = masks.any(0)
    mean_img = (images * masks[..., None]).sum((0, 1, 2)) / max(masks.sum(), 1)
    refl *= mean_img / np.maximum(refl[cover].mean(0), 1e-8)
    shading = np.where(masks, (images / np.maximum(refl, 1e-6)[None]).mean(-1), 0.0)
    return refl.astype(np.float32), shading.astype(np.float32)
