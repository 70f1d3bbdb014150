"""Reading the COLMAP database (``PROJECT/colmap.db``): images, keypoint counts, tried pairs, verified geometries.

The one reader of the database that :mod:`.features` writes through pycolmap. It also checks the file (a
corrupt one is set aside, never deleted) and is the one place besides extraction that sees COLMAP's pixel
convention (top-left pixel *corner* at (0, 0)): everything it returns is in OpenCV's (top-left pixel *centre*
at (0, 0)): points shift by -0.5 and homographies become ``inv(T) @ H @ T`` with
``T = [[1, 0, .5], [0, 1, .5], [0, 0, 1]]`` (:func:`ptl_core.homography.opencv_from_colmap`).
"""

from __future__ import annotations

import json
import logging
import os
import sqlite3
import time
from collections import OrderedDict
from collections.abc import Iterable
from pathlib import Path

import numpy as np
import pandas as pd

from ..homography import H_COLS, apply_homography, normalize, opencv_from_colmap
from ..project import atomic_write_text

log = logging.getLogger(__name__)

HOMOGRAPHY_CONFIGS = ("PLANAR", "PANORAMIC", "PLANAR_OR_PANORAMIC")
KEYPOINT_CACHE_IMAGES = 512  # images whose keypoints read_inlier_points keeps at once (64 KB each at 4096)


class DatabaseError(RuntimeError):
    """The COLMAP database cannot be opened or read."""


def load_pycolmap():
    """pycolmap, with COLMAP's own logging cut to warnings and errors."""
    import pycolmap  # imported lazily: loading COLMAP costs ~0.5 s and is only needed here

    # COLMAP's INFO lines (one per image and pair) drown our own report; keep its warnings and errors
    pycolmap.logging.minloglevel = 0 if log.isEnabledFor(logging.DEBUG) else 1
    return pycolmap


class DatabaseUnreadable(DatabaseError):
    """The database may be intact but cannot be opened now (permissions, locked by another program, I/O)."""


# SQLite's primary result codes for a damaged file; anything else (busy, locked, cannot open, permission, I/O,
# read-only) says nothing about the file's contents
_CORRUPT_CODES = {"SQLITE_CORRUPT", "SQLITE_NOTADB", "SQLITE_FORMAT"}


def check_database(db_path: str | os.PathLike) -> None:
    """Raise DatabaseError naming the file when ``db_path`` exists but is not a readable SQLite database.

    :class:`DatabaseUnreadable` (a subclass) when the file cannot be opened or read now although it may be
    intact (no permission, locked by another program, an I/O error): such a file is never set aside. A file
    unchanged since :func:`record_database_checked` only has to answer a query; any other gets SQLite's
    ``quick_check``, and passing it is recorded.
    """
    db_path = Path(db_path)
    if not db_path.exists():
        return
    if not db_path.is_file():
        raise DatabaseUnreadable(f"{db_path}: is not a file; move it away to start a new database")
    if not os.access(db_path, os.R_OK | os.W_OK):
        raise DatabaseUnreadable(f"{db_path}: cannot open the COLMAP database (no permission to read and write "
                                 "it); it was left as it is")
    # quick_check reads every page (38 s for the 7.7 GB database of 10k photos, on every run); a file whose size,
    # mtime and inode are those recorded after the last check or the last run's own writes gets only the query
    unchanged = _stamp(db_path) == _recorded_stamp(db_path)
    try:
        con = sqlite3.connect(f"file:{db_path}?mode=ro", uri=True, timeout=2)
        try:
            ok = "ok" if unchanged else con.execute("PRAGMA quick_check").fetchone()[0]
            con.execute("SELECT count(*) FROM images").fetchone()
        finally:
            con.close()
    except sqlite3.Error as exc:
        code = getattr(exc, "sqlite_errorname", "") or ""
        text = str(exc).lower()
        corrupt = any(code.startswith(c) for c in _CORRUPT_CODES)
        if corrupt or "not a database" in text or "malformed" in text or "no such table" in text:
            raise DatabaseError(f"{db_path}: corrupt COLMAP database ({exc})") from exc
        raise DatabaseUnreadable(f"{db_path}: cannot read the COLMAP database now ({exc}; another program using "
                                 "it?); it was left as it is") from exc
    if ok != "ok":
        raise DatabaseError(f"{db_path}: corrupt COLMAP database (sqlite quick_check: {ok})")
    if not unchanged:
        record_database_checked(db_path)


def _stamp_path(db_path: Path) -> Path:
    return db_path.with_name(f".{db_path.name}.checked")


def _stamp(db_path: Path) -> dict | None:
    try:
        st = db_path.stat()
    except OSError:
        return None
    return {"size": st.st_size, "mtime_ns": st.st_mtime_ns, "inode": st.st_ino}


def _recorded_stamp(db_path: Path) -> dict | None:
    try:
        return json.loads(_stamp_path(db_path).read_text())
    except (OSError, ValueError):
        return None


def record_database_checked(db_path: str | os.PathLike) -> None:
    """Record that the database as it is now is sound: checked, or just written by this program's transactions.

    ``.colmap.db.checked`` beside it holds the file's size, mtime and inode. While they stay the same,
    :func:`check_database` skips SQLite's ``quick_check`` (it reads the whole file); any other change to the file
    (a copy, a truncation, another program's write) changes them and the next check is a full one.
    """
    db_path = Path(db_path)
    stamp = _stamp(db_path)
    if stamp is not None:
        atomic_write_text(_stamp_path(db_path), json.dumps(stamp) + "\n")


def set_aside_corrupt_database(db_path: str | os.PathLike) -> Path | None:
    """If the database is corrupt, rename it to ``colmap.db.corrupt-<time>`` (kept, never deleted).

    Returns the new path, or None when the database is fine or absent. A database that cannot be read now but
    may be intact raises :class:`DatabaseUnreadable` instead (nothing is moved or extracted again).
    """
    db_path = Path(db_path)
    try:
        check_database(db_path)
        return None
    except DatabaseUnreadable:
        raise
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
    # read-only SQLite, not pycolmap: its read-write open touches the file (the check record goes stale)
    try:
        con = sqlite3.connect(f"file:{db_path}?mode=ro", uri=True, timeout=5)
        try:
            return {str(name): int(i) for name, i in con.execute("SELECT name, image_id FROM images")}
        finally:
            con.close()
    except sqlite3.OperationalError as exc:
        if "no such table" in str(exc):  # an empty file: no images yet
            return {}
        raise DatabaseError(f"{db_path}: cannot read the COLMAP database ({exc})") from exc
    except sqlite3.DatabaseError as exc:
        raise DatabaseError(f"{db_path}: cannot read the COLMAP database ({exc})") from exc


def images_with_features(db_path: str | os.PathLike) -> set[str]:
    """Names of the images that have their keypoints stored (an image row alone is an extraction cut short)."""
    if not Path(db_path).exists():
        return set()
    con = sqlite3.connect(f"file:{db_path}?mode=ro", uri=True, timeout=5)
    try:
        return {name for (name,) in con.execute("SELECT name FROM images JOIN keypoints USING (image_id)")}
    except sqlite3.OperationalError:  # no tables yet
        return set()
    finally:
        con.close()


def keypoint_counts(db_path: str | os.PathLike) -> dict[str, int]:
    """Number of SIFT keypoints stored per image name."""
    pycolmap = load_pycolmap()
    with pycolmap.Database.open(str(db_path)) as db:
        return {im.name: int(db.num_keypoints_for_image(im.image_id)) if db.exists_keypoints(im.image_id) else 0
                for im in db.read_all_images()}


def tried_pairs(db_path: str | os.PathLike) -> set[tuple[int, int]]:
    """COLMAP image_id pairs (i < j) that already have a match entry (possibly empty) in the database."""
    if not Path(db_path).exists():
        return set()
    pycolmap = load_pycolmap()
    con = sqlite3.connect(f"file:{db_path}?mode=ro", uri=True)
    try:
        # read straight from SQLite: pycolmap's read_all_matches leaves out the empty entries
        pair_ids = [r[0] for r in con.execute("SELECT pair_id FROM matches")]
    except sqlite3.OperationalError:  # a fresh database without tables yet
        pair_ids = []
    finally:
        con.close()
    return {tuple(int(v) for v in pycolmap.pair_id_to_image_pair(int(p))) for p in pair_ids}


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
    pycolmap = load_pycolmap()
    names = {}
    rows = []
    # straight from SQLite, without the inlier lists (pycolmap's read_two_view_geometries decodes every one:
    # about 1.4 MB per photo at 25 pairs each, the registration's peak memory at thousands of photos);
    # pycolmap leaves out pairs without inliers, and so do we
    con = sqlite3.connect(f"file:{db_path}?mode=ro", uri=True, timeout=30)
    try:
        cid_to_iid = {int(cid): id_of_name[name] for cid, name in con.execute("SELECT image_id, name FROM images")
                      if name in id_of_name}
        cur = con.execute("SELECT pair_id, rows, config, H FROM two_view_geometries WHERE rows > 0 "
                          "ORDER BY pair_id")
        for pid, n_inliers, config_id, h_blob in cur:
            c1, c2 = (int(v) for v in pycolmap.pair_id_to_image_pair(int(pid)))
            if c1 not in cid_to_iid or c2 not in cid_to_iid:
                continue
            i1, i2 = cid_to_iid[c1], cid_to_iid[c2]
            config = names.get(config_id)
            if config is None:
                config = names[config_id] = pycolmap.TwoViewGeometryConfiguration(int(config_id)).name
            h = np.full((3, 3), np.nan)
            if h_blob is not None and len(h_blob) == 72 and config in HOMOGRAPHY_CONFIGS:
                hc = np.frombuffer(h_blob, dtype=np.float64).reshape(3, 3)  # row-major, as COLMAP writes it
                if abs(hc[2, 2]) > 0:
                    h = opencv_from_colmap(hc)
            if i1 > i2:
                h = normalize(np.linalg.inv(h)) if np.isfinite(h).all() else h
                i1, i2 = i2, i1
            rows.append((i1, i2, config, int(n_inliers), config in HOMOGRAPHY_CONFIGS, *h.ravel()))
    finally:
        con.close()
    cols = ["image_id1", "image_id2", "config", "inliers", "is_homography", *H_COLS]
    df = pd.DataFrame(rows, columns=cols)
    return df.astype({"image_id1": "int64", "image_id2": "int64", "inliers": "int64"})


def read_inlier_points(db_path: str | os.PathLike, id_of_name: dict[str, int],
                       pairs: Iterable[tuple[int, int]], max_per_pair: int = 100, seed: int = 0,
                       max_error: float = 4.0, finest: bool = False,
                       ) -> dict[tuple[int, int], tuple[np.ndarray, np.ndarray]]:
    """Verified inlier correspondences of ``pairs`` (catalog image_ids), in OpenCV pixel coordinates.

    Only matches within ``max_error`` pixels of the pair's own homography are kept. Returns
    ``{(id1, id2): (points1, points2)}`` with (n, 2) float64 arrays, at most ``max_per_pair`` each: a seeded
    uniform subsample (runs are repeatable), with ``finest`` of the finer half of the matches by SIFT scale
    (the larger of the two keypoints').
    """
    pycolmap = load_pycolmap()
    rng = np.random.default_rng(seed)
    out: dict[tuple[int, int], tuple[np.ndarray, np.ndarray]] = {}
    # the keypoints of the images met most recently: edges come image by image and the pair selection is local
    # in time, so a bounded cache reads each image about once without holding every image's keypoints
    keypoints: OrderedDict[int, np.ndarray] = OrderedDict()
    with pycolmap.Database.open(str(db_path)) as db:
        cid_of_iid = {id_of_name[im.name]: int(im.image_id) for im in db.read_all_images() if im.name in id_of_name}

        def kp(cid: int) -> np.ndarray:
            """x, y (OpenCV) and the SIFT scale of every keypoint of an image."""
            if cid in keypoints:
                keypoints.move_to_end(cid)
            else:
                k = np.asarray(db.read_keypoints(cid)).astype(np.float64)
                # COLMAP keeps each keypoint's affine shape (a11, a12, a21, a22): its scale is sqrt(|det|)
                scale = np.sqrt(np.abs(k[:, 2] * k[:, 5] - k[:, 3] * k[:, 4])) if k.shape[1] >= 6 else (
                    k[:, 2] if k.shape[1] >= 3 else np.ones(len(k)))
                keypoints[cid] = np.c_[k[:, :2] - 0.5, scale]
                if len(keypoints) > KEYPOINT_CACHE_IMAGES:
                    keypoints.popitem(last=False)
            return keypoints[cid]

        for a, b in pairs:
            if a not in cid_of_iid or b not in cid_of_iid:
                continue
            ca, cb = cid_of_iid[a], cid_of_iid[b]
            g = db.read_two_view_geometry(ca, cb)  # inlier_matches come back in the asked order
            m = np.asarray(g.inlier_matches)
            if len(m) == 0 or g.H is None:
                continue
            ka, kb = kp(ca)[m[:, 0]], kp(cb)[m[:, 1]]
            pa, pb = ka[:, :2], kb[:, :2]
            # COLMAP's inlier list can hold matches that fit its F/E model but not the homography (measured:
            # residuals of thousands of pixels on synthetic rotations); keep the homography's own inliers
            h = opencv_from_colmap(g.H)
            with np.errstate(invalid="ignore"):
                err = np.linalg.norm(apply_homography(h, pa) - pb, axis=1)
            keep = np.flatnonzero(np.isfinite(err) & (err <= max_error))
            if len(keep) == 0:
                continue
            if finest:  # the finer half by SIFT scale (the larger of the two keypoints'), in index order
                order = np.argsort(np.maximum(ka[keep, 2], kb[keep, 2]), kind="stable")
                keep = np.sort(keep[order[:-(-len(keep) // 2)]])
            if len(keep) > max_per_pair:
                keep = np.sort(rng.choice(keep, max_per_pair, replace=False))
            out[(a, b)] = (pa[keep], pb[keep])
    return out
