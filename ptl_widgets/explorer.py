"""SampleExplorer: linked views of every sample of a project, with brushing that Python can read and set.

Views: day of year vs time of day, sun azimuth vs altitude, the time line of sessions (time vs session) and a
histogram of each label. Brushing (box) or lassoing in any view selects in all of them (shift adds, alt
subtracts); the selection is the synced ``selected_ids`` trait and ``explorer.selected`` gives those rows.
Points are rasterised on a canvas, so 50k samples stay interactive; hovering shows the thumbnail and labels.
Points are coloured by cloud cover where it is known, else by the first known of sun altitude, time of day and
session; a histogram with nothing to show says why (e.g. "no cloud cover (offline)"). Tags saved by a LabelTool
in this kernel show in the tag histograms at once.

Examples
--------
>>> ex = SampleExplorer("my_project")              # doctest: +SKIP
>>> ex                                              # doctest: +SKIP
>>> ex.selected[["image", "cloud_cover"]]           # the brushed rows
>>> ex.select("cloud_cover < 20 and tag_snow")      # set the selection from Python (filters.select)
"""

from __future__ import annotations

import anywidget
import numpy as np
import pandas as pd
import traitlets

from ._util import (
    ImageSelection,
    SampleSource,
    ThumbnailServer,
    css_file,
    esm_file,
    load_samples,
    pack_columns,
    watch_user_labels,
)

DEFAULT_VIEWS = [("day_of_year", "time_of_day"), ("sun_azimuth", "sun_altitude"), ("time", "session")]
DEFAULT_HISTOGRAMS = ["cloud_cover", "sun_altitude", "time_of_day", "registered", "is_primary"]
DEFAULT_HOVER = ["image", "time", "session", "cloud_cover", "sun_altitude", "tags", "registered"]
# columns that are never worth plotting or colouring by
_HIDDEN = {"sha1", "image", "note", "reference", "camera", "format", "time_source", "cloud_source"}
# what to colour by when cloud cover is unknown (labels computed offline, no weather file)
COLOR_FALLBACKS = ("sun_altitude", "time_of_day", "day_of_year", "session")


def _known(values: pd.Series) -> bool:
    if pd.api.types.is_numeric_dtype(values) and not pd.api.types.is_bool_dtype(values):
        return bool(np.isfinite(pd.to_numeric(values, errors="coerce").to_numpy(np.float64, na_value=np.nan)).any())
    return bool(values.notna().any())


def default_color(table: pd.DataFrame) -> str:
    """``cloud_cover`` where any is known, else the first known of :data:`COLOR_FALLBACKS` ('' for none)."""
    for name in ("cloud_cover", *COLOR_FALLBACKS):
        if name in table and _known(table[name]):
            return name
    return ""


def histogram_notes(table: pd.DataFrame, columns: list[str]) -> dict[str, str]:
    """What to write in the histograms that have nothing to draw, e.g. ``{"cloud_cover": "no cloud cover
    (offline)"}`` when the labels were computed without weather data."""
    notes = {}
    for name in columns:
        if name in table and not _known(table[name]):
            label = str(name).replace("_", " ")
            offline = name == "cloud_cover" and (
                "cloud_source" not in table or table["cloud_source"].fillna("none").astype(str).eq("none").all())
            notes[str(name)] = f"no {label} (offline)" if offline else f"no {label} known"
    return notes


class SampleExplorer(ImageSelection, anywidget.AnyWidget):
    """Linked scatter plots and histograms of a project's samples with a shared selection.

    Parameters
    ----------
    project : path, Project or DataFrame
        A project folder (its catalog, labels, user labels and registration are joined by
        ``ptl_core.filters.sample_table``) or a catalog/sample DataFrame with an ``image_id`` column.
    views : list of (x, y) column pairs, optional
        Scatter plots to show; pairs naming absent columns are left out.
    histograms : list of str, optional
        Columns to show as histograms; every ``tag_<name>`` column is added.
    color_by : str, optional
        Column colouring the points ('' for none); default ``cloud_cover`` where any is known, else the
        first known of sun altitude, time of day, day of year and session.
    thumbnail_size : int
        Longer side of hover thumbnails in pixels.
    """

    _esm = esm_file("explorer")
    _css = css_file()

    columns = traitlets.Dict().tag(sync=True)
    n = traitlets.Int(0).tag(sync=True)
    views = traitlets.List().tag(sync=True)
    histograms = traitlets.List(traitlets.Unicode()).tag(sync=True)
    color_by = traitlets.Unicode("").tag(sync=True)
    histogram_notes = traitlets.Dict().tag(sync=True)  # column -> why its histogram is empty
    hover_columns = traitlets.List(traitlets.Unicode()).tag(sync=True)
    panel_width = traitlets.Int(340).tag(sync=True)
    panel_height = traitlets.Int(260).tag(sync=True)
    point_size = traitlets.Int(3).tag(sync=True)

    def __init__(self, project: SampleSource, views: list[tuple[str, str]] | None = None,
                 histograms: list[str] | None = None, color_by: str | None = None,
                 thumbnail_size: int = 256, **kwargs):
        table, self.project = load_samples(project)
        self._table = table
        views = [list(v) for v in (views or DEFAULT_VIEWS) if v[0] in table and v[1] in table]
        self._base_histograms = [h for h in (histograms or DEFAULT_HISTOGRAMS) if h in table]
        if color_by is None:
            color_by = default_color(table)
        hist = self._histogram_list()
        super().__init__(
            columns=self._packed(), n=len(table), views=views, histograms=hist,
            histogram_notes=histogram_notes(table, hist), color_by=color_by if color_by in table else "",
            hover_columns=[c for c in DEFAULT_HOVER if c in table],
            **kwargs,
        )
        images = table.set_index("image_id")["image"] if "image" in table else pd.Series(dtype=str)
        self._thumbs = ThumbnailServer(self.project, images, thumbnail_size)
        self._thumbs.attach(self)
        if self.project is not None:
            watch_user_labels(self.project, self)

    def _histogram_list(self) -> list[str]:
        hist = list(self._base_histograms)
        return hist + [c for c in self._table.columns if str(c).startswith("tag_") and c not in hist]

    def _packed(self) -> dict:
        shown = [c for c in self._table.columns if c not in _HIDDEN and c != "image_id"]
        return pack_columns(self._table, ["image_id", *shown])

    def _user_labels_changed(self) -> None:
        """Re-read the tags (a LabelTool saved): new tags get a histogram, removed ones lose theirs."""
        from ptl_core.filters import tag_columns
        from ptl_core.user_labels import read_user_labels

        tags = tag_columns(read_user_labels(self.project), self._table["image_id"])
        old = [c for c in self._table.columns if str(c).startswith("tag_")]
        table = self._table.drop(columns=[*old, "tags", "note"], errors="ignore")
        self._table = pd.concat([table, tags.set_index(table.index)], axis=1)
        hist = self._histogram_list()
        with self.hold_sync():
            self.columns = self._packed()
            self.histograms = hist
            self.histogram_notes = histogram_notes(self._table, hist)

    @property
    def table(self) -> pd.DataFrame:
        """Every sample shown (the sample table)."""
        return self._table
