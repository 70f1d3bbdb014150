"""Fitting a ``SplatModel`` to a ``TrainingSet`` ("Pocket Time-Lapse", Sec. 6 time splatting): initialisation,
the loss, the training loop, checkpoints.

The pipeline (``fit``; options in ``ptl_core.splat.options``):

1. ``initialise``: Gaussians are placed where pixels change over time (paper 6.1.5): positions are drawn with
   probability ``uniform_share + (1 - uniform_share) * normalised temporal std``, each set with its own share
   (reflectance covers everything, shading goes where things change). Image sizes follow the local density
   (sigma = 0.7 / sqrt(density)); reflectance amplitudes are scaled so the additive sum starts near the
   images; shading starts at S = 1 (zero log-amplitude).
   Label means are a random training image's labels. Reflectance colours are that image's shadow-free
   estimate (``shadow_free_reference``: a high percentile over brightness-normalised captures near its time)
   rather than the capture itself, which may hold a shadow.
2. Each step renders one training image at its labels plus label noise (std = ``label_noise`` times the mean
   distance to the sample's 2 nearest neighbours in label space, so densely sampled label regions are not
   blurred and sparse ones are smoothed) and takes an Adam step on the masked loss::

       loss = (1 - ssim_weight) * L1 + ssim_weight * (1 - SSIM)         sRGB-encoded, covered pixels only
            + reflectance_tv * mean |dR/dt|                              reflectance is piecewise constant
                                                                         in time; shadows are not
            + reflectance_prior * mean |log R - log R_ref - c|           R near a shadow-free estimate of the
                                                                         capture, up to the scale c (median)
            + gauge_weight * mean(log S)^2                               fixes the R x S scale ambiguity
            + shading_l1 * mean(|log S|)                                 (off by default: it pushes shadows
                                                                         that most captures share into R)
            + shading_chroma * mean |log S_c - mean_c log S|             RGB shading only: its colour stays
                                                                         near grey unless the data needs it
            + exposure_weight * log(L_exp)^2                             lighting goes to labels, not to the
                                                                         per-image exposure (which a held-out
                                                                         render cannot know)

   L1 and SSIM are taken on sRGB-encoded values (``loss_space``), as the images are seen and scored: in
   linear light a cast shadow weighs a fraction of a lit region. With ``trim_fraction`` (beyond the paper)
   the worst-fitted fraction of each render's pixels leaves both (a trimmed loss against transients).
   ``dR/dt`` comes from the same rasterisation as R (``SplatModel.render(..., reflectance_rate=True)``).
   Reflectance label widths have a floor
   (``reflectance_min_sigma_t``): R cannot follow one capture's shadows, it can only change over the months,
   so what varies with the sun must go to S. ``R_ref`` (``shadow_free_reference``) is, per pixel, a high
   percentile over the brightness-normalised captures within 0.15 in t of the capture: shadows only darken,
   so it sees past them, and it follows a reflectance change because only nearby times count (where Weiss's
   one median over the whole sequence cannot). Without these two priors R keeps the shadows that most
   captures share. Both fall to ``prior_decay`` of their weight by the last step: they set the R/S split
   early, the data term then sharpens the fit.
   The percentile alone makes every surface's brightest moment S = 1: a facade lit only in the morning then
   gets its morning light as reflectance. Two options (beyond the paper) address that:
   ``reflectance_prior_days`` puts the window in days (capture times known: 60 days is the whole of a one-day
   time-lapse and about 0.15 of a year), and ``reflectance_prior_lowpass`` takes the estimate's large scales
   from Weiss over the same captures (the median of log-gradients balances surfaces by what most captures
   agree on) and keeps the percentile's fine ones (it sees past a shadow that most captures share). They
   are options, not the default; ``benchmarks/splat.py`` ("street_prior") compares them.
   Reflectance is a Gaussian over ``t`` as in the paper; ``reflectance_labels=("t", "cloud_cover")`` (beyond
   the paper) also lets it follow the weather: a sky's clouds are colour (white on blue) that one-channel
   shading cannot carry ("reflectance_t_cloud" in the benchmark).
   ``shading_channels=3`` (beyond the paper) makes S RGB: the light's colour, and the colour the weather
   changes, follow all four shading labels. ``shading_chroma`` keeps that colour near grey unless the data
   needs it; on a sky whose drifting clouds no label predicts, colour in S trades SSIM for LPIPS (more
   colour looks more like a sky, less is closer to the smooth mean), and the weight sets the trade
   ("rgb_shading*" in the benchmark). Intrinsic scores split RGB shading into its brightness and a colour
   that goes with the reflectance (``evaluate.grey_split``).
   Where the data records no cloud cover (``ModelOptions.latent_cloud_cover``, on by default), shading is
   conditioned on one learned per capture: started at an overcast index (``data.estimated_cloud_cover``:
   the captures ranked by the spread of their log luminance), trained with the rest at ``latent_lr``. The
   day's weather (haze, cloud shadows, a wet square) then has a label to go to instead of smearing into
   what t and the sun predict, and a held-out render, whose weather nobody knows, averages over the
   learned values (``SplatModel.render``), weighted by closeness in t where leave-one-out on the training
   captures finds that the season predicts them (``seasonal_width``). How far to trust that learned
   weather differs between scenes; with ``validation_every`` (off by default) ``fit`` first chooses between
   candidate settings on every n-th training session (``ptl_core.splat.select``) and trains the winner on
   all of them. ``benchmarks/splat_real.py`` measures it on real webcams.
3. The first ``coarse_fraction`` of the steps run at half resolution (coarse-to-fine).
4. Densification (``ptl_core.splat.densify.DensifyStrategy``): every ``densify.every`` steps until
   ``densify.until``, Gaussians whose contribution is negligible at every training label vector are pruned;
   those with the largest accumulated image-space gradient are split in two.
5. A checkpoint is written every ``checkpoint_every`` steps (atomically); ``fit(..., checkpoint=path)``
   resumes from it when it exists and was made with the same options and data.

Training stops with ``TrainingError`` naming the step if the loss or a parameter turns NaN/inf. Training a
project's folder (``PROJECT/splat/``) is ``ptl_core.splat.step.train_project``.
"""

from __future__ import annotations

import hashlib
import logging
import time
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from ptl_core.metrics import ssim_map
from ptl_core.project import atomic_path
from ptl_core.splat.baselines import weiss_intrinsic
from ptl_core.splat.data import (
    SplatDataError,
    TrainingSet,
    check_reflectance_labels,
    evenly_spaced,
    label_spec,
    median_brightness,
    with_estimated_cloud_cover,
)
from ptl_core.splat.densify import DensifyStrategy
from ptl_core.splat.model import ModelConfig, SplatModel, model_from_payload, model_payload, seasonal_width
from ptl_core.splat.options import DensifyOptions, ModelOptions, OptimOptions, PriorOptions, TrainOptions
from ptl_core.threaded import cpu_threads, in_order

__all__ = ["DensifyOptions", "ModelOptions", "OptimOptions", "PriorOptions", "TrainOptions", "TrainReport",
           "TrainingError", "fit", "initialise", "label_noise_std", "prior_window", "resolve_device",
           "shadow_free_reference", "srgb_encode"]

log = logging.getLogger(__name__)


class TrainingError(RuntimeError):
    """Training diverged or cannot start (device, data)."""


def resolve_device(name: str) -> torch.device:
    """``cpu``, ``cuda`` or ``cuda:N``, with a clear error when it is not there."""
    if name.startswith("cuda"):
        if not torch.cuda.is_available():
            raise TrainingError(f"--device {name}: CUDA is not available here (torch {torch.__version__} sees no "
                                "GPU); use --device cpu")
        dev = torch.device(name)
        if dev.index is not None and dev.index >= torch.cuda.device_count():
            raise TrainingError(f"--device {name}: only {torch.cuda.device_count()} CUDA device(s) present")
        return dev
    if name != "cpu":
        raise TrainingError(f"--device {name}: unknown device; use cpu or cuda")
    return torch.device("cpu")


def reflectance_names_for(data: TrainingSet, wanted: tuple[str, ...] | list[str]) -> tuple[str, ...]:
    """The reflectance labels ``fit`` uses for ``data``: ``wanted`` (see ``check_reflectance_labels``) less
    those the data lacks (its shading labels say which it has)."""
    wanted = check_reflectance_labels(wanted)
    names = tuple(n for n in wanted if n == "t" or n in data.shading_names)
    if names != wanted:
        log.warning("reflectance labels %s are missing from the data; reflectance is over %s",
                    [n for n in wanted if n not in names], list(names))
    return names


@dataclass
class TrainReport:
    steps: int = 0
    seconds: float = 0.0
    steps_per_second: float = 0.0
    final_loss: float = float("nan")
    n_reflectance: int = 0
    n_shading: int = 0
    resumed_from: int | None = None
    losses: list = field(default_factory=list)
    # The choice made on validation sessions (``ptl_core.splat.select.choose_options``); None: none made.
    selection: dict | None = None


def srgb_encode(x: torch.Tensor) -> torch.Tensor:
    """Linear light to sRGB encoding (differentiable; values above 1 continue the power curve)."""
    x = x.clamp(min=0.0)
    return torch.where(x <= 0.0031308, 12.92 * x, 1.055 * x.clamp(min=0.0031308) ** (1 / 2.4) - 0.055)


def _resize_stack(images: np.ndarray, masks: np.ndarray, long_side: int) -> tuple[np.ndarray, np.ndarray]:
    h, w = images.shape[1:3]
    s = long_side / max(h, w)
    size = (max(1, round(w * s)), max(1, round(h * s)))
    if size == (w, h):
        return images, masks
    imgs = np.stack([cv2.resize(im, size, interpolation=cv2.INTER_AREA) for im in images])
    ms = np.stack([cv2.resize(m.astype(np.uint8), size, interpolation=cv2.INTER_NEAREST) > 0 for m in masks])
    return imgs, ms


def label_noise_std(labels: np.ndarray, periodic: np.ndarray, factor: float, k: int = 2) -> np.ndarray:
    """Per-sample noise std: ``factor`` x mean distance to the ``k`` nearest other samples in label space."""
    d = labels[:, None, :] - labels[None, :, :]
    d = np.where(periodic, d - np.round(d), d)
    dist = np.sqrt((d * d).sum(-1))
    np.fill_diagonal(dist, np.inf)
    k = min(k, max(1, len(labels) - 1))
    near = np.sort(dist, axis=1)[:, :k]
    near = np.where(np.isfinite(near), near, 0.0)
    return (factor * near.mean(1)).astype(np.float32)


def _masked_percentile(vals: np.ndarray, valid: np.ndarray, percentile: float) -> np.ndarray:
    """Percentile along axis 0 over the entries where ``valid`` (linear interpolation, as numpy's default);
    NaN where none is valid. ``vals`` (k, n, c), ``valid`` (k, n)."""
    k, n, c = vals.shape
    # sorted along the last axis of a contiguous (n, c, k) copy: 1.6x faster than along the first
    v = np.where(valid[..., None], vals, np.float32(np.inf)).transpose(1, 2, 0).copy()
    v.sort(axis=-1)
    count = valid.sum(0)  # (n,)
    pos = np.clip((count - 1) * (percentile / 100.0), 0, None)
    lo = np.floor(pos).astype(np.intp)
    hi = np.minimum(lo + 1, np.maximum(count - 1, 0))
    frac = (pos - lo)[:, None]
    a = np.take_along_axis(v, np.broadcast_to(lo[:, None, None], (n, c, 1)), -1)[..., 0]
    b = np.take_along_axis(v, np.broadcast_to(hi[:, None, None], (n, c, 1)), -1)[..., 0]
    with np.errstate(invalid="ignore"):  # inf - inf where nothing is valid; set to NaN below
        out = a + (b - a) * frac
    out[count == 0] = np.nan
    return out


def _spread_in_time(index: np.ndarray, t: np.ndarray, most: int) -> np.ndarray:
    """``index`` itself when it holds at most ``most`` captures, else ``most`` of them spread evenly in time."""
    if len(index) <= most:
        return index
    by_time = index[np.argsort(t[index], kind="stable")]
    return np.sort(by_time[evenly_spaced(len(index), most)])


def shadow_free_reference(images: np.ndarray, masks: np.ndarray, t: np.ndarray, percentile: float = 90.0,
                          window: float = 0.15, min_images: int = 5, lowpass: float = 0.0,
                          max_images: int = 64, at: tuple[np.ndarray, np.ndarray, np.ndarray] | None = None,
                          channels_first: bool = False) -> np.ndarray:
    """A shadow-free estimate of every capture at its own time: (M, H, W, 3), or (M, 3, H, W) where
    ``channels_first`` (the training's layout, without a copy of the whole stack); with ``at`` = (captures, ys,
    xs), only there: (n, 3), the same values.

    Each image is divided by its median brightness (so overcast and sunny captures compare), then per pixel
    the ``percentile`` over the covering captures within ``window`` of the capture's ``t`` (widened to the
    ``min_images`` nearest in time where fewer; any covering capture where none of those covers the pixel) is
    taken, and the median brightness put back; 1 x that where no capture covers the pixel. Shadows only
    darken, so a high percentile sees past them; a reflectance change stays, since only nearby times count.

    ``lowpass`` > 0 (a Gaussian sigma as a fraction of the long side) takes the large scales of log R from
    Weiss (2001) over the same nearby captures instead: the percentile makes every surface's brightest
    moment S = 1, so a surface lit by the sun only at some hours (a facade facing away after the morning)
    gets reflectance for what is light; the median of log-gradients balances surfaces against each other
    by what most captures agree on. The fine scales stay the percentile's, which sees past a shadow that
    lies on a pixel in most captures, where Weiss's median keeps it.

    A window (or the fallback for pixels it leaves uncovered) with more than ``max_images`` captures takes
    that many spread evenly over it in time: a long project's window holds hundreds (2857 sessions: about
    850, a sort of 95 M values for every capture, so the cost grew with the square of the sessions).

    The captures are estimated on a few threads (the sorts release the GIL); ``at`` estimates only the
    captures and pixels asked for (the model's initial colours need a thousand pixels, not every capture).
    """
    m, h, w = masks.shape
    bright = median_brightness(images, masks)
    level = float(np.median(bright))
    flat = (images / bright[:, None, None, None]).reshape(m, h * w, 3)
    seen = masks.reshape(m, h * w)
    weiss_of: dict[tuple, tuple[np.ndarray, np.ndarray]] = {}  # nearby sets repeat (a whole-span window: one)
    sigma = lowpass * max(h, w)

    def estimate(j: int, pix: np.ndarray | None) -> np.ndarray:
        """Capture ``j``'s estimate at the flat pixel indices ``pix`` (None: all), before ``level``."""
        if sigma > 0 and pix is not None:  # Weiss's low-pass needs the whole image
            return estimate(j, None)[pix]
        dt = np.abs(t - t[j])
        kth = np.sort(dt)[min(min_images, m) - 1]
        near = _spread_in_time(np.nonzero(dt <= max(window, kth))[0], t, max_images)
        if pix is None:
            ref = _masked_percentile(flat[near], seen[near], percentile)
        else:
            ref = _masked_percentile(flat[np.ix_(near, pix)], seen[np.ix_(near, pix)], percentile)
        gap = ~seen[near].any(0)  # over every pixel: the captures that stand in are chosen for all of them
        if gap.any():  # no nearby capture covers these pixels: any covering capture
            cover = _spread_in_time(np.flatnonzero(seen[:, gap].any(1)), t, max_images)
            here = gap if pix is None else gap[pix]
            if len(cover) and here.any():
                idx = np.flatnonzero(gap) if pix is None else pix[here]
                ref[here] = _masked_percentile(flat[np.ix_(cover, idx)], seen[np.ix_(cover, idx)], percentile)
        ref = np.nan_to_num(ref, nan=1.0)
        if sigma > 0:
            key = tuple(near.tolist())
            if key not in weiss_of:
                weiss_of[key] = (np.log(np.maximum(weiss_intrinsic(images[near], masks[near])[0], 1e-6)),
                                 masks[near].any(0))
            log_w, cover = weiss_of[key]
            d = log_w - np.log(np.maximum(ref.reshape(h, w, 3), 1e-6))
            wgt = cv2.GaussianBlur(cover.astype(np.float32), (0, 0), sigma)[..., None]
            d_low = cv2.GaussianBlur(np.where(cover[..., None], d, 0).astype(np.float32), (0, 0), sigma)
            d_low = d_low / np.maximum(wgt, 1e-6)
            d_low -= d_low[cover].mean(0)  # the percentile's overall level and colour balance stay
            ref = ref * np.exp(np.where(cover[..., None], d_low, 0)).reshape(h * w, 3)
        return ref

    threads = cpu_threads(4)
    if at is not None:
        captures, ys, xs = (np.asarray(a) for a in at)
        pix = (ys.astype(np.intp) * w + xs.astype(np.intp)).ravel()
        captures = captures.ravel()
        vals = np.empty((len(pix), 3), np.float32)
        which = np.unique(captures)
        jobs = [(int(j), np.flatnonzero(captures == j)) for j in which]  # a capture and its rows in ``at``
        for (_, r), ref in zip(jobs, in_order(lambda job: estimate(job[0], pix[job[1]]), jobs, threads),
                               strict=True):
            vals[r] = ref * level
        return vals
    out = np.empty((m, 3, h * w) if channels_first else (m, h * w, 3), np.float32)
    for j, ref in zip(range(m), in_order(lambda j: estimate(j, None), range(m), threads), strict=True):
        out[j] = (ref * level).T if channels_first else ref * level
    return out.reshape((m, 3, h, w) if channels_first else (m, h, w, 3))


def prior_window(data: TrainingSet, options: TrainOptions) -> tuple[np.ndarray, float]:
    """(capture times, half-width) of the shadow-free estimate's window: days where
    ``options.priors.reflectance_prior_days`` is set and the data has capture days, else ``t``."""
    days, priors = data.capture_days, options.priors
    if priors.reflectance_prior_days is not None and days is not None:
        return days, float(priors.reflectance_prior_days)
    return data.reflectance_labels[:, 0], float(priors.reflectance_prior_window)


def _sample_positions(prob: np.ndarray, n: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """``n`` positions (x, y) in pixels drawn from a per-pixel probability map, jittered within the pixel,
    and the local density (Gaussians per pixel) there."""
    h, w = prob.shape
    p = prob.ravel() / prob.sum()
    flat = rng.choice(p.size, size=n, p=p)
    ys, xs = np.divmod(flat, w)
    pos = np.stack([xs, ys], 1) + rng.uniform(-0.5, 0.5, (n, 2))
    density = n * p[flat]
    return pos.astype(np.float32), density.astype(np.float32)


def initialise(data: TrainingSet, options: TrainOptions, images: np.ndarray, masks: np.ndarray,
               latent_labels: tuple[str, ...] = ()) -> SplatModel:
    """A model placed by change (see the module docstring); ``images``/``masks`` at training size.

    ``latent_labels``: shading labels learned per capture (``ModelConfig.latent_labels``), started at the
    values ``data`` holds for them."""
    rng = np.random.default_rng(options.seed)
    mo = options.model
    m, h, w = masks.shape
    h0, w0 = data.canvas_size
    to_canvas = max(h0, w0) / max(h, w)
    r_spec, s_spec = label_spec(data.reflectance_names), label_spec(data.shading_names)
    n_r = max(1, int(round(options.gaussians * mo.reflectance_share)))
    n_s = max(1, options.gaussians - n_r)
    cover = masks.sum(0)
    weights = masks[..., None].astype(np.float32)
    mean = (images * weights).sum(0) / np.maximum(cover, 1)[..., None]
    var = (((images - mean) ** 2) * weights).sum(0).mean(-1) / np.maximum(cover, 1)
    change = np.sqrt(var)
    change = change / max(float(change.mean()), 1e-6)
    covered = (cover > 0).astype(np.float32) + 1e-3  # almost never where nothing was ever seen

    config = ModelConfig(
        canvas_height=int(h0), canvas_width=int(w0),
        reflectance_labels=r_spec.to_dict(), shading_labels=s_spec.to_dict(),
        n_reflectance=n_r, n_shading=n_s, n_images=m, shading_channels=mo.shading_channels,
        reflectance_options={"full_covariance": mo.full_covariance, "moving_mean": mo.moving_mean,
                             "min_label_sigma": (mo.reflectance_min_sigma_t,) * r_spec.dim,
                             "max_scale": 0.08 * max(h0, w0)},
        shading_options={"full_covariance": mo.full_covariance, "moving_mean": mo.moving_mean,
                         "min_label_sigma": (mo.shading_min_sigma,) * s_spec.dim,
                         "max_scale": 0.08 * max(h0, w0)},
        latent_labels=tuple(latent_labels),
    )
    model = SplatModel(config)
    r_labels, s_labels = data.reflectance_labels, data.shading_labels
    with torch.no_grad():
        if model.latent_dims:
            start = np.clip(s_labels[:, model.latent_dims], 0.02, 0.98)
            model.latent_raw.copy_(torch.from_numpy(np.log(start / (1 - start)).astype(np.float32)))
            model.latent_t.copy_(torch.from_numpy(r_labels[:, 0].astype(np.float32)))
        for gset, n, share, labels in ((model.reflectance, n_r, mo.reflectance_uniform_share, r_labels),
                                       (model.shading, n_s, mo.shading_uniform_share, s_labels)):
            prob = covered * (share + (1 - share) * change)
            pos, density = _sample_positions(prob, n, rng)
            sigma = 0.7 / np.sqrt(density)  # training pixels
            src = rng.integers(0, m, n)
            gset.means.copy_(torch.from_numpy((pos + 0.5) * to_canvas - 0.5))
            gset.log_scales.copy_(torch.from_numpy(np.log(sigma * to_canvas))[:, None].expand(n, 2))
            gset.angles.copy_(torch.from_numpy(rng.uniform(0, np.pi, n).astype(np.float32)))
            gset.label_mean.copy_(torch.from_numpy(labels[src]))
            floor2 = gset.min_sigma2
            gset.label_log_d.copy_(torch.log((mo.initial_label_sigma ** 2 - floor2).clamp(min=1e-6))
                                   .expand(n, -1))
            if gset is model.reflectance:
                xi = np.clip(np.round(pos[:, 0]).astype(int), 0, w - 1)
                yi = np.clip(np.round(pos[:, 1]).astype(int), 0, h - 1)
                if mo.reflectance_init_percentile > 0:
                    when, window = prior_window(data, options)
                    colour = shadow_free_reference(images, masks, when, mo.reflectance_init_percentile, window,
                                                   lowpass=options.priors.reflectance_prior_lowpass,
                                                   at=(src, yi, xi))
                else:
                    colour = np.where(masks[src, yi, xi][:, None], images[src, yi, xi], mean[yi, xi])
                # Expected label weight over the training labels, and the additive overlap 2 pi sigma^2 rho.
                wgt, _ = gset.label_terms_all(torch.from_numpy(labels))
                active = wgt.mean(1).clamp(min=0.05).numpy()
                overlap = 2 * np.pi * sigma ** 2 * density * 0.99
                gset.amps.copy_(torch.from_numpy((colour / (overlap * active)[:, None]).astype(np.float32)))
    return model


def _param_groups(model: SplatModel, options: TrainOptions) -> list[dict]:
    s = options.optim.lr_scale
    px = max(model.canvas_size) / 256.0  # learning rates of pixel quantities scale with the canvas
    groups = []
    for gset, amp_lr in ((model.reflectance, 0.01), (model.shading, 0.02)):
        groups += [
            {"params": [gset.means], "lr": 0.25 * px * s, "name": "means"},
            {"params": [gset.log_scales], "lr": 0.01 * s},
            {"params": [gset.angles], "lr": 0.01 * s},
            {"params": [gset.amps], "lr": amp_lr * s},
            {"params": [gset.label_mean], "lr": 0.003 * s},
            {"params": [gset.label_log_d], "lr": 0.01 * s},
        ]
        if gset.options.full_covariance:
            groups.append({"params": [gset.label_lower], "lr": 0.01 * s})
        if gset.options.moving_mean:
            groups.append({"params": [gset.shift], "lr": 0.05 * px * s, "name": "means"})
    groups.append({"params": list(model.wb_hidden.parameters()) + list(model.wb_out.parameters()),
                   "lr": 0.003 * s})
    groups.append({"params": [model.exposure_embedding, *model.exposure_out.parameters()], "lr": 0.003 * s})
    if model.latent_raw is not None:
        groups.append({"params": [model.latent_raw], "lr": options.optim.latent_lr * s})
    return groups


# Options added after checkpoints were first written, with the default that means "as before".
_NEW_OPTION_DEFAULTS = {"trim_fraction": 0.0, "latent_cloud_cover": False, "latent_lr": 0.003}


def _fingerprint(data: TrainingSet, options: TrainOptions) -> str:
    h = hashlib.sha1()
    h.update(np.ascontiguousarray(data.reflectance_labels).tobytes())
    h.update(np.ascontiguousarray(data.shading_labels).tobytes())
    h.update(str(data.images.shape).encode())
    if options.priors.reflectance_prior_days is not None and data.capture_days is not None:
        h.update(data.capture_days.tobytes())
    opts = options.flat()  # the flat names: checkpoints from before the options were grouped still resume
    for k in ("device", "checkpoint_every", "threads", "iterations", "method", "validation_every",
              "relight_validation_every"):
        opts.pop(k)  # these may change between a run and its resume (the rasterisers agree to float tolerance)
    for k, default in _NEW_OPTION_DEFAULTS.items():
        if opts.get(k) == default:
            opts.pop(k)  # options added later, at their default: older checkpoints still resume
    h.update(repr(sorted(opts.items())).encode())
    return h.hexdigest()


def _save_checkpoint(path: Path, model: SplatModel, opt: torch.optim.Optimizer, step: int, fingerprint: str,
                     report: TrainReport, project_id: str | None, densify: DensifyStrategy) -> None:
    payload = model_payload(model, project_id, {
        "checkpoint": {"step": step, "fingerprint": fingerprint, "optimizer": opt.state_dict(),
                       "report": asdict(report), "grad_stats": densify.state_dict()}})
    with atomic_path(path) as tmp:
        torch.save(payload, tmp)


def _load_checkpoint(path: Path, fingerprint: str, project_id: str | None) -> tuple[SplatModel, dict]:
    """The model of a checkpoint and its ``checkpoint`` record (step, optimiser, report, densify state);
    ``TrainingError`` when it was made with other data or options."""
    payload = torch.load(path, map_location="cpu", weights_only=True)
    info = payload.get("checkpoint", {}) if isinstance(payload, dict) else {}
    if info.get("fingerprint") != fingerprint:
        raise TrainingError(f"{path}: checkpoint was made with other data or options; delete it to "
                            "start over, or run with the same options to resume")
    return model_from_payload(payload, str(path), project_id), info


def _check_data(data: TrainingSet) -> None:
    if len(data) < 2:
        raise SplatDataError(f"time splatting needs at least 2 training images, got {len(data)}")
    if not np.isfinite(data.images).all():
        raise SplatDataError("training images contain NaN or infinite values")
    for name, lab in (("reflectance", data.reflectance_labels), ("shading", data.shading_labels)):
        if not np.isfinite(lab).all():
            raise SplatDataError(f"{name} labels contain NaN; fill or drop them first (see ptl_core.splat.data)")


def _targets(data: TrainingSet, options: TrainOptions, images: np.ndarray, masks: np.ndarray, model: SplatModel,
             device: torch.device) -> tuple[tuple, tuple]:
    """(full, coarse) training targets: images (M, 3, H, W), masks (M, 1, H, W) and, where the reflectance
    prior is on, the shadow-free estimates (M, 3, H, W)."""
    full = (torch.from_numpy(images).permute(0, 3, 1, 2).contiguous().to(device),
            torch.from_numpy(masks).to(device)[:, None].float())
    # Coarse targets at exactly the size the model renders for half the long side (odd sizes round there,
    # where a 2x2 pooling would floor).
    coarse_size = model.output_size(max(images.shape[1:3]) // 2)[:2]

    def halve(x):
        return F.interpolate(x, size=coarse_size, mode="area")

    coarse = (halve(full[0]), (halve(full[1]) > 0.99).float())
    priors = options.priors
    if priors.reflectance_prior > 0:
        when, window = prior_window(data, options)
        ref = torch.from_numpy(shadow_free_reference(images, masks, when, priors.reflectance_prior_percentile,
                                                     window, lowpass=priors.reflectance_prior_lowpass,
                                                     channels_first=True)).to(device)
        full, coarse = (*full, ref), (*coarse, halve(ref))
    return full, coarse


def _loss(model: SplatModel, out: dict, target: torch.Tensor, mask: torch.Tensor, reference: torch.Tensor | None,
          j: int, options: TrainOptions, prior_scale: float) -> torch.Tensor:
    """The training loss of one render (the module docstring's formula); ``prior_scale`` multiplies the
    reflectance priors."""
    optim, priors = options.optim, options.priors
    pred = out["image"]
    if optim.loss_space == "srgb":
        pred, target = srgb_encode(pred), srgb_encode(target)
    err = (pred - target).abs()
    fit_mask = mask
    if optim.trim_fraction > 0 and mask.sum() > 0:
        # The worst-fitted pixels of this render (a transient) leave the data term; the priors keep them.
        per_px = err.detach().mean(0, keepdim=True)
        cut = torch.quantile(per_px[mask > 0], 1 - optim.trim_fraction)
        fit_mask = mask * (per_px <= cut).float()
    fitted = fit_mask.sum().clamp(min=1)
    l1 = (err * fit_mask).sum() / (fitted * 3)
    ssim = (ssim_map(pred * mask, target * mask) * fit_mask[0]).sum() / fitted
    covered = mask.sum().clamp(min=1)
    log_s = torch.log(out["shading"])
    chroma = log_s - log_s.mean(0, keepdim=True)  # zero for grey shading
    log_s = log_s.mean(0, keepdim=True)  # the gauge and the L1 act on the brightness part
    reflectance_priors = 0.0
    if priors.reflectance_tv > 0:
        reflectance_priors = (prior_scale * priors.reflectance_tv * (out["reflectance_rate"].abs() * mask).sum()
                              / (covered * 3))
    if priors.reflectance_prior > 0:
        d = torch.log(out["reflectance"].clamp(min=1e-4)) - torch.log(reference.clamp(min=1e-4))
        d = d - d[:, mask[0] > 0].median().detach()  # up to scale
        reflectance_priors = (reflectance_priors
                              + prior_scale * priors.reflectance_prior * (d.abs() * mask).sum() / (covered * 3))
    return ((1 - optim.ssim_weight) * l1 + optim.ssim_weight * (1 - ssim) + reflectance_priors
            + priors.gauge_weight * ((log_s * mask).sum() / covered) ** 2
            + priors.shading_l1 * (log_s.abs() * mask).sum() / covered
            + priors.shading_chroma * (chroma.abs() * mask).sum() / (covered * chroma.shape[0])
            + priors.exposure_weight * torch.log(model.exposure(j)) ** 2)


def fit(data: TrainingSet, options: TrainOptions | None = None, checkpoint: str | Path | None = None,
        progress: bool = False, project_id: str | None = None) -> SplatModel:
    """Fit a time-splatting model to ``data``; returns the model (``model.report`` holds a ``TrainReport``).

    Parameters
    ----------
    data : TrainingSet
    options : TrainOptions
    checkpoint : path, optional
        Checkpoint file: written periodically; if it exists (same data and options) training resumes there.
    progress : bool
        Show a tqdm progress bar.
    project_id : str, optional
        Recorded in checkpoints so a model from another project is refused later.
    """
    options = options or TrainOptions()
    _check_data(data)
    device = resolve_device(options.device)
    if options.priors.reflectance_prior_days is not None and data.capture_days is None:
        log.warning("reflectance_prior_days is set but the training set has no capture times; the prior's "
                    "window is reflectance_prior_window = %s in t", options.priors.reflectance_prior_window)
    r_names = reflectance_names_for(data, options.model.reflectance_labels)
    if r_names != data.reflectance_names:
        data = replace(data, reflectance_names=r_names)
    latent, selection = (), None
    if options.model.latent_cloud_cover and "cloud_cover" not in data.shading_names:
        if options.validation_every:  # how far to trust the learned weather: chosen on validation sessions
            from ptl_core.splat.select import choose_options

            chosen = choose_options(data, options, progress=progress)
            if chosen is not None:
                options, selection = chosen
                log.info("chose %r on validation sessions %s (PSNR %s)", selection["chosen"],
                         selection["validation_sessions"],
                         {k: round(v, 2) for k, v in selection["psnr"].items()})
        data, latent = with_estimated_cloud_cover(data), ("cloud_cover",)
        log.info("no cloud cover recorded: learning one per capture (latent_cloud_cover)")
    if options.threads:
        torch.set_num_threads(options.threads)
    images, masks = _resize_stack(data.images, data.masks, options.long_side)
    fingerprint = _fingerprint(data, options)
    checkpoint = Path(checkpoint) if checkpoint is not None else None
    if checkpoint is not None and checkpoint.exists():
        model, info = _load_checkpoint(checkpoint, fingerprint, project_id)
        start, report = int(info["step"]), TrainReport(**info["report"])
        report.resumed_from = start
        log.info("resuming from %s at step %d", checkpoint, start)
    else:
        model, info = initialise(data, options, images, masks, latent), {}
        start, report = 0, TrainReport()
    model.to(device)

    r_labels = torch.from_numpy(data.reflectance_labels).to(device)
    s_labels = torch.from_numpy(data.shading_labels).to(device)
    noise = options.optim.label_noise
    r_noise = torch.from_numpy(label_noise_std(data.reflectance_labels, np.array(model.reflectance.spec.periodic),
                                               noise)).to(device)
    s_noise = torch.from_numpy(label_noise_std(data.shading_labels, np.array(model.shading.spec.periodic),
                                               noise)).to(device)
    full, coarse = _targets(data, options, images, masks, model, device)
    opt = torch.optim.Adam(_param_groups(model, options), eps=1e-15)
    base_lrs = [g["lr"] for g in opt.param_groups]  # before loading a checkpoint's (decayed) rates
    if "optimizer" in info:
        opt.load_state_dict(info["optimizer"])
    densify = DensifyStrategy(options.densify, options.iterations, options.gaussians, options.model.min_weight,
                              options.seed, r_labels, s_labels)
    densify.reset(model)
    if info.get("grad_stats") is not None:
        densify.load_state_dict(info["grad_stats"], device)
    n_coarse = int(options.optim.coarse_fraction * options.iterations)
    m = len(data)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=options.iterations, initial=start, desc="splat train", unit="step")
    t0 = time.perf_counter()
    loss_value = float("nan")
    for step in range(start, options.iterations):
        # Order and noise depend only on (seed, step): a resumed run sees what the killed run would have.
        perm = np.random.default_rng(options.seed * 100003 + step // m).permutation(m)
        j = int(perm[step % m])
        g = torch.Generator(device="cpu").manual_seed(options.seed * 1000003 + step)
        lr_noise = (torch.randn(r_labels.shape[1], generator=g).to(device) * r_noise[j])
        ls_noise = (torch.randn(s_labels.shape[1], generator=g).to(device) * s_noise[j])
        target_set = coarse if step < n_coarse else full
        target, mask = target_set[0][j], target_set[1][j]
        h, w = target.shape[1:]
        frac = step / max(1, options.iterations - 1)
        for group, base in zip(opt.param_groups, base_lrs, strict=True):
            decay = 0.1 ** frac if group.get("name") == "means" else 1.0
            group["lr"] = base * decay
        ls = s_labels[j]
        if model.latent_dims:  # this capture's latent labels, learned with the rest
            ls = ls.clone()
            ls[model.latent_dims] = model.latent_values()[j]
        out = model.render(r_labels[j] + lr_noise, ls + ls_noise, long_side=max(h, w), image_index=j,
                           min_weight=options.model.min_weight, method=options.method,
                           reflectance_rate=options.priors.reflectance_tv > 0)
        loss = _loss(model, out, target, mask, target_set[2][j] if len(target_set) > 2 else None, j, options,
                     options.priors.prior_decay ** frac)
        if not torch.isfinite(loss):
            raise TrainingError(f"training diverged at step {step}: the loss is {loss.item()} "
                                f"(image index {j}); try a smaller --lr-scale")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        opt.step()
        if model.latent_dims:
            with torch.no_grad():  # densification's pruning looks at the current training labels
                s_labels[:, model.latent_dims] = model.latent_values()
        loss_value = float(loss.detach())
        _check_parameters(model, step)
        if densify.step_post_backward(model, step):  # the sets changed: a fresh optimiser for them
            opt = torch.optim.Adam(_param_groups(model, options), eps=1e-15)
            base_lrs = [g["lr"] for g in opt.param_groups]
        if step % 50 == 0:
            report.losses.append((step, loss_value))
        if bar is not None:
            bar.update(1)
            if step % 20 == 0:
                bar.set_postfix(loss=f"{loss_value:.4f}", gaussians=model.reflectance.count + model.shading.count)
        if (checkpoint is not None and options.checkpoint_every and (step + 1) % options.checkpoint_every == 0
                and step + 1 < options.iterations):
            report.steps = step + 1
            _save_checkpoint(checkpoint, model, opt, step + 1, fingerprint, report, project_id, densify)
    if bar is not None:
        bar.close()
    elapsed = time.perf_counter() - t0
    done = options.iterations - start
    report.steps = options.iterations
    report.seconds += elapsed
    report.steps_per_second = done / elapsed if elapsed > 0 else float("nan")
    report.final_loss = loss_value
    report.n_reflectance, report.n_shading = model.reflectance.count, model.shading.count
    report.selection = selection
    if model.latent_dims:  # the season a held-out render's latent is averaged over (training data only)
        model.config.latent_season_width = seasonal_width(data.reflectance_labels[:, 0],
                                                          model.latent_values().detach().cpu().numpy())
    model.report = report
    model.train_options = options.flat()
    return model


def _check_parameters(model: SplatModel, step: int) -> None:
    """``TrainingError`` naming the step when a Gaussian parameter became NaN/inf."""
    with torch.no_grad():
        for gset in (model.reflectance, model.shading):
            if gset.means.grad is None:
                continue
            if not torch.isfinite(gset.means).all() or not torch.isfinite(gset.amps).all():
                raise TrainingError(f"training diverged at step {step}: a parameter became NaN")
