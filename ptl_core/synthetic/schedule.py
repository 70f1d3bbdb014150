"""When the synthetic photos are taken, and the weather they are taken in.

Captures follow convenience sampling, as a person with a phone does: weekday commutes around 08:00 and 18:00,
irregular office-window moments, weekend strolls, some nights, and one "mini time-lapse" day with a session
every few minutes. A session is a primary followed by secondaries a few seconds apart; sessions are always more
than 60 s apart, so ``ptl ingest`` (which splits sessions on larger gaps) recovers them exactly.

The weather is an hourly table in meteostat's format (UTC hours) whose cloud cover (``cldc``, oktas) follows a
persistent random process; the photos' cloud cover is read from that table the way ``ptl labels`` reads it.
"""

from __future__ import annotations

import numpy as np
import pandas as pd

from .config import SynthConfig

# smallest gap between the end of one session and the start of the next, seconds (ingest splits at 60 s)
MIN_SESSION_GAP_S = 180.0


def period(cfg: SynthConfig) -> tuple[pd.Timestamp, pd.Timestamp]:
    """Local start and end of the capture period (tz-aware)."""
    start = pd.Timestamp(cfg.start).tz_localize(cfg.tz) if pd.Timestamp(cfg.start).tzinfo is None \
        else pd.Timestamp(cfg.start).tz_convert(cfg.tz)
    return start, start + pd.Timedelta(days=cfg.span_days)


def sun_altitude(times: pd.DatetimeIndex, cfg: SynthConfig) -> np.ndarray:
    """Apparent solar elevation (degrees) at the site, pvlib."""
    import pvlib

    sp = pvlib.solarposition.get_solarposition(times.tz_convert("UTC"), cfg.lat, cfg.lon, altitude=cfg.alt)
    return sp["apparent_elevation"].to_numpy(float)


def _night_time(day: pd.Timestamp, cfg: SynthConfig, rng: np.random.Generator) -> pd.Timestamp:
    """A random evening/early-morning moment of ``day`` with the sun well below the horizon."""
    grid = day + pd.to_timedelta(np.arange(18 * 6, 30 * 6) * 10, unit="min")  # 18:00 .. 06:00 next day
    alt = sun_altitude(pd.DatetimeIndex(grid), cfg)
    dark = np.flatnonzero(alt < -8.0)
    # people take night photos in the evening more than before dawn: prefer the first dark hours
    if dark.size:
        pick = dark[min(int(rng.exponential(12)), dark.size - 1)]
    else:  # polar summer: take the darkest moment there is
        pick = int(np.argmin(alt))
    return grid[pick] + pd.Timedelta(seconds=float(rng.uniform(0, 600)))


def session_starts(cfg: SynthConfig, rng: np.random.Generator) -> pd.DataFrame:
    """Start time (local, tz-aware) and kind of every session, sorted by time.

    Returns
    -------
    DataFrame with columns ``start`` and ``kind`` (``burst``, ``commute_am``, ``commute_pm``, ``office``,
    ``weekend``, ``night``).
    """
    start, end = period(cfg)
    # a period of one day is all burst (the "mini" preset); otherwise the burst takes at most a fifth of
    # the sessions, so small sets keep their spread over the period
    n_burst = cfg.n_sessions if cfg.span_days <= 1 else min(cfg.mini_timelapse, cfg.n_sessions // 5)
    n_rest = cfg.n_sessions - n_burst
    n_night = int(round(cfg.night_fraction * n_rest))
    n_days = max(1, int(np.floor(cfg.span_days)))
    rows: list[tuple[pd.Timestamp, str]] = []

    if n_burst:
        # the burst runs through daylight: centre it on local noon so shadows swing across the day
        day = start.normalize() + pd.Timedelta(days=int(rng.integers(0, n_days)) if n_days > 1 else 0)
        length = (n_burst - 1) * cfg.burst_interval_min
        first = day + pd.Timedelta(hours=13) - pd.Timedelta(minutes=length / 2)
        for i in range(n_burst):
            jitter = rng.uniform(-0.15, 0.15) * cfg.burst_interval_min
            rows.append((first + pd.Timedelta(minutes=i * cfg.burst_interval_min + jitter), "burst"))

    for i in range(n_rest):
        day = start.normalize() + pd.Timedelta(days=int(rng.integers(0, n_days)))
        if i < n_night:
            rows.append((_night_time(day, cfg, rng), "night"))
            continue
        if day.day_of_week < 5:
            kind = rng.choice(["commute_am", "commute_pm", "office"], p=[0.38, 0.38, 0.24])
        else:
            kind = "weekend"
        hour = {"commute_am": rng.normal(8.0, 0.3), "commute_pm": rng.normal(18.0, 0.35),
                "office": rng.uniform(10.0, 16.5), "weekend": rng.uniform(9.0, 19.0)}[kind]
        rows.append((day + pd.Timedelta(hours=float(hour)), str(kind)))

    df = pd.DataFrame(rows, columns=["start", "kind"])
    df["start"] = df["start"].dt.round("ms")
    return df.sort_values("start", kind="stable").reset_index(drop=True)


def capture_times(cfg: SynthConfig, rng: np.random.Generator) -> pd.DataFrame:
    """One row per photo: ``session``, ``is_primary``, ``time`` (UTC), ``kind``, ``index_in_session``.

    Secondaries follow their primary by 2-8 s each; a session starting too soon after the previous one is
    pushed back so that every gap between sessions exceeds ``MIN_SESSION_GAP_S``.
    """
    starts = session_starts(cfg, rng)
    lo, hi = cfg.secondaries
    rows = []
    last_end = None
    for s, (t0, kind) in enumerate(zip(starts["start"], starts["kind"], strict=True)):
        t0 = t0.tz_convert("UTC")
        if last_end is not None and (t0 - last_end).total_seconds() < MIN_SESSION_GAP_S:
            t0 = last_end + pd.Timedelta(seconds=MIN_SESSION_GAP_S + float(rng.uniform(0, 60)))
        n_sec = int(rng.integers(lo, hi + 1))
        t = t0
        for k in range(n_sec + 1):
            if k:
                t = t + pd.Timedelta(seconds=float(rng.uniform(2.0, 8.0)))
            rows.append({"session": s, "is_primary": k == 0, "time": t.round("ms"), "kind": kind,
                         "index_in_session": k})
        last_end = t
    df = pd.DataFrame(rows)
    df["time"] = pd.to_datetime(df["time"], utc=True)
    return df


def snow_days(cfg: SynthConfig, rng: np.random.Generator) -> list[str]:
    """Local dates (ISO strings) with snow on the ground: winter days drawn with ``snow_prob``."""
    start, end = period(cfg)
    days = pd.date_range(start.normalize(), end.normalize(), freq="D")
    winter = (6, 7, 8) if cfg.lat < 0 else (12, 1, 2)
    draws = rng.random(len(days))
    return [d.strftime("%Y-%m-%d") for d, u in zip(days, draws, strict=True)
            if d.month in winter and u < cfg.snow_prob]


def _sigmoid(x: np.ndarray) -> np.ndarray:
    return 1.0 / (1.0 + np.exp(-x))


def hourly_weather(cfg: SynthConfig, rng: np.random.Generator, snow: list[str]) -> pd.DataFrame:
    """Meteostat-format hourly weather (UTC) covering the capture period with a day of margin.

    Columns: year, month, day, hour, temp, dwpt, rhum, prcp, snow, wdir, wspd, wpgt, pres, tsun, cldc, coco.
    """
    start, end = period(cfg)
    idx = pd.date_range((start - pd.Timedelta(days=1)).tz_convert("UTC").floor("h"),
                        (end + pd.Timedelta(days=1)).tz_convert("UTC").ceil("h"), freq="h")
    n = len(idx)
    local = idx.tz_convert(cfg.tz)
    doy = local.day_of_year.to_numpy(float)
    hour = local.hour.to_numpy(float)
    south = cfg.lat < 0
    season = np.cos(2 * np.pi * (doy - (200 if south else 20)) / 365.25)  # +1 in mid-winter

    # cloud cover: persistent AR(1) weather systems, cloudier in winter
    z = np.empty(n)
    z[0] = rng.normal(0, 1.5)
    shocks = rng.normal(0, 0.45, n)
    for i in range(1, n):
        z[i] = 0.97 * z[i - 1] + shocks[i]
    cldc = np.clip(np.round(8 * _sigmoid(0.9 * z + 0.6 * season)), 0, 8)

    temp = 9.5 - 9.0 * season - 4.0 * np.cos(2 * np.pi * (hour - 4) / 24) * (1 - cldc / 12) \
        + rng.normal(0, 1.2, n)
    local_dates = local.strftime("%Y-%m-%d")
    snowy = np.isin(local_dates, np.asarray(snow, dtype=object))
    temp = np.where(snowy, np.minimum(temp, rng.uniform(-6, -0.5, n)), temp)
    dwpt = temp - (1.0 + 7.0 * (1 - cldc / 8)) * rng.uniform(0.6, 1.0, n)
    # relative humidity from temperature and dew point (Magnus formula)
    a, b = 17.625, 243.04
    rhum = np.clip(100 * np.exp(a * dwpt / (b + dwpt) - a * temp / (b + temp)), 5, 100)
    wet = (cldc >= 7) & (rng.random(n) < 0.35)
    prcp = np.where(wet, np.round(rng.exponential(0.8, n), 1), 0.0)
    snow_depth = np.where(snowy, np.round(rng.uniform(20, 150, n)), 0.0)
    wdir = np.mod(np.cumsum(rng.normal(0, 12, n)) + 240, 360).round()
    wspd = np.round(rng.gamma(2.0, 5.0, n), 1)
    wpgt = np.round(wspd * rng.uniform(1.3, 2.0, n), 1)
    pres = np.round(1015 + 8 * np.tanh(-z / 3) + rng.normal(0, 1, n), 1)
    alt = sun_altitude(idx, cfg)
    tsun = np.where(alt > 0, np.round(60 * (1 - cldc / 8)), 0.0)
    coco = np.select([wet & (temp < 0.5), wet, cldc <= 2, cldc <= 4, cldc <= 6], [14, 7, 1, 2, 3], 4)
    return pd.DataFrame({
        "year": idx.year, "month": idx.month, "day": idx.day, "hour": idx.hour,
        "temp": temp.round(1), "dwpt": dwpt.round(1), "rhum": rhum.round(), "prcp": prcp, "snow": snow_depth,
        "wdir": wdir, "wspd": wspd, "wpgt": wpgt, "pres": pres, "tsun": tsun, "cldc": cldc.astype(int),
        "coco": coco.astype(int),
    })


def cloud_at(weather: pd.DataFrame, times: pd.Series | pd.DatetimeIndex) -> np.ndarray:
    """Cloud cover in percent at ``times``: hourly oktas interpolated linearly, as ``ptl labels`` reads them."""
    t_hour = pd.to_datetime(weather[["year", "month", "day", "hour"]], utc=True)
    x = (t_hour - pd.Timestamp("1970-01-01", tz="UTC")).dt.total_seconds().to_numpy() / 3600.0
    q = (pd.DatetimeIndex(pd.to_datetime(times, utc=True)) - pd.Timestamp("1970-01-01", tz="UTC")
         ).total_seconds().to_numpy() / 3600.0
    return np.interp(q, x, weather["cldc"].to_numpy(float)) * 100.0 / 8.0
