"""Additive 2D Gaussian rasterisers: binned windows (PyTorch and compiled C++), tiles and dense (the reference).

Every rasteriser here computes the same image::

    out[c, y, x] = sum_i amp[i, c] * exp(-0.5 q_i(x, y)) * [q_i(x, y) <= 9]
    q_i(x, y) = a_i dx^2 + 2 b_i dx dy + c_i dy^2,   (dx, dy) = (x, y) - mean_i

with pixel centres at integer coordinates (OpenCV convention) and ``(a, b, c)`` the entries of the inverse
image-space covariance (the "conic"). The ``q <= 9`` cut (3 sigma along every direction) defines each
Gaussian's support exactly, so a bounding-box renderer, a tiled renderer and a WebGL point sprite all agree.
Splats are additive, never alpha-composited: no depth order, hence no sort.

Three PyTorch implementations, all device-agnostic and differentiable by autograd, and a compiled one:

``rasterize_windows``
    Each Gaussian is evaluated only on the square window of pixels around its rounded centre that holds its
    3-sigma ellipse. Windows are binned by size (half-widths 2, 4, 8, ... px), so one batched tensor op
    serves every Gaussian of a bin; values go into the image with ``index_add_`` (its gradient is a
    gather). Work is proportional to the Gaussians' footprints: the fastest on CPU.
``rasterize_tiles``
    Screen-space 16x16 tiles; every (tile, Gaussian) pair whose boxes overlap is listed (a flat list, no
    padding) and evaluated on the tile's 256 pixels. The classic 3DGS binning; more work per Gaussian than
    windows for small Gaussians, kept for comparison and for GPUs.
``rasterize_dense``
    Every Gaussian at every pixel. Only for tests and as the speed baseline.
``rasterize_compiled``
    The windows renderer as a small C++ library built on first use (``ptl_core.splat.compiled``): the same
    windows, ``q`` and cut, but only the pixels near each ellipse are visited, with a hand-written forward
    and backward. CPU float32 only; the PyTorch ``rasterize_windows`` stays the reference it is tested
    against.

``rasterize(..., method="auto")`` (the default of rendering and training) takes the compiled renderer for
CPU float32 tensors when it can be built here, ``rasterize_windows`` otherwise (GPU, float64, no compiler).
"""

from __future__ import annotations

import math

import torch

from ptl_core.splat import compiled
from ptl_core.splat._constants import CUTOFF_Q, WINDOW_HALF_WIDTHS


def conic_from_scales(scales: torch.Tensor, angles: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Inverse covariance ``(a, b, c)`` and 3-sigma box half-width of rotated ellipses.

    Parameters
    ----------
    scales : (N, 2) tensor
        Standard deviations along the ellipse's own axes, in pixels.
    angles : (N,) tensor
        Rotation of the first axis from the image x axis, in radians.

    Returns
    -------
    conic : (N, 3) tensor
        ``(a, b, c)`` with ``Sigma^-1 = [[a, b], [b, c]]``.
    half_width : (N,) tensor
        ``3 * max(scales)``: a box of that half-width around the mean holds the whole support.
    """
    cos, sin = torch.cos(angles), torch.sin(angles)
    inv1, inv2 = 1.0 / scales[:, 0] ** 2, 1.0 / scales[:, 1] ** 2
    a = cos * cos * inv1 + sin * sin * inv2
    b = cos * sin * (inv1 - inv2)
    c = sin * sin * inv1 + cos * cos * inv2
    return torch.stack([a, b, c], dim=1), 3.0 * scales.max(dim=1).values


def _gauss(dx: torch.Tensor, dy: torch.Tensor, conic: torch.Tensor) -> torch.Tensor:
    """exp(-0.5 q) cut at q <= 9; ``conic`` broadcasts against ``dx``/``dy`` on the last axis."""
    a, b, c = conic.unbind(-1)
    q = a * dx * dx + 2.0 * b * dx * dy + c * dy * dy
    return torch.where(q <= CUTOFF_Q, torch.exp(-0.5 * q), torch.zeros((), dtype=q.dtype, device=q.device))


def rasterize_dense(means: torch.Tensor, conic: torch.Tensor, amps: torch.Tensor,
                    height: int, width: int) -> torch.Tensor:
    """Reference renderer: every Gaussian at every pixel. Returns ``(C, height, width)``.

    ``means`` is (N, 2) as (x, y) pixels, ``conic`` (N, 3), ``amps`` (N, C).
    """
    ys = torch.arange(height, device=means.device, dtype=means.dtype)
    xs = torch.arange(width, device=means.device, dtype=means.dtype)
    dx = xs[None, None, :] - means[:, 0, None, None]
    dy = ys[None, :, None] - means[:, 1, None, None]
    g = _gauss(dx, dy, conic[:, None, None, :])  # (N, H, W)
    return torch.einsum("nhw,nc->chw", g, amps)


def _window_bins(means: torch.Tensor, half_width: torch.Tensor, height: int, width: int):
    """Rounded centres and, per window size, the indices of the visible Gaussians that use it."""
    centre = torch.round(means)
    # The window around the rounded centre must reach 3 sigma beyond the true mean: +0.5 for the rounding.
    need = half_width + 0.5
    visible = ((centre[:, 0] + need >= 0) & (centre[:, 0] - need <= width - 1)
               & (centre[:, 1] + need >= 0) & (centre[:, 1] - need <= height - 1))
    bins = torch.bucketize(need, torch.tensor(WINDOW_HALF_WIDTHS, dtype=need.dtype, device=need.device))
    top = len(WINDOW_HALF_WIDTHS) - 1
    bins = bins.clamp(max=top)  # larger ones are cut at the biggest window (the model caps scales below it)
    bins = torch.where(visible, bins, torch.full_like(bins, -1))
    order = torch.argsort(bins)
    counts = torch.bincount(bins + 1, minlength=top + 2).tolist()[1:]
    groups, pos = [], int((bins < 0).sum())
    for k, n in enumerate(counts):
        if n:
            groups.append((WINDOW_HALF_WIDTHS[k], order[pos:pos + n]))
        pos += n
    return centre, groups


def _window_geometry(means, centre, idx, r, height, width):
    offs = torch.arange(-r, r + 1, device=means.device, dtype=means.dtype)
    px = centre[idx, 0, None] + offs[None, :]  # (n, w) pixel x of each window column
    py = centre[idx, 1, None] + offs[None, :]  # (n, w) pixel y of each window row
    dx = px - means[idx, 0, None]
    dy = py - means[idx, 1, None]
    inside = ((py >= 0) & (py <= height - 1))[:, :, None] & ((px >= 0) & (px <= width - 1))[:, None, :]
    flat = (py.clamp(0, height - 1).long()[:, :, None] * width + px.clamp(0, width - 1).long()[:, None, :])
    return dx, dy, inside, flat


class _WindowSplat(torch.autograd.Function):
    """Forward and hand-written backward of the binned-window renderer.

    Autograd through the broadcast products reduces with generic kernels; here the backward gathers the
    output gradient once per window and reduces along rows and columns separately, using that dx depends
    only on the column and dy only on the row.
    """

    @staticmethod
    def forward(ctx, means, conic, amps, half_width, height, width):
        n_channels = amps.shape[1]
        out = torch.zeros(n_channels, height * width, dtype=amps.dtype, device=amps.device)
        centre, groups = _window_bins(means.detach(), half_width.detach(), height, width)
        saved = []
        for r, idx in groups:
            dx, dy, inside, flat = _window_geometry(means, centre, idx, r, height, width)
            a, b, c = conic[idx, 0, None, None], conic[idx, 1, None, None], conic[idx, 2, None, None]
            q = a * (dx * dx)[:, None, :] + c * (dy * dy)[:, :, None] + (2.0 * b * dy[:, :, None]) * dx[:, None, :]
            g = torch.exp(-0.5 * q) * ((q <= CUTOFF_Q) & inside)
            n = idx.shape[0]
            flat = flat.reshape(1, -1)
            vals = amps[idx].T[:, :, None] * g.reshape(1, n, -1)
            out.scatter_add_(1, flat.expand(n_channels, -1), vals.reshape(n_channels, -1))
            saved.append((r, idx, g, flat, dx, dy))
        ctx.saved = saved
        ctx.save_for_backward(conic, amps)
        ctx.n_means = means.shape[0]
        return out.reshape(n_channels, height, width)

    @staticmethod
    def backward(ctx, grad_out):
        conic, amps = ctx.saved_tensors
        n_channels = amps.shape[1]
        grad_flat = grad_out.reshape(n_channels, -1).contiguous()
        g_means = torch.zeros(ctx.n_means, 2, dtype=amps.dtype, device=amps.device)
        g_conic = torch.zeros_like(conic)
        g_amps = torch.zeros_like(amps)
        for _r, idx, g, flat, dx, dy in ctx.saved:
            n, w = g.shape[0], g.shape[1]
            G = torch.gather(grad_flat, 1, flat.expand(n_channels, -1)).reshape(n_channels, n, w * w)
            gf = g.reshape(1, n, w * w)
            g_amps[idx] = (G * gf).sum(-1).T
            d_g = (G * amps[idx].T[:, :, None]).sum(0)  # (n, P)
            u = (-0.5 * g.reshape(n, -1) * d_g).reshape(n, w, w)  # dL/dq
            ux, uy = u.sum(1), u.sum(2)  # summed over rows (per column x) and over columns (per row y)
            sxx, sx = (ux * dx * dx).sum(1), (ux * dx).sum(1)
            syy, sy = (uy * dy * dy).sum(1), (uy * dy).sum(1)
            sxy = torch.einsum("ny,nyx,nx->n", dy, u, dx)
            a, b, c = conic[idx].unbind(1)
            g_conic[idx] = torch.stack([sxx, 2.0 * sxy, syy], dim=1)
            g_means[idx] = torch.stack([-2.0 * (a * sx + b * sy), -2.0 * (b * sx + c * sy)], dim=1)
        return g_means, g_conic, g_amps, None, None, None


def rasterize_windows(means: torch.Tensor, conic: torch.Tensor, amps: torch.Tensor, half_width: torch.Tensor,
                      height: int, width: int) -> torch.Tensor:
    """Binned-window renderer (see the module docstring). Returns ``(C, height, width)``.

    Parameters
    ----------
    means : (N, 2) tensor
        Centres (x, y) in pixels of the output image.
    conic : (N, 3) tensor
        Inverse covariances, see ``conic_from_scales``.
    amps : (N, C) tensor
        Per-Gaussian amplitude of each channel.
    half_width : (N,) tensor
        3-sigma half-width in pixels (no gradient flows through it).
    height, width : int
        Output size.
    """
    return _WindowSplat.apply(means, conic, amps, half_width, int(height), int(width))


def rasterize_tiles(means: torch.Tensor, conic: torch.Tensor, amps: torch.Tensor, half_width: torch.Tensor,
                    height: int, width: int, tile: int = 16) -> torch.Tensor:
    """Screen-tile renderer (see the module docstring). Same arguments as ``rasterize_windows``."""
    n_channels = amps.shape[1]
    tiles_x, tiles_y = math.ceil(width / tile), math.ceil(height / tile)
    hw = half_width.detach()
    m = means.detach()
    tx0 = torch.floor((m[:, 0] - hw) / tile).clamp(0, tiles_x - 1).long()
    tx1 = torch.floor((m[:, 0] + hw) / tile).clamp(0, tiles_x - 1).long()
    ty0 = torch.floor((m[:, 1] - hw) / tile).clamp(0, tiles_y - 1).long()
    ty1 = torch.floor((m[:, 1] + hw) / tile).clamp(0, tiles_y - 1).long()
    visible = ((m[:, 0] + hw >= 0) & (m[:, 0] - hw <= width - 1) & (m[:, 1] + hw >= 0)
               & (m[:, 1] - hw <= height - 1))
    nx, ny = (tx1 - tx0 + 1) * visible, (ty1 - ty0 + 1)
    counts = nx * ny
    gid = torch.repeat_interleave(torch.arange(means.shape[0], device=means.device), counts)
    # Position of each pair inside its Gaussian's tile range -> tile coordinates.
    start = torch.cumsum(counts, 0) - counts
    local = torch.arange(gid.shape[0], device=means.device) - start[gid]
    tx = tx0[gid] + local % nx[gid]
    ty = ty0[gid] + local // nx[gid]
    offs = torch.arange(tile, device=means.device, dtype=means.dtype)
    px = (tx * tile).to(means.dtype)[:, None, None] + offs[None, None, :]
    py = (ty * tile).to(means.dtype)[:, None, None] + offs[None, :, None]
    inside = (px <= width - 1) & (py <= height - 1)
    g = _gauss(px - means[gid, 0, None, None], py - means[gid, 1, None, None], conic[gid, None, None, :]) * inside
    flat = (py.clamp(max=height - 1) * width + px.clamp(max=width - 1)).long()
    vals = g.reshape(gid.shape[0], -1, 1) * amps[gid, None, :]
    out = torch.zeros(height * width, n_channels, dtype=amps.dtype, device=amps.device)
    out = out.index_add(0, flat.reshape(-1), vals.reshape(-1, n_channels))
    return out.T.reshape(n_channels, height, width)


def rasterize_compiled(means: torch.Tensor, conic: torch.Tensor, amps: torch.Tensor, half_width: torch.Tensor,
                       height: int, width: int) -> torch.Tensor:
    """``rasterize_windows``'s image from the compiled library (CPU float32 tensors only).

    Same arguments as ``rasterize_windows``. Raises ``ptl_core.splat.compiled.BuildError`` where the
    library cannot be built (``method="auto"`` falls back instead) and ``TypeError`` for other devices or
    dtypes.
    """
    return compiled.rasterize_compiled(means, conic, amps, half_width, height, width)


def rasterize_auto(means: torch.Tensor, conic: torch.Tensor, amps: torch.Tensor, half_width: torch.Tensor,
                   height: int, width: int) -> torch.Tensor:
    """``rasterize_compiled`` where it applies (CPU float32, library available), else ``rasterize_windows``."""
    if compiled.supports(means, conic, amps, half_width) and compiled.available():
        return compiled.rasterize_compiled(means, conic, amps, half_width, height, width)
    return rasterize_windows(means, conic, amps, half_width, height, width)


RASTERIZERS = {"auto": rasterize_auto, "compiled": rasterize_compiled, "windows": rasterize_windows,
               "tiles": rasterize_tiles}


def rasterize(means: torch.Tensor, conic: torch.Tensor, amps: torch.Tensor, half_width: torch.Tensor,
              height: int, width: int, method: str = "auto") -> torch.Tensor:
    """Render additive Gaussians with the named method (``auto``, ``compiled``, ``windows``, ``tiles`` or
    ``dense``; see the module docstring)."""
    if method == "dense":
        return rasterize_dense(means, conic, amps, height, width)
    try:
        fn = RASTERIZERS[method]
    except KeyError:
        raise ValueError(f"unknown rasteriser {method!r}; choose one of auto, compiled, windows, tiles, "
                         "dense") from None
    return fn(means, conic, amps, half_width, height, width)
