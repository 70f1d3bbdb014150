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

