"""Small projects with contract columns for the widget tests and benchmarks.

Values sit on a coarse grid (day of year in steps of 10, time of day in whole hours) so a brush whose edges
fall half-way between grid lines selects an exactly known set even with a pixel of rounding in the browser.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pandas as pd
from PIL import Image

from ptl_core.project import Project


def sample_tables(n: int, seed: int = 0, per_session: int = 4) -> tuple[pd.DataFrame, pd.DataFrame]:
    """A catalog and a labels table of ``n`` images (contract columns of docs/architecture.md)."""
    rng = np.random.default_rng(seed)
    i = np.arange(n)
    day = (rng.integers(0, 37, n) * 10).astype(np.float64)  # 0, 10, ..., 360
    hour = rng.integers(0, 24, n).astype(np.float64)
    order = np.lexsort((hour, day))  # sessions numbered in time order
    day, hour = day[order], hour[order]
    time = pd.Timestamp("2024-01-01", tz="UTC") + pd.to_timedelta(day, unit="D") + pd.to_timedelta(hour, unit="h")
    session = i // per_session
    catalog = pd.DataFrame({
        "image_id": (1000 + i).astype(np.int64),
        "image": [f"img_{k:05d}.jpg" for k in i],
        "session": session.astype(np.int64),
        "is_primary": i % per_session == 0,
        "time": pd.DatetimeIndex(time).as_unit("ns"),
        "utc_offset": np.zeros(n),
        "time_source": "exif",
        "lat": np.full(n, 47.0), "lon": np.full(n, 8.0), "alt": np.full(n, 400.0),
        "width": np.full(n, 96, np.int64), "height": np.full(n, 72, np.int64),
        "orientation": np.ones(n, np.int64),
        "camera": "Test Phone", "focal_mm": np.full(n, 4.2), "focal_35mm": np.full(n, 26.0),
        "format": "JPEG", "bytes": np.full(n, 2000, np.int64),
        "sha1": [f"{k:040x}" for k in i],
    })
    azimuth = (hour / 24.0) * 360.0
    altitude = np.round(60.0 * np.sin((hour - 6.0) / 24.0 * 2 * np.pi), 1)
    labels = pd.DataFrame({
        "image_id": catalog["image_id"],
        "session": catalog["session"],
        "sun_azimuth": azimuth, "sun_altitude": altitude,
        "day_of_year": day, "time_of_day": hour,
        "doy_sin": np.sin(2 * np.pi * day / 365.25), "doy_cos": np.cos(2 * np.pi * day / 365.25),
        "tod_sin": np.sin(2 * np.pi * hour / 24), "tod_cos": np.cos(2 * np.pi * hour / 24),
        "t": (day * 24 + hour) / max(1.0, (day * 24 + hour).max()),
        "cloud_cover": (rng.integers(0, 11, n) * 10).astype(np.float64),
        "cloud_source": "file:test",
        "lat": catalog["lat"], "lon": catalog["lon"],
    })
    return catalog, labels


def write_images(images_dir: Path, catalog: pd.DataFrame) -> None:
    """Tiny JPEGs, each a distinct colour with a stripe, so thumbnails are real decodable photos."""
    images_dir.mkdir(parents=True, exist_ok=True)
    for k, name in enumerate(catalog["image"]):
        rgb = np.zeros((72, 96, 3), np.uint8)
        rgb[..., 0] = (37 * k) % 256
        rgb[..., 1] = np.linspace(0, 255, 96, dtype=np.uint8)[None, :]
        rgb[..., 2] = 255 - (53 * k) % 256
        rgb[30:42, :, :] = 255
        Image.fromarray(rgb).save(images_dir / name, quality=90)


def make_project(root: Path, n: int = 60, n_images: int | None = None, seed: int = 0) -> Project:
    """A project folder with catalog + labels of ``n`` images; the first ``n_images`` exist as files."""
    root = Path(root)
    catalog, labels = sample_tables(n, seed)
    images_dir = root / "images"
    write_images(images_dir, catalog.iloc[: n if n_images is None else n_images])
    project = Project.create(root / "project", images_dir)
    project.write("catalog", catalog)
    project.write("labels", labels)
    return project


def make_app_project(root: Path, n: int = 48, n_images: int | None = None, seed: int = 0,
                     model: bool = False) -> Project:
    """A project with every table the App shows: catalog + labels, a registration and its graph (a chain of
    tree edges through the images in time order, the first image the reference), one panorama per session
    (each session's primary photo on a 96x72 canvas), and with ``model`` a small random time-splatting export.

    ``n_images`` limits the photo files written (thumbnails of the others are reported missing; the 10k
    benchmark writes none).
    """
    project = make_project(root, n=n, n_images=n_images, seed=seed)
    catalog = project.read("catalog").sort_values(["time", "image_id"]).reset_index(drop=True)
    first = str(catalog["image"].iloc[0])
    reg = pd.DataFrame({"image_id": catalog["image_id"], "image": catalog["image"], "session": catalog["session"],
                        "is_primary": catalog["is_primary"], "registered": True, "reference": first,
                        "hops": np.arange(len(catalog), dtype=np.int64), "component": 0})
    for k, v in enumerate(np.eye(3).ravel()):
        reg[f"h{k}"] = v
    project.write("registration", reg)
    ids = catalog["image_id"].to_numpy()
    edges = pd.DataFrame({"image_id1": ids[:-1], "image_id2": ids[1:], "inliers": np.full(len(ids) - 1, 100),
                          "in_tree": True})
    project.graph_dir.mkdir(parents=True, exist_ok=True)
    edges.to_parquet(project.graph_dir / "edges.parquet")
    # one panorama per session: its primary's colours (the same recipe as write_images), fully covered
    pano_dir = project.root / "panoramas"
    pano_dir.mkdir(exist_ok=True)
    rows = []
    for session, g in catalog.groupby("session", sort=True):
        k = int(g.index[0])
        rgb = np.zeros((72, 96, 3), np.uint8)
        rgb[..., 0] = (37 * k) % 256
        rgb[..., 1] = np.linspace(0, 255, 96, dtype=np.uint8)[None, :]
        rgb[..., 2] = 255 - (53 * k) % 256
        name = f"panoramas/session_{int(session):06d}.jpg"
        Image.fromarray(rgb).save(project.root / name, quality=92)
        Image.fromarray(np.full((72, 96), 255, np.uint8)).save(project.root / name.replace(".jpg", "_alpha.png"))
        rows.append({"session": int(session), "file": name, "alpha_file": name.replace(".jpg", "_alpha.png"),
                     "time": g["time"].iloc[0], **{f"h{j}": v for j, v in enumerate(np.eye(3).ravel())},
                     "width": 96, "height": 72, "settings_hash": "test", "n_images": len(g), "n_used": len(g),
                     "primary": str(g["image"].iloc[0])})
    project.write("panoramas", pd.DataFrame(rows))
    if model:
        from ptl_core.splat.export import write_export
        from tests.test_widgets_scrubber import random_model

        write_export(random_model(n_refl=300, n_shade=150, height=72, width=96, seed=seed),
                     project.root / "splat" / "export")
    return project
