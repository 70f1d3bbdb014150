"""Small synthetic projects with exact truth for the stitching and time-lapse tests.

Every session photographs the same textured plane (optionally tinted per session) through known homographies
with known per-image gains, so panoramas can be scored against the true canvas. Built here rather than with
``ptl_core.synthetic`` so these tests depend only on the stitcher.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pandas as pd

from ptl_core.homography import H_COLS
from ptl_core.images import linear_to_srgb, srgb_to_linear
from ptl_core.project import Project


def texture(height: int, width: int, seed: int = 0) -> np.ndarray:
    """A smooth but detailed linear-light RGB texture in [0.03, 0.8] (blobs at three scales plus stripes)."""
    rng = np.random.default_rng(seed)
    out = np.zeros((height, width, 3), np.float32)
    for cell, amp in ((32, 0.5), (8, 0.3), (3, 0.2)):
        small = rng.random((max(2, height // cell), max(2, width // cell), 3)).astype(np.float32)
        out += amp * cv2.resize(small, (width, height), interpolation=cv2.INTER_CUBIC)
    out += 0.1 * np.sin(np.arange(width, dtype=np.float32) / 5.0)[None, :, None]
    return np.clip(0.03 + 0.75 * (out - out.min()) / (out.max() - out.min()), 0.0, 1.0).astype(np.float32)


def translate(x: float, y: float) -> np.ndarray:
    return np.array([[1, 0, x], [0, 1, y], [0, 0, 1.0]])


def view_homography(rng: np.random.Generator, ox: float, oy: float) -> np.ndarray:
    """Image -> scene homography: a small rotation, scale and perspective, then a shift to (ox, oy)."""
    a = rng.normal(0, 0.03)
    s = 1 + rng.normal(0, 0.03)
    R = np.array([[s * np.cos(a), -s * np.sin(a), 0], [s * np.sin(a), s * np.cos(a), 0], [0, 0, 1]])
    P = np.array([[1, 0, 0], [0, 1, 0], [rng.normal(0, 2e-5), rng.normal(0, 2e-5), 1]])
    return translate(ox, oy) @ R @ P


def render_view(scene_lin: np.ndarray, H_img_to_scene: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """What a camera with this homography sees of the scene (linear light)."""
    return cv2.warpPerspective(scene_lin, H_img_to_scene, size, flags=cv2.WARP_INVERSE_MAP | cv2.INTER_LINEAR,
                               borderMode=cv2.BORDER_REFLECT)


def to_srgb8(lin: np.ndarray) -> np.ndarray:
    return np.round(linear_to_srgb(lin) * 255).astype(np.uint8)


@dataclass
class SynthProject:
    project: Project
    scene: np.ndarray                 # (H, W, 3) linear, untinted
    tints: np.ndarray                 # (n_sessions, 3)
    H_ref: np.ndarray                 # reference-image pixels -> scene pixels
    truth: pd.DataFrame               # image, session, H (image -> scene), gain
    image_size: tuple[int, int]

    def scene_for(self, session: int) -> np.ndarray:
        return self.scene * self.tints[session]


def make_project(root: Path, n_sessions: int = 3, per_session: int = 3, image_size: tuple[int, int] = (160, 120),
                 gains: bool = True, tints: np.ndarray | None = None, seed: int = 0,
                 unregistered_sessions: tuple[int, ...] = (), days_apart: float = 1.0) -> SynthProject:
    """A project folder with photos, ``catalog.parquet`` and ``registration.parquet`` from exact truth."""
    rng = np.random.default_rng(seed)
    w, h = image_size
    scene = texture(int(h * 2.2), int(w * 2.2), seed)
    sh, sw = scene.shape[:2]
    tints = np.ones((n_sessions, 3), np.float32) if tints is None else np.asarray(tints, np.float32)
    photos = root / "photos"
    photos.mkdir(parents=True, exist_ok=True)
    H_ref = translate((sw - w) / 2, (sh - h) / 2)  # the reference view looks at the middle of the scene
    t0 = pd.Timestamp("2024-05-01 10:00", tz="UTC")
    rows = []
    image_id = 0
    for s in range(n_sessions):
        for j in range(per_session):
            if s == 0 and j == 0:
                H = H_ref.copy()  # the reference image itself
            else:
                ox = (sw - w) / 2 + rng.uniform(-0.45, 0.45) * w
                oy = (sh - h) / 2 + rng.uniform(-0.4, 0.4) * h
                H = view_homography(rng, ox, oy)
            g = np.ones(3) if (j == 0 or not gains) else rng.uniform(0.6, 1.4, 3)
            lin = np.clip(render_view(scene * tints[s], H, (w, h)) * g, 0, 1)
            name = f"s{s:02d}/img_{j:02d}.png"
            path = photos / name
            path.parent.mkdir(parents=True, exist_ok=True)
            cv2.imwrite(str(path), cv2.cvtColor(to_srgb8(lin), cv2.COLOR_RGB2BGR))
            H_reg = np.linalg.inv(H_ref) @ H
            H_reg /= H_reg[2, 2]
            rows.append({"image_id": image_id, "image": name, "session": s, "is_primary": j == 0,
                         "time": t0 + pd.Timedelta(days=days_apart * s, seconds=2 * j), "utc_offset": 120.0,
                         "width": w, "height": h, "H": H, "H_reg": H_reg, "gain": g})
            image_id += 1
    df = pd.DataFrame(rows)
    df["registered"] = ~df["session"].isin(unregistered_sessions)
    hs = np.stack([r.ravel() for r in df["H_reg"]])
    for i, c in enumerate(H_COLS):
        df[c] = np.where(df["registered"], hs[:, i], np.nan)
    df["reference"] = df["image"].iloc[0]
    df["hops"] = 1
    df["component"] = 0
    project = write_project(root, photos, df)
    truth = df[["image", "session", "H", "gain"]]
    return SynthProject(project, scene, tints, H_ref, truth, image_size)


CATALOG_COLUMNS = ["image_id", "image", "session", "is_primary", "time", "utc_offset", "width", "height"]
REGISTRATION_COLUMNS = ["image_id", "image", "session", "is_primary", "registered", *H_COLS, "reference", "hops",
                        "component"]


def write_project(root: Path, photos: Path, table: pd.DataFrame) -> Project:
    """A project ``root/project`` over ``photos`` whose catalog and registration are columns of ``table``."""
    project = Project.create(root / "project", photos)
    project.write("catalog", table[CATALOG_COLUMNS])
    project.write("registration", table[REGISTRATION_COLUMNS])
    return project


def truth_on_canvas(sp: SynthProject, session: int, canvas_h_ref: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """The true scene of ``session`` rendered on a canvas with ``canvas_h_ref`` (reference -> canvas)."""
    scene_to_canvas = canvas_h_ref @ np.linalg.inv(sp.H_ref)
    return cv2.warpPerspective(sp.scene_for(session), scene_to_canvas, size, flags=cv2.INTER_LINEAR)


def psnr(a: np.ndarray, b: np.ndarray, mask: np.ndarray | None = None) -> float:
    d = (np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2
    mse = d[mask].mean() if mask is not None else d.mean()
    return float(10 * np.log10(1.0 / max(mse, 1e-12)))


def srgb8_to_linear(x: np.ndarray) -> np.ndarray:
    return srgb_to_linear(x.astype(np.float32) / 255.0)
