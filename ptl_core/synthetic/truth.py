"""Scoring a registration against the synthetic truth: corner errors per image and per session, written once.

The error of an image is the largest distance, in reference-image pixels, between where its four corners
(the centres of its corner pixels) land under the estimated homography and under the true one
(:func:`ptl_core.homography.corner_distance`). ``truth.parquet`` holds each photo's true homography to the
*canvas*; an image's true homography to the reference image is ``inv(H_ref) @ H_image``, with ``H_ref`` the
reference photo's own row.

Examples
--------
>>> errors = registration_errors(project.read("registration"), load_truth("demo/photos"),  # doctest: +SKIP
...                              sizes=project.read("catalog"))
>>> session_errors(errors)["within"].mean()                                                # doctest: +SKIP
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import pandas as pd

from ..homography import H_COLS, corner_distance, from_table

WITHIN_PX = 2.0  # the paper's bar: a session is registered when every image lands within 2 px of the truth


def corner_errors(h_est: Mapping[int, np.ndarray], h_true: Mapping[int, np.ndarray],
                  sizes: Mapping[int, tuple[float, float]]) -> pd.Series:
    """Per image of ``h_true``, the largest corner distance (pixels) between ``h_est[i]`` and ``h_true[i]``.

    Both map image pixels into the same frame (e.g. the reference image's); ``sizes`` is ``{i: (w, h)}``.
    Images missing from ``h_est`` get NaN.
    """
    keys = list(h_true)
    est = np.stack([h_est[i] if i in h_est else np.full((3, 3), np.nan) for i in keys]) if keys else np.zeros((0, 3, 3))
    true = np.stack([h_true[i] for i in keys]) if keys else np.zeros((0, 3, 3))
    w = np.array([sizes[i][0] for i in keys], dtype=float)
    h = np.array([sizes[i][1] for i in keys], dtype=float)
    return pd.Series(corner_distance(est, true, w, h), index=keys, dtype=float)


def registration_errors(table: pd.DataFrame, truth: pd.DataFrame, sizes: pd.DataFrame | None = None,
                        ) -> pd.DataFrame:
    """Score a registration table (``registration.parquet``) against a truth table (``truth.parquet``).

    Parameters
    ----------
    table : DataFrame
        ``image``, ``registered``, ``reference`` and ``h0..h8`` (image -> reference pixels), one row per image.
    truth : DataFrame
        ``image``, ``h0..h8`` (image -> canvas pixels) and ``session`` (the true session), one row per image.
    sizes : DataFrame, optional
        ``image``, ``width``, ``height`` (e.g. the catalog) when ``table`` does not have them.

    Returns
    -------
    DataFrame
        ``table`` with ``width``, ``height``, ``truth_session`` (the truth's session of the image),
        ``ref_session`` (the reference's) and ``error`` (pixels; NaN where unregistered) added, in its order.
    """
    t = table.reset_index(drop=True)
    if sizes is not None:
        t = t.drop(columns=["width", "height"], errors="ignore").merge(
            sizes[["image", "width", "height"]].drop_duplicates("image"), on="image", how="left")
    by_image = truth.set_index("image")[H_COLS]
    ref_image = t["reference"].iloc[0] if len(t) else None
    h_ref = from_table(by_image.loc[ref_image]) if ref_image is not None else np.eye(3)
    h_true = np.linalg.inv(h_ref)[None] @ from_table(by_image.reindex(t["image"]))
    h_est = from_table(t)
    err = corner_distance(h_est, h_true, t["width"].to_numpy(float), t["height"].to_numpy(float))
    out = t.copy()
    sess = truth.set_index("image")["session"]
    out["truth_session"] = t["image"].map(sess).to_numpy()
    out["ref_session"] = sess.get(ref_image, np.nan) if ref_image is not None else np.nan
    out["error"] = np.where(t["registered"].to_numpy(bool), err, np.nan)
    return out


def session_errors(errors: pd.DataFrame, within: float = WITHIN_PX, session: str = "truth_session",
                   ) -> pd.DataFrame:
    """Per session of :func:`registration_errors`' output: images, registered, largest error, ``within``.

    A session is ``within`` when every one of its images is registered within ``within`` pixels of the truth.
    """
    ok = errors["error"] < within  # NaN (unregistered) is not within
    g = errors.assign(ok=ok).groupby(session, sort=True)
    return pd.DataFrame({"images": g.size(), "registered": g["registered"].sum(),
                         "max_error": g["error"].max(), "within": g["ok"].all()})
