"""The synthetic phone: hand-held rotations, pure-rotation homographies and the image pipeline.

Geometry. Every photo is taken from the same spot, so it relates to the reference view (the camera with
R = I) by a pure-rotation homography. With ``R`` the rotation taking reference-camera coordinates into the
photo's camera coordinates and the shared intrinsics ``K`` (OpenCV convention: pixel centres at integers, so
the principal point of a W x H image is ((W-1)/2, (H-1)/2)), a photo pixel x maps into the reference image
plane by ``K R^T K^-1``. The canvas is that plane, padded so every photo falls inside it, and shifted by
``H_ref`` (a translation): photo -> canvas is ``H_ref @ K R^T K^-1``.

Lens. With ``k1 != 0`` the photo is radially distorted, x_d = x_u (1 + k1 r_u^2) in focal-normalised
coordinates about the principal point; the homographies then map *undistorted* photo pixels.

Pipeline (linear light until the end): canvas radiance -> warp into the photo -> lens distortion ->
exposure x white balance -> vignetting -> shot and read noise (stronger at high gain) -> clip ->
sRGB -> 8 bit -> JPEG with the EXIF a phone writes.
"""

from __future__ import annotations

import io

import cv2
import numpy as np
import pandas as pd
from PIL import ExifTags, Image
from PIL.TiffImagePlugin import IFDRational

from ..homography import normalize
from ..images import linear_to_srgb

# the sensor of a phone main camera: 35 mm equivalent focal length / actual focal length
CROP_FACTOR = 6.1
MAKE, MODEL = "PocketTimeLapse", "Synthetic Phone 1"
# exposure of a typical sunny scene; gain (and so noise) grows above it
BASE_EXPOSURE = 0.6
MAX_EXPOSURE = 8.0
# 8-bit sRGB of linear values on a 16-bit grid: the encoder's table (far faster than the formula per pixel)
_SRGB_LUT = np.round(linear_to_srgb(np.linspace(0.0, 1.0, 65536, dtype=np.float32)) * 255.0).astype(np.uint8)


def intrinsics(width: int, height: int, focal_35mm: float) -> np.ndarray:
    """Camera matrix from the 35 mm-equivalent focal length (36 mm across the long side)."""
    f = focal_35mm / 36.0 * max(width, height)
    return np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]], dtype=np.float64)


def rotation(axis_angle: np.ndarray) -> np.ndarray:
    """Rotation matrix of a rotation vector (radians)."""
    return cv2.Rodrigues(np.asarray(axis_angle, dtype=np.float64).reshape(3, 1))[0]


def euler(yaw_deg: float, pitch_deg: float, roll_deg: float) -> np.ndarray:
    """Camera rotation from yaw (about the image's y axis), pitch (x axis) and roll (optical axis)."""
    y, p, r = np.radians([yaw_deg, pitch_deg, roll_deg])
    return rotation([0, 0, r]) @ rotation([p, 0, 0]) @ rotation([0, y, 0])


def session_rotations(n_secondaries: int, jitter_deg: float, rotation_deg: tuple[float, float],
                      rng: np.random.Generator) -> list[np.ndarray]:
    """Rotations of a primary (hand jitter about the reference view) and its secondaries.

    Secondaries turn 10-30 degrees (``rotation_deg``) away from the primary, mostly sideways as people pan,
    sometimes up or down, with a little roll of their own.
    """
    primary = euler(*rng.normal(0.0, jitter_deg, 3))
    out = [primary]
    for _ in range(n_secondaries):
        angle = np.radians(rng.uniform(*rotation_deg))
        # direction of the turn in the image plane: near-horizontal, either side
        psi = rng.normal(0.0, np.radians(18)) + (np.pi if rng.random() < 0.5 else 0.0)
        # psi = 0: about the image's vertical axis (a pan); psi = 90 deg: a tilt
        turn = rotation(np.array([np.sin(psi), np.cos(psi), 0.0]) * angle)
        roll = rotation([0, 0, np.radians(rng.normal(0.0, jitter_deg / 2))])
        out.append(roll @ turn @ primary)
    return out


def image_to_reference(K: np.ndarray, R: np.ndarray) -> np.ndarray:
    """Homography from a photo (camera rotation ``R``) to the reference image plane, normalised."""
    return normalize(K @ R.T @ np.linalg.inv(K))


def border_points(width: int, height: int, n: int = 16) -> np.ndarray:
    """Points along the outer pixel centres of an image (OpenCV convention), Nx2."""
    xs = np.linspace(0, width - 1, n)
    ys = np.linspace(0, height - 1, n)
    return np.concatenate([np.c_[xs, np.zeros(n)], np.c_[xs, np.full(n, height - 1.0)],
                           np.c_[np.zeros(n), ys], np.c_[np.full(n, width - 1.0), ys]])


def undistort_points(pts: np.ndarray, K: np.ndarray, k1: float, iterations: int = 20) -> np.ndarray:
    """Undistorted pixel positions of distorted pixels ``pts`` (Nx2) under x_d = x_u (1 + k1 r_u^2)."""
    if k1 == 0:
        return np.asarray(pts, dtype=np.float64)
    f, cx, cy = K[0, 0], K[0, 2], K[1, 2]
    xd = (pts[..., 0] - cx) / f
    yd = (pts[..., 1] - cy) / f
    xu, yu = xd.copy(), yd.copy()
    for _ in range(iterations):  # fixed point; converges fast for |k1| r^2 well below 1
        scale = 1.0 + k1 * (xu * xu + yu * yu)
        xu, yu = xd / scale, yd / scale
    return np.stack([xu * f + cx, yu * f + cy], axis=-1)


def distort_points(pts: np.ndarray, K: np.ndarray, k1: float) -> np.ndarray:
    """Distorted pixel positions of undistorted pixels ``pts`` (Nx2)."""
    f, cx, cy = K[0, 0], K[0, 2], K[1, 2]
    x = (pts[..., 0] - cx) / f
    y = (pts[..., 1] - cy) / f
    s = 1.0 + k1 * (x * x + y * y)
    return np.stack([x * s * f + cx, y * s * f + cy], axis=-1)


def canvas_frame(K: np.ndarray, rotations: list[np.ndarray], width: int, height: int, k1: float = 0.0,
                 margin: int = 8) -> tuple[np.ndarray, tuple[int, int]]:
    """``H_ref`` (reference image -> canvas translation) and the canvas ``(width, height)`` holding every photo."""
    border = undistort_points(border_points(width, height), K, k1)
    pts = [border]
    for R in rotations:
        H = image_to_reference(K, R)
        w = np.c_[border, np.ones(len(border))] @ H.T
        if np.any(w[:, 2] < 0.2):
            raise ValueError("a photo turns too far from the reference view for a planar canvas "
                             "(reduce rotation_deg or jitter_deg)")
        pts.append(w[:, :2] / w[:, 2:3])
    pts = np.concatenate(pts)
    x0, y0 = np.floor(pts.min(axis=0)) - margin
    x1, y1 = np.ceil(pts.max(axis=0)) + margin
    H_ref = np.array([[1, 0, -x0], [0, 1, -y0], [0, 0, 1]], dtype=np.float64)
    return H_ref, (int(x1 - x0) + 1, int(y1 - y0) + 1)


def view_maps(H_img_to_canvas: np.ndarray, K: np.ndarray, k1: float, width: int, height: int
              ) -> tuple[np.ndarray, np.ndarray]:
    """For every photo pixel, the canvas position it sees (float32 maps for ``cv2.remap``)."""
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float64)
    pts = undistort_points(np.stack([xs, ys], axis=-1), K, k1)
    p = pts @ H_img_to_canvas[:, :2].T + H_img_to_canvas[:, 2]
    return (p[..., 0] / p[..., 2]).astype(np.float32), (p[..., 1] / p[..., 2]).astype(np.float32)


def view(canvas: np.ndarray, H_img_to_canvas: np.ndarray, K: np.ndarray, k1: float, width: int, height: int
         ) -> np.ndarray:
    """What a photo with this homography sees of a canvas-sized array (bilinear)."""
    if k1 == 0:
        return cv2.warpPerspective(canvas, H_img_to_canvas, (width, height),
                                   flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REFLECT)
    mx, my = view_maps(H_img_to_canvas, K, k1, width, height)
    return cv2.remap(canvas, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REFLECT)


def vignetting_map(width: int, height: int, strength: float) -> np.ndarray:
    """Relative illumination (1 at the centre, ``1 - strength`` at the corners), HxW float32."""
    ys, xs = np.mgrid[0:height, 0:width].astype(np.float32)
    r2 = ((xs - (width - 1) / 2) ** 2 + (ys - (height - 1) / 2) ** 2) / (((width - 1) / 2) ** 2
                                                                        + ((height - 1) / 2) ** 2)
    return (1.0 - strength * r2 ** 1.5).astype(np.float32)


def auto_exposure(linear_view: np.ndarray, swing_ev: float) -> float:
    """Exposure a phone's meter picks (centre-weighted mean to 18 % grey) with an error of ``swing_ev`` stops."""
    h, w = linear_view.shape[:2]
    lum = linear_view @ np.array([0.2126, 0.7152, 0.0722], dtype=np.float32)
    ys, xs = np.mgrid[0:h, 0:w]
    weight = np.exp(-(((xs - w / 2) / (0.4 * w)) ** 2 + ((ys - h / 2) / (0.4 * h)) ** 2))
    mean = float((lum * weight).sum() / weight.sum())
    return float(np.clip(0.18 / max(mean, 1e-6) * 2.0 ** swing_ev, 0.02, MAX_EXPOSURE))


def develop(linear_view: np.ndarray, exposure: float, wb: np.ndarray, vignette: np.ndarray, noise: float,
            rng: np.random.Generator) -> np.ndarray:
    """Linear radiance seen by the photo -> 8-bit sRGB, through exposure, WB, vignetting and noise."""
    sensor = linear_view * (exposure * np.asarray(wb, dtype=np.float32))[None, None, :] * vignette[..., None]
    if noise > 0:
        gain = max(1.0, exposure / BASE_EXPOSURE)
        # shot noise grows with the signal, read noise is flat; both are amplified by the gain
        var = gain * noise * (4e-4 * np.clip(sensor, 0, 1) + 3e-7)
        sensor = sensor + rng.standard_normal(sensor.shape, dtype=np.float32) * np.sqrt(var).astype(np.float32)
    index = np.clip(sensor * np.float32(65535.0) + np.float32(0.5), 0, 65535).astype(np.uint16)
    return _SRGB_LUT[index]


def undo_camera(rgb: np.ndarray, exposure: float, wb: np.ndarray, vignette: np.ndarray | None = None
                ) -> np.ndarray:
    """Inverse of ``develop`` without the noise: 8-bit sRGB photo -> linear radiance (float32)."""
    from ..images import srgb_to_linear

    lin = srgb_to_linear(np.asarray(rgb, dtype=np.float32) / 255.0)
    scale = exposure * np.asarray(wb, dtype=np.float32)[None, None, :]
    if vignette is not None:
        scale = scale * vignette[..., None]
    return (lin / scale).astype(np.float32)


def _dms(value: float) -> tuple[IFDRational, IFDRational, IFDRational]:
    value = abs(value)
    d = int(value)
    m = int((value - d) * 60)
    s = (value - d - m / 60) * 3600
    return IFDRational(d, 1), IFDRational(m, 1), IFDRational(int(round(s * 10000)), 10000)


def exif_for(local_time: pd.Timestamp, lat: float, lon: float, alt: float, focal_35mm: float) -> Image.Exif:
    """The EXIF a phone writes: local DateTimeOriginal + offset + sub-seconds, GPS, make/model, focal length."""
    ex = Image.Exif()
    ex[ExifTags.Base.Make] = MAKE
    ex[ExifTags.Base.Model] = MODEL
    ex[ExifTags.Base.Orientation] = 1
    ex[ExifTags.Base.Software] = "ptl synth"
    ex[ExifTags.Base.DateTime] = local_time.strftime("%Y:%m:%d %H:%M:%S")
    sub = ex.get_ifd(ExifTags.IFD.Exif)
    sub[ExifTags.Base.DateTimeOriginal] = local_time.strftime("%Y:%m:%d %H:%M:%S")
    offset_min = int(round(local_time.utcoffset().total_seconds() / 60))
    sign = "+" if offset_min >= 0 else "-"
    sub[ExifTags.Base.OffsetTimeOriginal] = f"{sign}{abs(offset_min) // 60:02d}:{abs(offset_min) % 60:02d}"
    sub[ExifTags.Base.SubsecTimeOriginal] = f"{local_time.microsecond // 1000:03d}"
    sub[ExifTags.Base.FocalLength] = IFDRational(int(round(focal_35mm / CROP_FACTOR * 100)), 100)
    sub[ExifTags.Base.FocalLengthIn35mmFilm] = int(round(focal_35mm))
    gps = ex.get_ifd(ExifTags.IFD.GPSInfo)
    gps[ExifTags.GPS.GPSVersionID] = b"\x02\x03\x00\x00"
    gps[ExifTags.GPS.GPSLatitudeRef] = "N" if lat >= 0 else "S"
    gps[ExifTags.GPS.GPSLatitude] = _dms(lat)
    gps[ExifTags.GPS.GPSLongitudeRef] = "E" if lon >= 0 else "W"
    gps[ExifTags.GPS.GPSLongitude] = _dms(lon)
    gps[ExifTags.GPS.GPSAltitudeRef] = b"\x00" if alt >= 0 else b"\x01"
    gps[ExifTags.GPS.GPSAltitude] = IFDRational(int(round(abs(alt) * 100)), 100)
    return ex


def jpeg_bytes(rgb: np.ndarray, exif: Image.Exif, quality: int) -> bytes:
    """Encode an 8-bit RGB array as JPEG with ``exif``."""
    buf = io.BytesIO()
    Image.fromarray(rgb, "RGB").save(buf, "JPEG", quality=quality, exif=exif, subsampling=2)
    return buf.getvalue()
