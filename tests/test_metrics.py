"""Image metrics: the separable SSIM map against a direct 2-D window, PSNR and scale-invariant MSE."""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from ptl_core import metrics


def _ssim_direct(x, y, window=11, sigma=1.5):
    """The textbook SSIM map: an 11x11 Gaussian window applied to each moment image separately."""
    c = x.shape[0]
    r = torch.arange(window, dtype=x.dtype) - (window - 1) / 2
    g = torch.exp(-0.5 * (r / sigma) ** 2)
    g = g / g.sum()
    w = (g[:, None] * g[None, :])[None, None].expand(c, 1, window, window)
    pad = window // 2

    def blur(z):
        return F.conv2d(F.pad(z[None], (pad,) * 4, mode="reflect"), w, groups=c)[0]

    mx, my = blur(x), blur(y)
    sxx, syy, sxy = blur(x * x) - mx * mx, blur(y * y) - my * my, blur(x * y) - mx * my
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    return (((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))).mean(0)


def test_separable_ssim_map_matches_the_direct_window_with_gradients():
    g = torch.Generator().manual_seed(0)
    x = torch.rand(3, 23, 31, generator=g, dtype=torch.float64, requires_grad=True)
    y = torch.rand(3, 23, 31, generator=g, dtype=torch.float64)
    fast, ref = metrics.ssim_map(x, y), _ssim_direct(x, y)
    assert torch.allclose(fast, ref, atol=1e-12)
    gx_fast = torch.autograd.grad(fast.sum(), x)[0]
    gx_ref = torch.autograd.grad(ref.sum(), x)[0]
    assert torch.allclose(gx_fast, gx_ref, atol=1e-12)


def test_ssim_psnr_and_si_mse_basics():
    rng = np.random.default_rng(1)
    a = rng.uniform(0, 1, (20, 24, 3))
    b = np.clip(a + rng.normal(0, 0.05, a.shape), 0, 1)
    assert metrics.ssim(a, a) > 0.999
    assert metrics.ssim(a, b) < 0.99
    assert abs(metrics.psnr(a, b) - 10 * np.log10(1 / np.mean((a - b) ** 2))) < 1e-9
    assert metrics.scale_invariant_mse(2.5 * a, a) < 1e-20
