"""SIFT features, matching and two-view verification through pycolmap, kept in a COLMAP database.

The database (``PROJECT/colmap.db``) is a real COLMAP SQLite file, so COLMAP's own tools can open it.
Images are stored in it under their catalog ``image`` name when COLMAP can read them as they are; HEIC/HEIF
files (COLMAP cannot decode them) and images whose EXIF Orientation is not 1 (COLMAP would see them sideways)
are first written upright by :func:`ptl_core.images.read_image` into ``PROJECT/colmap_images/`` and stored
under ``<image>.upright.jpg``.

Only images missing from the database are extracted and only pairs not yet tried are matched, so adding
sessions to a project later costs only the new work. Pairs that were tried and gave no matches are recorded
with an empty match list, which makes COLMAP (and us) skip them next time too.

What the database holds is read back by :mod:`.database`, which converts COLMAP's pixel convention to OpenCV's.
"""

from __future__ import annotations

import logging
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd
from PIL import Image

from ..images import HEIF_SUFFIXES, ImageReadError, read_image
from ..options import require
from ..project import Project, atomic_path, atomic_write_text
from .database import database_images, load_pycolmap, tried_pairs

log = logging.getLogger(__name__)

UPRIGHT_SUFFIX = ".upright.jpg"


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

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the first option with a bad value."""
        require(self.max_image_size > 0, self, "max_image_size", "a positive number of pixels")
        require(self.max_features > 0, self, "max_features", "a positive count")
        require(1 <= self.upright_quality <= 100, self, "upright_quality", "a JPEG quality 1..100")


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

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the first option with a bad value."""
        require(self.max_num_matches > 0, self, "max_num_matches", "a positive count")
        require(self.min_num_inliers > 0, self, "min_num_inliers", "a positive count")
        require(self.max_error > 0, self, "max_error", "a positive number of pixels")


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
    pycolmap = load_pycolmap()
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
def match_pairs(project: Project, name_pairs: Sequence[tuple[str, str]], options: MatchOptions | None = None,
                ) -> MatchReport:
    """Match and verify ``name_pairs`` (COLMAP names) that the database has not tried yet.

    The pairs go to ``project.pairs_txt`` (COLMAP's imported-pairs format) and through
    ``pycolmap.match_image_pairs``. Pairs with no matches get an empty entry so they are not retried.
    """
    options = options or MatchOptions()
    pycolmap = load_pycolmap()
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


