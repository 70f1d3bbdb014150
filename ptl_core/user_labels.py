"""People's tags and notes per image: ``PROJECT/user_labels.parquet``.

One row per image that has a tag or a note: ``image_id`` (int64), ``tags`` (str, comma-separated, sorted,
no repeats), ``note`` (str) and ``updated`` (UTC timestamp of the last change). Nothing recomputes this
table; it is written only by people (the LabelTool widget or these functions), so it is guarded closely:

- every write is atomic (a temporary file renamed over the table), so a crash never leaves half a table;
- every change is a read-modify-write under an exclusive lock file, so two widgets or processes editing
  the same project never lose each other's changes;
- a table that cannot be read raises ``UserLabelsError`` naming the file, and is never overwritten.

Tag names are normalised to lower case with runs of other characters replaced by ``_`` (``"Snow day"`` ->
``"snow_day"``), so each tag is a valid ``tag_<name>`` column of ``ptl_core.filters.sample_table`` and the
same word typed twice is one tag.
"""

from __future__ import annotations

import fcntl
import io
import os
import re
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from .project import Project, ProjectError, as_project, atomic_write_parquet

USER_LABEL_COLUMNS = ["image_id", "tags", "note", "updated"]
LOCK_NAME = ".user_labels.lock"


class UserLabelsError(ProjectError):
    """The user-label table is unreadable or malformed; the message names the file. It is left untouched."""


def normalise_tag(tag: str) -> str:
    """A tag as stored: lower case, runs of characters other than a-z and 0-9 turned into ``_``."""
    name = re.sub(r"[^0-9a-z]+", "_", str(tag).strip().lower()).strip("_")
    if not name:
        raise ValueError(f"tag {tag!r} has no letters or digits")
    return name


def parse_tags(cell: object) -> list[str]:
    """A ``tags`` cell (comma-separated) as a sorted list of normalised tags."""
    if cell is None or (isinstance(cell, float) and np.isnan(cell)):
        return []
    return sorted({normalise_tag(t) for t in str(cell).split(",") if t.strip()})


def format_tags(tags: Iterable[str]) -> str:
    """Tags as a ``tags`` cell: normalised, sorted, comma-separated."""
    return ",".join(sorted({normalise_tag(t) for t in tags}))


def empty_user_labels() -> pd.DataFrame:
    return pd.DataFrame({
        "image_id": pd.Series(dtype="int64"),
        "tags": pd.Series(dtype="object"),
        "note": pd.Series(dtype="object"),
        "updated": pd.Series(dtype="datetime64[ns, UTC]"),
    })


def _path(project: Project) -> Path:
    return project.path("user_labels")


def validate_user_labels(df: pd.DataFrame, source: str = "user labels") -> pd.DataFrame:
    """Check the columns and types and normalise tags; UserLabelsError naming ``source`` if malformed."""
    missing = [c for c in USER_LABEL_COLUMNS if c not in df.columns]
    if missing:
        raise UserLabelsError(f"{source}: missing column(s) {', '.join(missing)} "
                              f"(expected {', '.join(USER_LABEL_COLUMNS)})")
    try:
        ids = pd.to_numeric(df["image_id"], errors="raise")
    except (TypeError, ValueError) as exc:
        raise UserLabelsError(f"{source}: image_id is not numeric ({exc})") from exc
    if ids.isna().any() or not np.array_equal(ids.to_numpy(), ids.to_numpy().astype(np.int64)):
        raise UserLabelsError(f"{source}: image_id must be whole numbers without gaps")
    out = pd.DataFrame({
        "image_id": ids.astype("int64").to_numpy(),
        "tags": [format_tags(parse_tags(t)) for t in df["tags"]],
        "note": df["note"].fillna("").astype(str).to_numpy(),
        "updated": pd.to_datetime(df["updated"], utc=True).to_numpy(),
    })
    out["updated"] = pd.to_datetime(out["updated"], utc=True)
    if out["image_id"].duplicated().any():
        dup = out.loc[out["image_id"].duplicated(), "image_id"].iloc[0]
        raise UserLabelsError(f"{source}: image_id {dup} appears more than once")
    return out


def read_user_labels(project: Project | str | os.PathLike) -> pd.DataFrame:
    """The user-label table (empty when the project has none yet).

    Raises
    ------
    UserLabelsError
        When the file exists but cannot be read or has the wrong columns. The file is left as it is, so
        the labels in it can still be recovered.
    """
    project = as_project(project)
    path = _path(project)
    if not path.exists():
        return empty_user_labels()
    try:
        # one read of the whole file, so a concurrent atomic replace cannot mix two versions (see project.py)
        df = pd.read_parquet(io.BytesIO(path.read_bytes()))
    except Exception as exc:  # pyarrow raises several types for a damaged file
        raise UserLabelsError(
            f"{path}: cannot read the user labels ({exc.__class__.__name__}: {exc}). The file was left "
            "untouched; move it away (or restore a copy) to start a new label table.") from exc
    return validate_user_labels(df, str(path))


def write_user_labels(project: Project | str | os.PathLike, df: pd.DataFrame) -> Path:
    """Write the whole table atomically (rows with neither tags nor note are dropped)."""
    project = as_project(project)
    table = validate_user_labels(df, "labels to write")
    table = table[(table["tags"] != "") | (table["note"] != "")].sort_values("image_id")
    return atomic_write_parquet(table.reset_index(drop=True), _path(project))


@contextmanager
def locked(project: Project | str | os.PathLike) -> Iterator[None]:
    """Hold the project's exclusive user-label lock (between processes too) for a read-modify-write."""
    project = as_project(project)
    project.root.mkdir(parents=True, exist_ok=True)
    with open(project.root / LOCK_NAME, "a+") as f:
        fcntl.flock(f.fileno(), fcntl.LOCK_EX)
        try:
            yield
        finally:
            fcntl.flock(f.fileno(), fcntl.LOCK_UN)


@dataclass(frozen=True)
class LabelEdit:
    """What one change did, enough to undo it: the images, the tags added and removed, the note set, the
    rows of those images before the change, and the whole table after it."""

    image_ids: np.ndarray
    add: frozenset[str]
    remove: frozenset[str]
    note: str | None
    before: pd.DataFrame
    table: pd.DataFrame


def _apply(table: pd.DataFrame, changes: dict[int, tuple[set[str], str]], stamp: pd.Timestamp) -> pd.DataFrame:
    """``table`` with the rows of ``changes`` (image_id -> (tags, note)) replaced."""
    rows = [{"image_id": i, "tags": format_tags(t), "note": n, "updated": stamp} for i, (t, n) in changes.items()]
    if not rows:
        return table
    changed = pd.DataFrame(rows)
    return pd.concat([table[~table["image_id"].isin(changed["image_id"])], changed], ignore_index=True)


def _current(table: pd.DataFrame) -> dict[int, tuple[set[str], str]]:
    return {int(r.image_id): (set(parse_tags(r.tags)), str(r.note)) for r in table.itertuples()}


def edit_user_labels(project: Project | str | os.PathLike, image_ids: Iterable[int],
                     add: Iterable[str] = (), remove: Iterable[str] = (), note: str | None = None,
                     now: pd.Timestamp | None = None) -> LabelEdit:
    """Add and remove tags on, and optionally set the note of, ``image_ids``; saved at once.

    Parameters
    ----------
    project : path or Project
    image_ids : iterable of int
    add, remove : iterable of str
        Tags to add and to remove (normalised; a tag in both is added).
    note : str, optional
        New note for every image (None leaves notes alone; '' clears them).
    now : Timestamp, optional
        The ``updated`` time (default: now, UTC).

    Returns
    -------
    LabelEdit
        Give it to ``undo_user_labels`` to take the change back.
    """
    project = as_project(project)
    ids = np.unique(np.asarray(list(image_ids), dtype=np.int64))
    add_set = frozenset(normalise_tag(t) for t in add)
    remove_set = frozenset(normalise_tag(t) for t in remove) - add_set
    stamp = pd.Timestamp.now(tz="UTC") if now is None else pd.Timestamp(now).tz_convert("UTC")
    with locked(project):
        table = read_user_labels(project)  # raises (and writes nothing) if the file is damaged
        before = table[table["image_id"].isin(ids)].copy()
        current = _current(before)
        changes = {}
        for image_id in ids.tolist():
            tags, old_note = current.get(image_id, (set(), ""))
            new_tags = (tags | add_set) - remove_set
            new_note = old_note if note is None else str(note)
            if new_tags != tags or new_note != old_note:
                changes[image_id] = (new_tags, new_note)
        if changes:
            write_user_labels(project, _apply(table, changes, stamp))
            table = read_user_labels(project)
    return LabelEdit(ids, add_set, remove_set, note, before, table)


def undo_user_labels(project: Project | str | os.PathLike, edit: LabelEdit,
                     now: pd.Timestamp | None = None) -> pd.DataFrame:
    """Take back ``edit`` without touching what others changed since.

    Tags the edit added are removed again only from images that lacked them before; tags it removed come
    back only where they were; a note it set is put back to the old one unless someone changed it since.
    Returns the new table.
    """
    project = as_project(project)
    stamp = pd.Timestamp.now(tz="UTC") if now is None else pd.Timestamp(now).tz_convert("UTC")
    old = _current(edit.before)
    with locked(project):
        table = read_user_labels(project)
        current = _current(table[table["image_id"].isin(edit.image_ids)])
        changes = {}
        for image_id in edit.image_ids.tolist():
            old_tags, old_note = old.get(image_id, (set(), ""))
            tags, cur_note = current.get(image_id, (set(), ""))
            new_tags = (tags - (edit.add - old_tags)) | (edit.remove & old_tags)
            new_note = old_note if edit.note is not None and cur_note == edit.note else cur_note
            if new_tags != tags or new_note != cur_note:
                changes[image_id] = (new_tags, new_note)
        if changes:
            write_user_labels(project, _apply(table, changes, stamp))
        return read_user_labels(project)
