"""The baselines: Weiss (2001) intrinsic images and the Poisson integration under them."""

from __future__ import annotations

import numpy as np

from ptl_core.splat import baselines
from ptl_core.splat.data import moving_shadow_scene


def test_weiss_recovers_a_static_reflectance_under_moving_shadows():
    from ptl_core.metrics import scale_invariant_mse

    data, _, truth = moving_shadow_scene(n_images=12, height=24, width=32, seed=1)
    masks = np.ones_like(data.masks)
    refl, shading = baselines.weiss_intrinsic(data.images, masks)
    # Most captures come after the object appears (t >= 0.5): the median sees that reflectance.
    err = scale_invariant_mse(refl, truth["reflectance"][-1])
    naive = np.mean([scale_invariant_mse(data.images[i], truth["reflectance"][i]) for i in range(len(data))])
    assert err < 0.5 * naive
    assert shading.shape == data.masks.shape


def test_poisson_integration_inverts_forward_differences():
    f = np.random.default_rng(0).random((12, 17))
    gx, gy = np.zeros_like(f), np.zeros_like(f)
    gx[:, :-1] = np.diff(f, axis=1)
    gy[:-1] = np.diff(f, axis=0)
    g = baselines.poisson_integrate(gx, gy)
    assert np.abs((g - g.mean()) - (f - f.mean())).max() < 1e-10



def test_label_knn_averages_the_nearest_in_labels_and_tunes_k_by_leave_one_out():
    data, _, _ = moving_shadow_scene(n_images=14, height=16, width=24, seed=3)
    one = baselines.label_knn(data, data.shading_labels[4], k=1)
    # k = 1 at a training image's own labels is that image where it covers
    assert np.allclose(one[data.masks[4]], data.images[4][data.masks[4]])
    three = baselines.label_knn(data, data.shading_labels[4], k=3, exclude=4)
    assert not np.allclose(three[data.masks[4]], data.images[4][data.masks[4]])
    k, scores = baselines.tune_knn(data, ks=(1, 3))
    assert k in (1, 3) and scores[k] == min(scores.values())


def test_weiss_relit_keeps_the_single_reflectance_and_relights_it():
    data, _, _ = moving_shadow_scene(n_images=12, height=16, width=24, seed=1)
    refl, shad = baselines.weiss_intrinsic(data.images, data.masks)
    pred = baselines.weiss_relit(data, data.shading_labels[2], 1, (refl, shad))
    m = data.masks[2]
    assert np.allclose(pred[m], (refl * shad[2][..., None])[m], atol=1e-6)
