"""Image-quality metrics with coverage masks: PSNR, SSIM, LPIPS and scale-invariant MSE.

Images are float arrays in [0, 1] (sRGB-encoded for PSNR/SSIM/LPIPS, as the literature reports them), shaped
(H, W, 3) or (H, W); masks are (H, W) bool and restrict every score to covered pixels. ``ssim_map`` is also the
differentiable training loss term (torch, (C, H, W) tensors).

``psnr`` and ``scale_invariant_mse`` are numpy only; ``ssim``, ``ssim_map`` and ``lpips`` import PyTorch when
called (the ``[splat]`` extra), so importing this module never does.
"""

from __future__ import annotations

import functools
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    import torch


def _as_hwc(x: np.ndarray) -> np.ndarray:
    x = np.asarray(x, dtype=np.float64)
    return x[..., None] if x.ndim == 2 else x


def psnr(pred: np.ndarray, truth: np.ndarray, mask: np.ndarray | None = None, peak: float = 1.0) -> float:
    """Peak signal-to-noise ratio in dB over the masked pixels."""
    p, t = _as_hwc(pred), _as_hwc(truth)
    err = (p - t) ** 2
    mse = float(err[mask].mean()) if mask is not None else float(err.mean())
    return float(10 * np.log10(peak ** 2 / max(mse, 1e-12)))


@functools.lru_cache(maxsize=8)
def _gauss_taps(size: int, sigma: float, device: str, dtype: torch.dtype) -> torch.Tensor:
    import torch

    x = torch.arange(size, dtype=dtype, device=device) - (size - 1) / 2
    g = torch.exp(-0.5 * (x / sigma) ** 2)
    return g / g.sum()


def _blur_separable(z: torch.Tensor, taps: torch.Tensor) -> torch.Tensor:
    """Gaussian blur of every (H, W) plane of ``z`` (K, H, W): two 1-D passes, reflect padding."""
    import torch.nn.functional as F

    k, n = z.shape[0], taps.numel()
    pad = n // 2
    out = F.conv2d(F.pad(z[None], (pad, pad, pad, pad), mode="reflect"), taps.view(1, 1, 1, n).expand(k, 1, 1, n),
                   groups=k)
    return F.conv2d(out, taps.view(1, 1, n, 1).expand(k, 1, n, 1), groups=k)[0]


def ssim_map(x: torch.Tensor, y: torch.Tensor, window: int = 11, sigma: float = 1.5) -> torch.Tensor:
    """Per-pixel SSIM of (C, H, W) tensors (Wang et al. 2004 constants, data range 1), averaged over C.

    ``y`` is the reference: no gradient flows into it (the training loss's target).
    """
    import torch

    c = x.shape[0]
    taps = _gauss_taps(window, sigma, str(x.device), x.dtype)
    # Separable window, moments batched, the reference's moments without autograd: the loss's hot spot
    # (cheaper than an 11x11 convolution of five separate images, forward and backward).
    mx, exx, exy = _blur_separable(torch.cat([x, x * x, x * y.detach()]), taps).split(c)
    with torch.no_grad():
        my, eyy = _blur_separable(torch.cat([y, y * y]), taps).split(c)
    sxx, syy, sxy = exx - mx * mx, eyy - my * my, exy - mx * my
    c1, c2 = 0.01 ** 2, 0.03 ** 2
    s = ((2 * mx * my + c1) * (2 * sxy + c2)) / ((mx * mx + my * my + c1) * (sxx + syy + c2))
    return s.mean(0)


def ssim(pred: np.ndarray, truth: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Mean SSIM over the masked pixels (Gaussian 11x11 window, sigma 1.5)."""
    from ptl_core.extras import require

    torch = require("torch", "SSIM (ptl_core.metrics.ssim)")
    p = torch.from_numpy(_as_hwc(pred)).permute(2, 0, 1)
    t = torch.from_numpy(_as_hwc(truth)).permute(2, 0, 1)
    m = ssim_map(p, t).numpy()
    return float(m[mask].mean() if mask is not None else m.mean())


class LpipsUnavailable(RuntimeError):
    """LPIPS needs ``stlpips-pytorch`` (ships its weights) and torchvision."""


@functools.lru_cache(maxsize=1)
def _lpips_net():
    try:
        from stlpips_pytorch import stlpips
    except ImportError as exc:
        raise LpipsUnavailable("LPIPS needs `pip install stlpips-pytorch torchvision` and "
                               f"`pip install --no-deps torchsummary` ({exc})") from exc
    from pathlib import Path

    import torch

    # The wheel's weights are in torch's legacy (pre-zip) format, which torch >= 2.16 refuses to read under
    # its default weights_only=True (stlpips' own load): read the file shipped in the installed package here.
    net = stlpips.LPIPS(pretrained=False, net="alex", variant="shift_tolerant", verbose=False)
    weights = Path(stlpips.__file__).parent / "weights" / "vST0.0" / "alex_shift_tolerant.pth"
    try:
        state = torch.load(weights, map_location="cpu", weights_only=False)
    except OSError as exc:
        raise LpipsUnavailable(f"{weights}: cannot read the LPIPS weights ({exc})") from exc
    net.load_state_dict(state, strict=False)
    return net.eval()


def lpips(pred: np.ndarray, truth: np.ndarray, mask: np.ndarray | None = None) -> float:
    """Shift-tolerant LPIPS (AlexNet) distance; uncovered pixels are set equal in both images first."""
    from ptl_core.extras import require

    torch = require("torch", "LPIPS (ptl_core.metrics.lpips)")
    p, t = _as_hwc(pred).copy(), _as_hwc(truth).copy()
    if mask is not None:
        p[~mask] = t[~mask]
    with torch.no_grad():
        tp = torch.from_numpy(p).permute(2, 0, 1)[None].float() * 2 - 1
        tt = torch.from_numpy(t).permute(2, 0, 1)[None].float() * 2 - 1
        return float(_lpips_net()(tp, tt).mean())


def scale_invariant_mse(pred: np.ndarray, truth: np.ndarray, mask: np.ndarray | None = None) -> float:
    """MSE after the best single scale ``a`` for ``a * pred`` (intrinsic images are known up to scale)."""
    p, t = _as_hwc(pred), _as_hwc(truth)
    if mask is not None:
        p, t = p[mask], t[mask]
    denom = float((p * p).sum())
    a = float((p * t).sum()) / denom if denom > 0 else 0.0
    return float(((a * p - t) ** 2).mean())
