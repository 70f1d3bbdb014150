"""Time-lapse: Gaussian frame plans, streamed rendering, video/GIF/WebP files read back, filters."""

from __future__ import annotations

import cv2
import numpy as np
import pandas as pd
import pytest
from PIL import Image

from ptl_core import stitch as st
from ptl_core import timelapse as tl
from tests.test_stitch_helpers import make_project, srgb8_to_linear

TINTS = np.array([[1.0, 1.0, 1.0], [0.5, 0.5, 0.5], [1.0, 0.6, 0.3], [0.3, 0.6, 1.0], [0.8, 0.8, 0.8]], np.float32)


@pytest.fixture(scope="module")
def stitched(tmp_path_factory):
    """Five sessions a day apart, each with its own tint, stitched as PNG."""
    root = tmp_path_factory.mktemp("tl")
    sp = make_project(root, n_sessions=5, per_session=2, image_size=(96, 72), tints=TINTS, gains=False)
    st.Stitcher(output=st.OutputOptions(format="png")).run(sp.project, progress=False)
    return sp


# -- the frame plan ---------------------------------------------------------------------------------

def test_gaussian_weights_known_values():
    u = np.arange(6, dtype=float)
    idx, w = tl.gaussian_weights(u, 2.0, sigma=1.0, cutoff=2.0)
    np.testing.assert_array_equal(idx, [0, 1, 2, 3, 4])
    raw = np.exp(-0.5 * np.array([4, 1, 0, 1, 4]))
    np.testing.assert_allclose(w, raw / raw.sum())
    idx0, w0 = tl.gaussian_weights(u, 2.4, sigma=0.0)
    assert idx0.tolist() == [2] and w0.tolist() == [1.0]
    idx_cap, w_cap = tl.gaussian_weights(u, 2.0, sigma=10.0, max_members=3)
    assert sorted(idx_cap.tolist()) == [1, 2, 3] and w_cap.sum() == pytest.approx(1)


def test_plan_frames_per_session_and_even():
    times = pd.to_datetime(["2024-01-01", "2024-01-02", "2024-01-10", "2024-01-11"], utc=True)
    per = tl.plan_frames(times, "session", smooth=0.0)
    assert len(per) == 4 and [m.tolist() for m in per.members] == [[0], [1], [2], [3]]
    even = tl.plan_frames(times, "even", n_frames=11, smooth=0.0)
    assert len(even) == 11
    assert even.times[0] == times[0] and even.times[-1] == times[-1]
    assert even.members[5].tolist() == [1]  # Jan 6 is halfway between Jan 2 and Jan 10: the tie goes earlier
    # smoothing in sessions: the Jan-2 frame blends Jan 1 and Jan 10 equally although they are 1 and 8 days away
    s = tl.plan_frames(times, "session", smooth=1.0)
    i, w = s.members[1], s.weights[1]
    assert i.tolist() == [0, 1, 2, 3]
    assert w[0] == pytest.approx(w[2])
    # smoothing in time: Jan 10 is far from Jan 2 with a 1-day sigma
    t = tl.plan_frames(times, "session", smooth="1D")
    assert t.members[1].tolist() == [0, 1]
    with pytest.raises(tl.TimelapseError, match="neither"):
        tl.plan_frames(times, smooth="wide")
    with pytest.raises(tl.TimelapseError, match="spacing"):
        tl.plan_frames(times, spacing="weekly")


# -- rendering ------------------------------------------------------------------------------------

def test_render_frames_blend_in_linear_light(stitched):
    sp = stitched
    panos = st.panorama_table(sp.project)
    lin, cov = zip(*[(srgb8_to_linear(rgb), a == 255) for rgb, a in
                     (st.read_panorama(sp.project, r) for _, r in panos.iterrows())], strict=True)
    m = np.logical_and.reduce(cov)  # pixels every session covers fully
    assert m.mean() > 0.3
    means = np.stack([x[m].mean(axis=0) for x in lin])
    plan = tl.plan_frames(panos["time"], "session", smooth=1.0)
    size = (int(panos["width"][0]), int(panos["height"][0]))
    frames = list(tl.render_frames(sp.project, panos, plan, size))
    assert len(frames) == 5 and frames[0].shape == (size[1], size[0], 3)
    for k in (1, 2, 3):
        expected = (plan.weights[k][:, None] * means[plan.members[k]]).sum(axis=0)
        got = srgb8_to_linear(frames[k])[m].mean(axis=0)
        np.testing.assert_allclose(got, expected, rtol=0.02, atol=0.002)
    sharp = list(tl.render_frames(sp.project, panos, tl.plan_frames(panos["time"], smooth=0.0), size))
    np.testing.assert_allclose(srgb8_to_linear(sharp[2])[m].mean(axis=0), means[2], rtol=0.01)


def test_one_panorama_frames_by_table_equal_the_general_blend(stitched):
    # unsmoothed frames (one panorama at weight 1) go through an 8-bit table; the same frames through the
    # general linear-light blend (a second member at weight 0 forces it) are identical, on a coloured background,
    # at a smaller size (so edges are partly covered)
    panos = st.panorama_table(stitched.project)
    size = (int(panos["width"][0]) // 3, int(panos["height"][0]) // 3)
    plan = tl.plan_frames(panos["time"], smooth=0.0)
    assert all(len(m) == 1 for m in plan.members)
    general = tl.FramePlan(plan.times, [np.r_[m, (m[0] + 1) % len(panos)] for m in plan.members],
                           [np.r_[w, 0.0] for w in plan.weights])
    options = tl.TimelapseOptions(background=(40, 90, 200))
    fast = list(tl.render_frames(stitched.project, panos, plan, size, options))
    slow = list(tl.render_frames(stitched.project, panos, general, size, options))
    covered = [cv2.resize(st.read_panorama(stitched.project, r)[1], size, interpolation=cv2.INTER_AREA)
               for _, r in panos.iterrows()]
    assert all(((0 < a) & (a < 255)).any() for a in covered)  # partial coverage is part of what is compared
    for a, b in zip(fast, slow, strict=True):
        np.testing.assert_array_equal(a, b)


def test_caption_is_drawn(stitched):
    panos = st.panorama_table(stitched.project)
    plan = tl.plan_frames(panos["time"])
    size = (int(panos["width"][0]), int(panos["height"][0]))
    plain = next(tl.render_frames(stitched.project, panos, plan, size))
    capt = next(tl.render_frames(stitched.project, panos, plan, size, tl.TimelapseOptions(caption="%Y-%m-%d")))
    diff = np.abs(plain.astype(int) - capt.astype(int)).sum(axis=2) > 30
    rows = np.nonzero(diff.any(axis=1))[0]
    assert diff.sum() > 50 and rows.min() > size[1] // 2  # text in the lower half only


# -- files -----------------------------------------------------------------------------------------

@pytest.mark.parametrize("suffix", [".mp4", ".webm"])
def test_video_has_expected_frames_and_size(stitched, tmp_path, suffix):
    import av

    out = tmp_path / f"lapse{suffix}"
    rep = tl.make_timelapse(stitched.project, out, tl.TimelapseOptions(fps=5, width=101, spacing="even",
                                                                       n_frames=9, smooth=0.7,
                                                                       caption="%d %b"), progress=False)
    assert rep.frames == 9 and out.exists()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no temporary file left
    with av.open(str(out)) as c:
        stream = c.streams.video[0]
        frames = [f.to_ndarray(format="rgb24") for f in c.decode(stream)]
        assert stream.codec_context.name in ("h264", "vp9")
    assert len(frames) == 9
    assert frames[0].shape[1] == 100 and frames[0].shape[0] % 2 == 0  # even size for 4:2:0
    # first frame is session 0 (white tint), frame 4 sits near session 2 (orange): red > blue there
    mid = frames[4][frames[4].shape[0] // 3: 2 * frames[4].shape[0] // 3].reshape(-1, 3).mean(axis=0)
    assert mid[0] > mid[2] + 20


def _decoded(path):
    import av

    with av.open(str(path)) as c:
        return [f.to_ndarray(format="rgb24") for f in c.decode(c.streams.video[0])]


@pytest.mark.parametrize("suffix", [".mp4", ".webm"])
def test_a_rerun_encodes_only_the_parts_that_changed(stitched, tmp_path, suffix):
    """One session added at the end: only the last part is encoded again; the joined video matches one encoded
    in one go; an unchanged re-run encodes nothing; a panorama written again re-encodes its part."""
    out = tmp_path / f"parts{suffix}"
    opts = tl.TimelapseOptions(fps=4, width=64, segment_frames=2, caption="%d %b")
    first = tl.make_timelapse(stitched.project, out, opts, where="session < 4", progress=False)
    assert first.frames == 4 and first.encoded == 4
    full = tl.make_timelapse(stitched.project, out, opts, progress=False)
    assert full.frames == 5 and full.encoded == 1 and "1 encoded now, 4 reused" in full.summary()
    # 3 parts of 2, 2 and 1 frames: the first run's last part (frames 2-3) is kept, nothing else of it was
    assert len(list(tl.parts_folder(stitched.project, out).iterdir())) == 3
    got = _decoded(out)
    whole = _decoded(tl.make_timelapse(stitched.project, tmp_path / f"whole{suffix}",
                                       tl.TimelapseOptions(fps=4, width=64, segment_frames=0, caption="%d %b"),
                                       progress=False).path)
    assert len(got) == len(whole) == 5
    # the same frames up to the codec (two lossy encodes of a tiny frame: measured up to 4 levels apart with
    # VP9); sessions' tints differ by 50 levels or more, so a frame out of place or missing shows
    diffs = [np.abs(a.astype(int) - b.astype(int)).mean() for a, b in zip(got, whole, strict=True)]
    assert max(diffs) < 8.0, diffs
    assert tl.make_timelapse(stitched.project, out, opts, progress=False).encoded == 0
    panos = st.panorama_table(stitched.project)
    pano = stitched.project.root / panos["file"].iloc[2]
    pano.write_bytes(pano.read_bytes())  # written again (a re-stitch): new modification time
    assert tl.make_timelapse(stitched.project, out, opts, progress=False).encoded == 2  # frames 2-3


@pytest.mark.parametrize("suffix", [".gif", ".webp"])
def test_animation_has_expected_frames(stitched, tmp_path, suffix):
    out = tmp_path / f"lapse{suffix}"
    rep = tl.make_timelapse(stitched.project, out, tl.TimelapseOptions(fps=4, width=48), progress=False)
    with Image.open(out) as im:
        assert im.n_frames == 5 == rep.frames
        assert im.size == (48, 36)


def test_unknown_format_and_empty_selection(stitched, tmp_path):
    with pytest.raises(tl.TimelapseError, match="unknown time-lapse format"):
        tl.make_timelapse(stitched.project, tmp_path / "x.avi", progress=False)
    with pytest.raises(tl.TimelapseError, match="no panorama matches"):
        tl.make_timelapse(stitched.project, tmp_path / "x.mp4", where="session > 100", progress=False)
    assert not (tmp_path / "x.mp4").exists()


# -- filters ---------------------------------------------------------------------------------------

def test_build_where_windows_wrap():
    assert tl.build_where() is None
    w = tl.build_where("session > 0", hours=(22, 2), days=(100, 200), tags=["Snow day"], exclude_tags=["fog"])
    assert w == ("(session > 0) and (time_of_day >= 22.0 or time_of_day <= 2.0) and "
                 "(100.0 <= day_of_year <= 200.0) and tag_snow_day and not tag_fog")


def test_filters_select_exactly_the_right_sessions(stitched):
    sp = stitched
    cat = sp.project.read("catalog")
    # per image labels, constant within a session: cloud 0/80/10/NaN/20, sun altitude 30/40/-5/20/10,
    # time of day 9/13/15/23/12, day of year 10/100/200/300/350
    per = pd.DataFrame({"session": range(5), "cloud_cover": [0, 80, 10, np.nan, 20],
                        "sun_altitude": [30, 40, -5, 20, 10], "time_of_day": [9.0, 13, 15, 23, 12],
                        "day_of_year": [10.0, 100, 200, 300, 350]})
    labels = cat[["image_id", "session"]].merge(per, on="session")
    sp.project.write("labels", labels)
    ul = pd.DataFrame({"image_id": cat.loc[cat["session"].isin([1, 3]), "image_id"], "tags": "snow",
                       "note": "", "updated": pd.Timestamp.now(tz="UTC")})
    sp.project.write("user_labels", ul)

    def sessions(**kw):
        return tl.select_panoramas(sp.project, tl.build_where(**kw))["session"].tolist()

    assert sessions() == [0, 1, 2, 3, 4]
    assert sessions(sunny=True) == [0, 4]                  # sun up and cloud <= 25 (NaN cloud is not sunny)
    assert sessions(max_cloud=15) == [0, 2]
    assert sessions(sun_altitude=(15, 35)) == [0, 3]
    assert sessions(hours=(22, 10)) == [0, 3]              # wraps midnight
    assert sessions(days=(320, 20)) == [0, 4]              # wraps New Year
    assert sessions(tags=["snow"]) == [1, 3]
    assert sessions(exclude_tags=["snow"], max_cloud=50) == [0, 2, 4]
    assert sessions(where="cloud_cover < 30 and 12 <= time_of_day <= 17") == [2, 4]
    assert sessions(tags=["never_used"]) == []


def test_cli_timelapse(stitched, tmp_path, capsys):
    from ptl_core.cli import main

    out = tmp_path / "cli.gif"
    rc = main(["timelapse", str(stitched.project.root), "--out", str(out), "--fps", "3", "--width", "40",
               "--smooth", "0.5", "--caption", "--where", "session >= 2", "--quiet"])
    assert rc == 0, capsys.readouterr()
    assert "3 frames" in capsys.readouterr().out
    with Image.open(out) as im:
        assert im.n_frames == 3


@pytest.mark.parametrize("segment_frames", [0, 120])
def test_full_disk_while_writing_leaves_nothing_behind(stitched, tmp_path, monkeypatch, segment_frames):
    import errno

    real = tl.write_video

    def failing(frames, path, *a, **kw):
        real(iter([next(frames)]), path, *a, **kw)  # a valid but partial video, then the disk fills up
        assert path.exists() and path.stat().st_size > 0
        raise OSError(errno.ENOSPC, "No space left on device")

    monkeypatch.setattr(tl, "write_video", failing)
    out = tmp_path / "full.mp4"
    # in one go the video itself fills the disk; in parts, the part being encoded (named, in the project)
    where = "full.mp4" if segment_frames == 0 else "timelapse_parts/.*\\.mp4"
    parts = stitched.project.timelapse_parts_dir
    before = sorted(parts.rglob("*")) if parts.exists() else []  # complete parts of earlier tests
    with pytest.raises(OSError, match=f"no space left on device while writing .*{where}"):
        tl.make_timelapse(stitched.project, out, tl.TimelapseOptions(segment_frames=segment_frames),
                          progress=False)
    assert list(tmp_path.iterdir()) == []  # neither the target nor the temporary file
    assert [f for f in parts.rglob("*") if f not in before and f.is_file()] == []  # no half-written part


def test_parts_are_joined_from_a_folder_with_a_quote_in_its_name(tmp_path):
    folder = tmp_path / "it's here"
    folder.mkdir()
    frames = [np.full((32, 48, 3), v, np.uint8) for v in (20, 120, 220)]
    parts = []
    for k, chunk in enumerate((frames[:2], frames[2:])):
        parts.append(folder / f"part{k}.mp4")
        assert tl.write_video(iter(chunk), parts[-1], (48, 32), fps=5, progress=False) == len(chunk)
    out = folder / "joined.mp4"
    tl.concat_videos(parts, out)
    assert tl.count_video_frames(out) == 3
    got = _decoded(out)
    np.testing.assert_allclose([f.mean() for f in got], [20, 120, 220], atol=8)  # all three, in order
    assert not list(folder.glob("*.txt"))  # the listing is gone
    bad = folder / "bad.mp4"
    bad.write_bytes(b"not a video")
    assert tl.count_video_frames(bad) == 0
    # a part that is not a video: ffmpeg says so (an error) or skips it, and the joined video's frame count,
    # which write_segmented_video checks, is short
    try:
        tl.concat_videos([parts[0], bad], folder / "short.mp4")
        n = tl.count_video_frames(folder / "short.mp4")
    except tl.TimelapseError:
        n = None
    assert n != 3
