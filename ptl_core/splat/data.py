"""Training sets for time splatting: panoramas + alpha masks + label vectors.

A ``TrainingSet`` holds images in linear light on one canvas (all the same size), their coverage masks
(uncovered pixels are never fitted) and two normalised label vectors per image:

================  ============================================  =========================
label             normalised as                                  used by
================  ============================================  =========================
``t``             as in labels.parquet (0..1 over the project)  reflectance and shading
``sun_azimuth``   degrees / 360, periodic (period 1)             shading
``sun_altitude``  degrees / 90                                   shading
``cloud_cover``   percent / 100                                  shading
================  ============================================  =========================

Sources: ``load_project`` (``panoramas.parquet`` + ``panoramas/`` + ``labels.parquet`` of a project, one
sample per stitched session) and ``moving_shadow_scene`` (a small synthetic scene with exact reflectance and
shading, for tests and benchmarks).
"""

from __future__ import annotations

import logging
from collections.abc import Sequence
from dataclasses import dataclass, field

import cv2
import numpy as np
import pandas as pd

from ptl_core.images import ImageReadError, read_image, srgb_to_linear
from ptl_core.project import Project, ProjectError, as_project
from ptl_core.splat._constants import LABEL_NORMALISATION, REFLECTANCE_LABELS, SHADING_LABELS
from ptl_core.splat.spec import LabelSpec
from ptl_core.threaded import cpu_threads, in_order

log = logging.getLogger(__name__)



class SplatDataError(ValueError):
    """The inputs cannot make a training set (too few images, labels missing, NaNs)."""


def label_spec(names: Sequence[str]) -> LabelSpec:
    """The ``LabelSpec`` of a list of label names."""
    unknown = [n for n in names if n not in LABEL_NORMALISATION]
    if unknown:
        raise SplatDataError(f"unknown label(s) {unknown}; known: {sorted(LABEL_NORMALISATION)}")
    return LabelSpec(tuple(names), tuple(LABEL_NORMALISATION[n][1] for n in names))


def check_reflectance_labels(wanted: Sequence[str]) -> tuple[str, ...]:
    """``wanted`` as a tuple if it can be reflectance's labels (known names, ``t`` first: the priors act
    along it); else ``SplatDataError`` naming the problem."""
    wanted = tuple(wanted)
    if not wanted or wanted[0] != "t":
        raise SplatDataError(f"reflectance labels must start with 't' (got {list(wanted)})")
    label_spec(wanted)  # unknown names are an error naming them
    return wanted


def normalise_labels(raw: pd.DataFrame | dict, names: Sequence[str]) -> np.ndarray:
    """Raw label columns (degrees, percent, ...) to the model's normalised vectors, (M, k) float32."""
    if isinstance(raw, dict):
        raw = pd.DataFrame([raw])
    missing = [n for n in names if n not in raw]
    if missing:
        raise SplatDataError(f"labels missing: {missing}")
    cols = []
    for n in names:
        div, periodic = LABEL_NORMALISATION[n]
        v = raw[n].to_numpy(dtype=np.float64) / div
        cols.append(np.mod(v, 1.0) if periodic else v)
    return np.stack(cols, axis=1).astype(np.float32)


@dataclass
class TrainingSet:
    """Images on one canvas with masks and labels. See the module docstring."""

    images: np.ndarray  # (M, H, W, 3) float32 linear
    masks: np.ndarray  # (M, H, W) bool, True where the canvas is covered
    labels: pd.DataFrame  # one row per image: session + raw label columns
    reflectance_names: tuple[str, ...] = REFLECTANCE_LABELS
    shading_names: tuple[str, ...] = SHADING_LABELS
    canvas_size: tuple[int, int] | None = None  # (H0, W0) the model's coordinate frame; images' size if None
    skipped: list[str] = field(default_factory=list)

    def __post_init__(self):
        if self.canvas_size is None:
            self.canvas_size = tuple(self.images.shape[1:3])

    def __len__(self) -> int:
        return self.images.shape[0]

    @property
    def sessions(self) -> np.ndarray:
        return self.labels["session"].to_numpy(dtype=np.int64)

    @property
    def reflectance_labels(self) -> np.ndarray:
        return normalise_labels(self.labels, self.reflectance_names)

    @property
    def shading_labels(self) -> np.ndarray:
        return normalise_labels(self.labels, self.shading_names)

    @property
    def capture_days(self) -> np.ndarray | None:
        """Days since the first capture (the ``days`` column), or None where capture times are unknown."""
        if "days" not in self.labels:
            return None
        days = self.labels["days"].to_numpy(dtype=np.float64)
        return days if np.isfinite(days).all() else None

    def subset(self, index: np.ndarray) -> TrainingSet:
        index = np.asarray(index)
        return TrainingSet(self.images[index], self.masks[index], self.labels.iloc[index].reset_index(drop=True),
                           self.reflectance_names, self.shading_names, self.canvas_size, list(self.skipped))

    def split(self, holdout: Sequence[int]) -> tuple[TrainingSet, TrainingSet]:
        """(training, held-out) by session number; unknown sessions are an error naming them."""
        holdout = [int(s) for s in holdout]
        unknown = sorted(set(holdout) - set(self.sessions.tolist()))
        if unknown:
            raise SplatDataError(f"--holdout sessions {unknown} are not in the training set "
                                 f"(sessions present: {self.sessions.min()}..{self.sessions.max()})")
        held = np.isin(self.sessions, holdout)
        return self.subset(np.nonzero(~held)[0]), self.subset(np.nonzero(held)[0])


def _check_labels(labels: pd.DataFrame, shading_names: Sequence[str], source: str) -> tuple[pd.DataFrame, tuple]:
    """Drop label dims that are missing everywhere, fill partial gaps with the median; say what happened."""
    labels = labels.copy()
    names, notes = [], []
    if "t" not in labels or labels["t"].isna().all():
        raise SplatDataError(f"{source}: capture time 't' missing; run `ptl labels` first")
    if labels["t"].isna().any():
        raise SplatDataError(f"{source}: 't' is NaN for sessions {labels.loc[labels['t'].isna(), 'session'].tolist()}")
    for n in shading_names:
        if n not in labels or labels[n].isna().all():
            why = "no GPS" if n.startswith("sun_") else "no weather" if n == "cloud_cover" else "missing"
            notes.append(f"{source}: label {n} unavailable ({why}); shading is conditioned without it")
            continue
        bad = labels[n].isna()
        if bad.any():
            fill = float(labels[n].median())
            notes.append(f"{source}: label {n} is NaN for sessions {labels.loc[bad, 'session'].tolist()}; "
                         f"using the median {fill:.3g}")
            labels.loc[bad, n] = fill
        names.append(n)
    for note in notes:
        log.warning(note)
    return labels, tuple(names), notes


def evenly_spaced(n: int, most: int) -> np.ndarray:
    """Positions ``0..n-1``, or ``most`` of them spread evenly (first and last included) when ``n`` is larger:
    how a long project bounds work that would otherwise run over every capture."""
    if n <= most:
        return np.arange(n)
    return np.unique(np.linspace(0, n - 1, most).round().astype(int))


def median_brightness(images: np.ndarray, masks: np.ndarray) -> np.ndarray:
    """Per capture, the median over covered pixels of the channel mean (1 where nothing is covered)."""
    out = [np.median(im.mean(-1)[mk]) if mk.any() else 1.0 for im, mk in zip(images, masks, strict=True)]
    return np.maximum(np.asarray(out, dtype=np.float32), 1e-6)


def daylight_at_night(data: TrainingSet, below: float = -6.0, ratio: float = 0.4) -> list[int]:
    """Sessions whose capture time puts the sun below ``below`` degrees (night, past civil twilight) but
    whose median brightness is at least ``ratio`` times the median of the captures with the sun above 10
    degrees: daylight under a wrong time stamp (a camera clock in another zone, a webcam archive's times).
    Night photos are far darker than that, street lights and all. Empty where there is no sun label or no
    daytime capture to compare with."""
    if "sun_altitude" not in data.labels:
        return []
    alt = data.labels["sun_altitude"].to_numpy(dtype=np.float64)
    day = alt > 10
    if not day.any():
        return []
    bright = np.where(data.masks.any(axis=(1, 2)), median_brightness(data.images, data.masks), 0.0)
    reference = float(np.median(bright[day]))
    lit = (alt < below) & (bright >= ratio * reference)
    return sorted(int(s) for s in data.labels["session"].to_numpy()[lit])


def estimated_cloud_cover(images: np.ndarray, masks: np.ndarray) -> np.ndarray:
    """An overcast index per capture, in percent: 100 for the flattest capture, 0 for the most contrasted.

    Direct sun casts shadows and overcast light does not, so the spread of log luminance over the covered
    pixels orders captures from clear to overcast; the index is that order's rank, spread over 0..100 (only
    the order is trusted, not the spread's scale, which the scene's own contrast sets). It starts the latent
    cloud cover of time splatting (``ModelOptions.latent_cloud_cover``) where no weather was recorded.
    """
    spread = np.array([float(np.log(np.maximum(im.mean(-1), 1e-4))[m].std()) if m.any() else 0.0
                       for im, m in zip(images, masks, strict=True)])
    if len(spread) < 2:
        return np.full(len(spread), 50.0)
    rank = spread.argsort(kind="stable").argsort(kind="stable") / (len(spread) - 1)
    return 100.0 * (1.0 - rank)


def with_estimated_cloud_cover(data: TrainingSet) -> TrainingSet:
    """``data`` with ``cloud_cover`` from ``estimated_cloud_cover`` as its last shading label (replacing a
    column that holds no values)."""
    labels = data.labels.copy()
    labels["cloud_cover"] = estimated_cloud_cover(data.images, data.masks)
    names = tuple(n for n in data.shading_names if n != "cloud_cover") + ("cloud_cover",)
    return TrainingSet(data.images, data.masks, labels, data.reflectance_names, names, data.canvas_size,
                       list(data.skipped))


def session_labels(labels: pd.DataFrame) -> pd.DataFrame:
    """One label row per session: medians, circular mean for the azimuth."""
    by = labels.groupby("session", sort=True)
    out = pd.DataFrame({"session": np.asarray(list(by.groups), dtype=np.int64)})
    for col in ("t", "sun_altitude", "cloud_cover", "day_of_year", "time_of_day"):
        if col in labels:
            out[col] = by[col].median().to_numpy(np.float64)  # NaN where a session has none
    if "sun_azimuth" in labels:
        az = np.deg2rad(labels["sun_azimuth"].to_numpy(np.float64))
        sc = pd.DataFrame({"s": np.sin(az), "c": np.cos(az)}).groupby(labels["session"].to_numpy(), sort=True).mean()
        out["sun_azimuth"] = np.rad2deg(np.arctan2(sc["s"].to_numpy(), sc["c"].to_numpy())) % 360.0
    return out


def session_days(catalog: pd.DataFrame) -> dict[int, float]:
    """Per session, the median capture time in days since the catalog's first capture (sessions without a
    time are left out)."""
    if "time" not in catalog or "session" not in catalog:
        return {}
    time = pd.to_datetime(catalog["time"], utc=True)
    ok = time.notna().to_numpy()
    if not ok.any():
        return {}
    days = (time[ok] - time[ok].min()) / pd.Timedelta(days=1)
    return {int(k): float(v) for k, v in days.groupby(catalog["session"][ok].to_numpy()).median().items()}


def resize_to(image: np.ndarray, long_side: int | None, interpolation=cv2.INTER_AREA) -> np.ndarray:
    if long_side is None or max(image.shape[:2]) == long_side:
        return image
    h, w = image.shape[:2]
    s = long_side / max(h, w)
    return cv2.resize(image, (max(1, round(w * s)), max(1, round(h * s))), interpolation=interpolation)


def load_project(project: Project | str, long_side: int | None = 256, min_images: int = 3) -> TrainingSet:
    """The training set of a project: every stitched session's panorama, its alpha mask and labels.

    Unreadable panoramas are skipped with a message naming the file (see ``TrainingSet.skipped``).
    """
    project = as_project(project)
    pano = project.read("panoramas").sort_values("session")
    if not project.has("labels"):
        raise ProjectError(f"{project.path('labels')}: table not found; run `ptl labels` first")
    labels = session_labels(project.read("labels"))
    row_of = {int(s): i for i, s in enumerate(labels["session"])}

    def read(rec) -> tuple[np.ndarray, np.ndarray, tuple[int, int]] | str:
        """One panorama at training size (linear light), its mask and its size, or why it is skipped."""
        path = project.root / rec.file
        alpha_path = project.root / rec.alpha_file if isinstance(rec.alpha_file, str) and rec.alpha_file else None
        # OpenCV decodes the panoramas (written by `ptl stitch`, no orientation tag) to read_image's pixels, 1.7x
        # faster; it gives None for a file missing, not an image or cut anywhere (measured, OpenCV 5.1)
        rgb = cv2.imread(str(path), cv2.IMREAD_COLOR)
        alpha = cv2.imread(str(alpha_path), cv2.IMREAD_GRAYSCALE) if alpha_path is not None else None
        if rgb is None or (alpha_path is not None and alpha is None):
            try:  # the reader that names the problem (missing, truncated, not an image)
                rgb = read_image(path)
                alpha = read_image(alpha_path)[..., 0] if alpha_path is not None else None
            except ImageReadError as exc:
                return f"{exc}; skipped"
        else:
            rgb = cv2.cvtColor(rgb, cv2.COLOR_BGR2RGB)
        alpha = alpha > 127 if alpha is not None else np.ones(rgb.shape[:2], bool)
        if alpha.shape != rgb.shape[:2]:
            return f"{alpha_path}: size {alpha.shape[1]}x{alpha.shape[0]} differs from {path}'s; skipped"
        img = srgb_to_linear(resize_to(rgb, long_side).astype(np.float32) / 255.0)
        m = resize_to(alpha.astype(np.uint8) * 255, long_side, cv2.INTER_NEAREST) > 127
        return img, m, rgb.shape[:2]

    skipped = []
    todo = []
    for rec in pano.itertuples(index=False):
        if int(rec.session) in row_of:
            todo.append(rec)
        else:
            skipped.append(f"{project.root / rec.file}: session {rec.session} has no labels; skipped")
    images, masks, rows = [], [], []
    canvas = None  # the first readable panorama's size
    # a few panoramas at once: decoding and resizing release the GIL (2 threads: 1.9x on 2 cores)
    for rec, got in zip(todo, in_order(read, todo, cpu_threads(4)), strict=True):
        if isinstance(got, str):
            skipped.append(got)
            continue
        img, m, size = got
        if canvas is None:
            canvas = size
        if size != canvas:
            skipped.append(f"{project.root / rec.file}: size {size[1]}x{size[0]} differs from the canvas "
                           f"{canvas[1]}x{canvas[0]}; skipped")
            continue
        images.append(img)
        masks.append(m)
        rows.append(row_of[int(rec.session)])
    for s in skipped:
        log.warning(s)
    if len(images) < min_images:
        raise SplatDataError(f"{project.path('panoramas')}: {len(images)} usable panoramas; time splatting "
                             f"needs at least {min_images}" + (f" ({len(skipped)} skipped)" if skipped else ""))
    table = labels.iloc[rows].reset_index(drop=True)
    days = session_days(project.read("catalog")) if project.has("catalog") else {}
    table["days"] = table["session"].map(days).astype(float)  # NaN where unknown: no capture_days
    table, shading_names, notes = _check_labels(table, SHADING_LABELS, str(project.path("labels")))
    data = TrainingSet(np.stack(images), np.stack(masks), table, REFLECTANCE_LABELS, shading_names,
                       canvas_size=canvas, skipped=skipped + notes)
    lit = daylight_at_night(data)
    if lit:
        note = (f"{project.path('labels')}: sessions {lit} look like daylight but their capture times put the "
                "sun more than 6 degrees below the horizon; their times (or time zone) are probably wrong, and "
                "so are their sun labels")
        log.warning(note)
        data.skipped.append(note)
    if not np.isfinite(data.images).all():
        raise SplatDataError(f"{project.path('panoramas')}: NaN or infinite pixel values")
    return data


# -- a small synthetic scene with exact intrinsic images ---------------------------------------------------------

@dataclass
class ShadowScene:
    """A flat textured ground with a block and a pole casting sun-dependent shadows; one object appears at
    t = 0.5 (a reflectance change). ``render`` gives the exact image, reflectance and shading."""

    height: int = 48
    width: int = 64
    seed: int = 0

    def __post_init__(self):
        rng = np.random.default_rng(self.seed)
        h, w = self.height, self.width
        yy, xx = np.mgrid[0:h, 0:w].astype(np.float32)
        base = np.zeros((h, w, 3), np.float32)
        for _ in range(6):  # smooth colour blobs
            cx, cy, s = rng.uniform(0, w), rng.uniform(0, h), rng.uniform(0.15, 0.35) * w
            base += rng.uniform(0.05, 0.25, 3) * np.exp(-((xx - cx) ** 2 + (yy - cy) ** 2) / (2 * s * s))[..., None]
        stripes = 0.08 * (np.sin(xx / w * 2 * np.pi * 3 + yy / h * 2) > 0)
        self.reflectance_before = np.clip(0.25 + base + stripes[..., None], 0.05, 0.95).astype(np.float32)
        after = self.reflectance_before.copy()
        box = (xx > 0.65 * w) & (xx < 0.85 * w) & (yy > 0.15 * h) & (yy < 0.35 * h)
        after[box] = (0.8, 0.2, 0.15)
        self.reflectance_after = after
        self.block = (0.3 * w, 0.45 * w, 0.45 * h, 0.6 * h)  # x0, x1, y0, y1; height in px:
        self.block_height = 0.12 * w
        self._xx, self._yy = xx, yy

    def shadow(self, sun_azimuth: float, sun_altitude: float) -> np.ndarray:
        """1 inside the block's cast shadow (and the block's own footprint), else 0."""
        alt = np.deg2rad(max(sun_altitude, 3.0))
        az = np.deg2rad(sun_azimuth)
        length = self.block_height / np.tan(alt)
        # Shadow points away from the sun; image x = east, image y = south.
        vx, vy = -np.sin(az) * length, np.cos(az) * length
        x0, x1, y0, y1 = self.block
        out = np.zeros((self.height, self.width), np.float32)
        for s in np.linspace(0.0, 1.0, 24):
            out = np.maximum(out, ((self._xx - s * vx >= x0) & (self._xx - s * vx <= x1)
                                   & (self._yy - s * vy >= y0) & (self._yy - s * vy <= y1)).astype(np.float32))
        return cv2.GaussianBlur(out, (0, 0), 0.7)

    def render(self, t: float, sun_azimuth: float, sun_altitude: float, cloud_cover: float):
        """(image, reflectance, shading) in linear light; shading is one channel (H, W)."""
        refl = self.reflectance_after if t >= 0.5 else self.reflectance_before
        direct = np.clip(np.sin(np.deg2rad(max(sun_altitude, 0.0))), 0, 1) * (1.0 - cloud_cover / 100.0)
        shading = 0.35 + 0.9 * direct * (1.0 - self.shadow(sun_azimuth, sun_altitude))
        return refl * shading[..., None], refl, shading.astype(np.float32)


def random_labels(n: int, seed: int = 0) -> pd.DataFrame:
    """``n`` capture moments over a year: daytime, the sun's path of a mid-latitude site, random clouds."""
    rng = np.random.default_rng(seed)
    t = np.sort(rng.uniform(0, 1, n))
    hour = rng.uniform(8.0, 17.0, n)
    season = np.cos(2 * np.pi * (t - 0.47))  # 1 at midsummer
    noon_alt = 42 + 23 * season
    alt = np.maximum(4.0, noon_alt * np.sin(np.pi * (hour - 5.5 + 1.5 * season) / (13 + 3 * season)))
    az = 180.0 + (hour - 12.5) * (15.0 + 2.0 * season)
    cloud = 100 * rng.beta(0.6, 1.2, n)
    return pd.DataFrame({"session": np.arange(n), "t": t, "sun_azimuth": az % 360, "sun_altitude": alt,
                         "cloud_cover": cloud, "time_of_day": hour})


def moving_shadow_scene(n_images: int = 24, height: int = 48, width: int = 64, seed: int = 0,
                        noise: float = 0.01, exposure_ev: float = 0.15, coverage: float = 0.85
                        ) -> tuple[TrainingSet, ShadowScene, dict]:
    """Captures of ``ShadowScene`` with exposure jitter, noise and partial coverage (hand-held framing).

    Returns the training set, the scene (for exact truth at any labels) and the per-image truth
    (``reflectance`` (M,H,W,3), ``shading`` (M,H,W), ``shadow`` (M,H,W) bool, ``exposure`` (M,)).
    """
    rng = np.random.default_rng(seed + 1)
    scene = ShadowScene(height, width, seed)
    labels = random_labels(n_images, seed)
    imgs, masks, refl, shad, shadow, expo = [], [], [], [], [], []
    for row in labels.itertuples(index=False):
        img, r, s = scene.render(row.t, row.sun_azimuth, row.sun_altitude, row.cloud_cover)
        e = 2.0 ** rng.uniform(-exposure_ev, exposure_ev)
        imgs.append(np.clip(img * e + rng.normal(0, noise, img.shape), 0, None).astype(np.float32))
        m = np.ones((height, width), bool)
        # Each capture misses a random border strip, as hand-held framing does.
        cut = int((1 - coverage) * width * rng.uniform(0.5, 1.0))
        if rng.uniform() < 0.5:
            m[:, :cut] = False
        else:
            m[:, width - cut:] = False
        imgs[-1][~m] = 0.0  # a panorama holds nothing where the capture did not reach
        masks.append(m)
        refl.append(r)
        shad.append(s)
        shadow.append(scene.shadow(row.sun_azimuth, row.sun_altitude) > 0.5)
        expo.append(e)
    truth = {"reflectance": np.stack(refl), "shading": np.stack(shad), "shadow": np.stack(shadow),
             "exposure": np.array(expo)}
    return TrainingSet(np.stack(imgs), np.stack(masks), labels), scene, truth


def synthetic_scene_set(scene_dir, n_images: int = 40, long_side: int = 128, seed: int = 0, noise: float = 0.01,
                        exposure_ev: float = 0.15, hours: tuple[float, float] = (8.0, 18.0),
                        days: tuple[float, float] | None = None) -> tuple[TrainingSet, dict]:
    """Captures of a ``ptl synth`` scene (``ptl_core.synthetic.load_scene``) at ``n_images`` daytime moments.

    Moments are uniform over the scene's span (``days``: only between these days after its start) at local
    ``hours`` with the sun at least 3 degrees up (pvlib at the scene's site) and random cloud cover; ``t`` is
    normalised over the whole span either way. Each is the exact canvas render, downscaled to ``long_side``,
    with exposure jitter and noise. Truth: ``reflectance``, ``shading``, ``dark`` (shading below half of that
    image's 90th percentile) and ``shadow``, the cast shadows: dark, and below half of the pixel's own lit
    level (its 90th percentile over the captures), so the sun reaches it at other moments.
    """
    import json
    from pathlib import Path

    import pvlib

    from ptl_core.synthetic import load_scene

    scene = load_scene(scene_dir)
    meta = json.loads((Path(scene_dir) / "scene.json").read_text())
    loc, cfg = meta["location"], meta["config"]
    rng = np.random.default_rng(seed)
    start = pd.Timestamp(cfg["start"]).tz_localize(loc["tz"])
    span = pd.Timedelta(days=float(cfg["span_days"]))
    lo, hi = (0.0, 1.0) if days is None else (days[0] / float(cfg["span_days"]), days[1] / float(cfg["span_days"]))
    rows = []
    while len(rows) < n_images:
        day = start + span * rng.uniform(lo, hi)
        local = day.normalize() + pd.Timedelta(hours=rng.uniform(*hours))
        utc = local.tz_convert("UTC")
        pos = pvlib.solarposition.get_solarposition(pd.DatetimeIndex([utc]), loc["lat"], loc["lon"])
        alt = float(pos["apparent_elevation"].iloc[0])
        if alt < 3:
            continue
        rows.append({"time": utc, "t": (utc - start.tz_convert("UTC")) / span,
                     "sun_azimuth": float(pos["azimuth"].iloc[0]), "sun_altitude": alt,
                     "cloud_cover": float(100 * rng.beta(0.6, 1.2))})
    labels = pd.DataFrame(rows).sort_values("time").reset_index(drop=True)
    labels.insert(0, "session", np.arange(len(labels)))
    labels["days"] = (labels["time"] - labels["time"].min()) / pd.Timedelta(days=1)
    imgs, refl, shad = [], [], []
    for r in labels.itertuples(index=False):
        out = scene.render(r.time, r.sun_azimuth, r.sun_altitude, r.cloud_cover)
        img = resize_to(out["image"], long_side)
        e = 2.0 ** rng.uniform(-exposure_ev, exposure_ev)
        imgs.append(np.clip(img * e + rng.normal(0, noise, img.shape), 0, None).astype(np.float32))
        refl.append(resize_to(out["reflectance"], long_side))
        shad.append(resize_to(out["shading"][..., 0], long_side))
    shad = np.stack(shad).astype(np.float32)
    p90 = np.percentile(shad.reshape(len(shad), -1), 90, axis=1)
    dark = shad < 0.5 * p90[:, None, None]
    # A cast shadow is dark now and lit at other moments: below half the pixel's own lit level (its 90th
    # percentile over the captures). Surfaces the sun never reaches (facades turned away from it) are dark in
    # every capture; no image sequence can tell their shading from their reflectance, so they are not counted.
    lit = np.percentile(shad, 90, axis=0)
    truth = {"reflectance": np.stack(refl).astype(np.float32), "shading": shad,
             "shadow": dark & (shad < 0.5 * lit[None]), "dark": dark}
    images = np.stack(imgs)
    masks = np.ones(images.shape[:3], bool)
    return TrainingSet(images, masks, labels.drop(columns=["time"]), canvas_size=images.shape[1:3]), truth
