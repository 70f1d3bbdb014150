"""The catalog: one row per photo, with capture time, place, camera and session.

``scan_images`` walks an image folder and reads each file's metadata (EXIF time with its UTC offset, GPS,
orientation, camera, focal length, pixel size); ``assign_sessions`` splits the time-sorted photos into sessions
at gaps longer than a threshold and marks each session's first image as its primary; ``ingest`` ties them to a
project folder, keeping ids stable across re-runs and never writing inside the image folder.

Capture time, in order of preference:

1. EXIF ``DateTimeOriginal`` (+ ``SubSecTimeOriginal``) with ``OffsetTimeOriginal`` -> ``time_source='exif'``;
   without an offset, the ``tz`` option gives one (``'exif+tz'``); else, for a photo with GPS, the time zone at
   its position (``timezonefinder``, offline) and that zone's offset on that date (``zoneinfo``, daylight saving
   time included) -> ``'exif+gps-tz'``; else the time is taken as UTC (``'exif-naive'``) and a warning says so.
2. A time stamp in the file name (``2024-11-20T14:45:52.jpeg``, ``20240501T120000.png``, ``IMG_20240501_120000``)
   -> ``'filename'``, localised with ``tz`` when given.
3. The file's modification time -> ``'mtime'`` (flagged, since copies and downloads change it).

What a real photo folder holds is handled file by file, and every file left out is named with its reason: other
files (not an image), empty, truncated or corrupt images, photos over ``MAX_PHOTO_PIXELS`` (250 MP), byte-for-byte
duplicates. File names with spaces or bytes that are not UTF-8 are ingested (``image`` writes such bytes as
``\\xNN``, see ``ptl_core.project.image_name``). A folder with no photo at all is an error.
"""

from __future__ import annotations

import hashlib
import logging
import os
import re
import threading
import warnings
from collections.abc import Iterable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from datetime import datetime, timedelta, timezone
from pathlib import Path
from zoneinfo import ZoneInfo, ZoneInfoNotFoundError

import numpy as np
import pandas as pd
from PIL import Image

from .crashinfo import at
from .images import IMAGE_SUFFIXES, MAX_PHOTO_PIXELS, ImageReadError
from .project import Project, image_name

log = logging.getLogger(__name__)

CATALOG_COLUMNS = [
    "image_id", "image", "session", "is_primary", "time", "utc_offset", "time_source",
    "lat", "lon", "alt", "width", "height", "orientation", "camera", "focal_mm", "focal_35mm",
    "format", "bytes", "sha1",
]

# EXIF tag numbers (PIL.ExifTags.Base / GPS)
_EXIF_IFD, _GPS_IFD = 0x8769, 0x8825
_ORIENTATION, _MAKE, _MODEL, _DATETIME = 274, 271, 272, 306
_DATETIME_ORIGINAL, _OFFSET_ORIGINAL, _OFFSET, _SUBSEC_ORIGINAL = 36867, 36881, 36880, 37521
_FOCAL_LENGTH, _FOCAL_35MM = 37386, 41989

_PRIMARY_DIRS = {"primary", "primaries"}
_SECONDARY_DIRS = {"secondary", "secondaries"}

# File-name time stamps, most specific first.
_NAME_PATTERNS = [
    re.compile(r"(?P<Y>(?:19|20)\d\d)-(?P<m>\d\d)-(?P<d>\d\d)[T _](?P<H>\d\d)[:\-._]?(?P<M>\d\d)[:\-._]?(?P<S>\d\d)"),
    re.compile(r"(?P<Y>(?:19|20)\d\d)(?P<m>\d\d)(?P<d>\d\d)[T_\-](?P<H>\d\d)(?P<M>\d\d)(?P<S>\d\d)"),
]


class IngestError(RuntimeError):
    """Nothing could be ingested (e.g. the image folder does not exist)."""


@dataclass
class Skipped:
    """A file that was not ingested, and why."""

    path: str
    reason: str

    def __str__(self) -> str:
        return f"{self.path}: {self.reason}"


@dataclass
class IngestReport:
    """What ``ingest`` did: counts, skipped files and warnings, each naming the file."""

    catalog: pd.DataFrame
    added: int = 0
    kept: int = 0
    missing: list[str] = field(default_factory=list)
    skipped: list[Skipped] = field(default_factory=list)
    warnings: list[str] = field(default_factory=list)

    def summary(self, max_warnings: int | None = 20) -> str:
        """Warnings (the first ``max_warnings``; None: all), skipped files, then counts and time sources."""
        cat = self.catalog
        n_sessions = cat["session"].nunique() if len(cat) else 0
        shown = self.warnings if max_warnings is None else self.warnings[:max_warnings]
        lines = [f"warning: {w}" for w in shown]
        if len(shown) < len(self.warnings):
            lines.append(f"... and {len(self.warnings) - len(shown)} more warnings")
        lines += [f"skipped: {s}" for s in self.skipped]
        lines.append(
            f"catalog: {len(cat)} images in {n_sessions} sessions ({self.added} new, {self.kept} already known)")
        if self.missing:
            lines.append(f"{len(self.missing)} catalogued images are no longer on disk (kept in the catalog)")
        if self.skipped:
            lines.append(f"skipped {len(self.skipped)} files (see the lines above)")
        if len(cat):
            by_source = cat["time_source"].value_counts().to_dict()
            lines.append("time from: " + ", ".join(f"{k} {v}" for k, v in sorted(by_source.items())))
        return "\n".join(lines)


# ---------------------------------------------------------------------------------------------------------
# metadata of one file
# ---------------------------------------------------------------------------------------------------------

def _ratio(v) -> float:
    try:
        return float(v)
    except (TypeError, ValueError, ZeroDivisionError):
        try:
            num, den = v
            return float(num) / float(den)
        except Exception:
            return float("nan")


def _dms_to_deg(dms, ref) -> float:
    try:
        d, m, s = (_ratio(x) for x in dms)
    except Exception:
        return float("nan")
    deg = d + m / 60.0 + s / 3600.0
    if isinstance(ref, bytes):
        ref = ref.decode(errors="ignore")
    if str(ref).strip().upper() in ("S", "W"):
        deg = -deg
    return deg


def parse_utc_offset(text: str | None) -> float:
    """EXIF ``OffsetTime*`` ('+01:00', '-0530', 'Z') -> minutes east of UTC; NaN when absent or invalid."""
    if not text:
        return float("nan")
    text = str(text).strip().strip("\x00")
    if text.upper() == "Z":
        return 0.0
    m = re.fullmatch(r"([+-])(\d\d):?(\d\d)", text)
    if not m:
        return float("nan")
    minutes = int(m.group(2)) * 60 + int(m.group(3))
    return float(minutes if m.group(1) == "+" else -minutes)


def parse_exif_datetime(text: str | None, subsec: str | None = None) -> datetime | None:
    """EXIF 'YYYY:MM:DD HH:MM:SS' (+ sub-seconds) -> naive datetime; None when absent or invalid."""
    if not text:
        return None
    text = str(text).strip().strip("\x00")
    for fmt in ("%Y:%m:%d %H:%M:%S", "%Y-%m-%d %H:%M:%S", "%Y:%m:%d %H:%M"):
        try:
            dt = datetime.strptime(text[:19] if fmt.endswith("%S") else text[:16], fmt)
            break
        except ValueError:
            continue
    else:
        return None
    if subsec:
        digits = re.sub(r"\D", "", str(subsec))[:6]
        if digits:
            dt = dt.replace(microsecond=int(digits.ljust(6, "0")))
    return dt


def time_from_filename(name: str) -> datetime | None:
    """A naive datetime from a time stamp in a file name, or None."""
    stem = Path(name).name
    for pat in _NAME_PATTERNS:
        m = pat.search(stem)
        if m:
            try:
                return datetime(int(m["Y"]), int(m["m"]), int(m["d"]), int(m["H"]), int(m["M"]), int(m["S"]))
            except ValueError:
                continue
    return None


def _localise(naive: datetime, tz: ZoneInfo | None) -> tuple[pd.Timestamp, float]:
    """Naive local time -> (UTC Timestamp, offset minutes) using ``tz``; UTC (offset NaN) without one."""
    if tz is None:
        return pd.Timestamp(naive, tz="UTC"), float("nan")
    aware = naive.replace(tzinfo=tz)
    offset = aware.utcoffset() or timedelta(0)
    return pd.Timestamp(aware).tz_convert("UTC"), offset.total_seconds() / 60.0


_TZ_FINDER = None
_TZ_LOCK = threading.Lock()


def zone_at(lat: float, lon: float) -> ZoneInfo | None:
    """The IANA time zone at a position (timezonefinder's offline polygons), or None (open sea, bad values)."""
    global _TZ_FINDER
    if not (np.isfinite(lat) and np.isfinite(lon) and -90 <= lat <= 90 and -180 <= lon <= 180):
        return None
    with _TZ_LOCK:  # one finder (it loads its polygons once); its queries are not thread-safe
        if _TZ_FINDER is None:
            from timezonefinder import TimezoneFinder

            _TZ_FINDER = TimezoneFinder()
        name = _TZ_FINDER.timezone_at(lng=float(lon), lat=float(lat))
    if not name:
        return None
    try:
        return ZoneInfo(name)
    except (ZoneInfoNotFoundError, ValueError):
        return None


def read_metadata(path: str | os.PathLike, tz: ZoneInfo | None = None) -> dict:
    """Read one image's metadata and check that its pixels decode.

    Returns a dict of catalog columns (without ``image_id``/``image``/``session``/``is_primary``).
    Raises ``ImageReadError`` (message names the file) for empty, truncated or non-image files.
    """
    path = Path(path)
    size = path.stat().st_size
    if size == 0:
        raise ImageReadError(f"{path}: empty file (0 bytes)")
    try:
        with warnings.catch_warnings():  # the size is checked right below, with a message naming the file
            warnings.simplefilter("ignore", Image.DecompressionBombWarning)
            im = Image.open(path)
        with im:
            fmt = im.format or path.suffix.lstrip(".").upper()
            exif = im.getexif()
            raw_w, raw_h = im.size
            if raw_w * raw_h > MAX_PHOTO_PIXELS:
                raise ImageReadError(f"{path}: too large ({raw_w}x{raw_h}, {raw_w * raw_h / 1e6:.0f} MP; photos up "
                                     f"to {MAX_PHOTO_PIXELS / 1e6:.0f} MP are read)")
            # Decode fully (at reduced scale for JPEG) so truncated files are caught at ingest.
            if fmt == "JPEG":
                im.draft("RGB", (max(1, raw_w // 8), max(1, raw_h // 8)))
            im.load()
    except ImageReadError:
        raise
    except Exception as exc:
        kind = "not an image or corrupt" if not isinstance(exc, OSError) or "truncated" not in str(exc) else \
            "truncated image"
        raise ImageReadError(f"{path}: {kind} ({exc.__class__.__name__}: {exc})") from exc

    ifd = exif.get_ifd(_EXIF_IFD) if exif else {}
    gps = exif.get_ifd(_GPS_IFD) if exif else {}
    orientation = int(exif.get(_ORIENTATION, 1) or 1) if exif else 1
    if orientation not in range(1, 9):
        orientation = 1
    width, height = (raw_h, raw_w) if orientation in (5, 6, 7, 8) else (raw_w, raw_h)

    lat = _dms_to_deg(gps.get(2), gps.get(1, "N")) if gps and 2 in gps else float("nan")
    lon = _dms_to_deg(gps.get(4), gps.get(3, "E")) if gps and 4 in gps else float("nan")
    naive = parse_exif_datetime(ifd.get(_DATETIME_ORIGINAL), ifd.get(_SUBSEC_ORIGINAL))
    offset = parse_utc_offset(ifd.get(_OFFSET_ORIGINAL))
    if naive is None:  # some phones only fill IFD0 DateTime
        naive = parse_exif_datetime(exif.get(_DATETIME) if exif else None)
        offset = parse_utc_offset(ifd.get(_OFFSET))
    if naive is not None:
        if not np.isnan(offset):
            time = pd.Timestamp(naive.replace(tzinfo=timezone(timedelta(minutes=offset)))).tz_convert("UTC")
            source = "exif"
        elif tz is not None:
            time, offset = _localise(naive, tz)
            source = "exif+tz"
        elif (gps_zone := zone_at(lat, lon)) is not None:
            time, offset = _localise(naive, gps_zone)
            source = "exif+gps-tz"
        else:
            time, offset = pd.Timestamp(naive, tz="UTC"), float("nan")
            source = "exif-naive"
    elif (named := time_from_filename(path.name)) is not None:
        time, offset = _localise(named, tz)
        source = "filename"
    else:
        time = pd.Timestamp(path.stat().st_mtime, unit="s", tz="UTC")
        offset = float("nan")
        if tz is not None:
            offset = (time.tz_convert(tz).utcoffset() or timedelta(0)).total_seconds() / 60.0
        source = "mtime"

    alt = _ratio(gps.get(6)) if gps and 6 in gps else float("nan")
    if gps and gps.get(5) in (1, b"\x01") and not np.isnan(alt):
        alt = -alt
    make = str(exif.get(_MAKE, "") or "").strip("\x00 ").strip() if exif else ""
    model = str(exif.get(_MODEL, "") or "").strip("\x00 ").strip() if exif else ""
    camera = model if model.lower().startswith(make.lower()) else f"{make} {model}".strip()
    return {
        "time": time,
        "utc_offset": offset,
        "time_source": source,
        "lat": lat,
        "lon": lon,
        "alt": alt,
        "width": int(width),
        "height": int(height),
        "orientation": orientation,
        "camera": camera,
        "focal_mm": _ratio(ifd.get(_FOCAL_LENGTH)) if _FOCAL_LENGTH in ifd else float("nan"),
        "focal_35mm": _ratio(ifd.get(_FOCAL_35MM)) if _FOCAL_35MM in ifd else float("nan"),
        "format": "HEIF" if fmt in ("HEIF", "HEIC") else fmt,
        "bytes": int(size),
    }


def file_sha1(path: str | os.PathLike, chunk: int = 1 << 20) -> str:
    """SHA-1 of a file's bytes (duplicate detection)."""
    h = hashlib.sha1()
    with open(path, "rb") as f:
        while block := f.read(chunk):
            h.update(block)
    return h.hexdigest()


# ---------------------------------------------------------------------------------------------------------
# folders and sessions
# ---------------------------------------------------------------------------------------------------------

def list_files(images_dir: str | os.PathLike, exclude: Iterable[Path] = ()) -> list[Path]:
    """Every non-hidden file under ``images_dir`` (recursively), sorted; ``exclude`` folders are skipped."""
    root = Path(images_dir)
    exclude = [Path(e).resolve() for e in exclude]
    out = []
    for dirpath, dirnames, filenames in os.walk(root):
        dp = Path(dirpath)
        dirnames[:] = sorted(d for d in dirnames
                             if not d.startswith(".") and (dp / d).resolve() not in exclude)
        out.extend(dp / f for f in sorted(filenames) if not f.startswith("."))
    return out


def layout_role(rel: str) -> bool | None:
    """True/False when a path lies in a ``primary``/``secondary`` folder (capture-app layout), else None."""
    parts = {p.lower() for p in Path(rel).parts[:-1]}
    if parts & _PRIMARY_DIRS:
        return True
    if parts & _SECONDARY_DIRS:
        return False
    return None


def to_ns(times) -> np.ndarray:
    """tz-aware (or naive UTC) times -> int64 nanoseconds since the epoch, whatever pandas' unit."""
    s = pd.Series(pd.to_datetime(times, utc=True))
    return s.dt.tz_localize(None).to_numpy().astype("datetime64[ns]").astype(np.int64)


def assign_sessions(times: pd.Series, gap_s: float = 60.0, roles: pd.Series | None = None,
                    names: pd.Series | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Split photos into sessions at time gaps and pick each session's primary.

    Parameters
    ----------
    times : Series of tz-aware Timestamps
        Capture times (any order).
    gap_s : float
        A new session starts after a gap longer than this many seconds (total seconds, across days too).
    roles : Series of {True, False, None}, optional
        Primary/secondary from a structured folder layout. A session holding several layout primaries is split
        at each of them; a session without one gets its first image as primary.
    names : Series of str, optional
        Tie-breaker for equal times (file names), so the result does not depend on scan order.

    Returns
    -------
    session : ndarray of int64
        0-based session number, in time order.
    is_primary : ndarray of bool
    """
    n = len(times)
    if n == 0:
        return np.zeros(0, np.int64), np.zeros(0, bool)
    t_all = to_ns(times)
    tie = names.astype(str).to_numpy() if names is not None else np.arange(n)
    order = np.lexsort((tie, t_all))
    t_ns = t_all[order]
    gaps = np.diff(t_ns) / 1e9
    starts = np.concatenate([[True], gaps > gap_s])
    role_sorted = None
    if roles is not None:
        role_sorted = np.array([roles.iloc[i] for i in order], dtype=object)
        layout_primary = np.array([r is True for r in role_sorted])
        # a second layout primary inside one time-gap session starts a new session
        sess_tmp = np.cumsum(starts)
        seen: set[int] = set()
        for i in range(n):
            if layout_primary[i]:
                if sess_tmp[i] in seen and not starts[i]:
                    starts[i] = True
                seen.add(sess_tmp[i])
    session_sorted = np.cumsum(starts) - 1
    primary_sorted = np.zeros(n, bool)
    for s in np.unique(session_sorted):
        idx = np.flatnonzero(session_sorted == s)
        chosen = idx[0]
        if role_sorted is not None:
            marked = [i for i in idx if role_sorted[i] is True]
            if marked:
                chosen = marked[0]
        primary_sorted[chosen] = True
    session = np.empty(n, np.int64)
    is_primary = np.empty(n, bool)
    session[order] = session_sorted
    is_primary[order] = primary_sorted
    return session, is_primary


def _empty_catalog() -> pd.DataFrame:
    df = pd.DataFrame({c: pd.Series(dtype=object) for c in CATALOG_COLUMNS})
    return _coerce(df)


def _coerce(df: pd.DataFrame) -> pd.DataFrame:
    """Give the catalog its documented dtypes."""
    df = df.copy()
    for c in ("image_id", "session", "width", "height", "orientation", "bytes"):
        df[c] = df[c].astype("int64")
    df["is_primary"] = df["is_primary"].astype(bool)
    df["time"] = pd.to_datetime(df["time"], utc=True).astype("datetime64[ns, UTC]")
    for c in ("utc_offset", "lat", "lon", "alt", "focal_mm", "focal_35mm"):
        df[c] = df[c].astype("float64")
    for c in ("image", "time_source", "camera", "format", "sha1"):
        df[c] = df[c].astype(str)
    return df[CATALOG_COLUMNS]


# ---------------------------------------------------------------------------------------------------------
# ingest
# ---------------------------------------------------------------------------------------------------------

@dataclass
class IngestOptions:
    """Options of the ingest step.

    Attributes
    ----------
    session_gap : float
        Seconds between shots that start a new session.
    tz : str, optional
        IANA time zone (``'Europe/Paris'``) for photos whose EXIF has no UTC offset and for file-name times.
    allow_mtime : bool
        Use the file modification time when neither EXIF nor the file name has one (flagged ``'mtime'``);
        when False such files are skipped.
    workers : int
        Threads reading metadata (image decoding releases the GIL).
    """

    session_gap: float = 60.0
    tz: str | None = None
    allow_mtime: bool = True
    workers: int = 2

    def zone(self) -> ZoneInfo | None:
        if not self.tz:
            return None
        try:
            return ZoneInfo(self.tz)
        except (ZoneInfoNotFoundError, ValueError):
            raise IngestError(f"unknown time zone {self.tz!r} (use an IANA name such as Europe/Paris)") from None


def ingest(images_dir: str | os.PathLike, project_dir: str | os.PathLike,
           options: IngestOptions | None = None, progress: bool = False) -> IngestReport:
    """Scan ``images_dir`` into the catalog of the project at ``project_dir``.

    Existing rows keep their ``image_id``; only new files are read. Files that cannot be ingested are listed in
    the report (each naming the file and the reason) and the rest are still ingested. Catalogued images no
    longer on disk are kept and reported. Sessions are recomputed over the whole catalog, and the user labels
    are pointed at their photos again (``ptl_core.user_labels.reattach_user_labels``).

    Raises
    ------
    IngestError
        When the image folder is missing or is a file, or when not one photo could be ingested (the message
        says why: an empty folder, or every file skipped, with the reasons).
    """
    options = options or IngestOptions()
    tz = options.zone()
    images_dir = Path(images_dir).expanduser().resolve()
    if images_dir.exists() and not images_dir.is_dir():
        raise IngestError(f"{images_dir} is a file, not a folder (give the folder of photos)")
    if not images_dir.is_dir():
        raise IngestError(f"{images_dir}: image folder not found")
    project_dir = Path(project_dir).expanduser()
    if project_dir.exists() and not project_dir.is_dir():
        raise IngestError(f"{project_dir.resolve()} is a file, not a folder (give a project folder)")
    project = Project.create(project_dir, images_dir)
    with project.lock("ingest"):
        return _ingest(images_dir, project, options, tz, progress)


def _ingest(images_dir: Path, project: Project, options: IngestOptions, tz: ZoneInfo | None,
            progress: bool) -> IngestReport:
    from .user_labels import reattach_user_labels

    old = project.read("catalog") if project.has("catalog") else _empty_catalog()
    known = dict(zip(old["image"], old["sha1"], strict=True))
    known_hashes = {h: name for name, h in known.items()}

    files = list_files(images_dir, exclude=[project.root])
    report = IngestReport(catalog=old)
    present = set()
    todo: list[tuple[Path, str]] = []
    for f in files:
        rel = image_name(f.relative_to(images_dir).as_posix())  # names that are not UTF-8 written \xNN
        present.add(rel)
        if rel in known:
            continue
        if f.suffix.lower() not in IMAGE_SUFFIXES:
            report.skipped.append(Skipped(rel, f"not an image file (suffix {image_name(f.suffix) or 'none'!r})"))
            continue
        todo.append((f, rel))
    report.missing = sorted(set(known) - present)
    for rel in report.missing:
        report.warnings.append(f"{rel}: catalogued earlier but no longer on disk (row kept)")

    def work(item: tuple[Path, str]):
        f, rel = item
        try:
            meta = at(f"ingest: reading {rel!r}", read_metadata, f, tz)
            meta["sha1"] = file_sha1(f)
            return rel, meta, None
        except ImageReadError as exc:
            return rel, None, str(exc).replace(str(f), rel)
        except OSError as exc:
            return rel, None, f"{rel}: cannot read ({exc.strerror or exc})"

    rows = []
    iterator: Iterable = todo
    with ThreadPoolExecutor(max(1, options.workers)) as pool:
        results = pool.map(work, todo)
        if progress:
            from tqdm.auto import tqdm

            results = tqdm(results, total=len(todo), desc="ingest", unit="img")
        iterator = results
        for rel, meta, err in iterator:
            if err:
                err = image_name(err)
                report.skipped.append(Skipped(rel, err.split(": ", 1)[-1] if err.startswith(rel) else err))
                continue
            if meta["sha1"] in known_hashes:
                report.skipped.append(Skipped(rel, f"duplicate of {known_hashes[meta['sha1']]} (same bytes)"))
                continue
            if meta["time_source"] == "mtime":
                if not options.allow_mtime:
                    report.skipped.append(Skipped(rel, "no capture time in EXIF or file name"))
                    continue
                report.warnings.append(f"{rel}: no capture time in EXIF or file name; using the file's "
                                       "modification time (flagged time_source='mtime')")
            known_hashes[meta["sha1"]] = rel
            rows.append({"image": rel, **meta})

    naive = [r["image"] for r in rows if r["time_source"] == "exif-naive"]
    if naive:
        report.warnings.append(f"{len(naive)} images have an EXIF time without UTC offset (e.g. {naive[0]}); "
                               "taken as UTC: pass --tz ZONE to set their time zone")
    by_gps = [r["image"] for r in rows if r["time_source"] == "exif+gps-tz"]
    if by_gps:
        report.warnings.append(f"{len(by_gps)} images have an EXIF time without UTC offset (e.g. {by_gps[0]}); "
                               "their time zone comes from their GPS position (time_source 'exif+gps-tz'; "
                               "--tz ZONE overrides)")

    next_id = int(old["image_id"].max()) + 1 if len(old) else 0
    new = pd.DataFrame(rows)
    if len(new):
        new = new.sort_values(["time", "image"], kind="stable").reset_index(drop=True)
        new.insert(0, "image_id", np.arange(next_id, next_id + len(new), dtype=np.int64))
        new["session"] = 0
        new["is_primary"] = False
        cat = pd.concat([old, _coerce(new[CATALOG_COLUMNS])], ignore_index=True) if len(old) else \
            _coerce(new[CATALOG_COLUMNS])
    else:
        cat = old.copy()
    if cat.empty:
        if not files:
            raise IngestError(f"{images_dir}: no photos found (the folder and its sub-folders hold no files)")
        reasons = "; ".join(str(s) for s in report.skipped[:5])
        more = f" and {len(report.skipped) - 5} more" if len(report.skipped) > 5 else ""
        raise IngestError(f"{images_dir}: no photo could be ingested; {len(report.skipped)} file(s) skipped: "
                          f"{reasons}{more}")
    roles = cat["image"].map(layout_role)
    session, is_primary = assign_sessions(cat["time"], options.session_gap, roles=roles, names=cat["image"])
    cat["session"] = session
    cat["is_primary"] = is_primary
    cat = cat.sort_values(["time", "image"], kind="stable").reset_index(drop=True)
    cat = _coerce(cat)
    project.write("catalog", cat)
    project.update_meta(session_gap=options.session_gap, tz=options.tz)
    report.catalog = cat
    report.added = len(new)
    report.kept = len(old)
    reattached = reattach_user_labels(project, cat, previous=old if len(old) else None)
    report.warnings.extend(reattached.messages)
    return report


def load_catalog(project: Project | str | os.PathLike) -> pd.DataFrame:
    """Read a project's catalog (ProjectError naming the file when missing)."""
    project = project if isinstance(project, Project) else Project(project)
    return project.read("catalog")
