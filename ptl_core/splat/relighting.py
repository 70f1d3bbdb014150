"""Using a fitted model: relighting (R of one moment x S of another) and label sweeps written as video.

``relight`` combines the reflectance at one label vector with the shading (and white balance) at another.
``day_labels`` / ``year_labels`` build raw label tables for a sunrise-to-sunset day or a year at a fixed local
hour at the project's site (sun from pvlib); ``render_sweep`` renders such a table; ``write_video`` writes
frames (MP4 via imageio-ffmpeg, or GIF) atomically.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
import torch

from ptl_core.images import linear_to_srgb
from ptl_core.project import atomic_write_with
from ptl_core.splat.data import normalise_labels
from ptl_core.splat.model import SplatModel


def relight(model: SplatModel, reflectance_labels, shading_labels, long_side: int | None = None) -> np.ndarray:
    """Reflectance at ``reflectance_labels`` x shading and white balance at ``shading_labels``, (H, W, 3)."""
    with torch.no_grad():
        out = model.render(reflectance_labels, shading_labels, long_side=long_side)
    return out["image"].permute(1, 2, 0).cpu().numpy()


def _t_of(times: pd.DatetimeIndex, t_range: tuple[pd.Timestamp, pd.Timestamp]) -> np.ndarray:
    t0, t1 = t_range
    span = max((t1 - t0).total_seconds(), 1.0)
    return np.asarray((times - t0).total_seconds(), dtype=np.float64) / span


def _sun(times: pd.DatetimeIndex, lat: float, lon: float) -> pd.DataFrame:
    import pvlib

    pos = pvlib.solarposition.get_solarposition(times, lat, lon)
    return pd.DataFrame({"sun_azimuth": pos["azimuth"].to_numpy(),
                         "sun_altitude": pos["apparent_elevation"].to_numpy()})


def day_labels(date: str | pd.Timestamp, lat: float, lon: float, t_range: tuple[pd.Timestamp, pd.Timestamp],
               utc_offset_minutes: float = 0.0, cloud_cover: float = 0.0, frames: int = 48) -> pd.DataFrame:
    """Raw labels from sunrise to sunset of local ``date`` (sun altitude > 0), ``frames`` moments."""
    local0 = pd.Timestamp(date).normalize()
    utc0 = (local0 - pd.Timedelta(minutes=utc_offset_minutes)).tz_localize("UTC")
    fine = pd.date_range(utc0, utc0 + pd.Timedelta(hours=24), periods=24 * 12 + 1)
    sun = _sun(fine, lat, lon)
    up = fine[sun["sun_altitude"].to_numpy() > 0]
    if len(up) == 0:
        raise ValueError(f"the sun does not rise on {local0.date()} at lat {lat}, lon {lon}")
    times = pd.date_range(up[0], up[-1], periods=frames)
    out = _sun(times, lat, lon)
    out.insert(0, "time", times)
    out["t"] = _t_of(times, t_range)
    out["cloud_cover"] = cloud_cover
    return out


def year_labels(year: int, hour: float, lat: float, lon: float, t_range: tuple[pd.Timestamp, pd.Timestamp],
                utc_offset_minutes: float = 0.0, cloud_cover: float = 0.0, frames: int = 52) -> pd.DataFrame:
    """Raw labels at local ``hour`` on ``frames`` days spread over ``year``."""
    days = pd.date_range(f"{year}-01-01", f"{year}-12-31", periods=frames).normalize()
    local = days + pd.Timedelta(hours=hour)
    times = pd.DatetimeIndex(local - pd.Timedelta(minutes=utc_offset_minutes)).tz_localize("UTC")
    out = _sun(times, lat, lon)
    out.insert(0, "time", times)
    out["t"] = _t_of(times, t_range)
    out["cloud_cover"] = cloud_cover
    return out


def render_sweep(model: SplatModel, raw: pd.DataFrame, long_side: int | None = None) -> list[np.ndarray]:
    """sRGB uint8 frames of the model at each row of ``raw`` (mean exposure)."""
    r = normalise_labels(raw, model.reflectance.spec.names)
    s = normalise_labels(raw, model.shading.spec.names)
    frames = []
    for i in range(len(raw)):
        img = relight(model, r[i], s[i], long_side)
        frames.append((linear_to_srgb(img) * 255 + 0.5).astype(np.uint8))
    return frames


def write_video(frames: list[np.ndarray], path: str | Path, fps: int = 12) -> Path:
    """Write frames as MP4/WebM (even sizes) or GIF/WebP by the suffix, atomically.

    The time-lapse's writers (``ptl_core.timelapse``): ffmpeg streaming from imageio-ffmpeg for video, Pillow
    for animations; one writer for every video the package makes.
    """
    from ptl_core.timelapse import IMAGE_SUFFIXES, VIDEO_SUFFIXES, write_animation
    from ptl_core.timelapse import write_video as stream_video

    path = Path(path)
    suffix = path.suffix.lower()
    if not frames:
        raise ValueError(f"{path}: no frames to write")
    if suffix in IMAGE_SUFFIXES:
        return atomic_write_with(path, lambda tmp: write_animation(iter(frames), tmp, fps, progress=False),
                                 suffix=suffix)
    if suffix not in VIDEO_SUFFIXES:
        raise ValueError(f"{path}: write .mp4, .webm, .gif or .webp")
    h, w = frames[0].shape[:2]
    even = (f[: h - h % 2, : w - w % 2] for f in frames)  # yuv420p needs even sizes
    return atomic_write_with(path, lambda tmp: stream_video(even, tmp, (w - w % 2, h - h % 2), fps, total=len(frames),
                                                            progress=False), suffix=suffix)
