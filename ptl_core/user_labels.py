"""People's tags and notes per image: ``PROJECT/user_labels.parquet``.

One row per image that has a tag or a note: ``image_id`` (int64), ``tags`` (str, comma-separated, sorted,
no repeats), ``note`` (str) and ``updated`` (UTC timestamp of the last change), and the photo's identity,
``image`` (its path relative to the image folder) and ``sha1`` (its content hash). Nothing recomputes this
table; it is written only by people (the LabelTool widget or these functions), so it is guarded closely:

- every write is atomic (a temporary file renamed over the table), so a crash never leaves half a table;
- every change is a read-modify-write under the project's user-label lock (``Project.lock``), so two widgets or
  processes editing the same project never lose each other's changes;
- a table that cannot be read raises ``UserLabelsError`` naming the file, and is never overwritten;
- tags follow the photo, not a row number: after a rebuilt catalog or a re-ingest that gives photos other ids,
  ``reattach_user_labels`` (run by ingest) finds each row's photo again by ``sha1``, else by ``image``, and moves
  the row to its new ``image_id``. A row whose photo is not in the catalog any more is kept with ``image_id``
  -1 (and re-attached when the photo comes back); nothing a person wrote is dropped. Tables written before these
  columns existed get them filled in from the catalog the ids referred to.

Tag names are normalised to lower case with runs of other characters replaced by ``_`` (``"Snow day"`` ->
``"snow_day"``), so each tag is a valid ``tag_<name>`` column of ``ptl_core.filters.sample_table`` and the
same word typed twice is one tag.
"""

from __future__ import annotations

import io
import os
import re
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from .project import Project, ProjectError, as_project, atomic_write_parquet

USER_LABEL_COLUMNS = ["image_id", "tags", "note", "updated"]
IDENTITY_COLUMNS = ["image", "sha1"]
DETACHED = -1  # image_id of a row whose photo is not in the catalog now
LOCK_NAME = ".user_labels.lock"
LOCK_TIMEOUT_S = 60.0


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
        "image": pd.Series(dtype="object"),
        "sha1": pd.Series(dtype="object"),
    })


def _path(project: Project) -> Path:
    return project.path("user_labels")


def validate_user_labels(df: pd.DataFrame, source: str = "user labels") -> pd.DataFrame:
    """Check the columns and types and normalise tags; UserLabelsError naming ``source`` if malformed.

    A table without the identity columns (written before they existed) gets them empty.
    """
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

    def text(col: str) -> np.ndarray:
        if col not in df.columns:
            return np.full(len(df), "", dtype=object)
        return df[col].fillna("").astype(str).to_numpy(dtype=object)

    out = pd.DataFrame({
        "image_id": ids.astype("int64").to_numpy(),
        "tags": [format_tags(parse_tags(t)) for t in df["tags"]],
        "note": text("note"),
        "updated": pd.to_datetime(df["updated"], utc=True).to_numpy(),
        "image": text("image"),
        "sha1": text("sha1"),
    })
    out["updated"] = pd.to_datetime(out["updated"], utc=True)
    attached = out["image_id"] >= 0
    if out.loc[attached, "image_id"].duplicated().any():
        dup = out.loc[attached & out["image_id"].duplicated(), "image_id"].iloc[0]
        raise UserLabelsError(f"{source}: image_id {dup} appears more than once")
    return out


def attached(table: pd.DataFrame) -> pd.DataFrame:
    """The rows whose photo is in the catalog (``image_id`` >= 0)."""
    return table[table["image_id"] >= 0]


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
        df = pd.read_parquet(io.BytesIO(path.read_bytes()), use_threads=False)  # see project.read_parquet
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
    """Hold the project's user-label lock (between threads and processes, on every platform) for a
    read-modify-write; waits up to ``LOCK_TIMEOUT_S`` seconds for another writer."""
    project = as_project(project)
    project.root.mkdir(parents=True, exist_ok=True)
    with project.lock("edit user labels", scope="user_labels", timeout=LOCK_TIMEOUT_S):
        yield


def _identities(project: Project, ids) -> dict[int, tuple[str, str]]:
    """image_id -> (image, sha1) from the catalog ({} without one)."""
    if not project.has("catalog"):
        return {}
    try:
        cat = project.read("catalog")
    except ProjectError:
        return {}
    cat = cat[cat["image_id"].isin(list(ids))]
    images = cat["image"] if "image" in cat else pd.Series("", index=cat.index)
    hashes = cat["sha1"] if "sha1" in cat else pd.Series("", index=cat.index)
    return {int(i): (str(im), str(h)) for i, im, h in zip(cat["image_id"], images, hashes, strict=True)}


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


def _apply(table: pd.DataFrame, changes: dict[int, tuple[set[str], str]], stamp: pd.Timestamp,
           identity: dict[int, tuple[str, str]] | None = None) -> pd.DataFrame:
    """``table`` with the attached rows of ``changes`` (image_id -> (tags, note)) replaced."""
    identity = identity or {}
    known = {int(r.image_id): (r.image, r.sha1) for r in attached(table).itertuples()}
    rows = []
    for i, (t, n) in changes.items():
        image, sha1 = identity.get(i) or known.get(i) or ("", "")
        rows.append({"image_id": i, "tags": format_tags(t), "note": n, "updated": stamp, "image": image,
                     "sha1": sha1})
    if not rows:
        return table
    changed = pd.DataFrame(rows)
    keep = ~(table["image_id"].isin(changed["image_id"]) & (table["image_id"] >= 0))
    return pd.concat([table[keep], changed], ignore_index=True)


def _current(table: pd.DataFrame) -> dict[int, tuple[set[str], str]]:
    return {int(r.image_id): (set(parse_tags(r.tags)), str(r.note)) for r in attached(table).itertuples()}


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
        before = attached(table)[attached(table)["image_id"].isin(ids)].copy()
        current = _current(before)
        changes = {}
        for image_id in ids.tolist():
            tags, old_note = current.get(image_id, (set(), ""))
            new_tags = (tags | add_set) - remove_set
            new_note = old_note if note is None else str(note)
            if new_tags != tags or new_note != old_note:
                changes[image_id] = (new_tags, new_note)
        if changes:
            write_user_labels(project, _apply(table, changes, stamp, _identities(project, changes)))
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
        current = _current(attached(table)[attached(table)["image_id"].isin(edit.image_ids)])
        changes = {}
        for image_id in edit.image_ids.tolist():
            old_tags, old_note = old.get(image_id, (set(), ""))
            tags, cur_note = current.get(image_id, (set(), ""))
            new_tags = (tags - (edit.add - old_tags)) | (edit.remove & old_tags)
            new_note = old_note if edit.note is not None and cur_note == edit.note else cur_note
            if new_tags != tags or new_note != cur_note:
                changes[image_id] = (new_tags, new_note)
        if changes:
            write_user_labels(project, _apply(table, changes, stamp, _identities(project, changes)))
        return read_user_labels(project)


@dataclass
class ReattachReport:
    """What :func:`reattach_user_labels` did; ``messages`` name each photo concerned."""

    moved: int = 0
    detached: list[str] = field(default_factory=list)
    returned: int = 0
    filled: int = 0
    merged: int = 0
    messages: list[str] = field(default_factory=list)


def _describe(image: str, sha1: str, image_id: int) -> str:
    return image or (f"sha1 {sha1[:12]}" if sha1 else f"image_id {image_id}")


def reattach_user_labels(project: Project | str | os.PathLike, catalog: pd.DataFrame,
                         previous: pd.DataFrame | None = None) -> ReattachReport:
    """Point every user-label row at its photo in ``catalog`` again (see the module docstring).

    Parameters
    ----------
    project : path or Project
    catalog : DataFrame
        The catalog as it is now (``image_id``, ``image``, ``sha1``).
    previous : DataFrame, optional
        The catalog the table's ids referred to until now (before a re-ingest); fills the identity of rows
        written before the identity columns existed. Without it, such rows keep their ids as they are.

    Returns
    -------
    ReattachReport
        Rows moved to new ids, rows whose photo is gone (kept, ``image_id`` -1), rows given back their photo.
    """
    project = as_project(project)
    report = ReattachReport()
    if not project.has("user_labels"):
        return report
    with locked(project):
        table = read_user_labels(project)
        if table.empty:
            return report
        by_sha = {str(h): int(i) for i, h in zip(catalog["image_id"], catalog["sha1"], strict=True) if str(h)}
        by_image = {str(im): int(i) for i, im in zip(catalog["image_id"], catalog["image"], strict=True)}
        prev = {}
        if previous is not None and len(previous):
            prev = {int(i): (str(im), str(h))
                    for i, im, h in zip(previous["image_id"], previous["image"], previous["sha1"], strict=True)}
        now_ids = set(by_image.values())
        out = table.copy()
        for k, row in table.iterrows():
            image_id, image, sha1 = int(row["image_id"]), str(row["image"]), str(row["sha1"])
            if not image and not sha1:
                if image_id in prev:
                    image, sha1 = prev[image_id]
                    report.filled += 1
                elif previous is None and image_id in now_ids:
                    continue  # an older table and no earlier catalog to check it against: keep the id
                out.loc[k, ["image", "sha1"]] = [image, sha1]
            new_id = by_sha.get(sha1) if sha1 else None
            if new_id is None and image:
                new_id = by_image.get(image)
            if new_id is None:
                new_id = image_id if (not image and not sha1 and image_id in now_ids) else DETACHED
            if new_id == image_id:
                continue
            out.loc[k, "image_id"] = new_id
            what = _describe(image, sha1, image_id)
            if new_id == DETACHED:
                report.detached.append(what)
                report.messages.append(f"user labels: tags of {what} kept, but the photo is not in the catalog "
                                       f"any more (row kept with image_id {DETACHED})")
            elif image_id == DETACHED:
                report.returned += 1
                report.messages.append(f"user labels: tags of {what} attached again (image_id {new_id})")
            else:
                report.moved += 1
        out = _merge_rows(out, report)
        if report.moved:
            report.messages.insert(0, f"user labels: {report.moved} row(s) followed their photo to a new image_id")
        if report.moved or report.detached or report.returned or report.filled or report.merged:
            write_user_labels(project, out)
    return report


def _merge_rows(table: pd.DataFrame, report: ReattachReport) -> pd.DataFrame:
    """Rows that now point at the same photo (a detached row whose photo came back while it has a new row) become
    one: tags united, the newest note kept."""
    att = table[table["image_id"] >= 0]
    dup_ids = att.loc[att["image_id"].duplicated(), "image_id"].unique()
    if len(dup_ids) == 0:
        return table
    merged = []
    for i in dup_ids:
        rows = att[att["image_id"] == i].sort_values("updated")
        tags = set().union(*(parse_tags(t) for t in rows["tags"]))
        notes = [n for n in rows["note"] if n]
        last = rows.iloc[-1]
        merged.append({"image_id": int(i), "tags": format_tags(tags), "note": notes[-1] if notes else "",
                       "updated": last["updated"], "image": last["image"], "sha1": last["sha1"]})
        report.merged += len(rows) - 1
    rest = table[~((table["image_id"] >= 0) & table["image_id"].isin(dup_ids))]
    return pd.concat([rest, pd.DataFrame(merged)], ignore_index=True)
