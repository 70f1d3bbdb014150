"""Stitching: one panorama per session, every one on the same canvas (paper Sec. 4.3).

The canvas is the reference image's plane: ``registration.parquet`` maps every image into reference-image pixels,
and a fixed similarity (``Canvas.H_ref``) maps reference pixels to canvas pixels, so all panoramas of a project are
the same size and aligned pixel for pixel.

Per session (``stitch_session``), in float32 linear light:

1. images are added in capture order as premultiplied RGBA, each with a radial alpha falloff from its optical
   centre (``radial_alpha``), warped with ``cv2.warpPerspective`` into its bounding box on the canvas only;
2. before adding, each image gets a per-channel exposure/white-balance gain: the ratio of what is already on the
   canvas to the image's own pixels where they overlap (``estimate_gains``); the first image sets the exposure;
3. at the end the colour is divided by the accumulated alpha;
4. last, an extra copy of the primary is splatted with a strong radial falloff using the *over* operator, so
   the centre of the panorama is the primary photo, clean of blending.

Optional undistortion (``Undistorter``) applies a ``ptl_core.calibrate.Calibration`` before warping. The
homographies are then taken to relate *undistorted* pixel coordinates (with the same camera matrix), which is what
a registration on undistorted keypoints produces; without a calibration nothing is undistorted.

Output of ``stitch_project`` (``ptl stitch``)::

    PROJECT/panoramas/session_000012.jpg        8-bit sRGB colour (JPEG, quality 95, 4:4:4; or PNG)
    PROJECT/panoramas/session_000012_alpha.png  8-bit coverage: 255 where any image covers the pixel, 0 outside
                                                (partial values on the outer border); colour is 0 where alpha is 0
    PROJECT/panoramas.parquet                   session, file, alpha_file, time, h0..h8 (reference-image pixels
                                                -> canvas pixels), width, height, settings_hash, n_images, ...

Sessions are processed a few at a time (``Stitcher.threads`` of them in threads: NumPy and OpenCV release the
GIL in the array work, which is most of a session; results are written in session order and at most twice that
many are in flight, so memory does not grow with their number) and the table is rewritten atomically every few
sessions, so an interrupted run loses at most those. A session whose ``settings_hash`` (the
stitch options, the canvas, the calibration and the session's images and homographies) matches the table and
whose files exist is skipped: re-running is cheap and adding sessions stitches only the new ones.
"""

from __future__ import annotations

import dataclasses
import functools
import hashlib
import json
import logging
import os
import time as _time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from .calibrate import Calibration, CalibrationError, load_calibration
from .crashinfo import at
from .distributed import Distributed
from .homography import (
    H_COLS,
    MAX_PERSPECTIVE,
    apply_homography,
    from_table,
    homography_is_plausible,
    image_corners,
    normalize,
)
from .images import ImageReadError, linear_to_srgb, read_image, srgb_to_linear
from .project import (
    Project,
    ProjectError,
    as_project,
    atomic_write_bytes,
    atomic_write_parquet,
    writes_project,
)
from .threaded import cpu_threads, in_order

log = logging.getLogger(__name__)

PANORAMA_COLUMNS = ["session", "file", "alpha_file", "time", *H_COLS, "width", "height", "settings_hash",
                    "n_images", "n_used", "primary"]


class StitchError(ValueError):
    """A session or an image cannot be stitched; the message names it and says why."""


class BadHomographyError(StitchError):
    """A homography sends part of an image to infinity, flips or folds it, or scales it absurdly."""


# ---------------------------------------------------------------------------------------------
# homographies

def scale_matrix(sx: float, sy: float) -> np.ndarray:
    """Pixel-coordinate map of a resize by (sx, sy), OpenCV convention (pixel centres at integers)."""
    return np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1.0]])


def check_homography(H: np.ndarray, width: int, height: int, name: str = "image", max_scale: float = 20.0,
                     max_perspective: float = MAX_PERSPECTIVE) -> np.ndarray:
    """Validate an image -> canvas homography and return it normalised.

    The project's one plausibility check (:func:`ptl_core.homography.plausible_homographies`) with a looser scale
    limit than the alignment graph's: an image -> canvas map also holds the canvas scale and the stretch of images
    far from the reference, so here it only catches broken registrations.

    Raises
    ------
    BadHomographyError
        Naming ``name`` and what is wrong (not finite, part of the image at infinity, a mirror image, a fold,
        a scale outside [1/max_scale, max_scale]).
    """
    H = np.asarray(H, dtype=np.float64)
    if H.shape != (3, 3):
        raise BadHomographyError(f"{name}: homography is not a 3x3 matrix (shape {H.shape})")
    ok, why = homography_is_plausible(H, width, height, max_scale, max_perspective)
    if not ok:
        hint = "; the registration is probably wrong" if why.startswith("scales") else ""
        raise BadHomographyError(f"{name}: homography {why}{hint}")
    return normalize(H)


# ---------------------------------------------------------------------------------------------
# canvas

@dataclass(frozen=True)
class Canvas:
    """The common frame: ``width`` x ``height`` pixels and ``H_ref``, reference-image pixels -> canvas pixels."""

    width: int
    height: int
    H_ref: np.ndarray

    def __post_init__(self):
        object.__setattr__(self, "H_ref", normalize(self.H_ref))

    def image_to_canvas(self, H_img_to_ref: np.ndarray) -> np.ndarray:
        """Compose an image -> reference homography with the canvas map."""
        return normalize(self.H_ref @ np.asarray(H_img_to_ref, dtype=np.float64))

    def to_dict(self) -> dict:
        return {"width": self.width, "height": self.height, "H_ref": np.round(self.H_ref, 12).tolist()}


@dataclass(frozen=True)
class CanvasOptions:
    """How big the canvas is and which part of the reference plane it shows (the same for every session).

    Parameters
    ----------
    extent : {"reference", "sessions"}
        ``"reference"``: the reference view padded by ``margin`` (a fraction of its width/height) on every side.
        ``"sessions"``: the bounding box of the plane covered by at least ``min_session_fraction`` of the
        sessions (then padded by ``margin``), clamped to ``max_extent`` reference sizes around the reference.
    margin : float
        Padding on every side, as a fraction of the reference width (left/right) and height (top/bottom).
    min_session_fraction : float
        For ``extent="sessions"``.
    scale : float
        Canvas pixels per reference pixel.
    max_size : int or None
        Cap on the longer canvas side (the scale is reduced to fit).
    max_extent : float
        For ``extent="sessions"``: how many reference sizes the canvas may reach beyond the reference on each side.
    """

    extent: str = "reference"
    margin: float = 0.25
    min_session_fraction: float = 0.5
    scale: float = 1.0
    max_size: int | None = 4096
    max_extent: float = 2.0

    def __post_init__(self):
        if self.extent not in ("reference", "sessions"):
            raise ValueError(f"canvas extent must be 'reference' or 'sessions', not {self.extent!r}")
        if self.margin < 0 or self.scale <= 0 or not 0 < self.min_session_fraction <= 1:
            raise ValueError("canvas margin must be >= 0, scale > 0, min_session_fraction in (0, 1]")

    def make(self, reference_size: tuple[int, int],
             session_quads: Sequence[Sequence[np.ndarray]] | None = None) -> Canvas:
        """Build the canvas.

        Parameters
        ----------
        reference_size : (width, height)
            Size of the reference image.
        session_quads : list of lists of (4, 2) arrays, optional
            For ``extent="sessions"``: per session, each image's corners in reference pixels.
        """
        rw, rh = reference_size
        x0, y0, x1, y1 = -0.5, -0.5, rw - 0.5, rh - 0.5  # pixel edges of the reference view
        if self.extent == "sessions" and session_quads:
            box = _covered_box(reference_size, session_quads, self.min_session_fraction, self.max_extent)
            if box is not None:
                x0, y0, x1, y1 = box
        x0, x1 = x0 - self.margin * rw, x1 + self.margin * rw
        y0, y1 = y0 - self.margin * rh, y1 + self.margin * rh
        s = self.scale
        if self.max_size is not None:
            s = min(s, self.max_size / max(x1 - x0, y1 - y0))
        width, height = max(1, round((x1 - x0) * s)), max(1, round((y1 - y0) * s))
        # Edge x0 maps to canvas edge -0.5.
        H = np.array([[s, 0, -x0 * s - 0.5], [0, s, -y0 * s - 0.5], [0, 0, 1.0]])
        return Canvas(int(width), int(height), H)


def _covered_box(reference_size, session_quads, min_fraction, max_extent):
    """Bounding box (pixel edges, reference coords) of cells covered by >= min_fraction of sessions."""
    rw, rh = reference_size
    step = max(rw, rh) / 128.0  # a coarse grid is plenty for choosing an extent
    gx0, gy0 = -0.5 - max_extent * rw, -0.5 - max_extent * rh
    gw = int(np.ceil((1 + 2 * max_extent) * rw / step))
    gh = int(np.ceil((1 + 2 * max_extent) * rh / step))
    count = np.zeros((gh, gw), np.int32)
    n = 0
    for quads in session_quads:
        mask = np.zeros((gh, gw), np.uint8)
        for q in quads:
            g = (np.asarray(q, dtype=np.float64) - [gx0, gy0]) / step
            g = np.clip(g, -4 * gw, 4 * gw)  # keep fillConvexPoly's fixed-point maths in range
            cv2.fillConvexPoly(mask, np.round(g * 16).astype(np.int32), 1, lineType=cv2.LINE_8, shift=4)
        count += mask
        n += 1
    keep = count >= max(1, int(np.ceil(min_fraction * n)))
    if not keep.any():
        return None
    rows, cols = np.nonzero(keep.any(axis=1))[0], np.nonzero(keep.any(axis=0))[0]
    return (gx0 + cols[0] * step, gy0 + rows[0] * step, gx0 + (cols[-1] + 1) * step, gy0 + (rows[-1] + 1) * step)


# ---------------------------------------------------------------------------------------------
# undistortion

@dataclass
class Undistorter:
    """Removes lens distortion with a ``Calibration`` (OpenCV radial-tangential model); identity without one.

    The undistorted image keeps the camera matrix (scaled to the image size), so its pixel grid matches the
    original's and the principal point stays the optical centre used for the radial alpha.
    """

    calibration: Calibration | None = None
    _maps: dict = field(default_factory=dict, repr=False, compare=False)

    @classmethod
    def from_file(cls, path: str | os.PathLike | None) -> Undistorter:
        return cls(None if path is None else load_calibration(path))

    @property
    def active(self) -> bool:
        return self.calibration is not None

    def fits(self, width: int, height: int) -> bool:
        return self.calibration is None or self.calibration.fits(width, height)

    def optical_centre(self, width: int, height: int) -> tuple[float, float]:
        """The principal point for an image of this size (the image centre without a calibration)."""
        if self.calibration is None:
            return (width - 1) / 2.0, (height - 1) / 2.0
        return self.calibration.scaled_to(width, height).principal_point

    def __call__(self, image: np.ndarray, name: str = "image") -> np.ndarray:
        """Undistort ``image`` (H, W, C); raises CalibrationError when the calibration does not fit it."""
        if self.calibration is None:
            return image
        h, w = image.shape[:2]
        key = (w, h)
        if key not in self._maps:
            cal = self.calibration.scaled_to(w, h, name=name)
            self._maps[key] = cv2.initUndistortRectifyMap(cal.K, cal.dist, None, cal.K, (w, h), cv2.CV_32FC2)
        m1, m2 = self._maps[key]
        return cv2.remap(image, m1, m2, interpolation=cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)

    def settings(self) -> dict | None:
        return None if self.calibration is None else {
            "K": np.round(self.calibration.K, 9).tolist(), "dist": np.round(self.calibration.dist, 12).tolist(),
            "image_size": list(self.calibration.image_size)}


# ---------------------------------------------------------------------------------------------
# blending

def radial_alpha(height: int, width: int, centre: tuple[float, float] | None = None, power: float = 1.0,
                 inner: float = 0.0, floor: float = 1e-3) -> np.ndarray:
    """Blending weight that falls off with the distance from the optical centre.

    ``r`` is the distance from ``centre`` divided by the distance to the farthest image corner (pixel edge), so
    ``r`` is 0 at the centre and 1 at that corner. The weight is 1 for ``r <= inner`` and
    ``(1 - (r - inner) / (1 - inner)) ** power`` beyond, never below ``floor`` inside the image (so colour stays
    defined where only one image reaches).

    Parameters
    ----------
    height, width : int
    centre : (x, y), optional
        Optical centre in pixels (OpenCV convention); the image centre by default.
    power : float
        Sharpness of the falloff (1: a cone; larger: a stronger falloff).
    inner : float
        Radius, as a fraction of the maximum, inside which the weight is 1.
    floor : float
        Smallest weight inside the image.

    Returns
    -------
    (height, width) float32
    """
    cx, cy = ((width - 1) / 2.0, (height - 1) / 2.0) if centre is None else centre
    corners = image_corners(width, height, outer=True)
    rmax = np.sqrt(((corners - [cx, cy]) ** 2).sum(axis=1)).max()
    xs = (np.arange(width, dtype=np.float32) - np.float32(cx)) ** 2
    ys = (np.arange(height, dtype=np.float32) - np.float32(cy)) ** 2
    r = np.sqrt(ys[:, None] + xs[None, :]) / np.float32(rmax)
    t = np.clip((r - inner) / max(1e-6, 1.0 - inner), 0.0, 1.0)
    a = (1.0 - t) ** np.float32(power)
    return np.maximum(a, np.float32(floor)).astype(np.float32)


def border_feather(height: int, width: int, fraction: float) -> np.ndarray:
    """Weight rising linearly from 0 at the image border to 1 at ``fraction`` of the shorter side inside.

    Multiplied into the radial alpha it removes the small step a radial weight leaves where an image edge
    crosses the middle of another image; ``fraction = 0`` gives all ones.
    """
    if fraction <= 0:
        return np.ones((height, width), np.float32)
    ramp = max(1.0, fraction * min(width, height))
    x = np.minimum(np.arange(width) + 0.5, width - np.arange(width) - 0.5) / ramp
    y = np.minimum(np.arange(height) + 0.5, height - np.arange(height) - 0.5) / ramp
    return np.minimum(np.clip(y, 0, 1)[:, None], np.clip(x, 0, 1)[None, :]).astype(np.float32)


def estimate_gains(image: np.ndarray, image_alpha: np.ndarray, canvas_premult: np.ndarray,
                   canvas_alpha: np.ndarray, min_alpha: float = 1e-3, dark: float = 0.005,
                   saturated: float = 0.98, min_pixels: int = 64, limits: tuple[float, float] = (0.125, 8.0),
                   stride: int = 1) -> np.ndarray:
    """Per-channel gain that makes ``image`` match what is already on the canvas where they overlap.

    The gain of channel c is ``sum(w * canvas_c) / sum(w * image_c)`` over pixels both cover, with
    ``w = image_alpha * canvas_alpha``: the average ratio of canvas to image, weighted by how much both count
    and by brightness (so dark, noisy pixels do not dominate). Pixels that are saturated or nearly black in either
    are left out. With too little overlap the gain is 1.

    Parameters
    ----------
    image : (H, W, 3) float32
        The image's linear colour (not premultiplied), warped onto the same pixels as the canvas arrays.
    image_alpha : (H, W)
        Its blending weight (0 outside it).
    canvas_premult, canvas_alpha : (H, W, 3), (H, W)
        The canvas accumulated so far: premultiplied colour and total weight.
    stride : int
        Use every ``stride``-th row and column (speed).

    Returns
    -------
    (3,) float32 gains, clipped to ``limits``.
    """
    sl = (slice(None, None, stride), slice(None, None, stride))
    ia, ca = image_alpha[sl], canvas_alpha[sl]
    both = (ia > min_alpha) & (ca > min_alpha)
    if both.sum() < min_pixels:
        return np.ones(3, np.float32)
    img = image[sl][both]
    can = canvas_premult[sl][both] / ca[both][:, None]
    ok = ((img > dark) & (img < saturated) & (can > dark) & (can < saturated)).all(axis=1)
    if ok.sum() < min_pixels:
        return np.ones(3, np.float32)
    w = (ia[both] * ca[both])[ok][:, None]
    num = (w * can[ok]).sum(axis=0)
    den = (w * img[ok]).sum(axis=0)
    g = np.where(den > 0, num / np.maximum(den, 1e-12), 1.0)
    return np.clip(g, *limits).astype(np.float32)


@dataclass(frozen=True)
class BlendOptions:
    """How images are combined in a session.

    Parameters
    ----------
    alpha_power : float
        Radial falloff of each image's weight (``radial_alpha`` power).
    gains : bool
        Estimate a per-channel exposure/white-balance gain for every image after the first.
    gain_stride : int
        Pixel stride for gain estimation (speed; 3 uses every ninth pixel of the overlap, plenty for 3 numbers).
    border_feather : float
        Fade each weight to zero over this fraction of the image's shorter side at its border (no seams where an
        image edge crosses another image; 0 turns it off).
    primary_over : bool
        Splat the primary once more with the over operator so the panorama's centre is the clean primary.
    primary_power, primary_inner : float
        Its (strong) radial falloff.
    """

    alpha_power: float = 1.0
    gains: bool = True
    gain_stride: int = 3
    border_feather: float = 0.08
    primary_over: bool = True
    primary_power: float = 3.0
    primary_inner: float = 0.2


@dataclass
class Panorama:
    """A stitched session on the canvas: linear colour, coverage and what happened to each image."""

    color: np.ndarray          # (H, W, 3) float32 linear light, 0 where not covered
    coverage: np.ndarray       # (H, W) float32 in [0, 1]: 1 where any image covers the pixel
    weight: np.ndarray         # (H, W) float32 accumulated blending weight
    gains: np.ndarray          # (n, 3) float32 gain applied to each image (NaN for skipped ones)
    used: list[int]
    skipped: dict[int, str]

    def to_srgb8(self) -> np.ndarray:
        return linear_to_srgb8(self.color)

    def alpha8(self) -> np.ndarray:
        return np.round(np.clip(self.coverage, 0, 1) * 255.0).astype(np.uint8)


def canvas_roi(H: np.ndarray, width: int, height: int, canvas: Canvas) -> tuple[int, int, int, int] | None:
    """(x0, y0, x1, y1) of the canvas pixels a ``width`` x ``height`` image covers under ``H``; None if none."""
    q = apply_homography(H, image_corners(width, height, outer=True))
    x0 = max(0, int(np.floor(q[:, 0].min())))
    y0 = max(0, int(np.floor(q[:, 1].min())))
    x1 = min(canvas.width, int(np.ceil(q[:, 0].max())) + 2)
    y1 = min(canvas.height, int(np.ceil(q[:, 1].max())) + 2)
    if x1 <= x0 or y1 <= y0:
        return None
    return x0, y0, x1, y1


def _warp(src: np.ndarray, H: np.ndarray, roi: tuple[int, int, int, int]) -> np.ndarray:
    x0, y0, x1, y1 = roi
    T = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1.0]])
    return cv2.warpPerspective(src, T @ H, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0)


@functools.lru_cache(maxsize=16)
def _cached_alpha(h: int, w: int, centre, power: float, inner: float, floor: float, feather: float) -> np.ndarray:
    """The blending weight of a ``w`` x ``h`` image (cached: a session's photos usually share one size)."""
    a = radial_alpha(h, w, centre, power=power, inner=inner, floor=floor)
    if feather > 0:
        a = np.maximum(a * border_feather(h, w, feather), np.float32(floor))
    a.setflags(write=False)
    return a


def _warp_colour(img: np.ndarray, H: np.ndarray, roi: tuple[int, int, int, int]) -> np.ndarray:
    """Warp an image's colour into ``roi`` as float32 linear light (replicated borders).

    8-bit sRGB input is resampled in 8 bits (OpenCV's fast path, 4x less memory traffic than float) and
    linearised after; at the near-unit scales of a session the difference is below one 8-bit level.
    """
    x0, y0, x1, y1 = roi
    T = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1.0]])
    src = img if img.dtype == np.uint8 else np.asarray(img, dtype=np.float32)
    out = cv2.warpPerspective(src, T @ H, (x1 - x0, y1 - y0), flags=cv2.INTER_LINEAR,
                              borderMode=cv2.BORDER_REPLICATE)
    return as_linear(out) if out.dtype == np.uint8 else out


def as_linear(image: np.ndarray) -> np.ndarray:
    """uint8 sRGB -> float32 linear; float input is taken as linear already."""
    if image.dtype == np.uint8:
        return _SRGB_LUT[image]
    return np.asarray(image, dtype=np.float32)


_SRGB_LUT = srgb_to_linear(np.arange(256, dtype=np.float32) / 255.0)
# Linear -> 8-bit sRGB through a 16-bit table: exact to the 8-bit level (the curve's steepest step near black is
# 12.92 / 65535 * 255 = 0.05 levels) and several times faster than evaluating the power per pixel.
_LINEAR_TO_SRGB8 = np.round(linear_to_srgb(np.arange(65536, dtype=np.float32) / 65535.0) * 255.0).astype(np.uint8)


def linear_to_srgb8(x: np.ndarray) -> np.ndarray:
    """float linear light (clipped to [0, 1]) -> uint8 sRGB."""
    idx = np.clip(x, 0.0, 1.0) * np.float32(65535.0)
    idx += np.float32(0.5)
    return _LINEAR_TO_SRGB8[idx.astype(np.uint16)]


def stitch_session(images: Sequence[np.ndarray], homographies: Sequence[np.ndarray], canvas: Canvas,
                   blend: BlendOptions | None = None, primary: int = 0,
                   centres: Sequence[tuple[float, float] | None] | None = None,
                   names: Sequence[str] | None = None, max_scale: float = 20.0) -> Panorama:
    """Blend one session's images onto the canvas.

    Parameters
    ----------
    images : list of (h, w, 3) arrays
        In capture order; uint8 sRGB or float32 linear light.
    homographies : list of (3, 3)
        Image pixels -> canvas pixels (OpenCV convention).
    canvas : Canvas
    blend : BlendOptions
    primary : int
        Index of the primary image (splatted over the result when ``blend.primary_over``).
    centres : list of (x, y) or None, optional
        Optical centres (default: image centres).
    names : list of str, optional
        For messages.

    Returns
    -------
    Panorama
        Images whose homography is invalid (``check_homography``) or that miss the canvas are skipped and listed
        in ``Panorama.skipped``.

    Raises
    ------
    StitchError
        When no image can be placed.
    """
    blend = blend or BlendOptions()
    n = len(images)
    if len(homographies) != n:
        raise StitchError(f"{n} images but {len(homographies)} homographies")
    names = list(names) if names is not None else [f"image {i}" for i in range(n)]
    centres = list(centres) if centres is not None else [None] * n
    acc = np.zeros((canvas.height, canvas.width, 3), np.float32)
    acc_a = np.zeros((canvas.height, canvas.width), np.float32)
    cover = np.zeros((canvas.height, canvas.width), np.float32)
    gains = np.full((n, 3), np.nan, np.float32)
    used: list[int] = []
    skipped: dict[int, str] = {}
    primary_warp = None
    for i in range(n):
        img = images[i]
        h, w = img.shape[:2]
        try:
            H = check_homography(homographies[i], w, h, names[i], max_scale=max_scale)
        except BadHomographyError as exc:
            skipped[i] = str(exc)
            continue
        roi = canvas_roi(H, w, h, canvas)
        if roi is None:
            skipped[i] = f"{names[i]}: falls entirely outside the canvas"
            continue
        centre = None if centres[i] is None else (float(centres[i][0]), float(centres[i][1]))
        a = _cached_alpha(h, w, centre, blend.alpha_power, 0.0, 1e-3, blend.border_feather)
        # Colour and weight are warped separately, the colour with replicated borders, so premultiplying after
        # the warp is exact up to the image edge (no dark fringe from interpolating against the border).
        colour = _warp_colour(img, H, roi)
        pa = _warp(a, H, roi)
        x0, y0, x1, y1 = roi
        c_acc, c_a = acc[y0:y1, x0:x1], acc_a[y0:y1, x0:x1]
        g = np.ones(3, np.float32)
        if blend.gains and used:
            g = estimate_gains(colour, pa, c_acc, c_a, stride=blend.gain_stride)
        if i == primary and blend.primary_over:
            primary_warp = (colour.copy() if g.tolist() == [1.0, 1.0, 1.0] else colour * g, H, roi, centre, w, h)
        colour *= pa[..., None]
        colour *= g
        c_acc += colour
        c_a += pa
        np.maximum(cover[y0:y1, x0:x1], (pa > 0).astype(np.float32), out=cover[y0:y1, x0:x1])
        gains[i] = g
        used.append(i)
    if not used:
        raise StitchError("no image could be placed on the canvas: " + "; ".join(skipped.values()))
    color = np.zeros_like(acc)
    np.divide(acc, acc_a[..., None], out=color, where=acc_a[..., None] > 1e-8)
    if primary_warp is not None:
        colour, H, roi, centre, w, h = primary_warp
        a = _warp(_cached_alpha(h, w, centre, blend.primary_power, blend.primary_inner, 0.0, 0.0), H, roi)
        x0, y0, x1, y1 = roi
        sub = color[y0:y1, x0:x1]
        sub *= (1.0 - a)[..., None]  # the over operator: primary * a + blend * (1 - a)
        colour *= a[..., None]
        sub += colour
    color *= (cover > 0)[..., None]
    return Panorama(color, cover, acc_a, gains, used, skipped)


# ---------------------------------------------------------------------------------------------
# writing

@dataclass(frozen=True)
class OutputOptions:
    """File format of the panoramas: ``"jpg"`` (8-bit sRGB, 4:4:4) or ``"png"`` (lossless 8-bit sRGB)."""

    format: str = "jpg"
    jpeg_quality: int = 95

    def __post_init__(self):
        if self.format not in ("jpg", "png"):
            raise ValueError(f"panorama format must be 'jpg' or 'png', not {self.format!r}")

    def encode(self, rgb8: np.ndarray) -> bytes:
        bgr = cv2.cvtColor(rgb8, cv2.COLOR_RGB2BGR)
        if self.format == "jpg":
            params = [cv2.IMWRITE_JPEG_QUALITY, int(self.jpeg_quality),
                      cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444]
            ok, buf = cv2.imencode(".jpg", bgr, params)
        else:
            ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 3])
        if not ok:
            raise StitchError(f"could not encode a {rgb8.shape[1]}x{rgb8.shape[0]} panorama as {self.format}")
        return buf.tobytes()


def encode_alpha(alpha8: np.ndarray) -> bytes:
    ok, buf = cv2.imencode(".png", alpha8, [cv2.IMWRITE_PNG_COMPRESSION, 3])
    if not ok:
        raise StitchError("could not encode the alpha mask as PNG")
    return buf.tobytes()


def write_panorama(pano: Panorama, color_path: Path, alpha_path: Path, output: OutputOptions) -> None:
    """Write colour and alpha atomically; if the second write fails the first is removed (no half result)."""
    write_encoded(output.encode(pano.to_srgb8()), encode_alpha(pano.alpha8()), color_path, alpha_path)


def write_encoded(color_bytes: bytes, alpha_bytes: bytes, color_path: Path, alpha_path: Path) -> None:
    """Write an encoded panorama and its alpha atomically (as :func:`write_panorama`)."""
    atomic_write_bytes(color_path, color_bytes)
    try:
        atomic_write_bytes(alpha_path, alpha_bytes)
    except BaseException:
        color_path.unlink(missing_ok=True)
        raise


def read_panorama(project: Project | str | os.PathLike, row: pd.Series | dict) -> tuple[np.ndarray, np.ndarray]:
    """Read one panorama listed in ``panoramas.parquet``: (uint8 RGB (H, W, 3), uint8 alpha (H, W))."""
    project = as_project(project)
    out = []
    for key, flag in (("file", cv2.IMREAD_COLOR), ("alpha_file", cv2.IMREAD_GRAYSCALE)):
        path = project.root / row[key]
        arr = cv2.imread(str(path), flag)
        if arr is None:
            raise ProjectError(f"{path}: panorama file missing or unreadable (run `ptl stitch` again)")
        out.append(cv2.cvtColor(arr, cv2.COLOR_BGR2RGB) if arr.ndim == 3 else arr)
    return out[0], out[1]


# ---------------------------------------------------------------------------------------------
# the project step

@dataclass
class StitchReport:
    """What ``stitch_project`` did."""

    canvas: Canvas
    stitched: list[int] = field(default_factory=list)
    up_to_date: list[int] = field(default_factory=list)
    failed: dict[int, str] = field(default_factory=dict)
    kept: list[int] = field(default_factory=list)  # failed now, the earlier panorama kept
    unregistered: list[int] = field(default_factory=list)
    skipped_images: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)
    seconds: float = 0.0

    def summary(self) -> str:
        lines = [f"canvas {self.canvas.width}x{self.canvas.height}: stitched {len(self.stitched)} session(s), "
                 f"{len(self.up_to_date)} already up to date, {len(self.failed)} failed, "
                 f"{len(self.unregistered)} not registered ({self.seconds:.1f} s)"]
        lines += self.notes
        if self.unregistered:
            lines.append("sessions that did not register (skipped): " + _short_list(self.unregistered))
        for s, why in list(self.failed.items())[:20]:
            lines.append(f"session {s} failed: {why}")
        for why in self.skipped_images[:20]:
            lines.append(f"skipped image: {why}")
        if len(self.skipped_images) > 20:
            lines.append(f"... and {len(self.skipped_images) - 20} more skipped images")
        return "\n".join(lines)


def _short_list(xs: Sequence[int], n: int = 30) -> str:
    s = ", ".join(str(x) for x in xs[:n])
    return s + (f", ... ({len(xs)} in all)" if len(xs) > n else "")


def load_session_table(project: Project) -> pd.DataFrame:
    """Registration joined with the catalog's times and sizes: one row per image, sorted by session and time."""
    reg = project.read("registration")
    missing = {"image", "session", "registered", *H_COLS} - set(reg.columns)
    if missing:
        raise ProjectError(f"{project.path('registration')}: missing columns {sorted(missing)}")
    extra = [c for c in ("time", "width", "height", "utc_offset", "sha1", "is_primary") if c not in reg.columns]
    if project.has("catalog"):
        cat = project.read("catalog")
        key = "image_id" if "image_id" in reg.columns and "image_id" in cat.columns else "image"
        take = [c for c in extra if c in cat.columns]
        reg = reg.merge(cat[[key, *take]], on=key, how="left")
    if "time" not in reg.columns:
        reg["time"] = pd.NaT
    if "is_primary" not in reg.columns:
        reg["is_primary"] = False
    reg["is_primary"] = reg["is_primary"].fillna(False).astype(bool)
    reg["registered"] = reg["registered"].fillna(False).astype(bool)
    return reg.sort_values(["session", "time", "image"], kind="stable").reset_index(drop=True)


def _image_size(project: Project, row) -> tuple[int, int]:
    w, h = getattr(row, "width", None), getattr(row, "height", None)
    if w is not None and h is not None and pd.notna(w) and pd.notna(h):
        return int(w), int(h)
    from PIL import Image  # header only: cheap

    from .images import open_upright
    path = project.image_path(row.image)
    try:
        with Image.open(path) as im:
            size = im.size
        # EXIF rotation may swap the size; open_upright is exact but decodes, so only used when needed.
        if im.getexif().get(0x0112, 1) in (5, 6, 7, 8):
            size = open_upright(path).size
        return int(size[0]), int(size[1])
    except Exception as exc:
        raise ImageReadError(f"{path}: cannot read image size ({exc})") from exc


@dataclass
class Stitcher:
    """The stitching step: canvas, undistortion, blending and output options in one place.

    Examples
    --------
    >>> stitcher = Stitcher(canvas=CanvasOptions(margin=0.5), blend=BlendOptions(gains=True))  # doctest: +SKIP
    >>> report = stitcher.run("my_project")                                                 # doctest: +SKIP
    """

    canvas: CanvasOptions = field(default_factory=CanvasOptions)
    blend: BlendOptions = field(default_factory=BlendOptions)
    undistorter: Undistorter = field(default_factory=Undistorter)
    output: OutputOptions = field(default_factory=OutputOptions)
    max_image_size: int | None = None
    max_scale: float = 20.0
    flush_every: int = 25
    # Sessions stitched at once in this process (threads); None: one per CPU core, at most 4. Two threads on
    # 2 cores: 0.20 s a session against 0.35 s (1536x1152 canvas, 4 photos of 1024 px).
    threads: int | None = None
    distributed: Distributed | None = None  # stitch the sessions as tasks on a dask cluster (ptl_core.distributed)

    # -- one session ----------------------------------------------------------------
    def stitch(self, images: Sequence[np.ndarray], homographies: Sequence[np.ndarray], canvas: Canvas,
               primary: int = 0, names: Sequence[str] | None = None) -> Panorama:
        """Undistort (if calibrated) and blend one session; ``homographies`` map image pixels -> canvas pixels."""
        names = list(names) if names is not None else [f"image {i}" for i in range(len(images))]
        images = [self.undistorter(img, name) for img, name in zip(images, names, strict=True)]
        centres = [self.undistorter.optical_centre(img.shape[1], img.shape[0]) for img in images]
        return stitch_session(images, homographies, canvas, self.blend, primary, centres, names, self.max_scale)

    def settings(self) -> dict:
        return {"blend": dataclasses.asdict(self.blend), "output": dataclasses.asdict(self.output),
                "undistort": self.undistorter.settings(), "max_image_size": self.max_image_size,
                "max_scale": self.max_scale}

    def make_canvas(self, table: pd.DataFrame, reference_size: tuple[int, int], project: Project) -> Canvas:
        quads = None
        if self.canvas.extent == "sessions":
            quads = []
            for _, rows in table[table["registered"]].groupby("session", sort=True):
                qs = []
                for r in rows.itertuples():
                    H = normalize(from_table(pd.Series(r._asdict())))
                    w, h = _image_size(project, r)
                    try:
                        check_homography(H, w, h, r.image, self.max_scale)
                    except BadHomographyError:
                        continue
                    qs.append(apply_homography(H, image_corners(w, h, outer=True)))
                quads.append(qs)
        return self.canvas.make(reference_size, quads)

    # -- the project ----------------------------------------------------------------
    @writes_project("stitch")
    def run(self, project: Project | str | os.PathLike, sessions: Sequence[int] | None = None,
            force: bool = False, progress: bool = True,
            on_session: Callable[[int, Panorama], None] | None = None) -> StitchReport:
        """Stitch every registered session of ``project`` into ``PROJECT/panoramas/``; see the module docstring.

        Parameters
        ----------
        sessions : list of int, optional
            Only these sessions (others already in the table are kept).
        force : bool
            Re-stitch even sessions that are up to date.
        progress : bool
            Show a tqdm progress bar.
        on_session : callable, optional
            Called with (session, Panorama) after each session is written (e.g. for previews or metrics); not
            with ``distributed`` (the panoramas stay on the workers, only their encoded files come back).
        """
        if self.distributed is not None:
            if on_session is not None:
                raise ValueError("on_session needs the panoramas in this process; stitch without `distributed`")
            with self.distributed.connect() as pool:
                return self._run(project, sessions, force, progress, on_session, pool)
        return self._run(project, sessions, force, progress, on_session, None)

    def _run(self, project, sessions, force, progress, on_session, pool) -> StitchReport:
        from tqdm.auto import tqdm

        t0 = _time.perf_counter()
        project = as_project(project)
        table = load_session_table(project)
        reg_ok = table[table["registered"] & table[H_COLS].notna().all(axis=1)]
        if reg_ok.empty:
            raise StitchError(f"{project.path('registration')}: no registered image; run `ptl register` first")
        ref_name = (reg_ok["reference"].mode().iloc[0] if "reference" in reg_ok.columns
                    and reg_ok["reference"].notna().any() else reg_ok[reg_ok["is_primary"]]["image"].iloc[0])
        notes = []
        if "reference" in reg_ok.columns:
            other = reg_ok["reference"].notna() & (reg_ok["reference"] != ref_name)
            if other.any():
                notes.append(f"{int(other.sum())} image(s) registered to another reference than {ref_name} "
                             "are left out")
                reg_ok = reg_ok[~other]
        ref_rows = table[table["image"] == ref_name]
        if ref_rows.empty:
            raise ProjectError(f"reference image {ref_name} is not in {project.path('registration')}")
        ref_size = _image_size(project, next(ref_rows.itertuples()))
        if not project.image_path(ref_name).is_file():
            notes.append(f"warning: the reference image {ref_name} is no longer on disk (deleted after "
                         "registration?): the canvas keeps its frame; run `ptl register` again to choose another")
        canvas = self.make_canvas(table.assign(registered=table.index.isin(reg_ok.index)), ref_size, project)
        report = StitchReport(canvas, notes=notes)
        if self.undistorter.active:
            report.notes.append(f"undistorting with K for {self.undistorter.calibration.image_size}")
            if "undistorted" not in table.columns or not table.loc[reg_ok.index, "undistorted"].fillna(False).all():
                # The homographies must relate undistorted pixels; ones fitted to raw keypoints misalign near
                # the borders once the images are undistorted.
                report.notes.append("warning: registration.parquet does not mark its homographies as fitted to "
                                    "undistorted keypoints (column `undistorted`); register with the same "
                                    "calibration or stitch without it")
        else:
            report.notes.append("no calibration given: images are not undistorted")

        all_sessions = sorted(int(s) for s in table["session"].unique())
        wanted = all_sessions if sessions is None else sorted(set(int(s) for s in sessions) & set(all_sessions))
        reg_sessions = set(int(s) for s in reg_ok["session"].unique())
        report.unregistered = [s for s in wanted if s not in reg_sessions]
        todo = [s for s in wanted if s in reg_sessions]

        base = {"canvas": canvas.to_dict(), **self.settings()}
        old = project.read("panoramas") if project.has("panoramas") else pd.DataFrame(columns=PANORAMA_COLUMNS)
        h_canvas = canvas.H_ref.ravel()
        same_canvas = (np.isclose(old[H_COLS].to_numpy(dtype=np.float64), h_canvas, rtol=1e-9, atol=1e-9).all(axis=1)
                       & (old["width"] == canvas.width).to_numpy() & (old["height"] == canvas.height).to_numpy()
                       ) if len(old) else np.zeros(0, bool)
        if len(old) and not same_canvas.all():
            report.notes.append(f"the canvas changed: {int((~same_canvas).sum())} panorama(s) made for another "
                                "canvas are dropped from the table and re-stitched")
        rows: dict[int, dict] = {int(r["session"]): dict(r) for _, r in old[same_canvas].iterrows()}
        project.panoramas_dir.mkdir(parents=True, exist_ok=True)
        dirty = 0

        def flush():
            df = pd.DataFrame([rows[s] for s in sorted(rows)], columns=PANORAMA_COLUMNS)
            df["time"] = pd.to_datetime(df["time"], utc=True)
            for c in ("session", "width", "height", "n_images", "n_used"):
                df[c] = df[c].astype("int64")
            atomic_write_parquet(df, project.path("panoramas"))

        by_session = reg_ok.groupby("session", sort=True)
        groups = {int(s): g for s, g in by_session}
        # every row's hash inputs at once: selecting columns per session took 3.7 s over 2858 sessions
        inputs = self._hash_inputs(reg_ok)
        positions = by_session.indices
        jobs = []
        for s in todo:
            digest = self._session_hash(base, [inputs[k] for k in positions[s]])
            prev = rows.get(s)
            if (not force and prev is not None and prev.get("settings_hash") == digest
                    and (project.root / prev["file"]).exists() and (project.root / prev["alpha_file"]).exists()):
                report.up_to_date.append(s)
                continue
            jobs.append((s, digest))
        try:
            done = self._stitched(project, jobs, groups, canvas, report, pool, keep_panorama=on_session is not None)
            for s, digest, out in tqdm(done, total=len(jobs), desc="stitch", unit="session", disable=not progress):
                color_rel = f"panoramas/session_{s:06d}.{self.output.format}"
                alpha_rel = f"panoramas/session_{s:06d}_alpha.png"
                prev = rows.get(s)
                if isinstance(out, Exception):
                    exc = out
                    if prev is not None and (project.root / prev["file"]).exists() \
                            and (project.root / prev["alpha_file"]).exists():
                        # a good panorama from an earlier run stays (in the table too) until one replaces it
                        report.failed[s] = f"{exc} (kept the earlier panorama {prev['file']})"
                        report.kept.append(s)
                    else:
                        report.failed[s] = str(exc)
                        if rows.pop(s, None) is not None:
                            dirty += 1
                    continue
                pano, color_bytes, alpha_bytes, n_used, info = out
                if pano is not None:
                    write_panorama(pano, project.root / color_rel, project.root / alpha_rel, self.output)
                else:
                    write_encoded(color_bytes, alpha_bytes, project.root / color_rel, project.root / alpha_rel)
                rows[s] = {"session": s, "file": color_rel, "alpha_file": alpha_rel, "time": info["time"],
                           **dict(zip(H_COLS, h_canvas.tolist(), strict=True)),
                           "width": canvas.width, "height": canvas.height, "settings_hash": digest,
                           "n_images": info["n_images"], "n_used": n_used, "primary": info["primary"]}
                report.stitched.append(s)
                if on_session is not None and pano is not None:
                    on_session(s, pano)
                del pano, out
                dirty += 1
                if dirty >= self.flush_every:
                    flush()
                    dirty = 0
        finally:
            # Whatever finished is kept, even when the run stops on an error or Ctrl-C.
            if dirty or not project.has("panoramas") or len(old) != len(rows):
                flush()
            report.seconds = _time.perf_counter() - t0
        return report

    def thread_count(self) -> int:
        """Sessions stitched at once in this process: ``threads``, else one per CPU core, at most 4."""
        if self.threads is not None:
            return max(1, int(self.threads))
        return cpu_threads(4)

    def _stitched(self, project: Project, jobs: list[tuple[int, str]], groups: dict[int, pd.DataFrame],
                  canvas: Canvas, report: StitchReport, pool, keep_panorama: bool = False):
        """Yield ``(session, digest, outcome)`` per job, in job order: the exception it failed with, or ``(pano,
        color bytes, alpha bytes, images used, info)``; in this process ``thread_count()`` sessions at a time
        (the encoded files, and ``pano`` too where ``keep_panorama``), on a cluster as the workers finish
        (``pano`` None, the encoded files)."""
        if pool is None:
            def one(job):
                s, digest = job
                mine = StitchReport(canvas)  # this session's messages, merged in session order below
                try:
                    pano, info = self._stitch_rows(project, groups[s], canvas, mine)
                    if keep_panorama:
                        return s, digest, (pano, None, None, len(pano.used), info), mine
                    # encoded in the thread too: only the files' bytes wait for the writer
                    encoded = self.output.encode(pano.to_srgb8()), encode_alpha(pano.alpha8())
                    return s, digest, (None, *encoded, len(pano.used), info), mine
                except (StitchError, ImageReadError, CalibrationError) as exc:
                    return s, digest, exc, mine

            for s, digest, out, mine in in_order(one, jobs, self.thread_count()):
                report.skipped_images.extend(mine.skipped_images)
                report.notes.extend(mine.notes)
                yield s, digest, out
                del out
            return
        from .distributed import _stitch_task

        local = dataclasses.replace(self, distributed=None)
        args = ((local, str(project.root), groups[s], canvas, s, digest) for s, digest in jobs)
        for out in pool.imap(_stitch_task, args):
            s, digest = out["session"], out["digest"]
            report.skipped_images.extend(out["skipped"])
            report.notes.extend(out["notes"])
            if "error" in out:
                yield s, digest, StitchError(out["error"])
            else:
                yield s, digest, (None, out["color"], out["alpha"], out["n_used"], out["info"])

    @staticmethod
    def _hash_inputs(reg: pd.DataFrame) -> list[list]:
        cols = ["image", *H_COLS] + (["sha1"] if "sha1" in reg.columns else [])
        return [[r[0], *[round(float(v), 10) for v in r[1:10]], *(r[10:])] for r in reg[cols].itertuples(index=False)]

    def _session_hash(self, base: dict, inputs: list[list]) -> str:
        """What a session's panorama depends on: the settings, the canvas and its images' names, homographies
        and file hashes (rows in table order)."""
        blob = json.dumps({**base, "inputs": inputs}, sort_keys=True, default=str)
        return hashlib.sha1(blob.encode()).hexdigest()[:16]

    def _stitch_rows(self, project: Project, g: pd.DataFrame, canvas: Canvas, report: StitchReport):
        images, homs, names, rel, times, prim = [], [], [], [], [], []
        for r in g.itertuples():
            path = project.image_path(r.image)
            try:
                # a photo with many more pixels than the canvas (a 200 MP phone mode) is read at twice the canvas
                # size at most (JPEGs decoded at a reduced scale), never as gigabytes of float pixels
                limit = self.max_image_size or 2 * max(canvas.width, canvas.height)
                img = at(f"stitch: reading {r.image!r}", read_image, path, max_size=limit)
            except ImageReadError as exc:
                report.skipped_images.append(str(exc))
                continue
            H = normalize(from_table(pd.Series(r._asdict())))
            w0, h0 = _image_size(project, r)
            h, w = img.shape[:2]
            if not self.undistorter.fits(w, h):
                cal = self.undistorter.calibration
                report.skipped_images.append(
                    f"{path}: calibration is for {cal.image_size[0]}x{cal.image_size[1]} images, this one is "
                    f"{w0}x{h0} (another aspect ratio); not stitched")
                continue
            if (w, h) != (w0, h0):  # read smaller than the registered size
                H = H @ np.linalg.inv(scale_matrix(w / w0, h / h0))
            images.append(img)
            homs.append(canvas.image_to_canvas(H))
            names.append(str(path))
            rel.append(str(r.image))
            times.append(r.time)
            prim.append(bool(r.is_primary))
        if not images:
            raise StitchError("no readable image in this session")
        primary = prim.index(True) if True in prim else 0
        if len(images) == 1:
            report.notes.append(f"session {int(g['session'].iloc[0])} has one image only: its panorama is that "
                                "image alone")
        pano = self.stitch(images, homs, canvas, primary=primary, names=names)
        report.skipped_images.extend(pano.skipped.values())
        return pano, {"time": times[primary], "n_images": len(g), "primary": rel[primary]}


def stitch_project(project: Project | str | os.PathLike, stitcher: Stitcher | None = None,
                   **run_options) -> StitchReport:
    """Stitch every session of ``project`` with ``stitcher`` (default options when None); see ``Stitcher.run``."""
    return (stitcher or Stitcher()).run(project, **run_options)


def panorama_table(project: Project | str | os.PathLike) -> pd.DataFrame:
    """``panoramas.parquet`` sorted by time, with a clear error when it is missing."""
    project = as_project(project)
    project.check_folder()
    if not project.has("panoramas"):
        raise ProjectError(f"{project.path('panoramas')}: no panoramas yet; run `ptl stitch {project.root}` first")
    df = project.read("panoramas")
    return df.sort_values(["time", "session"], kind="stable").reset_index(drop=True)
