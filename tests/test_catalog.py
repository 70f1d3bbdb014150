"""Ingest: EXIF on real photos, file-name times, HEIC, sessions, bad input, re-ingest."""

from __future__ import annotations

import os
import shutil
from datetime import datetime
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from PIL import Image

from ptl_core.catalog import (
    IngestOptions,
    assign_sessions,
    ingest,
    parse_utc_offset,
    read_metadata,
    time_from_filename,
)
from ptl_core.cli import main as cli_main
from ptl_core.images import read_image
from ptl_core.project import Project, ProjectError


def _jpeg(path: Path, when: datetime | None = None, offset: str | None = None, gps=None, seed=0,
          size=(64, 48), orientation: int | None = None) -> Path:
    rng = np.random.default_rng(seed)
    im = Image.fromarray(rng.integers(0, 255, (size[1], size[0], 3), dtype=np.uint8))
    exif = Image.Exif()
    if orientation:
        exif[274] = orientation
    ifd = exif.get_ifd(0x8769)
    if when is not None:
        ifd[36867] = when.strftime("%Y:%m:%d %H:%M:%S")
    if offset is not None:
        ifd[36881] = offset
    if gps is not None:
        lat, lon = gps
        g = exif.get_ifd(0x8825)
        g[1] = "N" if lat >= 0 else "S"
        g[2] = (abs(int(lat)), int(abs(lat) * 60) % 60, round((abs(lat) * 3600) % 60, 4))
        g[3] = "E" if lon >= 0 else "W"
        g[4] = (abs(int(lon)), int(abs(lon) * 60) % 60, round((abs(lon) * 3600) % 60, 4))
    path.parent.mkdir(parents=True, exist_ok=True)
    im.save(path, exif=exif, quality=90)
    return path


# -- pure parsing ------------------------------------------------------------------------------------------

def test_parse_utc_offset():
    assert parse_utc_offset("+01:00") == 60
    assert parse_utc_offset("-05:30") == -330
    assert parse_utc_offset("+0200") == 120
    assert parse_utc_offset("Z") == 0
    assert np.isnan(parse_utc_offset(None)) and np.isnan(parse_utc_offset("garbage"))


@pytest.mark.parametrize("name,expected", [
    ("2024-11-20T14:45:52.jpeg", datetime(2024, 11, 20, 14, 45, 52)),
    ("20240501T120000.png", datetime(2024, 5, 1, 12, 0, 0)),
    ("IMG_20230712_071501.jpg", datetime(2023, 7, 12, 7, 15, 1)),
    ("PXL_20220101_235959123.jpg", datetime(2022, 1, 1, 23, 59, 59)),
    ("holiday.jpg", None),
])
def test_time_from_filename(name, expected):
    assert time_from_filename(name) == expected


def test_assign_sessions_gaps_and_layout():
    t0 = pd.Timestamp("2024-01-01 08:00", tz="UTC")
    secs = [0, 5, 12, 3600, 3610, 86400 * 3, 86400 * 3 + 50, 86400 * 3 + 200]
    times = pd.Series([t0 + pd.Timedelta(seconds=s) for s in secs])
    shuffled = times.sample(frac=1, random_state=1)
    session, primary = assign_sessions(shuffled, gap_s=60)
    back = pd.DataFrame({"s": session, "p": primary}, index=shuffled.index).sort_index()
    assert back["s"].tolist() == [0, 0, 0, 1, 1, 2, 2, 3]
    assert back["p"].tolist() == [True, False, False, True, False, True, False, True]
    # a capture-app layout marks the primary, even when it is not the first shot
    roles = pd.Series([False, True, False, None, None, None, None, None])
    session, primary = assign_sessions(times, gap_s=60, roles=roles)
    assert primary.tolist()[:3] == [False, True, False]


# -- real photos -------------------------------------------------------------------------------------------

def test_exif_samples_gps_and_time(shared_data, tmp_path):
    rep = ingest(shared_data / "exif_samples" / "gps", tmp_path / "p")
    cat = rep.catalog.set_index("image")
    row = cat.loc["DSCN0010.jpg"]
    # values read independently with exiftool: 43°28'2.81"N 11°53'6.46"E, 2008:10:22 16:28:39
    assert row["lat"] == pytest.approx(43 + 28 / 60 + 2.81 / 3600, abs=1e-4)
    assert row["lon"] == pytest.approx(11 + 53 / 60 + 6.46 / 3600, abs=1e-4)
    # no OffsetTimeOriginal: the zone at the GPS position (Tuscany: Europe/Rome, CEST on 22 Oct 2008) gives it
    assert row["time"] == pd.Timestamp("2008-10-22 14:28:39", tz="UTC")
    assert row["time_source"] == "exif+gps-tz" and row["utc_offset"] == 120
    assert row["camera"] == "NIKON COOLPIX P6000"
    assert row["focal_mm"] == pytest.approx(24.0)
    assert len(cat) == 9 and rep.skipped and all("not an image file" in s.reason for s in rep.skipped)


def test_exif_samples_tz_option(shared_data, tmp_path):
    rep = ingest(shared_data / "exif_samples" / "gps", tmp_path / "p", IngestOptions(tz="Europe/Rome"))
    row = rep.catalog.set_index("image").loc["DSCN0010.jpg"]
    # 22 Oct 2008 Rome is CEST (UTC+2)
    assert row["utc_offset"] == 120
    assert row["time"] == pd.Timestamp("2008-10-22 14:28:39", tz="UTC")
    assert row["time_source"] == "exif+tz"


def test_iphone_gps_altitude_subseconds(shared_data):
    meta = read_metadata(shared_data / "exif_samples" / "hdr_pairs" / "iphone_hdr_YES.jpg")
    assert meta["lat"] == pytest.approx(40.44697, abs=1e-3) and meta["lon"] == pytest.approx(-3.72475, abs=1e-3)
    assert meta["alt"] == pytest.approx(639.6, abs=0.5)
    assert meta["time"].microsecond > 0  # SubSecTimeOriginal kept
    assert meta["camera"] == "Apple iPhone 6"


def test_orientation_applied(shared_data):
    folder = shared_data / "exif_samples" / "orientation"
    def small(a):  # 10x10 block means: JPEG re-compression noise averages out, the picture stays
        h, w = a.shape[0] // 10 * 10, a.shape[1] // 10 * 10
        b = a[:h, :w].astype(float).reshape(h // 10, 10, w // 10, 10, 3).mean(axis=(1, 3))
        return b / b.mean()  # the sample files differ in brightness

    ref = small(read_image(folder / "landscape_1.jpg"))
    for k in range(1, 9):
        meta = read_metadata(folder / f"landscape_{k}.jpg")
        assert meta["orientation"] == k
        pix = read_image(folder / f"landscape_{k}.jpg")
        assert (meta["height"], meta["width"]) == pix.shape[:2]
        img = small(pix)
        # every orientation shows the same upright picture, far closer than a mirrored one
        err = np.abs(img - ref).mean()
        assert err < 0.1 and err < 0.4 * np.abs(img - ref[:, ::-1]).mean(), k
    for k in range(1, 9):
        meta = read_metadata(folder / f"portrait_{k}.jpg")
        assert meta["height"] > meta["width"]


def test_openpano_times_and_sessions(shared_data, tmp_path):
    rep = ingest(shared_data / "openpano" / "flower", tmp_path / "p")
    cat = rep.catalog
    assert len(cat) == 4 and cat["time_source"].eq("exif-naive").all()
    assert (cat["time"].diff().dropna() < pd.Timedelta(seconds=60)).all()
    assert cat["session"].nunique() == 1 and cat["is_primary"].sum() == 1
    assert cat["focal_mm"].notna().all() and cat["camera"].str.contains("D7000").all()


# -- synthetic files ---------------------------------------------------------------------------------------

def test_offset_and_sessions_exact(tmp_path):
    photos = tmp_path / "photos"
    t0 = datetime(2024, 6, 1, 7, 58, 0)
    truth = []
    for s in range(5):
        for k in range(3):
            when = t0 + pd.Timedelta(days=s, hours=s % 2 * 10, seconds=7 * k)
            _jpeg(photos / f"shot_{s}_{k}.jpg", when, "+02:00", gps=(46.5, 6.6), seed=10 * s + k)
            truth.append((f"shot_{s}_{k}.jpg", s, k == 0, pd.Timestamp(when, tz="Europe/Zurich")))
    rep = ingest(photos, tmp_path / "proj")
    cat = rep.catalog.set_index("image")
    for name, s, prim, when in truth:
        assert cat.loc[name, "session"] == s
        assert cat.loc[name, "is_primary"] == prim
        assert cat.loc[name, "time"] == when.tz_convert("UTC")
        assert cat.loc[name, "utc_offset"] == 120
    assert not rep.skipped
    # nothing written inside the image folder
    assert sorted(p.name for p in photos.iterdir()) == sorted(t[0] for t in truth)


def test_filename_times_with_tz(tmp_path):
    photos = tmp_path / "photos"
    for i, name in enumerate(["2024-11-20T14:45:52.jpeg", "20240501T120000.png", "IMG_20240501_120030.jpg"]):
        im = Image.fromarray(np.full((8, 8, 3), 100 + 20 * i, np.uint8))
        photos.mkdir(exist_ok=True)
        im.save(photos / name)
    rep = ingest(photos, tmp_path / "p", IngestOptions(tz="Europe/Paris"))
    cat = rep.catalog.set_index("image")
    assert cat["time_source"].eq("filename").all()
    assert cat.loc["2024-11-20T14:45:52.jpeg", "time"] == pd.Timestamp("2024-11-20 13:45:52", tz="UTC")
    assert cat.loc["20240501T120000.png", "utc_offset"] == 120
    assert cat.loc["20240501T120000.png", "session"] == cat.loc["IMG_20240501_120030.jpg", "session"]


def test_heic_input(tmp_path):
    pillow_heif = pytest.importorskip("pillow_heif")
    photos = tmp_path / "photos"
    photos.mkdir()
    yy, xx = np.mgrid[0:40, 0:60]
    arr = np.stack([xx * 4, yy * 6, 255 - xx * 4], -1).astype(np.uint8)  # smooth: survives lossy HEVC
    im = Image.fromarray(arr)
    exif = Image.Exif()
    exif.get_ifd(0x8769)[36867] = "2024:03:05 10:00:00"
    exif.get_ifd(0x8769)[36881] = "-05:00"
    pillow_heif.register_heif_opener()
    im.save(photos / "IMG_0001.HEIC", format="HEIF", exif=exif.tobytes(), quality=95)
    rep = ingest(photos, tmp_path / "p")
    row = rep.catalog.iloc[0]
    assert row["format"] == "HEIF" and (row["width"], row["height"]) == (60, 40)
    assert row["time"] == pd.Timestamp("2024-03-05 15:00:00", tz="UTC") and row["utc_offset"] == -300
    pix = read_image(photos / "IMG_0001.HEIC")
    assert pix.shape == (40, 60, 3) and np.abs(pix.astype(float) - arr).mean() < 8


def test_bad_inputs_are_named_and_rest_ingested(tmp_path, capsys):
    photos = tmp_path / "photos"
    good = _jpeg(photos / "good.jpg", datetime(2024, 1, 1, 12), "+00:00")
    _jpeg(photos / "good2.jpg", datetime(2024, 1, 2, 12), "+00:00", seed=3)
    shutil.copy(good, photos / "copy_of_good.jpg")
    data = good.read_bytes()
    (photos / "truncated.jpg").write_bytes(data[: len(data) // 3])
    (photos / "empty.jpg").write_bytes(b"")
    (photos / "notes.txt").write_text("hello")
    (photos / "fake.jpg").write_text("this is not a jpeg")
    Image.fromarray(np.zeros((8, 8, 3), np.uint8)).save(photos / "undated.png")
    code = cli_main(["ingest", str(photos), str(tmp_path / "p"), "--no-mtime", "--quiet"])
    out = capsys.readouterr().out
    assert code == 3
    cat = Project(tmp_path / "p").read("catalog")
    # of two identical files the first in name order is kept, the other named as its duplicate
    assert sorted(cat["image"]) == ["copy_of_good.jpg", "good2.jpg"]
    reasons = {line.split(": ")[1]: line for line in out.splitlines() if line.startswith("skipped:")}
    assert "duplicate of copy_of_good.jpg (same bytes)" in reasons["good.jpg"]
    assert "truncated" in reasons["truncated.jpg"]
    assert "empty file" in reasons["empty.jpg"]
    assert "not an image file" in reasons["notes.txt"]
    assert "not an image or corrupt" in reasons["fake.jpg"]
    assert "no capture time" in reasons["undated.png"]
    # without --no-mtime the undated file comes in, flagged
    rep = ingest(photos, tmp_path / "p2")
    assert rep.catalog.set_index("image").loc["undated.png", "time_source"] == "mtime"


def test_reingest_keeps_ids_and_adds_new(tmp_path):
    photos = tmp_path / "photos"
    for d in range(4):
        _jpeg(photos / f"a{d}.jpg", datetime(2024, 1, 10 + d, 12), "+01:00", seed=d)
    first = ingest(photos, tmp_path / "p").catalog.set_index("image")["image_id"].to_dict()
    # new photos both later and earlier in time than the known ones
    _jpeg(photos / "later.jpg", datetime(2024, 2, 1, 12), "+01:00", seed=20)
    _jpeg(photos / "earlier.jpg", datetime(2023, 12, 1, 12), "+01:00", seed=21)
    rep = ingest(photos, tmp_path / "p")
    second = rep.catalog.set_index("image")
    assert rep.added == 2 and rep.kept == 4
    for name, iid in first.items():
        assert second.loc[name, "image_id"] == iid
    assert set(second.loc[["later.jpg", "earlier.jpg"], "image_id"]) == {4, 5}
    assert second.loc["earlier.jpg", "session"] == 0  # sessions follow time
    # a deleted photo stays in the catalog and is reported
    (photos / "a0.jpg").unlink()
    rep = ingest(photos, tmp_path / "p")
    assert "a0.jpg" in rep.missing and len(rep.catalog) == 6


def test_project_refuses_inside_images_and_other_folder(tmp_path):
    photos = tmp_path / "photos"
    _jpeg(photos / "a.jpg", datetime(2024, 1, 1), "+00:00")
    with pytest.raises(ProjectError, match="inside the image folder"):
        ingest(photos, photos / "proj")
    other = tmp_path / "other"
    _jpeg(other / "b.jpg", datetime(2024, 1, 1), "+00:00")
    ingest(photos, tmp_path / "p")
    with pytest.raises(ProjectError, match="already a project"):
        ingest(other, tmp_path / "p")


def test_corrupt_catalog_is_reported_not_overwritten(tmp_path):
    photos = tmp_path / "photos"
    _jpeg(photos / "a.jpg", datetime(2024, 1, 1), "+00:00")
    ingest(photos, tmp_path / "p")
    cat_path = tmp_path / "p" / "catalog.parquet"
    cat_path.write_bytes(b"garbage")
    with pytest.raises(ProjectError, match="catalog.parquet: cannot read"):
        ingest(photos, tmp_path / "p")
    assert cat_path.read_bytes() == b"garbage"


def test_cli_help_lists_steps(capsys):
    with pytest.raises(SystemExit):
        cli_main(["--help"])
    out = capsys.readouterr().out
    for step in ("ingest", "labels"):
        assert step in out


def test_cli_error_is_one_line(tmp_path, capsys):
    code = cli_main(["ingest", str(tmp_path / "nope"), str(tmp_path / "p")])
    err = capsys.readouterr().err.strip()
    assert code == 1 and len(err.splitlines()) == 1 and "image folder not found" in err


def test_synthetic_sessions_and_primaries_exact(tmp_path):
    from ptl_core import synthetic

    out = synthetic.generate(tmp_path / "synth", "demo", n_sessions=6, width=160, height=120, seed=5)
    truth = synthetic.load_truth(out)
    rep = ingest(out / "images", tmp_path / "p")
    assert not rep.skipped and rep.catalog["time_source"].eq("exif").all()
    merged = rep.catalog.merge(truth, on="image", suffixes=("", "_true"))
    assert len(merged) == len(truth)
    # the same partition (numbering may differ) and the same primaries
    assert (merged.groupby("session")["session_true"].nunique() == 1).all()
    assert (merged.groupby("session_true")["session"].nunique() == 1).all()
    assert (merged["is_primary"] == merged["is_primary_true"]).all()
    assert (merged["time"] == pd.to_datetime(merged["time_true"], utc=True)).all()


# -- real photo folders ---------------------------------------------------------------------------------------

@pytest.mark.skipif(os.name != "posix", reason="file names are bytes only on POSIX")
def test_a_name_that_is_not_utf8_is_ingested_and_read_back(tmp_path, capsys):
    photos = tmp_path / "photos"
    _jpeg(photos / "plain.jpg", datetime(2024, 1, 1, 12), "+00:00")
    raw = os.path.join(os.fsencode(photos), b"caf\xe9 (2).jpg")
    with open(raw, "wb") as f:
        f.write((photos / "plain.jpg").read_bytes()[:-2] + b"\x00\xff\xd9")  # other bytes: not a duplicate
    assert cli_main(["ingest", str(photos), str(tmp_path / "p"), "--quiet"]) == 0
    cat = Project(tmp_path / "p").read("catalog")
    assert sorted(cat["image"]) == ["caf\\xe9 (2).jpg", "plain.jpg"]
    path = Project(tmp_path / "p").image_path("caf\\xe9 (2).jpg")
    assert os.fsencode(path) == raw and read_image(path).shape == (48, 64, 3)
    assert "catalog: 2 images" in capsys.readouterr().out


def test_empty_folders_are_an_error_with_the_reason(tmp_path, capsys):
    empty = tmp_path / "empty"
    (empty / "sub").mkdir(parents=True)
    assert cli_main(["ingest", str(empty), str(tmp_path / "p"), "--quiet"]) == 1
    assert "no photos found" in capsys.readouterr().err
    (empty / "notes.txt").write_text("x")
    (empty / "broken.jpg").write_bytes(b"\xff\xd8 not a jpeg")
    assert cli_main(["ingest", str(empty), str(tmp_path / "p"), "--quiet"]) == 1
    err = capsys.readouterr().err
    assert "no photo could be ingested; 2 file(s) skipped" in err and "broken.jpg" in err and "notes.txt" in err
    assert not Project(tmp_path / "p").has("catalog")


def test_time_zone_from_gps_when_the_offset_is_missing(tmp_path):
    photos = tmp_path / "photos"
    # New York: EST (-5 h) in January, EDT (-4 h) in July; no OffsetTimeOriginal in either
    _jpeg(photos / "winter.jpg", datetime(2024, 1, 15, 8, 0), None, gps=(40.7128, -74.0060), seed=1)
    _jpeg(photos / "summer.jpg", datetime(2024, 7, 15, 8, 0), None, gps=(40.7128, -74.0060), seed=2)
    _jpeg(photos / "no gps.jpg", datetime(2024, 7, 16, 8, 0), None, seed=3)
    cat = ingest(photos, tmp_path / "p").catalog.set_index("image")
    assert cat.loc["winter.jpg", "utc_offset"] == -300 and cat.loc["summer.jpg", "utc_offset"] == -240
    assert cat.loc["winter.jpg", "time"] == pd.Timestamp("2024-01-15 13:00", tz="UTC")
    assert cat.loc["summer.jpg", "time"] == pd.Timestamp("2024-07-15 12:00", tz="UTC")
    assert set(cat.loc[["winter.jpg", "summer.jpg"], "time_source"]) == {"exif+gps-tz"}
    assert cat.loc["no gps.jpg", "time_source"] == "exif-naive"
    # --tz overrides the zone found from GPS
    cat = ingest(photos, tmp_path / "q", IngestOptions(tz="Europe/Paris")).catalog.set_index("image")
    assert cat.loc["summer.jpg", "time_source"] == "exif+tz" and cat.loc["summer.jpg", "utc_offset"] == 120


def _claims_size(jpeg: bytes, width: int, height: int) -> bytes:
    """A JPEG whose frame header (SOF0) claims another size: enough for a header-only size check."""
    k = jpeg.index(b"\xff\xc0")
    return jpeg[: k + 5] + height.to_bytes(2, "big") + width.to_bytes(2, "big") + jpeg[k + 9:]


def test_phone_photos_up_to_250_megapixels_are_read(tmp_path, capsys):
    photos = tmp_path / "photos"
    photos.mkdir()
    exif = Image.Exif()
    exif.get_ifd(0x8769)[36867] = "2024:05:01 10:00:00"
    exif.get_ifd(0x8769)[36881] = "+02:00"
    # 16384 x 12288 = 201 MP, what a 200 MP phone mode writes (Pillow's default limit refuses it as a "bomb")
    Image.new("RGB", (16384, 12288), (90, 120, 150)).save(photos / "200mp.jpg", quality=40, exif=exif)
    small = _jpeg(tmp_path / "small.jpg", datetime(2024, 5, 1, 10), "+02:00")
    (photos / "fake 300mp.jpg").write_bytes(_claims_size(small.read_bytes(), 20000, 15000))
    assert cli_main(["ingest", str(photos), str(tmp_path / "p"), "--quiet"]) == 3
    out = capsys.readouterr().out
    row = Project(tmp_path / "p").read("catalog").set_index("image").loc["200mp.jpg"]
    assert (row["width"], row["height"]) == (16384, 12288) and row["time_source"] == "exif"
    assert "skipped: fake 300mp.jpg: too large (20000x15000, 300 MP; photos up to 250 MP are read)" in out
    assert read_image(photos / "200mp.jpg", max_size=1024).shape == (768, 1024, 3)
