"""One table of everything known per image, and one filter language over it.

``sample_table`` joins the catalog, the computed labels, the user labels (one boolean ``tag_<name>`` column
per tag) and, when present, the registration status. ``select`` evaluates a pandas expression over it, e.g.::

    cloud_cover < 30 and 12 <= time_of_day <= 17 and not tag_snow
    is_primary and registered and sun_altitude > 10
    "2024-03-01" <= date <= "2024-06-30"

The same expression is ``ptl timelapse --where``, ``ptl_core.timelapse``'s filter argument and what the widgets
produce, so a selection made in one place means the same everywhere.
"""

from __future__ import annotations

import os
import re

import numpy as np
import pandas as pd

from .project import Project, as_project
from .user_labels import normalise_tag, parse_tags, read_user_labels


def tag_column(tag: str) -> str:
    """The boolean column name for a tag: ``'Snow day'`` -> ``'tag_snow_day'`` (tags normalised as stored)."""
    try:
        return f"tag_{normalise_tag(tag)}"
    except ValueError:  # no letters or digits: a column name that no stored tag can have
        return "tag_empty"


def tag_columns(user_labels: pd.DataFrame, image_ids: pd.Series) -> pd.DataFrame:
    """One boolean column per tag, aligned with ``image_ids``, plus ``tags`` and ``note``."""
    out = pd.DataFrame(index=image_ids.index)
    out["tags"] = ""
    out["note"] = ""
    if user_labels is None or user_labels.empty:
        return out
    ul = user_labels.drop_duplicates("image_id", keep="last").set_index("image_id")
    tags = image_ids.map(ul["tags"]).fillna("").astype(str)
    out["tags"] = tags.to_numpy()
    if "note" in ul:
        out["note"] = image_ids.map(ul["note"]).fillna("").astype(str).to_numpy()
    all_tags = sorted({t for cell in ul["tags"] for t in parse_tags(cell)})
    lists = tags.map(parse_tags)
    for t in all_tags:
        out[tag_column(t)] = lists.map(lambda lst, t=t: t in lst).to_numpy(bool)
    return out


def sample_table(project: Project | str | os.PathLike | pd.DataFrame) -> pd.DataFrame:
    """Catalog + labels + user-label tags (+ registration status) in one frame, one row per image.

    Also adds ``date`` (local calendar date as a string ``YYYY-MM-DD``) and ``year`` for date filters.
    A DataFrame argument is taken as a catalog (labels already merged or not).
    """
    if isinstance(project, pd.DataFrame):
        df = project.copy()
        proj = None
    else:
        proj = as_project(project)
        df = proj.read("catalog")
        if proj.has("labels"):
            labels = proj.read("labels").drop(columns=["session", "lat", "lon"], errors="ignore")
            df = df.merge(labels, on="image_id", how="left")
    if proj is not None:
        ul = read_user_labels(proj)  # clear message for a damaged file, which is left as is
    else:
        ul = None
    tags = tag_columns(ul, df["image_id"])
    for c in tags.columns:
        if c not in ("tags", "note") or c not in df:
            df[c] = tags[c].to_numpy()
    if proj is not None and proj.has("registration"):
        reg = proj.read("registration")[["image_id", "registered", "hops", "component"]]
        df = df.merge(reg, on="image_id", how="left")
        df["registered"] = df["registered"].fillna(False).astype(bool)
    elif "registered" not in df:
        df["registered"] = False
    if "time" in df:
        offset = pd.to_timedelta(df.get("utc_offset", pd.Series(0.0, index=df.index)).fillna(0.0), unit="min")
        local = pd.to_datetime(df["time"], utc=True).dt.tz_localize(None) + offset.to_numpy()
        df["date"] = local.dt.strftime("%Y-%m-%d")
        df["year"] = local.dt.year.astype("int64")
    return df


class FilterError(ValueError):
    """A filter expression could not be evaluated (the message says why and lists the columns)."""


def select(df: pd.DataFrame, where: str | None) -> pd.DataFrame:
    """Rows of ``df`` matching the pandas expression ``where`` (all rows when empty).

    Unknown ``tag_<name>`` columns are taken as all False, so filtering on a tag nobody used yet selects
    nothing instead of failing.
    """
    if where is None or not str(where).strip():
        return df
    expr = str(where)
    missing_tags = {m for m in re.findall(r"\btag_[0-9a-z_]+\b", expr) if m not in df.columns}
    frame = df.assign(**{m: False for m in missing_tags}) if missing_tags else df
    try:
        mask = frame.eval(expr, engine="python")
    except Exception as exc:
        cols = ", ".join(str(c) for c in df.columns)
        raise FilterError(f"cannot evaluate filter {where!r}: {exc}. Columns: {cols}") from exc
    if not isinstance(mask, pd.Series) or mask.dtype != bool:
        raise FilterError(f"filter {where!r} does not give True/False per row")
    return df[mask.to_numpy()]


def select_sessions(df: pd.DataFrame, where: str | None) -> np.ndarray:
    """Sorted session numbers with at least one image matching ``where``."""
    return np.unique(select(df, where)["session"].to_numpy())
