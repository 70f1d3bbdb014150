"""SIFT features, matching and two-view verification through pycolmap, kept in a COLMAP database.

The database (``PROJECT/colmap.db``) is a real COLMAP SQLite file, so COLMAP's own tools can open it.
Images are stored in it under their catalog ``image`` name when COLMAP can read them as they are; HEIC/HEIF
files (COLMAP cannot decode them) and images whose EXIF Orientation is not 1 (COLMAP would see them sideways)
are first written upright by :func:`ptl_core.images.read_image` into ``PROJECT/colmap_images/`` and stored
under ``<image>.upright.jpg``.

Only images missing from the database are extracted and only pairs not yet tried are matched, so adding
sessions to a project later costs only the new work. Pairs that were tried and gave no matches are recorded
with an empty match list, which makes COLMAP (and us) skip them next time too.

This is the one module that sees COLMAP's pixel convention (top-left pixel *corner* at (0, 0)). Everything it
returns is converted to OpenCV's (top-left pixel *centre* at (0, 0)): points shift by -0.5 and homographies
become ``inv(T) @ H @ T`` with ``T = [[1, 0, .5], [0, 1, .5], [0, 0, 1]]``.
"""

from __future__ import annotations

import logging
import os
import sqlite3
import time
from collections.abc import Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
from PIL import Image

from ptl_core.images import HEIF_SUFFIXES, ImageReadError, read_image
from ptl_core.project import Project, atomic_path, atomic_write_text

log = logging.getLogger(__name__)

UPRIGHT_SUFFIX = ".upright.jpg"
HOMOGRAPHY_CONFIGS = ("PLANAR", "PANORAMIC", "PLANAR_OR_PANORAMIC")

# OpenCV pixel coordinates -> COLMAP pixel coordinates.
COLMAP_FROM_OPENCV = np.array([[1.0, 0.0, 0.5], [0.0, 1.0, 0.5], [0.0, 0.0, 1.0]])
OPENCV_FROM_COLMAP = np.linalg.inv(COLMAP_FROM_OPENCV)


class DatabaseError(RuntimeError):
    """The COLMAP database cannot be opened or read."""


def _pycolmap():
    import pycolmap  # imported lazily: loading COLMAP costs ~0.5 s and is only needed here

    # COLMAP's INFO lines (one per image and pair) drown our own report; keep its warnings and errors
    pycolmap.logging.minloglevel = 0 if log.isEnabledFor(logging.DEBUG) else 1
    return pycolmap


@dataclass
class FeatureOptions:
    """SIFT extraction settings.

    Parameters
    ----------
    max_image_size : int
        Longer side COLMAP scales images to before detecting (keypoints are stored at full resolution).
    max_features : int
        Most SIFT keypoints kept per image.
    first_octave : int
        SIFT's first octave; COLMAP's default -1 upsamples once. 0 is about 3x faster with half the keypoints.
    camera_model : str
        COLMAP camera model given to each image (only used by COLMAP's own E/F checks).
    num_threads : int
        Threads for COLMAP (-1: all cores).
    upright_quality : int
        JPEG quality of the upright copies written for HEIC and rotated images.
    """

    max_image_size: int = 1024
    max_features: int = 4096
    first_octave: int = -1
    camera_model: str = "SIMPLE_RADIAL"
    num_threads: int = -1
    upright_quality: int = 95


@dataclass
class MatchOptions:
    """Matching and geometric verification settings (COLMAP's SIFT matcher and two-view verifier).

    Parameters
    ----------
    max_num_matches : int
        Cap on putative matches per pair.
    min_num_inliers : int
        Fewest RANSAC inliers for a verified pair.
    max_error : float
        RANSAC inlier threshold in pixels.
    num_threads : int
        Threads for COLMAP (-1: all cores).
    """

    max_num_matches: int = 16384
    min_num_inliers: int = 15
    max_error: float = 4.0
    num_threads: int = -1


@dataclass
class ExtractionReport:
    """What :func:`extract_features` did: image_ids extracted now, already present, skipped with reasons."""

    extracted: list[int] = field(default_factory=list)
    already: list[int] = field(default_factory=list)
    skipped: dict[int, str] = field(default_factory=dict)
    converted: int = 0
    seconds: float = 0.0


@dataclass
class MatchReport:
    """What :func:`match_pairs` did: pairs asked for, pairs actually matched now, and the time."""

    requested: int = 0
    matched: int = 0
    seconds: float = 0.0


# -- names ----------------------------------------------------------------------------------------------
def needs_upright_copy(image: str, orientation: int = 1, fmt: str = "") -> bool:
    """True when COLMAP cannot read ``image`` as it is (HEIC/HEIF, or EXIF orientation other than 1)."""
    return (Path(image).suffix.lower() in HEIF_SUFFIXES or str(fmt).upper() in ("HEIF", "HEIC")
            or int(orientation) != 1)


def colmap_names(catalog: pd.DataFrame) -> pd.Series:
    """The name each catalog image has in the COLMAP database, indexed by image_id."""
    orient = catalog["orientation"] if "orientation" in catalog else pd.Series(1, index=catalog.index)
    fmt = catalog["format"] if "format" in catalog else pd.Series("", index=catalog.index)
    names = [img + UPRIGHT_SUFFIX if needs_upright_copy(img, o, f) else img
             for img, o, f in zip(catalog["image"], orient.fillna(1), fmt.fillna(""), strict=True)]
    return pd.Series(names, index=catalog["image_id"].to_numpy(), name="colmap_name")


# -- database -------------------------------------------------------------------------------------------
def check_database(db_path: str | os.PathLike) -> None:
    """Raise DatabaseError naming the file when ``db_path`` exists but is not a readable SQLite database."""
    db_path = Path(db_path)
    if not db_path.exists():
        return
    try:
        con = sqlite3.connect(f"file:{db_path}?mode=ro", uri=True)
        try:
            ok = con.execute("PRAGMA quick_check").fetchone()[0]
            con.execute("SELECT count(*) FROM images").fetchone()
        finally:
            con.close()
    except sqlite3.Error as exc:
        raise DatabaseError(f"{db_path}: corrupt COLMAP database ({exc})") from exc
    if ok != "ok":
        raise DatabaseError(f"{db_path}: corrupt COLMAP database (sqlite quick_check: {ok})")


def set_aside_corrupt_database(db_path: str | os.PathLike) -> Path | None:
    """If the database is corrupt, rename it to ``colmap.db.corrupt-<time>`` (kept, never deleted).

    Returns the new path, or None when the database is fine or absent.
    """
    db_path = Path(db_path)
    try:
        check_database(db_path)
        return None
    except DatabaseError as exc:
        stamp = time.strftime("%Y%m%dT%H%M%S")
        aside = db_path.with_name(f"{db_path.name}.corrupt-{stamp}")
        os.replace(db_path, aside)
        log.warning("%s; moved it to %s and starting a new database", exc, aside.name)
        return aside


def database_images(db_path: str | os.PathLike) -> dict[str, int]:
    """Map of image name -> COLMAP image_id of every image in the database ({} when it does not exist)."""
    db_path = Path(db_path)
    if not db_path.exists():
        return {}
    pycolmap = _pycolmap()
    try:
        with pycolmap.Database.open(str(db_path)) as db:
            return {im.name: int(im.image_id) for im in db.read_all_images()}
    except RuntimeError as exc:
        raise DatabaseError(f"{db_path}: cannot read the COLMAP database ({exc})") from exc


def keypoint_counts(db_path: str | os.PathLike) -> dict[str, int]:
    """Number of SIFT keypoints stored per image name."""
    pycolmap = _pycolmap()
    with pycolmap.Database.open(str(db_path)) as db:
        return {im.name: int(db.num_keypoints_for_image(im.image_id)) if db.exists_keypoints(im.image_id) else 0
                for im in db.read_all_images()}


# -- extraction -----------------------------------------------------------------------------------------
def _write_upright_copy(src: Path, dst: Path, quality: int) -> None:
    pixels = read_image(src)
    with atomic_path(dst, suffix=".jpg") as tmp:
        Image.fromarray(pixels).save(tmp, format="JPEG", quality=quality)


def extract_features(project: Project, catalog: pd.DataFrame, options: FeatureOptions | None = None,
                     ) -> ExtractionReport:
    """Extract SIFT into ``project.colmap_db`` for the catalog images not yet in it.

    Images missing from disk or that cannot be decoded are skipped and reported (``report.skipped``), never
    fatal. Returns an :class:`ExtractionReport`.
    """
    options = options or FeatureOptions()
    pycolmap = _pycolmap()
    t0 = time.perf_counter()
    report = ExtractionReport()
    names = colmap_names(catalog)
    present = database_images(project.colmap_db)
    images_dir = project.images_dir
    direct: list[str] = []
    converted: list[str] = []
    id_of_name = {}
    for image_id, image in zip(catalog["image_id"], catalog["image"], strict=True):
        name = names[image_id]
        id_of_name[name] = int(image_id)
        if name in present:
            report.already.append(int(image_id))
            continue
        src = images_dir / image
        if not src.is_file():
            report.skipped[int(image_id)] = f"{src}: file not found (deleted since ingest?)"
            continue
        if name.endswith(UPRIGHT_SUFFIX):
            dst = project.colmap_images_dir / name
            if not dst.exists():
                try:
                    _write_upright_copy(src, dst, options.upright_quality)
                    report.converted += 1
                except ImageReadError as exc:
                    report.skipped[int(image_id)] = str(exc)
                    continue
            converted.append(name)
        else:
            direct.append(name)

    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = options.max_image_size
    extraction.num_threads = options.num_threads
    extraction.sift.max_num_features = options.max_features
    extraction.sift.first_octave = options.first_octave
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = options.camera_model
    for root, batch in ((images_dir, direct), (project.colmap_images_dir, converted)):
        if not batch:
            continue
        project.root.mkdir(parents=True, exist_ok=True)
        pycolmap.extract_features(str(project.colmap_db), str(root), image_names=batch,
                                  camera_mode=pycolmap.CameraMode.PER_IMAGE, reader_options=reader,
                                  extraction_options=extraction, device=pycolmap.Device.cpu)
    now = database_images(project.colmap_db)
    for name in direct + converted:
        if name in now:
            report.extracted.append(id_of_name[name])
        else:  # COLMAP logs and skips files it cannot decode
            report.skipped[id_of_name[name]] = f"{name}: COLMAP could not read the image"
    report.seconds = time.perf_counter() - t0
    return report


# -- matching -------------------------------------------------------------------------------------------
def tried_pairs(db_path: str | os.PathLike) -> set[tuple[int, int]]:
    """COLMAP image_id pairs (i < j) that already have a match entry (possibly empty) in the database."""
    if not Path(db_path).exists():
        return set()
    pycolmap = _pycolmap()
    con = sqlite3.connect(f"file:{db_path}?mode=ro", uri=True)
    try:
        # read straight from SQLite: pycolmap's read_all_matches leaves out the empty entries
        pair_ids = [r[0] for r in con.execute("SELECT pair_id FROM matches")]
    except sqlite3.OperationalError:  # a fresh database without tables yet
        pair_ids = []
    finally:
        con.close()
    return {tuple(int(v) for v in pycolmap.pair_id_to_image_pair(int(p))) for p in pair_ids}


def match_pairs(project: Project, name_pairs: Sequence[tuple[str, str]], options: MatchOptions | None = None,
                ) -> MatchReport:
    """Match and verify ``name_pairs`` (COLMAP names) that the database has not tried yet.

    The pairs go to ``project.pairs_txt`` (COLMAP's imported-pairs format) and through
    ``pycolmap.match_image_pairs``. Pairs with no matches get an empty entry so they are not retried.
    """
    options = options or MatchOptions()
    pycolmap = _pycolmap()
    t0 = time.perf_counter()
    ids = database_images(project.colmap_db)
    done = tried_pairs(project.colmap_db)
    todo = []
    for a, b in name_pairs:
        if a not in ids or b not in ids or a == b:
            continue
        key = (min(ids[a], ids[b]), max(ids[a], ids[b]))
        if key in done:
            continue
        done.add(key)
        todo.append((a, b, key))
    report = MatchReport(requested=len(name_pairs), matched=len(todo))
    if todo:
        atomic_write_text(project.pairs_txt, "".join(f"{a} {b}\n" for a, b, _ in todo))
        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads = options.num_threads
        matching.max_num_matches = options.max_num_matches
        pairing = pycolmap.ImportedPairingOptions()
        pairing.match_list_path = str(project.pairs_txt)
        verification = pycolmap.TwoViewGeometryOptions()
        verification.min_num_inliers = options.min_num_inliers
        verification.ransac.max_error = options.max_error
        pycolmap.match_image_pairs(str(project.colmap_db), matching_options=matching, pairing_options=pairing,
                                   verification_options=verification, device=pycolmap.Device.cpu)
        after = tried_pairs(project.colmap_db)
        empty = np.zeros((0, 2), dtype=np.uint32)
        with pycolmap.Database.open(str(project.colmap_db)) as db:
            for _, _, (i, j) in todo:
                if (i, j) not in after and not db.exists_matches(i, j):
                    db.write_matches(i, j, empty)
    report.seconds = time.perf_counter() - t0
    return report


def _to_opencv_h(h_colmap: np.ndarray) -> np.ndarray:
    h = OPENCV_FROM_COLMAP @ np.asarray(h_colmap, dtype=np.float64) @ COLMAP_FROM_OPENCV
    return h / h[2, 2]


def read_pair_geometries(db_path: str | os.PathLike, id_of_name: dict[str, int]) -> pd.DataFrame:
    """Verified two-view geometries of every matched pair between images in ``id_of_name``.

    Parameters
    ----------
    db_path : path
        The COLMAP database.
    id_of_name : dict
        COLMAP name -> catalog image_id; pairs with other images are ignored.

    Returns
    -------
    DataFrame
        One row per verified pair: ``image_id1 < image_id2``, ``config`` (COLMAP's configuration name),
        ``inliers``, ``is_homography`` and ``h0..h8`` (image_id1 -> image_id2, OpenCV pixels; NaN when COLMAP
        gave no homography).
    """
    pycolmap = _pycolmap()
    rows = []
    with pycolmap.Database.open(str(db_path)) as db:
        cid_to_iid = {int(im.image_id): id_of_name[im.name] for im in db.read_all_images() if im.name in id_of_name}
        pair_ids, geoms = db.read_two_view_geometries()
        for pid, g in zip(pair_ids, geoms, strict=True):
            c1, c2 = (int(v) for v in pycolmap.pair_id_to_image_pair(int(pid)))
            if c1 not in cid_to_iid or c2 not in cid_to_iid:
                continue
            i1, i2 = cid_to_iid[c1], cid_to_iid[c2]
            config = pycolmap.TwoViewGeometryConfiguration(int(g.config)).name
            h = np.full((3, 3), np.nan)
            if g.H is not None and config in HOMOGRAPHY_CONFIGS and abs(g.H[2, 2]) > 0:
                h = _to_opencv_h(g.H)
            if i1 > i2:
                h = np.linalg.inv(h) if np.isfinite(h).all() else h
                h = h / h[2, 2] if np.isfinite(h).all() else h
                i1, i2 = i2, i1
            rows.append((i1, i2, config, len(g.inlier_matches), config in HOMOGRAPHY_CONFIGS, *h.ravel()))
    cols = ["image_id1", "image_id2", "config", "inliers", "is_homography"] + [f"h{k}" for k in range(9)]
    df = pd.DataFrame(rows, columns=cols)
    return df.astype({"image_id1": "int64", "image_id2": "int64", "inliers": "int64"})


def read_inlier_points(db_path: str | os.PathLike, id_of_name: dict[str, int],
                       pairs: Iterable[tuple[int, int]], max_per_pair: int = 100, seed: int = 0,
                       max_error: float = 4.0) -> dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]:
    """Verified inlier correspondences of ``pairs`` (catalog image_ids), in OpenCV pixel coordinates.

    Only matches within ``max_error`` pixels of the pair's own homography are kept. Returns
    ``{(id1, id2): (points1, points2)}`` with (n, 2) float64 arrays, at most ``max_per_pair`` each
    (a seeded uniform subsample, so runs are repeatable).
    """
    pycolmap = _pycolmap()
    rng = np.random.default_rng(seed)
    out: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
    keypoints: dict[int, np.ndarray] = {}
    with pycolmap.Database.open(str(db_path)) as db:
        cid_of_iid = {id_of_name[im.name]: int(im.image_id) for im in db.read_all_images() if im.name in id_of_name}

        def kp(cid: int) -> np.ndarray:
            if cid not in keypoints:
                keypoints[cid] = np.asarray(db.read_keypoints(cid))[:, :2].astype(np.float64) - 0.5
            return keypoints[cid]

        for a, b in pairs:
            if a not in cid_of_iid or b not in cid_of_iid:
                continue
            ca, cb = cid_of_iid[a], cid_of_iid[b]
            g = db.read_two_view_geometry(ca, cb)  # inlier_matches come back in the asked order
            m = np.asarray(g.inlier_matches)
            if len(m) == 0 or g.H is None:
                continue
            pa, pb = kp(ca)[m[:, 0]], kp(cb)[m[:, 1]]
            # COLMAP's inlier list can hold matches that fit its F/E model but not the homography (measured:
            # residuals of thousands of pixels on synthetic rotations); keep the homography's own inliers
            h = _to_opencv_h(g.H)
            t = np.c_[pa, np.ones(len(pa))] @ h.T
            with np.errstate(divide="ignore", invalid="ignore"):
                err = np.linalg.norm(t[:, :2] / t[:, 2:] - pb, axis=1)
            keep = np.flatnonzero(np.isfinite(err) & (err <= max_error))
            if len(keep) == 0:
                continue
            if len(keep) > max_per_pair:
                keep = np.sort(rng.choice(keep, max_per_pair, replace=False))
            out[(a, b)] = (pa[keep], pb[keep])
    return out
