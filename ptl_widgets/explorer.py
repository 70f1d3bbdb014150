"""SampleExplorer: linked views of every sample of a project, with brushing that Python can read and set.

Views: day of year vs time of day, sun azimuth vs altitude, the time line of sessions (time vs session) and a
histogram of each label. Brushing (box) or lassoing in any view selects in all of them (shift adds, alt
subtracts); the selection is the synced ``selected_ids`` trait and ``explorer.selected`` gives those rows.
Points are rasterised on a canvas, so 50k samples stay interactive; hovering shows the thumbnail and labels.

Examples
--------
>>> ex = SampleExplorer("my_project")              # doctest: +SKIP
>>> ex                                              # doctest: +SKIP
>>> ex.selected[["image", "cloud_cover"]]           # the brushed rows
>>> ex.select("cloud_cover < 20 and tag_snow")      # set the selection from Python (filters.select)
"""

from __future__ import annotations

import anywidget
import pandas as pd
import traitlets

from ._util import ImageSelection, SampleSource, ThumbnailServer, esm_file, load_samples, pack_columns

DEFAULT_VIEWS = [("day_of_year", "time_of_day"), ("sun_azimuth", "sun_altitude"), ("time", "session")]
DEFAULT_HISTOGRAMS = ["cloud_cover", "sun_altitude", "time_of_day", "registered", "is_primary"]
DEFAULT_HOVER = ["image", "time", "session", "cloud_cover", "sun_altitude", "tags", "registered"]
# columns that are never worth plotting or colouring by
_HIDDEN = {"sha1", "image", "note", "reference", "camera", "format", "time_source", "cloud_source"}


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
    color_by : str
        Column colouring the points ('' for none).
    thumbnail_size : int
        Longer side of hover thumbnails in pixels.
    """

    _esm = esm_file("explorer")

    columns = traitlets.Dict().tag(sync=True)
    n = traitlets.Int(0).tag(sync=True)
    views = traitlets.List().tag(sync=True)
    histograms = traitlets.List(traitlets.Unicode()).tag(sync=True)
    color_by = traitlets.Unicode("").tag(sync=True)
    hover_columns = traitlets.List(traitlets.Unicode()).tag(sync=True)
    panel_width = traitlets.Int(340).tag(sync=True)
    panel_height = traitlets.Int(260).tag(sync=True)
    point_size = traitlets.Int(3).tag(sync=True)

    def __init__(self, project: SampleSource, views: list[tuple[str, str]] | None = None,
                 histograms: list[str] | None = None, color_by: str = "cloud_cover",
                 thumbnail_size: int = 256, **kwargs):
        table, self.project = load_samples(project)
        self._table = table
        shown = [c for c in table.columns if c not in _HIDDEN]
        views = [list(v) for v in (views or DEFAULT_VIEWS) if v[0] in table and v[1] in table]
        hist = [h for h in (histograms or DEFAULT_HISTOGRAMS) if h in table]
        hist += [c for c in table.columns if str(c).startswith("tag_") and c not in hist]
        super().__init__(
            columns=pack_columns(table, ["image_id"] + [c for c in shown if c != "image_id"]),
            n=len(table), views=views, histograms=hist,
            color_by=color_by if color_by in table else "",
            hover_columns=[c for c in DEFAULT_HOVER if c in table],
            **kwargs,
        )
        images = table.set_index("image_id")["image"] if "image" in table else pd.Series(dtype=str)
        self._thumbs = ThumbnailServer(self.project, images, thumbnail_size)
        self._thumbs.attach(self)

    @property
    def table(self) -> pd.DataFrame:
        """Every sample shown (the sample table)."""
        return self._table
