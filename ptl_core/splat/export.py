"""Browser export of a splat model: compact binary arrays + one small JSON, renderable in WebGL.

Files (``write_export(model, folder)``)::

    folder/splat.json    metadata, label ranges, white-balance network, exposure, array directory
    folder/splat.bin     every array back to back, little-endian, C order, each starting at a multiple of 8

``splat.json`` keys:

``format`` ``"ptl-splat-export"``, ``version`` 1.
``canvas`` ``{"width": W0, "height": H0}``: the model's pixel frame (OpenCV: pixel centres at integers).
``labels`` ``{"reflectance": {...}, "shading": {...}}``, each ``{"names": [...], "periodic": [...],
    "divisor": [...], "min": [...], "max": [...]}``: a raw label value ``v`` (degrees, percent, ``t``)
    becomes ``v / divisor`` (then ``mod 1`` when periodic); ``min``/``max`` are the raw training ranges,
    for the scrubber's sliders.
``sets`` ``{"reflectance": SET, "shading": SET}``; ``SET = {"count": N, "channels": C, "label_dim": k,
    "moving_mean": bool, "arrays": {name: {"offset": bytes, "dtype": "float32"|"float16", "shape": [...]}}}``.
``white_balance`` ``{"w1": (H, F), "b1": (H,), "w2": (3, H), "b2": (3,)}`` as nested lists.
``exposure`` the scalar L_exp of the mean embedding. ``shading_log_clamp`` ``[-8, 4]``. ``cutoff_q`` 9.

Arrays of each set (N Gaussians, k label dims), in this order in ``splat.bin``:

=================  ==========  ========  ========================================================
name               shape       dtype     meaning
=================  ==========  ========  ========================================================
``mean``           (N, 2)      float32   image-space mean (x, y), canvas pixels
``conic``          (N, 3)      float32   (a, b, c) of Sigma_img^-1 = [[a, b], [b, c]], canvas px^-2
``radius``         (N,)        float32   3-sigma box half-width, canvas px (sprite size)
``amp``            (N, C)      float16   amplitude: RGB (reflectance) or log-shading (shading)
``label_mean``     (N, k)      float32   mu in normalised label units
``label_prec``     (N, k(k+1)/2) float32  Sigma_t^-1 packed upper triangle, row by row:
                                         (0,0), (0,1), ..., (0,k-1), (1,1), ..., (k-1,k-1)
``shift``          (N, 2, k)   float16   only when ``moving_mean``: mean(l) = mean + shift @ dl
=================  ==========  ========  ========================================================

How a label vector ``l`` (normalised) conditions Gaussian ``i``::

    dl_j = l_j - label_mean_ij;  if periodic_j: dl_j -= round(dl_j)         (wrapped difference)
    w_i  = exp(-0.5 * dl^T P_i dl)                                         (P_i from label_prec)
    m_i  = mean_i + shift_i @ dl                                           (moving_mean only)

Image at output scale ``s`` (output px per canvas px, pixel ``p`` in output pixels)::

    x    = (p + 0.5) / s - 0.5                                             (canvas coordinates)
    d    = x - m_i;  q = a d_x^2 + 2 b d_x d_y + c d_y^2;  g_i = exp(-0.5 q) if q <= 9 else 0
    R(p) = sum_i amp_i w_i g_i                                             (reflectance set, RGB)
    S(p) = exp(clamp(sum_j amp_j w_j g_j, -8, 4))                           (shading set)
    wb   = exp(w2 @ tanh(w1 @ f + b1) + b2),  f = [l_S (sin(2 pi l) on periodic dims), cos(2 pi l) of the
           periodic dims in order]                                         (shading labels)
    I(p) = R(p) * S(p) * wb * exposure                                     (linear light; sRGB-encode to show)

Evaluating ``q`` in canvas coordinates equals the model's output-pixel evaluation exactly (the affine map
cancels), so a shader may draw each Gaussian as a sprite of half-size ``radius * s`` output pixels.
``render_export`` is the reference implementation of these formulas, in numpy (the same binned windows as
``ptl_core.splat.raster.rasterize_windows``): reading and rendering an export needs no PyTorch; only
``write_export`` (from a ``SplatModel``) does.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from ptl_core.project import atomic_write_bytes, atomic_write_json
from ptl_core.splat._constants import CUTOFF_Q, LABEL_NORMALISATION, WINDOW_HALF_WIDTHS

if TYPE_CHECKING:
    from ptl_core.splat.data import TrainingSet
    from ptl_core.splat.model import SplatModel

EXPORT_FORMAT = "ptl-splat-export"
EXPORT_VERSION = 1
SHADING_LOG_CLAMP = (-8.0, 4.0)


class ExportError(ValueError):
    """An export folder is missing, foreign or inconsistent."""


def _set_arrays(gset) -> dict[str, np.ndarray]:
    import torch

    from ptl_core.splat.model import ldl_matrices
    from ptl_core.splat.raster import conic_from_scales

    with torch.no_grad():
        conic, radius = conic_from_scales(gset.scales(), gset.angles)
        _, prec = ldl_matrices(gset.label_lower_used().double(), gset.label_diag().double())
        k = prec.shape[1]
        iu = torch.triu_indices(k, k)
        arrays = {
            "mean": gset.means.detach().float().numpy(),
            "conic": conic.float().numpy(),
            "radius": radius.float().numpy(),
            "amp": gset.amps.detach().numpy().astype(np.float16),
            "label_mean": gset.label_mean.detach().float().numpy(),
            "label_prec": prec[:, iu[0], iu[1]].float().numpy(),
        }
        if gset.options.moving_mean:
            arrays["shift"] = gset.shift.detach().numpy().astype(np.float16)
    return arrays


def _label_block(spec, data: TrainingSet | None, latent: dict[str, np.ndarray] | None = None) -> dict:
    """Names, periodicity, divisors and (with ``data``) the training range of each label; a latent label
    (learned per capture, ``latent``: raw values) takes its range from the learned values."""
    latent = latent or {}
    block = {"names": list(spec.names), "periodic": list(spec.periodic),
             "divisor": [LABEL_NORMALISATION[n][0] for n in spec.names]}
    if latent:
        block["latent"] = [n for n in spec.names if n in latent]
    if data is not None:
        def values(n):
            return latent[n] if n in latent else data.labels[n].to_numpy(dtype=float)

        block["min"] = [float(np.min(values(n))) for n in spec.names]
        block["max"] = [float(np.max(values(n))) for n in spec.names]
    return block


def write_export(model: SplatModel, folder: str | Path, data: TrainingSet | None = None) -> Path:
    """Write ``splat.json`` + ``splat.bin`` into ``folder`` (atomically, .bin first); returns the JSON path."""
    import torch

    model = model.cpu()
    folder = Path(folder)
    blob = bytearray()
    sets = {}
    for name, gset in (("reflectance", model.reflectance), ("shading", model.shading)):
        directory = {}
        for key, arr in _set_arrays(gset).items():
            blob.extend(b"\0" * (-len(blob) % 8))
            directory[key] = {"offset": len(blob), "dtype": str(arr.dtype), "shape": list(arr.shape)}
            blob.extend(np.ascontiguousarray(arr).astype(arr.dtype.newbyteorder("<")).tobytes())
        sets[name] = {"count": gset.count, "channels": gset.channels, "label_dim": gset.spec.dim,
                      "moving_mean": bool(gset.options.moving_mean), "arrays": directory}
    with torch.no_grad():
        exposure = float(model.exposure(None))
        latent = {n: model.latent_values()[:, i].numpy() * LABEL_NORMALISATION[n][0]
                  for i, n in enumerate(model.config.latent_labels)}
    meta = {
        "format": EXPORT_FORMAT, "version": EXPORT_VERSION,
        "canvas": {"width": model.config.canvas_width, "height": model.config.canvas_height},
        "labels": {"reflectance": _label_block(model.reflectance.spec, data),
                   "shading": _label_block(model.shading.spec, data, latent)},
        "sets": sets,
        "white_balance": {"w1": model.wb_hidden.weight.detach().tolist(), "b1": model.wb_hidden.bias.detach().tolist(),
                          "w2": model.wb_out.weight.detach().tolist(), "b2": model.wb_out.bias.detach().tolist()},
        "exposure": exposure, "shading_log_clamp": list(SHADING_LOG_CLAMP), "cutoff_q": CUTOFF_Q,
        "bin": "splat.bin", "bytes": len(blob),
    }
    atomic_write_bytes(folder / "splat.bin", bytes(blob))
    return atomic_write_json(folder / "splat.json", meta)


def read_export(folder: str | Path) -> dict:
    """Read an export: the JSON metadata with ``arrays[set][name]`` numpy arrays added."""
    folder = Path(folder)
    jpath = folder / "splat.json"
    try:
        meta = json.loads(jpath.read_text())
    except FileNotFoundError:
        raise ExportError(f"{jpath}: export not found; run `ptl splat export`") from None
    except json.JSONDecodeError as exc:
        raise ExportError(f"{jpath}: corrupt JSON ({exc})") from exc
    if meta.get("format") != EXPORT_FORMAT or meta.get("version") != EXPORT_VERSION:
        raise ExportError(f"{jpath}: not a version-{EXPORT_VERSION} {EXPORT_FORMAT} file")
    blob = (folder / meta["bin"]).read_bytes()
    if len(blob) != meta["bytes"]:
        raise ExportError(f"{folder / meta['bin']}: {len(blob)} bytes, the JSON says {meta['bytes']}")
    meta["arrays"] = {}
    for name, s in meta["sets"].items():
        meta["arrays"][name] = {
            key: np.frombuffer(blob, dtype=np.dtype(d["dtype"]).newbyteorder("<"), count=math.prod(d["shape"]),
                               offset=d["offset"]).reshape(d["shape"])
            for key, d in s["arrays"].items()}
    return meta


def _unpack_upper(packed: np.ndarray, k: int) -> np.ndarray:
    iu = np.triu_indices(k)
    full = np.zeros((packed.shape[0], k, k), np.float64)
    full[:, iu[0], iu[1]] = packed
    full[:, iu[1], iu[0]] = packed
    return full


def _set_image(arrays: dict, periodic: list[bool], labels: np.ndarray, h: int, w: int, s: float) -> np.ndarray:
    k = len(periodic)
    dl = labels[None, :].astype(np.float64) - arrays["label_mean"]
    per = np.array(periodic, bool)
    dl[:, per] -= np.round(dl[:, per])
    prec = _unpack_upper(arrays["label_prec"], k)
    weight = np.exp(-0.5 * np.einsum("ni,nij,nj->n", dl, prec, dl))
    mean = arrays["mean"].astype(np.float64)
    if "shift" in arrays:
        mean = mean + np.einsum("nij,nj->ni", arrays["shift"].astype(np.float64), dl)
    amp = arrays["amp"].astype(np.float64) * weight[:, None]
    return rasterize_windows_numpy((mean + 0.5) * s - 0.5, arrays["conic"].astype(np.float64) / s ** 2, amp,
                                   arrays["radius"].astype(np.float64) * s, h, w)


# Pixels evaluated per chunk of one window size: bounds the temporary arrays to some tens of MB.
_CHUNK_PIXELS = 1 << 21


def rasterize_windows_numpy(means: np.ndarray, conic: np.ndarray, amps: np.ndarray, half_width: np.ndarray,
                            height: int, width: int) -> np.ndarray:
    """``ptl_core.splat.raster.rasterize_windows``'s image (forward only) in numpy: ``(C, height, width)``.

    Each Gaussian is evaluated on the square window around its rounded centre whose half-width is the
    smallest of ``WINDOW_HALF_WIDTHS`` holding ``half_width + 0.5`` (larger ones are cut at the biggest),
    with the ``q <= CUTOFF_Q`` support; windows of one size are evaluated together.

    Parameters
    ----------
    means : (N, 2) array
        Centres (x, y) in output pixels (pixel centres at integers).
    conic : (N, 3) array
        ``(a, b, c)`` of the inverse image-space covariance.
    amps : (N, C) array
        Amplitude of each channel.
    half_width : (N,) array
        3-sigma half-width in pixels.
    height, width : int
        Output size.
    """
    n_channels = amps.shape[1]
    out = np.zeros((n_channels, height * width), np.float64)
    centre = np.round(means)
    need = half_width + 0.5
    visible = ((centre[:, 0] + need >= 0) & (centre[:, 0] - need <= width - 1)
               & (centre[:, 1] + need >= 0) & (centre[:, 1] - need <= height - 1))
    # torch.bucketize(right=False): the first bin edge >= need
    bins = np.minimum(np.searchsorted(np.asarray(WINDOW_HALF_WIDTHS, np.float64), need, side="left"),
                      len(WINDOW_HALF_WIDTHS) - 1)
    for k, r in enumerate(WINDOW_HALF_WIDTHS):
        members = np.flatnonzero(visible & (bins == k))
        per = (2 * r + 1) ** 2
        step = max(1, _CHUNK_PIXELS // per)
        offs = np.arange(-r, r + 1, dtype=np.float64)
        for start in range(0, members.size, step):
            idx = members[start:start + step]
            px = centre[idx, 0, None] + offs[None, :]  # (n, w) pixel x of each window column
            py = centre[idx, 1, None] + offs[None, :]  # (n, w) pixel y of each window row
            dx, dy = px - means[idx, 0, None], py - means[idx, 1, None]
            a, b, c = (conic[idx, j, None, None] for j in range(3))
            q = a * (dx * dx)[:, None, :] + c * (dy * dy)[:, :, None] + (2.0 * b * dy[:, :, None]) * dx[:, None, :]
            inside = ((py >= 0) & (py <= height - 1))[:, :, None] & ((px >= 0) & (px <= width - 1))[:, None, :]
            g = np.where((q <= CUTOFF_Q) & inside, np.exp(-0.5 * np.minimum(q, 2 * CUTOFF_Q)), 0.0)
            flat = (np.clip(py, 0, height - 1).astype(np.int64)[:, :, None] * width
                    + np.clip(px, 0, width - 1).astype(np.int64)[:, None, :]).ravel()
            g = g.reshape(idx.size, -1)
            for ch in range(n_channels):
                out[ch] += np.bincount(flat, weights=(g * amps[idx, ch, None]).ravel(), minlength=height * width)
    return out.reshape(n_channels, height, width)


def white_balance_gain(export: dict, shading_labels: np.ndarray) -> np.ndarray:
    """``wb * exposure`` (3,) of the export's white-balance network at normalised shading labels."""
    ls = np.asarray(shading_labels, np.float64)
    per = np.array(export["labels"]["shading"]["periodic"], bool)
    ang = 2 * np.pi * ls
    feat = np.concatenate([np.where(per, np.sin(ang), ls), np.cos(ang)[per]])
    wb = export["white_balance"]
    hidden = np.tanh(np.asarray(wb["w1"]) @ feat + np.asarray(wb["b1"]))
    return np.exp(np.asarray(wb["w2"]) @ hidden + np.asarray(wb["b2"])) * export["exposure"]


def render_export_layers(export: dict, reflectance_labels: np.ndarray, shading_labels: np.ndarray,
                         long_side: int | None = None) -> dict[str, np.ndarray]:
    """The exported model's ``image``, ``reflectance`` and ``shading`` (C, H, W) at normalised label vectors.

    ``image = reflectance * shading * white_balance_gain``: the formulas of the module docstring. Shading has
    one channel (grey) or three.
    """
    h0, w0 = export["canvas"]["height"], export["canvas"]["width"]
    s = 1.0 if long_side is None else long_side / max(h0, w0)
    h, w = max(1, round(h0 * s)), max(1, round(w0 * s))
    lr, ls = np.asarray(reflectance_labels, np.float64), np.asarray(shading_labels, np.float64)
    r_per, s_per = export["labels"]["reflectance"]["periodic"], export["labels"]["shading"]["periodic"]
    refl = _set_image(export["arrays"]["reflectance"], r_per, lr, h, w, s)
    lo, hi = export["shading_log_clamp"]
    shading = np.exp(np.clip(_set_image(export["arrays"]["shading"], s_per, ls, h, w, s), lo, hi))
    image = refl * shading * white_balance_gain(export, ls)[:, None, None]
    return {"image": image, "reflectance": refl, "shading": shading}


def render_export(export: dict, reflectance_labels: np.ndarray, shading_labels: np.ndarray,
                  long_side: int | None = None) -> np.ndarray:
    """The exported model's image (3, H, W) at normalised label vectors (see :func:`render_export_layers`)."""
    return render_export_layers(export, reflectance_labels, shading_labels, long_side)["image"]
