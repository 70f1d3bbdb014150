"""Labels of every image: sun position, calendar and clock, cloud cover.

``sun_labels`` computes solar azimuth and apparent altitude with pvlib from each image's UTC time and position;
``calendar_labels`` gives local day of year, time of day and their periodic (sin/cos) encodings and the
capture time normalised over the project; ``cloud_cover`` reads meteostat hourly cloud cover (``cldc``, oktas)
at the nearest stations, caches it in the project folder and interpolates it to each session's time.

Offline, meteostat would spend up to minutes on time-outs; ``network_available`` probes its host with a short
time-out first, so an offline run leaves cloud cover empty after a couple of seconds and says so once.

Labels live in ``labels.parquet``, apart from ``user_labels.parquet`` (tags and notes people add), so
recomputing them never touches what a person wrote.
"""

from __future__ import annotations

import dataclasses
import logging
import os
import socket
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from .catalog import load_catalog
from .options import require
from .project import Project, ProjectError, atomic_write_parquet, read_parquet, writes_project

log = logging.getLogger(__name__)

LABEL_COLUMNS = [
    "image_id", "session", "sun_azimuth", "sun_altitude", "day_of_year", "time_of_day",
    "doy_sin", "doy_cos", "tod_sin", "tod_cos", "t", "cloud_cover", "cloud_source", "lat", "lon",
]

METEOSTAT_HOST = "data.meteostat.net"


# ---------------------------------------------------------------------------------------------------------
# position
# ---------------------------------------------------------------------------------------------------------

def fill_positions(catalog: pd.DataFrame, lat: float | None = None, lon: float | None = None
                   ) -> tuple[pd.DataFrame, list[str]]:
    """Latitude/longitude for every image.

    Photos of one place: an image without GPS takes its session's median GPS, else the whole catalog's
    median, else the given ``lat``/``lon``. Returns a frame with ``lat``, ``lon`` (NaN where nothing is known)
    and messages describing what was filled.
    """
    pos = catalog[["session", "lat", "lon"]].copy()
    notes = []
    missing = pos["lat"].isna() | pos["lon"].isna()
    if missing.any():
        sess_med = pos.groupby("session")[["lat", "lon"]].transform("median")
        pos.loc[missing, ["lat", "lon"]] = sess_med.loc[missing, ["lat", "lon"]].to_numpy()
        still = pos["lat"].isna() | pos["lon"].isna()
        n_sess = int(missing.sum() - still.sum())
        if n_sess:
            notes.append(f"{n_sess} images without GPS took their session's position")
        if still.any():
            med = catalog[["lat", "lon"]].median()
            if lat is not None and lon is not None:
                pos.loc[still, ["lat", "lon"]] = [lat, lon]
                notes.append(f"{int(still.sum())} images without GPS use --lat {lat} --lon {lon}")
            elif not np.isnan(med["lat"]):
                pos.loc[still, ["lat", "lon"]] = [med["lat"], med["lon"]]
                notes.append(f"{int(still.sum())} images without GPS took the catalog's median position")
            else:
                notes.append(f"{int(still.sum())} images have no position (no GPS, no --lat/--lon): "
                             "their sun angles and cloud cover are left empty")
    return pos[["lat", "lon"]], notes


# ---------------------------------------------------------------------------------------------------------
# sun and calendar
# ---------------------------------------------------------------------------------------------------------

def sun_position(times: pd.Series | pd.DatetimeIndex, lat: np.ndarray, lon: np.ndarray,
                 alt: np.ndarray | None = None) -> pd.DataFrame:
    """Solar azimuth (deg clockwise from north) and apparent altitude (deg) with pvlib.

    Positions may differ per image; pvlib takes one position per call, so images are grouped by position
    rounded to about 100 m (the sun moves far less than that over such distances).
    """
    import pvlib

    times = pd.DatetimeIndex(pd.to_datetime(times, utc=True))
    lat = np.asarray(lat, float)
    lon = np.asarray(lon, float)
    alt = np.zeros_like(lat) if alt is None else np.nan_to_num(np.asarray(alt, float))
    out = pd.DataFrame({"sun_azimuth": np.nan, "sun_altitude": np.nan}, index=np.arange(len(times)))
    ok = ~(np.isnan(lat) | np.isnan(lon))
    if not ok.any():
        return out
    key = pd.DataFrame({"la": np.round(lat, 3), "lo": np.round(lon, 3)})
    for (la, lo), idx in key[ok].groupby(["la", "lo"]).groups.items():
        idx = np.asarray(idx)
        sp = pvlib.solarposition.get_solarposition(times[idx], la, lo, altitude=float(np.median(alt[idx])))
        out.loc[idx, "sun_azimuth"] = sp["azimuth"].to_numpy()
        out.loc[idx, "sun_altitude"] = sp["apparent_elevation"].to_numpy()
    return out


def calendar_labels(times: pd.Series, utc_offset_min: pd.Series) -> pd.DataFrame:
    """Local day of year (0-based, fractional), local time of day (hours), periodic encodings, and ``t``.

    ``t`` is the capture time normalised to [0, 1] over the given times (0 for a single time).
    Unknown offsets count as UTC.
    """
    utc = pd.to_datetime(times, utc=True)
    offset = pd.to_timedelta(pd.Series(utc_offset_min).fillna(0.0).to_numpy(), unit="min")
    local = pd.Series(utc.dt.tz_localize(None).to_numpy() + offset, index=times.index)
    tod = (local.dt.hour + local.dt.minute / 60 + local.dt.second / 3600 + local.dt.microsecond / 3.6e9)
    doy = (local.dt.day_of_year - 1) + tod / 24.0
    year_len = np.where(local.dt.is_leap_year, 366.0, 365.0)
    t_ns = utc.dt.tz_localize(None).to_numpy().astype("datetime64[ns]").astype(np.int64).astype(float)
    span = t_ns.max() - t_ns.min() if len(t_ns) else 0.0
    t = (t_ns - t_ns.min()) / span if span > 0 else np.zeros(len(t_ns))
    return pd.DataFrame({
        "day_of_year": doy.to_numpy(float),
        "time_of_day": tod.to_numpy(float),
        "doy_sin": np.sin(2 * np.pi * doy / year_len),
        "doy_cos": np.cos(2 * np.pi * doy / year_len),
        "tod_sin": np.sin(2 * np.pi * tod / 24.0),
        "tod_cos": np.cos(2 * np.pi * tod / 24.0),
        "t": t,
    }, index=times.index)


# ---------------------------------------------------------------------------------------------------------
# weather
# ---------------------------------------------------------------------------------------------------------

def network_available(host: str = METEOSTAT_HOST, port: int = 443, timeout: float = 2.0) -> bool:
    """Whether ``host`` resolves and accepts a TCP connection within ``timeout`` seconds.

    DNS resolution has no time-out of its own in ``socket``, so it runs in a daemon thread.
    """
    import threading

    result: dict[str, bool] = {}

    def probe():
        try:
            with socket.create_connection((host, port), timeout=timeout):
                result["ok"] = True
        except OSError:
            result["ok"] = False

    th = threading.Thread(target=probe, daemon=True)
    th.start()
    th.join(timeout * 1.5)
    return result.get("ok", False)


def read_hourly_csv(path: str | os.PathLike) -> pd.DataFrame:
    """A meteostat-format hourly file (year, month, day, hour, ..., cldc; gzip or plain) -> frame indexed by
    UTC time with column ``cldc`` (oktas)."""
    path = Path(path)
    try:
        df = pd.read_csv(path, compression="infer")
    except Exception as exc:
        raise ProjectError(f"{path}: cannot read weather file ({exc})") from exc
    need = {"year", "month", "day", "hour", "cldc"}
    if not need <= set(df.columns):
        raise ProjectError(f"{path}: weather file lacks columns {sorted(need - set(df.columns))}")
    time = pd.to_datetime(df[["year", "month", "day", "hour"]], utc=True)
    return pd.DataFrame({"cldc": pd.to_numeric(df["cldc"], errors="coerce").to_numpy()},
                        index=pd.DatetimeIndex(time, name="time")).sort_index()


def interpolate_cloud(hourly: pd.DataFrame, times: pd.Series, max_gap_h: float = 3.0) -> np.ndarray:
    """Linear interpolation of hourly ``cldc`` (oktas) to ``times``, in percent (0-100).

    Times farther than ``max_gap_h`` hours from any valid observation get NaN rather than an invented value.
    """
    valid = hourly["cldc"].dropna()
    if valid.empty:
        return np.full(len(times), np.nan)
    x = valid.index.tz_convert("UTC").tz_localize(None).to_numpy().astype("datetime64[ns]").astype(np.int64) / 3.6e12
    q = pd.to_datetime(times, utc=True).dt.tz_localize(None).to_numpy().astype("datetime64[ns]").astype(
        np.int64) / 3.6e12
    vals = np.interp(q, x, valid.to_numpy(float)) * 100.0 / 8.0
    nearest = np.abs(x[np.clip(np.searchsorted(x, q), 0, len(x) - 1)] - q)
    nearest = np.minimum(nearest, np.abs(x[np.clip(np.searchsorted(x, q) - 1, 0, len(x) - 1)] - q))
    vals[nearest > max_gap_h] = np.nan
    return vals


@dataclass
class WeatherOptions:
    """Where cloud cover comes from.

    Attributes
    ----------
    weather_file : path, optional
        A local meteostat-format hourly file; used instead of the network (tests, the synthetic demo).
    stations : int
        How many nearest stations to try, nearest first, until one has cloud cover.
    offline : bool
        Do not try the network at all.
    station : object, optional
        A meteostat ``Station`` to use directly (skips the station database look-up).
    probe_timeout : float
        Seconds to wait for the network probe.
    hourly_endpoint : str, optional
        meteostat's hourly URL template (``.../{year}/{station}.csv.gz``); a local path template serves
        mirrored or test data offline.
    """

    weather_file: str | os.PathLike | None = None
    stations: int = 3
    offline: bool = False
    station: object | None = None
    probe_timeout: float = 2.0
    hourly_endpoint: str | None = None
    messages: list[str] = field(default_factory=list)


def _fetch_meteostat(lat: float, lon: float, start: pd.Timestamp, end: pd.Timestamp, cache_dir: Path,
                     opts: WeatherOptions) -> tuple[pd.DataFrame | None, str]:
    import meteostat as ms
    import meteostat.providers.meteostat.hourly as ms_hourly

    cache_dir.mkdir(parents=True, exist_ok=True)
    ms.config.cache_directory = str(cache_dir / "meteostat")
    old_endpoint = ms_hourly.ENDPOINT
    if opts.hourly_endpoint:
        ms_hourly.ENDPOINT = opts.hourly_endpoint  # meteostat reads its setting at import; set it for this call
    try:
        if opts.station is not None:
            candidates = [opts.station]
        else:
            nearby = ms.stations.nearby(ms.Point(lat, lon), radius=100_000, limit=opts.stations)
            candidates = [ms.Station(id=str(i), latitude=r["latitude"], longitude=r["longitude"],
                                     elevation=r.get("elevation"), timezone=r.get("timezone"),
                                     country=r.get("country"))
                          for i, r in nearby.iterrows()] if nearby is not None else []
        for st in candidates:
            sid = str(getattr(st, "id", st))
            cache = cache_dir / f"hourly_{sid}_{start:%Y%m%d%H}_{end:%Y%m%d%H}.parquet"
            if cache.exists():
                return read_parquet(cache).set_index("time"), f"meteostat:{sid}"
            df = ms.hourly(st, start.tz_convert(None).to_pydatetime(), end.tz_convert(None).to_pydatetime(),
                           parameters=[ms.Parameter.CLDC]).fetch()
            if df is None or "cldc" not in df or df["cldc"].dropna().empty:
                continue
            if isinstance(df.index, pd.MultiIndex):
                df = df.reset_index(level=[n for n in df.index.names if n != "time"], drop=True)
            idx = pd.DatetimeIndex(df.index)
            idx = idx.tz_localize("UTC") if idx.tz is None else idx.tz_convert("UTC")
            out = pd.DataFrame({"cldc": df["cldc"].astype("float64").to_numpy()},
                               index=pd.DatetimeIndex(idx, name="time"))
            atomic_write_parquet(out.reset_index(), cache)
            return out, f"meteostat:{sid}"
        return None, "none"
    finally:
        ms_hourly.ENDPOINT = old_endpoint


def cloud_cover(sessions: pd.DataFrame, cache_dir: str | os.PathLike, opts: WeatherOptions | None = None
                ) -> tuple[pd.Series, pd.Series]:
    """Cloud cover (percent) per session.

    Parameters
    ----------
    sessions : DataFrame
        One row per session with ``session``, ``time`` (UTC), ``lat``, ``lon``.
    cache_dir : path
        The project's ``weather/`` folder; fetched hourly data is cached there.

    Returns
    -------
    cloud : Series indexed by session (NaN where unknown)
    source : Series indexed by session
    """
    opts = opts or WeatherOptions()
    cache_dir = Path(cache_dir)
    cloud = pd.Series(np.nan, index=sessions["session"].to_numpy())
    source = pd.Series("none", index=sessions["session"].to_numpy(), dtype=object)
    if sessions.empty:
        return cloud, source
    if opts.weather_file is not None:
        hourly = read_hourly_csv(opts.weather_file)
        cloud[:] = interpolate_cloud(hourly, sessions["time"])
        source[:] = f"file:{Path(opts.weather_file).name}"
        return cloud, source
    if opts.offline:
        opts.messages.append("weather: offline mode, cloud cover left empty")
        return cloud, source
    if opts.station is None and not network_available(timeout=opts.probe_timeout):
        opts.messages.append(f"weather: cannot reach {METEOSTAT_HOST} (offline?): cloud cover left empty; "
                             "pass --weather-file FILE (meteostat hourly CSV) to use local data")
        return cloud, source
    good = sessions.dropna(subset=["lat", "lon"])
    if good.empty:
        opts.messages.append("weather: no image has a position, cloud cover left empty")
        return cloud, source
    # one place: fetch once around the median position, over the whole period (+/- a few hours)
    lat, lon = float(good["lat"].median()), float(good["lon"].median())
    t = pd.to_datetime(good["time"], utc=True)
    start = t.min().floor("h") - pd.Timedelta(hours=3)
    end = t.max().ceil("h") + pd.Timedelta(hours=3)
    try:
        hourly, src = _fetch_meteostat(lat, lon, start, end, cache_dir, opts)
    except Exception as exc:  # meteostat raises assorted errors for network/database problems
        opts.messages.append(f"weather: meteostat failed ({exc.__class__.__name__}: {exc}); cloud cover left empty")
        return cloud, source
    if hourly is None:
        opts.messages.append("weather: no nearby station has cloud cover for this period; left empty")
        return cloud, source
    vals = interpolate_cloud(hourly, good["time"])
    cloud.loc[good["session"].to_numpy()] = vals
    source.loc[good["session"].to_numpy()] = np.where(np.isnan(vals), "none", src)
    return cloud, source


# ---------------------------------------------------------------------------------------------------------
# the step
# ---------------------------------------------------------------------------------------------------------

@dataclass
class LabelOptions:
    """Options of the labels step (position fallback and weather source).

    ``lat`` (-90..90) and ``lon`` (-180..180) are checked when the options are made: NaN, infinity or a value out
    of range raises ValueError naming the option.
    """

    lat: float | None = None
    lon: float | None = None
    weather: WeatherOptions = field(default_factory=WeatherOptions)

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        """Raise ValueError naming the first option with a bad value."""
        for name, limit in (("lat", 90.0), ("lon", 180.0)):
            v = getattr(self, name)
            if v is None:
                continue
            try:
                ok = bool(np.isfinite(float(v)) and -limit <= float(v) <= limit)
            except (TypeError, ValueError):
                ok = False
            require(ok, self, name, f"a number from -{limit:g} to {limit:g} (degrees)")


def compute_labels(catalog: pd.DataFrame, cache_dir: str | os.PathLike, options: LabelOptions | None = None
                   ) -> tuple[pd.DataFrame, list[str]]:
    """All computed labels for a catalog; returns (labels table, messages)."""
    options = options or LabelOptions()
    pos, notes = fill_positions(catalog, options.lat, options.lon)
    sun = sun_position(catalog["time"], pos["lat"].to_numpy(), pos["lon"].to_numpy(), catalog["alt"].to_numpy())
    cal = calendar_labels(catalog["time"], catalog["utc_offset"])
    sess = pd.DataFrame({"session": catalog["session"], "time": catalog["time"],
                         "lat": pos["lat"].to_numpy(), "lon": pos["lon"].to_numpy()})
    # a session's weather is read at its mean time
    per_session = sess.groupby("session").agg(time=("time", "mean"), lat=("lat", "median"),
                                              lon=("lon", "median")).reset_index()
    cloud, source = cloud_cover(per_session, cache_dir, options.weather)
    notes.extend(options.weather.messages)
    labels = pd.DataFrame({
        "image_id": catalog["image_id"].to_numpy(),
        "session": catalog["session"].to_numpy(),
        "sun_azimuth": sun["sun_azimuth"].to_numpy(),
        "sun_altitude": sun["sun_altitude"].to_numpy(),
        **{c: cal[c].to_numpy() for c in cal.columns},
        "cloud_cover": cloud.reindex(catalog["session"].to_numpy()).to_numpy(float),
        "cloud_source": source.reindex(catalog["session"].to_numpy()).astype(str).to_numpy(),
        "lat": pos["lat"].to_numpy(),
        "lon": pos["lon"].to_numpy(),
    })
    return labels[LABEL_COLUMNS], notes


@dataclass
class LabelReport:
    """What :func:`label_project` computed and wrote: the labels table and notes on what was missing."""

    labels: pd.DataFrame
    notes: list[str] = field(default_factory=list)

    def summary(self) -> str:
        """The notes, then how many images got sun angles and cloud cover."""
        n_sun = int(self.labels["sun_altitude"].notna().sum())
        n_cloud = int(self.labels["cloud_cover"].notna().sum())
        return "\n".join([*self.notes, f"labels: {len(self.labels)} images; sun angles for {n_sun}, "
                                       f"cloud cover for {n_cloud}"])


@writes_project("labels")
def label_project(project: Project | str | os.PathLike, options: LabelOptions | None = None) -> LabelReport:
    """Compute and write ``labels.parquet`` for a project (user labels are a separate table, untouched).

    The weather source is remembered: a ``weather_file`` given once is written into ``project.json`` and used
    again by a later run that names none. A re-run never replaces a known cloud cover with an unknown one: where
    the weather source gives nothing this time (offline, no file), the earlier value and its ``cloud_source``
    are kept, and the summary says for how many images.
    """
    project = project if isinstance(project, Project) else Project(project)
    options = options or LabelOptions()
    options.validate()
    catalog = load_catalog(project)
    if catalog.empty:
        raise ProjectError(f"{project.path('catalog')}: the catalog is empty; run `ptl ingest` on a folder of "
                           "photos first")
    meta = project.meta()
    given = options.weather.weather_file
    remembered = meta.get("weather_file")
    pre = []
    if given is None and remembered:
        if Path(remembered).is_file():
            options = dataclasses.replace(options, weather=dataclasses.replace(options.weather,
                                                                               weather_file=remembered))
            pre.append(f"weather: using {remembered}, the weather file given before (project.json)")
        else:
            pre.append(f"weather: the weather file given before, {remembered}, is gone; pass --weather-file again")
    labels, notes = compute_labels(catalog, project.weather_dir, options)
    notes = pre + notes
    old = _earlier_labels(project)
    if old is not None:
        prev = old.set_index("image_id")
        ids = labels["image_id"]
        lost = labels["cloud_cover"].isna().to_numpy() & ids.isin(prev.index[prev["cloud_cover"].notna()]).to_numpy()
        if lost.any():
            labels.loc[lost, "cloud_cover"] = ids[lost].map(prev["cloud_cover"]).to_numpy(float)
            labels.loc[lost, "cloud_source"] = ids[lost].map(prev["cloud_source"]).astype(str).to_numpy()
            notes.append(f"weather: kept the known cloud cover of {int(lost.sum())} images from the earlier labels "
                         "(this run's weather source gave none for them)")
    project.write("labels", labels)
    sources = labels["cloud_source"].value_counts()
    updates = {"weather_source": str(sources.index[0]) if len(sources) else "none"}
    if given is not None:
        updates["weather_file"] = str(Path(given).expanduser().resolve())
    project.update_meta(**updates)
    return LabelReport(labels, notes)


def _earlier_labels(project: Project) -> pd.DataFrame | None:
    """The labels table written before, when there is a readable one with cloud cover."""
    if not project.has("labels"):
        return None
    try:
        old = project.read("labels")
    except ProjectError as exc:
        log.warning("%s; computing the labels anew", exc)
        return None
    if not {"image_id", "cloud_cover", "cloud_source"} <= set(old.columns):
        return None
    return old
