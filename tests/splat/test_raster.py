"""The PyTorch rasterisers (windows, tiles) against the dense reference, forward and gradients."""

from __future__ import annotations

import pytest
import torch

from ptl_core.splat.raster import conic_from_scales, rasterize_dense, rasterize_tiles, rasterize_windows


def _random_gaussians(n=40, h=18, w=23, seed=0):
    g = torch.Generator().manual_seed(seed)
    means = (torch.rand(n, 2, generator=g, dtype=torch.float64) * torch.tensor([w + 4.0, h + 4.0]) - 2)
    scales = torch.rand(n, 2, generator=g, dtype=torch.float64) * 3 + 0.3
    angles = torch.rand(n, generator=g, dtype=torch.float64) * 3
    amps = torch.randn(n, 3, generator=g, dtype=torch.float64)
    return means, scales, angles, amps


@pytest.mark.parametrize("fn", [rasterize_windows, rasterize_tiles])
def test_rasterisers_match_dense_forward_and_gradients(fn):
    h, w = 18, 23
    means, scales, angles, amps = _random_gaussians(h=h, w=w)
    means.requires_grad_(True)
    amps.requires_grad_(True)
    scales.requires_grad_(True)
    conic, half = conic_from_scales(scales, angles)
    go = torch.randn(3, h, w, dtype=torch.float64, generator=torch.Generator().manual_seed(1))
    dense = rasterize_dense(means, conic, amps, h, w)
    fast = fn(means, conic, amps, half, h, w)
    assert dense.abs().max() > 0.1  # the scene is not empty
    assert torch.allclose(dense, fast, atol=1e-12)
    gd = torch.autograd.grad((dense * go).sum(), (means, amps, scales), retain_graph=True)
    gf = torch.autograd.grad((fast * go).sum(), (means, amps, scales))
    for a, b in zip(gd, gf, strict=True):
        assert torch.allclose(a, b, atol=1e-10)


def test_window_rasteriser_gradcheck():
    means, scales, angles, amps = _random_gaussians(n=5, h=7, w=8, seed=3)
    conic, half = conic_from_scales(scales, angles)
    conic = conic.detach().requires_grad_(True)
    means.requires_grad_(True)
    amps.requires_grad_(True)
    assert torch.autograd.gradcheck(lambda m, c, a: rasterize_windows(m, c, a, half, 7, 8), (means, conic, amps),
                                    eps=1e-6, atol=1e-5)

