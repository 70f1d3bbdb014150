"""SplatScrubber: scrub a time-splatting model through dates, times of day, sun angles and cloud cover.

The model goes to the browser once, in the time-splatting step's browser export (``ptl_core.splat.export``:
``splat.json`` + ``splat.bin``; formulas in that module's docstring), repacked here into per-Gaussian records
of whole RGBA float texels (``pack_set``) and sent as two binary buffers. The browser renders them with WebGL2
(``js/lib/splat_render.ts``), evaluating the label weights in the shader, so moving a slider never waits for
the kernel. Sliders: date, day of year and time of day (the sun angle follows from the scene's location, by
NOAA's formula in the browser and pvlib here: they agree to about 0.02 degrees), or the sun's azimuth/altitude
directly, and cloud cover. Views: image, reflectance, shading, or all three side by side; *relight* takes the
reflectance from a second date. Play buttons sweep a day or the project's time range. Where WebGL2 float
rendering is unavailable the browser says so (``webgl``) and this side renders JPEG frames with the export's
reference renderer (``ptl_core.splat.export``).

Where the project's ``splat/residuals.npz`` was written for its model (``ptl splat train`` does it; or
``residuals=`` a ``ResidualCorrection``), the image view is *corrected by the captures* (a box, on by default):
the model's image times what it missed at the training captures nearest in the labels
(``ptl_core.splat.residual``, the correction the held-out scores call ``splat_residual``). The residuals go once,
as int16 (``RESIDUAL_SCALE`` steps per unit of log light); the browser averages the nearest ones at the
captures' size on each change (``js/lib/splat_correction.ts``) and the shader samples that factor bilinearly.
The reflectance and shading views stay the model's.

Next to the reconstruction is the nearest real capture (the session whose labels are closest to the
current ones, by the model's normalised label distance), so the user can tell data from what is filled in.

The scrubber also plays the selection: ``selected_ids`` (the synced selection every widget has) gives the
*step list*, the selected sessions in time order, and a time-lapse player steps through their panoramas at
thumbnail size (``frame_size``), optionally blended over neighbouring steps with the Gaussian temporal
smoothing of ``ptl_core.timelapse`` (``smooth``, in steps). The step under the player's cursor
(``cursor_session``) moves the model to that session's moment and cloud cover, so its render stands next to the
real panorama. Removing a step in the list drops its images from the selection. A project without a trained
model still has the step list and the player.

Record layout of one Gaussian (float32, padded to whole RGBA texels)::

    mean_x, mean_y, conic_a, conic_b | conic_c, radius, amp_0, amp_1 | amp_2, 0, 0, 0 |
    label_mean[k], label_prec[k(k+1)/2], shift row x [k], shift row y [k], pad

with the export's arrays (canvas pixels; ``label_prec`` its packed upper triangle; ``shift`` zero without
``moving_mean``; grey shading's single amplitude repeated in ``amp_0..2``, RGB shading's three there).
"""

from __future__ import annotations

import logging
import os
from functools import lru_cache

import anywidget
import numpy as np
import pandas as pd
import traitlets as t

from ptl_core.project import Project, as_project

from ._util import ImageSelection, as_id_array, css_file, esm_file, jpeg_bytes, pack_columns

log = logging.getLogger(__name__)

VIEWS = ("side by side", "image", "reflectance", "shading")


def pack_set(arrays: dict[str, np.ndarray]) -> tuple[np.ndarray, int]:
    """Records of one exported Gaussian set (``read_export(...)["arrays"][name]``); returns (records, texels).

    ``records`` is float32 of shape (N, texels * 4); see the module docstring for the layout.
    """
    mean = np.asarray(arrays["mean"], np.float32)
    n = len(mean)
    k = arrays["label_mean"].shape[1]
    # one channel (grey shading) goes to all three, so the compose pass reads S.rgb for either kind
    amp = np.broadcast_to(np.asarray(arrays["amp"], np.float32)[:, :3], (n, 3))
    shift = arrays.get("shift")
    shift = np.zeros((n, 2, k), np.float32) if shift is None else np.asarray(shift, np.float32)
    head = np.concatenate([mean, arrays["conic"], arrays["radius"][:, None], amp, np.zeros((n, 3))], axis=1)
    tail = np.concatenate([arrays["label_mean"], arrays["label_prec"], shift[:, 0], shift[:, 1]], axis=1)
    texels = 3 + -(-tail.shape[1] // 4)
    out = np.zeros((n, texels * 4), np.float32)
    out[:, :12] = head
    out[:, 12:12 + tail.shape[1]] = tail
    return out, texels


def export_of(model) -> dict:
    """The browser export of a ``SplatModel`` (written to a temporary folder and read back)."""
    import tempfile

    from ptl_core.splat.export import read_export, write_export

    with tempfile.TemporaryDirectory(prefix="ptl-scrub-") as tmp:
        write_export(model, tmp)
        export = read_export(tmp)
    return export


def export_spec(export: dict, long_side: int | None) -> dict:
    """JSON part for the browser: output size and scale, label names/normalisation, white balance, exposure."""
    h0, w0 = export["canvas"]["height"], export["canvas"]["width"]
    scale = 1.0 if long_side is None else long_side / max(h0, w0)
    norm = {}
    sets = {}
    for name in ("reflectance", "shading"):
        block = export["labels"][name]
        for label, div, per in zip(block["names"], block["divisor"], block["periodic"], strict=True):
            norm[label] = [float(div), bool(per)]
        sets[name] = {"count": export["sets"][name]["count"], "names": list(block["names"]),
                      "periodic": [bool(p) for p in block["periodic"]]}
    return {"out_size": [max(1, round(h0 * scale)), max(1, round(w0 * scale))], "scale": float(scale),
            "canvas_size": [h0, w0], "normalisation": norm, "wb": export["white_balance"],
            "exposure": float(export["exposure"]), **sets}


def render_views(export: dict, reflectance_labels: np.ndarray, shading_labels: np.ndarray,
                 long_side: int | None) -> dict[str, np.ndarray]:
    """``image``, ``reflectance``, ``shading`` (H, W, 3) linear float32 of an export
    (``ptl_core.splat.export.render_export_layers``, channels last, grey shading repeated to three)."""
    from ptl_core.splat.export import render_export_layers

    layers = render_export_layers(export, reflectance_labels, shading_labels, long_side)
    return {k: np.repeat(np.moveaxis(a, 0, 2), 3 // a.shape[0], axis=2).astype(np.float32) for k, a in layers.items()}


RESIDUAL_SCALE = 4096.0  # int16 steps per unit of log light: 2.4e-4, far below an 8-bit step; range +-8
UNCOVERED = -32768  # a capture's pixel outside what it covers


MAX_RESIDUAL_BYTES = 64 * 2**20  # the most residual bytes sent to the browser; more captures: fewer pixels


def shrink_residuals(correction, max_bytes: int = MAX_RESIDUAL_BYTES):
    """``correction`` at fewer pixels where its int16 residuals would exceed ``max_bytes`` (thousands of
    sessions): each capture's residual averaged over the pixels it covers (area resampling of ``r * mask`` and
    ``mask``), covered where most of the area was. The browser upsamples the factor bilinearly anyway."""
    import dataclasses

    import cv2

    m, h, w = correction.residuals.shape[:3]
    size = m * h * w * 3 * 2
    if size <= max_bytes:
        return correction
    f = float(np.sqrt(max_bytes / size))
    nh, nw = max(1, int(h * f)), max(1, int(w * f))
    res = np.zeros((m, nh, nw, 3), np.float32)
    masks = np.zeros((m, nh, nw), bool)
    for j in range(m):
        mk = correction.masks[j].astype(np.float32)
        cover = cv2.resize(mk, (nw, nh), interpolation=cv2.INTER_AREA)
        total = cv2.resize(correction.residuals[j] * mk[..., None], (nw, nh), interpolation=cv2.INTER_AREA)
        masks[j] = cover > 0.5
        res[j] = np.where(masks[j][..., None], total / np.maximum(cover, 1e-6)[..., None], 0.0)
    log.info("residuals of %d captures at %dx%d instead of %dx%d (%.0f MB would go to the browser)",
             m, nw, nh, w, h, size / 2**20)
    return dataclasses.replace(correction, residuals=res, masks=masks)


def quantise_residuals(correction) -> np.ndarray:
    """A ``ResidualCorrection``'s log residuals as int16 (M, H, W, 3): ``round(r * RESIDUAL_SCALE)``, and
    ``UNCOVERED`` where its capture does not cover the canvas."""
    q = np.clip(np.round(correction.residuals * RESIDUAL_SCALE), -32767, 32767).astype(np.int16)
    q[~correction.masks] = UNCOVERED
    return q


def residual_payload(correction) -> tuple[bytes, dict]:
    """The browser's part of a correction: the quantised residuals as one buffer, and the JSON beside them
    (size, captures' normalised labels, their names, divisors and periodicity, ``k``, the scale)."""
    from ptl_core.splat._constants import LABEL_NORMALISATION

    q = quantise_residuals(correction)
    m, h, w = q.shape[:3]
    return q.tobytes(), {"count": int(m), "height": int(h), "width": int(w), "k": int(correction.k),
                         "names": list(correction.names), "periodic": [bool(p) for p in correction.periodic],
                         "divisors": [float(LABEL_NORMALISATION[n][0]) for n in correction.names],
                         "labels": [float(v) for v in np.asarray(correction.labels, np.float64).ravel()],
                         "scale": RESIDUAL_SCALE, "uncovered": UNCOVERED,
                         "relight_weight": float(correction.relight_weight),
                         "sessions": [int(v) for v in correction.sessions]}


def corrected_image(image: np.ndarray, correction, raw: dict) -> np.ndarray:
    """``image`` (H, W, 3 linear, any size) corrected at the raw labels ``raw``: the correction's factor at
    the captures' size, resized bilinearly (pixel centres, as the browser samples it), then applied."""
    import cv2

    from ptl_core.splat.data import normalise_labels
    from ptl_core.splat.residual import apply_factor

    query = normalise_labels(raw, correction.names)[0]
    factor = np.exp(correction.log_factor(query)).astype(np.float32)
    h, w = image.shape[:2]
    if factor.shape[:2] != (h, w):
        factor = cv2.resize(factor, (w, h), interpolation=cv2.INTER_LINEAR)
    return apply_factor(image, factor, correction.relight_weight)


def sun_at(time_utc, lat: float, lon: float) -> tuple[float, float]:
    """(azimuth, apparent altitude) in degrees at a UTC time, by pvlib (as ``ptl labels`` computes them)."""
    from ptl_core.labels import sun_position

    sp = sun_position(pd.DatetimeIndex([pd.Timestamp(time_utc)]), np.array([lat]), np.array([lon]))
    return float(sp["sun_azimuth"].iloc[0]), float(sp["sun_altitude"].iloc[0])


EXPORT_PLACES = ("splat/export", "splat")  # where a project keeps splat.json, first match wins
MODEL_PLACES = ("splat/model.pt",)


def load_project_export(project: Project) -> dict:
    """A project's browser export (``splat/export/splat.json`` or ``splat/splat.json``), else its saved model
    (``splat/model.pt``) exported on the fly."""
    for place in EXPORT_PLACES:
        if (project.root / place / "splat.json").exists():
            from ptl_core.splat.export import read_export

            return read_export(project.root / place)
    for place in MODEL_PLACES:
        if (project.root / place).exists():
            from ptl_core.splat.model import load_model

            return export_of(load_model(project.root / place))
    raise FileNotFoundError(f"{project.root}: no splat model (looked for "
                            f"{', '.join(p + '/splat.json' for p in EXPORT_PLACES)}, {', '.join(MODEL_PLACES)}); "
                            "run `ptl splat train` and `ptl splat export`")


def panorama_thumbnail(project: Project, row: pd.Series, size: int) -> bytes:
    """JPEG bytes of a panorama at ``size`` px (longer side), cached atomically in
    ``PROJECT/thumbnails/panoramas_<size>/session_<N>.jpg``."""
    from ptl_core.images import read_image
    from ptl_core.project import atomic_write_bytes

    path = project.thumbnails_dir / f"panoramas_{int(size)}" / f"session_{int(row['session']):06d}.jpg"
    if path.exists():
        return path.read_bytes()
    data = jpeg_bytes(read_image(project.root / str(row["file"]), max_size=size), quality=85)
    atomic_write_bytes(path, data)
    return data


def player_frames(project: Project, sessions: list[int], smooth: float, indices: list[int],
                  size: int) -> list[bytes | None]:
    """JPEG frames ``indices`` of the time-lapse over ``sessions`` (their panoramas, in the order given).

    ``smooth`` 0 gives each session's panorama thumbnail; above 0 each frame is the Gaussian-weighted blend
    over ``smooth`` steps of ``ptl_core.timelapse`` (linear light, weighted by coverage). None where a session
    has no panorama.
    """
    from ptl_core.stitch import panorama_table
    from ptl_core.timelapse import FramePlan, output_size, plan_frames, render_frames

    panos = panorama_table(project).set_index("session", drop=False)
    have = [s for s in sessions if s in panos.index]
    rows = panos.loc[have].reset_index(drop=True)
    position = {int(s): k for k, s in enumerate(have)}
    out: list[bytes | None] = [None] * len(indices)
    wanted = [(j, position.get(int(sessions[i]))) for j, i in enumerate(indices) if 0 <= i < len(sessions)]
    wanted = [(j, k) for j, k in wanted if k is not None]
    if not wanted:
        return out
    if smooth <= 0:
        for j, k in wanted:
            out[j] = panorama_thumbnail(project, rows.iloc[k], size)
        return out
    # the frame of step k is step k's time with the Gaussian over the step index (plan_frames counts steps)
    plan = plan_frames(rows["time"], spacing="session", smooth=float(smooth))
    sub = FramePlan(plan.times[[k for _, k in wanted]], [plan.members[k] for _, k in wanted],
                    [plan.weights[k] for _, k in wanted])
    width, height = int(rows["width"].iloc[0]), int(rows["height"].iloc[0])
    scale = size / max(width, height)
    frame_size = output_size(width, height, max(2, round(width * scale)), even=False)
    for (j, _), frame in zip(wanted, render_frames(project, rows, sub, frame_size), strict=True):
        out[j] = jpeg_bytes(frame, quality=85)
    return out


class SplatScrubber(ImageSelection, anywidget.AnyWidget):
    """Scrub a time-splatting model in the browser, and play the selection as a time-lapse.

    Parameters
    ----------
    project : str, Path, Project, SplatModel or export dict
        A project folder (its export or trained model is loaded; its catalog, labels and panoramas give the
        time range, location and nearest captures), a model object or ``read_export(folder)``.
    long_side : int, optional
        Longer side of the rendered view in pixels (default 512; None renders at canvas size).
    lat, lon, utc_offset_min : float, optional
        The scene's location and UTC offset, where the project does not give them.
    time_range : (Timestamp, Timestamp), optional
        The capture-time span that ``t`` in [0, 1] covers, where the project does not give it.
    renderer : {"webgl", "python"}
        ``python`` sends frames rendered here even where the browser has WebGL2 (as it does without it).
    frame_size : int
        Longer side of the player's frames (panorama thumbnails) in pixels.
    require_model : bool
        For a project folder without a trained model: raise (True) or keep the step list and the player and
        say in ``model_status`` how to train one (False, as the App does).
    residuals : ResidualCorrection or bool
        True (default): a project's ``splat/residuals.npz`` where it was written for its model; False: none;
        or a ``ptl_core.splat.residual.ResidualCorrection``. With one, ``corrected`` starts True.
    corrected : bool
        The image view corrected by the captures' residuals (where there are residuals).
    max_residual_bytes : int
        The most bytes of residuals sent to the browser (64 MB); above it they go at fewer pixels.
    """

    _esm = esm_file("scrubber")
    _css = css_file()

    reflectance = t.Bytes(b"").tag(sync=True)
    shading = t.Bytes(b"").tag(sync=True)
    spec = t.Dict().tag(sync=True)
    location = t.Dict().tag(sync=True)
    time_range = t.List(t.Float(), default_value=[0.0, 1.0]).tag(sync=True)  # UTC ms

    time_ms = t.Float(0.0).tag(sync=True)  # the moment shown, UTC ms since 1970
    sun_mode = t.Unicode("time").tag(sync=True)  # "time": sun from time + location; "direct": the two below
    sun_azimuth = t.Float(180.0).tag(sync=True)
    sun_altitude = t.Float(30.0).tag(sync=True)
    cloud_cover = t.Float(0.0).tag(sync=True)
    view = t.Enum(VIEWS, default_value="side by side").tag(sync=True)
    relight = t.Bool(False).tag(sync=True)
    relight_time_ms = t.Float(0.0).tag(sync=True)
    zoom = t.Float(1.0).tag(sync=True)
    renderer = t.Enum(("webgl", "python"), default_value="webgl").tag(sync=True)  # "python": frames from here

    webgl = t.Unicode("").tag(sync=True)  # set by the browser: "float32", "float16" or "unavailable: ..."
    frame_ms = t.Float(0.0).tag(sync=True)
    frames = t.Int(0).tag(sync=True)
    frame_jpeg = t.Bytes(b"").tag(sync=True)  # Python-rendered frame where WebGL is unavailable
    nearest_jpeg = t.Bytes(b"").tag(sync=True)
    nearest_info = t.Dict().tag(sync=True)

    # the training captures' residuals (ptl_core.splat.residual), int16 log ratios x RESIDUAL_SCALE, -32768
    # where a capture does not cover the canvas; residual_spec: their size, labels, k; corrected: applied
    residuals = t.Bytes(b"").tag(sync=True)
    residual_spec = t.Dict().tag(sync=True)
    corrected = t.Bool(False).tag(sync=True)

    model_status = t.Unicode("").tag(sync=True)  # '' with a model, else why there is none
    images = t.Dict().tag(sync=True)  # packed image_id, session of every image (steps from selected_ids)
    sessions = t.Dict().tag(sync=True)  # packed session, time, cloud_cover, has_panorama per session
    frame_size = t.Int(320).tag(sync=True)
    smooth = t.Float(0.0).tag(sync=True)  # player smoothing: Gaussian width in steps (0: none)
    fps = t.Float(4.0).tag(sync=True)
    cursor_session = t.Int(-1).tag(sync=True)  # the step under the player's cursor (-1: none)

    def __init__(self, project, long_side: int | None = 512, lat: float | None = None,
                 lon: float | None = None, utc_offset_min: float | None = None,
                 time_range: tuple | None = None, require_model: bool = True, residuals=True,
                 max_residual_bytes: int = MAX_RESIDUAL_BYTES, **kwargs):
        super().__init__(**kwargs)
        self._correction = None
        self.max_residual_bytes = max_residual_bytes  # above it, the residuals at fewer pixels
        if isinstance(project, dict):
            self.project, self.export = None, project
        elif isinstance(project, (str, os.PathLike, Project)):
            self.project = as_project(project)
            try:
                self.export = load_project_export(self.project)
            except FileNotFoundError as exc:
                if require_model:
                    raise
                self.export = None
                self.model_status = f"no time-splatting model yet ({exc})"
        else:  # a SplatModel (only this path needs torch)
            self.project, self.export = None, export_of(project)
        self.long_side = long_side
        self._samples = self._sample_labels()
        self._table = self._image_table()
        lat, lon, offset, t0, t1 = self._scene(lat, lon, utc_offset_min, time_range)
        with self.hold_sync():
            self.images = pack_columns(self._table, ["image_id", "session"])
            self.sessions = self._session_table()
            if self.export is not None:
                refl, refl_texels = pack_set(self.export["arrays"]["reflectance"])
                shade, shade_texels = pack_set(self.export["arrays"]["shading"])
                spec = export_spec(self.export, long_side)
                spec["reflectance"]["texels"] = refl_texels
                spec["shading"]["texels"] = shade_texels
                self.reflectance = refl.tobytes()
                self.shading = shade.tobytes()
                self.spec = spec
                shading = self.export["labels"]["shading"]
                self._correction = self._residuals_for(residuals)
                if self._correction is not None:
                    self.residuals, self.residual_spec = residual_payload(self._correction)
                    if "corrected" not in kwargs:  # on by default where there is a correction
                        self.corrected = True
                if "cloud_cover" in shading.get("latent", []) and "min" in shading:
                    # a cloud cover learned per capture (no weather record): start mid-way through its range
                    at = shading["names"].index("cloud_cover")
                    self.cloud_cover = float((shading["min"][at] + shading["max"][at]) / 2)
            self.location = {"lat": lat, "lon": lon, "utc_offset_min": offset}
            self.time_range = [t0, t1]
            # Start at local noon of the middle of the time range.
            mid = pd.Timestamp((t0 + t1) / 2, unit="ms", tz="UTC") + pd.Timedelta(minutes=offset)
            noon = mid.normalize() + pd.Timedelta(hours=12) - pd.Timedelta(minutes=offset)
            self.time_ms = noon.value / 1e6
            self.relight_time_ms = self.time_ms
        self.on_msg(self._on_message)
        self._update_nearest()

    # -- the selection as steps, and the player ---------------------------------------------------------
    def _image_table(self) -> pd.DataFrame:
        """image_id, session, time of every image (what the selection and the step list are made of)."""
        if self.project is None or not self.project.has("catalog"):
            return pd.DataFrame({"image_id": np.zeros(0, np.int64), "session": np.zeros(0, np.int64)})
        cat = self.project.read("catalog")
        return cat[["image_id", "session", "time"]].sort_values(["time", "image_id"]).reset_index(drop=True)

    def _session_table(self) -> dict:
        """Per session (time order): its time, cloud cover and whether it has a panorama, packed."""
        if self._table.empty:
            return pack_columns(pd.DataFrame({"session": [], "time": [], "cloud_cover": [], "has_panorama": []}))
        per = self._table.groupby("session", sort=False)["time"].min().reset_index().sort_values("time")
        cloud = (self._samples.set_index("session")["cloud_cover"] if self._samples is not None
                 and "cloud_cover" in self._samples else pd.Series(dtype=float))
        per["cloud_cover"] = per["session"].map(cloud).astype(float)
        panos = set()
        if self.project is not None and self.project.has("panoramas"):
            panos = set(self.project.read("panoramas")["session"].astype(int))
        per["has_panorama"] = per["session"].isin(panos)
        self._sessions = per.reset_index(drop=True)
        return pack_columns(self._sessions, ["session", "time", "cloud_cover", "has_panorama"])

    @property
    def steps(self) -> pd.DataFrame:
        """The step list: one row per session with a selected image, in time order (``session``, ``time``,
        ``cloud_cover``, ``has_panorama``, ``image_ids``: the selected images of the session)."""
        sel = self._table[self._table["image_id"].isin(self.selected_ids)]
        ids = sel.groupby("session")["image_id"].apply(lambda v: sorted(int(i) for i in v))
        per = getattr(self, "_sessions", pd.DataFrame(columns=["session"]))
        out = per[per["session"].isin(ids.index)].copy()
        out["image_ids"] = out["session"].map(ids)
        return out.reset_index(drop=True)

    def step_to(self, session: int) -> None:
        """Put the player's cursor on ``session`` (the model moves to its moment and cloud cover)."""
        self.cursor_session = int(session)

    def remove_step(self, session: int) -> None:
        """Drop the images of ``session`` from the selection (what the × on a step does)."""
        gone = self._table.loc[self._table["session"] == int(session), "image_id"].to_numpy()
        self.selected_ids = as_id_array(self.selected_ids)[~np.isin(self.selected_ids, gone)]

    @t.observe("cursor_session")
    def _on_cursor(self, change) -> None:
        session = int(change["new"])
        per = getattr(self, "_sessions", None)
        if session < 0 or per is None or self.export is None:
            return
        row = per[per["session"] == session]
        if row.empty:
            return
        with self.hold_sync():
            self.time_ms = pd.Timestamp(row["time"].iloc[0]).value / 1e6
            if np.isfinite(row["cloud_cover"].iloc[0]):
                self.cloud_cover = float(row["cloud_cover"].iloc[0])

    def player_jpegs(self, sessions: list[int], smooth: float | None = None, indices: list[int] | None = None,
                     ) -> list[bytes | None]:
        """The player's JPEG frames over ``sessions`` (all of them unless ``indices``), as the browser gets them."""
        if self.project is None:
            return [None] * len(indices if indices is not None else sessions)
        idx = list(range(len(sessions))) if indices is None else list(indices)
        return player_frames(self.project, [int(s) for s in sessions], self.smooth if smooth is None else smooth,
                             idx, self.frame_size)

    def _on_message(self, _widget, content, _buffers) -> None:
        if not (isinstance(content, dict) and content.get("type") == "frames"):
            return
        sessions = [int(s) for s in content.get("sessions", [])]
        indices = [int(i) for i in content.get("indices", [])]
        smooth = float(content.get("smooth", 0.0))
        try:
            frames = self.player_jpegs(sessions, smooth, indices)
        except Exception as exc:  # a damaged panorama: say so in the page, keep the widget alive
            log.warning("SplatScrubber: %s", exc)
            frames, error = [None] * len(indices), str(exc)
        else:
            error = ""
        self.send({"type": "frames", "key": content.get("key", ""), "indices": indices,
                   "has": [f is not None for f in frames], "error": error}, [f for f in frames if f is not None])

    # -- scene -------------------------------------------------------------------------------------------
    def _scene(self, lat, lon, offset, time_range):
        cat = self.project.read("catalog") if self.project is not None and self.project.has("catalog") else None
        labels = self._samples
        if lat is None or lon is None:
            src = labels if labels is not None and "lat" in labels else cat
            if src is not None and "lat" in src and src["lat"].notna().any():
                lat, lon = float(src["lat"].median()), float(src["lon"].median())
            elif self.export is None:
                lat, lon = 0.0, 0.0  # without a model nothing depends on the sun
            else:
                raise ValueError("SplatScrubber: the scene's location is unknown (no GPS in the project); "
                                 "pass lat= and lon=")
        if offset is None:
            offset = float(cat["utc_offset"].median()) if cat is not None and cat["utc_offset"].notna().any() else 0.0
        if time_range is None and cat is None and self.export is None:
            time_range = (pd.Timestamp("1970-01-01", tz="UTC"), pd.Timestamp("1970-01-02", tz="UTC"))
        if time_range is None:
            if cat is None:
                raise ValueError("SplatScrubber: the time range t in [0, 1] covers is unknown for a model "
                                 "object; pass time_range=(start, end)")
            times = pd.to_datetime(cat["time"], utc=True)
            time_range = (times.min(), times.max())
        t0, t1 = (pd.Timestamp(x).tz_localize("UTC") if pd.Timestamp(x).tzinfo is None else pd.Timestamp(x)
                  for x in time_range)
        return float(lat), float(lon), float(offset), t0.value / 1e6, t1.value / 1e6

    def _sample_labels(self) -> pd.DataFrame | None:
        """One label row per session (what the model was trained on), for the nearest capture."""
        if self.project is None or not self.project.has("labels"):
            return None
        labels = self.project.read("labels")
        if self.export is None:  # only the player's cloud cover per step is needed (and no torch import)
            return labels.groupby("session", as_index=False)[["cloud_cover"]].median()
        from ptl_core.splat.data import session_labels

        return session_labels(labels)

    # -- labels -------------------------------------------------------------------------------------------
    def raw_labels(self, time_ms: float | None = None) -> dict:
        """The raw label values of the current moment (sun by pvlib in ``time`` mode)."""
        time_ms = self.time_ms if time_ms is None else time_ms
        t0, t1 = self.time_range
        when = pd.Timestamp(time_ms, unit="ms", tz="UTC")
        if self.sun_mode == "direct":
            az, alt = self.sun_azimuth, self.sun_altitude
        else:
            az, alt = sun_at(when, self.location["lat"], self.location["lon"])
        local = when + pd.Timedelta(minutes=self.location["utc_offset_min"])
        hours = local.hour + local.minute / 60 + local.second / 3600
        return {"t": (time_ms - t0) / (t1 - t0) if t1 > t0 else 0.0, "sun_azimuth": az, "sun_altitude": alt,
                "cloud_cover": self.cloud_cover, "time_of_day": hours,
                "day_of_year": local.day_of_year - 1 + hours / 24}

    def label_vectors(self) -> tuple[np.ndarray, np.ndarray]:
        """Normalised (reflectance, shading) label vectors of the current state, as the model takes them."""
        from ptl_core.splat.data import normalise_labels

        now = self.raw_labels()
        refl = self.raw_labels(self.relight_time_ms) if self.relight else now
        refl = {**now, "t": refl["t"]}
        return (normalise_labels(refl, self.export["labels"]["reflectance"]["names"])[0],
                normalise_labels(now, self.export["labels"]["shading"]["names"])[0])

    def render(self) -> dict[str, np.ndarray]:
        """The current state by the export's reference renderer: ``image``, ``reflectance``, ``shading`` as
        (H, W, 3) linear float32 (shading repeated over 3 channels); with ``corrected``, the image corrected by
        the training captures' residuals, as the browser does it."""
        lr, ls = self.label_vectors()
        out = render_views(self.export, lr, ls, self.long_side)
        if self.corrected and self._correction is not None:
            out["image"] = corrected_image(out["image"], self._correction, self.raw_labels())
        return out

    def _residuals_for(self, residuals):
        """The correction to send: ``residuals`` itself (a ``ResidualCorrection``), none (False), or with True
        the project's ``splat/residuals.npz`` when it was written for its model, quantised as the browser gets
        it (so that this side's renders are the browser's)."""
        from ptl_core.splat.residual import ResidualCorrection, load_residuals

        if residuals is False or residuals is None:
            return None
        if residuals is True:
            if self.project is None:
                return None
            try:
                residuals = load_residuals(self.project)
            except ValueError as exc:  # a damaged file: the model alone, said once
                log.warning("%s; the scrubber shows the model alone", exc)
                return None
            if residuals is None:
                return None
        if not isinstance(residuals, ResidualCorrection):
            raise TypeError(f"residuals must be a ResidualCorrection, True or False, not {type(residuals).__name__}")
        residuals = shrink_residuals(residuals, self.max_residual_bytes)
        q = quantise_residuals(residuals)
        import dataclasses

        return dataclasses.replace(residuals, residuals=q.astype(np.float32) / RESIDUAL_SCALE,
                                   masks=q[..., 0] != UNCOVERED)

    def render_srgb(self) -> np.ndarray:
        """What the browser shows for ``view``: uint8 sRGB, views side by side."""
        from ptl_core.images import linear_to_srgb

        out = self.render()
        names = ["image", "reflectance", "shading"] if self.view == "side by side" else [self.view]
        return np.concatenate([np.round(linear_to_srgb(out[n]) * 255).astype(np.uint8) for n in names], axis=1)

    # -- Python frames where WebGL is missing; nearest capture -------------------------------------------
    @t.observe("time_ms", "sun_mode", "sun_azimuth", "sun_altitude", "cloud_cover", "view", "relight",
               "relight_time_ms", "webgl", "corrected")
    def _on_state(self, change) -> None:
        if getattr(self, "export", None) is None:  # no model (or still in __init__: traits come first)
            return
        if self.webgl.startswith("unavailable"):
            self.frame_jpeg = jpeg_bytes(self.render_srgb(), quality=90)
        if change["name"] in ("time_ms", "cloud_cover", "sun_azimuth", "sun_altitude", "sun_mode"):
            self._update_nearest()

    def nearest_session(self) -> pd.Series | None:
        """The session whose labels are closest to the current ones (normalised shading-label distance)."""
        if self._samples is None or self._samples.empty or self.export is None:
            return None
        from ptl_core.splat.data import LABEL_NORMALISATION, normalise_labels

        names = [n for n in self.export["labels"]["shading"]["names"] if n in self._samples]
        samples = self._samples.dropna(subset=names)
        if samples.empty:
            return None
        now = normalise_labels(self.raw_labels(), names)[0]
        them = normalise_labels(samples, names)
        d = them - now
        periodic = np.array([LABEL_NORMALISATION[n][1] for n in names])
        d[:, periodic] -= np.round(d[:, periodic])
        return samples.iloc[int(np.argmin((d * d).sum(1)))]

    def _update_nearest(self) -> None:
        row = self.nearest_session()
        if row is None:
            self.nearest_info = {"caption": "" if self.export is None else
                                 "no captures to compare with (model object without a project)"}
            return
        session = int(row["session"])
        try:
            jpeg = _session_jpeg(str(self.project.root), session, self.long_side or 512)
        except Exception as exc:  # a missing panorama is reported, not raised
            log.warning("SplatScrubber: %s", exc)
            jpeg, caption = b"", f"nearest capture: session {session} ({exc})"
        else:
            caption = (f"nearest capture: session {session}, sun {row.get('sun_azimuth', np.nan):.0f}° / "
                       f"{row.get('sun_altitude', np.nan):.0f}°, cloud {row.get('cloud_cover', np.nan):.0f}%")
        with self.hold_sync():
            self.nearest_jpeg = jpeg
            self.nearest_info = {"session": session, "caption": caption}


@lru_cache(maxsize=64)
def _session_jpeg(root: str, session: int, long_side: int) -> bytes:
    """The session's panorama (on the model's canvas), or its primary photo before stitching."""
    from ptl_core.images import read_image

    proj = Project(root)
    if proj.has("panoramas"):
        pano = proj.read("panoramas")
        hit = pano[pano["session"] == session]
        if len(hit):
            return jpeg_bytes(read_image(proj.root / str(hit["file"].iloc[0]), max_size=long_side), quality=90)
    cat = proj.read("catalog")
    rows = cat[cat["session"] == session].sort_values("is_primary", ascending=False)
    if rows.empty:
        raise FileNotFoundError(f"{proj.root}: session {session} has no images in the catalog")
    return jpeg_bytes(read_image(proj.image_path(str(rows["image"].iloc[0])), max_size=long_side), quality=90)


__all__ = ["SplatScrubber", "export_of", "export_spec", "load_project_export", "pack_set", "panorama_thumbnail",
           "player_frames", "render_views", "sun_at"]
