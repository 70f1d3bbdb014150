"""The time-lapse: the panoramas in time order as a video or an animated image.

Frames are placed either one per session (``spacing="session"``) or evenly in time (``spacing="even"``), and each
frame is a Gaussian-weighted blend of the panoramas near it in time (the supplement's "linear interpolation with a
Gaussian weight"). Blending happens in linear light and is weighted by each panorama's coverage, so a panorama
that does not reach a corner does not darken it. The width ``smooth`` is either a number of sessions (a float:
the Gaussian runs over the session index, so irregular capture dates still give even smoothing) or a duration
(``"3D"``, ``pd.Timedelta``); ``0`` means no blending (the nearest panorama).

Writers, chosen by the output suffix: ``.mp4`` (H.264, yuv420p) and ``.webm`` (VP9) stream through the ffmpeg
binary shipped with ``imageio-ffmpeg`` (memory stays flat however long the video); ``.gif`` and ``.webp`` are
written with Pillow, which keeps the (paletted) frames in memory, so keep those small. The output is written to a
temporary file and renamed when complete.

A video is encoded in stretches of ``segment_frames`` frames, each kept in the project's ``timelapse_parts/``
under a key of everything that decides its pixels (the frames' times, members and weights, each panorama file's
size and modification time, the size, codec, quality, caption and background), and joined by a stream copy. A
re-run encodes only the stretches whose key changed: after one session is added at the end, the last one.

Only the panoramas inside the current Gaussian window are held in memory, already scaled to the output size.
Selections use ``ptl_core.filters`` (``sample_table`` + ``select_sessions``): ``where`` is the same pandas
expression the widgets produce; ``build_where`` turns the convenience options (sunny, cloud cover, sun altitude,
time-of-day and day-of-year windows, tags) into such an expression.
"""

from __future__ import annotations

import hashlib
import json
import logging
import math
import os
import re
import subprocess
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from .options import require
from .project import Project, ProjectError, as_project, atomic_path, check_output_path
from .stitch import as_linear, linear_to_srgb8, panorama_table, read_panorama

log = logging.getLogger(__name__)

VIDEO_SUFFIXES = {".mp4": "libx264", ".webm": "libvpx-vp9"}
IMAGE_SUFFIXES = {".gif", ".webp"}
MIN_WIDTH = 16  # pixels: below this a video is a smudge (and H.264 needs even sizes of at least 2)
# Cloud cover (percent) at or below which a sample counts as sunny: 2 oktas, "few clouds" in METAR terms.
SUNNY_CLOUD_COVER = 25.0


class TimelapseError(ValueError):
    """The time-lapse cannot be made (no panoramas selected, unknown format, ...); the message says why."""


# ---------------------------------------------------------------------------------------------
# selection

def _window(column: str, lo: float, hi: float) -> str:
    """``lo <= column <= hi``, wrapping around (e.g. 22h to 2h, or December to February) when lo > hi."""
    if lo <= hi:
        return f"({lo!r} <= {column} <= {hi!r})"
    return f"({column} >= {lo!r} or {column} <= {hi!r})"


def build_where(where: str | None = None, sunny: bool = False, max_cloud: float | None = None,
                sun_altitude: tuple[float, float] | None = None, hours: tuple[float, float] | None = None,
                days: tuple[float, float] | None = None, tags: Sequence[str] = (),
                exclude_tags: Sequence[str] = ()) -> str | None:
    """Combine a filter expression and the convenience options into one ``ptl_core.filters`` expression.

    Parameters
    ----------
    where : str, optional
        Any pandas expression over the sample table (``ptl_core.filters.sample_table``).
    sunny : bool
        Sun above the horizon and cloud cover at most ``SUNNY_CLOUD_COVER`` percent.
    max_cloud : float, optional
        Cloud cover below this (percent); unknown cloud cover does not pass.
    sun_altitude : (min, max), optional
        Degrees.
    hours : (start, end), optional
        Local time-of-day window in hours; wraps around midnight when start > end.
    days : (start, end), optional
        Local day-of-year window; wraps around New Year when start > end.
    tags, exclude_tags : list of str
        User tags that must be present / absent.

    Returns
    -------
    str or None
        The expression (None when nothing is asked).
    """
    from .filters import tag_column

    parts = []
    if where and where.strip():
        parts.append(f"({where.strip()})")
    if sunny:
        parts.append(f"(sun_altitude > 0 and cloud_cover <= {SUNNY_CLOUD_COVER!r})")
    if max_cloud is not None:
        parts.append(f"(cloud_cover < {float(max_cloud)!r})")
    if sun_altitude is not None:
        parts.append(f"({float(sun_altitude[0])!r} <= sun_altitude <= {float(sun_altitude[1])!r})")
    if hours is not None:
        parts.append(_window("time_of_day", float(hours[0]), float(hours[1])))
    if days is not None:
        parts.append(_window("day_of_year", float(days[0]), float(days[1])))
    parts += [tag_column(t) for t in tags]
    parts += [f"not {tag_column(t)}" for t in exclude_tags]
    return " and ".join(parts) if parts else None


def select_panoramas(project: Project | str | os.PathLike, where: str | None = None) -> pd.DataFrame:
    """The rows of ``panoramas.parquet`` (time order) of sessions with an image matching ``where``."""
    project = as_project(project)
    panos = panorama_table(project)
    if where is None or not where.strip():
        return panos
    from .filters import sample_table, select_sessions

    sessions = select_sessions(sample_table(project), where)
    return panos[panos["session"].isin(sessions)].reset_index(drop=True)


# ---------------------------------------------------------------------------------------------
# frame plan

@dataclass(frozen=True)
class FramePlan:
    """Which panoramas make each output frame and with what weight.

    ``times[k]`` is the frame's time (UTC); ``members[k]`` the indices (into the time-sorted panorama table) and
    ``weights[k]`` their normalised Gaussian weights.
    """

    times: pd.DatetimeIndex
    members: list[np.ndarray]
    weights: list[np.ndarray]

    def __len__(self) -> int:
        return len(self.members)


def gaussian_weights(u: np.ndarray, u_out: float, sigma: float, cutoff: float = 3.0,
                     max_members: int | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Indices and normalised weights ``exp(-(u - u_out)^2 / (2 sigma^2))`` within ``cutoff`` sigmas.

    With ``sigma == 0`` (or nothing inside the window) the single nearest sample gets weight 1. ``max_members``
    keeps only the heaviest ones (memory bound for very dense captures).
    """
    u = np.asarray(u, dtype=np.float64)
    nearest = int(np.argmin(np.abs(u - u_out)))
    if sigma <= 0:
        return np.array([nearest]), np.array([1.0])
    idx = np.nonzero(np.abs(u - u_out) <= cutoff * sigma)[0]
    if idx.size == 0:
        return np.array([nearest]), np.array([1.0])
    w = np.exp(-0.5 * ((u[idx] - u_out) / sigma) ** 2)
    if max_members is not None and idx.size > max_members:
        keep = np.sort(np.argsort(-w, kind="stable")[:max_members])
        idx, w = idx[keep], w[keep]
    return idx, w / w.sum()


def plan_frames(times: Sequence, spacing: str = "session", n_frames: int | None = None,
                smooth: float | str | pd.Timedelta = 0.0, max_members: int | None = 32) -> FramePlan:
    """Place output frames and their Gaussian weights over panoramas at ``times`` (sorted ascending).

    Parameters
    ----------
    times : sequence of timestamps
        The panoramas' times, ascending.
    spacing : {"session", "even"}
        One frame per panorama, or ``n_frames`` frames evenly spaced from the first to the last time.
    n_frames : int, optional
        For ``"even"`` (default: as many as panoramas).
    smooth : float, str or Timedelta
        Gaussian width: sessions (float) or a duration.
    """
    t = pd.to_datetime(pd.Series(times), utc=True)
    if t.empty:
        raise TimelapseError("no panoramas to make frames from")
    secs = (t - t.iloc[0]).dt.total_seconds().to_numpy()
    if np.any(np.diff(secs) < 0):
        raise TimelapseError("panorama times must be sorted")
    index = np.arange(len(secs), dtype=np.float64)
    if spacing == "session":
        out_secs = secs
    elif spacing == "even":
        n = int(n_frames or len(secs))
        if n < 1:
            raise TimelapseError(f"need at least one frame, got n_frames={n}")
        out_secs = np.linspace(secs[0], secs[-1], n) if n > 1 else secs[:1]
    else:
        raise TimelapseError(f"frame spacing must be 'session' or 'even', not {spacing!r}")
    if isinstance(smooth, (int, float, np.floating)) and not isinstance(smooth, bool):
        u, sigma = index, float(smooth)
        # Map frame times onto the (fractional) session index so smoothing counts sessions, not days.
        u_out = np.interp(out_secs, secs, index) if len(secs) > 1 else np.zeros(len(out_secs))
        if spacing == "session":
            u_out = index
    else:
        try:
            sigma = pd.Timedelta(smooth).total_seconds()
        except ValueError as exc:
            raise TimelapseError(f"smoothing width {smooth!r} is neither a number of sessions nor a duration") from exc
        u, u_out = secs, out_secs
    if sigma < 0:
        raise TimelapseError(f"smoothing width must be >= 0, got {smooth!r}")
    members, weights = [], []
    for uo in u_out:
        i, w = gaussian_weights(u, float(uo), sigma, max_members=max_members)
        members.append(i)
        weights.append(w)
    frame_times = pd.DatetimeIndex(t.iloc[0] + pd.to_timedelta(out_secs, unit="s"))
    return FramePlan(frame_times, members, weights)


# ---------------------------------------------------------------------------------------------
# rendering

@dataclass(frozen=True)
class TimelapseOptions:
    """What the time-lapse looks like.

    Parameters
    ----------
    fps : float
        Frames per second.
    width : int, optional
        Output width in pixels (height follows the canvas aspect); the canvas width by default. Videos get even
        sizes (H.264/VP9 with 4:2:0 need them).
    spacing, n_frames, smooth
        See ``plan_frames``.
    caption : str or None
        ``strftime`` format of a date/time caption (e.g. ``"%Y-%m-%d %H:%M"``), or None for none.
    local_time : bool
        Caption in local time (the primary image's UTC offset) rather than UTC.
    max_members : int
        Most panoramas blended into one frame (bounds memory).
    quality : int
        Video quality 0..10 (imageio-ffmpeg scale), or GIF/WebP quality.
    background : (r, g, b)
        Colour (uint8) where no panorama covers the frame.
    segment_frames : int
        Videos only: frames per separately encoded stretch, reused by a re-run whose frames there are the same
        (module docstring); 0 encodes the whole video in one go and keeps no parts.
    """

    fps: float = 10.0
    width: int | None = None
    spacing: str = "session"
    n_frames: int | None = None
    smooth: float | str = 0.0
    caption: str | None = None
    local_time: bool = True
    max_members: int = 32
    quality: int = 8
    background: tuple[int, int, int] = (0, 0, 0)
    segment_frames: int = 120

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the first option with a bad value."""
        require(isinstance(self.fps, (int, float)) and math.isfinite(self.fps) and self.fps > 0, self, "fps",
                "a positive number of frames per second")
        require(self.width is None or (isinstance(self.width, int) and self.width >= MIN_WIDTH), self, "width",
                f"a frame width of at least {MIN_WIDTH} pixels")
        require(self.spacing in ("session", "even"), self, "spacing", "'session' or 'even'")
        require(self.n_frames is None or self.n_frames >= 1, self, "n_frames", "at least one frame")
        require(isinstance(self.smooth, str) or self.smooth >= 0, self, "smooth",
                "a width >= 0 (sessions) or a duration such as 3D")
        require(0 <= self.quality <= 10, self, "quality", "0..10")
        require(self.max_members >= 1, self, "max_members", "at least 1")
        require(isinstance(self.segment_frames, int) and self.segment_frames >= 0, self, "segment_frames",
                "a count of frames >= 0")


def output_size(canvas_w: int, canvas_h: int, width: int | None, even: bool) -> tuple[int, int]:
    """Frame size for the canvas aspect ratio at ``width``; rounded to even numbers when ``even``."""
    w = int(width or canvas_w)
    h = max(1, round(canvas_h * w / canvas_w))
    if even:
        w, h = max(2, w - w % 2), max(2, h - h % 2)
    return w, h


def draw_caption(frame: np.ndarray, text: str) -> np.ndarray:
    """Draw ``text`` bottom-left in white with a dark outline (readable on any sky); modifies ``frame``."""
    h, w = frame.shape[:2]
    scale = max(0.4, h / 600.0)
    thick = max(1, round(scale * 2))
    (tw, th), base = cv2.getTextSize(text, cv2.FONT_HERSHEY_SIMPLEX, scale, thick)
    org = (max(2, round(0.02 * w)), h - max(2, round(0.03 * h)) - base)
    cv2.putText(frame, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (0, 0, 0), thick + 2, cv2.LINE_AA)
    cv2.putText(frame, text, org, cv2.FONT_HERSHEY_SIMPLEX, scale, (255, 255, 255), thick, cv2.LINE_AA)
    return frame


def caption_times(project: Project, panos: pd.DataFrame) -> pd.Series:
    """Per panorama, the UTC offset in minutes of its primary image (0 where unknown)."""
    offsets = pd.Series(0.0, index=panos.index)
    if project.has("catalog"):
        cat = project.read("catalog")
        if "utc_offset" in cat.columns:
            prim = cat[cat["is_primary"]] if "is_primary" in cat.columns else cat
            by_session = prim.groupby("session")["utc_offset"].first()
            offsets = panos["session"].map(by_session).astype(float).fillna(0.0)
    return offsets


def over_background_table(background: Sequence[int]) -> np.ndarray:
    """``table[c, a, v]``: 8-bit sRGB value ``v`` with coverage ``a / 255`` over the background's channel ``c``,
    composited in linear light (uint8, shape (3, 256, 256)). A frame of one panorama is then three look-ups."""
    from .images import srgb_to_linear

    bg_lin = srgb_to_linear(np.asarray(background, np.float32) / 255.0)
    a = (np.arange(256, dtype=np.float32) / 255.0)[:, None]
    lin = as_linear(np.arange(256, dtype=np.uint8))[None, :]
    return np.stack([linear_to_srgb8(lin * a + bg_lin[c] * (1 - a)) for c in range(3)])


def render_frames(project: Project | str | os.PathLike, panos: pd.DataFrame, plan: FramePlan,
                  size: tuple[int, int], options: TimelapseOptions | None = None, frames: range | None = None,
                  offsets: pd.Series | None = None) -> Iterator[np.ndarray]:
    """Yield uint8 RGB frames of ``size`` (width, height), streaming panoramas through a small cache.

    ``frames``: only these frame indices of ``plan`` (all by default); ``offsets``: the captions' local-time
    offsets per panorama, when the caller has them already (:func:`caption_times`).
    """
    project = as_project(project)
    options = options or TimelapseOptions()
    if offsets is None and options.caption and options.local_time:
        offsets = caption_times(project, panos)
    cache: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    bg = np.asarray(options.background, np.float32) / 255.0
    from .images import srgb_to_linear
    bg_lin = srgb_to_linear(bg)
    over = over_background_table(options.background).reshape(3, -1)
    for k in range(len(plan)) if frames is None else frames:
        members, weights = plan.members[k], plan.weights[k]
        for i in [i for i in cache if i not in set(members.tolist())]:
            del cache[i]  # frames move forward in time: what left the window is not needed again
        for i in members.tolist():
            if i not in cache:
                rgb, alpha = read_panorama(project, panos.iloc[i])
                cache[i] = (cv2.resize(rgb, size, interpolation=cv2.INTER_AREA),
                            cv2.resize(alpha, size, interpolation=cv2.INTER_AREA))
        if len(members) == 1 and float(weights[0]) == 1.0:
            # one panorama at full weight (the default, unsmoothed): the blend below reduces to compositing
            # over the background, which the table does in 8 bits (frames measured 3x faster at 1536x1152)
            rgb, alpha = cache[int(members[0])]
            at = alpha.astype(np.intp) * 256
            frame = np.empty_like(rgb)
            for c in range(3):
                frame[..., c] = over[c][at + rgb[..., c]]
        else:
            num = np.zeros((size[1], size[0], 3), np.float32)
            den = np.zeros((size[1], size[0]), np.float32)
            for i, w in zip(members.tolist(), weights.tolist(), strict=True):
                rgb, alpha = cache[i]
                wa = np.float32(w) * (alpha.astype(np.float32) / 255.0)
                num += as_linear(rgb) * wa[..., None]
                den += wa
            cov = np.clip(den, 0, 1)[..., None]
            colour = np.where(den[..., None] > 1e-6, num / np.maximum(den, 1e-6)[..., None], 0.0)
            # Partially covered pixels fade to the background instead of showing interpolation fringes.
            colour = colour * cov + bg_lin * (1 - cov)
            frame = linear_to_srgb8(colour)
        if options.caption:
            t = plan.times[k]
            if offsets is not None and options.local_time:
                near = members[int(np.argmax(weights))]
                t = t + pd.Timedelta(minutes=float(offsets.iloc[near]))
                text = t.tz_localize(None).strftime(options.caption)
            else:
                text = t.strftime(options.caption)
            frame = draw_caption(np.ascontiguousarray(frame), text)
        yield frame


# ---------------------------------------------------------------------------------------------
# writers

def count_video_frames(path: Path) -> int:
    """Frames in the video file ``path`` (0 when ffmpeg cannot read it), by a stream copy to nowhere: no decoding
    (imageio-ffmpeg's ``count_frames_and_secs`` decodes every frame: 10.6 s for a 714-frame 1536x1152 video)."""
    import imageio_ffmpeg

    cmd = [imageio_ffmpeg.get_ffmpeg_exe(), "-nostdin", "-i", str(path), "-map", "0:v:0", "-c", "copy", "-f", "null",
           "-"]
    r = subprocess.run(cmd, capture_output=True, text=True, errors="replace")
    counts = re.findall(r"frame=\s*(\d+)", r.stderr)
    return int(counts[-1]) if r.returncode == 0 and counts else 0


def write_video(frames: Iterator[np.ndarray], path: Path, size: tuple[int, int], fps: float, quality: int = 8,
                total: int | None = None, progress: bool = True) -> int:
    """Stream frames into an MP4 (H.264) or WebM (VP9) file with the ffmpeg of imageio-ffmpeg; returns the count."""
    import imageio_ffmpeg
    from tqdm.auto import tqdm

    codec = VIDEO_SUFFIXES[path.suffix.lower()]
    # x264's veryfast preset: measured 3.7x faster than its default at 1536x1152 (crf 10), 2 % larger, 43.2 dB
    # against the frames instead of 43.6; encoding was most of the time-lapse stage
    params = ["-movflags", "+faststart", "-preset", "veryfast"] if codec == "libx264" else ["-row-mt", "1"]
    # ffmpeg's own messages only with --debug: what goes wrong is said once, below, naming the file
    level = "error" if log.isEnabledFor(logging.DEBUG) else "fatal"
    writer = imageio_ffmpeg.write_frames(str(path), size, fps=fps, codec=codec, quality=quality,
                                         pix_fmt_in="rgb24", pix_fmt_out="yuv420p", macro_block_size=1,
                                         output_params=params, ffmpeg_log_level=level)
    writer.send(None)  # start ffmpeg
    n = 0
    try:
        for frame in tqdm(frames, total=total, desc="time-lapse", unit="frame", disable=not progress):
            try:
                writer.send(np.ascontiguousarray(frame))
            except OSError as exc:  # imageio-ffmpeg's message holds ffmpeg's whole command line
                raise TimelapseError(f"ffmpeg stopped after {n} frames ({str(exc).splitlines()[0]})") from exc
            n += 1
    finally:
        writer.close()
    # imageio-ffmpeg does not look at ffmpeg's exit status: a video whose trailer could not be written (a full
    # disk) would pass as finished. Count what the file holds.
    readable = count_video_frames(path)
    if readable != n:
        raise TimelapseError(f"ffmpeg could not finish the video ({readable} of {n} frames readable)")
    return n


def write_animation(frames: Iterator[np.ndarray], path: Path, fps: float, quality: int = 8,
                    total: int | None = None, progress: bool = True) -> int:
    """Write an animated GIF or WebP with Pillow (frames are held in memory); returns the count."""
    from PIL import Image
    from tqdm.auto import tqdm

    ims = [Image.fromarray(f) for f in tqdm(frames, total=total, desc="time-lapse", unit="frame",
                                            disable=not progress)]
    if not ims:
        raise TimelapseError("no frames to write")
    duration = max(10, round(1000.0 / fps))  # ms; GIF has 10 ms resolution
    fmt = "GIF" if path.suffix.lower() == ".gif" else "WEBP"
    extra = {"optimize": False} if fmt == "GIF" else {"quality": int(np.clip(quality * 10, 1, 100)), "method": 4}
    ims[0].save(path, format=fmt, save_all=True, append_images=ims[1:], duration=duration, loop=0, **extra)
    return len(ims)


def segment_keys(project: Project, panos: pd.DataFrame, plan: FramePlan, size: tuple[int, int],
                 options: TimelapseOptions, suffix: str, offsets: pd.Series | None) -> list[tuple[range, str]]:
    """Per stretch of ``options.segment_frames`` frames: its frame indices and the key of all that decides its
    pixels and encoding (module docstring). A panorama file counts by its size and modification time: the
    stitcher replaces a file only when it writes a new panorama."""
    head = json.dumps({"v": 1, "size": list(size), "fps": float(options.fps), "quality": int(options.quality),
                       "suffix": suffix, "caption": options.caption, "local_time": bool(options.local_time),
                       "background": [int(c) for c in options.background]})
    stamps: dict[int, str] = {}

    def stamp(i: int) -> str:
        if i not in stamps:
            row = panos.iloc[i]
            parts = []
            for key in ("file", "alpha_file"):
                st = (project.root / row[key]).stat()
                parts.append(f"{row[key]}|{st.st_size}|{st.st_mtime_ns}")
            if offsets is not None:
                parts.append(repr(float(offsets.iloc[i])))
            stamps[i] = "|".join(parts)
        return stamps[i]

    out = []
    step = options.segment_frames
    for a in range(0, len(plan), step):
        frames = range(a, min(len(plan), a + step))
        h = hashlib.sha1(head.encode())
        for k in frames:
            h.update(str(plan.times[k]).encode())
            for i, w in zip(plan.members[k].tolist(), plan.weights[k].tolist(), strict=True):
                h.update(f";{stamp(int(i))}|{float(w)!r}".encode())
        out.append((frames, h.hexdigest()[:24]))
    return out


def concat_videos(parts: Sequence[Path], out: Path) -> None:
    """Join videos encoded with the same settings into ``out`` by a stream copy (ffmpeg's concat demuxer)."""
    import imageio_ffmpeg

    listing = out.with_name(out.name + ".parts.txt")
    # the concat demuxer's quoting: a quote inside a quoted path is written as '\''
    quoted = (p.resolve().as_posix().replace("'", "'\\''") for p in parts)
    listing.write_text("".join(f"file '{q}'\n" for q in quoted))
    params = ["-movflags", "+faststart"] if out.suffix.lower() == ".mp4" else []
    cmd = [imageio_ffmpeg.get_ffmpeg_exe(), "-y", "-v", "error", "-f", "concat", "-safe", "0", "-i", str(listing),
           "-c", "copy", *params, "-f", out.suffix.lower().lstrip("."), str(out)]
    try:
        r = subprocess.run(cmd, capture_output=True, text=True)
    finally:
        listing.unlink(missing_ok=True)
    if r.returncode != 0:
        last = (r.stderr.strip().splitlines() or ["no message"])[-1]
        raise TimelapseError(f"ffmpeg could not join the {len(parts)} encoded parts ({last})")


def parts_folder(project: Project, out: str | os.PathLike) -> Path:
    """Where the encoded parts of the video ``out`` are kept: one folder per output file, so two videos of one
    project (all sessions, sunny ones only) keep their own."""
    return project.timelapse_parts_dir / hashlib.sha1(str(Path(out).resolve()).encode()).hexdigest()[:12]


def write_segmented_video(project: Project, panos: pd.DataFrame, plan: FramePlan, size: tuple[int, int],
                          options: TimelapseOptions, out: Path, tmp: Path, progress: bool = True) -> tuple[int, int]:
    """Encode the stretches of the video that no earlier run left in ``timelapse_parts/``, join all of them into
    ``tmp``, and drop the parts of this output that it no longer uses; returns (frames, frames encoded now)."""
    from tqdm.auto import tqdm

    suffix = out.suffix.lower()
    offsets = caption_times(project, panos) if options.caption and options.local_time else None
    keys = segment_keys(project, panos, plan, size, options, suffix, offsets)
    folder = parts_folder(project, out)
    folder.mkdir(parents=True, exist_ok=True)
    todo = [(frames, key) for frames, key in keys if not (folder / f"{key}{suffix}").exists()]
    encoded = 0
    with tqdm(total=sum(len(f) for f, _ in todo), desc="time-lapse", unit="frame", disable=not progress) as bar:
        for frames, key in todo:
            with atomic_path(folder / f"{key}{suffix}", suffix=suffix) as part:
                write_video(render_frames(project, panos, plan, size, options, frames, offsets), part, size,
                            options.fps, options.quality, len(frames), progress=False)
            encoded += len(frames)
            bar.update(len(frames))
    parts = [folder / f"{key}{suffix}" for _, key in keys]
    concat_videos(parts, tmp)
    readable = count_video_frames(tmp)
    if readable != len(plan):
        raise TimelapseError(f"the joined video holds {readable} of {len(plan)} frames")
    keep = {p.name for p in parts}
    for old in folder.iterdir():
        if old.name not in keep and not old.name.startswith("."):
            old.unlink(missing_ok=True)
    return len(plan), encoded


@dataclass
class TimelapseReport:
    path: Path
    frames: int
    panoramas: int
    size: tuple[int, int]
    sessions: list[int]
    encoded: int | None = None  # frames rendered and encoded by this run (None: all of them)

    def summary(self) -> str:
        text = (f"wrote {self.path}: {self.frames} frames at {self.size[0]}x{self.size[1]} from "
                f"{self.panoramas} panorama(s)")
        if self.encoded is not None and self.encoded < self.frames:
            text += f"; {self.encoded} encoded now, {self.frames - self.encoded} reused from an earlier run"
        return text


def make_timelapse(project: Project | str | os.PathLike, out: str | os.PathLike,
                   options: TimelapseOptions | None = None, where: str | None = None,
                   progress: bool = True) -> TimelapseReport:
    """Write the time-lapse of the panoramas selected by ``where`` to ``out`` (.mp4, .webm, .gif or .webp).

    Raises
    ------
    TimelapseError
        Unknown output format or nothing selected.
    ProjectError
        No panoramas yet, or a panorama file is missing.
    """
    project = as_project(project)
    options = options or TimelapseOptions()
    options.validate()
    out = Path(out).expanduser()
    suffix = out.suffix.lower()
    if suffix not in VIDEO_SUFFIXES and suffix not in IMAGE_SUFFIXES:
        raise TimelapseError(f"{out}: unknown time-lapse format {suffix or '(none)'}; use .mp4, .webm, .gif or .webp")
    check_output_path(out)
    panos = select_panoramas(project, where)
    if panos.empty:
        raise TimelapseError("no panorama matches the selection" + (f" {where!r}" if where else ""))
    missing = [f for f in panos["file"] if not (project.root / f).exists()]
    if missing:
        raise ProjectError(f"{project.root / missing[0]}: panorama file missing ({len(missing)} in all); "
                           "run `ptl stitch` again")
    plan = plan_frames(panos["time"], options.spacing, options.n_frames, options.smooth, options.max_members)
    cw, ch = int(panos["width"].iloc[0]), int(panos["height"].iloc[0])
    size = output_size(cw, ch, options.width, even=suffix in VIDEO_SUFFIXES)
    encoded = None
    try:
        with atomic_path(out, suffix=suffix) as tmp:
            if suffix in VIDEO_SUFFIXES and options.segment_frames:
                n, encoded = write_segmented_video(project, panos, plan, size, options, out, tmp, progress)
            elif suffix in VIDEO_SUFFIXES:
                n = write_video(render_frames(project, panos, plan, size, options), tmp, size, options.fps,
                                options.quality, len(plan), progress)
            else:
                n = write_animation(render_frames(project, panos, plan, size, options), tmp, options.fps,
                                    options.quality, len(plan), progress)
    except TimelapseError as exc:
        raise TimelapseError(f"{out}: {exc}") from exc
    return TimelapseReport(out, n, len(panos), size, [int(s) for s in panos["session"]], encoded)
