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

