"""Textures of the synthetic place: scikit-image's sample photos as detail maps, tiling, fractal noise, foliage.

Everything offline: the photos ship inside scikit-image's wheel (``skimage.data``).
"""

from __future__ import annotations

import math

import cv2
import numpy as np

from ..images import srgb_to_linear


def gray_texture(name: str, scale: float) -> np.ndarray:
    """A scikit-image sample texture as float32 with mean 1 (a multiplicative detail map)."""
    import skimage.data

    tex = getattr(skimage.data, name)().astype(np.float32)
    if tex.ndim == 3:
        tex = tex[..., :3].mean(axis=2)
    tex = cv2.resize(tex, None, fx=scale, fy=scale, interpolation=cv2.INTER_AREA if scale < 1 else cv2.INTER_LINEAR)
    return tex / tex.mean()


def photo(name: str, width: int) -> np.ndarray:
    """A colour sample photo as linear reflectance (0.02..0.8), resized to ``width`` pixels across."""
    import skimage.data

    im = getattr(skimage.data, name)()
    if im.ndim == 2:
        im = np.repeat(im[..., None], 3, axis=2)
    im = im[..., :3]
    h = max(2, int(round(im.shape[0] * width / im.shape[1])))
    im = cv2.resize(im, (max(2, width), h), interpolation=cv2.INTER_AREA)
    return (0.02 + 0.78 * srgb_to_linear(im.astype(np.float32) / 255.0)).astype(np.float32)


def tile(tex: np.ndarray, h: int, w: int, rng: np.random.Generator) -> np.ndarray:
    """``tex`` repeated to cover h x w, from a random offset."""
    th, tw = tex.shape[:2]
    oy, ox = int(rng.integers(0, th)), int(rng.integers(0, tw))
    reps = (math.ceil((h + oy) / th), math.ceil((w + ox) / tw)) + ((1,) if tex.ndim == 3 else ())
    return np.tile(tex, reps)[oy:oy + h, ox:ox + w]


def fbm(h: int, w: int, rng: np.random.Generator, base: float) -> np.ndarray:
    """Fractal noise (sum of upsampled random grids), ranked to a uniform distribution on [0, 1]."""
    out = np.zeros((h, w), np.float32)
    amp, cell = 1.0, base
    while cell >= 4:
        gh, gw = max(2, int(h / cell) + 2), max(2, int(w / cell) + 2)
        grid = rng.standard_normal((gh, gw)).astype(np.float32)
        out += amp * cv2.resize(grid, (w, h), interpolation=cv2.INTER_CUBIC)
        amp *= 0.55
        cell /= 2
    flat = out.ravel()
    ranks = np.empty(flat.size, np.float32)
    ranks[np.argsort(flat, kind="stable")] = np.linspace(0, 1, flat.size, dtype=np.float32)
    return ranks.reshape(h, w)


def season_colour(day_of_year: float, south: bool = False) -> np.ndarray:
    """Linear reflectance of foliage on a day of the year: bare, fresh green, deep green, autumn, bare."""
    d = (day_of_year + (182.6 if south else 0.0)) % 365.25
    keys = np.array([0, 80, 125, 200, 265, 300, 335, 365.25])
    cols = np.array([[0.09, 0.075, 0.06],   # winter: bare branches
                     [0.10, 0.09, 0.05],    # late winter
                     [0.12, 0.26, 0.05],    # spring: fresh green
                     [0.05, 0.15, 0.035],   # summer: deep green
                     [0.10, 0.14, 0.03],    # late summer
                     [0.32, 0.15, 0.03],    # autumn: orange
                     [0.16, 0.09, 0.05],    # late autumn: brown
                     [0.09, 0.075, 0.06]])
    return np.array([np.interp(d, keys, cols[:, c]) for c in range(3)], dtype=np.float32)
