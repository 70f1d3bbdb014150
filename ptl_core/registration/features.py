"""SIFT features, matching and two-view verification through pycolmap, kept in a COLMAP database.

The database (``PROJECT/colmap.db``) is a real COLMAP SQLite file, so COLMAP's own tools can open it (with
``--image_path PROJECT/colmap_images``). COLMAP knows each image by a name of ours that it cannot misread
(COLMAP splits ``pairs.txt`` at spaces, and its text files cannot hold names that are not UTF-8): the catalog's
``image_id``, e.g. ``17.jpg``. ``PROJECT/colmap_images/`` holds every image under that name:

- ``<image_id><ext>``: a link to the photo (a hard link or a copy where the system has no symbolic links);
- ``<image_id>.upright.jpg``: an upright copy, for HEIC/HEIF files (COLMAP cannot decode them) and images whose
  EXIF Orientation is not 1 (COLMAP would see them sideways);
- ``<image_id>.small.jpg``: for photos over ``LARGE_PHOTO_PIXELS`` (phones' 50-200 MP modes), an upright copy
  already at the size SIFT works at (``max_image_size``), read by Pillow at a reduced JPEG scale. COLMAP would
  decode the full photo first (600 MB of pixels for 200 MP, tens of seconds); after extraction the keypoints and
  the camera are scaled back to the photo's own pixels, as COLMAP does for the images it downsamples itself.

The user's names stay everywhere else (catalog, tables, widgets). A database made by an earlier version, which
named images by their catalog ``image`` (``<image>.upright.jpg`` for copies), is renamed in place on first use,
in one SQLite transaction: features and matches are kept, nothing is extracted again, and the register summary
says so. The naming is recorded in the database's own table ``ptl_meta``.

Only images missing from the database are extracted and only pairs not yet tried are matched, so adding
sessions to a project later costs only the new work. Pairs that were tried and gave no matches are recorded
with an empty match list, which makes COLMAP (and us) skip them next time too. An image whose photo is no longer
on disk is left out (and named), even when its features are in the database.

What the database holds is read back by :mod:`.database`, which converts COLMAP's pixel convention to OpenCV's.
"""

from __future__ import annotations

import logging
import os
import shutil
import sqlite3
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import pandas as pd
from PIL import Image

from ..crashinfo import at
from ..images import HEIF_SUFFIXES, ImageReadError, read_image
from ..options import require
from ..project import Project, atomic_path, atomic_write_text, disk_full_as_error
from .database import database_images, images_with_features, load_pycolmap, tried_pairs
from .pairs import matching_order

log = logging.getLogger(__name__)

UPRIGHT_SUFFIX = ".upright.jpg"
SMALL_SUFFIX = ".small.jpg"
LARGE_PHOTO_PIXELS = 30_000_000  # above this, SIFT reads a downscaled copy (see the module docstring)
NAMING = "image_id"  # what ptl_meta records: names are <image_id>.<ext>
EXTRACTORS = ("colmap", "opencv")
EXTRACTOR_LABELS = {"opencv": "OpenCV", "colmap": "COLMAP"}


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
        SIFT's first octave; -1 (COLMAP's default) upsamples once. 0 is about 3x faster with half the keypoints
        and, measured, too imprecise for 2 px (COLMAP's extractor only: OpenCV's always upsamples).
    peak_threshold : float
        SIFT's contrast threshold of a keypoint (COLMAP's default 0.02 / 3); lower keeps fainter ones.
    extractor : str
        Whose SIFT: ``"colmap"`` (COLMAP's own, the default) or ``"opencv"`` (``cv2.SIFT`` with its precise
        upscaling, one image a thread). Measured on 2 cores (``benchmarks/extractor.py``): OpenCV's extracts
        in 0.28-0.31x the time and its matching takes 0.70-0.73x (fewer keypoints); on the synthetic street it
        is about as accurate (every session within 2 px at 281 and 998 photos), on the real Adobe panoramas
        mixed (yard 2.37 against 1.68 px), so COLMAP's stays the default. The two describe keypoints
        differently, so a database keeps the extractor it was started with (recorded in its ``ptl_meta``); a
        database of an earlier version, which has no record, holds COLMAP's.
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
    peak_threshold: float = 0.02 / 3
    extractor: str = "colmap"
    camera_model: str = "SIMPLE_RADIAL"
    num_threads: int = -1
    upright_quality: int = 95

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the first option with a bad value."""
        require(self.max_image_size > 0, self, "max_image_size", "a positive number of pixels")
        require(self.max_features > 0, self, "max_features", "a positive count")
        require(self.peak_threshold > 0, self, "peak_threshold", "a positive contrast")
        require(self.extractor in EXTRACTORS, self, "extractor", f"one of {', '.join(EXTRACTORS)}")
        require(self.extractor == "colmap" or self.first_octave == -1, self, "first_octave",
                "-1 with OpenCV's SIFT (it always upsamples); use extractor='colmap' for other octaves")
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
    random_seed : int
        Seed of each pair's RANSAC, so a pair verifies the same way whichever thread, process or cluster
        worker runs it (repeatable registrations); -1 lets COLMAP draw a new one every time.
    homography_only : bool
        Verify each pair with a homography alone (COLMAP's ``force_H_use``). The graph's edges are homographies,
        so the essential and fundamental matrices COLMAP also estimates by default would only classify the pair:
        a pair whose E/F fit clearly beats its homography (parallax) would be left out of the graph. Measured:
        matching 0.73-0.79x the time on the synthetic street, as accurate, and on the Adobe panoramas every
        image of ``yard`` registered (9 against 6). False restores COLMAP's full classification.
    """

    max_num_matches: int = 16384
    min_num_inliers: int = 15
    max_error: float = 4.0
    num_threads: int = -1
    random_seed: int = 0
    homography_only: bool = True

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
    renamed: int = 0  # images of an earlier version's database renamed to today's names
    extractor: str = ""  # whose SIFT described the images extracted now
    extractor_kept: str | None = None  # the database's extractor, used instead of the one asked for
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


def is_large_photo(width: float, height: float) -> bool:
    """True for photos SIFT reads from a downscaled copy (more than ``LARGE_PHOTO_PIXELS``)."""
    return float(width) * float(height) > LARGE_PHOTO_PIXELS


def colmap_name(image_id: int, image: str, orientation: int = 1, fmt: str = "", width: float = 0,
                height: float = 0) -> str:
    """The name of one catalog image in the COLMAP database and in ``colmap_images/`` (module docstring)."""
    if is_large_photo(width, height):
        return f"{int(image_id)}{SMALL_SUFFIX}"
    if needs_upright_copy(image, orientation, fmt):
        return f"{int(image_id)}{UPRIGHT_SUFFIX}"
    suffix = Path(image).suffix.lower()
    return f"{int(image_id)}{suffix if suffix.isascii() else '.img'}"


def _column(catalog: pd.DataFrame, name: str, default) -> pd.Series:
    return catalog[name].fillna(default) if name in catalog else pd.Series(default, index=catalog.index)


def colmap_names(catalog: pd.DataFrame) -> pd.Series:
    """The name each catalog image has in the COLMAP database, indexed by image_id."""
    names = [colmap_name(i, img, o, f, w, h) for i, img, o, f, w, h in zip(
        catalog["image_id"], catalog["image"], _column(catalog, "orientation", 1), _column(catalog, "format", ""),
        _column(catalog, "width", 0), _column(catalog, "height", 0), strict=True)]
    return pd.Series(names, index=catalog["image_id"].to_numpy(), name="colmap_name")


def legacy_colmap_names(catalog: pd.DataFrame) -> pd.Series:
    """The names an earlier version gave the images in the database: the catalog ``image`` (``+ .upright.jpg``
    for the upright copies), indexed by image_id."""
    names = [img + UPRIGHT_SUFFIX if needs_upright_copy(img, o, f) else img
             for img, o, f in zip(catalog["image"], _column(catalog, "orientation", 1),
                                  _column(catalog, "format", ""), strict=True)]
    return pd.Series(names, index=catalog["image_id"].to_numpy(), name="legacy_name")


def _read_meta(con: sqlite3.Connection, key: str) -> str | None:
    """``ptl_meta``'s value of ``key``, or None (no such row, or no such table: an older or fresh database)."""
    try:
        row = con.execute("SELECT value FROM ptl_meta WHERE key = ?", (key,)).fetchone()
    except sqlite3.OperationalError:
        return None
    return row[0] if row else None


def _write_meta(con: sqlite3.Connection, key: str, value: str) -> None:
    con.execute("CREATE TABLE IF NOT EXISTS ptl_meta (key TEXT PRIMARY KEY NOT NULL, value TEXT)")
    con.execute("INSERT OR REPLACE INTO ptl_meta (key, value) VALUES (?, ?)", (key, value))


def database_naming(db_path: str | os.PathLike) -> str | None:
    """The naming recorded in the database (``"image_id"``), or None for a database without ``ptl_meta``."""
    con = sqlite3.connect(f"file:{db_path}?mode=ro", uri=True, timeout=5)
    try:
        return _read_meta(con, "names")
    finally:
        con.close()


def _record_naming(con: sqlite3.Connection) -> None:
    _write_meta(con, "names", NAMING)


def migrate_database_names(project: Project, catalog: pd.DataFrame) -> int:
    """Rename the images of a database made by an earlier version to today's names (module docstring).

    Runs once per database (it records the naming in ``ptl_meta``); a database that has it, or none, is left
    alone. Returns how many images were renamed. The renaming is one SQLite transaction: it happens whole or not
    at all. Old upright copies in ``colmap_images/`` are moved to their new names too.
    """
    db = project.colmap_db
    if not db.exists() or database_naming(db) == NAMING:
        return 0
    new, old = colmap_names(catalog), legacy_colmap_names(catalog)
    con = sqlite3.connect(str(db), timeout=5)
    try:
        try:
            in_db = {name: int(i) for i, name in con.execute("SELECT image_id, name FROM images")}
        except sqlite3.OperationalError:  # an empty database (no tables yet)
            in_db = {}
        plan = [(in_db[old[i]], old[i], new[i]) for i in new.index if old[i] in in_db and old[i] != new[i]]
        moving = {cid for cid, _, _ in plan}
        targets = {to for _, _, to in plan}
        # an image of no catalog row (a photo deleted from the catalog) whose name is one of the new names
        strays = [(cid, name, f"{name}.unused-{cid}") for name, cid in in_db.items()
                  if cid not in moving and name in targets]
        with con:  # one transaction: all renamed, or none
            for cid, _, _ in plan + strays:  # through unique temporary names, so no two names ever collide
                con.execute("UPDATE images SET name = ? WHERE image_id = ?", (f"__ptl_renaming_{cid}", cid))
            for cid, _, to in plan + strays:
                con.execute("UPDATE images SET name = ? WHERE image_id = ?", (to, cid))
            _record_naming(con)
    finally:
        con.close()
    for _, name, to in plan:  # upright copies of the earlier version, by their old names
        src = project.colmap_images_dir / name
        if name.endswith(UPRIGHT_SUFFIX) and src.is_file():
            os.replace(src, project.colmap_images_dir / to)
    if plan:
        log.info("%s: renamed %d images to the image-id naming (features kept)", db, len(plan))
    return len(plan)


def _link(src: Path, dst: Path) -> None:
    """``dst`` -> ``src`` as a symbolic link; a hard link or a copy where the system allows no symbolic links."""
    if dst.is_symlink() or dst.exists():
        if dst.is_symlink() and Path(os.readlink(dst)) == src:
            return
        dst.unlink()
    dst.parent.mkdir(parents=True, exist_ok=True)
    try:
        os.symlink(src, dst)
    except OSError:
        try:
            os.link(src, dst)
        except OSError:
            shutil.copyfile(src, dst)


# -- extraction -----------------------------------------------------------------------------------------
def _write_copy(src: Path, dst: Path, quality: int, max_size: int | None = None) -> tuple[int, int]:
    pixels = read_image(src, max_size=max_size)
    with atomic_path(dst, suffix=".jpg") as tmp:
        Image.fromarray(pixels).save(tmp, format="JPEG", quality=quality)
    return pixels.shape[1], pixels.shape[0]


def _rescale_to_photo(db_path: Path, cid: int, width: int, height: int) -> bool:
    """Scale one image's keypoints and camera from its downscaled copy to the photo's ``width`` x ``height``.

    Idempotent: the camera's size tells whether it was done (keypoints and camera change in one transaction).
    Returns whether anything changed.
    """
    pycolmap = load_pycolmap()
    with pycolmap.Database.open(str(db_path)) as db:
        image = db.read_image(cid)
        camera = db.read_camera(image.camera_id)
    if (camera.width, camera.height) == (width, height):
        return False
    sx, sy = width / camera.width, height / camera.height
    camera.rescale(width, height)
    con = sqlite3.connect(str(db_path), timeout=5)
    try:
        with con:
            row = con.execute("SELECT rows, cols, data FROM keypoints WHERE image_id = ?", (cid,)).fetchone()
            if row is not None and row[0]:
                kp = np.frombuffer(row[2], dtype=np.float32).reshape(row[0], row[1]).copy()
                # COLMAP's FeatureKeypoint::Rescale: positions (pixel-corner convention) and the affine shape
                kp[:, 0] *= sx
                kp[:, 1] *= sy
                if kp.shape[1] >= 6:
                    kp[:, [2, 4]] *= sx
                    kp[:, [3, 5]] *= sy
                elif kp.shape[1] == 4:
                    kp[:, 2] *= (sx + sy) / 2  # scale, orientation
                con.execute("UPDATE keypoints SET data = ? WHERE image_id = ?", (kp.tobytes(), cid))
            con.execute("UPDATE cameras SET width = ?, height = ?, params = ? WHERE camera_id = ?",
                        (int(width), int(height), np.asarray(camera.params, np.float64).tobytes(),
                         int(image.camera_id)))
    finally:
        con.close()
    return True


def colmap_extract(db_path: str | os.PathLike, image_dir: str | os.PathLike, names: Sequence[str],
                   options: FeatureOptions, num_threads: int | None = None) -> None:
    """COLMAP's SIFT extraction of ``names`` (in ``image_dir``) into the database ``db_path``, one camera each.

    ``num_threads`` overrides ``options.num_threads`` (a cluster's task gives its share of the cores).
    """
    pycolmap = load_pycolmap()
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = options.max_image_size
    extraction.num_threads = options.num_threads if num_threads is None else num_threads
    extraction.sift.max_num_features = options.max_features
    extraction.sift.first_octave = options.first_octave
    extraction.sift.peak_threshold = options.peak_threshold
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = options.camera_model
    pycolmap.extract_features(str(db_path), str(image_dir), image_names=list(names),
                              camera_mode=pycolmap.CameraMode.PER_IMAGE, reader_options=reader,
                              extraction_options=extraction, device=pycolmap.Device.cpu)


def _sift_of_file(path: Path, options: FeatureOptions) -> tuple[np.ndarray, np.ndarray] | None:
    """OpenCV SIFT of one image file in COLMAP's form: (n, 6) keypoints and (n, 128) uint8 descriptors.

    Keypoints are in COLMAP's pixel convention (top-left pixel corner at (0, 0)) and in the file's pixels, also
    when detection ran on a copy scaled to ``max_image_size`` (as COLMAP's extractor does). Descriptors are
    RootSIFT scaled to bytes as COLMAP stores its own (its default L1-root normalisation). None when the file
    cannot be decoded.
    """
    import cv2

    # the file's pixels as stored: COLMAP ignores EXIF orientation too (rotated photos get upright copies)
    gray = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE | cv2.IMREAD_IGNORE_ORIENTATION)
    if gray is None:
        return None
    h, w = gray.shape
    scale = min(1.0, options.max_image_size / max(h, w))
    if scale < 1.0:
        gray = cv2.resize(gray, (max(1, round(w * scale)), max(1, round(h * scale))), interpolation=cv2.INTER_AREA)
    sx, sy = w / gray.shape[1], h / gray.shape[0]
    # OpenCV divides the contrast threshold by the 3 layers an octave; COLMAP's peak threshold is already divided
    sift = cv2.SIFT_create(nfeatures=options.max_features, contrastThreshold=3 * options.peak_threshold,
                           enable_precise_upscale=True)
    points, desc = sift.detectAndCompute(gray, None)
    n = len(points)
    if n == 0 or desc is None:
        return np.zeros((0, 6), np.float32), np.zeros((0, 128), np.uint8)
    xy = np.array([p.pt for p in points], np.float64) + 0.5  # OpenCV's centre convention to COLMAP's corner
    size = np.array([p.size for p in points], np.float64) / 2  # OpenCV's size is a diameter
    angle = -np.deg2rad([p.angle for p in points])  # OpenCV's angle turns the other way (y down)
    kp = np.empty((n, 6), np.float32)
    kp[:, 0], kp[:, 1] = xy[:, 0] * sx, xy[:, 1] * sy
    kp[:, 2], kp[:, 3] = size * np.cos(angle) * sx, -size * np.sin(angle) * sx
    kp[:, 4], kp[:, 5] = size * np.sin(angle) * sy, size * np.cos(angle) * sy
    desc = desc.astype(np.float32)
    desc = np.sqrt(desc / np.maximum(desc.sum(axis=1, keepdims=True), 1e-12))
    return kp, np.minimum(np.round(512 * desc), 255).astype(np.uint8)


def opencv_extract(db_path: str | os.PathLike, image_dir: str | os.PathLike, names: Sequence[str],
                   options: FeatureOptions, num_threads: int | None = None) -> None:
    """OpenCV's SIFT of ``names`` (in ``image_dir``) into the database ``db_path``, one camera each.

    The images, cameras (from EXIF, as COLMAP's extractor makes them), rigs and frames come from COLMAP's own
    image reader (``pycolmap.import_images``); the keypoints and descriptors from ``cv2.SIFT``, one image per
    thread (OpenCV releases the GIL). A file COLMAP cannot read is left out of the database, as COLMAP's
    extraction does; one OpenCV cannot decode is stored without features (named in the log). ``num_threads``
    overrides ``options.num_threads`` (-1: all cores).
    """
    from concurrent.futures import ThreadPoolExecutor

    import cv2

    pycolmap = load_pycolmap()
    if not Path(db_path).exists():
        pycolmap.Database.open(str(db_path)).close()  # import_images wants the file to exist
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = options.camera_model
    pycolmap.import_images(str(db_path), str(image_dir), pycolmap.CameraMode.PER_IMAGE, list(names), reader)
    wanted = set(names)
    with pycolmap.Database.open(str(db_path)) as db:
        todo = [(im.name, im.image_id) for im in db.read_all_images()
                if im.name in wanted and not db.exists_keypoints(im.image_id)]
    threads = options.num_threads if num_threads is None else num_threads
    if threads is None or threads <= 0:
        threads = os.cpu_count() or 1
    image_dir = Path(image_dir)
    before = cv2.getNumThreads()
    cv2.setNumThreads(1)  # one image a thread: OpenCV's own threads inside each would oversubscribe the cores
    try:
        with ThreadPoolExecutor(max(1, threads)) as pool, pycolmap.Database.open(str(db_path)) as db:
            features = pool.map(lambda item: _sift_of_file(image_dir / item[0], options), todo)
            for (name, cid), result in zip(todo, features, strict=True):
                if result is None:  # COLMAP's reader took it: keep it, featureless (it will match nothing)
                    log.warning("%s: OpenCV could not decode the image; stored without features", image_dir / name)
                    result = np.zeros((0, 6), np.float32), np.zeros((0, 128), np.uint8)
                kp, desc = result
                db.write_keypoints(cid, kp)
                db.write_descriptors(cid, pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.SIFT, desc))
    finally:
        cv2.setNumThreads(before)


def database_extractor(db_path: str | os.PathLike) -> str | None:
    """Whose SIFT the database's features are (``ptl_meta``'s ``extractor``): ``"colmap"`` for a database with
    features but no record (an earlier version's), None for one without features."""
    if not Path(db_path).exists():
        return None
    con = sqlite3.connect(f"file:{db_path}?mode=ro", uri=True, timeout=5)
    try:
        recorded = _read_meta(con, "extractor")
        if recorded:
            return recorded
        try:
            has = con.execute("SELECT 1 FROM keypoints WHERE rows > 0 LIMIT 1").fetchone()
        except sqlite3.OperationalError:  # no tables yet
            has = None
        return "colmap" if has else None
    finally:
        con.close()


def sift_extract(db_path: str | os.PathLike, image_dir: str | os.PathLike, names: Sequence[str],
                 options: FeatureOptions, num_threads: int | None = None) -> None:
    """SIFT of ``names`` into ``db_path`` by ``options.extractor`` (:func:`opencv_extract` or
    :func:`colmap_extract`)."""
    extract = opencv_extract if options.extractor == "opencv" else colmap_extract
    extract(db_path, image_dir, names, options, num_threads=num_threads)


def colmap_match(db_path: str | os.PathLike, pairs_txt: str | os.PathLike, options: MatchOptions,
                 num_threads: int | None = None) -> None:
    """COLMAP's matching and two-view verification of the pairs listed in ``pairs_txt`` (``name1 name2`` lines)."""
    pycolmap = load_pycolmap()
    matching = pycolmap.FeatureMatchingOptions()
    matching.num_threads = options.num_threads if num_threads is None else num_threads
    matching.max_num_matches = options.max_num_matches
    pairing = pycolmap.ImportedPairingOptions()
    pairing.match_list_path = str(pairs_txt)
    verification = pycolmap.TwoViewGeometryOptions()
    verification.min_num_inliers = options.min_num_inliers
    verification.ransac.max_error = options.max_error
    verification.ransac.random_seed = options.random_seed
    verification.force_H_use = options.homography_only
    pycolmap.match_image_pairs(str(db_path), matching_options=matching, pairing_options=pairing,
                               verification_options=verification, device=pycolmap.Device.cpu)


def extract_features(project: Project, catalog: pd.DataFrame, options: FeatureOptions | None = None,
                     extractor: Callable | None = None) -> ExtractionReport:
    """Extract SIFT into ``project.colmap_db`` for the catalog images not yet in it.

    Images missing from disk (deleted since ingest, even when their features are in the database) or that
    cannot be decoded are skipped and reported (``report.skipped``), never fatal. ``extractor(db, image_dir,
    names, options)`` does the extraction itself (default :func:`sift_extract` in this process; a cluster's
    in :mod:`ptl_core.distributed`). Returns an :class:`ExtractionReport`.
    """
    options = options or FeatureOptions()
    t0 = time.perf_counter()
    report = ExtractionReport()
    fresh = not project.colmap_db.exists()
    existing = database_extractor(project.colmap_db)
    if existing is not None and existing != options.extractor:
        # descriptors of two extractors do not match each other: new photos are described as the old ones
        report.extractor_kept = existing
        options = replace(options, extractor=existing)
    report.extractor = options.extractor
    report.renamed = migrate_database_names(project, catalog)
    names = colmap_names(catalog)
    # an image row without keypoints is an extraction cut short (OpenCV's writes the rows first): done again
    present = images_with_features(project.colmap_db)
    links = project.colmap_images_dir
    batch: list[str] = []
    large: dict[str, tuple[int, int]] = {}
    catalog_image: dict[str, str] = {}
    id_of_name = {}
    for image_id, image in zip(catalog["image_id"], catalog["image"], strict=True):
        name = names[image_id]
        id_of_name[name] = int(image_id)
        src = project.image_path(image)
        if not src.is_file():
            report.skipped[int(image_id)] = f"{image}: file not found (deleted since ingest?)"
            continue
        if name.endswith(SMALL_SUFFIX):
            row = catalog.loc[catalog["image_id"] == image_id].iloc[0]
            large[name] = (int(row["width"]), int(row["height"]))
        if name in present:
            report.already.append(int(image_id))
            continue
        catalog_image[name] = image
        dst = links / name
        try:
            if name.endswith(SMALL_SUFFIX):
                at(f"register: reading {image!r}", _write_copy, src, dst, options.upright_quality,
                   options.max_image_size)
                report.converted += 1
            elif name.endswith(UPRIGHT_SUFFIX):
                if not dst.exists():
                    at(f"register: reading {image!r}", _write_copy, src, dst, options.upright_quality)
                    report.converted += 1
            else:
                _link(src.resolve(), dst)
        except ImageReadError as exc:
            report.skipped[int(image_id)] = str(exc).replace(str(src), image)
            continue
        batch.append(name)

    if batch:
        if report.extractor_kept:
            log.info("%s holds %s's SIFT features: the %d new images are extracted with it too, so that they "
                     "match (move the database aside to extract everything again)", project.colmap_db,
                     EXTRACTOR_LABELS[report.extractor_kept], len(batch))
        project.root.mkdir(parents=True, exist_ok=True)
        with disk_full_as_error(project.colmap_db):
            at(f"register: {EXTRACTOR_LABELS[options.extractor]} SIFT extraction of {len(batch)} images "
               f"({batch[0]} = {catalog_image[batch[0]]!r}{', ...' if len(batch) > 1 else ''}) into "
               f"{project.colmap_db}",
               extractor or sift_extract, project.colmap_db, links, batch, options)
    now = database_images(project.colmap_db)
    for name in batch:
        if name in now:
            report.extracted.append(id_of_name[name])
        else:  # COLMAP logs and skips files it cannot decode
            image_id = id_of_name[name]
            image = catalog.loc[catalog["image_id"] == image_id, "image"].iloc[0]
            report.skipped[image_id] = f"{image}: COLMAP could not read the image"
    with disk_full_as_error(project.colmap_db):
        for name, (w, h) in large.items():  # also finishes a run killed between extraction and rescaling
            if name in now:
                _rescale_to_photo(project.colmap_db, now[name], w, h)
        record_extractor = existing is None and bool(batch)  # the first features decide the database's
        if (fresh or record_extractor) and project.colmap_db.exists():
            con = sqlite3.connect(str(project.colmap_db), timeout=5)
            try:
                with con:
                    if fresh:
                        _record_naming(con)
                    if record_extractor:
                        _write_meta(con, "extractor", options.extractor)
            finally:
                con.close()
    report.seconds = time.perf_counter() - t0
    return report


# -- matching -------------------------------------------------------------------------------------------
def match_pairs(project: Project, name_pairs: Sequence[tuple[str, str]], options: MatchOptions | None = None,
                matcher: Callable | None = None) -> MatchReport:
    """Match and verify ``name_pairs`` (COLMAP names) that the database has not tried yet.

    The pairs go to ``project.pairs_txt`` (COLMAP's imported-pairs format) and through
    ``pycolmap.match_image_pairs`` (:func:`colmap_match`), or to ``matcher(db, name_pairs, options)`` (a
    cluster's, :mod:`ptl_core.distributed`). Pairs with no matches get an empty entry so they are not retried.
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
        todo = [todo[k] for k in matching_order(np.array([key for _, _, key in todo]))]  # COLMAP's cache
        atomic_write_text(project.pairs_txt, "".join(f"{a} {b}\n" for a, b, _ in todo))
        with disk_full_as_error(project.colmap_db):
            if matcher is None:
                at(f"register: COLMAP matching of {len(todo)} pairs ({project.pairs_txt}) in {project.colmap_db}",
                   colmap_match, project.colmap_db, project.pairs_txt, options)
            else:
                at(f"register: matching {len(todo)} pairs ({project.pairs_txt}) on the cluster into "
                   f"{project.colmap_db}", matcher, project.colmap_db, [(a, b) for a, b, _ in todo], options)
        after = tried_pairs(project.colmap_db)
        empty = np.zeros((0, 2), dtype=np.uint32)
        with pycolmap.Database.open(str(project.colmap_db)) as db:
            for _, _, (i, j) in todo:
                if (i, j) not in after and not db.exists_matches(i, j):
                    db.write_matches(i, j, empty)
    report.seconds = time.perf_counter() - t0
    return report


