"""Labels: sun position against an independent formula, calendar labels, weather offline and from a fixture."""

from __future__ import annotations

import time
from datetime import datetime

import numpy as np
import pandas as pd
import pytest

from ptl_core.catalog import ingest
from ptl_core.labels import (
    LabelOptions,
    WeatherOptions,
    calendar_labels,
    cloud_cover,
    fill_positions,
    interpolate_cloud,
    label_project,
    read_hourly_csv,
    sun_position,
)
from ptl_core.project import Project

from .test_catalog import _jpeg


def noaa_sun(times: pd.DatetimeIndex, lat: float, lon: float) -> tuple[np.ndarray, np.ndarray]:
    """NOAA's general solar position formulas (Spencer series), written out here as an independent check."""
    t = times.tz_convert("UTC")
    doy = t.day_of_year.to_numpy()
    hour = t.hour.to_numpy() + t.minute.to_numpy() / 60 + t.second.to_numpy() / 3600
    g = 2 * np.pi / 365 * (doy - 1 + (hour - 12) / 24)
    eqtime = 229.18 * (0.000075 + 0.001868 * np.cos(g) - 0.032077 * np.sin(g) - 0.014615 * np.cos(2 * g)
                       - 0.040849 * np.sin(2 * g))
    decl = (0.006918 - 0.399912 * np.cos(g) + 0.070257 * np.sin(g) - 0.006758 * np.cos(2 * g)
            + 0.000907 * np.sin(2 * g) - 0.002697 * np.cos(3 * g) + 0.00148 * np.sin(3 * g))
    tst = hour * 60 + eqtime + 4 * lon
    ha = np.radians(tst / 4 - 180)
    phi = np.radians(lat)
    cosz = np.sin(phi) * np.sin(decl) + np.cos(phi) * np.cos(decl) * np.cos(ha)
    alt = np.degrees(np.arcsin(np.clip(cosz, -1, 1)))
    az = (np.degrees(np.arctan2(np.sin(ha), np.cos(ha) * np.sin(phi) - np.tan(decl) * np.cos(phi))) + 180) % 360
    return az, alt


@pytest.mark.parametrize("lat,lon", [(46.52, 6.63), (-33.9, 18.4), (64.1, -21.9)])
def test_sun_matches_independent_formula(lat, lon):
    times = pd.date_range("2024-01-01", "2024-12-31", freq="37h", tz="UTC")
    ours = sun_position(times, np.full(len(times), lat), np.full(len(times), lon))
    az, alt = noaa_sun(times, lat, lon)
    up = alt > 10  # refraction and the formula's accuracy differ most near the horizon
    assert up.sum() > 20
    assert np.abs(ours["sun_altitude"].to_numpy()[up] - alt[up]).max() < 0.6
    daz = (ours["sun_azimuth"].to_numpy()[up] - az[up] + 180) % 360 - 180
    assert np.abs(daz).max() < 1.0


def test_calendar_labels_local_time():
    times = pd.Series(pd.to_datetime(["2024-03-01 11:30:00", "2024-12-31 23:30:00"], utc=True))
    cal = calendar_labels(times, pd.Series([60.0, 60.0]))
    assert cal["time_of_day"].tolist() == pytest.approx([12.5, 0.5])
    # 2024-03-01 is day 61 (0-based 60) in a leap year; the second crosses into 2025-01-01 local
    assert cal["day_of_year"].iloc[0] == pytest.approx(60 + 12.5 / 24)
    assert cal["day_of_year"].iloc[1] == pytest.approx(0.5 / 24)
    assert cal["t"].tolist() == [0.0, 1.0]
    np.testing.assert_allclose(cal["tod_sin"] ** 2 + cal["tod_cos"] ** 2, 1.0)


def test_fill_positions_session_then_catalog_then_option():
    cat = pd.DataFrame({"session": [0, 0, 1, 2], "lat": [46.0, np.nan, np.nan, 47.0],
                        "lon": [6.0, np.nan, np.nan, 7.0]})
    pos, notes = fill_positions(cat)
    assert pos["lat"].tolist() == [46.0, 46.0, 46.5, 47.0]
    none = pd.DataFrame({"session": [0], "lat": [np.nan], "lon": [np.nan]})
    pos, notes = fill_positions(none, lat=10.0, lon=20.0)
    assert pos.iloc[0].tolist() == [10.0, 20.0]
    pos, notes = fill_positions(none)
    assert np.isnan(pos.iloc[0, 0]) and "no position" in notes[-1]


def _weather_fixture(folder, station="TEST1"):
    """A meteostat-format hourly file: cloud cover rising 0..8 oktas through each day."""
    rows = []
    for d in pd.date_range("2024-06-01", "2024-06-04 23:00", freq="h"):
        okta = min(8, d.hour // 3)
        rows.append({"year": d.year, "month": d.month, "day": d.day, "hour": d.hour, "temp": 15.0,
                     "temp_source": "synop", "cldc": okta, "cldc_source": "synop"})
    (folder / "2024").mkdir(parents=True, exist_ok=True)
    path = folder / "2024" / f"{station}.csv.gz"
    pd.DataFrame(rows).to_csv(path, index=False, compression="gzip")
    return path


def test_interpolate_cloud_percent_and_gaps(tmp_path):
    hourly = read_hourly_csv(_weather_fixture(tmp_path))
    q = pd.Series(pd.to_datetime(["2024-06-01 04:30", "2024-06-01 06:00", "2024-07-01 12:00"], utc=True))
    vals = interpolate_cloud(hourly, q)
    assert vals[0] == pytest.approx(1 / 8 * 100)  # 04:00 and 05:00 are both 1 okta
    assert vals[1] == pytest.approx(2 / 8 * 100)
    assert np.isnan(vals[2])  # a month away from any observation


def test_weather_fixture_through_meteostat_offline(tmp_path):
    ms = pytest.importorskip("meteostat")
    _weather_fixture(tmp_path / "mirror")
    station = ms.Station(id="TEST1", latitude=46.5, longitude=6.6, elevation=400, timezone="Europe/Zurich",
                         country="CH")
    opts = WeatherOptions(station=station, hourly_endpoint=str(tmp_path / "mirror" / "{year}" / "{station}.csv.gz"))
    sessions = pd.DataFrame({"session": [0, 1], "lat": [46.5, 46.5], "lon": [6.6, 6.6],
                             "time": pd.to_datetime(["2024-06-02 09:00", "2024-06-03 21:30"], utc=True)})
    cloud, source = cloud_cover(sessions, tmp_path / "weather", opts)
    assert cloud.tolist() == pytest.approx([3 / 8 * 100, 7 / 8 * 100])
    assert set(source) == {"meteostat:TEST1"}
    # cached in the project folder: a second call works with the mirror gone
    (tmp_path / "mirror" / "2024" / "TEST1.csv.gz").unlink()
    cloud2, _ = cloud_cover(sessions, tmp_path / "weather", opts)
    assert cloud2.tolist() == cloud.tolist()
    assert any(p.name.startswith("hourly_TEST1") for p in (tmp_path / "weather").iterdir())


def test_offline_weather_is_quick_and_says_so(tmp_path, monkeypatch):
    import ptl_core.labels as labels_mod

    # an unroutable host stands in for "no network", whatever this machine can reach
    monkeypatch.setattr(labels_mod, "METEOSTAT_HOST", "meteostat.invalid")
    opts = WeatherOptions(probe_timeout=1.0)
    sessions = pd.DataFrame({"session": [0], "lat": [46.5], "lon": [6.6],
                             "time": pd.to_datetime(["2024-06-02 09:00"], utc=True)})
    t0 = time.monotonic()
    cloud, source = cloud_cover(sessions, tmp_path / "weather", opts)
    assert time.monotonic() - t0 < 5
    assert cloud.isna().all() and list(source) == ["none"]
    assert len(opts.messages) == 1 and "cloud cover left empty" in opts.messages[0]


def test_label_project_with_weather_file_keeps_user_labels(tmp_path):
    photos = tmp_path / "photos"
    for k, h in enumerate([7, 13, 19]):
        _jpeg(photos / f"s{k}.jpg", datetime(2024, 6, 2, h, 0), "+02:00", gps=(46.52, 6.63), seed=k)
    ingest(photos, tmp_path / "p")
    proj = Project(tmp_path / "p")
    user = pd.DataFrame({"image_id": [0], "tags": ["snow"], "note": ["keep me"],
                         "updated": [pd.Timestamp.now(tz="UTC")]})
    proj.write("user_labels", user)
    before = proj.path("user_labels").read_bytes()
    wf = _weather_fixture(tmp_path / "wx")
    labels = label_project(proj, LabelOptions(weather=WeatherOptions(weather_file=wf))).labels
    assert proj.path("user_labels").read_bytes() == before
    assert labels["time_of_day"].tolist() == pytest.approx([7.0, 13.0, 19.0])
    # local 13:00 CEST = 11:00 UTC -> 3 oktas
    assert labels["cloud_cover"].iloc[1] == pytest.approx(3 / 8 * 100)
    assert labels["sun_altitude"].iloc[1] > 60 and labels["sun_altitude"].iloc[0] < labels["sun_altitude"].iloc[1]
    az, alt = noaa_sun(pd.DatetimeIndex(proj.read("catalog")["time"]), 46.52, 6.63)
    assert np.abs(labels["sun_altitude"].to_numpy() - alt).max() < 0.8
    assert (proj.read("labels")["image_id"] == labels["image_id"]).all()


def test_a_rerun_never_replaces_known_cloud_cover_and_remembers_the_weather_file(tmp_path, capsys):
    from ptl_core.cli import main

    photos = tmp_path / "photos"
    for k, h in enumerate([7, 13, 19]):
        _jpeg(photos / f"s{k}.jpg", datetime(2024, 6, 2, h, 0), "+02:00", gps=(46.52, 6.63), seed=k)
    ingest(photos, tmp_path / "p")
    proj = Project(tmp_path / "p")
    wf = _weather_fixture(tmp_path / "wx")
    assert main(["labels", str(proj.root), "--weather-file", str(wf)]) == 0
    first = proj.read("labels")
    assert first["cloud_cover"].notna().all()
    assert proj.meta()["weather_file"] == str(wf.resolve())
    capsys.readouterr()
    # again without --weather-file: the file given before is used, and said so
    assert main(["labels", str(proj.root), "--offline"]) == 0
    assert "the weather file given before" in capsys.readouterr().out
    pd.testing.assert_series_equal(proj.read("labels")["cloud_cover"], first["cloud_cover"])
    # the file is gone now: the known values stay (with their source), the summary says so
    wf.rename(tmp_path / "elsewhere.csv")
    report = label_project(proj, LabelOptions(weather=WeatherOptions(offline=True)))
    again = proj.read("labels")
    pd.testing.assert_series_equal(again["cloud_cover"], first["cloud_cover"])
    assert (again["cloud_source"] == first["cloud_source"]).all()
    assert first["cloud_source"].str.startswith("file:").all()
    assert any("kept the known cloud cover of 3 images" in n for n in report.notes)
    assert any("is gone" in n for n in report.notes)


@pytest.mark.parametrize("flag, value", [("--lat", "91"), ("--lat", "nan"), ("--lon", "-180.5"), ("--lon", "inf"),
                                         ("--lat", "north")])
def test_lat_lon_are_validated(tmp_path, capsys, flag, value):
    from ptl_core.cli import main

    other = "--lon" if flag == "--lat" else "--lat"
    with pytest.raises(SystemExit) as exc:
        main(["labels", str(tmp_path), flag, value, other, "10"])
    assert exc.value.code == 2
    assert f"argument {flag}: expected a" in capsys.readouterr().err
    with pytest.raises(ValueError, match=f"LabelOptions.{flag[2:]}="):
        LabelOptions(**{flag[2:]: float(value) if value != "north" else value})
