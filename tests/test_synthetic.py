"""The synthetic pocket time-lapse: files, EXIF, sessions, truth consistency and the renderer's physics."""

from __future__ import annotations

import dataclasses
import gzip
from datetime import UTC, datetime, timedelta

import cv2
import numpy as np
import pandas as pd
import pytest
from PIL import ExifTags, Image

from ptl_core import synthetic
from ptl_core.homography import apply_homography
from ptl_core.synthetic import camera

SMALL = dict(n_sessions=8, width=320, height=240, seed=3, night_fraction=0.3, snow_prob=1.0, start="2025-01-10",
             span_days=300)


@pytest.fixture(scope="module")
def small(tmp_path_factory):
    return synthetic.generate(tmp_path_factory.mktemp("synth") / "small", **SMALL)


@pytest.fixture(scope="module")
def truth(small):
    return synthetic.load_truth(small)


@pytest.fixture(scope="module")
def scene(small):
    return synthetic.load_scene(small)


@pytest.fixture(scope="module")
def scene_no_cars(scene):
    """The same place without parked cars (they shadow the pavement and change between renders)."""
    return synthetic.Scene(dataclasses.replace(scene.config, parked_cars=False), scene.canvas_size, scene.H_ref,
                           scene.K)


def read_rgb(small, name):
    return np.asarray(Image.open(small / "images" / name).convert("RGB"))


def test_files_and_columns(small, truth):
    for name in ("truth.parquet", "scene.json", "weather_hourly.csv.gz"):
        assert (small / name).is_file(), name
    need = {"image", "session", "is_primary", "time", *(f"h{k}" for k in range(9)), "exposure", "wb_r", "wb_g",
            "wb_b", "sun_azimuth", "sun_altitude", "cloud_cover", "night", "snow"}
    assert need <= set(truth.columns)
    assert str(truth["time"].dt.tz) == "UTC"
    assert sorted(p.name for p in (small / "images").iterdir()) == sorted(truth["image"])
    assert np.allclose(truth["h8"], 1.0)
    assert truth["session"].nunique() == SMALL["n_sessions"]


@pytest.mark.parametrize("workers", [1, 2])
def test_deterministic_for_a_seed(small, truth, tmp_path, workers):
    # two processes write the same bytes as one: every draw belongs to its session or photo
    again = synthetic.generate(tmp_path / "again", workers=workers, **SMALL)
    pd.testing.assert_frame_equal(synthetic.load_truth(again), truth)
    for name in truth["image"]:
        assert (again / "images" / name).read_bytes() == (small / "images" / name).read_bytes(), name
    other = synthetic.plan(synthetic.preset("demo", **{**SMALL, "seed": 4}))[0]
    assert not np.allclose(other["h0"].to_numpy()[:3], truth["h0"].to_numpy()[:3])


def test_exif_time_offset_gps_camera(small, truth):
    cfg = synthetic.load_scene(small).config
    for _, row in truth.iterrows():
        ex = Image.open(small / "images" / row["image"]).getexif()
        sub = ex.get_ifd(ExifTags.IFD.Exif)
        gps = ex.get_ifd(ExifTags.IFD.GPSInfo)
        local = datetime.strptime(sub[ExifTags.Base.DateTimeOriginal], "%Y:%m:%d %H:%M:%S")
        sign = 1 if sub[ExifTags.Base.OffsetTimeOriginal][0] == "+" else -1
        hh, mm = sub[ExifTags.Base.OffsetTimeOriginal][1:].split(":")
        offset = sign * (int(hh) * 60 + int(mm))
        ms = int(sub[ExifTags.Base.SubsecTimeOriginal])
        utc = (local - timedelta(minutes=offset) + timedelta(milliseconds=ms)).replace(tzinfo=UTC)
        assert pd.Timestamp(utc) == row["time"], row["image"]
        assert offset == row["utc_offset"]
        lat = sum(float(v) / 60 ** i for i, v in enumerate(gps[ExifTags.GPS.GPSLatitude]))
        lon = sum(float(v) / 60 ** i for i, v in enumerate(gps[ExifTags.GPS.GPSLongitude]))
        assert gps[ExifTags.GPS.GPSLatitudeRef] == "N" and gps[ExifTags.GPS.GPSLongitudeRef] == "E"
        assert abs(lat - cfg.lat) < 1e-6 and abs(lon - cfg.lon) < 1e-6
        assert abs(float(gps[ExifTags.GPS.GPSAltitude]) - cfg.alt) < 0.01
        assert ex[ExifTags.Base.Make] == camera.MAKE and ex[ExifTags.Base.Model] == camera.MODEL
        assert sub[ExifTags.Base.FocalLengthIn35mmFilm] == round(cfg.focal_35mm)
        assert ex.get(ExifTags.Base.Orientation, 1) == 1


def test_session_structure(truth):
    t = truth.sort_values("time")
    assert (t.index == truth.index).all(), "truth is sorted by time"
    gaps = t["time"].diff().dt.total_seconds().to_numpy()[1:]
    new_session = (t["session"].diff().to_numpy()[1:] != 0)
    assert (gaps[new_session] > 60).all()
    assert (gaps[~new_session] < 60).all() and (gaps[~new_session] > 0).all()
    first = t.groupby("session").head(1)
    assert first["is_primary"].all()
    assert t["is_primary"].sum() == t["session"].nunique()
    assert (t.groupby("session").size() <= 1 + synthetic.SynthConfig().secondaries[1]).all()


def test_homography_is_rotation_about_the_camera_centre(truth, scene):
    """Independent of the generator's code path: map pixels through 3-D rays with the stored rotation."""
    K = scene.K
    for _, row in truth.iterrows():
        R = cv2.Rodrigues(np.array([row["rx"], row["ry"], row["rz"]]))[0]
        H = synthetic.truth_homography(row)
        pts = np.array([[0, 0], [319, 0], [0, 239], [319, 239], [160.5, 120.25]])
        rays = np.linalg.inv(K) @ np.c_[pts, np.ones(len(pts))].T       # camera rays of the photo pixels
        ref = K @ (R.T @ rays)                                              # the same rays in the reference camera
        expect = (scene.H_ref @ ref)[:2] / (scene.H_ref @ ref)[2]
        got = apply_homography(H, pts)
        assert np.allclose(got, expect.T, atol=1e-6)
        W, Hc = scene.canvas_size
        assert (got[:, 0] >= 0).all() and (got[:, 0] <= W - 1).all()
        assert (got[:, 1] >= 0).all() and (got[:, 1] <= Hc - 1).all()
    # primaries stay close to the reference view; secondaries turn 10-30 degrees away from their primary
    for _, grp in truth.groupby("session"):
        rots = [cv2.Rodrigues(np.array([r.rx, r.ry, r.rz]))[0] for r in grp.itertuples()]
        assert np.degrees(np.linalg.norm(cv2.Rodrigues(rots[0])[0])) < 15
        for R in rots[1:]:
            rel = np.degrees(np.linalg.norm(cv2.Rodrigues(R @ rots[0].T)[0]))
            assert 7 < rel < 33


def _agreement(a, b, valid):
    la, lb = np.log(a[valid].ravel() + 1e-3), np.log(b[valid].ravel() + 1e-3)
    return float(np.corrcoef(la, lb)[0, 1]), float(np.median(np.abs(a[valid] / (b[valid] + 1e-6) - 1)))


def test_photos_land_on_the_canvas_render(small, truth, scene):
    """Warping the canvas render at a photo's labels by its truth homography reproduces the photo."""
    day = truth[~truth["night"]]
    assert len(day) >= 4
    checked = 0
    for _, row in day.iloc[:: max(1, len(day) // 6)].iterrows():
        rgb = read_rgb(small, row["image"])
        photo = synthetic.linear_photo(rgb, row, scene)
        clean = synthetic.clean_view(scene, row)
        valid = (rgb > 12).all(axis=2) & (rgb < 245).all(axis=2)
        valid = cv2.erode(valid.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
        assert valid.mean() > 0.5
        corr, rel = _agreement(photo, clean, valid)
        assert corr > 0.95 and rel < 0.12, (row["image"], corr, rel)
        # the check can fail: a homography off by 3 pixels agrees much less
        shifted = dict(row)
        shifted["h2"] += 3.0
        corr_bad, _ = _agreement(photo, synthetic.clean_view(scene, shifted), valid)
        assert corr_bad < corr - 0.03
        checked += 1
    assert checked >= 3


def test_render_contract(scene, truth):
    row = truth.iloc[0]
    out = scene.render(row["time"], row["sun_azimuth"], row["sun_altitude"], row["cloud_cover"])
    W, H = scene.canvas_size
    assert out["image"].shape == (H, W, 3) and out["reflectance"].shape == (H, W, 3)
    assert out["shading"].shape == (H, W, 1)
    assert all(v.dtype == np.float32 for v in out.values())
    assert np.allclose(out["image"], out["reflectance"] * out["shading"])
    assert (out["reflectance"] >= 0).all() and (out["reflectance"] <= 1).all() and (out["shading"] >= 0).all()
    again = scene.render(row["time"], row["sun_azimuth"], row["sun_altitude"], row["cloud_cover"])
    assert np.array_equal(again["image"], out["image"])
    assert scene.H_ref.shape == (3, 3) and scene.K.shape == (3, 3)
    # the primary of the first session sees (up to hand jitter) the reference window of the canvas
    rows, cols = scene.reference_window
    assert out["image"][rows, cols].shape == (scene.config.height, scene.config.width, 3)
    centre = apply_homography(synthetic.truth_homography(row), np.array([[159.5, 119.5]]))[0]
    assert abs(centre[0] - (cols.start + 159.5)) < 40 and abs(centre[1] - (rows.start + 119.5)) < 40


def _sun(scene, local):
    import pvlib

    t = pd.Timestamp(local, tz=scene.config.tz)
    sp = pvlib.solarposition.get_solarposition(pd.DatetimeIndex([t]), scene.config.lat, scene.config.lon)
    return t, float(sp["azimuth"].iloc[0]), float(sp["apparent_elevation"].iloc[0])


def test_shadows_move_between_morning_and_evening(scene_no_cars):
    # the view looks south-south-west: morning sun lights the facades from behind the camera, evening sun
    # stands behind the buildings and their shadows fall across the pavement (parked cars, which shadow the
    # pavement in the morning, are left out)
    scene = scene_no_cars
    t_am, az_am, alt_am = _sun(scene, "2025-06-21 08:00")
    t_pm, az_pm, alt_pm = _sun(scene, "2025-06-21 19:30")
    am = scene.render(t_am, az_am, alt_am, 0.0)["shading"][..., 0]
    pm = scene.render(t_pm, az_pm, alt_pm, 0.0)["shading"][..., 0]
    y = scene.y_ground
    band = slice(y + 2, y + int(0.05 * scene.config.height))
    open_ground = slice(y + int(0.4 * scene.config.height), y + int(0.45 * scene.config.height))

    def shadowed(sh):  # pavement pixels much darker than open ground under the same sky
        return float((sh[band] < 0.6 * np.median(sh[open_ground])).mean())

    assert shadowed(pm) > shadowed(am) + 0.3
    # clouds soften shadows: the evening pavement contrast drops under overcast sky
    pm_cloudy = scene.render(t_pm, az_pm, alt_pm, 90.0)["shading"][..., 0]
    assert shadowed(pm_cloudy) < shadowed(pm)


def test_night_images_are_dark(small, truth):
    lum = np.array([read_rgb(small, n).mean() for n in truth["image"]])
    night = truth["night"].to_numpy()
    assert night.any() and (~night).any()
    assert lum[night].mean() < 0.5 * lum[~night].mean()
    assert (truth.loc[night, "sun_altitude"] < -6).all()


def test_snow_season_and_construction(scene, truth):
    assert truth["snow"].any(), "snow_prob=1 gives snow on winter days"
    winter_snow = pd.Timestamp(scene.snow_days[0] + " 12:00", tz=scene.config.tz)
    snowy = scene.render(winter_snow, 180, 20, 50.0)["reflectance"]
    dry = scene.render(winter_snow + pd.Timedelta(days=300), 180, 20, 50.0)["reflectance"]
    ground = slice(scene.y_ground + 10, None)
    assert snowy[ground].mean() > dry[ground].mean() + 0.2
    floors = [scene.floors_built(truth["time"].min() + pd.Timedelta(days=d)) for d in range(0, 300, 20)]
    assert floors == sorted(floors) and floors[0] == 0 and floors[-1] == 8
    summer = synthetic.season_colour(190.0)
    autumn = synthetic.season_colour(290.0)
    assert summer[1] > summer[0] and autumn[0] > autumn[1]


def test_weather_file_parses(small, truth):
    df = pd.read_csv(small / "weather_hourly.csv.gz")
    assert list(df.columns) == ["year", "month", "day", "hour", "temp", "dwpt", "rhum", "prcp", "snow", "wdir",
                                "wspd", "wpgt", "pres", "tsun", "cldc", "coco"]
    t = pd.to_datetime(df[["year", "month", "day", "hour"]], utc=True)
    assert (t.diff().dropna() == pd.Timedelta(hours=1)).all()
    assert t.min() <= truth["time"].min() and t.max() >= truth["time"].max()
    assert df["cldc"].between(0, 8).all() and df["rhum"].between(0, 100).all()
    with gzip.open(small / "weather_hourly.csv.gz", "rt") as f:
        assert f.readline().startswith("year,month,day,hour")
    # the truth's cloud cover is what the labels step reads from this file for the session's mean time
    labels = pytest.importorskip("ptl_core.labels")
    hourly = labels.read_hourly_csv(small / "weather_hourly.csv.gz")
    per_session = truth.groupby("session").agg(time=("time", "mean"), cloud=("cloud_cover", "first"))
    got = labels.interpolate_cloud(hourly, per_session["time"])
    assert np.allclose(got, per_session["cloud"].to_numpy(), atol=1e-6)


def test_folder_rules(small, tmp_path):
    foreign = tmp_path / "foreign"
    foreign.mkdir()
    (foreign / "notes.txt").write_text("mine")
    with pytest.raises(FileExistsError, match="not empty"):
        synthetic.generate(foreign, **SMALL)
    assert (foreign / "notes.txt").read_text() == "mine"
    with pytest.raises(FileExistsError, match="other options"):
        synthetic.generate(small, **{**SMALL, "n_sessions": 5})
    before = (small / "truth.parquet").stat().st_mtime_ns
    assert synthetic.generate(small, **SMALL) == small  # same options: reused, not rewritten
    assert (small / "truth.parquet").stat().st_mtime_ns == before
    with pytest.raises(ValueError, match="n_sessions"):
        synthetic.SynthConfig(n_sessions=0)
    with pytest.raises(ValueError, match="unknown synthetic preset"):
        synthetic.generate(tmp_path / "x", "nope")


def test_a_finished_set_of_an_older_generator_is_reused_and_a_newer_one_refused(tmp_path):
    import json

    out = synthetic.generate(tmp_path / "old", n_sessions=2, width=160, height=120, seed=1)
    meta = json.loads((out / "scene.json").read_text())
    for version, reused in ((synthetic.GENERATOR_VERSION - 1, True), (synthetic.GENERATOR_VERSION + 1, False)):
        (out / "scene.json").write_text(json.dumps({**meta, "version": version}))
        before = (out / "truth.parquet").stat().st_mtime_ns
        if reused:  # its photos and truth agree with each other: kept as they are
            synthetic.generate(out, n_sessions=2, width=160, height=120, seed=1)
            assert (out / "truth.parquet").stat().st_mtime_ns == before
        else:
            with pytest.raises(FileExistsError, match="generator version"):
                synthetic.generate(out, n_sessions=2, width=160, height=120, seed=1)
    with pytest.raises(ValueError, match="workers"):
        synthetic.generate(tmp_path / "w", n_sessions=2, workers=0)


def test_overwrite_replaces_only_its_own_files(tmp_path):
    out = synthetic.generate(tmp_path / "d", n_sessions=2, width=160, height=120, seed=1)
    (out / "mine.txt").write_text("keep")
    synthetic.generate(out, n_sessions=3, width=160, height=120, seed=1, overwrite=True)
    truth = synthetic.load_truth(out)
    assert sorted(p.name for p in (out / "images").iterdir()) == sorted(truth["image"])
    assert truth["session"].nunique() == 3 and (out / "mine.txt").read_text() == "keep"


def test_lens_distortion_k1(tmp_path):
    out = synthetic.generate(tmp_path / "k1", n_sessions=2, width=240, height=180, seed=2, k1=-0.12,
                             night_fraction=0.0, noise=0.0)
    scene = synthetic.load_scene(out)
    assert scene.k1 == -0.12
    truth = synthetic.load_truth(out)
    row = truth.iloc[0]
    rgb = read_rgb(out, row["image"])
    photo = synthetic.linear_photo(rgb, row, scene)
    valid = (rgb > 12).all(axis=2) & (rgb < 245).all(axis=2)
    corr, _ = _agreement(photo, synthetic.clean_view(scene, row), valid)
    # ignoring the distortion (a plain homography warp) fits far worse towards the corners
    plain = cv2.warpPerspective(scene.render(row["time"], row["sun_azimuth"], row["sun_altitude"],
                                             row["cloud_cover"])["image"], synthetic.truth_homography(row),
                                (240, 180), flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP)
    corr_plain, _ = _agreement(photo, plain, valid)
    assert corr > 0.95 and corr_plain < corr - 0.05
    pts = np.array([[3.0, 7.0], [200.0, 150.0]])
    back = camera.distort_points(camera.undistort_points(pts, scene.K, scene.k1), scene.K, scene.k1)
    assert np.allclose(back, pts, atol=1e-6)


def test_cli(tmp_path, capsys):
    from ptl_core.cli import main

    rc = main(["synth", str(tmp_path / "c"), "--sessions", "3", "--size", "160x120", "--seed", "5", "--quiet",
               "--workers", "2"])
    assert rc == 0
    out = capsys.readouterr().out
    assert "photos in 3 sessions" in out and " s" in out
    assert synthetic.load_scene(tmp_path / "c").config.width == 160
    with pytest.raises(SystemExit):
        main(["synth", str(tmp_path / "c"), "--size", "12x"])
    assert "640x480" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["synth", str(tmp_path / "c"), "--workers", "0"])
    assert "argument --workers" in capsys.readouterr().err


def test_presets():
    mini = synthetic.preset("mini")
    shots = synthetic.plan(mini)[0]
    assert len(shots) == 70 and shots["is_primary"].all()
    assert shots["time"].dt.tz_convert(mini.tz).dt.date.nunique() == 1
    gaps = shots["time"].diff().dt.total_seconds().dropna()
    assert gaps.between(7 * 60, 13 * 60).all()
    hard = synthetic.preset("hard")
    assert hard.night_fraction > synthetic.preset("demo").night_fraction and hard.construction
    shots, scene, _ = synthetic.plan(synthetic.preset("hard", n_sessions=12, width=160, height=120))
    assert shots["night"].sum() >= 3 and len(scene.snow_days) > 20


def test_parked_cars_come_and_go(scene, scene_no_cars):
    y = scene.y_ground
    band = slice(y + int(0.045 * scene.config.height), y + int(0.125 * scene.config.height))
    t0 = pd.Timestamp("2000-01-01", tz="UTC") + pd.Timedelta(hours=5 * 50000 + 1)  # a parking period's start
    same = [scene.surfaces(t, 20.0)["reflectance"][band] for t in (t0, t0 + pd.Timedelta(hours=2))]
    later = scene.surfaces(t0 + pd.Timedelta(days=2), 20.0)["reflectance"][band]
    assert np.array_equal(same[0], same[1])
    assert np.abs(later - same[0]).max(axis=2).mean() > 0.02
    still = scene_no_cars
    a = still.surfaces(t0, 20.0)["reflectance"][band]
    b = still.surfaces(t0 + pd.Timedelta(days=2), 20.0)["reflectance"][band]
    assert np.array_equal(a, b)


def test_ingest_and_labels_read_back_the_truth(small, truth, tmp_path):
    """The pipeline's own readers recover sessions, times, sun and cloud cover from the files alone."""
    catalog_mod = pytest.importorskip("ptl_core.catalog")
    labels_mod = pytest.importorskip("ptl_core.labels")
    catalog_mod.ingest(small / "images", tmp_path / "proj", catalog_mod.IngestOptions(), progress=False)
    from ptl_core.project import Project

    cat = Project(tmp_path / "proj").read("catalog")
    m = cat.merge(truth, on="image", suffixes=("", "_truth"))
    assert len(m) == len(truth)
    assert (m["session"] == m["session_truth"]).all() and (m["is_primary"] == m["is_primary_truth"]).all()
    assert (m["time"] == m["time_truth"]).all() and (m["utc_offset"] == m["utc_offset_truth"]).all()
    opts = labels_mod.LabelOptions(weather=labels_mod.WeatherOptions(weather_file=small / "weather_hourly.csv.gz"))
    labels, _ = labels_mod.compute_labels(cat, tmp_path / "weather", opts)
    lab = labels.merge(cat[["image_id", "image"]], on="image_id").merge(truth, on="image", suffixes=("", "_t"))
    assert np.allclose(lab["sun_altitude"], lab["sun_altitude_t"], atol=0.01)
    assert np.allclose(lab["sun_azimuth"], lab["sun_azimuth_t"], atol=0.01)
    assert np.allclose(lab["cloud_cover"], lab["cloud_cover_t"], atol=1e-6)


def test_interrupted_run_is_redone_and_bad_files_are_named(tmp_path):
    import json

    out = synthetic.generate(tmp_path / "i", n_sessions=2, width=160, height=120, seed=6)
    meta = json.loads((out / "scene.json").read_text())
    meta["complete"] = False  # what an interrupted run leaves behind
    (out / "scene.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="incomplete"):
        synthetic.load_scene(out)
    synthetic.generate(out, n_sessions=2, width=160, height=120, seed=6)  # redone without --overwrite
    assert synthetic.load_scene(out).canvas_size[0] > 160
    (out / "scene.json").write_text("{not json")
    with pytest.raises(ValueError, match="scene.json.*corrupt"):
        synthetic.load_scene(out)
    with pytest.raises(FileNotFoundError, match="scene.json"):
        synthetic.load_scene(tmp_path / "nothing")
    with pytest.raises(Exception, match="truth.parquet"):
        synthetic.load_truth(tmp_path / "nothing")
