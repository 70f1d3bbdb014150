"""JupyterLab widgets of pocket-timelapse (anywidget; the JavaScript is built from js/ into static/).

Widgets are imported on first use, so using one never imports what only another needs::

    from ptl_widgets import SampleExplorer, LabelTool
    from ptl_widgets import App        # all four, linked by one selection (ptl_widgets.app)
"""

from __future__ import annotations

import importlib

# public name -> module that defines it
_WIDGETS = {
    "SampleExplorer": "ptl_widgets.explorer",
    "LabelTool": "ptl_widgets.labeltool",
    "AlignmentGraphView": "ptl_widgets.graphview",
    "SplatScrubber": "ptl_widgets.scrubber",
    "App": "ptl_widgets.app",
}

__all__ = list(_WIDGETS)


def __getattr__(name: str):
    if name in _WIDGETS:
        return getattr(importlib.import_module(_WIDGETS[name]), name)
    raise AttributeError(f"module 'ptl_widgets' has no attribute {name!r}")
