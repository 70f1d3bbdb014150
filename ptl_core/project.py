"""The project folder: where every step reads and writes its tables.

A project folder holds the catalog and every result as Parquet, the COLMAP database and the panoramas.
Every write goes to a temporary file in the same folder and is then renamed over the target, so a crash
or a full disk never leaves a half-written table that looks complete.

Layout (names are contracts)::

    PROJECT/
      project.json          images_dir, version, created
      catalog.parquet       one row per image (ptl_core.catalog)
      labels.parquet        computed labels, one row per image (ptl_core.labels)
      user_labels.parquet   tags and notes written by people (never recomputed)
      weather/              meteostat cache
      colmap.db  pairs.txt  colmap_images/   features and matches (ptl_core.registration.features)
      registration.parquet  graph/           registration (ptl_core.registration)
      panoramas/  panoramas.parquet  thumbnails/
      timelapse_parts/      encoded stretches of time-lapse videos, reused by a re-run (ptl_core.timelapse)
      splat/                time-splatting checkpoints, model and browser export

Writing steps hold a lock (``Project.lock``, the ``filelock`` package: portable, and released by the system when a
process dies), so a second writer stops at once with a message naming the process that holds the project:

- ``.ptl.lock``: ingest, labels, register, stitch (the tables each of them reads from the one before);
- ``.ptl-splat.lock``: time-splatting training and export (``splat/``), which read the panoramas once at the
  start and may run for hours: they do not hold up the steps above, only each other;
- ``.user_labels.lock``: each read-modify-write of ``user_labels.parquet`` (the LabelTool, ``ptl_core.user_labels``
  and ingest re-attaching tags); short, so a writer waits for it instead of failing.

Beside each lock, ``<lock>.json`` says who holds it (pid, command, step, since when). Readers (the time-lapse, the
widgets, ``sample_table``) take no lock: every file is replaced atomically, so they see an old or a new version.

A write that fails because the disk is full raises :class:`DiskFullError` ("no space left on device while writing
FILE") and leaves the previous file as it was.
"""

from __future__ import annotations

import errno
import functools
import inspect
import io
import json
import os
import re
import shutil
import sys
import tempfile
import threading
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pandas as pd

PROJECT_VERSION = 1

_UMASK = os.umask(0)
os.umask(_UMASK)

# Table name -> file name inside the project folder.
TABLES = {
    "catalog": "catalog.parquet",
    "labels": "labels.parquet",
    "user_labels": "user_labels.parquet",
    "registration": "registration.parquet",
    "panoramas": "panoramas.parquet",
}


# Files and folders a project owns, by step; `--out` may never name one of them (see check_output_path).
OWNED_FILES = {"project.json", *TABLES.values(), "colmap.db", "pairs.txt", "calibration.json"}
OWNED_FOLDERS = {"colmap_images", "graph", "panoramas", "thumbnails", "splat", "weather"}
# what each table's absence means: the step that writes it
_MISSING_HINT = {"labels": "ptl labels", "registration": "ptl register", "panoramas": "ptl stitch"}

LOCKS = {"project": ".ptl.lock", "splat": ".ptl-splat.lock", "user_labels": ".user_labels.lock"}


class ProjectError(RuntimeError):
    """A project folder is missing, unreadable or from another version."""


class ProjectBusyError(ProjectError):
    """Another process is writing the project (the message says which one)."""


class DiskFullError(OSError):
    """The disk filled up while writing a file; the message names the file. The previous file is kept."""

    def __init__(self, path: str | os.PathLike):
        self.message = f"no space left on device while writing {path}"
        super().__init__(errno.ENOSPC, self.message, str(path))

    def __str__(self) -> str:
        return self.message


def _free_bytes(folder: Path) -> int | None:
    for f in (folder, *folder.parents):
        if f.exists():
            try:
                return shutil.disk_usage(f).free
            except OSError:
                return None
    return None


def is_disk_full(exc: BaseException, folder: str | os.PathLike | None = None) -> bool:
    """Whether ``exc`` (or an exception it was raised from) comes from a full disk.

    An ``OSError`` with ``ENOSPC``/``EDQUOT`` anywhere in the chain, a library's own words for it (SQLite's
    "database or disk is full"), or, for the errors native writers raise without an errno (ffmpeg's broken pipe,
    torch's "file write failed"), less than 1 MiB left on the device of ``folder``.
    """
    seen = set()
    e: BaseException | None = exc
    while e is not None and id(e) not in seen:
        seen.add(id(e))
        if isinstance(e, OSError) and e.errno in (errno.ENOSPC, getattr(errno, "EDQUOT", errno.ENOSPC)):
            return True
        text = str(e).lower()
        if "no space left" in text or "disk is full" in text or "disk full" in text:
            return True
        e = e.__cause__ or e.__context__
    if folder is not None and isinstance(exc, (OSError, RuntimeError, ValueError)):
        free = _free_bytes(Path(folder))
        return free is not None and free < (1 << 20)
    return False


@contextmanager
def disk_full_as_error(path: str | os.PathLike) -> Iterator[None]:
    """Turn a full-disk failure of the block (see :func:`is_disk_full`) into :class:`DiskFullError` naming ``path``.

    For writers that do not go through :func:`atomic_path` (COLMAP's SQLite database).
    """
    try:
        yield
    except DiskFullError:
        raise
    except Exception as exc:
        if is_disk_full(exc, Path(path).parent):
            raise DiskFullError(path) from exc
        raise


@contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None):
    """Yield a temporary path beside ``path``; rename it over ``path`` only if the block succeeds.

    The temporary file lives in the same folder so the final ``os.replace`` is atomic on POSIX. When the disk
    fills up, the temporary file is removed, ``path`` is left as it was and :class:`DiskFullError` names it.
    """
    path = Path(path)
    tmp = None
    try:
        path.parent.mkdir(parents=True, exist_ok=True)
        fd, tmp_name = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix or (path.suffix + ".tmp"),
                                        dir=path.parent)
        os.close(fd)
        tmp = Path(tmp_name)
        yield tmp
        if tmp.exists():  # mkstemp makes 0600 files; give the result the usual permissions
            os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, path)
    except DiskFullError:
        raise
    except Exception as exc:
        if is_disk_full(exc, path.parent):  # checked before the temporary file goes: it may hold the last bytes
            raise DiskFullError(path) from exc
        raise
    finally:
        if tmp is not None and tmp.exists():
            tmp.unlink()


def atomic_write_bytes(path: str | os.PathLike, data: bytes) -> Path:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        with open(tmp, "wb") as f:
            f.write(data)
            f.flush()
            os.fsync(f.fileno())
    return Path(path)


def atomic_write_text(path: str | os.PathLike, text: str) -> Path:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    return atomic_write_bytes(path, text.encode("utf-8"))


def atomic_write_json(path: str | os.PathLike, obj: Any) -> Path:
    """Write ``obj`` as indented JSON to ``path`` atomically."""
    return atomic_write_text(path, json.dumps(obj, indent=2, default=str) + "\n")


def atomic_write_parquet(df: pd.DataFrame, path: str | os.PathLike) -> Path:
    """Write ``df`` to ``path`` as Parquet atomically (index dropped)."""
    with atomic_path(path, suffix=".parquet.tmp") as tmp:
        df.to_parquet(tmp, index=False)
    return Path(path)


def atomic_write_with(path: str | os.PathLike, writer: Callable[[Path], None], suffix: str | None = None) -> Path:
    """Call ``writer(tmp_path)`` and rename the result over ``path``; for image/video writers."""
    with atomic_path(path, suffix=suffix) as tmp:
        writer(tmp)
    return Path(path)


_ESCAPED_BYTE = re.compile(r"\\x([89a-f][0-9a-f])")


def image_name(rel: str | os.PathLike) -> str:
    """A relative file path as the catalog's ``image`` text: POSIX separators, valid UTF-8.

    Bytes of a file name that are not UTF-8 (an old camera's or another system's encoding; Python hands them over
    as lone surrogates, which Parquet cannot store) are written ``\\xNN``, so ``caf\\xe9.jpg`` names the Latin-1
    file ``café.jpg``; :func:`image_file` turns the text back into the file's path.
    """
    text = Path(rel).as_posix() if not isinstance(rel, str) else rel.replace(os.sep, "/")
    try:
        text.encode("utf-8")
        return text
    except UnicodeEncodeError:
        return os.fsencode(text).decode("utf-8", errors="backslashreplace")


def image_file(images_dir: str | os.PathLike, image: str) -> Path:
    """The path of the catalog ``image`` text under ``images_dir`` (the inverse of :func:`image_name`)."""
    path = Path(images_dir) / image
    if "\\x" in image and not path.exists():
        raw = _ESCAPED_BYTE.sub(lambda m: chr(0xDC00 + int(m.group(1), 16)), image)
        alt = Path(images_dir) / raw
        if alt.exists():
            return alt
    return path


def read_parquet(path: str | os.PathLike) -> pd.DataFrame:
    """Read a Parquet table, with a clear error naming the file when it is missing or corrupt."""
    path = Path(path)
    if not path.exists():
        raise ProjectError(f"{path}: table not found")
    try:
        # one read of the whole file: pyarrow opens a path more than once (footer, then pages), and a writer
        # renaming a new version in between would pair one file's footer with the other's pages. No threads:
        # the tables are small, and Arrow's thread pool torn down while a read's worker is still finishing
        # aborts the process at exit now and then (apache/arrow#34314)
        return pd.read_parquet(io.BytesIO(path.read_bytes()), use_threads=False)
    except Exception as exc:  # pyarrow raises several types for corrupt files
        raise ProjectError(f"{path}: cannot read table ({exc.__class__.__name__}: {exc})") from exc


def _in_root(rel: str, doc: str) -> property:
    """A read-only attribute: the path ``rel`` inside the project folder."""
    return property(lambda self: self.root / rel, doc=f"{doc} (``{rel}``).")


@dataclass(frozen=True)
class Project:
    """A project folder. Cheap to construct; reads nothing until asked.

    Parameters
    ----------
    root : path
        The project folder.
    """

    root: Path

    def __init__(self, root: str | os.PathLike):
        object.__setattr__(self, "root", Path(root).expanduser().resolve())

    # -- creation -----------------------------------------------------------------
    @classmethod
    def create(cls, root: str | os.PathLike, images_dir: str | os.PathLike) -> Project:
        """Create (or reopen) a project folder for ``images_dir``.

        Raises ProjectError if the folder is already a project for another image folder, or if it lies
        inside ``images_dir`` (nothing is ever written there).
        """
        images_dir = Path(images_dir).expanduser().resolve()
        proj = cls(root)
        if proj.root == images_dir or images_dir in proj.root.parents:
            raise ProjectError(f"{proj.root}: the project folder must not be inside the image folder {images_dir}")
        meta = proj.meta() if proj.meta_path.exists() else None
        if meta is not None:
            old = Path(meta["images_dir"])
            if old != images_dir:
                raise ProjectError(
                    f"{proj.root}: already a project for {old}, not {images_dir} (use another project folder)")
            return proj
        proj.root.mkdir(parents=True, exist_ok=True)
        atomic_write_json(proj.meta_path, {
            "images_dir": str(images_dir),
            "version": PROJECT_VERSION,
            "created": pd.Timestamp.now(tz="UTC").isoformat(),
        })
        return proj

    # -- metadata -----------------------------------------------------------------
    @property
    def meta_path(self) -> Path:
        return self.root / "project.json"

    def no_catalog_error(self) -> ProjectError:
        """The one message every step gives for a folder without a catalog."""
        return ProjectError(f"{self.root}: no catalog here; run `ptl ingest IMAGES_DIR {self.root}` first")

    def check_folder(self) -> None:
        """ProjectError unless the project folder exists and is a folder with ``project.json``."""
        if self.root.exists() and not self.root.is_dir():
            raise ProjectError(f"{self.root} is a file, not a folder (give the project folder)")
        if not self.meta_path.is_file():
            raise self.no_catalog_error()

    def meta(self) -> dict:
        """The contents of ``project.json``."""
        self.check_folder()
        try:
            meta = json.loads(self.meta_path.read_text())
        except json.JSONDecodeError as exc:
            raise ProjectError(f"{self.meta_path}: corrupt ({exc})") from exc
        if meta.get("version", 0) > PROJECT_VERSION:
            raise ProjectError(f"{self.meta_path}: made by a newer pocket-timelapse (version {meta['version']})")
        return meta

    def update_meta(self, **values: Any) -> None:
        """Merge ``values`` into ``project.json`` (atomic)."""
        meta = self.meta()
        meta.update(values)
        atomic_write_json(self.meta_path, meta)

    def identity(self) -> str:
        """A stable id of this project: its image folder and creation time (models record it, so a model from
        another project is refused)."""
        import hashlib

        meta = self.meta()
        return hashlib.sha1(f"{meta['images_dir']}|{meta.get('created', '')}".encode()).hexdigest()[:16]

    @property
    def images_dir(self) -> Path:
        return Path(self.meta()["images_dir"])

    def image_path(self, image: str) -> Path:
        """Absolute path of a catalog ``image`` value (a path relative to the image folder; see
        :func:`image_name` for names that are not UTF-8)."""
        return image_file(self.images_dir, image)

    # -- well-known paths ---------------------------------------------------------
    def path(self, name: str) -> Path:
        """Path of a table by name (see ``TABLES``) or of any file relative to the project root."""
        return self.root / TABLES.get(name, name)

    colmap_db = _in_root("colmap.db", "COLMAP's database (features, matches, two-view geometries)")
    pairs_txt = _in_root("pairs.txt", "the selected image pairs, one pair a line")
    colmap_images_dir = _in_root("colmap_images", "links to the photos under COLMAP-safe names")
    weather_dir = _in_root("weather", "cached hourly weather")
    graph_dir = _in_root("graph", "the alignment graph's arrays and its refinement state")
    panoramas_dir = _in_root("panoramas", "one panorama (and alpha) per session")
    thumbnails_dir = _in_root("thumbnails", "cached thumbnails for the widgets")
    timelapse_parts_dir = _in_root("timelapse_parts", "encoded stretches of time-lapse videos, reused by re-runs")
    splat_dir = _in_root("splat", "the time-splatting model and its exports")

    # -- tables ---------------------------------------------------------------------
    def has(self, name: str) -> bool:
        return self.path(name).exists()

    def read(self, name: str) -> pd.DataFrame:
        """Read a table by name; ProjectError naming the file (and the step that writes it) when it is missing
        or corrupt."""
        path = self.path(name)
        if not path.exists():
            if name == "catalog":
                if self.root.exists() and not self.root.is_dir():
                    self.check_folder()
                raise self.no_catalog_error()
            if name in _MISSING_HINT:
                self.check_folder()
                raise ProjectError(f"{path}: not there yet; run `{_MISSING_HINT[name]} {self.root}` first")
        return read_parquet(path)

    # -- writers --------------------------------------------------------------------
    @contextmanager
    def lock(self, step: str, scope: str = "project", timeout: float = 0.0) -> Iterator[None]:
        """Hold one of the project's locks (see the module docstring) while ``step`` writes.

        Re-entrant in one thread (a step calling another keeps the lock). Another process (or thread) holding
        it makes this raise :class:`ProjectBusyError` after ``timeout`` seconds, naming the holder.
        """
        self.check_folder()  # never make a lock file in a folder that is not a project
        lock_path = self.root / LOCKS[scope]
        lock = _file_lock(lock_path)
        import filelock

        try:
            lock.acquire(timeout=timeout)
        except filelock.Timeout:
            raise ProjectBusyError(_busy_message(self.root, lock_path, step)) from None
        try:
            if lock.lock_counter == 1:
                _write_holder(lock_path, step)
            yield
        finally:
            if lock.lock_counter == 1:
                Path(f"{lock_path}.json").unlink(missing_ok=True)
            lock.release()

    def write(self, name: str, df: pd.DataFrame) -> Path:
        """Write a table by name, atomically."""
        return atomic_write_parquet(df, self.path(name))


def as_project(project: Project | str | os.PathLike) -> Project:
    """Accept a Project or a path."""
    return project if isinstance(project, Project) else Project(project)


# -- locks ------------------------------------------------------------------------------------------------
_LOCKS: dict[str, Any] = {}
_LOCKS_GUARD = threading.Lock()


def _file_lock(path: Path):
    """One FileLock object per lock file in this process: re-entrant per thread, exclusive between threads."""
    import filelock

    with _LOCKS_GUARD:
        lock = _LOCKS.get(str(path))
        if lock is None:
            lock = _LOCKS[str(path)] = filelock.FileLock(str(path), thread_local=True)
        return lock


def _write_holder(lock_path: Path, step: str) -> None:
    info = {"pid": os.getpid(), "command": " ".join([Path(sys.argv[0]).name, *sys.argv[1:]]) if sys.argv else "",
            "step": step, "since": pd.Timestamp.now(tz="UTC").isoformat(timespec="seconds"),
            "thread": threading.current_thread().name}
    try:
        atomic_write_json(f"{lock_path}.json", info)
    except OSError:  # who holds the lock is a courtesy; never fail a step over it
        pass


def _busy_message(root: Path, lock_path: Path, step: str) -> str:
    try:
        info = json.loads(Path(f"{lock_path}.json").read_text())
        who = (f"process {info.get('pid')} (`{info.get('command', '?')}`, {info.get('step', '?')}) since "
               f"{info.get('since', '?')}")
        if info.get("pid") == os.getpid():
            who += f" (this process, thread {info.get('thread')})"
    except (OSError, ValueError):
        who = "another process"
    return f"{root}: cannot {step} now: {who} is writing this project; run it again when that one has finished"


def writes_project(step: str, scope: str = "project", timeout: float = 0.0) -> Callable:
    """Decorator: the function (its ``project`` argument a Project or a path) runs under ``Project.lock``."""

    def decorate(fn: Callable) -> Callable:
        signature = inspect.signature(fn)

        @functools.wraps(fn)
        def wrapper(*args, **kwargs):
            project = as_project(signature.bind_partial(*args, **kwargs).arguments["project"])
            with project.lock(step, scope, timeout):
                return fn(*args, **kwargs)

        return wrapper

    return decorate


# -- outputs the user names -------------------------------------------------------------------------------
def enclosing_project(path: str | os.PathLike) -> Path | None:
    """The project folder ``path`` lies in (a parent holding ``project.json``), or None."""
    p = Path(path).expanduser().resolve()
    for folder in p.parents:
        if (folder / "project.json").is_file():
            return folder
    return None


def check_output_path(path: str | os.PathLike, allowed: Iterable[str | os.PathLike] = (),
                      folder: bool = False) -> Path:
    """Check a ``--out`` path before any work: never a file a project owns, and a folder to write it in.

    Parameters
    ----------
    path : path
        The file (or, with ``folder``, the folder) the user asked for.
    allowed : paths
        Project files this command may write (its own default output).
    folder : bool
        ``path`` is a folder to create.

    Returns the path (expanded). Raises ProjectError naming the path: inside a project it must not be one of
    the project's tables, databases or folders (``project.json``, ``*.parquet`` tables, ``colmap.db``,
    ``pairs.txt``, ``calibration.json``, ``colmap_images/``, ``graph/``, ``panoramas/``, ``splat/``, ...);
    it must not be an existing folder (for a file); and its folder must exist, or at least that folder's
    parent (then only the file's own folder is created, never a chain of them).
    """
    out = Path(path).expanduser()
    resolved = out.resolve()
    allowed_set = {Path(a).expanduser().resolve() for a in allowed}
    if (resolved / "project.json").is_file():
        raise ProjectError(f"{out}: is a project folder; give a file or folder outside its own files")
    root = enclosing_project(resolved)
    if root is not None and resolved not in allowed_set:
        rel = resolved.relative_to(root)
        first = rel.parts[0] if rel.parts else ""
        if (len(rel.parts) == 1 and first in OWNED_FILES) or first in OWNED_FOLDERS or first.startswith(".ptl") \
                or first.startswith(".user_labels"):
            raise ProjectError(f"{out}: is part of the project {root} (written by its own steps); "
                               "give another --out")
    if not folder and out.is_dir():
        raise ProjectError(f"{out} is a folder, not a file name")
    if folder and out.exists() and not out.is_dir():
        raise ProjectError(f"{out} is a file, not a folder")
    parent = (out if folder else out.parent).resolve()
    if not parent.exists():
        if not parent.parent.is_dir():
            raise ProjectError(f"{out}: cannot write there: the folder {parent.parent} does not exist")
        parent.mkdir()
    elif not parent.is_dir():
        raise ProjectError(f"{out}: cannot write there: {parent} is a file, not a folder")
    return out
