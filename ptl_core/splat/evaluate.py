"""Scoring a fitted model on held-out sessions and its intrinsic images, side by side with the baselines.

Held-out reconstruction: each held-out session is rendered at its labels with the mean exposure, and every
baseline predicts it from the training images only; scores are on covered pixels, sRGB-encoded. With
``extended=True`` the label-kNN and Weiss baselines and the oracle join them (``EXTENDED_METHODS``), and
``gain=True`` fits one gain per channel (linear light, least squares on the covered pixels) to every
prediction before it is scored: a camera's auto-exposure and white balance, which no method can know from
labels, then cost none of them anything.
Intrinsic images: scale-invariant MSE of reflectance and of shading against known truth (synthetic scenes),
everywhere and inside cast shadows, next to Weiss (2001) computed on the same training images.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import numpy as np
import pandas as pd
import torch

from ptl_core import metrics
from ptl_core.images import linear_to_srgb
from ptl_core.splat import baselines
from ptl_core.splat.data import TrainingSet, normalise_labels
from ptl_core.splat.model import SplatModel
from ptl_core.splat.train import TrainOptions, fit

if TYPE_CHECKING:  # residual builds on this module (render_like, fit_gain)
    from ptl_core.splat.residual import ResidualCorrection

METHODS = ("splat", "nearest_time", "lowpass_time", "nearest_labels")
# ``splat_residual``: the model's render corrected by its training captures' residuals (``residual``).
RESIDUAL_METHOD = "splat_residual"
# ``oracle``: per held-out image the single training image that scores best against it (PSNR, after the
# gain where fitted), picked knowing the answer: the ceiling of every method that returns one capture.
EXTENDED_METHODS = (*METHODS, "label_knn", "weiss", "oracle")


def fit_gain(pred: np.ndarray, truth: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``pred`` times the per-channel gain that best fits ``truth`` on ``mask`` (least squares, linear light)."""
    p, t = pred[mask].astype(np.float64), truth[mask].astype(np.float64)
    gain = (p * t).sum(0) / np.maximum((p * p).sum(0), 1e-12)
    return (pred * gain.astype(np.float32)).astype(np.float32)


def score_image(pred: np.ndarray, truth: np.ndarray, mask: np.ndarray, gain: bool, with_lpips: bool) -> dict:
    """PSNR and SSIM (and LPIPS) of linear-light ``pred`` against ``truth`` on ``mask``, in sRGB, after the
    per-channel gain (``fit_gain``) where ``gain``."""
    if gain:
        pred = fit_gain(pred, truth, mask)
    p = linear_to_srgb(np.clip(pred, 0, 1))
    t = linear_to_srgb(np.clip(truth, 0, 1))
    out = {"psnr": metrics.psnr(p, t, mask), "ssim": metrics.ssim(p, t, mask)}
    if with_lpips:
        out["lpips"] = metrics.lpips(p, t, mask)
    return out


def oracle_index(train: TrainingSet, truth: np.ndarray, mask: np.ndarray, gain: bool = True) -> int:
    """The training image with the best PSNR against ``truth`` on the pixels both cover (after the gain)."""
    best, best_psnr = 0, -np.inf
    for j in range(len(train)):
        both = mask & train.masks[j]
        if both.sum() < 16:
            continue
        value = score_image(train.images[j], truth, both, gain, False)["psnr"]
        if value > best_psnr:
            best, best_psnr = j, value
    return best


def render_like(model: SplatModel, data: TrainingSet, index: int, long_side: int | None = None) -> dict:
    """Render the model at the labels of ``data``'s image ``index`` (mean exposure); numpy (H, W, C) arrays."""
    if long_side is None:
        long_side = max(data.images.shape[1:3])
    # The model's own label names: it may take more reflectance labels than the data's default.
    row = with_unknown_latents(model, data.labels.iloc[[index]])
    with torch.no_grad():
        out = model.render(normalise_labels(row, model.reflectance.spec.names)[0],
                           normalise_labels(row, model.shading.spec.names)[0], long_side=long_side)
    return {k: v.permute(1, 2, 0).cpu().numpy() for k, v in out.items()}


def with_unknown_latents(model: SplatModel, rows: pd.DataFrame) -> pd.DataFrame:
    """``rows`` with NaN for the model's latent labels they do not hold: ``SplatModel.render`` averages
    over those (the captures' learned values)."""
    missing = {n: np.nan for n in model.config.latent_labels if n not in rows or rows[n].isna().all()}
    return rows.assign(**missing) if missing else rows


def heldout_predictions(model: SplatModel | None, train: TrainingSet, held: TrainingSet,
                        lowpass_width: float, knn: int | None = None,
                        residual: ResidualCorrection | None = None) -> dict[str, list[np.ndarray]]:
    """Linear-light predictions of every held-out image by each method (with ``knn``, the ``k`` of
    label-kNN and Weiss, those two as well; with ``residual``, the model's render corrected by it as
    ``splat_residual``)."""
    preds = {m: [] for m in METHODS + (("label_knn", "weiss") if knn else ()) + ((RESIDUAL_METHOD,) if residual
                                                                               else ())}
    intrinsic = baselines.weiss_intrinsic(train.images, train.masks) if knn else None
    for i in range(len(held)):
        t = float(held.reflectance_labels[i, 0])
        if model is not None:
            preds["splat"].append(render_like(model, held, i)["image"])
            if residual is not None:
                preds[RESIDUAL_METHOD].append(residual.apply(preds["splat"][-1], held.shading_labels[i]))
        preds["nearest_time"].append(baselines.nearest_in_time(train, t))
        preds["lowpass_time"].append(baselines.temporal_lowpass(train, t, lowpass_width))
        preds["nearest_labels"].append(baselines.nearest_in_labels(train, held.shading_labels[i]))
        if knn:
            preds["label_knn"].append(baselines.label_knn(train, held.shading_labels[i], knn))
            preds["weiss"].append(baselines.weiss_relit(train, held.shading_labels[i], knn, intrinsic))
    return {k: v for k, v in preds.items() if v}


def heldout_scores(model: SplatModel | None, train: TrainingSet, held: TrainingSet, with_lpips: bool = False,
                   lowpass_width: float | None = None, extended: bool = False, gain: bool = False,
                   per_image: bool = False, residual: bool | ResidualCorrection = False) -> dict:
    """Mean PSNR / SSIM (/ LPIPS) over the held-out images for each method, plus the tuned low-pass width.

    ``extended``: label-kNN (``k`` tuned by leave-one-out on ``train``), Weiss and the oracle too (its
    training image per held-out one under ``oracle_index``); ``gain``: a per-channel gain fitted to each
    prediction first (see the module docstring); ``per_image``: every image's scores too (``per_image``
    under each method); ``residual``: the model corrected by its training captures' residuals too
    (``splat_residual``, ``ptl_core.splat.residual``; its ``k`` as ``residual_k``; True fits the correction,
    a ``ResidualCorrection`` already fitted to ``model`` and ``train`` is used as it is). Masks: the held-out
    image's; the oracle's is where it and its capture both cover.
    """
    if lowpass_width is None:
        lowpass_width, _ = baselines.tune_lowpass_width(train)
    out = {"lowpass_width": lowpass_width, "n_heldout": len(held)}
    knn = None
    if extended:
        knn, _ = baselines.tune_knn(train)
        out["knn"] = knn
    correction = None
    if residual is not False and model is not None:
        from ptl_core.splat.residual import ResidualCorrection

        correction = ResidualCorrection.fit(model, train) if residual is True else residual
        out["residual_k"] = correction.k
    preds = heldout_predictions(model, train, held, lowpass_width, knn, correction)
    masks = {name: [held.masks[i] for i in range(len(held))] for name in preds}
    if extended:
        picks = [oracle_index(train, held.images[i], held.masks[i], gain) for i in range(len(held))]
        preds["oracle"] = [train.images[j] for j in picks]
        masks["oracle"] = [held.masks[i] & train.masks[j] for i, j in enumerate(picks)]
        out["oracle_sessions"] = [int(train.sessions[j]) for j in picks]
    for name, images in preds.items():
        rows = [score_image(pred, held.images[i], masks[name][i], gain, with_lpips) for i, pred in enumerate(images)]
        out[name] = {k: float(np.mean([r[k] for r in rows])) for k in rows[0]}
        if per_image:
            out[name]["per_image"] = rows
    return out


def intrinsic_scores(model: SplatModel, train: TrainingSet, truth: dict) -> dict:
    """SI-MSE of reflectance and shading vs truth for the model and for Weiss, on the training images.

    ``truth`` holds ``reflectance`` (M, H, W, 3), ``shading`` (M, H, W) and ``shadow`` (M, H, W) bool, the
    cast shadows, for the images of ``train`` in order; an optional ``dark`` (M, H, W) bool (every dark
    region, lit or not at other moments) is scored too, as ``si_mse_refl_dark``. Shading is compared per
    image (RGB shading by its brightness, see ``grey_split``); reflectance per image for the model (it may
    change over time) and the single Weiss reflectance against each image's truth.
    """
    w_refl, w_shad = baselines.weiss_intrinsic(train.images, train.masks)
    regions = [k for k in ("shadow", "dark") if k in truth]
    rows = {name: {"refl": [], "shad": [], **{f"refl_{k}": [] for k in regions}} for name in ("splat", "weiss")}
    for i in range(len(train)):
        out = render_like(model, train, i)
        m = train.masks[i]
        refl_i, shad_i = grey_split(out["reflectance"], out["shading"])
        for name, refl, shad in (("splat", refl_i, shad_i),
                                 ("weiss", w_refl, w_shad[i])):
            rows[name]["refl"].append(metrics.scale_invariant_mse(refl, truth["reflectance"][i], m))
            rows[name]["shad"].append(metrics.scale_invariant_mse(shad, truth["shading"][i], m))
            for k in regions:
                sh = truth[k][i] & m
                if sh.sum() >= 4:
                    # Reflectance error where a shadow falls, at the scale fitted over the whole image.
                    rows[name][f"refl_{k}"].append(shadow_reflectance_error(refl, truth["reflectance"][i], m, sh))
    return {name: {f"si_mse_{k}": float(np.mean(v)) if v else float("nan") for k, v in r.items()}
            for name, r in rows.items()}


def grey_split(reflectance: np.ndarray, shading: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(reflectance (H, W, 3), grey shading (H, W)) of a render whose shading has 1 or 3 channels.

    RGB shading is split into its brightness (the geometric mean of the channels, what the grey truth
    holds) and its colour, which goes with the reflectance: the product is unchanged.
    """
    grey = np.exp(np.log(np.maximum(shading, 1e-12)).mean(-1))
    return reflectance * (shading / grey[..., None]), grey


def shadow_reflectance_error(pred: np.ndarray, truth: np.ndarray, mask: np.ndarray, shadow: np.ndarray) -> float:
    """MSE of ``pred`` against ``truth`` inside ``shadow``, at the one scale fitted over all of ``mask``."""
    p, t = pred[mask].astype(np.float64), truth[mask].astype(np.float64)
    a = float((p * t).sum() / max((p * p).sum(), 1e-12))
    return float(((a * pred[shadow] - truth[shadow]) ** 2).mean())


def choose_options(train: TrainingSet, options: TrainOptions, candidates: dict[str, dict], n_validation: int = 5,
                   with_lpips: bool = True) -> tuple[str, dict]:
    """Pick among option changes by how they reconstruct validation sessions taken from ``train``.

    ``n_validation`` sessions spread over time are held out of ``train``; a model is fitted for each of
    ``candidates`` (name -> option changes, flat names as ``TrainOptions.replace`` takes them) on the rest
    and scored on them. The choice has the best mean rank over PSNR, SSIM and (``with_lpips``) LPIPS, the
    first candidate on a tie. Sessions held out for testing are never seen: only ``train`` is used.
    Returns (name, {name: validation scores}).
    """
    sessions = np.sort(train.sessions)
    if len(sessions) < n_validation + 2:
        raise ValueError(f"{len(sessions)} training sessions are too few to hold {n_validation} out for validation")
    pick = np.linspace(0, len(sessions) - 1, n_validation + 2)[1:-1].round().astype(int)
    fit_set, val_set = train.split(sessions[pick].tolist())
    scores = {}
    for name, change in candidates.items():
        model = fit(fit_set, options.replace(**change))
        scores[name] = heldout_scores(model, fit_set, val_set, with_lpips=with_lpips)["splat"]
    metrics_used = [("psnr", True), ("ssim", True)] + ([("lpips", False)] if with_lpips else [])
    names = list(candidates)
    rank = {n: 0.0 for n in names}
    for key, higher in metrics_used:
        order = sorted(names, key=lambda n: -scores[n][key] if higher else scores[n][key])
        for r, n in enumerate(order):
            rank[n] += r / len(metrics_used)
    return min(names, key=lambda n: (rank[n], names.index(n))), scores
