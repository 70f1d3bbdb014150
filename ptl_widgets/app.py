"""App: the four widgets in one layout, linked by one selection, in JupyterLab or served as a page (``ptl app``).

``App(project)`` lays out the sample explorer and the label tool side by side, the alignment graph view and the
scrubber (with the selection's time-lapse player) below them; each section collapses. The parts stay reachable
as ``app.explorer``, ``app.labels``, ``app.graph`` and ``app.scrubber``, each an ordinary widget of this package.

One selection
    Every part has the synced ``selected_ids`` trait, and so has the App. The App keeps them equal in two
    places: in the browser, its front end listens to the five models and copies a change to the others at once
    (``js/app.ts``: no round trip through the kernel, so a page served by Voila links its views as fast as they
    draw), and in Python, an observer copies a change made in Python (``app.explorer.select(...)``, a
    notebook cell) to the other parts. A change that came from the browser is left to the browser's link (its
    front end has already copied it; copying it again from here could race a newer brush), which the observer
    tells by ipywidgets' property lock.
Filter box
    Text typed in the page is evaluated by ``ptl_core.filters.select`` (the same language as ``ptl timelapse
    --where``), never run as code; an error is shown under the box and leaves the selection alone.
Tags
    Tags added in the label tool are written at once to ``user_labels.parquet`` and every widget of the kernel
    showing them re-reads them, so the explorer's ``tag_<name>`` histograms follow without a reload.

Examples
--------
>>> from ptl_widgets import App                  # doctest: +SKIP
>>> app = App("demo/project")                    # doctest: +SKIP
>>> app                                          # doctest: +SKIP
>>> app.select("cloud_cover < 20")               # doctest: +SKIP  (every part shows those photos)
>>> app.labels.add_tags(app.selected_ids, ["clear"])  # doctest: +SKIP
"""

from __future__ import annotations

import logging

import anywidget
import numpy as np
import pandas as pd
import traitlets

from ptl_core.filters import FilterError
from ptl_core.project import Project, ProjectError, as_project

from ._util import ImageSelection, SampleSource, css_file, esm_file

log = logging.getLogger(__name__)

SECTIONS = ("explorer", "labels", "graph", "scrubber")


class App(ImageSelection, anywidget.AnyWidget):
    """The exploration app: explorer, label tool, graph view and scrubber linked by one selection.

    Parameters
    ----------
    project : path or Project
        The project folder (its catalog is needed; registration, panoramas and a trained time-splatting
        model are used where present).
    where : str, optional
        A first selection, in the filter language (``ptl_core.filters.select``).
    collapsed : list of str, optional
        Sections to start collapsed (of ``explorer``, ``labels``, ``graph``, ``scrubber``).
    explorer, labels, graph, scrubber : dict, optional
        Keyword arguments for each part (``SampleExplorer``, ``LabelTool``, ``AlignmentGraphView``,
        ``SplatScrubber``), e.g. ``scrubber={"long_side": 256}``.
    """

    _esm = esm_file("app")
    _css = css_file()

    explorer = anywidget.WidgetTrait().tag(sync=True)
    labels = anywidget.WidgetTrait().tag(sync=True)
    graph = anywidget.WidgetTrait().tag(sync=True)
    scrubber = anywidget.WidgetTrait().tag(sync=True)
    title = traitlets.Unicode("").tag(sync=True)
    where = traitlets.Unicode("").tag(sync=True)  # the filter box (set by the page on Enter)
    where_status = traitlets.Unicode("").tag(sync=True)  # what the last filter did, or why it failed
    collapsed = traitlets.List(traitlets.Unicode()).tag(sync=True)
    render_ms = traitlets.Float(0.0).tag(sync=True)  # set by the page: until every part has drawn

    def __init__(self, project: Project | SampleSource, where: str | None = None,
                 collapsed: list[str] | None = None, explorer: dict | None = None, labels: dict | None = None,
                 graph: dict | None = None, scrubber: dict | None = None, **kwargs):
        from .explorer import SampleExplorer
        from .graphview import AlignmentGraphView
        from .labeltool import LabelTool
        from .scrubber import SplatScrubber

        if isinstance(project, pd.DataFrame):
            raise TypeError("App needs a project folder (the label tool saves into it), not a DataFrame")
        self.project = as_project(project)
        unknown = sorted(set(collapsed or ()) - set(SECTIONS))
        if unknown:
            raise ValueError(f"collapsed: unknown sections {unknown}; choose from {', '.join(SECTIONS)}")
        # sized for a JupyterLab tab: two scatter plots side by side in the explorer's half
        ex = SampleExplorer(self.project, **{"panel_width": 250, "panel_height": 200, **(explorer or {})})
        lt = LabelTool(self.project, **{"follow_selection": True, "height": 430, **(labels or {})})
        gv = AlignmentGraphView(self.project, **{"height": 340, **(graph or {})})
        sc = SplatScrubber(self.project, **{"long_side": 256, "frame_size": 256, "view": "image",
                                           "require_model": False, **(scrubber or {})})
        super().__init__(explorer=ex, labels=lt, graph=gv, scrubber=sc, title=self.project.root.name,
                         collapsed=list(collapsed or ()), **kwargs)
        self._linking = False
        for part in self.parts:
            part.observe(self._on_selection, "selected_ids")
        if where:
            self.where = where

    @property
    def _table(self) -> pd.DataFrame:
        # the explorer's sample table, which follows new tags (so the filter box knows tag_<name> at once)
        return self.explorer.table

    @property
    def parts(self) -> list:
        """The App and its four widgets: the models that share the selection."""
        return [self, self.explorer, self.labels, self.graph, self.scrubber]

    # -- one selection ------------------------------------------------------------------------------
    def _on_selection(self, change) -> None:
        source = change["owner"]
        # set by the browser: its App front end has copied it to the other views (and they tell the kernel)
        if self._linking or "selected_ids" in getattr(source, "_property_lock", {}):
            return
        ids = source.selected_ids
        self._linking = True
        try:
            for part in self.parts:
                if part is not source and not np.array_equal(part.selected_ids, ids):
                    part.selected_ids = ids
        finally:
            self._linking = False

    @traitlets.observe("where")
    def _on_where(self, change) -> None:
        text = str(change["new"]).strip()
        if not text:
            self.where_status = ""
            return
        try:
            ids = self.select(text)
        except (FilterError, ProjectError, ValueError, KeyError, TypeError) as exc:
            self.where_status = f"error: {exc}"
            return
        self.where_status = f"{len(ids)} photo{'s' if len(ids) != 1 else ''} match"


__all__ = ["App", "SECTIONS"]
