"""LabelTool: tag and annotate images or whole sessions in a thumbnail grid; every change is saved at once.

The grid is virtualised: only the rows in view are in the page and only their thumbnails are fetched, so 10k
photos scroll as smoothly as 100. It can be filtered by the linked explorer's selection, by tag and by date; in
follow mode (``follow_selection``, as in the App) it shows the photos selected in the other views. Click,
shift-click (range), ctrl-click (toggle) and the keyboard (arrows, shift+arrows, PageUp/PageDown, Home/End,
space, ctrl+a, 1-9 for the quick tags, ctrl+z) select and tag; notes are free text.

Every change goes straight to ``PROJECT/user_labels.parquet`` through ``ptl_core.user_labels`` (atomic,
locked read-modify-write), so a kernel crash or a closed tab loses nothing and reopening restores all.
Every LabelTool (and SampleExplorer) open on the same project in this kernel is refreshed after each change;
undo takes back the tags and note an edit changed, leaving later changes by others alone. The tags become
``tag_<name>`` columns of ``ptl_core.filters.sample_table``, i.e. the same ``--where`` expressions as
``ptl timelapse``.

Examples
--------
>>> tool = LabelTool("my_project", explorer=ex)      # doctest: +SKIP
>>> tool.add_tags(ex.selected_ids, ["snow"])          # doctest: +SKIP
>>> tool.labels                                       # doctest: +SKIP
"""

from __future__ import annotations

import logging
import weakref
from collections.abc import Iterable
from pathlib import Path

import anywidget
import numpy as np
import pandas as pd
import traitlets

from ptl_core.project import ProjectError, as_project
from ptl_core.user_labels import (
    LabelEdit,
    UserLabelsError,
    edit_user_labels,
    normalise_tag,
    parse_tags,
    read_user_labels,
    undo_user_labels,
)

from ._util import (
    IdArray,
    ImageSelection,
    SampleSource,
    ThumbnailServer,
    as_id_array,
    css_file,
    esm_file,
    id_serializers,
    load_samples,
    user_labels_changed,
    watch_user_labels,
)
from ._util import pack_columns as _pack_columns

log = logging.getLogger(__name__)

# every open tool per project folder, so one tool's change refreshes the others
_OPEN: dict[Path, weakref.WeakSet] = {}  # (kept for code that looks the open tools up)


def pack_tags(image_ids: np.ndarray, labels: pd.DataFrame) -> tuple[dict, dict]:
    """Tags of ``image_ids`` as CSR buffers (vocab, int32 offsets, int32 codes) and the non-empty notes."""
    by_id = labels.set_index("image_id")
    vocab: dict[str, int] = {}
    offsets = np.zeros(len(image_ids) + 1, np.int32)
    codes: list[int] = []
    notes: dict[str, str] = {}
    for k, image_id in enumerate(image_ids):
        if image_id in by_id.index:
            for t in parse_tags(by_id.at[image_id, "tags"]):
                codes.append(vocab.setdefault(t, len(vocab)))
            note = by_id.at[image_id, "note"]
            if note:
                notes[str(int(image_id))] = str(note)
        offsets[k + 1] = len(codes)
    packed = {"vocab": list(vocab), "offsets": memoryview(offsets.astype("<i4").tobytes()),
              "codes": memoryview(np.asarray(codes, "<i4").tobytes())}
    return packed, notes


class LabelTool(ImageSelection, anywidget.AnyWidget):
    """A virtualised thumbnail grid for tagging and annotating a project's images or sessions.

    Parameters
    ----------
    project : path or Project
        The project folder (labels are saved in its ``user_labels.parquet``).
    group : {'image', 'session'}
        One tile per image, or one per session (tagging a session tags all its images).
    explorer : SampleExplorer, optional
        Link to an explorer: the grid then shows only the explorer's selection (when it has one).
    quick_tags : list of str, optional
        Tags offered as buttons and on keys 1-9 (default: the tags already used, most used first).
    page_size : int
        Tiles that PageUp/PageDown move by (0: one screen).
    height : int
        Height of the scrolling grid in pixels.
    follow_selection : bool
        Show only the photos selected elsewhere (another view, a filter, Python) while there is such a
        selection; selecting in the grid refines it without changing what is shown.
    """

    _esm = esm_file("labeltool")
    _css = css_file()

    items = traitlets.Dict().tag(sync=True)
    n = traitlets.Int(0).tag(sync=True)
    tags = traitlets.Dict().tag(sync=True)
    notes = traitlets.Dict().tag(sync=True)
    group = traitlets.Unicode("image").tag(sync=True)
    filter_ids = IdArray().tag(sync=True, **id_serializers)
    use_filter = traitlets.Bool(False).tag(sync=True)
    quick_tags = traitlets.List(traitlets.Unicode()).tag(sync=True)
    page_size = traitlets.Int(0).tag(sync=True)
    height = traitlets.Int(460).tag(sync=True)
    follow_selection = traitlets.Bool(False).tag(sync=True)
    status = traitlets.Unicode("").tag(sync=True)
    undo_depth = traitlets.Int(0).tag(sync=True)

    def __init__(self, project: SampleSource, group: str = "image", explorer=None,
                 quick_tags: list[str] | None = None, page_size: int = 0, thumbnail_size: int = 256, **kwargs):
        if isinstance(project, pd.DataFrame):
            raise TypeError("LabelTool needs a project folder (it saves into PROJECT/user_labels.parquet), "
                            "not a DataFrame")
        if group not in ("image", "session"):
            raise ValueError(f"group must be 'image' or 'session', not {group!r}")
        # read the user labels first: a damaged table must stop us with its own clear message
        seen = self._file_stamp_of(as_project(project))
        labels = read_user_labels(as_project(project))
        table, proj = load_samples(project)
        self.project = proj
        self._table = table.sort_values(["time", "image_id"] if "time" in table else ["image_id"])
        self._table = self._table.reset_index(drop=True)
        self._ids = self._table["image_id"].to_numpy(np.int64)
        self._undo: list[LabelEdit] = []
        self._seen = seen  # (mtime, size) of the label file when last read
        packed_tags, notes = pack_tags(self._ids, labels)
        if quick_tags is None:
            counts = pd.Series([t for cell in labels["tags"] for t in parse_tags(cell)]).value_counts()
            quick_tags = list(counts.index[:9])
        cols = [c for c in ("image_id", "session", "time", "date", "is_primary", "registered") if c in table]
        super().__init__(items=_pack_columns(self._table, cols), n=len(self._table), tags=packed_tags,
                         notes=notes, group=group, quick_tags=list(quick_tags), page_size=page_size, **kwargs)
        images = self._table.set_index("image_id")["image"]
        self._thumbs = ThumbnailServer(proj, images, thumbnail_size)
        self._thumbs.attach(self)
        self.on_msg(self._on_message)
        _OPEN.setdefault(proj.root, weakref.WeakSet()).add(self)
        watch_user_labels(proj, self)
        if explorer is not None:
            self.link(explorer)

    # -- public API ----------------------------------------------------------------------------------
    @property
    def labels(self) -> pd.DataFrame:
        """The project's user-label table as saved on disk."""
        return read_user_labels(self.project)

    def link(self, explorer) -> None:
        """Show only ``explorer``'s selection (all images while it selects nothing)."""
        def follow(change=None):
            self.filter_ids = explorer.selected_ids
            self.use_filter = len(explorer.selected_ids) > 0

        explorer.observe(follow, "selected_ids")
        follow()

    def add_tags(self, image_ids: Iterable[int], tags: Iterable[str]) -> None:
        """Add ``tags`` to the images (saved at once)."""
        self._edit(as_id_array(image_ids), add=list(tags))

    def remove_tags(self, image_ids: Iterable[int], tags: Iterable[str]) -> None:
        """Remove ``tags`` from the images (saved at once)."""
        self._edit(as_id_array(image_ids), remove=list(tags))

    def set_note(self, image_ids: Iterable[int], note: str) -> None:
        """Set the note of the images ('' clears it; saved at once)."""
        self._edit(as_id_array(image_ids), note=str(note))

    def undo(self) -> bool:
        """Undo this tool's last change; False when there is nothing to undo."""
        if not self._undo:
            self.status = "nothing to undo"
            return False
        edit = self._undo.pop()
        try:
            undo_user_labels(self.project, edit)
        except (UserLabelsError, ProjectError, OSError) as exc:
            self._undo.append(edit)
            self._fail(exc)
            return False
        self.undo_depth = len(self._undo)
        self.status = f"undone: change of {len(edit.image_ids)} image(s)"
        self._broadcast()
        return True

    def refresh(self) -> None:
        """Re-read the label table from disk (e.g. after another process changed it)."""
        stamp = self._file_stamp()
        try:
            labels = read_user_labels(self.project)
        except UserLabelsError as exc:
            self._fail(exc)
            return
        self._seen = stamp
        self.tags, self.notes = pack_tags(self._ids, labels)

    def sync(self) -> bool:
        """Refresh if the label file changed since this tool last read it (another kernel or process).

        The page calls this every few seconds; returns whether it refreshed. Every widget of this kernel that
        shows the labels (other tools, the explorer's tag histograms) re-reads them too.
        """
        if self._file_stamp() == self._seen:
            return False
        user_labels_changed(self.project)
        return True

    def _user_labels_changed(self) -> None:
        self.refresh()

    def _file_stamp(self) -> tuple[int, int] | None:
        return self._file_stamp_of(self.project)

    @staticmethod
    def _file_stamp_of(project) -> tuple[int, int] | None:
        try:
            st = project.path("user_labels").stat()
        except FileNotFoundError:
            return None
        return st.st_mtime_ns, st.st_size

    # -- internals -------------------------------------------------------------------------------
    def _edit(self, ids: np.ndarray, add=(), remove=(), note: str | None = None) -> None:
        ids = ids[np.isin(ids, self._ids)]
        if ids.size == 0:
            self.status = "no images selected"
            return
        try:
            edit = edit_user_labels(self.project, ids, add=add, remove=remove, note=note)
        except (UserLabelsError, ProjectError, ValueError, OSError) as exc:
            self._fail(exc)
            return
        self._undo.append(edit)
        self.undo_depth = len(self._undo)
        changes = [*(f"+{normalise_tag(t)}" for t in add), *(f"-{normalise_tag(t)}" for t in remove)]
        what = ", ".join(changes + (["note"] if note is not None else []))
        self.status = f"saved {what} on {ids.size} image(s)"
        self._broadcast()

    def _fail(self, exc: Exception) -> None:
        self.status = f"error: {exc}"
        log.error("%s", exc)

    def _broadcast(self) -> None:
        user_labels_changed(self.project)

    def _on_message(self, _widget, content, buffers) -> None:
        if not isinstance(content, dict):
            return
        kind = content.get("type")
        # the ids travel as one int64 buffer (thousands may be selected), not as a JSON list
        ids = as_id_array(np.frombuffer(bytes(buffers[0]), "<i8")) if buffers else as_id_array(
            content.get("ids", []))
        if kind == "edit":
            self._edit(ids, add=content.get("add", []), remove=content.get("remove", []))
        elif kind == "note":
            self._edit(ids, note=str(content.get("note", "")))
        elif kind == "undo":
            self.undo()
        elif kind == "sync":
            self.sync()
