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
      splat/                time-splatting checkpoints, model and browser export
"""

from __future__ import annotations

import io
import json
import os
import tempfile
from collections.abc import Callable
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


class ProjectError(RuntimeError):
    """A project folder is missing, unreadable or from another version."""


@contextmanager
def atomic_path(path: str | os.PathLike, suffix: str | None = None):
    """Yield a temporary path beside ``path``; rename it over ``path`` only if the block succeeds.

    The temporary file lives in the same folder so the final ``os.replace`` is atomic on POSIX.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=suffix or (path.suffix + ".tmp"),
                               dir=path.parent)
    os.close(fd)
    tmp = Path(tmp)
    try:
        yield tmp
        if tmp.exists():  # mkstemp makes 0600 files; give the result the usual permissions
            os.chmod(tmp, 0o666 & ~_UMASK)
        os.replace(tmp, path)
    finally:
        if tmp.exists():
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


def read_parquet(path: str | os.PathLike) -> pd.DataFrame:
    """Read a Parquet table, with a clear error naming the file when it is missing or corrupt."""
    path = Path(path)
    if not path.exists():
        raise ProjectError(f"{path}: table not found")
    try:
        # one read of the whole file: pyarrow opens a path more than once (footer, then pages), and a writer
        # renaming a new version in between would pair one file's footer with the other's pages
        return pd.read_parquet(io.BytesIO(path.read_bytes()))
    except Exception as exc:  # pyarrow raises several types for corrupt files
        raise ProjectError(f"{path}: cannot read table ({exc.__class__.__name__}: {exc})") from exc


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

    def meta(self) -> dict:
        """The contents of ``project.json``."""
        if not self.meta_path.exists():
            raise ProjectError(f"{self.root}: not a project folder (no project.json); run `ptl ingest` first")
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
        """Absolute path of a catalog ``image`` value (a path relative to the image folder)."""
        return self.images_dir / image

    # -- well-known paths ---------------------------------------------------------
    def path(self, name: str) -> Path:
        """Path of a table by name (see ``TABLES``) or of any file relative to the project root."""
        return self.root / TABLES.get(name, name)

    @property
    def colmap_db(self) -> Path:
        return self.root / "colmap.db"

    @property
    def pairs_txt(self) -> Path:
        return self.root / "pairs.txt"

    @property
    def colmap_images_dir(self) -> Path:
        return self.root / "colmap_images"

    @property
    def weather_dir(self) -> Path:
        return self.root / "weather"

    @property
    def graph_dir(self) -> Path:
        return self.root / "graph"

    @property
    def panoramas_dir(self) -> Path:
        return self.root / "panoramas"

    @property
    def thumbnails_dir(self) -> Path:
        return self.root / "thumbnails"

    @property
    def splat_dir(self) -> Path:
        return self.root / "splat"

    # -- tables ---------------------------------------------------------------------
    def has(self, name: str) -> bool:
        return self.path(name).exists()

    def read(self, name: str) -> pd.DataFrame:
        """Read a table by name; ProjectError naming the file when it is missing or corrupt."""
        return read_parquet(self.path(name))

    def write(self, name: str, df: pd.DataFrame) -> Path:
        """Write a table by name, atomically."""
        return atomic_write_parquet(df, self.path(name))


def as_project(project: Project | str | os.PathLike) -> Project:
    """Accept a Project or a path."""
    return project if isinstance(project, Project) else Project(project)
