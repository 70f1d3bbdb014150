"""AlignmentGraphView: the alignment graph of a project, drawn in the browser with WebGL2.

Nodes are coloured by capture date (or any column of ``ptl_core.filters.sample_table``), the reference is
drawn large, unregistered images as red rings, and each tree edge's width is proportional to how many images'
registration paths use it (paper Fig. 1). Separate components are laid out apart. The layout is computed once
in Python (``ptl_core.registration.ForceLayout``) and cached in ``PROJECT/graph/layout.parquet``.

Clicking a node sets ``clicked`` (an image id); the widget answers with ``path`` (image ids to the
reference), ``info`` (image, session, hops, inliers per path edge), a thumbnail and, with ``show_warp``, the
image warped onto the reference. The selection (ctrl-click or shift-drag in the browser) is the synced
``selected_ids`` trait, as in every widget of the package, so::

    view = AlignmentGraphView("my_project")
    view                                   # pick badly registered images in the browser
    view.selected                          # their rows of sample_table, to act on in Python
    view.select("hops > 5")                # or select from Python (ptl_core.filters.select)

Every array goes to the browser as a binary buffer (bytes traits), never as JSON lists.
"""

from __future__ import annotations

import logging
import os
from pathlib import Path

import anywidget
import numpy as np
import pandas as pd
import traitlets as t

from ptl_core.project import Project, as_project
from ptl_core.registration.graph_arrays import ForceLayout, GraphArrays, cached_layout, load_graph

from ._util import ImageSelection, css_file, esm_file, jpeg_bytes

log = logging.getLogger(__name__)

NODE_REGISTERED = 1
NODE_ROOT = 2
NODE_MINOR_COMPONENT = 4


def label_values(values: pd.Series) -> tuple[np.ndarray, list[str], list[float]]:
    """Map a label column to float32 values for the colour ramp, with legend end labels and range.

    Datetimes become days since the earliest (legend shows dates), booleans 0/1, strings category codes;
    missing values are NaN (drawn grey).
    """
    if isinstance(values.dtype, pd.DatetimeTZDtype) or pd.api.types.is_datetime64_any_dtype(values):
        times = pd.to_datetime(values, utc=True)
        t0 = times.min()
        days = ((times - t0).dt.total_seconds() / 86400.0).to_numpy(np.float64)
        known = np.isfinite(days)
        lo, hi = (float(days[known].min()), float(days[known].max())) if known.any() else (0.0, 1.0)
        legend = ([times.min().strftime("%Y-%m-%d"), times.max().strftime("%Y-%m-%d")]
                  if pd.notna(t0) else ["", ""])
        return days.astype(np.float32), legend, [float(lo), float(max(hi, lo + 1e-6))]
    if pd.api.types.is_bool_dtype(values):
        return values.astype(np.float32).to_numpy(), ["false", "true"], [0.0, 1.0]
    if pd.api.types.is_numeric_dtype(values):
        v = pd.to_numeric(values, errors="coerce").to_numpy(np.float64)
        ok = np.isfinite(v)
        lo, hi = (float(v[ok].min()), float(v[ok].max())) if ok.any() else (0.0, 1.0)
        return v.astype(np.float32), [f"{lo:.4g}", f"{hi:.4g}"], [lo, max(hi, lo + 1e-6)]
    cat = values.astype("category")
    codes = cat.cat.codes.to_numpy().astype(np.float32)
    codes[codes < 0] = np.nan
    names = list(cat.cat.categories.astype(str))
    return codes, [names[0] if names else "", names[-1] if names else ""], [0.0, max(len(names) - 1.0, 1e-6)]


def _scale_matrix(s: float) -> np.ndarray:
    """Pixel-centre-preserving scaling in the OpenCV convention: x' = s (x + 0.5) - 0.5."""
    return np.array([[s, 0, 0.5 * s - 0.5], [0, s, 0.5 * s - 0.5], [0, 0, 1.0]])


def warp_onto_reference(image: np.ndarray, full_size: tuple[int, int], h: np.ndarray, reference: np.ndarray,
                        ref_full_size: tuple[int, int]) -> np.ndarray:
    """Blend ``image`` warped by ``h`` (full-size image pixels -> reference pixels) 50/50 onto ``reference``.

    ``image`` and ``reference`` may be downscaled copies; ``full_size``/``ref_full_size`` are the (width,
    height) that ``h`` refers to. Outside the warped image the reference is shown dimmed.
    """
    import cv2

    s_img = image.shape[1] / full_size[0]
    s_ref = reference.shape[1] / ref_full_size[0]
    h_small = _scale_matrix(s_ref) @ h @ np.linalg.inv(_scale_matrix(s_img))
    size = (reference.shape[1], reference.shape[0])
    warped = cv2.warpPerspective(image, h_small, size, flags=cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT)
    ones = np.full(image.shape[:2], 255, np.uint8)
    mask = cv2.warpPerspective(ones, h_small, size, flags=cv2.INTER_NEAREST)
    out = (reference.astype(np.float32) * 0.5).astype(np.uint8)
    inside = mask > 0
    out[inside] = ((reference[inside].astype(np.uint16) + warped[inside]) // 2).astype(np.uint8)
    return out


class AlignmentGraphView(ImageSelection, anywidget.AnyWidget):
    """Interactive view of a project's alignment graph.

    Parameters
    ----------
    project : str, Path or Project
        The project folder (``registration.parquet`` and ``graph/edges.parquet`` are read).
    color_by : str, optional
        A column of ``sample_table`` (``time``, ``session``, ``cloud_cover``, ``tag_snow``...) or ``hops`` /
        ``component``; default ``time`` (capture date), or ``session`` where there is no catalog.
    layout : ForceLayout, optional
        Layout options; the result is cached in ``graph/layout.parquet``.
    thumb_size : int
        Longest side of the thumbnail and warped preview sent on click.
    """

    _esm = esm_file("graphview")
    _css = css_file()

    node_ids = t.Bytes(b"").tag(sync=True)  # float64: image ids (exact below 2**53)
    node_xy = t.Bytes(b"").tag(sync=True)  # float32 (N, 2)
    node_value = t.Bytes(b"").tag(sync=True)  # float32 (N,), NaN unknown
    node_flags = t.Bytes(b"").tag(sync=True)  # uint8 NODE_* bits
    parent = t.Bytes(b"").tag(sync=True)  # int32 (N,), -1 at roots / unreachable
    edge_nodes = t.Bytes(b"").tag(sync=True)  # uint32 (E, 2) node indices
    edge_usage = t.Bytes(b"").tag(sync=True)  # float32 (E,)
    edge_in_tree = t.Bytes(b"").tag(sync=True)  # uint8 (E,)
    value_label = t.Unicode("").tag(sync=True)
    legend = t.List(t.Unicode(), default_value=["", ""]).tag(sync=True)
    value_range = t.List(t.Float(), default_value=[0.0, 1.0]).tag(sync=True)
    summary = t.Unicode("").tag(sync=True)
    tree_only = t.Bool(False).tag(sync=True)
    node_size = t.Float(7.0).tag(sync=True)
    height = t.Int(520).tag(sync=True)
    show_warp = t.Bool(True).tag(sync=True)

    clicked = t.Int(-1).tag(sync=True)
    path = t.List(t.Int()).tag(sync=True)
    info = t.Dict().tag(sync=True)
    image_jpeg = t.Bytes(b"").tag(sync=True)
    warp_jpeg = t.Bytes(b"").tag(sync=True)
    render_ms = t.Float(0.0).tag(sync=True)  # set by the browser: data arrival to first finished frame
    frame_ms = t.Float(0.0).tag(sync=True)  # set by the browser: last redraw

    color_by = t.Unicode("time").tag(sync=True)
    color_options = t.List(t.Unicode()).tag(sync=True)  # the columns offered in the browser's menu

    def __init__(self, project: Project | str | os.PathLike, color_by: str | None = None,
                 layout: ForceLayout | None = None, thumb_size: int = 480, **kwargs):
        super().__init__(**kwargs)
        self.project = as_project(project)
        self.thumb_size = thumb_size
        self.graph: GraphArrays = load_graph(self.project)
        xy = cached_layout(self.project, self.graph, layout)
        self._table = self._node_table()
        g = self.graph
        flags = np.where(g.registered, NODE_REGISTERED, 0) | np.where(g.is_root, NODE_ROOT, 0)
        flags |= np.where(g.component > 0, NODE_MINOR_COMPONENT, 0)
        with self.hold_sync():
            self.node_ids = g.image_id.astype(np.float64).tobytes()
            self.node_xy = xy.astype(np.float32).tobytes()
            self.node_flags = flags.astype(np.uint8).tobytes()
            self.parent = g.parent.astype(np.int32).tobytes()
            self.edge_nodes = np.c_[g.edge_src, g.edge_dst].astype(np.uint32).tobytes()
            self.edge_usage = g.edge_usage.astype(np.float32).tobytes()
            self.edge_in_tree = g.in_tree.astype(np.uint8).tobytes()
            n_comp = len(np.unique(g.component))
            plural = "s" if n_comp != 1 else ""
            self.summary = (f"{g.n_nodes} images, {int(g.registered.sum())} registered, {n_comp} component"
                            f"{plural}, {g.n_edges} verified edges ({int(g.in_tree.sum())} in tree)")
            skip = {"image_id", "image", "sha1", "note", "tags", "reference", "time_source", "cloud_source"}
            self.color_options = [c for c in self._table.columns
                                  if c not in skip and not (c.startswith("h") and c[1:].isdigit())]
            if color_by is None:  # capture date when the catalog is there, else what registration knows
                color_by = next(c for c in ("time", "session", "component") if c in self._table.columns)
            self.color_by = color_by
            self._apply_color()

    # -- data ------------------------------------------------------------------------------------------
    def _node_table(self) -> pd.DataFrame:
        """sample_table rows in graph node order (registration rows where there is no catalog)."""
        frame = pd.DataFrame({"image_id": self.graph.image_id})
        if self.project.has("catalog"):
            from ptl_core.filters import sample_table

            table = sample_table(self.project).drop(columns=["registered", "hops", "component"],
                                                    errors="ignore")
            frame = frame.merge(table, on="image_id", how="left")
        if self.project.has("registration"):
            reg = self.project.read("registration")
            extra = [c for c in reg.columns if c not in frame.columns or c == "image_id"]
            frame = frame.merge(reg[extra], on="image_id", how="left")
        frame["component"] = self.graph.component
        frame["hops"] = np.where(self.graph.hops >= 0, self.graph.hops, np.nan)
        return frame

    @t.observe("color_by")
    def _on_color_by(self, change) -> None:
        if hasattr(self, "_table"):
            self._apply_color()

    def _apply_color(self) -> None:
        col = self.color_by
        if col not in self._table.columns:
            known = ", ".join(c for c in self._table.columns if not c.startswith("h"))
            raise ValueError(f"color_by={col!r}: no such column for {self.project.root}; "
                             f"choose one of {known}")
        values, legend, value_range = label_values(self._table[col])
        self.node_value = values.astype(np.float32).tobytes()
        self.legend = legend
        self.value_range = value_range
        self.value_label = col

    # -- click -----------------------------------------------------------------------------------------
    @t.observe("clicked")
    def _on_click(self, change) -> None:
        image_id = int(change["new"])
        if image_id < 0:
            with self.hold_sync():
                self.path, self.info, self.image_jpeg, self.warp_jpeg = [], {}, b"", b""
            return
        self.describe(image_id)

    def describe(self, image_id: int) -> dict:
        """Fill ``path``, ``info`` and the images for ``image_id`` (what a click in the browser does)."""
        g = self.graph
        i = g.index_of(image_id)
        path = g.path(image_id)
        edges = g.path_edges(image_id)
        row = self._table.iloc[i]
        info: dict = {
            "image_id": int(image_id),
            "image": str(row.get("image", image_id)),
            "session": None if pd.isna(row.get("session", np.nan)) else int(row["session"]),
            "time": None if "time" not in row or pd.isna(row["time"]) else str(row["time"]),
            "registered": bool(g.registered[i]),
            "component": int(g.component[i]),
            "hops": int(g.hops[i]) if g.hops[i] >= 0 else None,
            "path": path,
            "path_inliers": [int(g.inliers[e]) for e in edges],
        }
        image_jpeg = warp_jpeg = b""
        try:
            image_jpeg, warp_jpeg = self._images(i, row)
        except Exception as exc:  # a missing or corrupt photo must not break the view
            info["error"] = str(exc)
            log.warning("AlignmentGraphView: %s", exc)
        with self.hold_sync():
            self.path = path
            self.info = info
            self.image_jpeg = image_jpeg
            self.warp_jpeg = warp_jpeg
        return info

    def _images(self, i: int, row: pd.Series) -> tuple[bytes, bytes]:
        from ptl_core.images import read_image

        if "image" not in row or pd.isna(row["image"]):
            return b"", b""
        full_path = self.project.image_path(str(row["image"]))
        img = read_image(full_path, max_size=self.thumb_size)
        thumb = jpeg_bytes(img)
        if not (self.show_warp and self.graph.registered[i]):
            return thumb, b""
        h = np.array([row.get(f"h{k}", np.nan) for k in range(9)], dtype=np.float64).reshape(3, 3)
        ref_name = row.get("reference")
        if not np.isfinite(h).all() or ref_name is None or pd.isna(ref_name):
            return thumb, b""
        ref = read_image(self.project.image_path(str(ref_name)), max_size=self.thumb_size)
        size = self._full_size(row, full_path)
        ref_rows = self._table[self._table.get("image") == ref_name]
        ref_size = self._full_size(ref_rows.iloc[0] if len(ref_rows) else pd.Series(dtype=object),
                                   self.project.image_path(str(ref_name)))
        return thumb, jpeg_bytes(warp_onto_reference(img, size, h, ref, ref_size))

    @staticmethod
    def _full_size(row: pd.Series, path: Path) -> tuple[int, int]:
        w, h = row.get("width", np.nan), row.get("height", np.nan)
        if pd.notna(w) and pd.notna(h):
            return int(w), int(h)
        from ptl_core.images import open_upright

        im = open_upright(path)
        return im.width, im.height
