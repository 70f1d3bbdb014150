"""Homographies as the project stores and checks them: one home for the helpers every step uses.

Conventions (docs/architecture.md): a homography is a 3x3 float64 matrix normalised so ``H[2, 2] == 1``, stored
row-major in the columns ``h0``..``h8`` (:data:`H_COLS`), and maps pixel coordinates in OpenCV's convention
(pixel centres at integer coordinates, the top-left pixel's centre at (0, 0)). Only the COLMAP database reader
sees COLMAP's convention (the top-left pixel's *corner* at (0, 0)); :func:`opencv_from_colmap` converts.

The plausibility check
----------------------
:func:`plausible_homographies` is the one test of whether a homography can be a phone photo's view of the same
place: a finite matrix that keeps every image corner in front of the camera (no corner at or past the vanishing
line, and a projective depth that varies across the image by at most ``max_perspective``), neither mirrors nor
folds the image (its corner quadrilateral stays convex and clockwise) and changes its linear scale by at most
``max_scale`` (area by its square).

- The corners tested are the centres of the four corner pixels, ``(0, 0)`` .. ``(w - 1, h - 1)``: the pixel
  coordinates the rest of the project uses (keypoints, corner errors, principal points). The outer pixel edges
  lie half a pixel further out, which changes no decision at these limits; :func:`image_corners` gives them
  (``outer=True``) where coverage matters (a warped image's bounding box).
- One default scale limit, :data:`MAX_SCALE` = 4, for image-to-image homographies (the alignment graph's
  edges): a phone revisiting a spot keeps its zoom within a factor of a few, and a verified "homography" that
  scales by more is a wrong match on repeated structure. Stitching checks image -> *canvas* maps, which also
  hold the canvas' own scale and the perspective stretch of images far from the reference, so it passes a
  looser sanity limit (``Stitcher.max_scale`` = 20) to the same function: there the check guards against broken
  registrations, not doubtful matches.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

H_COLS = [f"h{k}" for k in range(9)]
MAX_SCALE = 4.0
MAX_PERSPECTIVE = 50.0

# OpenCV pixel coordinates -> COLMAP pixel coordinates (COLMAP puts the top-left pixel's corner at (0, 0)).
COLMAP_FROM_OPENCV = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]])
OPENCV_FROM_COLMAP = np.linalg.inv(COLMAP_FROM_OPENCV)


def normalize(h: np.ndarray) -> np.ndarray:
    """``h`` (one 3x3 matrix or a stack of them) as float64 scaled so that ``H[2, 2] == 1``."""
    h = np.asarray(h, dtype=np.float64)
    return h / h[..., 2:3, 2:3]


def from_table(table: pd.DataFrame | pd.Series) -> np.ndarray:
    """The homographies in the columns ``h0``..``h8``: (n, 3, 3) for a table, (3, 3) for one row."""
    if isinstance(table, pd.Series):
        return table[H_COLS].to_numpy(np.float64).reshape(3, 3)
    return table[H_COLS].to_numpy(np.float64).reshape(-1, 3, 3)


def opencv_from_colmap(h_colmap: np.ndarray) -> np.ndarray:
    """A homography between COLMAP pixel coordinates re-expressed in OpenCV's: ``inv(T) @ H @ T``, normalised."""
    return normalize(OPENCV_FROM_COLMAP @ np.asarray(h_colmap, dtype=np.float64) @ COLMAP_FROM_OPENCV)


def apply_homography(h: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Map (n, 2) points through the 3x3 homography ``h`` (NaN or inf where a point lands at infinity)."""
    points = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    q = np.c_[points, np.ones(len(points))] @ np.asarray(h, dtype=np.float64).T
    with np.errstate(divide="ignore", invalid="ignore"):
        return q[:, :2] / q[:, 2:]


def image_corners(width: float, height: float, outer: bool = False) -> np.ndarray:
    """The four corners of a ``width`` x ``height`` image, clockwise on screen from the top-left, (4, 2).

    The centres of the corner pixels, ``(0, 0)`` .. ``(w - 1, h - 1)``; with ``outer`` the image's outer pixel
    edges, ``(-0.5, -0.5)`` .. ``(w - 0.5, h - 0.5)`` (what the image covers).
    """
    lo, hi_w, hi_h = (-0.5, width - 0.5, height - 0.5) if outer else (0.0, width - 1.0, height - 1.0)
    return np.array([[lo, lo], [hi_w, lo], [hi_w, hi_h], [lo, hi_h]], dtype=np.float64)


def corner_distance(h_a: np.ndarray, h_b: np.ndarray, width: float | np.ndarray, height: float | np.ndarray,
                    ) -> np.ndarray | float:
    """The largest distance between where the image corners land under ``h_a`` and under ``h_b``.

    ``h_a`` and ``h_b`` are (3, 3) or stacks (n, 3, 3) with matching ``width``/``height`` (scalars or (n,));
    returns a float for one pair, an (n,) array for stacks.
    """
    a = np.asarray(h_a, dtype=np.float64)
    b = np.asarray(h_b, dtype=np.float64)
    single = a.ndim == 2 and b.ndim == 2
    a, b = a.reshape(-1, 3, 3), b.reshape(-1, 3, 3)
    n = max(len(a), len(b))
    w = np.broadcast_to(np.asarray(width, dtype=np.float64), (n,))
    h = np.broadcast_to(np.asarray(height, dtype=np.float64), (n,))
    c = np.stack([image_corners(wi, hi) for wi, hi in zip(w, h, strict=True)]) if n else np.zeros((0, 4, 2))
    ch = np.concatenate([c, np.ones((n, 4, 1))], axis=2)
    pa = np.einsum("nij,nkj->nki", np.broadcast_to(a, (n, 3, 3)), ch)
    pb = np.einsum("nij,nkj->nki", np.broadcast_to(b, (n, 3, 3)), ch)
    with np.errstate(divide="ignore", invalid="ignore"):
        d = np.linalg.norm(pa[:, :, :2] / pa[:, :, 2:] - pb[:, :, :2] / pb[:, :, 2:], axis=2).max(axis=1)
    return float(d[0]) if single else d


def plausible_homographies(hs: np.ndarray, width: float | np.ndarray, height: float | np.ndarray,
                           max_scale: float = MAX_SCALE, max_perspective: float = MAX_PERSPECTIVE,
                           ) -> tuple[np.ndarray, np.ndarray]:
    """Which of the (n, 3, 3) homographies (image pixels -> other pixels) are plausible, and why not.

    See the module docstring for the tests and their limits. ``width`` and ``height`` are the source image's
    (scalars or (n,)). Returns ``(ok, reasons)``: a bool array and an object array of reasons ('' where ok);
    each reason says ``is not finite``, ``sends part of the image to infinity``, ``flips the image``,
    ``folds the image`` or ``scales the image by ...``.
    """
    hs = np.asarray(hs, dtype=np.float64).reshape(-1, 3, 3)
    n = len(hs)
    ok = np.ones(n, bool)
    why = np.full(n, "", dtype=object)

    def reject(mask: np.ndarray, reason) -> None:
        """``reason``: a string, or a function of the newly rejected indices giving one string each."""
        new = np.flatnonzero(mask & ok)
        why[new] = reason if isinstance(reason, str) else reason(new)
        ok[new] = False

    finite = np.isfinite(hs).all(axis=(1, 2)) & (np.abs(hs[:, 2, 2]) > 1e-12)
    reject(~finite, "is not finite (NaN or inf entries, or H[2, 2] == 0)")
    hs = normalize(np.where(finite[:, None, None], hs, np.eye(3)))
    w1 = np.broadcast_to(np.asarray(width, dtype=np.float64), (n,)) - 1.0
    h1 = np.broadcast_to(np.asarray(height, dtype=np.float64), (n,)) - 1.0
    z = np.zeros(n)
    corners = np.stack([np.stack([z, z], 1), np.stack([w1, z], 1), np.stack([w1, h1], 1), np.stack([z, h1], 1)], 1)
    m = np.einsum("nij,nkj->nki", hs, np.concatenate([corners, np.ones((n, 4, 1))], axis=2))
    # the projective depth is affine in (x, y): positive at the four corners means positive over the image
    depth = m[:, :, 2]
    scale = np.abs(m[:, :, :2]).max(axis=(1, 2))
    behind = (depth <= 1e-8 * np.maximum(scale, 1.0)[:, None]).any(axis=1)
    with np.errstate(divide="ignore", invalid="ignore"):
        stretch = depth.max(axis=1) / depth.min(axis=1)
    reject(behind | ~(stretch <= max_perspective),
           lambda idx: [f"sends part of the image to infinity (projective depth at the corners "
                        f"{np.round(depth[i], 4).tolist()})" for i in idx])
    q = m[:, :, :2] / np.where(np.abs(m[:, :, 2:]) > 1e-300, m[:, :, 2:], 1.0)
    e = np.roll(q, -1, axis=1) - q
    e_next = np.roll(e, -1, axis=1)
    cross = e[:, :, 0] * e_next[:, :, 1] - e[:, :, 1] * e_next[:, :, 0]
    # corners are clockwise on screen (y down): every turn must keep that sign; all turns reversed is a mirror
    reject((cross < 0).all(axis=1), "flips the image (mirror image)")
    reject((cross <= 0).any(axis=1), "folds the image (its corners do not form a convex quad)")
    area = 0.5 * np.abs((q[:, :, 0] * np.roll(q[:, :, 1], -1, axis=1)).sum(1)
                        - (q[:, :, 1] * np.roll(q[:, :, 0], -1, axis=1)).sum(1))
    linear = np.sqrt(area / np.maximum(w1 * h1, 1e-9))
    reject(~((1.0 / max_scale <= linear) & (linear <= max_scale)),
           lambda idx: [f"scales the image by {linear[i]:.3g} (allowed 1/{max_scale:g} to {max_scale:g})"
                        for i in idx])
    return ok, why


def homography_is_plausible(h: np.ndarray, width: float, height: float, max_scale: float = MAX_SCALE,
                            max_perspective: float = MAX_PERSPECTIVE) -> tuple[bool, str]:
    """:func:`plausible_homographies` for one matrix: ``(ok, reason)``."""
    ok, why = plausible_homographies(np.asarray(h, dtype=np.float64)[None], width, height, max_scale,
                                     max_perspective)
    return bool(ok[0]), str(why[0])
