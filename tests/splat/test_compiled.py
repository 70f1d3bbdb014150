"""The compiled window rasteriser (``ptl_core.splat.compiled``) against the PyTorch reference; building,
falling back and concurrent builds."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from ptl_core.splat import compiled, raster
from ptl_core.splat.raster import conic_from_scales, rasterize, rasterize_dense, rasterize_windows

needs_compiler = pytest.mark.skipif(shutil.which(compiled.CXX) is None,
                                    reason=f"C++ compiler {compiled.CXX!r} not found: the compiled rasteriser "
                                           "cannot be built here (install g++)")


def _mixed_gaussians(n, h, w, channels, seed, max_scale=30.0):
    """float32 Gaussians: some partly or wholly outside the image, tiny (sigma 0.05 px), elongated, large."""
    g = torch.Generator().manual_seed(seed)
    means = torch.rand(n, 2, generator=g) * torch.tensor([w + 16.0, h + 16.0]) - 8
    log_s = torch.empty(n, 2).uniform_(np.log(0.05), np.log(max_scale), generator=g)
    scales = torch.exp(log_s)
    angles = torch.rand(n, generator=g) * 3
    amps = torch.randn(n, channels, generator=g)
    conic, half = conic_from_scales(scales, angles)
    return means, conic, amps, half


def _render_and_grads(fn, means, conic, amps, half, h, w, go, dtype=torch.float32):
    ins = [t.detach().to(dtype).requires_grad_(True) for t in (means, conic, amps)]
    out = fn(*ins, half.to(dtype), h, w)
    grads = torch.autograd.grad((out * go.to(dtype)).sum(), ins)
    return [t.detach().double() for t in (out, *grads)]


def _assert_close(got, want, rel, names=("image", "d means", "d conic", "d amps")):
    for name, a, b in zip(names, got, want, strict=True):
        err = float((a - b).abs().max() / b.abs().max().clamp(min=1e-30))
        assert err < rel, f"{name}: max error {err:.2e} of the largest value (allowed {rel:.0e})"


@needs_compiler
@pytest.mark.parametrize("channels", [1, 3])
def test_compiled_rasteriser_matches_windows_and_dense(channels):
    h, w = 20, 27
    means, conic, amps, half = _mixed_gaussians(60, h, w, channels, seed=channels)
    go = torch.randn(channels, h, w, generator=torch.Generator().manual_seed(5))
    got = _render_and_grads(compiled.rasterize_compiled, means, conic, amps, half, h, w, go)
    assert got[0].abs().max() > 0.1 and (got[1] != 0).any()  # not an empty scene
    _assert_close(got, _render_and_grads(rasterize_windows, means, conic, amps, half, h, w, go), 2e-5)
    # float64 dense: exactly the same support (every Gaussian here fits the largest window)
    want = _render_and_grads(lambda m, c, a, _hw, hh, ww: rasterize_dense(m, c, a, hh, ww), means, conic, amps,
                             half, h, w, go, torch.float64)
    _assert_close(got, want, 1e-4)


@needs_compiler
def test_compiled_rasteriser_cuts_gaussians_larger_than_the_biggest_window_like_windows():
    h, w = 40, 300
    means, conic, amps, half = _mixed_gaussians(12, h, w, 3, seed=7, max_scale=150.0)
    assert (half + 0.5 > max(raster.WINDOW_HALF_WIDTHS)).any()
    go = torch.randn(3, h, w, generator=torch.Generator().manual_seed(1))
    got = _render_and_grads(compiled.rasterize_compiled, means, conic, amps, half, h, w, go)
    _assert_close(got, _render_and_grads(rasterize_windows, means, conic, amps, half, h, w, go), 2e-5)


@needs_compiler
def test_compiled_rasteriser_matches_windows_on_a_larger_scene_at_one_and_two_threads():
    h, w = 48, 64
    means, conic, amps, half = _mixed_gaussians(2000, h, w, 3, seed=11, max_scale=6.0)
    go = torch.randn(3, h, w, generator=torch.Generator().manual_seed(2))
    want = _render_and_grads(rasterize_windows, means, conic, amps, half, h, w, go)
    threads = torch.get_num_threads()
    try:
        for n in (1, 2):  # 2 threads: per-thread images summed, and Gaussians split between the threads
            torch.set_num_threads(n)
            _assert_close(_render_and_grads(compiled.rasterize_compiled, means, conic, amps, half, h, w, go), want,
                          1e-5)
    finally:
        torch.set_num_threads(threads)


@needs_compiler
def test_compiled_exp_is_accurate():
    # One wide Gaussian of amplitude 1: the image is exp(-q/2) itself, q computed as the reference does.
    h, w = 48, 64
    means = torch.tensor([[31.3, 23.6]])
    conic, half = conic_from_scales(torch.tensor([[9.0, 5.0]]), torch.tensor([0.4]))
    img = compiled.rasterize_compiled(means, conic, torch.ones(1, 1), half, h, w)[0].double()
    dx = torch.arange(w, dtype=torch.float32)[None, :] - means[0, 0]
    dy = torch.arange(h, dtype=torch.float32)[:, None] - means[0, 1]
    a, b, c = conic[0]
    q = a * (dx * dx) + c * (dy * dy) + (2.0 * b * dy) * dx  # (h, w), in the reference's order
    keep = q <= raster.CUTOFF_Q
    assert keep.sum() > 500
    exact = torch.exp(-0.5 * q.double())
    assert torch.equal(img > 0, keep)
    assert float(((img - exact).abs() / exact)[keep].max()) < 3e-7  # 2.5 ulp of float32


@needs_compiler
def test_auto_takes_the_compiled_path_on_cpu_float32_and_windows_otherwise(monkeypatch):
    h, w = 20, 27
    means, conic, amps, half = _mixed_gaussians(30, h, w, 3, seed=3)
    assert compiled.available()
    calls = []
    real = compiled.rasterize_compiled
    monkeypatch.setattr(compiled, "rasterize_compiled", lambda *a: calls.append(1) or real(*a))
    out = rasterize(means, conic, amps, half, h, w)  # the default method is "auto"
    assert calls and torch.allclose(out, rasterize_windows(means, conic, amps, half, h, w), atol=1e-5)
    calls.clear()
    args64 = [t.double() for t in (means, conic, amps, half)]
    assert torch.equal(rasterize(*args64, h, w, method="auto"), rasterize_windows(*args64, h, w))
    assert not calls
    with pytest.raises(TypeError, match="CPU float32"):
        rasterize(*args64, h, w, method="compiled")


@pytest.fixture
def fresh_compiled(monkeypatch, tmp_path):
    """An empty build cache and no library loaded; restored afterwards."""
    monkeypatch.setenv("PTL_CACHE_DIR", str(tmp_path / "cache"))
    compiled._reset()
    yield tmp_path / "cache"
    monkeypatch.undo()
    compiled._reset()


def test_compiled_rasteriser_falls_back_to_pytorch_without_a_compiler(fresh_compiled, monkeypatch, caplog):
    monkeypatch.setattr(compiled, "CXX", "ptl-no-such-compiler++")
    h, w = 12, 15
    means, conic, amps, half = _mixed_gaussians(20, h, w, 3, seed=4)
    with caplog.at_level("WARNING", logger="ptl_core.splat.compiled"):
        assert not compiled.available()
        assert not compiled.available()  # tried once, warned once
        out = rasterize(means, conic, amps, half, h, w, method="auto")
    assert "ptl-no-such-compiler++" in compiled.unavailable_reason()
    warnings = [r for r in caplog.records if r.name == "ptl_core.splat.compiled"]
    assert len(warnings) == 1 and "ptl-no-such-compiler++" in warnings[0].getMessage()
    assert torch.equal(out, rasterize_windows(means, conic, amps, half, h, w))
    with pytest.raises(compiled.BuildError, match="not found"):
        rasterize(means, conic, amps, half, h, w, method="compiled")


@needs_compiler
def test_compiled_rasteriser_reports_a_compile_error(fresh_compiled, monkeypatch, tmp_path):
    bad = tmp_path / "bad.cpp"
    bad.write_text("this is not C++\n")
    monkeypatch.setattr(compiled, "SOURCE", bad)
    assert not compiled.available()
    assert "failed to compile" in compiled.unavailable_reason()
    assert not list(fresh_compiled.glob("*.tmp"))  # no half-written file left behind


@needs_compiler
def test_concurrent_builds_leave_one_complete_library(fresh_compiled):
    import threading

    errors = []

    def go():
        try:
            compiled.build()
        except Exception as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=go) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    assert [p.name for p in fresh_compiled.iterdir()] == [compiled.library_path().name]
    assert compiled.available()

