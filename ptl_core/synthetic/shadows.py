"""Cast shadows of a height field: march from every pixel towards the light and look for higher ground."""

from __future__ import annotations

import math

import cv2
import numpy as np


def cast_shadow(relief: np.ndarray, direction: tuple[float, float], slope: float, softness: float,
                 max_relief: float, max_reach: float) -> np.ndarray:
    """Soft shadow mask (1 = shadow) of a height field lit from ``direction`` (image plane) at ``slope``.

    A pixel is shadowed where, marching from it towards the light, the height field rises above the ray
    ``h(p) + t * slope``. Marched at half resolution (shadows are smooth at that scale) on fixed steps up to
    where the ray clears ``max_relief`` (at most ``max_reach`` pixels), then blurred by ``softness`` pixels
    and brought back to full size.
    """
    H, W = relief.shape
    small = cv2.resize(relief, (W // 2 + 1, H // 2 + 1), interpolation=cv2.INTER_AREA)
    rel = small / 2.0  # heights in half-resolution pixels
    h, w = rel.shape
    top = max_relief / 2.0
    reach = min(top / max(slope, 1e-3), max_reach / 2.0)
    occ = np.zeros(rel.shape, dtype=bool)
    if reach >= 1:
        ts = np.unique(np.round(np.geomspace(1.0, reach, int(min(40, max(8, reach)))) * 4) / 4)
        pad = int(math.ceil(reach)) + 2
        padded = np.pad(rel, pad, mode="constant", constant_values=0.0)
        best = np.full_like(rel, -np.inf)
        for t in ts:
            dx, dy = int(round(t * direction[0])), int(round(t * direction[1]))
            if dx == 0 and dy == 0:
                continue
            seen = padded[pad + dy:pad + dy + h, pad + dx:pad + dx + w] - np.float32(t * slope)
            np.maximum(best, seen, out=best)
        occ = best > rel + 0.5
    mask = occ.astype(np.float32)
    mask = cv2.GaussianBlur(mask, (0, 0), max(0.5, softness / 2.0))
    return cv2.resize(mask, (W, H), interpolation=cv2.INTER_LINEAR)
