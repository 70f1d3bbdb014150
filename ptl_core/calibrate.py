"""Lens intrinsics: checkerboard calibration with OpenCV and the calibration file.

``ptl calibrate`` finds the inner corners of a checkerboard in a few photos (``cv2.findChessboardCorners``,
refined with ``cv2.cornerSubPix``), runs ``cv2.calibrateCamera`` with OpenCV's standard radial-tangential model
(k1, k2, p1, p2, k3) and writes a JSON file::

    {"K": [[fx, 0, cx], [0, fy, cy], [0, 0, 1]], "dist": [k1, k2, p1, p2, k3],
     "image_size": [width, height], "rms": 0.31, "n_images": 12, "source": "checkerboard", ...}

``K`` is in OpenCV pixel convention (pixel centres at integers) for images of ``image_size`` (upright, as
``ptl_core.images.read_image`` returns them). The same file can be written from user-given values
(``source: "user"``, ``rms: null``). The stitcher scales ``K`` to images of another resolution with the same aspect
ratio and refuses images whose aspect ratio differs (a calibration made for another camera or orientation).
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from .images import ImageReadError, read_image
from .project import atomic_write_json

# Aspect ratios closer than this count as the same sensor shape (rounding of odd sizes, small crops).
ASPECT_TOLERANCE = 0.01


class CalibrationError(ValueError):
    """A calibration could not be made, read, or does not fit an image; the message says which and why."""


@dataclass(frozen=True)
class Calibration:
    """Pinhole intrinsics plus OpenCV radial-tangential distortion, for images of ``image_size``.

    Attributes
    ----------
    K : (3, 3) float64
        Camera matrix, OpenCV pixel convention.
    dist : (5,) float64
        k1, k2, p1, p2, k3.
    image_size : (int, int)
        (width, height) of the images ``K`` refers to.
    rms : float or None
        Reprojection RMS in pixels from ``cv2.calibrateCamera`` (None for user-given values).
    n_images : int
        Checkerboard photos used (0 for user-given values).
    source : str
        ``"checkerboard"`` or ``"user"``.
    """

    K: np.ndarray
    dist: np.ndarray
    image_size: tuple[int, int]
    rms: float | None = None
    n_images: int = 0
    source: str = "user"
    used: tuple[str, ...] = field(default=())
    rejected: tuple[str, ...] = field(default=())

    def __post_init__(self):
        K = np.asarray(self.K, dtype=np.float64)
        dist = np.zeros(5) if self.dist is None else np.asarray(self.dist, dtype=np.float64).ravel()
        if K.shape != (3, 3) or not np.all(np.isfinite(K)) or K[0, 0] <= 0 or K[1, 1] <= 0:
            raise CalibrationError(f"camera matrix must be a finite 3x3 with positive focal lengths, got {K.tolist()}")
        if dist.size > 5 or not np.all(np.isfinite(dist)):
            raise CalibrationError(f"distortion must be up to 5 finite numbers (k1, k2, p1, p2, k3), got {dist}")
        dist = np.pad(dist, (0, 5 - dist.size))
        w, h = (int(v) for v in self.image_size)
        if w <= 0 or h <= 0:
            raise CalibrationError(f"image size must be positive, got {self.image_size}")
        object.__setattr__(self, "K", K)
        object.__setattr__(self, "dist", dist)
        object.__setattr__(self, "image_size", (w, h))

    # -- fitting to images -------------------------------------------------------------
    def fits(self, width: int, height: int) -> bool:
        """True when an image of this size has the calibrated aspect ratio (so ``K`` can be scaled to it)."""
        w0, h0 = self.image_size
        return abs(width / height - w0 / h0) <= ASPECT_TOLERANCE * (w0 / h0)

    def scaled_to(self, width: int, height: int, name: str = "image") -> Calibration:
        """The same calibration for images of ``width`` x ``height`` (same aspect ratio, any resolution).

        Raises
        ------
        CalibrationError
            When the aspect ratio differs (the message names ``name`` and both sizes).
        """
        if (width, height) == self.image_size:
            return self
        if not self.fits(width, height):
            w0, h0 = self.image_size
            raise CalibrationError(
                f"{name}: calibration is for {w0}x{h0} images but this one is {width}x{height} "
                "(another aspect ratio: another camera, a crop, or portrait vs landscape)")
        sx, sy = width / self.image_size[0], height / self.image_size[1]
        # Pixel centres at integers: x' = s (x + 0.5) - 0.5.
        S = np.array([[sx, 0, 0.5 * sx - 0.5], [0, sy, 0.5 * sy - 0.5], [0, 0, 1.0]])
        return Calibration(S @ self.K, self.dist, (width, height), self.rms, self.n_images, self.source,
                           self.used, self.rejected)

    @property
    def principal_point(self) -> tuple[float, float]:
        return float(self.K[0, 2]), float(self.K[1, 2])

    # -- file -----------------------------------------------------------------------
    def to_dict(self) -> dict:
        return {
            "K": self.K.tolist(),
            "dist": self.dist.tolist(),
            "image_size": list(self.image_size),
            "rms": None if self.rms is None else float(self.rms),
            "n_images": int(self.n_images),
            "source": self.source,
            "model": "opencv radial-tangential (k1, k2, p1, p2, k3), pixel centres at integers",
            "used": list(self.used),
            "rejected": list(self.rejected),
        }

    @classmethod
    def from_dict(cls, d: dict, name: str = "calibration") -> Calibration:
        try:
            return cls(K=d["K"], dist=d.get("dist"), image_size=tuple(d["image_size"]), rms=d.get("rms"),
                       n_images=int(d.get("n_images", 0)), source=str(d.get("source", "user")),
                       used=tuple(d.get("used", ())), rejected=tuple(d.get("rejected", ())))
        except KeyError as exc:
            raise CalibrationError(f"{name}: missing key {exc.args[0]!r} (need K, dist, image_size)") from None
        except (TypeError, ValueError) as exc:
            raise CalibrationError(f"{name}: {exc}") from None


def calibration_from_values(fx: float, fy: float, cx: float, cy: float, width: int, height: int,
                            dist: Sequence[float] = (0, 0, 0, 0, 0)) -> Calibration:
    """A calibration from user-given intrinsics (pixels, OpenCV convention) for ``width`` x ``height`` images."""
    K = np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])
    return Calibration(K, np.asarray(dist, dtype=np.float64), (int(width), int(height)), source="user")


def save_calibration(calibration: Calibration, path: str | os.PathLike) -> Path:
    """Write the calibration JSON atomically."""
    return atomic_write_json(path, calibration.to_dict())


def load_calibration(path: str | os.PathLike) -> Calibration:
    """Read a calibration JSON written by :func:`save_calibration` (or by hand); clear errors naming the file."""
    path = Path(path)
    try:
        d = json.loads(path.read_text())
    except FileNotFoundError:
        raise CalibrationError(f"{path}: calibration file not found") from None
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise CalibrationError(f"{path}: not a JSON calibration file ({exc})") from None
    if not isinstance(d, dict):
        raise CalibrationError(f"{path}: not a JSON calibration file (top level is not an object)")
    return Calibration.from_dict(d, name=str(path))


# -- checkerboard calibration ---------------------------------------------------------------

def board_points(pattern_size: tuple[int, int], square_size: float = 1.0) -> np.ndarray:
    """3D board coordinates (z = 0) of the inner corners, row by row, as OpenCV orders them."""
    cols, rows = pattern_size
    grid = np.mgrid[0:cols, 0:rows].T.reshape(-1, 2)
    return np.hstack([grid * square_size, np.zeros((len(grid), 1))]).astype(np.float32)


def find_board_corners(gray: np.ndarray, pattern_size: tuple[int, int]) -> np.ndarray | None:
    """Sub-pixel inner corners of a checkerboard with ``pattern_size`` = (columns, rows), or None if not found."""
    flags = cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    found, corners = cv2.findChessboardCorners(gray, pattern_size, flags=flags)
    if not found:
        return None
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)
    return cv2.cornerSubPix(gray, corners, (5, 5), (-1, -1), criteria)


def calibrate_checkerboard(images: Iterable[str | os.PathLike | np.ndarray], pattern_size: tuple[int, int],
                           square_size: float = 1.0, min_views: int = 3) -> Calibration:
    """Calibrate a camera from checkerboard photos.

    Parameters
    ----------
    images : iterable of paths or arrays
        Photos of a flat checkerboard in varied poses, all the same size (upright).
    pattern_size : (int, int)
        Inner corners per row and per column, e.g. (9, 6) for a board of 10 x 7 squares.
    square_size : float
        Side of one square (any unit; does not affect the intrinsics).
    min_views : int
        Fewest photos with a detected board.

    Returns
    -------
    Calibration
        With the reprojection RMS and the lists of used and rejected photos.
    """
    obj = board_points(pattern_size, square_size)
    obj_pts, img_pts, used, rejected = [], [], [], []
    size = None
    for i, item in enumerate(images):
        name = f"image {i}" if isinstance(item, np.ndarray) else str(item)
        try:
            rgb = item if isinstance(item, np.ndarray) else read_image(item)
        except ImageReadError as exc:
            rejected.append(f"{name}: {exc}")
            continue
        gray = rgb if rgb.ndim == 2 else cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        this = (gray.shape[1], gray.shape[0])
        if size is not None and this != size:
            rejected.append(f"{name}: size {this[0]}x{this[1]} differs from the first photo's {size[0]}x{size[1]}")
            continue
        corners = find_board_corners(gray, pattern_size)
        if corners is None:
            rejected.append(f"{name}: no {pattern_size[0]}x{pattern_size[1]} checkerboard found")
            continue
        size = this
        obj_pts.append(obj)
        img_pts.append(corners)
        used.append(name)
    if len(used) < min_views:
        detail = "; ".join(rejected[:5])
        raise CalibrationError(f"checkerboard found in {len(used)} photo(s), need at least {min_views}"
                               + (f" ({detail})" if detail else ""))
    rms, K, dist, _, _ = cv2.calibrateCamera(obj_pts, img_pts, size, None, None)
    return Calibration(K, dist.ravel()[:5], size, rms=float(rms), n_images=len(used), source="checkerboard",
                       used=tuple(used), rejected=tuple(rejected))


def render_checkerboard_view(K: np.ndarray, dist: np.ndarray, size: tuple[int, int], rvec: Sequence[float],
                             tvec: Sequence[float], pattern_size: tuple[int, int], square_size: float = 1.0,
                             supersample: int = 3) -> np.ndarray:
    """Render a distorted photo of a checkerboard (uint8 grey), for tests and demos with exact truth.

    Each output pixel is undistorted to a ray, intersected with the board plane and shaded by the square it
    lands in (anti-aliased by supersampling); outside the board is mid-grey paper with a white border.
    """
    w, h = size
    n = supersample
    xs = (np.arange(w * n) + 0.5) / n - 0.5
    ys = (np.arange(h * n) + 0.5) / n - 0.5
    gx, gy = np.meshgrid(xs, ys)
    pts = np.stack([gx.ravel(), gy.ravel()], axis=1).astype(np.float64).reshape(-1, 1, 2)
    crit = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 1e-9)  # converge, not OpenCV's fixed 5 steps
    norm = cv2.undistortPoints(pts, K, dist, None, None, None, crit).reshape(-1, 2)
    R, _ = cv2.Rodrigues(np.asarray(rvec, dtype=np.float64))
    # The board plane z=0 maps to camera rays by [r1 r2 t]; its inverse takes rays back to board (X, Y).
    t = np.asarray(tvec, dtype=np.float64)
    Hb = np.column_stack([R[:, 0], R[:, 1], t])  # board (X, Y, 1) -> camera ray
    Hinv = np.linalg.inv(Hb)
    rays = np.column_stack([norm, np.ones(len(norm))])
    board = rays @ Hinv.T
    X = board[:, 0] / board[:, 2] / square_size
    Y = board[:, 1] / board[:, 2] / square_size
    cols, rows = pattern_size
    # Inner corners at 0..cols-1: squares run from -1 to cols (cols + 1 squares across).
    inside = (X >= -1) & (X < cols) & (Y >= -1) & (Y < rows)
    border = (X >= -2) & (X < cols + 1) & (Y >= -2) & (Y < rows + 1)
    parity = (np.floor(X).astype(np.int64) + np.floor(Y).astype(np.int64)) % 2 == 0
    val = np.full(len(X), 128.0)
    val[border] = 250.0
    val[inside & parity] = 20.0
    val[inside & ~parity] = 235.0
    img = val.reshape(h * n, w * n)
    img = cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)
