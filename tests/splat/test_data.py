"""Training sets: the synthetic street's truth."""

from __future__ import annotations

import numpy as np


def test_street_truth_counts_cast_shadows_not_surfaces_the_sun_never_reaches(tmp_path):
    from ptl_core.splat.data import synthetic_scene_set
    from ptl_core.synthetic import generate

    scene = generate(tmp_path / "synth", "mini", width=160, height=120, n_sessions=2, mini_timelapse=2, noise=0.0)
    data, truth = synthetic_scene_set(scene, n_images=8, long_side=64, seed=0)
    shad, shadow, dark = truth["shading"], truth["shadow"], truth["dark"]
    assert shadow.shape == dark.shape == shad.shape == data.images.shape[:3]
    assert shadow.any() and not (shadow & ~dark).any()
    # Dark in every capture with hardly changing light (facades turned away from the sun): dark, never shadow.
    steady = (shad.max(0) < 1.5 * shad.min(0)) & dark.all(0)
    assert steady.mean() > 0.05
    assert not shadow[:, steady].any()
    # Every cast-shadow pixel is lit (at least twice as bright) in some other capture.
    ys, xs = np.nonzero(shadow.any(0))
    for y, x in zip(ys[:50], xs[:50], strict=True):
        i = np.nonzero(shadow[:, y, x])[0][0]
        assert shad[:, y, x].max() >= 2 * shad[i, y, x]



def test_daylight_under_a_night_time_stamp_is_named():
    """A capture stamped with the sun well below the horizon but as bright as the day ones has a wrong
    time (or time zone): its sun labels are wrong too, and the training set says which sessions."""
    import pandas as pd

    from ptl_core.splat.data import TrainingSet, daylight_at_night

    levels = [0.30, 0.34, 0.02, 0.28]  # two days, a real night (street lights), daylight stamped at night
    images = np.stack([np.full((6, 8, 3), v, np.float32) for v in levels])
    labels = pd.DataFrame({"session": [10, 11, 12, 13], "t": [0.0, 0.3, 0.6, 1.0],
                           "sun_azimuth": [150.0, 200.0, 20.0, 340.0], "sun_altitude": [35.0, 40.0, -20.0, -30.0]})
    data = TrainingSet(images, np.ones((4, 6, 8), bool), labels)
    assert daylight_at_night(data) == [13]
    assert daylight_at_night(TrainingSet(images, np.ones((4, 6, 8), bool), labels.drop(columns=["sun_altitude"]),
                                         shading_names=("t",))) == []


def test_session_labels_medians_and_circular_azimuth():
    import pandas as pd

    from ptl_core.splat.data import session_labels

    labels = pd.DataFrame({"session": [3, 3, 3, 1, 1], "t": [0.5, 0.7, 0.6, 0.1, 0.2],
                           "sun_azimuth": [350.0, 10.0, np.nan, 90.0, 180.0],
                           "cloud_cover": [np.nan, np.nan, np.nan, 20.0, 40.0]})
    out = session_labels(labels)
    assert list(out["session"]) == [1, 3] and out["session"].dtype == np.int64
    assert np.allclose(out["t"], [0.15, 0.6])
    assert np.isnan(out["cloud_cover"].iloc[1]) and out["cloud_cover"].iloc[0] == 30.0
    az = out["sun_azimuth"].to_numpy()
    assert np.isclose(az[0], 135.0) and min(az[1], 360 - az[1]) < 1e-9  # 350 and 10 average to 0, not 180


def test_truncated_panorama_is_skipped_and_named(project):
    from ptl_core.splat.data import load_project

    panoramas = project.read("panoramas")
    cut = project.root / panoramas["file"].iloc[2]
    good = cut.read_bytes()
    try:
        cut.write_bytes(good[: len(good) // 2])  # OpenCV would decode half a PNG and fill the rest
        data = load_project(project, long_side=32)
    finally:
        cut.write_bytes(good)
    assert 2 not in set(data.labels["session"]) and len(data.images) == len(panoramas) - 1
    assert any(cut.name in m for m in data.skipped)
    whole = load_project(project, long_side=32)
    assert len(whole.images) == len(panoramas) and whole.labels["session"].tolist() == sorted(panoramas["session"])
