"""Reading image pixels the same way everywhere: upright (EXIF Orientation applied), RGB, HEIC too."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np
from PIL import Image, ImageOps

try:  # HEIC/HEIF support is optional at import time so a broken libheif never blocks JPEG users
    import pillow_heif

    pillow_heif.register_heif_opener()
    HEIF_AVAILABLE = True
except Exception:  # pragma: no cover - depends on the platform wheel
    HEIF_AVAILABLE = False

# Phones write 50-200 megapixel photos now. Pillow refuses images over 2 x MAX_IMAGE_PIXELS (default ~179 MP) as
# "decompression bombs"; photos up to MAX_PHOTO_PIXELS are read (large JPEGs decoded at a reduced scale where a
# smaller size is asked for), and ingest names larger files as too large instead of reading them.
MAX_PHOTO_PIXELS = 250_000_000
if Image.MAX_IMAGE_PIXELS is not None and Image.MAX_IMAGE_PIXELS < MAX_PHOTO_PIXELS:
    Image.MAX_IMAGE_PIXELS = MAX_PHOTO_PIXELS

IMAGE_SUFFIXES = {".jpg", ".jpeg", ".png", ".heic", ".heif", ".tif", ".tiff", ".webp"}
HEIF_SUFFIXES = {".heic", ".heif"}


class ImageReadError(OSError):
    """An image file could not be decoded; the message names the file and the reason."""


def is_image_name(path: str | os.PathLike) -> bool:
    """True when the file name has an image suffix we ingest."""
    return Path(path).suffix.lower() in IMAGE_SUFFIXES


def open_upright(path: str | os.PathLike, max_size: int | None = None) -> Image.Image:
    """Open an image with PIL, fully decoded and rotated upright by its EXIF Orientation.

    With ``max_size``, a JPEG is decoded at the smallest of 1/1, 1/2, 1/4, 1/8 scale whose longer side is still at
    least ``max_size`` (the decoder's own reduction: a 200 MP photo never needs its full 600 MB of pixels).
    """
    path = Path(path)
    try:
        with Image.open(path) as im:
            if max_size is not None and im.format == "JPEG" and max(im.size) > max_size:
                scale = max_size / max(im.size)
                im.draft("RGB", (max(1, int(im.width * scale)), max(1, int(im.height * scale))))
            im.load()  # force a full decode so truncated files fail here, not later
            return ImageOps.exif_transpose(im)
    except FileNotFoundError:
        raise ImageReadError(f"{path}: file not found") from None
    except Exception as exc:
        raise ImageReadError(f"{path}: cannot decode image ({exc.__class__.__name__}: {exc})") from exc


def read_image(path: str | os.PathLike, max_size: int | None = None) -> np.ndarray:
    """Read an image as an upright ``uint8`` RGB array of shape (H, W, 3).

    Parameters
    ----------
    path : path
        JPEG, PNG, HEIC/HEIF, TIFF or WebP file.
    max_size : int, optional
        If given, downscale (area interpolation) so the longer side is at most this many pixels.
    """
    im = open_upright(path, max_size)
    if im.mode != "RGB":
        im = im.convert("RGB")
    if max_size is not None and max(im.size) > max_size:
        scale = max_size / max(im.size)
        im = im.resize((max(1, round(im.width * scale)), max(1, round(im.height * scale))), Image.Resampling.BOX)
    return np.asarray(im)


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    """sRGB-encoded values in [0, 1] to linear light."""
    x = np.asarray(x, dtype=np.float32)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """Linear light in [0, 1] to sRGB-encoded values."""
    x = np.clip(np.asarray(x, dtype=np.float32), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * np.power(x, 1 / 2.4) - 0.055).astype(np.float32)
