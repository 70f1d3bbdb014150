"""Shared fixtures of the time-splatting tests: a two-image set, one fit of a moving-shadow scene, and a small
project folder with stitched panoramas and labels."""

from __future__ import annotations

import cv2
import numpy as np
import pandas as pd
import pytest

from ptl_core.images import linear_to_srgb
from ptl_core.project import Project
from ptl_core.splat import train
from ptl_core.splat.data import TrainingSet, moving_shadow_scene
from ptl_core.splat.options import DensifyOptions


@pytest.fixture
def two_image_set() -> TrainingSet:
    """Two 16 x 20 moments (a coloured block appears), the same sun and cloud; a fresh copy per test."""
    h, w = 16, 20
    yy, xx = np.mgrid[0:h, 0:w]
    a = np.stack([0.4 + 0.15 * np.sin(xx / 3.0), 0.4 + 0.15 * np.cos(yy / 4.0), 0.3 + 0.1 * np.sin((xx + yy) / 5.0)],
                 -1).astype(np.float32)
    b = a.copy()
    b[4:12, 5:15] = (0.7, 0.2, 0.1)
    labels = pd.DataFrame({"session": [0, 1], "t": [0.0, 1.0], "sun_azimuth": [180.0, 180.0],
                           "sun_altitude": [40.0, 40.0], "cloud_cover": [50.0, 50.0]})
    return TrainingSet(np.stack([a, b]), np.ones((2, h, w), bool), labels)


@pytest.fixture(scope="session")
def shadow_fit():
    """(model, training set, held-out set, truth of the training images): one fit shared by every module."""
    data, scene, truth = moving_shadow_scene(n_images=20, height=30, width=40, seed=2)
    held = [4, 10, 15]
    tr, te = data.split(held)
    keep = np.nonzero(~np.isin(data.sessions, held))[0]
    opts = train.TrainOptions(gaussians=1000, iterations=450, long_side=40, densify=DensifyOptions(every=100),
                              checkpoint_every=0)
    model = train.fit(tr, opts)
    return model, tr, te, {k: v[keep] for k, v in truth.items()}


@pytest.fixture(scope="module")
def project(tmp_path_factory):
    """A project of 8 sessions (32 x 24 panoramas of a moving-shadow scene, identity homographies, labels);
    one per test module."""
    root = tmp_path_factory.mktemp("splat_cli")
    (root / "images").mkdir()
    proj = Project.create(root / "proj", root / "images")
    data, _, _ = moving_shadow_scene(n_images=8, height=24, width=32, seed=3)
    proj.panoramas_dir.mkdir(parents=True, exist_ok=True)
    rows, labels = [], []
    for i in range(len(data)):
        rgb = (linear_to_srgb(np.clip(data.images[i], 0, 1)) * 255 + 0.5).astype(np.uint8)
        cv2.imwrite(str(proj.panoramas_dir / f"session_{i:04d}.png"), rgb[..., ::-1])
        cv2.imwrite(str(proj.panoramas_dir / f"session_{i:04d}_alpha.png"), data.masks[i].astype(np.uint8) * 255)
        rows.append({"session": i, "file": f"panoramas/session_{i:04d}.png",
                     "alpha_file": f"panoramas/session_{i:04d}_alpha.png",
                     "time": pd.Timestamp("2026-01-01", tz="UTC") + pd.Timedelta(days=365 * data.labels["t"][i]),
                     **{f"h{k}": float(v) for k, v in enumerate(np.eye(3).ravel())},
                     "width": 32, "height": 24, "settings_hash": "x"})
        lab = data.labels.iloc[i]
        labels.append({"image_id": i, "session": i, "sun_azimuth": lab.sun_azimuth, "sun_altitude": lab.sun_altitude,
                       "t": lab.t, "cloud_cover": lab.cloud_cover, "lat": 47.0, "lon": 8.0})
    proj.write("panoramas", pd.DataFrame(rows))
    proj.write("labels", pd.DataFrame(labels))
    return proj
