"""The whole pipeline over a messy, real-looking photo folder: every valid photo counts, every bad file is named.

The folder (tests/fixtures/messy_folder.py) holds, at once: names with spaces, a name that is not UTF-8, a
sub-folder, a phone photo with GPS but no UTC offset, a photo without EXIF, a 12000 x 9000 photo, a truncated
and a corrupt JPEG, an empty file, a duplicate and a text file. ``ptl run`` goes through ingest, labels,
register, stitch, the time-lapse and a few steps of time splatting.
"""

from __future__ import annotations

import imageio_ffmpeg
import pandas as pd

from ptl_core.cli import main
from ptl_core.filters import sample_table, select
from ptl_core.project import Project
from ptl_core.user_labels import edit_user_labels

from .fixtures.messy_folder import build_messy_folder


def test_the_whole_pipeline_over_a_messy_folder(tiny_synth, tmp_path, capsys):
    messy = build_messy_folder(tiny_synth, tmp_path / "My Photos")
    root = tmp_path / "balcony project"
    rc = main(["run", str(messy.root), str(root), "--weather-file", str(tiny_synth / "weather_hourly.csv.gz"),
               "--max-image-size", "320", "--splat-iterations", "5", "--quiet"])
    out = capsys.readouterr().out
    assert rc == 0, out
    project = Project(root)
    valid = messy.valid.set_index("image")

    # ingest: exactly the valid photos; each bad file named with its reason
    cat = project.read("catalog").set_index("image")
    assert sorted(cat.index) == sorted(valid.index)
    for name, word in messy.bad.items():
        assert any(line.strip().startswith(f"skipped: {name}: ") and word in line for line in out.splitlines()), \
            (name, word)
    assert ".DS_Store" not in out
    # the right times: the time zone from GPS where the offset is missing, the file's time where EXIF is
    kinds = valid["kind"]
    gps = kinds[kinds == "gps-no-offset"].index[0]
    assert cat.loc[gps, "time_source"] == "exif+gps-tz" and cat.loc[gps, "time"] == valid.loc[gps, "time"]
    scan = kinds[kinds == "no-exif"].index[0]
    assert cat.loc[scan, "time_source"] == "mtime"
    assert abs(cat.loc[scan, "time"] - valid.loc[scan, "time"]) < pd.Timedelta(seconds=1)
    big = kinds[kinds == "big"].index[0]
    assert (cat.loc[big, "width"], cat.loc[big, "height"]) == (12000, 9000)
    # the sessions are the synthetic ones (wrong times would split or merge them)
    assert cat.groupby("session").size().tolist() == valid.groupby("session").size().tolist()

    # labels: sun and cloud cover for every photo
    labels = project.read("labels")
    assert labels["sun_altitude"].notna().all() and labels["cloud_cover"].notna().all()

    # register: every valid photo, whatever its name or size
    reg = project.read("registration").set_index("image")
    assert reg.loc[valid.index, "registered"].all(), reg["note"].to_dict()
    assert "not connected" not in out

    # stitch and the time-lapse: one panorama and one frame per session
    panos = project.read("panoramas")
    n_sessions = valid["session"].nunique()
    assert len(panos) == n_sessions and all((root / f).exists() for f in panos["file"])
    frames, _ = imageio_ffmpeg.count_frames_and_secs(str(root / "timelapse.mp4"))
    assert frames == n_sessions

    # time splatting: a model
    assert (project.splat_dir / "model.pt").stat().st_size > 0

    # the user's names stay theirs everywhere: tag the photo whose name is not UTF-8 and filter on it
    odd = kinds[kinds == "non-utf8"].index[0] if (kinds == "non-utf8").any() else kinds.index[2]
    edit_user_labels(project, [int(cat.loc[odd, "image_id"])], add=["mine"])
    assert select(sample_table(project), "tag_mine")["image"].tolist() == [odd]
