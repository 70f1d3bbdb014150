"""Helpers shared by the widgets: the ES module loader, loading samples, packing columns as binary buffers,
the selection (``IdArray`` trait and ``ImageSelection``), JPEG bytes and thumbnails.

Large arrays never travel as JSON lists: each column goes to the browser as one little-endian typed-array
buffer (``pack_columns``) and the selection as int64 bytes (``IdArray``). Thumbnails are made once per image
and size, cached in ``PROJECT/thumbnails/images_<size>/<image_id>.jpg`` and sent on request.
"""

from __future__ import annotations

import io
import json
import logging
import os
import warnings
import weakref
from collections.abc import Iterable, Sequence
from pathlib import Path

import numpy as np
import pandas as pd
import traitlets

from ptl_core.filters import sample_table
from ptl_core.filters import select as select_where
from ptl_core.images import ImageReadError, read_image
from ptl_core.project import Project, ProjectError, as_project, atomic_write_bytes

log = logging.getLogger(__name__)

STATIC_DIR = Path(__file__).resolve().parent / "static"


def missing_bundle_message(path: Path) -> str:
    return (f"{path} is missing: this widget's JavaScript was not built. Reinstall pocket-timelapse (its "
            "wheels carry the bundles); from a clone, run `npm ci && npm run build`.")


def esm_file(name: str) -> Path | str:
    """The ``_esm`` of a widget: the built ES module ``static/<name>.js``.

    A Path, so that anywidget reloads it on change under ``ANYWIDGET_HMR=1``. Where the bundle is missing
    the Python side still works (traits, selection, rendering); the widget's output then says how to build
    it, and a RuntimeWarning says so once at import.
    """
    path = STATIC_DIR / f"{name}.js"
    if path.exists():
        return path
    msg = missing_bundle_message(path)
    warnings.warn(msg, RuntimeWarning, stacklevel=2)
    return ("export default { render({ el }) { const p = document.createElement('pre'); "
            f"p.style.color = '#b00020'; p.textContent = {json.dumps(msg)}; el.append(p); }} }};")


def css_file() -> Path | str:
    """The ``_css`` of every widget: ``static/widgets.css`` (built from js/lib/widgets.css), '' when missing.

    Its rules are scoped under ``.ptl-root`` and take their colours from JupyterLab's ``--jp-*`` theme
    variables (VS Code's, then light defaults, where those are absent), so the widgets follow the theme.
    """
    path = STATIC_DIR / "widgets.css"
    return path if path.exists() else ""


# -- samples ---------------------------------------------------------------------------------------------
SampleSource = Project | str | os.PathLike | pd.DataFrame


def load_samples(source: SampleSource) -> tuple[pd.DataFrame, Project | None]:
    """The per-image sample table of a project folder, a Project or a catalog DataFrame.

    Returns the table (``ptl_core.filters.sample_table``: catalog + labels + tags + registration) and the
    Project, or None for a DataFrame.
    """
    if isinstance(source, pd.DataFrame):
        if "image_id" not in source.columns:
            raise ValueError("the sample DataFrame has no image_id column (see docs/architecture.md)")
        return sample_table(source).reset_index(drop=True), None
    project = as_project(source)
    if not project.has("catalog"):
        raise ProjectError(f"{project.path('catalog')}: no catalog yet; run `ptl ingest` first")
    return sample_table(project).reset_index(drop=True), project


# -- binary columns -----------------------------------------------------------------------------------
def pack_column(values: pd.Series) -> dict | None:
    """One column as a binary buffer the browser decodes without parsing (js/lib/buffers.ts).

    Numbers become float32 (float64 for ids and times, which need the precision); times are milliseconds
    since the epoch. Booleans, strings and categories become int32 codes plus the list of categories.
    Returns None for columns that cannot be shown (lists, objects).
    """
    s = values
    if isinstance(s.dtype, pd.DatetimeTZDtype) or pd.api.types.is_datetime64_any_dtype(s.dtype):
        t = pd.to_datetime(s, utc=True)
        ns = t.dt.tz_localize(None).to_numpy("datetime64[ns]").astype(np.int64).astype(np.float64)
        ms = np.where(t.isna().to_numpy(), np.nan, ns / 1e6)  # ms since the epoch
        return {"kind": "num", "dtype": "float64", "data": memoryview(ms.astype("<f8").tobytes()),
                "time": True}
    if pd.api.types.is_bool_dtype(s.dtype):
        codes = s.fillna(False).astype(bool).to_numpy().astype("<i4")
        return {"kind": "cat", "codes": memoryview(codes.tobytes()), "categories": ["False", "True"]}
    if pd.api.types.is_numeric_dtype(s.dtype):
        arr = pd.to_numeric(s, errors="coerce").to_numpy(np.float64, na_value=np.nan)
        wide = s.name == "image_id" or pd.api.types.is_integer_dtype(s.dtype) and np.nanmax(
            np.abs(arr), initial=0) > 2**24
        dtype = "<f8" if wide else "<f4"
        return {"kind": "num", "dtype": "float64" if wide else "float32",
                "data": memoryview(arr.astype(dtype).tobytes())}
    if isinstance(s.dtype, pd.CategoricalDtype) or pd.api.types.is_string_dtype(s.dtype) or s.dtype == object:
        try:  # vectorised; lists, dicts and arrays are unhashable and end up here
            codes, uniques = pd.factorize(s, sort=True, use_na_sentinel=True)
        except TypeError:
            return None
        return {"kind": "cat", "codes": memoryview(np.asarray(codes, "<i4").tobytes()),
                "categories": [str(c) for c in uniques]}
    return None


def pack_columns(df: pd.DataFrame, columns: Iterable[str] | None = None) -> dict:
    """``{name: packed column}`` for the given (default: all displayable) columns of ``df``."""
    out = {}
    for name in (df.columns if columns is None else columns):
        if name not in df.columns:
            raise KeyError(f"no column {name!r}; columns are {', '.join(map(str, df.columns))}")
        packed = pack_column(df[name])
        if packed is not None:
            out[str(name)] = packed
    return out


# -- id arrays (the selection) ---------------------------------------------------------------------
def as_id_array(ids: object) -> np.ndarray:
    """Image ids as a sorted, unique, read-only int64 array (from a list, array, Series or DataFrame)."""
    if ids is None:
        arr = np.zeros(0, np.int64)
    elif isinstance(ids, pd.DataFrame):
        if "image_id" not in ids.columns:
            raise ValueError("a DataFrame selection needs an image_id column")
        arr = ids["image_id"].to_numpy()
    else:
        arr = np.asarray(list(ids) if not hasattr(ids, "__len__") else ids)
    if arr.dtype == bool:
        raise TypeError("give image ids, not a boolean mask")
    if arr.size and not np.issubdtype(arr.dtype, np.integer):
        as_int = arr.astype(np.int64)
        if not np.array_equal(as_int, arr):
            raise ValueError("image ids must be whole numbers")
        arr = as_int
    out = np.unique(arr.astype(np.int64).ravel())
    out.setflags(write=False)
    return out


def ids_to_json(value: np.ndarray, widget: object = None) -> memoryview:
    return memoryview(np.ascontiguousarray(value, dtype="<i8").tobytes())


def ids_from_json(value: object, widget: object = None) -> np.ndarray:
    # bytes from the browser arrive as a memoryview (or bytes); an empty selection may arrive as None
    if value is None:
        return as_id_array(None)
    if isinstance(value, (list, tuple)):
        return as_id_array(value)
    return as_id_array(np.frombuffer(bytes(value), dtype="<i8"))


class IdArray(traitlets.TraitType):
    """A trait holding image ids as a sorted unique int64 array, synced as int64 bytes."""

    info_text = "image ids (sequence of int)"
    default_value = np.zeros(0, np.int64)

    def validate(self, obj, value):
        try:
            return as_id_array(value)
        except (TypeError, ValueError) as exc:
            self.error(obj, value, info=str(exc))


id_serializers = {"to_json": ids_to_json, "from_json": ids_from_json}


class ImageSelection(traitlets.HasTraits):
    """The selection API every image-selecting widget shares (mixed in before ``anywidget.AnyWidget``).

    ``selected_ids`` is the synced ``IdArray`` (sorted unique int64; the browser sets it too) and
    ``selected`` the widget's table rows of those images, in table order. The widget keeps its rows in
    ``self._table`` (an ``image_id`` column).
    """

    selected_ids = IdArray().tag(sync=True, **id_serializers)
    _table: pd.DataFrame

    @property
    def selected(self) -> pd.DataFrame:
        """The selected rows of the widget's table (all columns)."""
        return self._table[self._table["image_id"].isin(self.selected_ids)]

    def select(self, what: str | object) -> np.ndarray:
        """Set the selection: a filter expression (``ptl_core.filters.select``), image ids or a DataFrame.

        Returns the selected ids. Ids that are not in the table are dropped.
        """
        if isinstance(what, str):
            ids = as_id_array(select_where(self._table, what)["image_id"].to_numpy())
        else:
            ids = as_id_array(what)
        self.selected_ids = ids[np.isin(ids, self._table["image_id"].to_numpy())]
        return self.selected_ids

    def clear(self) -> None:
        """Select nothing."""
        self.selected_ids = []


# -- user labels changed: every widget showing them re-reads ------------------------------------------
_LABEL_WATCHERS: dict[Path, weakref.WeakSet] = {}


def watch_user_labels(project: Project, widget) -> None:
    """Call ``widget._user_labels_changed()`` whenever a widget of this kernel saves the project's user labels."""
    _LABEL_WATCHERS.setdefault(project.root, weakref.WeakSet()).add(widget)


def user_labels_changed(project: Project) -> None:
    """Tell every watching widget of ``project`` that ``user_labels.parquet`` changed (the LabelTool calls this)."""
    for widget in list(_LABEL_WATCHERS.get(project.root, ())):
        try:
            widget._user_labels_changed()
        except Exception as exc:  # one broken view must not stop the others (or the save) from going on
            log.error("%s could not re-read the user labels: %s", type(widget).__name__, exc)


# -- JPEG and thumbnails ----------------------------------------------------------------------------
def jpeg_bytes(rgb: np.ndarray, quality: int = 85) -> bytes:
    """JPEG bytes of a uint8 (H, W, 3) image (what the widgets' ``*_jpeg`` traits and thumbnails hold)."""
    from PIL import Image  # local: importing a widget needs no PIL until an image is sent

    buf = io.BytesIO()
    Image.fromarray(rgb).save(buf, format="JPEG", quality=quality)
    return buf.getvalue()


def thumbnail_path(project: Project, image_id: int, size: int) -> Path:
    """Where the thumbnail of ``image_id`` at ``size`` px (longer side) is cached."""
    return project.thumbnails_dir / f"images_{int(size)}" / f"{int(image_id)}.jpg"


def thumbnail_bytes(project: Project, image_id: int, image: str, size: int = 256) -> bytes:
    """JPEG bytes of the thumbnail, made (and cached atomically) on first use.

    Raises ImageReadError naming the file when the photo cannot be read.
    """
    path = thumbnail_path(project, image_id, size)
    if path.exists():
        return path.read_bytes()
    data = jpeg_bytes(read_image(project.image_path(image), max_size=size), quality=82)
    atomic_write_bytes(path, data)
    return data


class ThumbnailServer:
    """Answers the browser's ``{"type": "thumbnails", "ids": [...]}`` messages for one widget.

    Replies ``{"type": "thumbnails", "ids": [...], "has": [...]}`` with one JPEG buffer per id that has one.
    Images that cannot be read are reported once in the log and answered with ``has: false``.
    """

    def __init__(self, project: Project | None, images: pd.Series, size: int = 256):
        self.project = project
        self.size = size
        self.images = dict(zip(images.index.astype("int64"), images.astype(str), strict=True))
        self.failed: dict[int, str] = {}

    def reply(self, ids: Sequence[int]) -> tuple[dict, list[bytes]]:
        has, buffers = [], []
        for raw in ids:
            image_id = int(raw)
            data = self.get(image_id)
            has.append(data is not None)
            if data is not None:
                buffers.append(data)
        return {"type": "thumbnails", "ids": [int(i) for i in ids], "has": has}, buffers

    def get(self, image_id: int) -> bytes | None:
        if self.project is None or image_id not in self.images or image_id in self.failed:
            return None
        try:
            return thumbnail_bytes(self.project, image_id, self.images[image_id], self.size)
        except (ImageReadError, ProjectError, OSError) as exc:
            self.failed[image_id] = str(exc)
            log.warning("thumbnail skipped: %s", exc)
            return None

    def attach(self, widget) -> None:
        """Serve thumbnail requests coming from ``widget``'s views."""

        def handle(_widget, content, _buffers):
            if isinstance(content, dict) and content.get("type") == "thumbnails":
                msg, buffers = self.reply(content.get("ids", []))
                widget.send(msg, buffers)

        widget.on_msg(handle)
