"""Writing a synthetic data set to a folder, and reading its truth and scene back.

The pipeline, in order: schedule (capture times) -> hand poses -> canvas frame -> sun (pvlib) and weather ->
one clean render per session -> each photo through the camera -> files. A folder holds::

    OUT_DIR/images/IMG_YYYYMMDD_HHMMSS.jpg   photos with EXIF time, offset, sub-seconds, GPS, make/model, focal
    OUT_DIR/truth.parquet                    one row per photo (homography photo -> canvas and every label)
    OUT_DIR/scene.json                       config, canvas size, H_ref, K, k1, location, snow days
    OUT_DIR/weather_hourly.csv.gz            meteostat-format hourly weather for the site

Each session is rendered once, at its primary's labels (the sun moves less than 0.1 degree within a session);
its photos share that light, the session's cloud cover, exposure and white balance. Noise differs per photo.

``scene.json`` is written first with ``"complete": false`` and rewritten with ``true`` at the end, so an
interrupted run is recognised and redone, and a finished folder with the same options is reused as is.

With ``workers > 1`` the sessions are rendered and written by that many processes (forked where the system can, so
they share the scene; otherwise each builds it once). Every random draw is tied to its session or photo, so the
files are byte for byte those of one process.
"""

from __future__ import annotations

import dataclasses
import gzip
import json
import multiprocessing as mp
import os
import time as _time
from collections.abc import Callable
from concurrent.futures import ProcessPoolExecutor, as_completed
from pathlib import Path
from typing import Any

import numpy as np
import pandas as pd

from ..homography import H_COLS
from ..project import atomic_write_bytes, atomic_write_json, atomic_write_parquet, read_parquet
from . import camera
from .config import SynthConfig, preset
from .scene import Scene
from .schedule import capture_times, cloud_at, hourly_weather, snow_days

GENERATOR_VERSION = 2  # 2: parked cars' normals no longer come from an earlier render's cars
NIGHT_ALTITUDE = -6.0  # below civil twilight
OUTPUT_NAMES = ("images", "truth.parquet", "scene.json", "weather_hourly.csv.gz")


def _resolve(config: SynthConfig | str | None, overrides: dict[str, Any]) -> SynthConfig:
    if config is None:
        config = "demo"
    if isinstance(config, str):
        return preset(config, **overrides)
    if not isinstance(config, SynthConfig):
        raise TypeError(f"config must be a SynthConfig or a preset name, not {type(config).__name__}")
    return dataclasses.replace(config, **overrides) if overrides else config


def _read_scene_json(out: Path) -> dict | None:
    path = out / "scene.json"
    if not path.exists():
        return None
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ValueError(f"{path}: corrupt scene file ({exc})") from exc


def _check_folder(out: Path, cfg: SynthConfig, overwrite: bool) -> tuple[bool, list[Path]]:
    """Decide what to do with ``out``: (reuse it as is?, old synthetic photos to remove first)."""
    if not out.exists() or not any(out.iterdir()):
        return False, []
    meta = _read_scene_json(out)
    images = out / "images"
    if meta is None or meta.get("generator") != "ptl synth":
        if not overwrite:
            raise FileExistsError(f"{out}: folder is not empty and holds no synthetic data set; "
                                  "choose an empty folder (or pass overwrite=True / --overwrite to write into it)")
        foreign = sorted(p for p in images.iterdir()) if images.is_dir() else []
        if foreign:
            raise FileExistsError(f"{images}: holds {len(foreign)} files not written by ptl synth (e.g. "
                                  f"{foreign[0].name}); they would mix into the data set, so nothing was written")
        return False, []
    wanted = json.loads(json.dumps(cfg.to_dict()))  # tuples as JSON lists, like the stored config
    # a finished set of an older generator version is kept: its photos and truth agree with each other
    version = meta.get("version")
    same = (meta.get("config") == wanted and isinstance(version, int) and version <= GENERATOR_VERSION
            and meta.get("complete") is True)
    old = []
    truth_path = out / "truth.parquet"
    if truth_path.exists():
        try:
            old = [images / name for name in pd.read_parquet(truth_path, columns=["image"])["image"]]
        except Exception:  # an unreadable old truth: fall back to the names a synth run uses
            old = []
    if images.is_dir():
        old = sorted(set(old) | {p for p in images.glob("IMG_*.jpg")})
    if same and all(p.exists() for p in old) and truth_path.exists() and not overwrite:
        return True, []
    if meta.get("complete") is True and not same and not overwrite:
        changed = sorted(k for k, v in wanted.items() if (meta.get("config") or {}).get(k) != v)
        raise FileExistsError(f"{out}: holds a synthetic data set made with other options "
                              f"({', '.join(changed) or 'generator version'}); pass overwrite=True "
                              "(--overwrite) to replace it")
    return False, old


def plan(cfg: SynthConfig) -> tuple[pd.DataFrame, Scene, pd.DataFrame]:
    """Everything decided before any pixel: per-photo rows (times, poses, labels), the scene, the weather."""
    import pvlib

    shots = capture_times(cfg, np.random.default_rng([cfg.seed, 0]))
    rng_pose = np.random.default_rng([cfg.seed, 1])
    rotations: list[np.ndarray] = []
    for _, grp in shots.groupby("session", sort=True):
        rotations.extend(camera.session_rotations(len(grp) - 1, cfg.jitter_deg, cfg.rotation_deg, rng_pose))
    K = camera.intrinsics(cfg.width, cfg.height, cfg.focal_35mm)
    H_ref, canvas_size = camera.canvas_frame(K, rotations, cfg.width, cfg.height, cfg.k1)

    rng_weather = np.random.default_rng([cfg.seed, 2])
    snow = snow_days(cfg, rng_weather)
    weather = hourly_weather(cfg, rng_weather, snow)
    scene = Scene(cfg, canvas_size, H_ref, K, cfg.k1, snow)

    times = pd.DatetimeIndex(shots["time"])
    sp = pvlib.solarposition.get_solarposition(times, cfg.lat, cfg.lon, altitude=cfg.alt)
    # cloud cover of a session is read at its mean time, as `ptl labels` does
    mean_time = shots.groupby("session")["time"].transform("mean")
    local = times.tz_convert(cfg.tz)
    df = shots.copy()
    df["utc_offset"] = np.array([t.utcoffset().total_seconds() / 60 for t in local], dtype=float)
    Hs = np.stack([H_ref @ camera.image_to_reference(K, R) for R in rotations])
    Hs /= Hs[:, 2:3, 2:3]
    for k in range(9):
        df[H_COLS[k]] = Hs[:, k // 3, k % 3]
    rvec = np.stack([camera.cv2.Rodrigues(R)[0].ravel() for R in rotations])
    df["rx"], df["ry"], df["rz"] = rvec[:, 0], rvec[:, 1], rvec[:, 2]
    df["sun_azimuth"] = sp["azimuth"].to_numpy(float)
    df["sun_altitude"] = sp["apparent_elevation"].to_numpy(float)
    df["cloud_cover"] = cloud_at(weather, mean_time)
    df["night"] = df["sun_altitude"] < NIGHT_ALTITUDE
    df["snow"] = [scene.is_snow_day(t) for t in times]
    df["floors"] = [scene.floors_built(t) for t in times]
    names, seen = [], set()
    for t in local:
        name = t.strftime("IMG_%Y%m%d_%H%M%S")
        k, candidate = 0, name + ".jpg"
        while candidate in seen:
            k += 1
            candidate = f"{name}_{k}.jpg"
        seen.add(candidate)
        names.append(candidate)
    df.insert(0, "image", names)
    return df, scene, weather


def _scene_meta(cfg: SynthConfig, scene: Scene, complete: bool, n_images: int, n_sessions: int) -> dict:
    return {
        "generator": "ptl synth",
        "version": GENERATOR_VERSION,
        "complete": complete,
        "config": cfg.to_dict(),
        "canvas_size": list(scene.canvas_size),
        "H_ref": scene.H_ref.tolist(),
        "K": scene.K.tolist(),
        "k1": cfg.k1,
        "distortion": "x_d = x_u * (1 + k1 * r_u^2), focal-normalised about the principal point; "
                      "truth homographies map undistorted pixels",
        "pixel_convention": "OpenCV: pixel centres at integers, top-left pixel centre (0, 0)",
        "image_size": [cfg.width, cfg.height],
        "location": {"lat": cfg.lat, "lon": cfg.lon, "alt": cfg.alt, "tz": cfg.tz},
        "view_azimuth": cfg.view_azimuth,
        "vignetting": cfg.vignetting,
        "snow_days": scene.snow_days,
        "camera": {"make": camera.MAKE, "model": camera.MODEL, "focal_35mm": cfg.focal_35mm},
        "n_images": n_images,
        "n_sessions": n_sessions,
    }


# what each worker process renders from: set before a forked pool starts (inherited), or by _init_worker
_WORKER: dict[str, Any] = {}


def _set_worker(cfg: SynthConfig, shots: pd.DataFrame, scene: Scene, images_dir: Path) -> None:
    _WORKER.clear()
    _WORKER.update(cfg=cfg, shots=shots, scene=scene, images_dir=images_dir,
                   vignette=camera.vignetting_map(cfg.width, cfg.height, cfg.vignetting))


def _init_worker(cfg: SynthConfig, images_dir: Path) -> None:
    if not _WORKER:  # a spawned process: build what a forked one inherits
        shots, scene, _ = plan(cfg)
        _set_worker(cfg, shots, scene, images_dir)


def _write_session(session: int, swing: float, wb: np.ndarray) -> tuple[int, int, float]:
    """Render one session and write its photos; returns (session, photos, exposure)."""
    cfg, scene, shots = _WORKER["cfg"], _WORKER["scene"], _WORKER["shots"]
    grp = shots[shots["session"] == session]
    first = grp.iloc[0]
    clean = scene.render(first["time"], first["sun_azimuth"], first["sun_altitude"], first["cloud_cover"])
    views = [camera.view(clean["image"], truth_homography(row), scene.K, cfg.k1, cfg.width, cfg.height)
             for _, row in grp.iterrows()]
    e = camera.auto_exposure(views[0], swing)
    for (i, row), lin in zip(grp.iterrows(), views, strict=True):
        noise_rng = np.random.default_rng([cfg.seed, 5, int(i)])
        rgb = camera.develop(lin, e, wb, _WORKER["vignette"], cfg.noise, noise_rng)
        local = row["time"].tz_convert(cfg.tz)
        exif = camera.exif_for(local, cfg.lat, cfg.lon, cfg.alt, cfg.focal_35mm)
        atomic_write_bytes(_WORKER["images_dir"] / row["image"], camera.jpeg_bytes(rgb, exif, cfg.jpeg_quality))
    return int(session), len(grp), e


def generate(out_dir: str | os.PathLike, config: SynthConfig | str | None = None, *, overwrite: bool = False,
             progress: Callable[[str], None] | None = None, workers: int = 1, **overrides: Any) -> Path:
    """Write the synthetic pocket time-lapse to ``out_dir`` and return ``out_dir``.

    Parameters
    ----------
    out_dir : path
        Target folder; created if needed. A finished data set with the same options is reused as is.
    config : SynthConfig or str, optional
        Options, or a preset name (``demo``, ``hard``, ``mini``); default ``demo``.
    overwrite : bool
        Replace a data set made with other options (only its own files are removed), or write into a
        non-empty folder that holds no data set.
    progress : callable, optional
        Called with a short message after each session.
    workers : int
        Processes that render and write sessions (module docstring); 1: this process alone.
    **overrides
        Fields of ``SynthConfig`` to change, e.g. ``n_sessions=8, width=320, height=240``.
    """
    if int(workers) < 1:
        raise ValueError(f"workers must be at least 1, got {workers}")
    cfg = _resolve(config, overrides)
    out = Path(out_dir).expanduser()
    reuse, old = _check_folder(out, cfg, overwrite)
    if reuse:
        return out
    t0 = _time.perf_counter()
    shots, scene, weather = plan(cfg)
    n_sessions = int(shots["session"].nunique())
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_json(out / "scene.json", _scene_meta(cfg, scene, False, len(shots), n_sessions))
    for p in old:
        p.unlink(missing_ok=True)
    images_dir = out / "images"
    images_dir.mkdir(exist_ok=True)

    # the camera's draws per session (exposure error, white balance), in session order as one process makes them
    rng_cam = np.random.default_rng([cfg.seed, 4])
    sessions = sorted(int(x) for x in shots["session"].unique())
    draws = {}
    for s in sessions:
        swing = float(rng_cam.uniform(*cfg.exposure_swing_ev)) if cfg.exposure_swing_ev[1] > \
            cfg.exposure_swing_ev[0] else float(cfg.exposure_swing_ev[0])
        draws[s] = (swing, np.array([np.exp(rng_cam.normal(0, 0.07)), 1.0, np.exp(rng_cam.normal(0, 0.07))]))
    exposure = np.zeros(len(shots))
    wb = np.ones((len(shots), 3))
    _set_worker(cfg, shots, scene, images_dir)

    def done(s: int, n: int, e: float) -> None:
        rows = (shots["session"] == s).to_numpy()
        exposure[rows], wb[rows] = e, draws[s][1]
        if progress:
            progress(f"session {s + 1}/{n_sessions}: {n} photos")

    try:
        if workers == 1:
            for s in sessions:
                done(*_write_session(s, *draws[s]))
        else:
            ctx = mp.get_context("fork" if "fork" in mp.get_all_start_methods() else "spawn")
            with ProcessPoolExecutor(int(workers), mp_context=ctx, initializer=_init_worker,
                                     initargs=(cfg, images_dir)) as pool:
                for f in as_completed([pool.submit(_write_session, s, *draws[s]) for s in sessions]):
                    done(*f.result())
    finally:
        _WORKER.clear()
    shots["exposure"] = exposure
    shots["wb_r"], shots["wb_g"], shots["wb_b"] = wb[:, 0], wb[:, 1], wb[:, 2]

    csv = weather.to_csv(index=False).encode()
    atomic_write_bytes(out / "weather_hourly.csv.gz", gzip.compress(csv, mtime=0))
    atomic_write_parquet(shots, out / "truth.parquet")
    atomic_write_json(out / "scene.json", _scene_meta(cfg, scene, True, len(shots), n_sessions))
    if progress:
        progress(f"wrote {len(shots)} photos in {n_sessions} sessions to {out} "
                 f"in {_time.perf_counter() - t0:.1f} s")
    return out


def truth_homography(row: pd.Series | dict) -> np.ndarray:
    """The 3x3 homography (photo pixels -> canvas pixels) of a truth row (columns h0..h8)."""
    return np.array([float(row[c]) for c in H_COLS], dtype=np.float64).reshape(3, 3)


def load_truth(out_dir: str | os.PathLike) -> pd.DataFrame:
    """The truth table of a synthetic data set (one row per photo, sorted by time)."""
    return read_parquet(Path(out_dir) / "truth.parquet")


def load_scene(out_dir: str | os.PathLike) -> Scene:
    """The scene of a synthetic data set, rebuilt from its ``scene.json`` (deterministic from the seed)."""
    out = Path(out_dir)
    meta = _read_scene_json(out)
    if meta is None:
        raise FileNotFoundError(f"{out / 'scene.json'}: not found (is {out} a `ptl synth` folder?)")
    if meta.get("complete") is not True:
        raise ValueError(f"{out / 'scene.json'}: the data set is incomplete (interrupted run?); generate it again")
    if meta.get("version", 0) > GENERATOR_VERSION:
        raise ValueError(f"{out / 'scene.json'}: made by a newer generator (version {meta['version']})")
    cfg = SynthConfig.from_dict(meta["config"])
    return Scene(cfg, tuple(meta["canvas_size"]), np.array(meta["H_ref"]), np.array(meta["K"]),
                 float(meta.get("k1", 0.0)), list(meta.get("snow_days", [])))


def linear_photo(rgb: np.ndarray, truth_row: pd.Series | dict, scene: Scene) -> np.ndarray:
    """A photo back in linear canvas radiance: sRGB decoded, exposure, white balance and vignetting undone."""
    wb = np.array([truth_row["wb_r"], truth_row["wb_g"], truth_row["wb_b"]], dtype=np.float32)
    vig = camera.vignetting_map(scene.config.width, scene.config.height, scene.config.vignetting)
    return camera.undo_camera(rgb, float(truth_row["exposure"]), wb, vig)


def clean_view(scene: Scene, truth_row: pd.Series | dict, key: str = "image") -> np.ndarray:
    """What the photo of ``truth_row`` shows before the camera: the render at its labels, warped into it."""
    r = scene.render(truth_row["time"], truth_row["sun_azimuth"], truth_row["sun_altitude"],
                     truth_row["cloud_cover"])
    cfg = scene.config
    return camera.view(r[key], truth_homography(truth_row), scene.K, scene.k1, cfg.width, cfg.height)
